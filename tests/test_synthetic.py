"""The generated articulated-body family: topology, shared connectivity, near-isometry, I/O."""
from __future__ import annotations

import numpy as np
import pytest

from torchfmap.data import (
    JOINT_NAMES,
    ShapeDataset,
    articulated_body,
    body_template,
    random_pose,
    remesh_variant,
    shape_family,
    write_dataset,
)
from torchfmap.shape import validate_shape


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _closed_genus0(shape) -> None:
    validate_shape(shape, allow_boundary=False)  # manifold, closed, one component, no degenerate face
    f = shape.faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # consistently oriented: every directed edge once, and its reverse present
    assert len(np.unique(directed, axis=0)) == len(directed)
    keys = set(map(tuple, directed))
    assert all((b, a) in keys for a, b in keys)
    n, m, e = shape.n_verts, shape.n_faces, len(_edges(f))
    assert n - e + m == 2  # genus 0
    v = shape.verts[f]
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    assert volume > 0  # outward normals


@pytest.fixture(scope="module")
def family():
    return shape_family(6, seed=0)


def test_rest_body_is_closed_manifold_genus0():
    body = articulated_body()
    _closed_genus0(body)
    assert 1000 <= body.n_verts <= 3000
    assert abs(np.ptp(body.verts[:, 2]) - 1.0) < 1e-9  # about as tall as FAUST_r


@pytest.mark.parametrize("resolution", [1, 2, 3])
def test_resolutions(resolution):
    body = articulated_body(resolution=resolution, seed=1)
    _closed_genus0(body)


def test_poses_share_connectivity_and_stay_valid(family):
    rest = articulated_body()
    for s in family:
        assert np.array_equal(s.faces, rest.faces)
        assert s.verts.shape == rest.verts.shape
        _closed_genus0(s)
    assert len({s.name for s in family}) == len(family)


def test_bending_is_near_isometric(family):
    rest = articulated_body()
    e = _edges(rest.faces)
    length = lambda s: np.linalg.norm(s.verts[e[:, 0]] - s.verts[e[:, 1]], axis=1)  # noqa: E731
    l0 = length(rest)
    for s in family:
        rel = np.abs(length(s) / l0 - 1)
        assert rel.mean() < 0.05
        assert np.median(rel) < 0.02  # most of the body moves rigidly
        assert abs(s.area() / rest.area() - 1) < 0.05
    # between two posed shapes too
    rel = np.abs(length(family[0]) / length(family[1]) - 1)
    assert rel.mean() < 0.05
    # and the poses really differ
    assert np.abs(family[0].verts - family[1].verts).max() > 0.05


def test_seeds_and_determinism():
    a, b = articulated_body(seed=1), articulated_body(seed=2)
    assert np.abs(a.verts - b.verts).max() > 0.05
    assert np.array_equal(articulated_body(seed=1).verts, a.verts)
    fam3, fam5 = shape_family(3, seed=7), shape_family(5, seed=7)
    for s, t in zip(fam3, fam5):
        assert np.array_equal(s.verts, t.verts)
    assert not np.allclose(shape_family(1, seed=8)[0].verts, fam3[0].verts)
    rest = articulated_body()
    assert np.allclose(articulated_body(np.zeros((len(JOINT_NAMES), 3))).verts, rest.verts)
    assert np.allclose(random_pose(3, amount=0.0), 0.0)
    with pytest.raises(ValueError):
        articulated_body(np.zeros((3, 3)))


def test_skinning_weights():
    tpl = body_template(2)
    assert tpl.weights.shape == (len(tpl.verts), len(JOINT_NAMES))
    assert np.allclose(tpl.weights.sum(1), 1.0) and tpl.weights.min() >= 0
    # every part owns vertices
    assert set(np.argmax(tpl.weights, 1)) == set(range(len(JOINT_NAMES)))


def test_not_left_right_symmetric():
    """Mirroring x -> -x does not map the body onto itself (the ear is on one side only)."""
    from scipy.spatial import cKDTree

    v = articulated_body().verts
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    d, _ = cKDTree(v).query(mirrored)
    assert d.max() > 0.03


def test_global_rotation_is_rigid():
    pose = random_pose(0, global_rotation=True)
    a = articulated_body(pose)
    pose[0] = 0
    b = articulated_body(pose)
    e = _edges(a.faces)
    la = np.linalg.norm(a.verts[e[:, 0]] - a.verts[e[:, 1]], axis=1)
    lb = np.linalg.norm(b.verts[e[:, 0]] - b.verts[e[:, 1]], axis=1)
    assert np.allclose(la, lb)


def test_remesh_variant():
    body = articulated_body(seed=4)
    new, corr = remesh_variant(body, seed=1, flip_fraction=0.1)
    assert np.array_equal(new.verts[corr], body.verts)
    assert np.array_equal(np.sort(corr), np.arange(body.n_verts))
    _closed_genus0(new)
    old = set(map(tuple, np.sort(body.faces, axis=1)))
    back = set(map(tuple, np.sort(np.argsort(corr)[new.faces], axis=1)))
    changed = len(old - back) / len(old)
    assert 0.1 < changed < 0.6  # a different triangulation
    assert abs(new.area() / body.area() - 1) < 0.02
    same, corr0 = remesh_variant(body, seed=2, flip_fraction=0.0)
    assert set(map(tuple, np.sort(np.argsort(corr0)[same.faces], axis=1))) == old


def test_write_dataset_round_trip(tmp_path, family):
    root = write_dataset(tmp_path / "bodies", family, pairs=[(family[0].name, family[1].name)])
    ds = ShapeDataset(root)
    assert ds.names == [s.name for s in family]
    for s in family:
        item = ds[s.name]
        assert np.allclose(item["shape"].verts, s.verts, atol=1e-6)
        assert np.array_equal(item["shape"].faces, s.faces)
        assert np.array_equal(item["corr"], np.arange(s.n_verts))
    assert (root / "corres" / f"{family[0].name}.vts").read_text().split()[0] == "1"  # 1-based


def test_write_dataset_with_remeshed_ground_truth(tmp_path, family):
    shapes, gts = [], []
    for k, s in enumerate(family[:3]):
        new, corr = remesh_variant(s, seed=k, name=f"r_{k}")
        shapes.append(new)
        gts.append(corr)
    root = write_dataset(tmp_path / "remeshed", shapes, gt=gts)
    ds = ShapeDataset(root)
    a, b = ds[0], ds[1]
    # row i is the same body point: the same template vertex, so the rest positions agree
    rest = articulated_body()
    inv_a = np.argsort(gts[0])  # new vertex -> template vertex
    assert np.array_equal(inv_a[a["corr"]], np.arange(rest.n_verts))
    assert np.allclose(a["shape"].verts[a["corr"]], family[0].verts, atol=1e-6)
    assert np.allclose(b["shape"].verts[b["corr"]], family[1].verts, atol=1e-6)
    with pytest.raises(ValueError):
        write_dataset(tmp_path / "bad", [family[0], family[0]])
