"""The ``torchfmap`` command line: match, render, eval, precompute, cache, and its error messages."""
from __future__ import annotations

import subprocess
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from torchfmap.cli import main
from torchfmap.data import shape_family, write_dataset
from torchfmap.shape import Shape, save_shape

FAUST_R = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "FAUST_r"
needs_faust = pytest.mark.skipif(not (FAUST_R / "off").is_dir(), reason="FAUST_r not available")

SMALL_K = ["--k-init", "10", "--k-final", "30"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def bumpy_sphere() -> Shape:
    """An icosphere (642 vertices) with a few Gaussian bumps: no intrinsic symmetry."""
    m = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(5, 3))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    amps, widths = [0.5, 0.35, 0.25, 0.4, 0.3], [0.35, 0.5, 0.3, 0.45, 0.25]
    r = 1 + sum(a * np.exp(-np.sum((v - c) ** 2, 1) / w**2) for c, a, w in zip(centers, amps, widths))
    return Shape(v * r[:, None] * np.array([1.0, 1.3, 0.8]), f, name="bumpy")


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    """(source.off, target.off, expected p2p): the target is a rotated, translated, renumbered copy."""
    d = tmp_path_factory.mktemp("pair")
    src = bumpy_sphere()
    n = src.n_verts
    perm = np.random.default_rng(1).permutation(n)  # target vertex j is source vertex perm[j]
    inv = np.empty(n, dtype=np.int64)
    inv[perm] = np.arange(n)  # source vertex i is target vertex inv[i]
    R = Rotation.random(random_state=2).as_matrix()
    tgt = Shape((src.verts @ R.T)[perm] + np.array([0.3, -1.0, 2.0]), inv[src.faces], name="moved")
    save_shape(src, d / "source.off")
    save_shape(tgt, d / "target.off")
    return d / "source.off", d / "target.off", inv


@pytest.fixture(autouse=True)
def tmp_cache(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("TORCHFMAP_CACHE", str(cache))
    return cache


def assert_user_error(rc: int, capsys, *fragments: str, after_progress: bool = False) -> str:
    """Exit status 2 and one ``torchfmap: error:`` line, no traceback (``after_progress``: the line
    may follow a progress bar, for errors found while working through many files)."""
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    if after_progress:
        lines = lines[-1:]
        assert sum(line.startswith("torchfmap:") for line in err.splitlines()) == 1, err
    assert len(lines) == 1, err
    assert lines[0].startswith("torchfmap: error: "), err
    for frag in fragments:
        assert frag in lines[0], lines[0]
    return lines[0]


def read_map(path: Path) -> np.ndarray:
    return np.loadtxt(path, dtype=np.int64, ndmin=1)


# ------------------------------------------------------------------------------------------ success


def test_python_m_help():
    out = subprocess.run([sys.executable, "-m", "torchfmap", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for cmd in ("precompute", "cache", "match", "eval", "render"):
        assert cmd in out.stdout


def test_help_in_process(capsys):
    assert main(["match", "--help"]) == 0
    assert "--k-final" in capsys.readouterr().out


def test_match_recovers_permutation(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    out = tmp_path / "maps" / "map.txt"
    assert main(["match", str(src), str(tgt), "-o", str(out), *SMALL_K]) == 0
    stdout = capsys.readouterr().out
    for step in ("bases", "solve", "refine", "total"):
        assert step in stdout
    lines = out.read_text().split()
    assert len(lines) == len(inv) and all(tok.lstrip("-").isdigit() for tok in lines)
    p2p = read_map(out)
    assert p2p.min() >= 0 and p2p.max() < len(inv)
    assert (p2p == inv).mean() > 0.95


def test_render_writes_png(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    m = tmp_path / "gt.txt"
    np.savetxt(m, inv, fmt="%d")
    png = tmp_path / "pic.png"
    assert main(["render", str(src), str(tgt), str(m), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert str(png) in capsys.readouterr().out


def test_viz_helpers(tmp_path):
    from torchfmap.viz import plot_matrix, plot_pck, transfer_colors

    C = np.eye(8) + 0.1 * np.random.default_rng(0).normal(size=(8, 8))
    plot_matrix(C, tmp_path / "C.png")
    t = np.linspace(0, 0.25, 11)
    plot_pck({"a": (t, np.minimum(1, 8 * t)), "b": (t, np.minimum(1, 4 * t))}, tmp_path / "pck.png")
    assert (tmp_path / "C.png").read_bytes()[:8] == PNG_MAGIC
    assert (tmp_path / "pck.png").read_bytes()[:8] == PNG_MAGIC
    # Unhit target vertices take the colour of their nearest hit vertex.
    tgt = Shape(np.array([[0.0, 0, 0], [1, 0, 0], [0.9, 0, 0]]))
    cols = transfer_colors(np.array([[1.0, 0, 0], [0, 1.0, 0]]), tgt, np.array([0, 1]))
    np.testing.assert_allclose(cols, [[1, 0, 0], [0, 1, 0], [0, 1, 0]])


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "bodies"
    write_dataset(root, shape_family(3, seed=0, resolution=1))
    return root


def test_eval_prints_table_and_plots(tiny_dataset, tmp_path, capsys):
    plot = tmp_path / "pck.png"
    rc = main(["eval", str(tiny_dataset), "--limit", "2", "--plot", str(plot), *SMALL_K])
    out = capsys.readouterr().out
    assert rc == 0
    assert "pairs" in out and "mean x100" in out and "median x100" in out and "s/pair" in out
    row = out.split("s/pair", 1)[1].split()
    assert row[0] == "2" and float(row[1]) >= 0
    assert plot.read_bytes()[:8] == PNG_MAGIC


def test_eval_precomputed_maps_and_identity_gt(tiny_dataset, tmp_path, capsys, monkeypatch):
    # Without corres/, equal vertex counts give identity ground truth; identity maps are then exact.
    root = tmp_path / "nocorr"
    (root / "off").mkdir(parents=True)
    names = sorted(p.stem for p in (tiny_dataset / "off").glob("*.off"))
    for n in names:
        (root / "off" / f"{n}.off").write_bytes((tiny_dataset / "off" / f"{n}.off").read_bytes())
    n_verts = len(np.loadtxt(tiny_dataset / "corres" / f"{names[0]}.vts"))
    maps = tmp_path / "maps"
    maps.mkdir()
    for a in names:
        for b in names:
            if a != b:
                np.savetxt(maps / f"{a}__{b}.txt", np.arange(n_verts), fmt="%d")
    (tmp_path / "pairs.txt").write_text(f"{names[0]}\t{names[1]}\n{names[2]} {names[0]}\n")
    monkeypatch.chdir(tmp_path)  # default plot path is ./pck.png
    rc = main(["eval", str(root), "--maps-dir", str(maps), "--pairs", str(tmp_path / "pairs.txt")])
    out = capsys.readouterr().out
    assert rc == 0
    row = out.split("s/pair", 1)[1].split()
    assert row[0] == "2" and float(row[1]) == 0.0 and float(row[2]) == 0.0
    assert (tmp_path / "pck.png").is_file()


def test_precompute_and_cache(tiny_dataset, tmp_cache, capsys):
    folder = tiny_dataset / "off"
    assert main(["precompute", str(folder), "--k", "20"]) == 0
    out = capsys.readouterr().out
    assert "3 computed" in out and "0 already cached" in out
    assert len(list(tmp_cache.glob("*.npz"))) == 3
    assert main(["precompute", str(folder), "--k", "20"]) == 0
    assert "3 already cached" in capsys.readouterr().out
    assert main(["cache", "path"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_cache)
    assert main(["cache", "clear"]) == 0
    assert "removed 3" in capsys.readouterr().out
    assert not list(tmp_cache.glob("*.npz"))


def test_precompute_workers(tiny_dataset, tmp_path, capsys):
    cache = tmp_path / "other_cache"
    assert main(["precompute", str(tiny_dataset), "--k", "12", "--workers", "2", "--cache-dir", str(cache)]) == 0
    out = capsys.readouterr().out
    assert "3 computed" in out
    assert len(list(cache.glob("*.npz"))) == 3


def test_precomputed_basis_is_used_by_match(tiny_dataset, tmp_cache, tmp_path, capsys):
    """precompute caches exactly the (unit-area, centred) bases that match asks for."""
    folder = tiny_dataset / "off"
    assert main(["precompute", str(folder), "--k", "30"]) == 0
    before = sorted(p.name for p in tmp_cache.glob("*.npz"))
    a, b = sorted(folder.glob("*.off"))[:2]
    assert main(["match", str(a), str(b), "-o", str(tmp_path / "m.txt"), *SMALL_K]) == 0
    assert sorted(p.name for p in tmp_cache.glob("*.npz")) == before
    capsys.readouterr()


def test_model_options_reach_the_matcher(pair_files, tmp_path, capsys, monkeypatch):
    """--model and the options given reach torchfmap.match; options left out are the library's to
    choose. The model is read frozen (no torch) unless an option needs the torch model."""
    import torch

    import torchfmap.frozen
    import torchfmap.learned
    import torchfmap.matching
    from torchfmap.matching import MatchResult

    src, tgt, inv = pair_files
    seen = {}

    def fake_match(source, target, model, **kwargs):
        seen.clear()
        seen.update(model=model, **kwargs)
        return MatchResult(np.zeros(source.n_verts, dtype=np.int64), torch.eye(3), "model")

    monkeypatch.setattr(torchfmap.matching, "match", fake_match)
    monkeypatch.setattr(torchfmap.learned, "load_model", lambda name: f"loaded {name}")
    frozen = {}

    def fake_frozen(name):
        config = {"cloud_neighbors": 30, "cloud_contacts": False}
        return frozen.setdefault(name, types.SimpleNamespace(name=f"frozen {name}", config=config))

    monkeypatch.setattr(torchfmap.frozen, "load_frozen", fake_frozen)
    out = tmp_path / "m.txt"
    assert main(["match", str(src), str(tgt), "-o", str(out), "--model", "my-model"]) == 0
    assert seen == {"model": frozen["my-model"], "cache": True}  # the model's size decides ZoomOut's
    assert seen["model"].name == "frozen my-model"
    assert main(["match", str(src), str(tgt), "-o", str(out), "--model", "my-model", "--finetune-steps", "3"]) == 0
    assert seen == {"model": "loaded my-model", "finetune_steps": 3, "cache": True}
    monkeypatch.setattr(torchfmap.frozen, "load_frozen", lambda name: None)  # a checkpoint only torch can read
    assert main(["match", str(src), str(tgt), "-o", str(out), "--model", "my-model"]) == 0
    assert seen["model"] == "loaded my-model"
    assert (read_map(out) == 0).all()
    assert main(["match", str(src), str(tgt), "-o", str(out), "--model", "my-model", "--k-final", "60"]) == 0
    assert seen["k_final"] == 60
    assert main(["match", str(src), str(tgt), "-o", str(out), "--model", "my-model", "--refine", "none",
                 "--save-fmap", str(tmp_path / "C.npy")]) == 0
    assert seen["refine"] == "none" and np.load(tmp_path / "C.npy").shape == (3, 3)
    capsys.readouterr()


def test_options_of_the_other_path_are_refused(pair_files, tmp_path, capsys):
    src, tgt, _ = pair_files
    rc = main(["match", str(src), str(tgt), "-o", str(tmp_path / "m.txt"), "--model", "pretrained", "--w-desc", "2"])
    assert_user_error(rc, capsys, "--w-desc", "classical")
    rc = main(["match", str(src), str(tgt), "-o", str(tmp_path / "m.txt"), "--finetune-steps", "3"])
    assert_user_error(rc, capsys, "--finetune-steps", "learned")
    rc = main(["match", str(src), str(tgt), "-o", str(tmp_path / "m.txt"), "--refine", "none", "--k-final", "30"])
    assert_user_error(rc, capsys, "--k-final", "zoomout")
    rc = main(["eval", str(tmp_path), "--model", "pretrained", "--w-orient", "0"])
    assert_user_error(rc, capsys, "--w-orient", "classical")


def test_match_pairs_writes_one_map_per_pair(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{src} {tgt}\n# a comment\n{tgt.name} {src.name}\n")  # the second pair relative to the file
    shutil.copy(src, tmp_path / src.name)
    shutil.copy(tgt, tmp_path / tgt.name)
    out = tmp_path / "maps"
    assert main(["match", "--pairs", str(pairs), "-o", str(out), *SMALL_K]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == sorted([f"{src.stem}__{tgt.stem}.txt", f"{tgt.stem}__{src.stem}.txt"])
    assert (read_map(out / f"{src.stem}__{tgt.stem}.txt") == inv).mean() > 0.9
    capsys.readouterr()
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{src}\n")
    assert_user_error(main(["match", "--pairs", str(bad), "-o", str(out)]), capsys, "bad.txt:1", "SOURCE TARGET")


# ------------------------------------------------------------------------------------------ errors


def test_error_missing_file(pair_files, tmp_path, capsys):
    src, _, _ = pair_files
    rc = main(["match", str(src), str(tmp_path / "nope.off"), "-o", str(tmp_path / "m.txt")])
    assert_user_error(rc, capsys, "nope.off", "no such file")


def test_error_map_wrong_length(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    m = tmp_path / "short.txt"
    np.savetxt(m, inv[:-5], fmt="%d")
    rc = main(["render", str(src), str(tgt), str(m), "-o", str(tmp_path / "p.png")])
    assert_user_error(rc, capsys, "short.txt", f"{len(inv) - 5} entries", f"{len(inv)} vertices")
    assert not (tmp_path / "p.png").exists()


def test_error_map_out_of_range(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    m = tmp_path / "bad.txt"
    bad = inv.copy()
    bad[7] = len(inv)
    np.savetxt(m, bad, fmt="%d")
    rc = main(["render", str(src), str(tgt), str(m), "-o", str(tmp_path / "p.png")])
    assert_user_error(rc, capsys, "bad.txt", "out of range", "line 8")


def test_error_map_negative(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    m = tmp_path / "neg.txt"
    bad = inv.copy()
    bad[0] = -1
    np.savetxt(m, bad, fmt="%d")
    rc = main(["render", str(src), str(tgt), str(m), "-o", str(tmp_path / "p.png")])
    assert_user_error(rc, capsys, "out of range")


def test_error_map_not_numeric(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    m = tmp_path / "text.txt"
    lines = [str(i) for i in inv]
    lines[3] = "banana"
    m.write_text("\n".join(lines) + "\n")
    rc = main(["render", str(src), str(tgt), str(m), "-o", str(tmp_path / "p.png")])
    assert_user_error(rc, capsys, "text.txt:4", "banana")


def test_error_k_above_n(pair_files, tmp_path, capsys):
    src, tgt, inv = pair_files
    rc = main(["match", str(src), str(tgt), "-o", str(tmp_path / "m.txt"), "--k-final", "5000"])
    assert_user_error(rc, capsys, "--k-final 5000", f"n - 1 = {len(inv) - 1}")
    assert not (tmp_path / "m.txt").exists()


def test_error_precompute_k_above_n(tiny_dataset, capsys):
    rc = main(["precompute", str(tiny_dataset / "off"), "--k", "5000"])
    assert_user_error(rc, capsys, "3 of 3 meshes failed", "above n - 1", after_progress=True)


def test_error_different_formats(pair_files, tmp_path, capsys):
    src, tgt, _ = pair_files
    from torchfmap.shape import load_shape

    ply = tmp_path / "target.ply"
    save_shape(load_shape(tgt), ply)
    rc = main(["match", str(src), str(ply), "-o", str(tmp_path / "m.txt"), *SMALL_K])
    assert_user_error(rc, capsys, "different file formats")


def test_error_dataset_without_off(tmp_path, capsys):
    (tmp_path / "ds" / "corres").mkdir(parents=True)
    rc = main(["eval", str(tmp_path / "ds")])
    assert_user_error(rc, capsys, "off/")


def test_error_eval_missing_map(tiny_dataset, tmp_path, capsys):
    (tmp_path / "maps").mkdir()
    rc = main(["eval", str(tiny_dataset), "--maps-dir", str(tmp_path / "maps"), "--plot", str(tmp_path / "p.png")])
    assert_user_error(rc, capsys, "__", "no such map file")


def test_error_unreadable_mesh(tmp_path, capsys):
    a, b = tmp_path / "a.off", tmp_path / "b.off"
    a.write_text("this is not an OFF file\n")
    b.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    rc = main(["match", str(a), str(b), "-o", str(tmp_path / "m.txt")])
    assert_user_error(rc, capsys, "a.off")


# ------------------------------------------------------------------------------------------ real data


@needs_faust
def test_render_faust_ground_truth(tmp_path, capsys):
    """A FAUST_r pair drawn with its ground-truth map (nearest ground-truth row for other vertices)."""
    from scipy.spatial import cKDTree

    from torchfmap.data import read_vts

    a, b = FAUST_R / "off" / "tr_reg_000.off", FAUST_R / "off" / "tr_reg_001.off"
    from torchfmap.shape import load_shape

    sa = load_shape(a)
    ca, cb = read_vts(FAUST_R / "corres" / "tr_reg_000.vts"), read_vts(FAUST_R / "corres" / "tr_reg_001.vts")
    _, row = cKDTree(sa.verts[ca]).query(sa.verts)
    m = tmp_path / "gt.txt"
    np.savetxt(m, cb[row], fmt="%d")
    png = tmp_path / "faust.png"
    assert main(["render", str(a), str(b), str(m), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC
    capsys.readouterr()


def test_error_k_init_too_large_for_memory(pair_files, tmp_path, capsys):
    src, tgt, _ = pair_files
    rc = main(["match", str(src), str(tgt), "-o", str(tmp_path / "m.txt"), "--k-init", "600", "--k-final", "600"])
    assert_user_error(rc, capsys, "--k-init 600", "GiB")


def test_k_init_takes_sizes(pair_files, tmp_path, capsys):
    src, tgt, _ = pair_files
    out = tmp_path / "m.txt"
    for bad, words in (("20,x", "sizes such as"), ("20,20", "twice"), ("0", "at least 1")):
        assert main(["match", str(src), str(tgt), "-o", str(out), "--k-init", bad]) == 2
        err = capsys.readouterr().err
        assert "argument --k-init" in err and words in err and "Traceback" not in err
    rc = main(["match", str(src), str(tgt), "-o", str(out), "--partial", "--k-init", "20,30"])
    assert_user_error(rc, capsys, "one --k-init", "not 2 (20, 30)")


def test_rotations_flag_needs_a_model(tmp_path, capsys):
    from torchfmap.cli import main

    a = tmp_path / "a.off"
    import trimesh

    trimesh.creation.icosphere(2).export(a)
    rc = main(["match", str(a), str(a), "-o", str(tmp_path / "m.txt"), "--rotations", "8"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "--rotations" in err and "learned" in err
    rc = main(["match", str(a), str(a), "-o", str(tmp_path / "m.txt"), "--prealign"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "--prealign" in err and "learned" in err


# ---------------------------------------------------------------------------------------- symmetry


def mirror_symmetric_bumps() -> tuple[Shape, np.ndarray]:
    """An icosphere with bumps placed in mirror pairs about x = 0 (and a non-symmetric stretch
    in y and z): one reflection symmetry. Returns the shape and each vertex's exact mirror."""
    m = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    flip = np.array([-1.0, 1.0, 1.0])
    centers = np.array([[0.6, 0.5, 0.62], [0.3, -0.8, 0.5], [0.5, 0.1, -0.86]])
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    r = 1 + sum(a * np.exp(-np.sum((v - c) ** 2, 1) / 0.15) + a * np.exp(-np.sum((v - c * flip) ** 2, 1) / 0.15)
                for c, a in zip(centers, [0.5, 0.35, 0.25]))
    r += 0.3 * np.exp(-np.sum((v - [0, 0.2, 0.98]) ** 2, 1) / 0.2)  # on the symmetry plane: breaks the others
    mirror = np.linalg.norm((v * flip)[:, None] - v[None], axis=2).argmin(1)
    return Shape(v * r[:, None] * np.array([1.0, 1.3, 0.8]), f, name="mirrored"), mirror


def test_symmetry_command_writes_each_vertex_mirror(tmp_path, capsys):
    s, mirror = mirror_symmetric_bumps()
    save_shape(s, tmp_path / "sym.off")
    out, asym = tmp_path / "s.txt", tmp_path / "a.txt"
    assert main(["symmetry", str(tmp_path / "sym.off"), "-o", str(out), "--asymmetry", str(asym)]) == 0
    got = np.loadtxt(out, dtype=np.int64)
    assert got.shape == (s.n_verts,)
    assert np.mean(got == mirror) > 0.8
    assert np.mean(got == np.arange(s.n_verts)) < 0.2  # not the identity
    a = np.loadtxt(asym)
    assert a.shape == (s.n_verts,) and np.all(a >= 0) and a.mean() < 0.02
    assert "wrote" in capsys.readouterr().out


def test_symmetry_command_refuses_point_clouds(tmp_path, capsys):
    s, _ = mirror_symmetric_bumps()
    trimesh.PointCloud(s.verts).export(tmp_path / "cloud.ply")
    rc = main(["symmetry", str(tmp_path / "cloud.ply"), "-o", str(tmp_path / "s.txt")])
    assert_user_error(rc, capsys, "cloud.ply", "point cloud", "triangle mesh")


def test_symmetry_command_maps_every_vertex_of_a_mesh_with_pieces(tmp_path, capsys):
    s, mirror = mirror_symmetric_bumps()
    tet = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) * 0.05 + np.array([0.0, 0.0, 1.8])
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + s.n_verts
    save_shape(Shape(np.vstack([s.verts, tet]), np.vstack([s.faces, tet_f])), tmp_path / "pieces.off")
    out = tmp_path / "s.txt"
    assert main(["symmetry", str(tmp_path / "pieces.off"), "-o", str(out)]) == 0
    got = np.loadtxt(out, dtype=np.int64)
    assert got.shape == (s.n_verts + 4,) and got.max() < s.n_verts
    assert np.mean(got[: s.n_verts] == mirror) > 0.8
    assert "2 connected components" in capsys.readouterr().err
