"""Meshes as scanners and remeshers give them (several components, duplicate vertices, degenerate
faces, non-manifold edges, point clouds) and landmarks: repaired, matched, and refused when hopeless."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

import torchfmap as tfm
from torchfmap.cli import main
from torchfmap.fmap import solve_fmap, zoomout
from torchfmap.prepared import PreparedShape, landmark_vertices
from torchfmap.shape import Shape, ShapeError, ShapeWarning, clean_shape, save_shape

SMALL = dict(k_init=10, k_final=30)


def bumpy(subdivisions: int = 3) -> Shape:
    """An icosphere with Gaussian bumps: no intrinsic symmetry."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(5, 3))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    r = 1 + sum(a * np.exp(-np.sum((v - c) ** 2, 1) / w**2)
                for c, a, w in zip(centers, [0.5, 0.35, 0.25, 0.4, 0.3], [0.35, 0.5, 0.3, 0.45, 0.25]))
    return Shape(v * r[:, None] * np.array([1.0, 1.3, 0.8]), f, name="bumpy")


def with_pieces(s: Shape, n_pieces: int = 3, seed: int = 0) -> tuple[Shape, int]:
    """``s`` followed by small floating tetrahedra near its surface; returns the shape and ``s.n_verts``."""
    rng = np.random.default_rng(seed)
    tet_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) * 0.05
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    verts, faces = [s.verts], [s.faces]
    for i in range(n_pieces):
        anchor = s.verts[rng.integers(s.n_verts)]
        verts.append(tet_v + anchor * 1.08)
        faces.append(tet_f + s.n_verts + 4 * i)
    return Shape(np.vstack(verts), np.vstack(faces), name=s.name), s.n_verts


def moved_copy(s: Shape, seed: int = 1) -> tuple[Shape, np.ndarray]:
    """A rotated, translated, renumbered copy and ``inv``: source vertex i is copy vertex inv[i]."""
    perm = np.random.default_rng(seed).permutation(s.n_verts)
    inv = np.empty(s.n_verts, dtype=np.int64)
    inv[perm] = np.arange(s.n_verts)
    R = Rotation.random(random_state=seed + 1).as_matrix()
    return Shape((s.verts @ R.T)[perm] + np.array([0.3, -1.0, 2.0]), inv[s.faces], name="moved"), inv


# ------------------------------------------------------------------------------------- clean_shape


def test_small_pieces_are_carried_by_their_nearest_vertex():
    s, n_main = with_pieces(bumpy(), 3)
    c = clean_shape(s)
    assert c.core.n_verts == n_main and c.core.n_faces == bumpy().n_faces
    np.testing.assert_array_equal(c.from_core, np.arange(n_main))  # the main piece keeps its order
    np.testing.assert_array_equal(c.to_core[:n_main], np.arange(n_main))
    near = np.linalg.norm(s.verts[n_main:, None] - s.verts[None, :n_main], axis=2).argmin(1)
    np.testing.assert_array_equal(c.to_core[n_main:], near)
    assert any("4 connected components" in n for n in c.notes), c.notes
    both = clean_shape(s, min_component_area=1e-4)  # every piece above the fraction is kept
    assert both.core.n_verts == s.n_verts


def test_triangle_soup_is_welded_back():
    s = bumpy(2)
    soup = Shape(s.verts[s.faces.ravel()], np.arange(3 * s.n_faces).reshape(-1, 3), name="soup")
    c = clean_shape(soup)
    assert c.core.n_verts == s.n_verts and c.core.n_faces == s.n_faces and not c.non_manifold
    np.testing.assert_allclose(c.core.verts[c.to_core], soup.verts)  # every corner finds its vertex
    assert any("merged" in n for n in c.notes)


def test_duplicates_that_would_glue_a_non_manifold_edge_stay_apart():
    # two tetrahedra sharing an edge position, each with its own vertices: welding would put four
    # faces on that edge, so they stay two pieces and the larger is kept
    tet_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    other = tet_v * np.array([1.0, -2.0, -2.0])  # vertices 0 and 1 coincide with the first tetrahedron's
    s = Shape(np.vstack([tet_v, other]), np.vstack([tet_f, tet_f[:, ::-1] + 4]), name="two")
    c = clean_shape(s)
    assert not c.non_manifold and not any("merged" in n for n in c.notes)
    np.testing.assert_array_equal(c.from_core, np.arange(4, 8))  # the larger tetrahedron


def test_degenerate_and_repeated_faces_are_dropped():
    s = bumpy(2)
    i, j = s.faces[0, :2]
    v = np.vstack([s.verts, (s.verts[i] + s.verts[j]) / 2])  # a vertex on an edge's midpoint
    extra = np.array([[i, j, s.n_verts], [i, i, j], s.faces[3]])  # zero area, repeated index, repeated face
    c = clean_shape(Shape(v, np.vstack([s.faces, extra])))
    assert c.core.n_faces == s.n_faces and c.core.n_verts == s.n_verts
    assert c.to_core[s.n_verts] in (i, j)
    assert any("zero area" in n for n in c.notes) and any("repeated faces" in n for n in c.notes)


def test_non_manifold_edges_switch_to_the_robust_laplacian():
    s = bumpy(2)
    i, j = s.faces[0, :2]
    fin = np.array([[i, j, s.n_verts]])  # a third face on edge (i, j), standing out of the surface
    e = s.verts[j] - s.verts[i]
    v = np.vstack([s.verts, s.verts[i] + 0.5 * e + 0.3 * np.cross(e, s.verts[i])])
    with pytest.warns(ShapeWarning, match="non-manifold edges: robust Laplacian"):
        p = PreparedShape(Shape(v, np.vstack([s.faces, fin]), name="fin"))
    assert p.laplacian == "robust" and p.n_verts == s.n_verts + 1
    evals = p.basis(6).evals
    assert abs(float(evals[0])) < 1e-8 and float(evals[1]) > 1e-3  # one component, a valid spectrum


@pytest.mark.parametrize("bad, fragment", [
    ("nan", "non-finite"), ("range", "out of range"), ("flat", "no face has positive area"),
])
def test_hopeless_input_is_still_one_clear_error(bad, fragment):
    s = bumpy(1)
    v, f = s.verts.copy(), s.faces.copy()
    if bad == "nan":
        v[3, 1] = np.nan
    elif bad == "range":
        f[2, 0] = len(v) + 5
    else:
        v[:, 2] = 0.0
        v[:, 1] = 0.0  # every vertex on a line: every face has zero area
    with pytest.raises(ShapeError, match=fragment):
        PreparedShape(Shape(v, f, name="bad"))


def test_point_cloud_duplicates_are_merged():
    s = bumpy(2)
    cloud = Shape(np.vstack([s.verts, s.verts[:10]]), None, name="cloud")
    c = clean_shape(cloud)
    assert c.core.n_verts == s.n_verts and c.core.faces is None
    np.testing.assert_array_equal(c.to_core[s.n_verts:], np.arange(10))


# ----------------------------------------------------------------------------------------- matching


def test_match_on_meshes_with_floating_pieces_maps_every_vertex():
    src, n_main = with_pieces(bumpy(), 3, seed=0)
    moved, inv = moved_copy(bumpy())
    tgt, _ = with_pieces(moved, 2, seed=5)
    with pytest.warns(ShapeWarning, match="connected components"):
        res = tfm.match(src, tgt, **SMALL)
    assert res.p2p_s2t.shape == (src.n_verts,)
    assert (res.p2p_s2t < moved.n_verts).all()  # onto the target's main piece
    assert np.mean(res.p2p_s2t[:n_main] == inv) > 0.95
    # a piece's vertices follow the nearest main vertex
    near = clean_shape(src).to_core[n_main:]
    np.testing.assert_array_equal(res.p2p_s2t[n_main:], res.p2p_s2t[near])


def test_landmarks_are_checked_and_kept(make_bumpy_sphere):
    s = bumpy()
    moved, inv = moved_copy(s)
    a, b = PreparedShape(s), PreparedShape(moved)
    lm = np.stack([[0, 100, 200, 300], inv[[0, 100, 200, 300]]], 1)
    wrong = lm.copy()
    wrong[:, 1] = np.roll(wrong[:, 1], 1)  # deliberately wrong landmarks must still be obeyed
    res = tfm.match(a, b, landmarks=wrong, **SMALL)
    np.testing.assert_array_equal(res.p2p_s2t[wrong[:, 0]], wrong[:, 1])
    good = tfm.match(a, b, landmarks=lm, **SMALL)
    assert np.mean(good.p2p_s2t == inv) > 0.95
    # Landmarks settle the swaps that several solve sizes are there to escape: one size, unless asked.
    assert tfm.match(a, b, landmarks=lm, k_final=30).scores == {}
    assert set(tfm.match(a, b, landmarks=lm, k_init=(8, 10), k_final=30).scores) == {"k8", "k10"}
    assert set(tfm.match(a, b, k_final=30).scores) == {"k20", "k30"}
    with pytest.raises(ValueError, match="target vertex 9999 is out of range"):
        landmark_vertices([[0, 9999]], a, b)
    with pytest.raises(ValueError, match="source vertex 5 is repeated"):
        landmark_vertices([[5, 1], [5, 2]], a, b)
    with pytest.raises(ValueError, match=r"\[L, 2\]"):
        landmark_vertices([1, 2, 3], a, b)


def test_pointwise_constraints_alone_recover_the_identity(make_bumpy_sphere):
    b = PreparedShape(make_bumpy_sphere(3)).basis(12)
    idx = torch.arange(0, b.evecs.shape[0], 7)
    rows = b.evecs[idx]
    # one uninformative descriptor (constant): the points must carry the map
    a = b.project(torch.ones(b.evecs.shape[0], 1, dtype=torch.float64))
    C = solve_fmap(a, a, b.evals, b.evals, w_lap=1e-6, w_points=100.0, points=(rows, rows))
    assert torch.allclose(C, torch.eye(12, dtype=C.dtype), atol=1e-3)


def test_model_path_holds_landmarks(tmp_cache):
    """With a model, the landmarks are held through its ZoomOut (the network's map does not take them)."""
    from torchfmap.data.synthetic import articulated_body
    from torchfmap.training import FMapModule

    torch.manual_seed(0)
    net = FMapModule(k_eig=24, width=16, n_blocks=2, out_channels=32, k=12, n_soft=200).eval()
    a, b = articulated_body(resolution=1, seed=3), articulated_body(resolution=1, seed=4)
    lm = np.array([[0, 7], [50, 61], [120, 3]])  # arbitrary: they must be obeyed anyway
    res = tfm.match(a, b, model=net, k_final=40, landmarks=lm)
    assert res.method == "model"
    np.testing.assert_array_equal(res.p2p_s2t[lm[:, 0]], lm[:, 1])
    free = tfm.match(a, b, model=net, k_final=40)
    assert not np.array_equal(free.p2p_s2t[lm[:, 0]], lm[:, 1])
    # Landmarks make ZoomOut a model's default refinement (the features' refinement keeps the
    # network's size): its map has ZoomOut's size.
    assert tfm.match(a, b, model=net, landmarks=lm).fmap_t2s.shape[0] > 12
    assert tfm.match(a, b, model=net).fmap_t2s.shape[0] == 12


def test_zoomout_holds_landmarks_with_and_without_samples(make_bumpy_sphere):
    b = PreparedShape(make_bumpy_sphere(3)).basis(20)
    lm_x, lm_y = torch.tensor([3, 50, 400]), torch.tensor([10, 20, 30])
    C0 = torch.eye(8, dtype=torch.float64)
    for samples in (None, (torch.arange(0, 600, 3), torch.arange(1, 600, 3))):
        _, p2p = zoomout(C0, b.evecs, b.evecs, b.mass, 20, 4, samples=samples, landmarks=(lm_x, lm_y), return_p2p=True)
        np.testing.assert_array_equal(p2p[lm_y].numpy(), lm_x.numpy())


# ------------------------------------------------------------------------------------- command line


def test_cli_matches_multi_component_meshes_with_one_warning_line(tmp_path, capsys):
    src, _ = with_pieces(bumpy(), 3)
    tgt, _ = with_pieces(moved_copy(bumpy())[0], 1, seed=3)
    save_shape(src, tmp_path / "a.off")
    save_shape(tgt, tmp_path / "b.off")
    out = tmp_path / "m.txt"
    assert main(["match", str(tmp_path / "a.off"), str(tmp_path / "b.off"), "-o", str(out),
                 "--k-init", "10", "--k-final", "30"]) == 0
    err = capsys.readouterr().err.splitlines()
    warn = [line for line in err if line.startswith("torchfmap: warning:")]
    on_a = [line for line in warn if "a.off" in line]
    assert len(warn) == 2 and len(on_a) == 1 and "4 connected components" in on_a[0], err
    assert len(np.loadtxt(out, dtype=np.int64)) == src.n_verts


@pytest.mark.parametrize("model", [None, "pretrained"])
def test_cli_matches_faceless_ply_point_clouds(tmp_path, capsys, model):
    s = bumpy()
    moved, inv = moved_copy(s)
    for name, shape in (("a", s), ("b", moved)):
        trimesh.PointCloud(shape.verts).export(tmp_path / f"{name}.ply")
    out = tmp_path / "m.txt"
    args = ["--k-init", "10", "--k-final", "30"] if model is None else ["--model", model]
    assert main(["match", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "-o", str(out), *args]) == 0
    p2p = np.loadtxt(out, dtype=np.int64)
    assert p2p.shape == (s.n_verts,)
    # the point-cloud Laplacian is not exactly isometry-invariant: ask for a mostly right map
    d = np.linalg.norm(moved.verts[p2p] - moved.verts[inv], axis=1)
    assert np.median(d) < 0.1, np.median(d)
    capsys.readouterr()


def test_cli_landmarks_file_errors(tmp_path, capsys):
    s = bumpy(2)
    save_shape(s, tmp_path / "a.off")
    save_shape(s, tmp_path / "b.off")
    a, b, out = str(tmp_path / "a.off"), str(tmp_path / "b.off"), str(tmp_path / "m.txt")
    cases = {"1 2\n3\n": ("lm.txt:2", "expected 'i j'"), "1 2\n4 x\n": ("lm.txt:2",),
             "1 2\n7 9999\n": ("lm.txt", "landmark 2", "out of range"), "1 2\n1 3\n": ("lm.txt", "repeated"),
             "# nothing\n": ("no landmarks",)}
    for text, fragments in cases.items():
        (tmp_path / "lm.txt").write_text(text)
        rc = main(["match", a, b, "-o", out, "--landmarks", str(tmp_path / "lm.txt")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("torchfmap: error:"), err
        for frag in fragments:
            assert frag in err[0], err
    (tmp_path / "lm.txt").write_text("0 0\n10 10\n# comment\n20 20\n")
    assert main(["match", a, b, "-o", out, "--landmarks", str(tmp_path / "lm.txt"), "--k-init", "10",
                 "--k-final", "30"]) == 0
    p2p = np.loadtxt(out, dtype=np.int64)
    assert (p2p[[0, 10, 20]] == [0, 10, 20]).all()
    capsys.readouterr()


def test_classical_flips_on_faust_are_fixed_by_five_landmarks(faust_dir):
    from torchfmap.data.datasets import read_vts
    from torchfmap.eval import geodesic_error
    from torchfmap.sampling import farthest_point_sampling

    a, b = (tfm.load_shape(faust_dir / "off" / f"tr_reg_{n}.off") for n in ("081", "093"))
    ca, cb = (read_vts(faust_dir / "corres" / f"tr_reg_{n}.vts") for n in ("081", "093"))
    rows = farthest_point_sampling(a.verts[ca], 5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ShapeWarning)  # FAUST_r is clean: nothing to repair
        res = tfm.match(a, b, landmarks=np.stack([ca[rows], cb[rows]], 1))
    assert 100 * geodesic_error(b, res.p2p_s2t, ca, cb).mean() < 2.5


def test_geodesic_farthest_points_start_at_the_tips_of_an_elongated_shape():
    from torchfmap.sampling import geodesic_farthest_points

    m = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(m.vertices) * np.array([3.0, 1.0, 0.7])
    picked = geodesic_farthest_points(v, np.asarray(m.faces), 4)
    assert len(set(picked.tolist())) == 4
    x = v[picked[:2], 0]
    assert x.min() < -2.8 and x.max() > 2.8  # the two ends of the long axis (|x| ≤ 3) come first
    only = np.arange(0, len(v), 5)
    assert np.isin(geodesic_farthest_points(v, np.asarray(m.faces), 3, candidates=only), only).all()
    with pytest.raises(ValueError, match="n_samples"):
        geodesic_farthest_points(v, np.asarray(m.faces), 0)
