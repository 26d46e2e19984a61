"""Transfer of labels, functions, colours and texture coordinates (``torchfmap.transfer`` and ``torchfmap transfer``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from torchfmap import PreparedShape, Shape
from torchfmap.cli import CLIError, main, read_values_file
from torchfmap.fmap import pointmap_to_fmap
from torchfmap.shape import save_shape
from torchfmap.transfers import push_forward, transfer


@pytest.fixture(scope="module")
def pair(make_bumpy_sphere, make_rigid):
    """(source, target, p2p_s2t): the target is a rigidly moved, renumbered copy of the source."""
    src = make_bumpy_sphere(3, seed=4, amplitude=0.3)
    n = src.n_verts
    perm = np.random.default_rng(1).permutation(n)  # target vertex j is source vertex perm[j]
    inv = np.empty(n, dtype=np.int64)
    inv[perm] = np.arange(n)  # source vertex i is target vertex inv[i]
    R, t = make_rigid(3)
    tgt = Shape((src.verts @ R.T + t)[perm], inv[src.faces], name="moved")
    return src, tgt, inv


def height_labels(shape: Shape, n: int = 4) -> np.ndarray:
    """Bands of the first coordinate, labelled with spread-out ids (7, 17, 27, ...)."""
    x = shape.verts[:, 0]
    return 7 + 10 * np.minimum((n * (x - x.min()) / np.ptp(x)).astype(np.int64), n - 1)


def test_push_forward_votes_by_weight_averages_and_fills_unreached_vertices():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    p2p_s2t = np.array([0, 0, 0, 3])  # target vertices 1 and 2 have no preimage
    w = np.array([5.0, 1, 1, 1])
    assert push_forward(np.array([4, 9, 9, 2]), p2p_s2t, verts, weights=w, labels=True).tolist() == [4, 4, 2, 2]
    assert push_forward(np.array([4, 9, 9, 2]), p2p_s2t, verts, labels=True).tolist() == [9, 9, 2, 2]
    f = push_forward(np.array([[1.0], [2.0], [6.0], [-1.0]]), p2p_s2t, verts, weights=w)
    assert np.allclose(f[:, 0], [13 / 7, 13 / 7, -1, -1])
    with pytest.raises(ValueError, match="indices must lie"):
        push_forward(np.zeros(2), np.array([0, 4]), verts)


def _inverse(inv: np.ndarray) -> np.ndarray:
    perm = np.empty_like(inv)
    perm[inv] = np.arange(len(inv))
    return perm


def test_transfer_through_a_given_permutation(pair):
    src, tgt, inv = pair
    S, T = PreparedShape(src), PreparedShape(tgt)
    perm = _inverse(inv)
    labels = height_labels(src)
    out = transfer(labels, S, T, labels=True, map_s2t=inv, via="pointmap")
    assert out.dtype == labels.dtype and np.array_equal(out, labels[perm])
    f = np.stack([np.sin(3 * src.verts[:, 0]), src.verts[:, 1] ** 2], 1)
    assert np.allclose(transfer(f, S, T, map_s2t=inv), f[perm])
    # Through the functional map: smooth functions come back to basis accuracy, labels but for the
    # band boundaries, with the ids kept.
    fm = transfer(f, S, T, map_s2t=inv, via="fmap", k=60)
    assert np.abs(fm - f[perm]).max() < 0.05 * np.abs(f).max()
    lm = transfer(labels, S, T, labels=True, map_s2t=inv, via="fmap", k=60)
    assert set(np.unique(lm)) == set(np.unique(labels))
    assert (lm == labels[perm]).mean() > 0.95
    # A smaller block of the map blurs the boundaries more.
    assert (transfer(labels, S, T, labels=True, map_s2t=inv, via="fmap", k=10) == labels[perm]).mean() < \
        (lm == labels[perm]).mean()
    # The same map given the other way, or as its functional map, carries the same values.
    assert np.array_equal(transfer(labels, S, T, labels=True, map_t2s=perm), labels[perm])
    ft = transfer(f, S, T, map_t2s=perm, via="fmap", k=60)
    assert np.allclose(ft, fm, atol=1e-8)
    bs, bt = S.basis(60, dtype=torch.float64), T.basis(60, dtype=torch.float64)
    C_st = pointmap_to_fmap(torch.as_tensor(perm), bs.evecs, bt.evecs, bt.mass)
    assert np.allclose(transfer(f, S, T, fmap_s2t=C_st, via="fmap"), ft, atol=1e-8)
    with pytest.raises(ValueError, match="give one map, not map_s2t and map_t2s"):
        transfer(f, S, T, map_s2t=inv, map_t2s=perm)


def test_transfer_computes_the_map(pair):
    src, tgt, inv = pair
    S, T = PreparedShape(src), PreparedShape(tgt)
    perm = _inverse(inv)
    labels = height_labels(src)
    for via in ("pointmap", "fmap"):
        out = transfer(labels, S, T, labels=True, via=via, k_init=10, k_final=30)
        assert (out == labels[perm]).mean() > 0.95, via


def test_transfer_refuses_bad_input(pair):
    src, tgt, inv = pair
    S, T = PreparedShape(src), PreparedShape(tgt)
    with pytest.raises(ValueError, match=r"one row per source vertex"):
        transfer(np.zeros(5), S, T, map_s2t=inv)
    bad = np.zeros(src.n_verts)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="not finite.*vertex 3"):
        transfer(bad, S, T, map_s2t=inv)
    with pytest.raises(ValueError, match="integer"):
        transfer(np.zeros(src.n_verts), S, T, labels=True, map_s2t=inv)
    with pytest.raises(ValueError, match="option w_desc applies to a computed map, not to a given one"):
        transfer(np.zeros(src.n_verts), S, T, map_s2t=inv, w_desc=1.0)
    with pytest.raises(ValueError, match="unknown via"):
        transfer(np.zeros(src.n_verts), S, T, map_s2t=inv, via="nearest")


def test_read_values_file(tmp_path):
    p = tmp_path / "v.txt"
    p.write_text("# header\n1 2\n3 4\n\n5 6\n")
    assert read_values_file(p, 3).tolist() == [[1, 2], [3, 4], [5, 6]]
    with pytest.raises(CLIError, match="has 3 rows but the source has 4"):
        read_values_file(p, 4)
    p.write_text("1 2\n3\n")
    with pytest.raises(CLIError, match=r"v.txt:2: has 1 columns but line 1"):
        read_values_file(p, 2)
    p.write_text("1\nnan\n")
    with pytest.raises(CLIError, match=r"v.txt:2: not a finite"):
        read_values_file(p, 2)
    p.write_text("1\n2.5\n")
    with pytest.raises(CLIError, match=r"v.txt:2: expected an integer label"):
        read_values_file(p, 2, labels=True)


# ------------------------------------------------------------------------------------------ command line


@pytest.fixture(scope="module")
def pair_files(pair, tmp_path_factory):
    src, tgt, inv = pair
    d = tmp_path_factory.mktemp("transfer")
    save_shape(src, d / "source.off")
    save_shape(tgt, d / "target.off")
    np.savetxt(d / "map.txt", inv, fmt="%d")
    np.savetxt(d / "labels.txt", height_labels(src), fmt="%d")
    return d, _inverse(inv)


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_transfer_labels_with_a_map(pair_files, pair, tmp_path, capsys):
    d, perm = pair_files
    out = tmp_path / "out.txt"
    rc, stdout, err = run(capsys, "transfer", d / "source.off", d / "target.off", "--labels", d / "labels.txt",
                          "--map", d / "map.txt", "-o", out)
    assert rc == 0, err
    got = np.loadtxt(out, dtype=np.int64)
    assert got.shape == (pair[1].n_verts,)
    assert np.array_equal(got, height_labels(pair[0])[perm])
    assert "via pointmap" in stdout


def test_cli_transfer_labels_computed_map_via_fmap(pair_files, pair, tmp_path, capsys):
    d, perm = pair_files
    out = tmp_path / "out.txt"
    rc, _, err = run(capsys, "transfer", d / "source.off", d / "target.off", "--labels", d / "labels.txt",
                     "-o", out, "--via", "fmap", "--k-init", "10", "--k-final", "30")
    assert rc == 0, err
    assert (np.loadtxt(out, dtype=np.int64) == height_labels(pair[0])[perm]).mean() > 0.95


def test_cli_transfer_colors_and_uv_to_meshes(pair_files, pair, tmp_path, capsys):
    d, perm = pair_files
    src, tgt, _ = pair
    rgb = np.random.default_rng(0).integers(0, 256, size=(src.n_verts, 3))
    coloured = trimesh.Trimesh(src.verts, src.faces, vertex_colors=np.c_[rgb, np.full(len(rgb), 255)].astype(np.uint8),
                               process=False)
    coloured.export(tmp_path / "source.ply")
    save_shape(tgt, tmp_path / "target.ply")
    rc, _, err = run(capsys, "transfer", tmp_path / "source.ply", tmp_path / "target.ply", "--colors",
                     "--map", d / "map.txt", "-o", tmp_path / "coloured.ply")
    assert rc == 0, err
    back = trimesh.load(tmp_path / "coloured.ply", process=False)
    assert len(back.vertices) == tgt.n_verts
    assert np.array_equal(np.asarray(back.visual.vertex_colors)[:, :3], rgb[perm])
    uv = np.c_[src.verts[:, 0], src.verts[:, 2]]
    np.savetxt(tmp_path / "uv.txt", uv, fmt="%.9g")
    rc, _, err = run(capsys, "transfer", d / "source.off", d / "target.off", "--uv", tmp_path / "uv.txt",
                     "--map", d / "map.txt", "-o", tmp_path / "textured.obj")
    assert rc == 0, err
    lines = (tmp_path / "textured.obj").read_text().splitlines()
    vt = np.array([[float(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("vt ")])
    assert np.allclose(vt, uv[perm], atol=1e-7)
    assert sum(ln.startswith("f ") for ln in lines) == tgt.n_faces


@pytest.mark.parametrize("extra, fragment", [
    (["--w-desc", "2"], "--w-desc applies to a computed map, not to --map"),
    (["--k", "20"], "--k applies to --via fmap"),
    (["-o", "x.ply"], "a mesh file is written for --colors or --uv only"),
])
def test_cli_transfer_errors(pair_files, tmp_path, capsys, extra, fragment):
    d, _ = pair_files
    argv = ["transfer", d / "source.off", d / "target.off", "--labels", d / "labels.txt", "--map", d / "map.txt",
            "-o", tmp_path / "out.txt", *extra]
    rc, _, err = run(capsys, *argv)
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("torchfmap: error: ") and fragment in err, err


def test_cli_transfer_error_wrong_rows(pair_files, tmp_path, capsys):
    d, _ = pair_files
    (tmp_path / "short.txt").write_text("1\n2\n")
    rc, _, err = run(capsys, "transfer", d / "source.off", d / "target.off", "--function", tmp_path / "short.txt",
                     "--map", d / "map.txt", "-o", tmp_path / "o.txt")
    assert rc == 2 and "short.txt: has 2 rows but the source has" in err
    assert not Path(tmp_path / "o.txt").exists()
