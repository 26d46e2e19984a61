"""Reading shape collections in the standard layout, splits, pairs and ground-truth maps."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from torchfmap.data import (
    ShapeDataset,
    articulated_body,
    faust_split,
    ground_truth_map,
    names_in_range,
    pairs,
    read_pairs_file,
    read_vts,
    write_dataset,
)
from torchfmap.shape import save_shape

FAUST_R = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "FAUST_r"
needs_faust = pytest.mark.skipif(not (FAUST_R / "off").is_dir(), reason="FAUST_r not available")


def test_splits_and_pairs():
    assert faust_split("train") == names_in_range("tr_reg_{:03d}", 0, 80)
    assert len(faust_split("train")) == 80 and len(faust_split("test")) == 20
    assert faust_split("test")[0] == "tr_reg_080" and faust_split("test")[-1] == "tr_reg_099"
    assert not set(faust_split("train")) & set(faust_split("test"))
    assert len(faust_split("all")) == 100
    with pytest.raises(ValueError):
        faust_split("val")
    test = faust_split("test")
    assert len(pairs(test)) == 380 and len(pairs(test, ordered=False)) == 190
    assert len(pairs(test, include_self=True)) == 400
    assert ("tr_reg_080", "tr_reg_081") in pairs(test, ordered=False)
    assert ("tr_reg_081", "tr_reg_080") not in pairs(test, ordered=False)


def test_read_pairs_file(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("# comment\na\tb\n\nc.off  d\ne,f\n")
    assert read_pairs_file(p) == [("a", "b"), ("c", "d"), ("e", "f")]
    p.write_text("a b c\n")
    with pytest.raises(ValueError, match=":1:"):
        read_pairs_file(p)


def test_ground_truth_map():
    cx = np.array([0, 2, 4, 4])
    cy = np.array([1, 1, 3, 0])
    gt = ground_truth_map(cx, cy, 5)
    assert np.array_equal(gt.idx_x, cx) and np.array_equal(gt.idx_y, cy)
    assert gt.p2p_yx.tolist() == [4, 0, -1, 4, -1]  # first row wins on Y vertex 1
    with pytest.raises(ValueError):
        ground_truth_map(cx, cy, 3)
    with pytest.raises(ValueError):
        ground_truth_map(cx, cy[:2], 5)


def test_read_vts(tmp_path):
    p = tmp_path / "a.vts"
    p.write_text("1\n3\n2\n")
    assert read_vts(p).tolist() == [0, 2, 1] and read_vts(p).dtype == np.int64
    with pytest.raises(ValueError):
        read_vts(p, n_verts=2)
    p.write_text("0\n1\n")
    with pytest.raises(ValueError, match="1-based"):
        read_vts(p)


def test_same_connectivity_without_corres(tmp_path):
    body = articulated_body(resolution=1)
    for k in range(3):
        save_shape(articulated_body(resolution=1, seed=k, name=f"s{k}"), tmp_path / "off" / f"s{k}.ply")
    with pytest.raises(FileNotFoundError, match="same_connectivity"):
        ShapeDataset(tmp_path)
    ds = ShapeDataset(tmp_path, same_connectivity=True)
    assert len(ds) == 3 and ds.names == ["s0", "s1", "s2"]
    assert np.array_equal(ds[2]["corr"], np.arange(body.n_verts))
    assert ShapeDataset(tmp_path, require_corr=False)[0]["corr"] is None
    # a shape with another vertex count breaks identity ground truth
    save_shape(articulated_body(resolution=2, name="big"), tmp_path / "off" / "big.off")
    ds = ShapeDataset(tmp_path, same_connectivity=True, names=["s0", "big"])
    ds[0]
    with pytest.raises(ValueError, match="vertices"):
        ds["big"]


def test_dataset_selection_and_pair(tmp_path):
    shapes = [articulated_body(resolution=1, seed=k, name=f"tr_reg_{k:03d}") for k in range(4)]
    root = write_dataset(tmp_path, shapes)
    ds = ShapeDataset(root, names=["tr_reg_003", "tr_reg_001"])
    assert ds.names == ["tr_reg_003", "tr_reg_001"] and len(ds) == 2
    assert ds[0]["name"] == "tr_reg_003" and "tr_reg_001" in ds and "tr_reg_000" not in ds
    pr = ds.pair(0, 1)
    assert np.array_equal(pr["gt"].p2p_yx, np.arange(shapes[0].n_verts))
    assert ds.pairs() == [("tr_reg_003", "tr_reg_001"), ("tr_reg_001", "tr_reg_003")]
    assert ds.vertex_count("tr_reg_001") == shapes[1].n_verts
    with pytest.raises(FileNotFoundError):
        ShapeDataset(root, names=["nope"])
    with pytest.raises(FileNotFoundError):
        ShapeDataset(root, split="test")  # no tr_reg_080 here
    with pytest.raises(ValueError):
        ShapeDataset(root, names=["tr_reg_000"], split="train")
    with pytest.raises(KeyError):
        ds["tr_reg_000"]


@needs_faust
def test_faust_r():
    ds = ShapeDataset(FAUST_R)
    assert len(ds) == 100 and ds.names == faust_split("all")
    for name in ds.names:  # all ground truth, checked against the OFF headers (no mesh loading)
        corr = ds.corr(name)
        assert corr.dtype == np.int64 and corr.shape == (5000,)
        assert corr.min() >= 0 and corr.max() < ds.vertex_count(name)
    for name in ("tr_reg_000", "tr_reg_099"):  # loading a few meshes
        item = ds[name]
        assert item["name"] == name
        assert 4990 <= item["shape"].n_verts <= 5010 and item["shape"].faces is not None
        assert item["corr"].max() < item["shape"].n_verts
        assert ds.vertex_count(name) == item["shape"].n_verts
    assert len(ShapeDataset(FAUST_R, split="train")) == 80
    test = ShapeDataset(FAUST_R, split="test")
    assert len(test) == 20 and len(test.pairs()) == 380
    gt = test.pair("tr_reg_080", "tr_reg_081")["gt"]
    assert gt.idx_x.shape == gt.idx_y.shape == (5000,)
    assert (gt.p2p_yx >= 0).sum() == len(np.unique(gt.idx_y))


@needs_faust
def test_faust_r_pairs_file():
    prs = read_pairs_file(FAUST_R / "test_pairs.txt")
    assert len(prs) == 300
    assert prs[0] == ("tr_reg_002", "tr_reg_007")
    names = set(faust_split("all"))
    assert all(a in names and b in names for a, b in prs)
