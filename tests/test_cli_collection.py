"""``torchfmap match-collection``: every ordered pair of a folder, written as consistent map files."""
from __future__ import annotations

import numpy as np

from torchfmap import Shape
from torchfmap.cli import main
from torchfmap.shape import save_shape


def test_match_collection_writes_every_ordered_pair(tmp_path, make_bumpy_sphere, make_rigid, capsys):
    src = make_bumpy_sphere(3, seed=4, amplitude=0.3)
    n = src.n_verts
    folder = tmp_path / "shapes"
    inverse = {}
    for i, name in enumerate(("a", "b", "c")):  # renumbered, moved copies: the true maps are known
        perm = np.random.default_rng(i).permutation(n) if i else np.arange(n)  # vertex j of the copy is src[perm[j]]
        inv = np.empty(n, dtype=np.int64)
        inv[perm] = np.arange(n)
        R, t = make_rigid(i)
        save_shape(Shape((src.verts @ R.T + t)[perm], inv[src.faces], name=name), folder / f"{name}.off")
        inverse[name] = inv  # src vertex v is vertex inv[v] of the copy
    (folder / "notes.txt").write_text("not a mesh\n")
    out = tmp_path / "maps"
    png = tmp_path / "collection.png"
    assert main(["match-collection", str(folder), "-o", str(out), "--k-init", "10", "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stdout = capsys.readouterr().out
    assert "cycle-consistency error" in stdout and "-> " in stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{a}__{b}.txt" for a in "abc" for b in "abc" if a != b]
    for a in "abc":
        for b in "abc":
            if a != b:
                p2p = np.loadtxt(out / f"{a}__{b}.txt", dtype=np.int64)
                truth = np.empty(n, dtype=np.int64)
                truth[inverse[a]] = inverse[b]  # vertex inv_a[v] of a is vertex inv_b[v] of b
                assert p2p.shape == (n,) and (p2p == truth).mean() > 0.95, (a, b)


def test_match_collection_errors(tmp_path, capsys, make_icosphere):
    assert main(["match-collection", str(tmp_path / "none"), "-o", str(tmp_path / "o")]) == 2
    assert "no such folder" in capsys.readouterr().err
    save_shape(make_icosphere(1), tmp_path / "one.off")
    assert main(["match-collection", str(tmp_path), "-o", str(tmp_path / "o")]) == 2
    assert "needs at least 2 meshes" in capsys.readouterr().err
    save_shape(make_icosphere(1), tmp_path / "two.off")
    assert main(["match-collection", str(tmp_path), "-o", str(tmp_path / "o"), "--finetune-steps", "3"]) == 2
    assert "--finetune-steps applies to the learned path" in capsys.readouterr().err
