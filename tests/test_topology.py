"""Persistence, Betti numbers, Reeb graphs and persistence signatures (torchfmap.topology).

Closed forms: Betti numbers of spheres, tori and disks; the critical values of the height on a
sphere (±r) and on a standing torus (±(R + r), ±(R − r)); the Reeb graph of a pair of pants (a
"Y"). Properties: the stability theorem (bottleneck distance ≤ sup-norm change), the Euler
characteristic, invariance of the signatures to renumbering and rigid motion.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchfmap import PreparedShape, Shape
from torchfmap import topology as T


def _capsule(p: np.ndarray, a, b, r: float) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def pants(n: int = 48) -> Shape:
    """A closed genus-0 "pair of pants", z up: a trunk (top at z = 1.2) splitting into two legs
    (feet at z ≈ −0.94), by marching cubes of a union of capsules (~3k vertices)."""
    measure = pytest.importorskip("skimage.measure")
    axes = [np.linspace(-0.8, 0.8, n), np.linspace(-0.5, 0.5, n // 2), np.linspace(-1.1, 1.3, n)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    sdf = np.minimum.reduce([_capsule(grid, [0, 0, 0.2], [0, 0, 0.9], 0.3),
                             _capsule(grid, [0.15, 0, 0.1], [0.4, 0, -0.8], 0.14),
                             _capsule(grid, [-0.15, 0, 0.1], [-0.4, 0, -0.8], 0.14)])
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=[ax[1] - ax[0] for ax in axes])
    return Shape(v + grid[0, 0, 0], f.astype(np.int64), name="pants")


@pytest.fixture(scope="module")
def pants_shape() -> Shape:
    return pants()


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------ Betti numbers
def test_betti_sphere_torus_disk_and_two_spheres(make_icosphere, make_torus):
    sphere = make_icosphere(2)
    assert T.betti_numbers(sphere) == (1, 0, 1)
    assert T.betti_numbers(make_torus()) == (1, 2, 1)
    # A disk: the sphere without the faces around one vertex.
    disk_faces = sphere.faces[~np.any(sphere.faces == 0, axis=1)] - 1
    assert T.betti_numbers((sphere.verts[1:], disk_faces)) == (1, 0, 0)
    assert T.betti_numbers((sphere.verts, disk_faces + 1)) == (2, 0, 0)  # the unused vertex is a component
    two = (np.concatenate([sphere.verts, sphere.verts + 3.0]), np.concatenate([sphere.faces, sphere.faces + sphere.n_verts]))
    assert T.betti_numbers(two) == (2, 0, 2)


def test_essential_classes_give_the_euler_characteristic(make_bumpy_sphere, make_torus):
    rng = np.random.default_rng(0)
    for shape in (make_bumpy_sphere(2), make_torus()):
        pairs = T.persistence(shape, rng.normal(size=shape.n_verts), min_persistence=0.0)
        # Finite pairs cancel in the alternating sum; only the essential classes remain.
        chi = sum((-1) ** d for d, _, death in pairs if math.isinf(death))
        n_edges = len(T._edges(shape.faces))
        assert chi == shape.n_verts - n_edges + shape.n_faces


# --------------------------------------------------------------------------------- closed forms
def test_height_on_a_sphere_has_one_min_and_one_max(make_icosphere):
    r = 1.3
    s = make_icosphere(3, radius=r)
    u = s.verts[5] / np.linalg.norm(s.verts[5])  # an axis through a vertex and its antipode
    pairs = T.persistence(s, s.verts @ u)
    # A linear function on a convex polyhedron has no saddle: one component born at the bottom,
    # the closed surface completed at the top.
    assert [p[0] for p in pairs] == [0, 2]
    assert pairs[0][1] == pytest.approx(-r, abs=1e-12) and math.isinf(pairs[0][2])
    assert pairs[1][1] == pytest.approx(r, abs=1e-12) and math.isinf(pairs[1][2])


def test_standing_torus_births_at_its_critical_values(make_torus):
    R, r = 1.0, 0.35
    s = make_torus(R, r, 48, 24)  # axis z; the height y makes it stand like a wheel
    pairs = T.persistence(s, s.verts[:, 1])
    expected = [(0, -(R + r)), (1, -(R - r)), (1, R - r), (2, R + r)]
    got = sorted((d, b) for d, b, _ in pairs)
    assert len(pairs) == 4 and all(math.isinf(d) for _, _, d in pairs)
    for (dg, bg), (de, be) in zip(got, expected):
        assert dg == de and bg == pytest.approx(be, abs=1e-9)
    # Turned about its axis the critical points fall between vertices: births within a grid step.
    h = (s.verts @ _rotation_z(0.37).T)[:, 1]
    got = sorted((d, b) for d, b, e in T.persistence(s, h, min_persistence=0.05))
    step = (R + r) * (1 - math.cos(math.pi / 48))
    assert [d for d, _ in got] == [0, 1, 1, 2]
    np.testing.assert_allclose([b for _, b in got], [b for _, b in expected], atol=step + 1e-9)


def test_lower_star_values_are_the_max_over_vertices(make_bumpy_sphere):
    s = make_bumpy_sphere(1)
    f = np.random.default_rng(1).normal(size=s.n_verts)
    st = T.lower_star_tree(s, f)
    dims = [0, 0, 0]
    for simplex, value in st.get_simplices():
        dims[len(simplex) - 1] += 1
        assert value == f[simplex].max()
    assert dims == [s.n_verts, len(T._edges(s.faces)), s.n_faces]


# ---------------------------------------------------------------------------------- stability
def test_bottleneck_stability_under_noise(make_bumpy_sphere, make_torus):
    gudhi = pytest.importorskip("gudhi")
    rng = np.random.default_rng(2)
    for shape in (make_bumpy_sphere(3), make_torus()):
        v = shape.verts
        f = np.sin(5 * v[:, 0]) * np.cos(4 * v[:, 1]) + v[:, 2]
        eps = 0.02
        g = f + rng.uniform(-eps, eps, size=len(f))
        pf, pg = T.persistence(shape, f), T.persistence(shape, g)
        assert len(T.diagram(pf, 0)) > 3  # the function has several minima: the test compares something
        for dim in (0, 1, 2):
            d = gudhi.bottleneck_distance(T.diagram(pf, dim), T.diagram(pg, dim))
            assert d <= np.abs(g - f).max() + 1e-12


def test_filters_and_errors(make_torus, make_icosphere):
    s = make_torus()
    h = s.verts[:, 1]
    assert {p[0] for p in T.persistence(s, h, dims=[1])} == {1}
    assert T.persistence(s, torch.as_tensor(h)) == T.persistence(s, h)
    with pytest.raises(ValueError, match="one value per vertex"):
        T.persistence(s, h[:-1])
    with pytest.raises(ValueError, match="NaN"):
        T.persistence(s, np.full(s.n_verts, np.nan))
    with pytest.raises(ValueError, match="point cloud"):
        T.persistence(Shape(s.verts, None), h)
    with pytest.raises(ValueError, match="min_persistence"):
        T.persistence(s, h, min_persistence=-1.0)
    with pytest.raises(ValueError, match="n_levels"):
        T.reeb_graph(s, h, 0)


def test_vertex_persistence_matches_the_diagram(pants_shape):
    s = pants_shape
    h = s.verts[:, 2]
    per_vertex = T.vertex_persistence(s, h)
    finite = [d - b for k, b, d in T.persistence(s, h, dims=[0]) if not math.isinf(d)]
    expected = sorted(finite + [h.max() - h.min()], reverse=True)
    got = np.sort(per_vertex[per_vertex > 0])[::-1]
    np.testing.assert_allclose(got, expected, atol=1e-12)
    # The two feet: the lowest vertex holds the essential class, the other foot dies at the crotch.
    assert per_vertex[np.argmin(h)] == pytest.approx(h.max() - h.min())
    assert len(finite) >= 1 and 0.5 < max(finite) < 1.1
    # Superlevel: the top of the trunk is the only maximum.
    up = T.vertex_persistence(s, h, superlevel=True)
    assert np.argmax(up) == np.argmax(h)


# ------------------------------------------------------------------------------------ Reeb graph
@pytest.mark.parametrize("n_levels", [8, 16, 30])
def test_reeb_graph_of_pants_is_a_y(pants_shape, n_levels):
    s = pants_shape
    h = s.verts[:, 2]
    g = T.reeb_graph(s, h, n_levels)
    assert g.n_components == 1 and g.n_loops == 0
    leaves = g.leaves()
    assert len(leaves) == 3 and len(g.branch_points()) == 1
    top, feet = leaves[np.argmax(g.values[leaves])], np.sort(g.values[leaves])[:2]
    assert g.levels[top] == n_levels - 1 and np.all(feet < h.min() + 2 * (h.max() - h.min()) / n_levels)
    # Every vertex is in exactly one node, in its own interval.
    assert g.sizes.sum() == s.n_verts and np.array_equal(np.bincount(g.node_of_vertex), g.sizes)
    lvl = np.clip(np.searchsorted(g.bin_edges, h, side="right") - 1, 0, n_levels - 1)
    assert np.array_equal(g.levels[g.node_of_vertex], lvl)
    # The branch point is where the legs part (the crotch, z ≈ 0.1 − leg radius).
    assert -0.3 < g.values[g.branch_points()[0]] < 0.3


def test_reeb_graph_of_geodesic_distance_on_pants(pants_shape):
    from torchfmap.eval import GeodesicDistances

    s = pants_shape
    top = int(np.argmax(s.verts[:, 2]))
    d = GeodesicDistances(s, method="heat").from_source(top)
    g = T.reeb_graph(s, d, 12)
    assert g.n_loops == 0 and len(g.leaves()) == 3 and len(g.branch_points()) == 1
    assert g.node_of_vertex[top] in g.leaves()


def test_reeb_graph_of_standing_torus_has_one_loop(make_torus):
    s = make_torus()
    g = T.reeb_graph(s, s.verts[:, 1], 12)
    assert g.n_loops == 1 and len(g.leaves()) == 2 and g.n_components == 1


def test_pruning_removes_small_branches_only(pants_shape):
    s = pants_shape
    # A tiny bump on one leg: a leaf of a few vertices, which pruning merges back.
    h = s.verts[:, 2].copy()
    leg = np.flatnonzero((s.verts[:, 0] > 0.3) & (s.verts[:, 2] < -0.3) & (s.verts[:, 1] > 0.1))
    bump = leg[np.argmax(s.verts[leg, 1])]
    h[bump] = h[bump] + 0.6
    g = T.reeb_graph(s, h, 20)
    p = g.pruned(0.02)
    assert g.n_loops == 0 and len(g.leaves()) == 4 and len(p.leaves()) == 3  # a branch, not a loop
    assert p.sizes.sum() == s.n_verts and np.array_equal(np.bincount(p.node_of_vertex), p.sizes)
    assert p.n_loops == 0 and p.n_components == 1
    np.testing.assert_allclose(p.values, np.bincount(p.node_of_vertex, weights=h) / p.sizes, atol=1e-12)


def test_reeb_graph_of_a_faust_human(faust_dir):
    from torchfmap import load_shape

    s = load_shape(faust_dir / "off" / "tr_reg_000.off")
    h = s.verts[:, 1]  # FAUST: +y up, standing, arms down
    g = T.reeb_graph(s, h, 20).pruned(0.02)
    leaves = g.leaves()
    assert g.n_loops == 0 and len(leaves) == 5  # head, two hands, two feet
    order = leaves[np.argsort(g.values[leaves])]
    assert g.values[order[-1]] > h.max() - 0.1 * np.ptp(h)  # the head
    assert np.all(g.values[order[:2]] < h.min() + 0.1 * np.ptp(h))  # the feet
    assert np.all(np.abs(g.values[order[2:4]] - np.mean(h)) < 0.2 * np.ptp(h))  # the hands, at mid height


# ------------------------------------------------------------------------------------ signatures
@pytest.fixture(scope="module")
def bumpy_prepared(make_bumpy_sphere) -> PreparedShape:
    return PreparedShape(make_bumpy_sphere(3), cache=False)


def _renumbered(shape: Shape, seed: int) -> tuple[Shape, np.ndarray]:
    perm = np.random.default_rng(seed).permutation(shape.n_verts)  # new vertex i is old perm[i]
    inv = np.argsort(perm)
    return Shape(shape.verts[perm], inv[shape.faces]), perm


def test_signatures_invariant_to_renumbering_and_rigid_motion(bumpy_prepared, make_rigid):
    a = bumpy_prepared
    basis = a.basis(60)
    times = torch.tensor([0.002, 0.01, 0.05])
    sig = T.persistence_signature(a, basis, times, n_top=6)
    per_vertex = T.vertex_persistence_signature(a, basis, times)
    assert sig.shape == (18,) and per_vertex.shape == (a.n_verts, 3)
    assert sig[0] > sig[1] > 0  # several maxima (the bumps)
    moved, perm = _renumbered(a.shape, 3)
    R, t = make_rigid(4)
    moved = Shape(moved.verts @ R.T + t, moved.faces)
    b = PreparedShape(moved, cache=False)
    basis_b = b.basis(60)
    torch.testing.assert_close(T.persistence_signature(b, basis_b, times, n_top=6), sig, atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(T.vertex_persistence_signature(b, basis_b, times), per_vertex[perm], atol=1e-7, rtol=1e-6)


def test_signature_is_2eps_stable(bumpy_prepared):
    a = bumpy_prepared
    rng = np.random.default_rng(5)
    noisy = Shape(a.verts + 2e-3 * rng.normal(size=a.verts.shape), a.faces)
    b = PreparedShape(noisy, cache=False, normalize=False)
    times = torch.tensor([0.003, 0.02])
    ba, bb = a.basis(60), b.basis(60)
    from torchfmap.descriptors import hks

    eps = (hks(ba.evals, ba.evecs, times=times) - hks(bb.evals, bb.evecs, times=times)).abs().amax(0)  # [T]
    diff = (T.persistence_signature(a, ba, times, n_top=8) - T.persistence_signature(b, bb, times, n_top=8)).abs()
    assert eps.max() > 0
    assert torch.all(diff.reshape(2, 8) <= 2 * eps[:, None] + 1e-12)


def test_raw_vertex_signature_sits_on_local_maxima(bumpy_prepared):
    a = bumpy_prepared
    basis = a.basis(60)
    times = torch.tensor([0.005])
    raw = T.vertex_persistence_signature(a, basis, times, smooth=False)[:, 0].numpy()
    from torchfmap.descriptors import hks

    h = hks(basis.evals, basis.evecs, times=times)[:, 0].numpy()
    edges = T._edges(a.faces)
    nbr_max = np.full(a.n_verts, -np.inf)
    np.maximum.at(nbr_max, edges[:, 0], h[edges[:, 1]])
    np.maximum.at(nbr_max, edges[:, 1], h[edges[:, 0]])
    on = np.flatnonzero(raw > 0)
    assert len(on) >= 2 and np.all(h[on] >= nbr_max[on])
    assert raw.max() == pytest.approx(h.max() - h.min())
    with pytest.raises(ValueError, match="vertices"):
        T.persistence_signature((a.verts[:-1], a.faces[np.all(a.faces < a.n_verts - 1, axis=1)]), basis)
