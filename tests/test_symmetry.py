"""Intrinsic symmetry, asymmetry and flip detection (torchfmap.symmetry).

The test shape is an icosphere stretched and bent so that its only reflection is x → −x: an
icosphere's vertex set is mirror-symmetric about each coordinate plane, the bends below keep that
property for x and break it for y and z (and the point inversion), so the mirror map is known
exactly (vertex i ↔ the vertex at its reflected position).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from torchfmap import Shape
from torchfmap.eval import GeodesicDistances
from torchfmap.prepared import PreparedShape
from torchfmap.symmetry import asymmetry, flip_check, orientation_score, symmetry_map

K_FINAL = 40
BUMP_CENTER = np.array([0.894, 0.0, 0.447])  # on the unit sphere, on the x > 0 side


def _sym_shape(stretch=(1.0, 0.55, 0.4), bump: float = 0.0, name: str = "ell") -> Shape:
    m = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(m.vertices, dtype=np.float64)
    x, y, z = v.T
    out = np.stack([stretch[0] * x, stretch[1] * y + 0.25 * z**2, stretch[2] * z + 0.2 * y**2 + 0.1 * y], 1)
    if bump:
        out = out * (1 + bump * np.exp(-((v - BUMP_CENTER) ** 2).sum(1) / 0.05))[:, None]
    return Shape(out, np.asarray(m.faces, dtype=np.int64), name)


@pytest.fixture(scope="module")
def shape() -> PreparedShape:
    return PreparedShape(_sym_shape(), cache=False)


@pytest.fixture(scope="module")
def mirror(shape) -> np.ndarray:
    v = shape.original.verts
    d, idx = cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))
    assert d.max() < 1e-9  # the mesh is exactly mirror-symmetric
    return idx


@pytest.fixture(scope="module")
def result(shape):
    return symmetry_map(shape, k_final=K_FINAL)


@pytest.fixture(scope="module")
def geo(shape) -> GeodesicDistances:
    return GeodesicDistances(shape.shape, "heat", memo=True)


def test_symmetry_is_the_mirror(result, mirror, shape, geo):
    n = shape.n_verts
    assert result.p2p.shape == (n,) and result.p2p.dtype == np.int64
    assert result.fmap.shape == (K_FINAL, K_FINAL)
    # Close to the known extrinsic mirror, in geodesic distance (unit-area shape).
    d_self = np.array([geo.from_source(i)[result.p2p[i]] for i in range(0, n, 7)])  # d(x, s(x))
    d_mirror = np.array([geo.from_source(int(mirror[i]))[result.p2p[i]] for i in range(0, n, 7)])
    assert d_mirror.mean() < 0.02
    # Not the identity: x and s(x) are far apart on average, and only the symmetry plane is fixed.
    assert d_self.mean() > 0.2
    assert result.fixed_fraction < 0.15


def test_symmetry_is_an_involution_and_an_isometry(result, shape, geo):
    s, n = result.p2p, shape.n_verts
    ss = np.array([geo.from_source(i)[s[s[i]]] for i in range(0, n, 7)])
    assert ss.mean() < 0.01
    assert result.involution_fraction > 0.95
    a = shape.samples(20)
    d = np.stack([geo.from_source(int(i))[a] for i in a])
    ds = np.stack([geo.from_source(int(s[i]))[s[a]] for i in a])
    assert np.abs(d - ds).mean() < 0.01


def test_orientation_reversing_map(result, shape, mirror):
    # The mirror reverses orientation, the identity keeps it.
    assert orientation_score(result.p2p, shape, shape) < 0.1
    assert orientation_score(mirror, shape, shape) < 0.05
    assert orientation_score(np.arange(shape.n_verts), shape, shape) > 0.95


def test_asymmetry_zero_on_symmetric_and_larger_at_a_bump(result, shape):
    assert result.asymmetry.shape == (shape.n_verts,)
    assert result.asymmetry.mean() < 1e-3
    bumped = PreparedShape(_sym_shape(bump=0.3, name="bumped"), cache=False)
    rb = symmetry_map(bumped, k_init=10, k_final=K_FINAL)
    sphere = np.asarray(trimesh.creation.icosphere(subdivisions=3).vertices)
    near = np.minimum(np.linalg.norm(sphere - BUMP_CENTER, axis=1),
                      np.linalg.norm(sphere - BUMP_CENTER * [-1, 1, 1], axis=1)) < 0.3
    far = np.minimum(np.linalg.norm(sphere - BUMP_CENTER, axis=1),
                     np.linalg.norm(sphere - BUMP_CENTER * [-1, 1, 1], axis=1)) > 1.2
    assert rb.asymmetry.mean() > 10 * max(result.asymmetry.mean(), 1e-4)
    assert rb.asymmetry[near].mean() > 1.5 * rb.asymmetry[far].mean()
    # The stand-alone function agrees with the one symmetry_map returns.
    np.testing.assert_allclose(asymmetry(bumped, rb.p2p), rb.asymmetry, rtol=1e-6, atol=1e-9)


def test_flip_check_detects_a_flipped_map(shape, mirror):
    # A symmetric, non-rigidly deformed copy with the same connectivity: the identity is correct.
    target = PreparedShape(_sym_shape(stretch=(1.2, 0.5, 0.45), name="target"), cache=False)
    correct = np.arange(shape.n_verts)
    ok = flip_check(correct, shape, target, target_symmetry=mirror)
    assert not ok.flipped and ok.score > 0.9 and ok.flipped_score < 0.1
    np.testing.assert_array_equal(ok.corrected, correct)
    flipped = mirror[correct]
    rep = flip_check(flipped, shape, target, k_final=K_FINAL, k_init=10)  # the target's symmetry computed
    assert rep.flipped and rep.score < 0.1 and rep.flipped_score > 0.9
    assert np.mean(rep.corrected == correct) > 0.95


def test_point_cloud_refused():
    pc = Shape(_sym_shape().verts, None, "cloud")
    with pytest.raises(ValueError, match="point cloud"):
        symmetry_map(pc)
    with pytest.raises(ValueError, match="point cloud"):
        orientation_score(np.arange(pc.n_verts), pc, pc)


def test_bad_arguments(shape):
    with pytest.raises(ValueError, match="k_init"):
        symmetry_map(shape, k_init=50, k_final=K_FINAL)
    with pytest.raises(ValueError, match="shape"):
        orientation_score(np.arange(3), shape, shape)


def test_faust_symmetry(faust_dir):
    """One FAUST_r shape against its ground-truth symmetry (heat geodesics, one solve size, quick)."""
    from torchfmap.data.datasets import read_vts
    from torchfmap.eval import geodesic_error

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        X = PreparedShape.load(faust_dir / "off" / "tr_reg_000.off")
        r = symmetry_map(X, k_init=10, k_final=60, compute_asymmetry=False)
    vts = read_vts(faust_dir / "corres" / "tr_reg_000.vts")
    sym = read_vts(faust_dir / "corres" / "tr_reg_000.sym.vts")
    err = geodesic_error(X.original, r.p2p, vts[::10], sym[::10], method="heat")
    assert err.mean() < 0.05
    assert r.fixed_fraction < 0.1


def test_results_are_indexed_by_the_vertices_as_given(mirror):
    """A vertex in no face is dropped by the cleaning: results still have one entry per vertex given."""
    s = _sym_shape()
    shifted = Shape(np.vstack([[[0.0, 0.0, 0.0]], s.verts]), s.faces + 1, "extra")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        X = PreparedShape(shifted, cache=False)
        r = symmetry_map(X, k_init=10, k_final=K_FINAL)
    assert r.p2p.shape == (s.n_verts + 1,) and r.asymmetry.shape == (s.n_verts + 1,)
    assert np.mean(r.p2p[1:] == mirror + 1) > 0.99
    assert orientation_score(r.p2p, X, X) < 0.05
