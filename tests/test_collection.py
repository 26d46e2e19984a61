"""Functional map networks (torchfmap.fmap.network) and consistent collections (torchfmap.collection)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from torchfmap import Shape
from torchfmap.collection import match_collection, synchronize
from torchfmap.fmap import network as nw
from torchfmap.fmap.convert import pointmap_to_fmap
from torchfmap.fmap.refine import zoomout
from torchfmap.prepared import PreparedShape


def _random_orthogonal(k: int, gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(k, k, generator=gen, dtype=torch.float64))
    return q * torch.sign(torch.diagonal(r))


def _true_network(n: int, k: int, seed: int = 0) -> tuple[list[torch.Tensor], dict]:
    """Shapes with latent bases Q_i (orthogonal): the consistent maps C_ij = Q_j Q_iᵀ."""
    gen = torch.Generator().manual_seed(seed)
    Q = [_random_orthogonal(k, gen) for _ in range(n)]
    return Q, {(i, j): Q[j] @ Q[i].T for i in range(n) for j in range(n) if i != j}


# --------------------------------------------------------------------------------- the mathematics
def test_cycle_error_closed_form():
    eye = torch.eye(4, dtype=torch.float64)
    # One triangle (0, 1, 2): C_12 C_01 = I against C_02 = 2I gives ‖I − 2I‖ / ‖2I‖ = 1/2.
    assert nw.cycle_consistency_error({(0, 1): eye, (1, 2): eye, (0, 2): 2 * eye}) == pytest.approx(0.5, abs=1e-15)
    assert math.isnan(nw.cycle_consistency_error({(0, 1): eye, (1, 0): eye}))
    _, C = _true_network(4, 6)
    assert nw.cycle_consistency_error(C) < 1e-14


def test_latent_basis_recovers_exact_maps_from_a_spanning_subset():
    _, C = _true_network(5, 8, seed=1)
    # A path 0-1-2-3-4 plus one chord: the maps of every other pair are implied.
    given = {e: C[e] for e in [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)]}
    Y = nw.consistent_latent_basis(given, 5, m=8)
    assert sum(float(torch.linalg.norm(y.T @ y - torch.eye(8, dtype=y.dtype))) for y in Y) < 1e-9
    out = nw.latent_fmaps(Y)
    assert max(float(torch.linalg.norm(out[e] - C[e])) for e in C) < 1e-9


def test_latent_basis_denoises_and_is_cycle_consistent():
    _, C = _true_network(8, 10, seed=2)
    gen = torch.Generator().manual_seed(3)
    noisy = {e: c + 0.15 * torch.randn(c.shape, generator=gen, dtype=c.dtype) for e, c in C.items()}
    out = nw.latent_fmaps(nw.consistent_latent_basis(noisy, 8, m=10))
    before = np.mean([float(torch.linalg.norm(noisy[e] - C[e])) for e in C])
    after = np.mean([float(torch.linalg.norm(out[e] - C[e])) for e in C])
    assert after < 0.5 * before  # 56 noisy observations of 8 unknown bases average the noise down
    assert nw.cycle_consistency_error(noisy) > 1e-2
    assert nw.cycle_consistency_error(out) < 1e-10


def test_sparse_and_dense_latent_solvers_agree(monkeypatch):
    _, C = _true_network(4, 6, seed=4)
    gen = torch.Generator().manual_seed(5)
    noisy = {e: c + 0.05 * torch.randn(c.shape, generator=gen, dtype=c.dtype) for e, c in C.items()}
    dense = nw.latent_fmaps(nw.consistent_latent_basis(noisy, 4, m=5))
    monkeypatch.setattr(nw, "_DENSE_LIMIT", 0)
    sparse = nw.latent_fmaps(nw.consistent_latent_basis(noisy, 4, m=5))
    # The latent basis is defined up to a rotation, the maps Y_j Y_i⁺ are not.
    assert max(float(torch.linalg.norm(dense[e] - sparse[e])) for e in dense) < 1e-8


def test_cycle_weights_single_out_a_wrong_map():
    _, C = _true_network(5, 6, seed=6)
    gen = torch.Generator().manual_seed(7)
    C = dict(C)
    C[(1, 3)] = _random_orthogonal(6, gen)
    w = nw.cycle_weights(C)
    assert min(w, key=w.get) == (1, 3)
    assert w[(1, 3)] < 0.5 * np.median(list(w.values()))


def test_isometry_weights_single_out_a_stretching_map():
    _, C = _true_network(4, 6, seed=10)
    C = dict(C)
    C[(2, 0)] = 1.5 * C[(2, 0)]  # ‖CᵀC − I‖ / √k = 1.25 instead of 0
    C[(0, 1)] = 1.1 * C[(0, 1)]  # 0.21
    C[(1, 0)] = 1.1 * C[(1, 0)]
    C[(3, 1)] = 1.1 * C[(3, 1)]  # 10 exact maps and 3 at 0.21: the median error is 0
    w = nw.isometry_weights(C)
    assert w[(2, 0)] < 1e-30 and w[(0, 1)] < 1e-30
    assert all(v == pytest.approx(1.0, abs=1e-3) for e, v in w.items() if e not in ((2, 0), (0, 1), (1, 0), (3, 1)))
    C[(1, 2)] = 1.1 * C[(1, 2)]
    C[(2, 3)] = 1.1 * C[(2, 3)]  # 6 exact, 5 at 0.21, 1 at 1.25: the median is 0.105, so exp(-2 · 2²) for them
    w = nw.isometry_weights(C)
    assert w[(0, 1)] == pytest.approx(math.exp(-8.0), rel=1e-9)
    assert w[(2, 0)] < w[(0, 1)]


def test_a_weakly_tied_shape_does_not_take_the_latent_basis():
    # Shape 4 is tied to the others by maps of weight 1e-6 only: a constraint Σ YᵢᵀYᵢ = N I alone
    # would put the latent basis on it (its block of W is almost zero); the degrees prevent that.
    _, C = _true_network(5, 6, seed=11)
    gen = torch.Generator().manual_seed(12)
    weights = {e: 1e-6 if 4 in e else 1.0 for e in C}
    noisy = {e: (_random_orthogonal(6, gen) if 4 in e else c) for e, c in C.items()}
    out = nw.latent_fmaps(nw.consistent_latent_basis(noisy, 5, m=6, weights=weights))
    assert max(float(torch.linalg.norm(out[(i, j)] - C[(i, j)])) for i in range(4) for j in range(4) if i != j) < 1e-3


def test_symmetrize_keeps_the_more_orthogonal_direction():
    _, C = _true_network(2, 5, seed=8)
    worse = 1.3 * C[(1, 0)]
    out = nw.symmetrize_pairs({(0, 1): C[(0, 1)], (1, 0): worse})
    assert torch.allclose(out[(1, 0)], C[(0, 1)].T)


def test_bad_networks_are_refused():
    _, C = _true_network(4, 4)
    with pytest.raises(ValueError, match="do not connect"):
        nw.consistent_latent_basis({(0, 1): C[(0, 1)], (2, 3): C[(2, 3)]}, 4, m=2)
    with pytest.raises(ValueError, match="latent dimension"):
        nw.consistent_latent_basis(C, 4, m=5)
    with pytest.raises(ValueError, match="two different shapes"):
        nw.consistent_latent_basis({(0, 0): C[(0, 1)]}, 4, m=2)
    with pytest.raises(ValueError, match="weight"):
        nw.consistent_latent_basis(C, 4, m=2, weights={(0, 1): -1.0})


# ------------------------------------------------------------------- permuted copies of one mesh
@pytest.fixture(scope="module")
def copies(make_bumpy_sphere):
    """Four vertex-permuted copies of one bumpy sphere: the ground truth maps are the permutations."""
    base = make_bumpy_sphere(3, seed=1)
    rng = np.random.default_rng(0)
    perms = [np.arange(base.n_verts)] + [rng.permutation(base.n_verts) for _ in range(3)]
    shapes = []
    for s, p in enumerate(perms):
        inv = np.argsort(p)  # new vertex v is old vertex p[v]
        shapes.append(Shape(base.verts[p], inv[base.faces], name=f"copy{s}"))
    prepared = [PreparedShape(s) for s in shapes]
    return prepared, perms


def _truth(perms, a: int, b: int) -> np.ndarray:
    """Vertex of copy b for each vertex of copy a."""
    return np.argsort(perms[b])[perms[a]]


def _mean_error(prepared, maps, perms) -> float:
    errs = [np.linalg.norm(prepared[b].verts[maps[(f"copy{a}", f"copy{b}")]] - prepared[b].verts[_truth(perms, a, b)],
                           axis=1).mean() for a in range(4) for b in range(4) if a != b]
    return float(np.mean(errs))


def _noisy_network(prepared, perms, bases, k0: int, wrong: str, seed: int = 1):
    """Initial maps b → a (``fmap_t2s``) at size k0 of every ordered pair of copies, and one wrong pair 0 → 2."""
    rng = np.random.default_rng(seed)
    n = prepared[0].n_verts
    out = {}
    for a in range(4):
        for b in range(4):
            if a == b:
                continue
            p = _truth(perms, a, b).copy()
            if (a, b) == (0, 2) and wrong == "rotated":
                # A smooth wrong map: each vertex to the vertex nearest to it turned by 90° about z.
                turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
                p = cKDTree(prepared[b].verts).query(prepared[a].verts @ turn.T)[1]
            else:
                bad = rng.random(n) < 0.2  # a fifth of the vertices sent anywhere
                p[bad] = rng.integers(0, n, int(bad.sum()))
            C = pointmap_to_fmap(torch.as_tensor(p), bases[b].evecs[:, :k0], bases[a].evecs[:, :k0], bases[a].mass)
            out[(f"copy{a}", f"copy{b}")] = C
    if wrong == "orthogonal":
        out[("copy0", "copy2")] = _random_orthogonal(k0, torch.Generator().manual_seed(seed))
    return out


@pytest.mark.parametrize("wrong, weighting", [("rotated", "both"), ("orthogonal", "cycle")])
def test_consistent_zoomout_repairs_a_permuted_collection(copies, wrong, weighting):
    prepared, perms = copies
    k0, k = 8, 30
    bases = [p.basis(k) for p in prepared]
    fmaps_t2s = _noisy_network(prepared, perms, bases, k0, wrong)
    pw = {}
    for (a, b), C in fmaps_t2s.items():
        ia, ib = int(a[-1]), int(b[-1])
        pw[(a, b)] = zoomout(C, bases[ib].evecs, bases[ia].evecs, bases[ia].mass, k, 2, return_p2p=True)[1].numpy()
    res = synchronize(prepared, fmaps_t2s, pairwise=pw, k_init=k0, k_final=k, step=2, samples=None,
                      weighting=weighting)
    assert set(res.maps) == set(pw) and all(m.shape == (prepared[0].n_verts,) for m in res.maps.values())
    err_pw, err_c = _mean_error(prepared, pw, perms), _mean_error(prepared, res.maps, perms)
    assert err_pw > 0.01  # the wrong map stays wrong pairwise
    assert err_c <= 0.1 * err_pw  # the other maps of the network repair it, and no map gets worse
    assert res.cycle_error["after"] < 1e-10 < res.cycle_error["before"]
    assert res.pointmap_cycle_error["after"] <= res.pointmap_cycle_error["before"] + 1e-12


def test_match_collection_on_copies_keys_every_ordered_pair(copies):
    prepared, perms = copies
    sub = [("copy0", "copy1"), ("copy1", "copy2"), ("copy2", "copy3"), ("copy3", "copy0")]
    res = match_collection(prepared, pairs=sub, progress=False, k_final=30,
                           czo={"k_init": 10, "k_final": 30, "step": 4, "samples": 200})
    assert res.names == [f"copy{i}" for i in range(4)]
    assert set(res.pairwise) == set(sub) and len(res.maps) == 12  # the unmatched pairs are mapped too
    assert res.fmaps[("copy0", "copy2")].shape == (30, 30)
    assert res.cycle_error["after"] < 1e-10
    assert _mean_error(prepared, res.maps, perms) < 0.05
    assert {"prepare", "pairwise", "synchronize", "total"} <= set(res.timings)
    assert np.array_equal(res.map("copy1", "copy3"), res.maps[("copy1", "copy3")])


def test_match_collection_refuses_bad_input(copies):
    prepared, _ = copies
    with pytest.raises(ValueError, match="at least 2 shapes"):
        match_collection(prepared[:1], progress=False)
    with pytest.raises(ValueError, match="no shape named"):
        match_collection(prepared, pairs=[("copy0", "nope")], progress=False)
    with pytest.raises(ValueError, match="both named"):
        match_collection([prepared[0], prepared[0]], progress=False)
    with pytest.raises(ValueError, match="unknown Consistent ZoomOut option"):
        match_collection(prepared, czo={"k_max": 3}, progress=False)
    with pytest.raises(ValueError, match="do not connect"):
        match_collection(prepared, pairs=[("copy0", "copy1"), ("copy2", "copy3")], progress=False)
    with pytest.raises(ValueError, match="applies to one pair"):
        match_collection(prepared, partial=True, progress=False)


# --------------------------------------------------------------------------------------- FAUST_r
def test_faust_person_collection(faust_dir):
    from torchfmap.data import read_vts
    from torchfmap.eval import evaluate_pairs

    names = [f"tr_reg_{i:03d}" for i in range(4)]
    # Consistent ZoomOut to 100 (the default goes to 200), so the test solves one basis size per shape.
    res = match_collection([faust_dir / "off" / f"{n}.off" for n in names], progress=False,
                           czo={"k_init": 50, "k_final": 100, "step": 10})
    shapes = {n: PreparedShape.load(faust_dir / "off" / f"{n}.off").original for n in names}
    corr = {n: read_vts(faust_dir / "corres" / f"{n}.vts", shapes[n].n_verts) for n in names}
    rows = np.random.default_rng(0).choice(len(corr[names[0]]), 100, replace=False)

    def mean_error(maps):
        errs = []
        for b in names:
            jobs = [(b, maps[(a, b)], corr[a][rows], corr[b][rows]) for a in names if a != b]
            errs += [100 * float(e.mean()) for e in evaluate_pairs({b: (shapes[b], None)}, jobs)]
        return float(np.mean(errs))

    before, after = mean_error(res.pairwise), mean_error(res.maps)
    # The classical pairwise maps of these four poses are all right (about 1.7); consistency then
    # moves them by a few hundredths (1.74 → 1.79 from k = 50), so it must not cost more than that.
    assert after <= before + 0.1
    assert after < 3.0
    assert res.cycle_error["after"] < 1e-10
