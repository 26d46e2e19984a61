"""Remeshing helpers, and the shipped model's robustness to a triangulation it never saw."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import torchfmap as tfm
from torchfmap.data.remesh import (ground_truth_offset, remesh, remesh_with_correspondence, subdivide,
                                   transfer_correspondence)
from torchfmap.shape import validate_shape


def test_subdivide_keeps_vertices_and_surface(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    t = subdivide(s)
    n_edges = len({tuple(sorted(e)) for f in s.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))})
    assert t.n_verts == s.n_verts + n_edges and t.faces.shape[0] == 4 * s.faces.shape[0]
    np.testing.assert_array_equal(t.verts[: s.n_verts], s.verts)
    validate_shape(t)
    assert t.area() == pytest.approx(s.area(), rel=1e-12)  # flat 1 → 4 split: same piecewise-linear surface
    corr = np.arange(s.n_verts)
    np.testing.assert_array_equal(transfer_correspondence(s, corr, t), corr)
    assert ground_truth_offset(s, corr, t, corr) == 0.0


def test_decimate_makes_a_valid_coarser_mesh(make_bumpy_sphere):
    pytest.importorskip("fast_simplification")
    s = make_bumpy_sphere(4)  # 2562 vertices
    d = remesh(s, "decimate")
    validate_shape(d)
    assert abs(d.faces.shape[0] - s.faces.shape[0] / 2) <= 0.02 * s.faces.shape[0]
    assert d.area() == pytest.approx(s.area(), rel=0.02)
    corr = np.arange(0, s.n_verts, 7)
    new = transfer_correspondence(s, corr, d)
    # Nearest vertex on a mesh with twice the edge area: within about one new edge length.
    edge = np.sqrt(4 * d.area() / (np.sqrt(3) * d.faces.shape[0]))
    assert np.linalg.norm(s.verts[corr] - d.verts[new], axis=1).max() < edge
    ds = remesh(s, "decimate+subdivide")
    validate_shape(ds)
    assert ds.n_verts > s.n_verts


def test_remesh_with_correspondence_carries_the_ground_truth(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    corr = np.arange(0, s.n_verts, 5)
    new, new_corr = remesh_with_correspondence(s, corr, "subdivide")
    assert new.n_verts > s.n_verts and new_corr.dtype == np.int64
    np.testing.assert_array_equal(new_corr, corr)  # subdivision keeps the old vertices first
    with pytest.raises(ValueError, match="unknown remeshing"):
        remesh_with_correspondence(s, corr, "voxel")


def test_remesh_manifold_retries_nearby_face_counts(make_bumpy_sphere, monkeypatch):
    import importlib

    rm = importlib.import_module("torchfmap.data.remesh")  # the package's ``remesh`` is the function
    s, asked = make_bumpy_sphere(2), []

    def flaky(shape, kind, fraction=0.5):
        asked.append(round(fraction, 6))
        if fraction == 0.5 or kind == "subdivide":
            raise tfm.ShapeError(f"{kind} at {fraction}: non-manifold edge")
        return shape

    monkeypatch.setattr(rm, "remesh", flaky)
    assert rm.remesh_manifold(s, "decimate") is s and asked == [0.5, 0.48]
    asked.clear()
    with pytest.raises(tfm.ShapeError, match="subdivide at 0.5"):  # nothing to retry: the first error
        rm.remesh_manifold(s, "subdivide")
    assert asked == [0.5]


def test_remesh_manifold_decimates_faust_021(faust_dir: Path):
    """FAUST_r 021 at exactly half its faces comes out with a non-manifold edge."""
    pytest.importorskip("fast_simplification")
    from torchfmap.data.remesh import remesh_manifold

    s = tfm.load_shape(faust_dir / "off" / "tr_reg_021.off")
    with pytest.raises(tfm.ShapeError):
        remesh(s, "decimate")
    d = remesh_manifold(s, "decimate")
    validate_shape(d)
    assert 0.4 * s.faces.shape[0] < d.faces.shape[0] < 0.6 * s.faces.shape[0]


def test_remesh_rejects_unknown_kind(make_bumpy_sphere):
    with pytest.raises(ValueError, match="unknown remeshing 'voxel'"):
        remesh(make_bumpy_sphere(1), "voxel")


def test_transfer_rejects_out_of_range_correspondence(make_bumpy_sphere):
    s = make_bumpy_sphere(1)
    with pytest.raises(tfm.ShapeError, match="indexes vertex"):
        transfer_correspondence(s, np.array([0, s.n_verts]), s)


@pytest.mark.slow
def test_pretrained_model_is_robust_to_remeshing(faust_dir: Path):
    pytest.importorskip("fast_simplification")
    from torchfmap.eval import evaluate_pairs
    from torchfmap.learned import PRETRAINED_DIR
    from torchfmap.matching import match_with_model

    if not (PRETRAINED_DIR / "faust_r.ckpt").exists():
        pytest.skip("no shipped model in this build")
    names = ("tr_reg_082", "tr_reg_085")
    shapes = [tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in names]
    corrs = [np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in names]
    errors = {}
    for kind in ("original", "decimate"):
        ss = shapes if kind == "original" else [remesh(s, "decimate") for s in shapes]
        cc = corrs if kind == "original" else [transfer_correspondence(s, c, r) for s, c, r in zip(shapes, corrs, ss)]
        p2p = match_with_model(ss[0], ss[1], "pretrained", refine="none").p2p_s2t
        errors[kind] = evaluate_pairs({0: (ss[1], None)}, [(0, p2p, cc[0], cc[1])])[0].mean()
    # The bound: within 1.5x of the error on the original meshes (network alone).
    assert errors["decimate"] <= 1.5 * errors["original"], errors
