"""Generators of scanner-like inputs (torchfmap.data.scans): the original vertices kept first, the
pieces counted, marching-cubes remeshes closed with ground truth that lies near the surface."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from torchfmap.data.scans import marching_cubes_remesh, scan_like, scan_like_with_info
from torchfmap.shape import Shape, _components, _non_manifold_edges


def blobby(subdivisions: int = 3) -> Shape:
    """An icosphere stretched and bumped (one closed component), about the size of a FAUST body."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    r = 1 + 0.3 * np.exp(-np.sum((v - [0.0, 0.0, 1.0]) ** 2, 1) / 0.2)
    return Shape(v * r[:, None] * np.array([0.25, 0.5, 0.15]), f, name="blobby")


def count_components(s: Shape) -> int:
    return _components(s.n_verts, s.faces)[0]


@pytest.mark.parametrize("n_pieces", [0, 1, 10])
def test_scan_like_keeps_originals_first_and_adds_pieces(n_pieces):
    s = blobby()
    out = scan_like(s, n_pieces=n_pieces, seed=1)
    assert np.array_equal(out.verts[: s.n_verts], s.verts)  # bit for bit, same order
    assert np.array_equal(out.faces[: s.n_faces], s.faces)
    assert count_components(out) == 1 + n_pieces
    assert out.faces.max() < out.n_verts
    assert _non_manifold_edges(out.faces).shape[0] == 0
    if n_pieces:
        assert out.n_verts > s.n_verts


def test_scan_like_pieces_are_small_and_near():
    s = blobby(4)
    info = scan_like_with_info(s, n_pieces=10, seed=2)
    out = info.shape
    assert info.n_original == s.n_verts
    assert np.all(info.piece_of[: s.n_verts] == -1) and set(info.piece_of[s.n_verts:]) == set(range(10))
    scale = np.sqrt(s.area())
    extra = out.verts[s.n_verts:]
    d = np.linalg.norm(extra - s.verts[info.source_vertex[s.n_verts:]], axis=1)
    assert d.max() < 0.2 * scale  # near the surface
    assert extra.shape[0] < 0.25 * s.n_verts  # small
    # deterministic per seed, different across seeds
    assert np.array_equal(scan_like(s, seed=2).verts, out.verts)
    assert not np.array_equal(scan_like(s, seed=3).verts, out.verts)


def test_scan_like_noise_moves_only_slightly():
    s = blobby()
    out = scan_like(s, n_pieces=2, noise=0.1, seed=0)
    edge = np.linalg.norm(s.verts[s.faces[:, 0]] - s.verts[s.faces[:, 1]], axis=1).mean()
    moved = np.linalg.norm(out.verts[: s.n_verts] - s.verts, axis=1)
    assert 0 < moved.mean() < 0.3 * edge


def test_marching_cubes_remesh_closed_two_components():
    pytest.importorskip("skimage")
    pytest.importorskip("fast_simplification")
    s = blobby(4)  # 2562 vertices
    new, nearest = marching_cubes_remesh(s, pitch=0.02, seed=0)
    assert count_components(new) == 2
    assert new.faces.max() < new.n_verts
    edges = np.sort(np.concatenate([new.faces[:, [0, 1]], new.faces[:, [1, 2]], new.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # closed and manifold
    assert 0.7 * s.n_verts < new.n_verts < 1.3 * s.n_verts  # decimated to about the input's count
    assert nearest.shape == (new.n_verts,) and nearest.min() >= 0 and nearest.max() < s.n_verts
    d = np.linalg.norm(new.verts - s.verts[nearest], axis=1)
    labels = _components(new.n_verts, new.faces)[1]
    main = labels == np.bincount(labels).argmax()
    assert d[main].mean() < 0.02 * np.sqrt(s.area())
    # no decimation, no piece: one component, many more vertices
    fine, _ = marching_cubes_remesh(s, pitch=0.02, n_verts=None, extra_piece=False)
    assert count_components(fine) == 1 and fine.n_verts > new.n_verts


def test_topology_counts_genus_and_pinched_vertices():
    from torchfmap.data.scans import topology

    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    top = topology(np.asarray(t.faces))
    assert top["components"] == 1 and top["euler"] == 0 and top["genus"] == 1 and top["pinched"] == 0
    a = trimesh.creation.icosphere(subdivisions=1)
    va, fa = np.asarray(a.vertices), np.asarray(a.faces)
    assert topology(fa) == {"components": 1, "euler": 2, "genus": 0.0, "pinched": 0, "boundary_edges": 0,
                            "non_manifold_edges": 0}
    # two spheres glued at one vertex: one component, a pinched vertex, Euler characteristic 3
    fb = fa + len(va)
    fb[fb == len(va)] = 0
    top = topology(np.vstack([fa, fb]))
    assert top["components"] == 1 and top["pinched"] == 1 and top["euler"] == 3


def test_marching_cubes_remesh_keeps_genus_of_nearly_touching_parts():
    pytest.importorskip("skimage")
    pytest.importorskip("fast_simplification")
    from torchfmap.data.scans import topology

    # a torus whose hole is about two voxels wide: a dilated, smoothed occupancy would close it
    t = trimesh.creation.torus(major_radius=0.5, minor_radius=0.47, major_sections=48, minor_sections=24)
    s = Shape(np.asarray(t.vertices, dtype=np.float64), np.asarray(t.faces, dtype=np.int64), name="torus")
    new, _ = marching_cubes_remesh(s, pitch=0.03, extra_piece=False)
    top = topology(new.faces, new.n_verts)
    assert top["genus"] == 1 and top["pinched"] == 0 and top["components"] == 1
