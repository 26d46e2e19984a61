"""Segmentation, co-segmentation and label transfer (torchfmap.analysis.segmentation)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from conftest import bumpy_sphere, icosphere

from torchfmap import PreparedShape, Shape
from torchfmap.analysis.segmentation import (
    connected_segments,
    cosegment_by_transfer,
    cosegment_joint,
    ground_truth_labels,
    kmeans,
    label_accuracy,
    spectral_segmentation,
    voronoi_regions,
    voronoi_segments,
)
from torchfmap.fmap.convert import pointmap_to_fmap


def revolution(profile, z_max: float, n_rings: int = 60, n_sections: int = 32) -> Shape:
    """A closed surface of revolution about z: radius ``profile(z)`` for ``z`` in ``[-z_max, z_max]``,
    rings at ``z = -z_max cos t`` (denser near the poles), a vertex at each pole. Symmetric under z → −z:
    vertex ``1 + i * n_sections + j`` mirrors ``1 + (n_rings - 1 - i) * n_sections + j``."""
    t = np.linspace(0, np.pi, n_rings + 2)[1:-1]
    z = -z_max * np.cos(t)
    z = 0.5 * (z - z[::-1])  # exactly antisymmetric, so the mesh is exactly mirror symmetric
    a = np.linspace(0, 2 * np.pi, n_sections, endpoint=False)
    r = profile(z)
    ring = np.stack([r[:, None] * np.cos(a), r[:, None] * np.sin(a), np.repeat(z[:, None], n_sections, 1)], -1)
    verts = np.concatenate([[[0, 0, -z_max]], ring.reshape(-1, 3), [[0, 0, z_max]]])
    idx = 1 + np.arange(n_rings * n_sections).reshape(n_rings, n_sections)
    nxt = np.roll(idx, -1, axis=1)
    quads = [np.stack([idx[:-1], nxt[:-1], nxt[1:]], -1), np.stack([idx[:-1], nxt[1:], idx[1:]], -1)]
    top = len(verts) - 1
    faces = np.concatenate([q.reshape(-1, 3) for q in quads]
                           + [np.stack([np.zeros(n_sections, int), nxt[0], idx[0]], 1),
                              np.stack([np.full(n_sections, top), idx[-1], nxt[-1]], 1)])
    return Shape(verts, faces, name="revolution")


def dumbbell() -> Shape:
    """Two unit spheres centred at z = ±1.2 joined by a neck of radius 0.25."""
    return revolution(lambda z: np.sqrt(np.maximum(1 - (np.abs(z) - 1.2) ** 2, 0.25**2)), 2.2)


def capsule(length: float = 6.0, radius: float = 0.5) -> Shape:
    half = length / 2 - radius
    return revolution(lambda z: np.sqrt(np.maximum(radius**2 - np.maximum(np.abs(z) - half, 0) ** 2, 0)),
                      length / 2, n_rings=90, n_sections=16)


def permuted(shape: Shape, seed: int = 0) -> tuple[Shape, np.ndarray]:
    """The same mesh with its vertices shuffled: vertex ``j`` of the result is vertex ``perm[j]``."""
    perm = np.random.default_rng(seed).permutation(shape.n_verts)
    inv = np.argsort(perm)
    return Shape(shape.verts[perm], inv[shape.faces], name="permuted"), perm


# ------------------------------------------------------------------------------ k-means
def test_kmeans_recovers_separated_blobs():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    truth = np.repeat(np.arange(3), 50)
    x = centres[truth] + 0.3 * rng.normal(size=(150, 2))
    labels, found = kmeans(x, 3, seed=0)
    # The same partition up to renaming: each found cluster is exactly one true blob.
    assert all(len(set(truth[labels == c])) == 1 for c in range(3))
    means = np.stack([x[truth == t].mean(0) for t in range(3)])
    for c in range(3):
        np.testing.assert_allclose(found[c], means[truth[labels == c][0]], atol=1e-12)


def test_kmeans_centre_is_weighted_mean():
    x = np.array([[0.0], [1.0], [10.0]])
    labels, centres = kmeans(x, 2, weights=np.array([1.0, 3.0, 1.0]), seed=0)
    assert labels[0] == labels[1] != labels[2]
    assert centres[labels[0], 0] == pytest.approx(0.75)


def test_kmeans_rejects_bad_input():
    with pytest.raises(ValueError, match="n_clusters"):
        kmeans(np.zeros((4, 2)), 5)
    with pytest.raises(ValueError, match="weights"):
        kmeans(np.zeros((4, 2)), 2, weights=-np.ones(4))


# ------------------------------------------------------------------------------ spectral segmentation
def test_dumbbell_splits_at_the_neck():
    s = dumbbell()
    labels = spectral_segmentation(s, 2, cache=False)
    z = s.verts[:, 2]
    assert labels.shape == (s.n_verts,) and set(labels) == {0, 1}
    lo, hi = labels[z < -0.3], labels[z > 0.3]
    assert len(set(lo)) == 1 and len(set(hi)) == 1 and lo[0] != hi[0]


def test_capsule_segments_are_bands_along_the_axis():
    s = capsule()
    labels = spectral_segmentation(s, 3, cache=False)
    z = s.verts[:, 2]
    assert len(set(labels)) == 3
    ranges = sorted((z[labels == c].min(), z[labels == c].max()) for c in range(3))
    # Bands follow one another along z: each ends (up to a ring's width) where the next begins.
    for (_, hi), (lo, _) in itertools.pairwise(ranges):
        assert abs(hi - lo) < 0.2


def test_hks_cannot_tell_mirror_points_apart():
    s = dumbbell()
    n_rings, n_sections = 60, 32
    mirror = np.concatenate([[s.n_verts - 1],
                             1 + np.arange(n_rings * n_sections).reshape(n_rings, n_sections)[::-1].reshape(-1), [0]])
    np.testing.assert_allclose(s.verts[mirror] * [1, 1, -1], s.verts, atol=1e-12)
    labels = spectral_segmentation(s, 2, embedding="hks", k=60, connected=False, cache=False)
    assert np.mean(labels == labels[mirror]) > 0.98
    # Made connected, the cluster holding both bulbs (or both ends) becomes two segments.
    assert len(set(spectral_segmentation(s, 2, embedding="hks", k=60, cache=False))) == 3


def test_spectral_segmentation_rejects_bad_input():
    with pytest.raises(ValueError, match="embedding"):
        spectral_segmentation(icosphere(1), 2, embedding="wks", cache=False)
    with pytest.raises(ValueError, match="n_segments"):
        spectral_segmentation(icosphere(1), 0, cache=False)


def test_connected_segments_merges_islands_and_splits_large_pieces():
    s = icosphere(3)
    z = s.verts[:, 2]
    labels = (z > 0).astype(int)
    island = np.argsort(np.linalg.norm(s.verts - [0, 0, -1], axis=1))[:5]  # 5 vertices at the south pole
    labels[island] = 1
    out = connected_segments(labels, s.faces)
    np.testing.assert_array_equal(out == out[np.argmax(z)], z > 0)
    caps = (np.abs(z) > 0.5).astype(int)  # one label in two far pieces
    out = connected_segments(caps, s.faces)
    assert len(set(out)) == 3 and out[np.argmax(z)] != out[np.argmin(z)]


# ------------------------------------------------------------------------------ Voronoi segments
def test_voronoi_segments_cover_the_shape_and_hold_their_samples():
    s = bumpy_sphere(3)
    labels, samples = voronoi_segments(s.verts, s.faces, 12, return_samples=True)
    assert labels.shape == (s.n_verts,) and set(labels) == set(range(12))
    np.testing.assert_array_equal(labels[samples], np.arange(12))
    # Geodesic Voronoi cells are connected: nothing to split or merge.
    assert len(set(connected_segments(labels, s.faces, min_piece=0.0))) == 12
    exact = voronoi_regions(s.verts, s.faces, samples, method="exact")
    assert np.mean(exact == labels) > 0.97  # the heat method's cells are the exact ones but at borders


def test_voronoi_rejects_bad_samples():
    s = icosphere(1)
    with pytest.raises(ValueError, match="distinct"):
        voronoi_regions(s.verts, s.faces, [0, 0])
    with pytest.raises(ValueError, match="samples"):
        voronoi_regions(s.verts, s.faces, [s.n_verts])


# ------------------------------------------------------------------------------ accuracy
@pytest.fixture(scope="module")
def sphere_pair():
    s = bumpy_sphere(3)
    t, perm = permuted(s)
    S, T = PreparedShape(s, cache=False), PreparedShape(t, cache=False)
    return S, T, perm, voronoi_segments(s.verts, s.faces, 8)


def test_ground_truth_labels_and_accuracy():
    labels_x = np.array([0, 1, 2, 1])
    # Rows: body points 0..3 at X vertices 0..3 and at Y vertices 2, 0, 1, 0 (Y vertex 0 twice: first row wins).
    truth = ground_truth_labels(labels_x, np.arange(4), np.array([2, 0, 1, 0]), 4)
    np.testing.assert_array_equal(truth, [1, 2, 0, -1])
    assert label_accuracy(np.array([1, 2, 9, 5]), truth) == pytest.approx(2 / 3)
    assert label_accuracy(np.array([1, 2, 9, 5]), truth, weights=np.array([1.0, 1, 2, 7])) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no labelled"):
        label_accuracy(np.zeros(2), -np.ones(2))


# ------------------------------------------------------------------------------ co-segmentation
def test_cosegment_by_transfer_pulls_the_reference_labels(sphere_pair):
    S, _, perm, labels = sphere_pair
    out = cosegment_by_transfer(labels, [np.arange(S.n_verts), perm])
    np.testing.assert_array_equal(out[0], labels)
    np.testing.assert_array_equal(out[1], labels[perm])


def test_cosegment_joint_labels_corresponding_points_alike(sphere_pair):
    S, T, perm, _ = sphere_pair
    k = 30
    b0, b1 = S.basis(k), T.basis(k)
    # C: template coefficients → shape coefficients, from the shape → template point map.
    C = pointmap_to_fmap(torch.as_tensor(perm), b0.evecs, b1.evecs, b1.mass)
    lab0, lab1 = cosegment_joint(b0, [b1], [C], 6, faces=[S.faces, T.faces])
    assert len(set(lab0)) == 6
    assert np.mean(lab1 == lab0[perm]) > 0.999
    with pytest.raises(ValueError, match="functional maps"):
        cosegment_joint(b0, [b1], [], 6)


# ------------------------------------------------------------------------------ FAUST_r
def test_faust_label_transfer_is_accurate(faust_dir):
    import torchfmap as tfm
    from torchfmap.data import read_vts

    a, b = "tr_reg_010", "tr_reg_070"  # two people in two poses; the classical map is not flipped
    S, T = (tfm.PreparedShape.load(faust_dir / "off" / f"{n}.off") for n in (a, b))
    labels = voronoi_segments(S.original.verts, S.original.faces, 12)
    truth = ground_truth_labels(labels, read_vts(faust_dir / "corres" / f"{a}.vts"),
                                read_vts(faust_dir / "corres" / f"{b}.vts"), T.n_original)
    res = tfm.match(T, S)
    for via in ("pointmap", "fmap"):
        assert label_accuracy(tfm.transfer(labels, S, T, labels=True, result=res, via=via), truth) > 0.92, via
