"""Partial shapes and partial functional maps (:mod:`torchfmap.data.partial`, :mod:`torchfmap.fmap.partial`)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from torchfmap import Shape
from torchfmap.data.partial import PartialShape, holes, plane_cut
from torchfmap.descriptors import spectral_descriptors
from torchfmap.fmap import partial as P
from torchfmap.prepared import PreparedShape


def _check_mesh(part: PartialShape, original: Shape) -> None:
    """Exact ground truth, valid re-indexed faces, one component, manifold."""
    s, kept = part.shape, part.kept
    assert kept.dtype == np.int64 and kept.ndim == 1 and kept.size == s.n_verts
    assert np.all(np.diff(kept) > 0) and kept.max() < original.n_verts
    np.testing.assert_array_equal(s.verts, original.verts[kept])  # part vertex i IS original vertex kept[i]
    f = s.faces
    assert f.min() >= 0 and f.max() < s.n_verts
    assert np.unique(f).size == s.n_verts  # no unreferenced vertex
    # Every part face is an original face (re-indexed, same winding).
    orig = {tuple(x) for x in original.faces.tolist()}
    assert all(tuple(x) in orig for x in kept[f].tolist())
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    assert count.max() <= 2  # edge-manifold
    deg = np.bincount(uniq[count == 1].ravel(), minlength=s.n_verts)
    assert set(np.unique(deg)) <= {0, 2}  # vertex-manifold: no pinched vertex
    adj = coo_matrix((np.ones(len(uniq)), (uniq[:, 0], uniq[:, 1])), shape=(s.n_verts,) * 2)
    assert connected_components(adj, directed=False)[0] == 1


def _square(n: int = 24) -> Shape:
    """The unit square [0, 1]², a regular grid of n × n cells, alternating diagonals."""
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[a, b, c], [a, c, d]] if (i + j) % 2 == 0 else [[a, b, d], [b, c, d]]
    return Shape(verts, np.array(faces), name="square")


@pytest.mark.parametrize("fraction", [0.25, 0.4])
def test_plane_cut_area_and_mesh(make_bumpy_sphere, fraction):
    s = make_bumpy_sphere(3)
    part = plane_cut(s, fraction, seed=3)
    removed = 1 - part.shape.area() / s.area()
    assert abs(removed - fraction) < 0.03
    assert part.removed_fraction == pytest.approx(removed)
    _check_mesh(part, s)


def test_plane_cut_given_normal_removes_that_side(make_icosphere):
    s = make_icosphere(3)
    part = plane_cut(s, 0.5, normal=np.array([0.0, 0.0, 1.0]))
    z = s.verts[:, 2]
    removed = np.setdiff1d(np.arange(s.n_verts), part.kept)
    assert z[removed].min() > z[part.kept].min()  # the side the normal points to went
    assert np.median(z[part.kept]) < 0 < np.median(z[removed])
    assert abs(part.removed_fraction - 0.5) < 0.03


def test_holes_area_and_mesh(make_bumpy_sphere):
    s = make_bumpy_sphere(3)
    part = holes(s, 4, 0.2, seed=1)
    assert abs(part.removed_fraction - 0.2) < 0.03
    _check_mesh(part, s)
    e = np.sort(np.concatenate([part.shape.faces[:, [0, 1]], part.shape.faces[:, [1, 2]], part.shape.faces[:, [2, 0]]]), 1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    bnd = uniq[count == 1]
    n_loops = connected_components(coo_matrix((np.ones(len(bnd)), (bnd[:, 0], bnd[:, 1])),
                                              shape=(part.shape.n_verts,) * 2), directed=False)[0]
    n_loops -= part.shape.n_verts - np.unique(bnd).size  # isolated (interior) vertices are not loops
    assert 2 <= n_loops <= 4  # holes, some possibly merged


def test_generators_refuse_bad_fractions(make_icosphere):
    s = make_icosphere(2)
    with pytest.raises(ValueError):
        plane_cut(s, 1.2)
    with pytest.raises(ValueError):
        holes(s, 0, 0.1)


def test_rank_weyl_on_square_and_half():
    """Neumann eigenvalues of [0,1]² are π²(m²+n²), of [0,½]×[0,1] π²(4m²+n²): the part's count
    below the full's k-th eigenvalue, in closed form, against the mesh estimate and Weyl's law."""
    sq = _square(24)
    full = PreparedShape(sq, normalize=False, cache=False)
    half_part = plane_cut(sq, 0.5, normal=np.array([1.0, 0.0, 0.0]))
    half = PreparedShape(half_part.shape, normalize=False, cache=False)
    k = 40
    bf, bh = full.basis(k), half.basis(80)
    ratio = P.area_ratio(bh.mass, bf.mass)
    assert ratio == pytest.approx(0.5, abs=0.01)
    m, n = np.meshgrid(np.arange(40), np.arange(40))
    lam_full = np.sort((np.pi**2 * (m**2 + n**2)).ravel())[:k]
    lam_half = np.pi**2 * (4 * m**2 + n**2)
    exact = int((lam_half <= lam_full[-1] * (1 + 1e-9)).sum())
    est = P.estimate_rank(bh.evals, bf.evals, method="spectrum")
    assert abs(est - exact) <= 2, (est, exact)
    assert P.estimate_rank(bh.evals, bf.evals, ratio, method="weyl") == round(ratio * k) == 20
    # Weyl with its boundary term is what makes the count differ from r·k: still about half.
    assert 0.4 * k <= exact <= 0.65 * k


def test_slant_mask_shape_and_line():
    S = P.slant_mask(10, 20, width=2.0)
    assert S.shape == (10, 20) and S.dtype == torch.float64
    assert float(S[0, 0]) == 0.0 and float(S[5, 10]) == 0.0  # on the line i = j/2
    assert float(S[9, 0]) > 0.99 and float(S[0, 19]) > 0.99
    assert torch.all((S >= 0) & (S < 1))


def test_reference_descriptors_backward_compatible(make_bumpy_sphere):
    b = PreparedShape(make_bumpy_sphere(2), cache=False).basis(30)
    torch.testing.assert_close(spectral_descriptors(b, "wks+hks", 50, 5, reference=b), spectral_descriptors(b, "wks+hks", 50, 5))


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small dense products: with a second thread on a shared 2-core machine they ran ~80× slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def body_match():
    """The synthetic body (2914 vertices) cut by 30 %, matched to itself: (full, part, cut, result, WKS)."""
    from torchfmap.data.synthetic import articulated_body

    s = articulated_body(resolution=2)
    cut = plane_cut(s, 0.3, seed=2)
    X = PreparedShape(s, cache=False)
    Y = PreparedShape(cut.shape, scale=X.scale, cache=False)
    bx, by = X.basis(80), Y.basis(80)
    dy, dx = P.partial_wks(by, bx, first=30, step=3)
    res = P.match_partial(by, bx, dy, dx, stiffness_full=X.operators()[0], verts_part=Y.verts, faces_part=Y.faces,
                          verts_full=X.verts, faces_full=X.faces, k_init=20, k_final=60)
    return X, Y, cut, res, (dx, dy)


def test_match_partial_outputs(body_match):
    X, Y, cut, res, _ = body_match
    assert res.p2p_part2full.dtype == torch.int64 and res.p2p_part2full.shape == (Y.n_verts,)
    assert int(res.p2p_part2full.min()) >= 0 and int(res.p2p_part2full.max()) < X.n_verts
    assert res.fmap.dtype == torch.float64 and res.fmap.shape[1] == 60
    assert res.fmap.shape[0] < 60  # rectangular: fewer part functions than full ones
    assert res.membership.shape == (X.n_verts,) and res.membership.dtype == torch.float64
    assert float(res.membership.min()) >= 0 and float(res.membership.max()) <= 1
    assert res.area_ratio == pytest.approx(1 - cut.removed_fraction, abs=0.01)
    assert res.rank == round(res.area_ratio * 20)


def test_match_partial_near_identity(body_match):
    X, _, cut, res, _ = body_match
    pred = X.verts[res.p2p_part2full.numpy()]
    err = np.linalg.norm(pred - X.verts[cut.kept], axis=1)  # unit-area units
    assert err.mean() < 0.08, err.mean()  # the body is about 1.3 tall at unit area
    assert np.median(err) < 0.03, np.median(err)


def test_membership_covers_kept_region(body_match):
    X, _, cut, res, _ = body_match
    truth = np.zeros(X.n_verts, bool)
    truth[cut.kept] = True
    est = res.membership.numpy() > 0.5
    iou = (est & truth).sum() / (est | truth).sum()
    assert iou > 0.8, iou
    area = float((res.membership * X.basis(1).mass).sum())
    assert area == pytest.approx(res.area_ratio, rel=0.15)


def test_fmap_is_slanted(body_match):
    """The ground-truth partial map and the estimated one concentrate along i ≈ (k_y/k_x) j."""
    _, _, _, res, _ = body_match
    C = res.fmap
    ky, kx = C.shape
    band = P.slant_mask(ky, kx, width=4.0) < 0.5
    share = float((C[band] ** 2).sum() / (C**2).sum())
    assert share > 0.6, share
    # A square-shaped structure would put most of the energy in the part's first rows only.
    assert float((C[ky // 2:] ** 2).sum() / (C**2).sum()) > 0.2


def test_c_step_recovers_ground_truth_map(body_match):
    """With exact features (the full eigenfunctions and their pull-back), the C-step gives the
    ground-truth partial map ``Φ_y⁺ Π Φ_x``, rectangular and slanted."""
    X, Y, cut, _, _ = body_match
    kx = 20
    bx, by = X.basis(80), Y.basis(80)
    ky = P.estimate_rank(by.evals, bx.evals[:kx], P.area_ratio(by.mass, bx.mass))
    feat_x = bx.evecs[:, :40]
    feat_y = feat_x[torch.as_tensor(cut.kept)]
    w = P.boundary_weights(Y.verts, Y.faces, radius=0.1)
    C = P.solve_partial_fmap(bx.evecs[:, :kx], bx.mass, bx.evals[:kx], by.evecs[:, :ky], by.mass, by.evals[:ky],
                             feat_x, feat_y, weights_part=w, w_lap=1e-3, w_slant=1e-3)
    C_gt = by.evecs[:, :ky].T @ (by.mass[:, None] * bx.evecs[torch.as_tensor(cut.kept), :kx])
    assert C.shape == C_gt.shape == (ky, kx) and ky < kx
    assert float(torch.linalg.norm(C - C_gt) / torch.linalg.norm(C_gt)) < 0.35
    band = P.slant_mask(ky, kx, width=4.0) < 0.5
    assert float((C_gt[band] ** 2).sum() / (C_gt**2).sum()) > 0.6  # the ground truth is slanted ...
    assert float((C[band] ** 2).sum() / (C**2).sum()) > 0.6  # ... and so is the solve
    p2p = P.partial_pointmap(C, bx.evecs, by.evecs)
    err = np.linalg.norm(X.verts[p2p.numpy()] - X.verts[cut.kept], axis=1)
    assert np.median(err) < 0.05


def test_shared_grid_descriptors_agree_in_the_interior(body_match):
    """On the full shape's energy grid and normalisation a part's WKS equal the full shape's away
    from the cut; on its own grid they do not."""
    _, Y, cut, _, (dx, dy) = body_match
    by = Y.basis(80)
    own = spectral_descriptors(by, "wks", 100, 1)[:, 30::3]
    interior = P.boundary_weights(Y.verts, Y.faces, radius=0.1, floor=0.0) > 0.99
    truth = dx[torch.as_tensor(cut.kept)]

    def rel(d):
        return float(((d - truth)[interior].norm(dim=1) / truth[interior].norm(dim=1)).median())

    assert rel(dy) < 0.15
    assert rel(own) > 2 * rel(dy)


def test_boundary_weights(make_icosphere):
    s = make_icosphere(3)
    closed = P.boundary_weights(s.verts, s.faces)
    assert torch.all(closed == 1)
    part = plane_cut(s, 0.3, normal=np.array([0.0, 0.0, 1.0]))
    w = P.boundary_weights(part.shape.verts, part.shape.faces, radius=0.2, floor=0.0)
    z = part.shape.verts[:, 2]
    assert float(w[np.argmax(z)]) < 0.05  # the cut is at the top
    assert float(w[np.argmin(z)]) > 0.99


def test_faust_cut_exact_ground_truth(faust_dir):
    from torchfmap.shape import load_shape

    s = load_shape(faust_dir / "off" / "tr_reg_080.off")
    part = plane_cut(s, 0.3, seed=1)
    assert abs(part.removed_fraction - 0.3) < 0.03
    _check_mesh(part, s)
    Y = PreparedShape(part.shape, scale=PreparedShape(s).scale, cache=False)
    assert Y.n_verts == part.shape.n_verts  # preparation keeps the indices the ground truth uses
    assert math.isclose(Y.shape.area(), 1 - part.removed_fraction, rel_tol=1e-6)


def test_command_line_partial_writes_the_full_vertex_of_each_part_vertex(tmp_path, capsys):
    from torchfmap.cli import main
    from torchfmap.data.synthetic import articulated_body
    from torchfmap.shape import save_shape

    s = articulated_body(resolution=2)
    cut = plane_cut(s, 0.3, seed=2)
    save_shape(s, tmp_path / "full.off")
    save_shape(cut.shape, tmp_path / "part.off")
    out = tmp_path / "m.txt"
    args = ["match", str(tmp_path / "part.off"), str(tmp_path / "full.off"), "-o", str(out), "--partial"]
    assert main([*args, "--k-init", "20", "--k-final", "60"]) == 0
    p2p = np.loadtxt(out, dtype=np.int64)
    assert p2p.shape == (cut.shape.n_verts,)
    err = np.linalg.norm(s.verts[p2p] - s.verts[cut.kept], axis=1) / np.sqrt(s.area())
    assert np.median(err) < 0.03, np.median(err)
    assert "estimated region" in capsys.readouterr().out
    for bad, fragment in (("--w-orient", "--w-orient does not apply to partial matching"),
                          ("--landmarks", "landmarks does not apply to partial matching")):
        (tmp_path / "lm.txt").write_text("0 0\n")
        extra = [bad, "1.0"] if bad != "--landmarks" else [bad, str(tmp_path / "lm.txt")]
        assert main([*args, *extra]) == 2
        assert fragment in capsys.readouterr().err
    assert main([*args, "--refine", "icp"]) == 2
    assert "not by ICP" in capsys.readouterr().err


def test_match_partial_option_keeps_the_part_at_the_full_scale():
    import torchfmap as tfm
    from torchfmap.data.synthetic import articulated_body

    s = articulated_body(resolution=2)
    cut = plane_cut(s, 0.3, seed=2)
    res = tfm.match(PreparedShape(cut.shape), s, partial=True, k_init=20, k_final=60)  # re-prepared at s's scale
    assert res.method == "partial" and res.p2p_s2t.shape == (cut.shape.n_verts,)
    assert res.fmap_t2s.shape[1] == 60 and res.fmap_t2s.shape[0] < 60
    assert res.membership.shape == (s.n_verts,)
    err = np.linalg.norm(s.verts[res.p2p_s2t] - s.verts[cut.kept], axis=1) / np.sqrt(s.area())
    assert np.median(err) < 0.03, np.median(err)


def test_fill_holes_closes_a_holed_mesh(make_icosphere):
    from torchfmap.data.partial import boundary_loops, fill_holes
    from torchfmap.shape import _edge_counts

    s = make_icosphere(3)
    part = holes(s, 3, 0.15, seed=0)
    loops = boundary_loops(part.shape.faces)
    assert 1 <= len(loops) <= 3
    assert sum(lp.size for lp in loops) == int((_edge_counts(part.shape.faces)[1] == 1).sum())
    filled = fill_holes(part.shape)
    n = part.shape.n_verts
    assert filled.n_verts == n + len(loops)
    np.testing.assert_array_equal(filled.verts[:n], part.shape.verts)
    counts = _edge_counts(filled.faces)[1]
    assert np.all(counts == 2)  # closed
    assert filled.n_verts - counts.size + filled.faces.shape[0] == 2  # a sphere again
    # Consistent orientation: every directed edge appears once.
    f = filled.faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert np.unique(directed, axis=0).shape[0] == directed.shape[0]
    assert fill_holes(s) is s and boundary_loops(s.faces) == []


def test_fill_holes_refuses_a_point_cloud():
    from torchfmap.data.partial import fill_holes

    with pytest.raises(ValueError, match="point cloud"):
        fill_holes(Shape(np.random.default_rng(0).normal(size=(50, 3)), None))


def test_extra_maps_compete_and_are_named(body_match):
    X, Y, cut, _, (dx, dy) = body_match
    bx, by = X.basis(80), Y.basis(80)
    rng = np.random.default_rng(0)
    junk = rng.integers(0, X.n_verts, Y.n_verts)
    res = P.match_partial(by, bx, dy, dx, stiffness_full=X.operators()[0], verts_part=Y.verts, faces_part=Y.faces,
                          verts_full=X.verts, faces_full=X.faces, k_init=20, k_final=60, candidates=None,
                          extra_maps={"truth": cut.kept, "junk": junk})
    names = [c["name"] for c in res.candidates]
    assert names == ["features", "truth", "junk"]
    scores = {c["name"]: c["score"] for c in res.candidates}
    assert scores["junk"] > scores["truth"]
    kept = [c["name"] for c in res.candidates if c["kept"]]
    assert kept in (["truth"], ["features"])
    err = np.linalg.norm(X.verts[res.p2p_part2full.numpy()] - X.verts[cut.kept], axis=1)
    assert np.median(err) < 0.03
    with pytest.raises(ValueError, match="a full vertex per part vertex"):
        P.match_partial(by, bx, dy, dx, verts_part=Y.verts, faces_part=Y.faces, verts_full=X.verts,
                        faces_full=X.faces, k_init=20, k_final=60, candidates=None, extra_maps={"short": cut.kept[:-1]})


def test_a_given_score_replaces_the_distortion(body_match):
    X, Y, cut, _, (dx, dy) = body_match
    bx, by = X.basis(80), Y.basis(80)
    junk = np.random.default_rng(0).integers(0, X.n_verts, Y.n_verts)
    seen = []

    def prefer_far(p2p):  # a score that ranks the junk map first: the selection must follow it
        seen.append(p2p.dtype)
        return -float(np.linalg.norm(X.verts[p2p] - X.verts[cut.kept], axis=1).mean())

    res = P.match_partial(by, bx, dy, dx, verts_part=Y.verts, faces_part=Y.faces, verts_full=X.verts,
                          faces_full=X.faces, k_init=20, k_final=60, candidates=None, geodesic_iters=0,
                          extra_maps={"truth": cut.kept, "junk": junk}, score=prefer_far)
    assert [c["name"] for c in res.candidates if c["kept"]] == ["junk"]
    assert all(c["distortion"] is None and c["orientation"] is None for c in res.candidates)
    assert len(seen) == 3 and all(d == np.int64 for d in seen)


def test_holed_part_gets_the_filled_candidate():
    import torchfmap as tfm
    from torchfmap.data.synthetic import articulated_body

    s = articulated_body(resolution=2)
    part = holes(s, 4, 0.15, seed=3)
    res = tfm.match(part.shape, s, partial=True, k_init=20, k_final=60)
    assert "filled" in res.scores and "wks" in res.scores
    assert res.method in ("partial", "partial-filled")
    assert (res.method == "partial-filled") == (min(res.scores, key=res.scores.get) == "filled")
    err = np.linalg.norm(s.verts[res.p2p_s2t] - s.verts[part.kept], axis=1) / np.sqrt(s.area())
    assert np.median(err) < 0.03, np.median(err)


def test_only_a_part_covering_most_of_the_shape_is_scored_as_filled(monkeypatch):
    """A holed part covering most of the full shape is scored as a whole-shape map once filled; a
    smaller part with several loops (a cut through both legs) keeps the metric distortion, and
    its filled candidate still competes."""
    import torchfmap as tfm
    import torchfmap.matching as M
    from torchfmap.data.synthetic import articulated_body

    calls = []
    real = M._filled_score
    monkeypatch.setattr(M, "_filled_score", lambda *a: calls.append(a) or real(*a))
    s = articulated_body(resolution=2)
    for fraction, scored_filled in ((0.15, True), (0.35, False)):
        part = holes(s, 4, fraction, seed=3)
        calls.clear()
        res = tfm.match(part.shape, s, partial=True, k_init=20, k_final=60)
        assert "filled" in res.scores
        assert bool(calls) == scored_filled, (fraction, 1 - part.removed_fraction)


def test_filled_score_ranks_the_true_map_of_a_holed_part_first():
    """A holed part's candidates are scored as whole-shape maps of the part with its holes filled."""
    from torchfmap.data.partial import boundary_loops, fill_holes
    from torchfmap.data.synthetic import articulated_body
    from torchfmap.matching import _filled_score
    from torchfmap.prepared import PreparedShape

    s = articulated_body(resolution=2)
    part = holes(s, 4, 0.15, seed=3)
    X = PreparedShape(s, cache=False)
    filled = PreparedShape(fill_holes(part.shape), cache=False)
    score = _filled_score(filled, X, [lp[0] for lp in boundary_loops(part.shape.faces)])
    truth = np.asarray(part.kept, dtype=np.int64)
    shuffled = truth.copy()
    shuffled[: truth.size // 3] = np.random.default_rng(1).permutation(truth[: truth.size // 3])
    assert score(truth) < 0.7 * score(shuffled)  # measured 0.34 against 0.62


def test_boundary_loops_refuses_a_pinched_boundary():
    from torchfmap.data.partial import boundary_loops

    fan = np.array([[0, 1, 2], [0, 3, 4]])  # two triangles meeting at vertex 0 only
    with pytest.raises(ValueError, match="pinches"):
        boundary_loops(fan)
    loops = boundary_loops(np.array([[0, 1, 2]]))
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2]


def test_point_cloud_part_completes_without_the_filled_candidate():
    import torchfmap as tfm
    from torchfmap.data.synthetic import articulated_body

    s = articulated_body(resolution=2)
    part = holes(s, 4, 0.15, seed=3)
    res = tfm.match(Shape(part.shape.verts, None), s, partial=True, k_init=20, k_final=60)
    assert res.p2p_s2t.shape == (part.shape.n_verts,) and "filled" not in (res.scores or {})


def test_feature_disagreement_is_one_for_the_nearest_map_and_grows_off_it():
    rng = np.random.default_rng(3)
    fx = torch.tensor(rng.normal(size=(300, 8)))
    truth = torch.tensor(rng.permutation(300)[:120])
    fy = fx[truth] + 1e-3 * torch.tensor(rng.normal(size=(120, 8)))
    nearest = P.nearest_feature_distances(fy, fx, chunk=7)  # chunks must not change it
    assert torch.allclose(nearest, torch.cdist(fy, fx).min(dim=1).values)
    assert P.feature_disagreement(truth, fy, fx) == pytest.approx(1.0, abs=1e-9)
    assert P.feature_disagreement(truth.numpy(), fy, fx, nearest=nearest) == pytest.approx(1.0, abs=1e-9)
    wrong = truth.clone()
    wrong[:12] = torch.tensor(rng.integers(0, 300, 12))  # a tenth of the part sent astray
    assert 10 < P.feature_disagreement(wrong, fy, fx) < P.feature_disagreement(torch.roll(truth, 1), fy, fx)


def test_agreement_multiplies_each_candidates_score(body_match):
    """The features of a network that knows the map (here the full shape's positions, read through
    the true map with a little noise) leave the true map's score as it is and multiply a wrong
    map's: the selection follows them."""
    X, Y, cut, _, (dx, dy) = body_match
    bx, by = X.basis(80), Y.basis(80)
    rng = np.random.default_rng(0)
    junk = rng.integers(0, X.n_verts, Y.n_verts)
    fx = torch.as_tensor(X.verts)
    fy = fx[torch.as_tensor(cut.kept)] + 1e-4 * torch.as_tensor(rng.normal(size=(Y.n_verts, 3)))
    args = dict(verts_part=Y.verts, faces_part=Y.faces, verts_full=X.verts, faces_full=X.faces, k_init=20,
                k_final=60, candidates=None, geodesic_iters=0, extra_maps={"truth": cut.kept, "junk": junk})
    plain = {c["name"]: c for c in P.match_partial(by, bx, dy, dx, **args).candidates}
    res = P.match_partial(by, bx, dy, dx, agreement=(fy, fx), **args)
    for c in res.candidates:
        assert c["score"] == pytest.approx(plain[c["name"]]["score"] * c["disagreement"], rel=1e-9)
    ratios = {c["name"]: c["disagreement"] for c in res.candidates}
    assert ratios["truth"] == pytest.approx(1.0, abs=1e-9) and ratios["junk"] > 100
    assert [c["name"] for c in res.candidates if c["kept"]] == ["truth"]
    assert all(c["disagreement"] is None for c in plain.values())
