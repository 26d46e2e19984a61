"""Loading, saving and validating shapes, with real (bad) files written to disk."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from torchfmap import Shape, ShapeError, load_shape, save_shape, validate_shape

TET_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_off(path, verts, faces):
    lines = ["OFF", f"{len(verts)} {len(faces)} 0"]
    lines += [" ".join(str(x) for x in v) for v in verts]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def scrambled_sphere(make_icosphere, seed=0):
    """An icosphere with shuffled vertex order, odd coordinates and an offset: order must survive I/O."""
    s = make_icosphere(2)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(s.n_verts)
    inv = np.argsort(perm)
    verts = s.verts[perm] * 1.2345678901 + rng.normal(size=3)
    return Shape(verts, inv[s.faces])


def expect_error(path, *fragments, **kwargs):
    with pytest.raises(ShapeError) as info:
        load_shape(path, **kwargs)
    msg = str(info.value)
    assert str(path) in msg, msg
    for frag in fragments:
        assert frag in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("ext, atol", [("off", 1e-9), ("obj", 1e-7)])
def test_mesh_round_trip_keeps_vertex_order(tmp_path, make_icosphere, ext, atol):
    s = scrambled_sphere(make_icosphere)
    p = tmp_path / f"mesh.{ext}"
    save_shape(s, p)
    t = load_shape(p)
    assert t.n_verts == s.n_verts and t.n_faces == s.n_faces
    np.testing.assert_array_equal(t.faces, s.faces)
    np.testing.assert_allclose(t.verts, s.verts, rtol=0, atol=atol)
    assert t.name == "mesh" and t.path == str(p)
    assert not list(tmp_path.glob("*.tmp")), "save_shape left a temporary file"


def test_ply_round_trip_keeps_vertex_order(tmp_path, make_icosphere):
    # trimesh writes PLY vertices as float32: the round trip is exact up to that rounding.
    s = scrambled_sphere(make_icosphere, seed=1)
    p = tmp_path / "mesh.ply"
    save_shape(s, p)
    t = load_shape(p)
    np.testing.assert_array_equal(t.faces, s.faces)
    np.testing.assert_array_equal(t.verts, s.verts.astype(np.float32).astype(np.float64))


def test_save_overwrites_atomically(tmp_path, make_icosphere):
    p = tmp_path / "sub" / "mesh.off"
    s = make_icosphere(1)
    save_shape(s, p)
    s2 = Shape(s.verts * 2.0, s.faces)
    save_shape(s2, p)
    np.testing.assert_allclose(load_shape(p).verts, s2.verts, atol=1e-9)
    assert sorted(x.name for x in p.parent.iterdir()) == ["mesh.off"]


@pytest.mark.parametrize("ext", ["xyz", "ply"])
def test_point_cloud_round_trip(tmp_path, make_icosphere, ext):
    s = scrambled_sphere(make_icosphere, seed=2)
    pc = Shape(s.verts)
    assert pc.is_point_cloud and pc.n_faces == 0
    p = tmp_path / f"cloud.{ext}"
    save_shape(pc, p)
    t = load_shape(p)
    assert t.is_point_cloud
    assert t.n_verts == pc.n_verts
    np.testing.assert_allclose(t.verts, pc.verts, rtol=1e-6, atol=1e-6)


def test_xyz_extra_columns_and_hand_written_ply_cloud(tmp_path):
    p = tmp_path / "cloud.xyz"
    p.write_text("0 0 0 1 1 1\n1 0 0 1 1 1\n0 1 0 1 1 1\n0 0 1 1 1 1\n")  # xyz + normals
    t = load_shape(p)
    np.testing.assert_array_equal(t.verts, TET_V)
    q = tmp_path / "cloud.ply"
    q.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
    )
    t = load_shape(q)
    assert t.faces is None
    np.testing.assert_array_equal(t.verts, TET_V)


def test_shape_casts_and_empty_faces_mean_cloud():
    s = Shape(TET_V.astype(np.float32), np.zeros((0, 3), dtype=np.int32))
    assert s.verts.dtype == np.float64 and s.faces is None and s.is_point_cloud


# ---------------------------------------------------------------------------------------------
# Normalisation


def test_normalize_area_and_center(tmp_path, make_icosphere):
    s = make_icosphere(3)
    shifted = Shape(s.verts * 3.0 + np.array([5.0, -2.0, 1.0]), s.faces)
    p = tmp_path / "s.off"
    save_shape(shifted, p)

    raw = load_shape(p)
    assert raw.area() == pytest.approx(9 * s.area(), rel=1e-8)

    a = raw.normalized(area=True, center=False)
    assert a.area() == pytest.approx(1.0, rel=1e-10)
    # area only: the scaling is about the origin, the centroid moves with it
    assert np.linalg.norm(a.verts.mean(0)) > 0.1

    c = raw.normalized(area=False, center=True)
    cen = (c.face_areas()[:, None] * c.verts[c.faces].mean(1)).sum(0) / c.area()
    np.testing.assert_allclose(cen, 0.0, atol=1e-10)
    assert c.area() == pytest.approx(raw.area(), rel=1e-12)

    both = raw.normalized()
    assert both.area() == pytest.approx(1.0, rel=1e-10)
    cen = (both.face_areas()[:, None] * both.verts[both.faces].mean(1)).sum(0)
    np.testing.assert_allclose(cen, 0.0, atol=1e-10)
    # vertex order and connectivity kept
    np.testing.assert_array_equal(both.faces, raw.faces)
    np.testing.assert_allclose(both.verts, (raw.verts - raw.verts.mean(0)) / np.sqrt(raw.area()), atol=1e-6)


def test_scaled_to_area_scales_about_the_origin(make_bumpy_sphere):
    s = make_bumpy_sphere(1)
    t = s.scaled_to_area(4 * s.area())
    assert t.area() == pytest.approx(4 * s.area(), rel=1e-12)
    np.testing.assert_allclose(t.verts, 2 * s.verts, rtol=1e-12)
    np.testing.assert_array_equal(t.faces, s.faces)
    with pytest.raises(ValueError, match="area must be positive"):
        s.scaled_to_area(0.0)


def test_normalized_point_cloud_is_centered():
    rng = np.random.default_rng(0)
    pc = Shape(rng.normal(size=(200, 3)) + 4.0)
    c = pc.normalized(area=False, center=True)
    np.testing.assert_allclose(c.verts.mean(0), 0.0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Validation: every error, each from a real file


def test_missing_file(tmp_path):
    expect_error(tmp_path / "nope.off", "no such file")


def test_directory_is_not_a_shape(tmp_path):
    d = tmp_path / "dir.off"
    d.mkdir()
    expect_error(d, "directory")


def test_unknown_suffix(tmp_path):
    p = tmp_path / "mesh.abc"
    p.write_text("whatever")
    expect_error(p, "unknown shape format", ".abc")


@pytest.mark.parametrize("ext", ["off", "ply", "obj"])
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"empty.{ext}"
    p.write_bytes(b"")
    expect_error(p, "empty file")


def test_empty_point_cloud(tmp_path):
    p = tmp_path / "empty.xyz"
    p.write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy warns about an empty input
        expect_error(p, "empty file")


@pytest.mark.parametrize("ext", ["off", "ply", "obj"])
def test_unreadable_garbage(tmp_path, ext):
    p = tmp_path / f"garbage.{ext}"
    p.write_bytes(b"lkjasd flkj 2340 ;;\n\x01\x02\xff asdf\nqwerty\n")
    expect_error(p, "unreadable", ext.upper())


def test_unreadable_point_cloud(tmp_path):
    p = tmp_path / "garbage.xyz"
    p.write_text("1 2 3\nfoo bar baz\n")
    expect_error(p, "unreadable point cloud")


def test_nan_coordinates(tmp_path):
    v = TET_V.astype(object)
    v[2, 1] = "nan"
    p = write_off(tmp_path / "nan.off", v, TET_F)
    expect_error(p, "non-finite", "vertex 2")


def test_too_few_vertices(tmp_path):
    p = tmp_path / "two.xyz"
    p.write_text("0 0 0\n1 0 0\n")
    expect_error(p, "at least 3 vertices")


def test_face_index_out_of_range_off(tmp_path):
    p = write_off(tmp_path / "oor.off", TET_V, np.vstack([TET_F[:3], [[1, 2, 7]]]))
    # trimesh's OFF reader refuses it itself; the message still names file and problem
    expect_error(p, "out", "range")


def test_face_index_out_of_range_ply(tmp_path):
    p = tmp_path / "oor.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 9\n"
    )
    msg = expect_error(p, "face 3", "out of range for 4 vertices")
    assert "[1, 2, 9]" in msg


def test_repeated_vertex_in_face(tmp_path):
    p = write_off(tmp_path / "rep.off", TET_V, np.vstack([TET_F, [[0, 1, 1]]]))
    expect_error(p, "repeat a vertex", "face 4")


def test_zero_area_face(tmp_path):
    # vertex 4 lies on edge (0, 1): triangle (0, 4, 1) is degenerate but has three distinct indices
    v = np.vstack([TET_V, [[0.5, 0.0, 0.0]]])
    p = write_off(tmp_path / "zero.off", v, np.vstack([TET_F, [[0, 4, 1]]]))
    expect_error(p, "zero area", "face 4", "[0, 4, 1]")


def test_non_manifold_edge(tmp_path):
    # three triangles on edge (0, 1)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]])
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    p = write_off(tmp_path / "nm.off", v, f)
    expect_error(p, "non-manifold", "edge [0, 1]", "3 faces", "robust")


def test_unreferenced_vertex(tmp_path):
    v = np.vstack([TET_V, [[5.0, 5.0, 5.0]]])
    p = write_off(tmp_path / "unref.off", v, TET_F)
    expect_error(p, "belong to no face", "vertex 4", "1 of 5")


def two_tetrahedra():
    v = np.vstack([TET_V, TET_V + np.array([3.0, 0, 0])])
    f = np.vstack([TET_F, TET_F + 4])
    return v, f


def test_two_connected_components(tmp_path):
    p = write_off(tmp_path / "two.off", *two_tetrahedra())
    expect_error(p, "2 connected components", "allow_components=True")


def test_allow_components_warns(tmp_path):
    p = write_off(tmp_path / "two.off", *two_tetrahedra())
    with pytest.warns(UserWarning, match="2 connected components") as rec:
        s = load_shape(p, allow_components=True)
    assert str(p) in str(rec[0].message)
    assert s.n_verts == 8 and s.n_faces == 8


def test_validate_false_skips_checks(tmp_path):
    p = write_off(tmp_path / "two.off", *two_tetrahedra())
    s = load_shape(p, validate=False)
    assert s.n_verts == 8
    with pytest.raises(ShapeError, match="2 connected components"):
        validate_shape(s)


def test_boundary_edges_only_when_disallowed():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    s = Shape(v, np.array([[0, 1, 2], [1, 3, 2]]), name="quad")
    validate_shape(s)
    with pytest.raises(ShapeError, match="quad: has 4 boundary edges"):
        validate_shape(s, allow_boundary=False)


def test_validate_array_errors_name_the_shape():
    with pytest.raises(ShapeError, match=r"arr: vertices must be \[n, 3\]"):
        validate_shape(Shape(np.zeros((4, 2)), name="arr"))
    with pytest.raises(ShapeError, match="arr: face 0 has vertex index .* out of range for 4 vertices"):
        validate_shape(Shape(TET_V, np.array([[0, 1, -1], [0, 1, 2]]), name="arr"))
    with pytest.raises(ShapeError, match=r"arr: faces must be triangles"):
        validate_shape(Shape(TET_V, np.array([[0, 1, 2, 3]]), name="arr"))


def test_valid_tetrahedron_passes(tmp_path):
    p = write_off(tmp_path / "tet.off", TET_V, TET_F)
    s = load_shape(p)
    assert s.n_verts == 4 and s.n_faces == 4
    assert s.area() == pytest.approx(1.5 + np.sqrt(3) / 2)


def test_faust_file_loads_in_order(faust_dir):
    p = faust_dir / "off" / "tr_reg_000.off"
    s = load_shape(p)
    lines = p.read_text().split("\n")
    n, m = map(int, lines[1].split()[:2])
    assert s.n_verts == n and s.n_faces == m
    first = np.array(lines[2].split(), dtype=np.float64)
    last = np.array(lines[1 + n].split(), dtype=np.float64)
    np.testing.assert_array_equal(s.verts[0], first)
    np.testing.assert_array_equal(s.verts[-1], last)
