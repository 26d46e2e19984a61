"""The classical pipeline: solves, conversions, refinement, transfer, evaluation."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchfmap as tfm
from torchfmap.data.synthetic import articulated_body
from torchfmap.eval import evaluate_pairs, pck_curve
from torchfmap.fmap import (
    adjoint_fmap_to_pointmap, compose, fmap_to_pointmap, icp_refine, invert, knn, pointmap_to_fmap,
    shape_difference_area, solve_fmap, transfer_function, transfer_labels, transfer_labels_p2p, zoomout,
)
from torchfmap.matching import match_shapes


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture(scope="module")
def body():
    return articulated_body(resolution=1)


def _permuted_rotated(shape, seed=0):
    rng = np.random.default_rng(seed)
    perm = rng.permutation(shape.n_verts)  # new vertex j is old vertex perm[j]
    inv = np.argsort(perm)
    verts = shape.verts[perm] @ _rotation(seed).T * 1.7 + np.array([0.3, -2.0, 1.0])
    return tfm.Shape(verts, inv[shape.faces]), inv


def test_knn_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(500, 60, generator=g, dtype=torch.float64), torch.randn(700, 60, generator=g, dtype=torch.float64)
    d, i = knn(q, r, chunk=128, dtype=None)
    ref = torch.cdist(q, r)
    assert torch.equal(i, ref.argmin(1))
    assert torch.allclose(d, ref.min(1).values)
    d3, i3 = knn(q, r, k=3)
    assert torch.equal(i3[:, 0], ref.argmin(1)) and i3.shape == (500, 3)


def test_knn_float32_search_is_exact_at_near_ties():
    """The default float32 search re-ranks its best candidates in float64: references closer
    together than float32 can tell apart are still ranked exactly (up to ties of more than five)."""
    g = torch.Generator().manual_seed(1)
    r = torch.randn(1500, 80, generator=g, dtype=torch.float64)
    r[100] = r[7]  # an exact duplicate
    r[200] = r[9] + 1e-9 * torch.randn(80, generator=g, dtype=torch.float64)  # a float32-level twin
    q = torch.randn(400, 80, generator=g, dtype=torch.float64)
    q[:50] = r[9] + 1e-6 * torch.randn(50, 80, generator=g, dtype=torch.float64)  # nearest: r[9] or r[200]
    q[50:100] = r[7] + 1e-6 * torch.randn(50, 80, generator=g, dtype=torch.float64)
    d, i = knn(q, r, chunk=150)
    exact = torch.cat([((b[:, None, :] - r[None]) ** 2).sum(-1) for b in q.split(50)])  # brute force, no cancellation
    best = exact.min(1).values
    assert torch.equal(exact[torch.arange(len(q)), i], best)  # a nearest one (r[7] and r[100] tie exactly)
    assert torch.allclose(d, best.sqrt(), rtol=1e-12, atol=0)
    assert set(i[:50].tolist()) <= {9, 200} and len(set(i[:50].tolist())) == 2  # both twins win somewhere


def test_permutation_and_rotation_recovered_exactly(body):
    moved, inv = _permuted_rotated(body)
    res = match_shapes(body, moved, k_init=20, k_final=60, cache=False)
    assert res.p2p_s2t.shape == (body.n_verts,)
    assert (res.p2p_s2t == inv).mean() == 1.0


def test_identity_roundtrip_fmap_pointmap(body):
    b = tfm.compute_basis(body, 30, cache=False)
    p2p = torch.arange(body.n_verts)
    C = pointmap_to_fmap(p2p, b.evecs, b.evecs, b.mass)
    assert torch.allclose(C, torch.eye(30, dtype=C.dtype), atol=1e-10)
    assert torch.equal(fmap_to_pointmap(C, b.evecs, b.evecs), p2p)
    assert torch.equal(adjoint_fmap_to_pointmap(C, b.evecs, b.evecs), p2p)
    # unweighted pseudo-inverse path agrees for an exact permutation
    assert torch.allclose(pointmap_to_fmap(p2p, b.evecs, b.evecs), C, atol=1e-8)


def test_solve_identical_descriptors_gives_identity(body):
    b = tfm.compute_basis(body.normalized(), 20, cache=False)
    F = tfm.wks(b.evals, b.evecs, 50)
    A = b.project(F)
    for kw in ({}, {"mask": "difference"}, {"w_dcomm": 0.1, "dcomm_ops": (torch.einsum("nk,nd,nl->dkl", b.evecs, b.mass[:, None] * F[:, ::10], b.evecs),) * 2}):
        C = solve_fmap(A, A, b.evals, b.evals, **kw)
        assert torch.allclose(C, torch.eye(20, dtype=C.dtype), atol=1e-6), kw


def test_solve_rectangular_and_batched(body):
    b = tfm.compute_basis(body, 30, cache=False)
    F = tfm.hks(b.evals, b.evecs, 40)
    ax, ay = b.truncate(30).project(F), b.truncate(20).project(F)
    C = solve_fmap(ax, ay, b.evals, b.evals[:20])
    assert C.shape == (20, 30)
    Cb = solve_fmap(torch.stack([ax, ax]), torch.stack([ay, ay]), torch.stack([b.evals] * 2), torch.stack([b.evals[:20]] * 2))
    assert Cb.shape == (2, 20, 30) and torch.allclose(Cb[1], C)


def test_icp_recovers_rotation_in_spectral_domain(body):
    b = tfm.compute_basis(body, 12, cache=False)
    # A perturbed identity: ICP must snap back to the exact (orthogonal) identity map.
    C0 = torch.eye(12, dtype=torch.float64) + 0.05 * torch.randn(12, 12, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    C = icp_refine(C0, b.evecs, b.evecs)
    assert torch.allclose(C, torch.eye(12, dtype=C.dtype), atol=1e-6)
    assert (fmap_to_pointmap(C, b.evecs, b.evecs) == torch.arange(body.n_verts)).float().mean() > 0.99


def test_zoomout_exact_on_isometric_copy(body):
    moved, inv = _permuted_rotated(body, seed=3)
    X, Y = moved.normalized(), body.normalized()
    bx, by = tfm.compute_basis(X, 60, cache=False), tfm.compute_basis(Y, 60, cache=False)
    C0 = pointmap_to_fmap(torch.as_tensor(inv), bx.evecs[:, :10], by.evecs[:, :10], by.mass)
    C, p2p = zoomout(C0, bx.evecs, by.evecs, by.mass, 60, 5, return_p2p=True)
    assert C.shape == (60, 60)
    assert (p2p.numpy() == inv).mean() == 1.0


def test_algebra_and_transfer(body):
    b = tfm.compute_basis(body, 40, cache=False)
    eye = torch.eye(40, dtype=torch.float64)
    assert torch.allclose(compose(eye, eye), eye) and torch.allclose(invert(eye), eye)
    assert torch.allclose(shape_difference_area(eye), eye)
    f = b.evecs[:, :10] @ torch.randn(10, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(transfer_function(f, eye, b, b), f, atol=1e-10)
    labels = torch.as_tensor((body.verts[:, 2] > np.median(body.verts[:, 2])).astype(np.int64))
    out = transfer_labels(labels, eye, b, b)
    assert (out == labels).float().mean() > 0.9  # band-limited indicators blur only near the cut
    assert torch.equal(transfer_labels_p2p(labels, torch.arange(body.n_verts)), labels)
    with pytest.raises(ValueError, match="compose"):
        compose(torch.zeros(5, 4), torch.zeros(3, 6))


def test_evaluation_zero_for_ground_truth_and_pck(body):
    moved, inv = _permuted_rotated(body, seed=5)
    corr_src = np.arange(body.n_verts)
    errs = evaluate_pairs({0: (moved, None)}, [(0, inv, corr_src, inv), (0, np.roll(inv, 7), corr_src, inv)])
    assert errs[0].max() == 0.0 and errs[1].mean() > 0.01
    t, acc = pck_curve([errs[1]])
    assert acc[0] <= acc[-1] and np.all(np.diff(acc) >= 0)


def test_zoomout_does_not_increase_error_on_faust_pair(faust_dir):
    a, b = "tr_reg_000", "tr_reg_001"
    sa, sb = tfm.load_shape(faust_dir / "off" / f"{a}.off"), tfm.load_shape(faust_dir / "off" / f"{b}.off")
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    init = match_shapes(sa, sb, refine="none")
    zo = match_shapes(sa, sb)
    e0, e1 = (evaluate_pairs({0: (sb, None)}, [(0, r.p2p_s2t, ca, cb)])[0].mean() for r in (init, zo))
    assert e1 <= e0
    assert e1 < 0.03  # a good pair: ZoomOut lands well under 3 (×100)


def test_two_solve_sizes_compete_and_the_more_isometric_map_is_kept(faust_dir):
    """FAUST_r 081 → 082: the size-20 solve swaps the legs and turns the body (error ~40), the
    size-30 one does not; the default solves both and keeps the map with the smaller ‖CᵀC − I‖."""
    a, b = "tr_reg_081", "tr_reg_082"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    rows = np.linspace(0, ca.size - 1, 200).round().astype(np.int64)
    X, Y = tfm.prepare(sb), tfm.prepare(sa)
    one = match_shapes(Y, X, k_init=20)
    both = match_shapes(Y, X)
    assert one.scores == {} and set(both.scores) == {"k20", "k30"}
    assert both.scores["k30"] < both.scores["k20"]
    e_one, e_both = (100 * evaluate_pairs({0: (sb, None)}, [(0, r.p2p_s2t, ca[rows], cb[rows])])[0].mean()
                     for r in (one, both))
    assert e_one > 20 and e_both < 2.5


def test_solve_sizes_are_checked():
    from torchfmap.defaults import init_sizes

    assert init_sizes(20) == (20,) and init_sizes("20,30") == (20, 30) and init_sizes([10, 40]) == (10, 40)
    for bad, what in (("20,x", "sizes such as"), ((20, 20), "twice"), (0, "at least 1"), ((), "at least 1")):
        with pytest.raises(ValueError, match=what):
            init_sizes(bad)
    with pytest.raises(ValueError, match="one k_init"):
        tfm.match(articulated_body(resolution=1), articulated_body(resolution=1), partial=True, k_init=(20, 30))


def test_orthogonality_error_ranks_maps(make_bumpy_sphere):
    """Zero for the identity, small for a near-isometric map, large for a scrambled one; and
    select_pointmap keeps the good candidate."""
    from torchfmap.fmap import orthogonality_error, select_pointmap

    s = make_bumpy_sphere(3)
    b = tfm.compute_basis(s, 30, cache=False)
    n = s.n_verts
    ident = torch.arange(n)
    assert orthogonality_error(ident, b.evecs, b.evecs, b.mass) < 1e-10
    rng = np.random.default_rng(0)
    scrambled = torch.as_tensor(rng.permutation(n))
    # Neighbour jitter: each vertex maps to a random vertex of one of its faces.
    pick = rng.integers(0, 3, size=len(s.faces))
    jitter = ident.clone()
    jitter[torch.as_tensor(s.faces[:, 0])] = torch.as_tensor(s.faces[np.arange(len(s.faces)), pick])
    e_scr = orthogonality_error(scrambled, b.evecs, b.evecs, b.mass)
    e_jit = orthogonality_error(jitter, b.evecs, b.evecs, b.mass)
    assert e_jit < 0.5 < e_scr
    best, scores = select_pointmap([scrambled, jitter, ident], b.evecs, b.evecs, b.mass)
    assert best == 2 and scores[0] > scores[1] > scores[2]
    with pytest.raises(ValueError, match="no candidate"):
        select_pointmap([], b.evecs, b.evecs, b.mass)


def test_descriptor_commutativity_operators_are_the_multiplication_matrices(body):
    from torchfmap.fmap import descriptor_commutativity_operators

    b = tfm.compute_basis(body, 15, cache=False)
    f = torch.stack([torch.full((body.n_verts,), 2.5, dtype=torch.float64), b.evecs[:, 3] ** 2], 1)
    ops = descriptor_commutativity_operators(f, b.evecs, b.mass)
    assert ops.shape == (2, 15, 15)
    torch.testing.assert_close(ops[0], 2.5 * torch.eye(15, dtype=torch.float64), atol=1e-10, rtol=0)  # M-orthonormal basis
    dense = b.evecs.T @ torch.diag(b.mass * f[:, 1]) @ b.evecs
    torch.testing.assert_close(ops[1], dense, atol=1e-12, rtol=0)


def test_orientation_operators_flip_with_the_winding_and_vanish_along_their_descriptor(body):
    from torchfmap.fmap import orientation_operators

    b = tfm.compute_basis(body, 20, cache=False)
    f = b.evecs[:, [2, 5]]  # descriptors that are basis functions
    ops = orientation_operators(body.verts, body.faces, f, b.evecs)
    scale = ops.abs().max()
    assert scale > 1e-3
    # ⟨n × ∇f, ∇f⟩ = 0 on every face: applied to f's own coefficients the operator gives zero
    assert ops[0][:, 2].abs().max() < 1e-10 * scale and ops[1][:, 5].abs().max() < 1e-10 * scale
    torch.testing.assert_close(orientation_operators(body.verts, body.faces, f, b.evecs, reverse=True), -ops)
    # the faces wound the other way: the opposite orientation of the same surface
    flipped = np.ascontiguousarray(body.faces[:, ::-1])
    torch.testing.assert_close(orientation_operators(body.verts, flipped, f, b.evecs), -ops, atol=1e-9 * float(scale), rtol=0)
    # a mirror image keeps the winding: n × ∇f is mirrored with ∇g, and their product stays
    mirrored = body.verts * np.array([-1.0, 1.0, 1.0])
    torch.testing.assert_close(orientation_operators(mirrored, body.faces, f, b.evecs), ops, atol=1e-9 * float(scale), rtol=0)
    rotated = body.verts @ _rotation(3).T + 2.0
    torch.testing.assert_close(orientation_operators(rotated, body.faces, f, b.evecs), ops, atol=1e-9 * float(scale), rtol=0)
