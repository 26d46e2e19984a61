"""The command line as users run it: fresh processes, an empty cache, against pyFM in the same run.

    python benchmarks/cli.py [--data ../shared/data/FAUST_r] [--pairs 4] [--runs 3] [--batch 10]

Rows (each time is the median of ``--runs`` runs of a whole process, the two commands of a row
alternating so that drift on a shared machine hits both):

1. ``torchfmap match A B -o map.txt`` (classical: two solves, of size 20 and 30) and the same with
   ``--k-init 20`` (one solve) against a fresh-process pyFM script doing the single-solve work:
   load, WKS (100 energies, every 5th), K = 20 solve with orientation, ZoomOut 20 → 100 in steps
   of 5, write;
2. ``torchfmap match ... --model pretrained`` against row 1's classical command;
3. ``torchfmap match --pairs FILE -o DIR`` (and with ``--k-init 20``) over all ordered pairs of ``--batch`` shapes, per pair,
   against pyFM looping over the same pairs in one process (each mesh loaded and its basis
   solved once, on both sides);
4. ``torchfmap --help``.

The cache is emptied before every torchfmap run (``TORCHFMAP_CACHE`` points at a fresh folder).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

PYFM_SCRIPT = r'''
import sys, warnings
import numpy as np
from pyFM.mesh import TriMesh
from pyFM.functional import FunctionalMapping
warnings.simplefilter("ignore")
pairs, out = [l.split() for l in open(sys.argv[1]) if l.strip()], sys.argv[2]
meshes = {}
def mesh(p):
    if p not in meshes:
        meshes[p] = TriMesh(p, area_normalize=True, center=True)
    return meshes[p]
for src, tgt in pairs:
    fm = FunctionalMapping(mesh(tgt), mesh(src))  # mesh1 = target: p2p_21 is source -> target
    fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, verbose=False)
    fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=1e0, verbose=False)
    FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
    np.savetxt(f"{out}/{src.split('/')[-1][:-4]}__{tgt.split('/')[-1][:-4]}.txt", fm.get_p2p(FM=FM, n_jobs=1), fmt="%d")
'''


def timed(cmd: list[str], env: dict | None = None, fresh_cache: Path | None = None) -> float:
    if fresh_cache is not None:
        shutil.rmtree(fresh_cache, ignore_errors=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-2000:]}")
    return dt


def paired(a, b, runs: int) -> tuple[float, float]:
    """Medians of ``runs`` alternating runs of the callables ``a`` and ``b`` (after one warm-up each)."""
    a(), b()
    ta, tb = [], []
    for _ in range(runs):
        ta.append(a())
        tb.append(b())
    return float(np.median(ta)), float(np.median(tb))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "FAUST_r"))
    ap.add_argument("--pairs", type=int, default=2, help="single pairs timed (rows 1-2)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--batch", type=int, default=4, help="shapes of the batch row (3): all their ordered pairs")
    args = ap.parse_args()
    off = Path(args.data) / "off"
    if not off.is_dir():
        print(f"no data at {off}", file=sys.stderr)
        return 2
    names = [f"tr_reg_{i:03d}" for i in range(80, 100)]
    pair_list = [(str(off / f"{names[i]}.off"), str(off / f"{names[(i + 7) % 20]}.off")) for i in range(args.pairs)]
    batch_shapes = [str(off / f"{n}.off") for n in names[: args.batch]]
    batch_pairs = [(a, b) for a in batch_shapes for b in batch_shapes if a != b]
    work = Path(tempfile.mkdtemp(prefix="tfm-cli-bench-"))
    cache = work / "cache"
    env = {**os.environ, "TORCHFMAP_CACHE": str(cache)}
    cli = [sys.executable, "-m", "torchfmap.cli"]
    (work / "pyfm.py").write_text(PYFM_SCRIPT)
    rows = []
    try:
        for src, tgt in pair_list:
            (work / "one.txt").write_text(f"{src} {tgt}\n")
            (work / "pyfm_out").mkdir(exist_ok=True)
            label = f"{Path(src).stem} -> {Path(tgt).stem}"
            classical = lambda: timed(cli + ["match", src, tgt, "-o", str(work / "m.txt")], env, cache)  # noqa: E731
            pyfm = lambda: timed([sys.executable, str(work / "pyfm.py"), str(work / "one.txt"), str(work / "pyfm_out")])  # noqa: E731
            model = lambda: timed(cli + ["match", src, tgt, "-o", str(work / "m.txt"), "--model", "pretrained"], env, cache)  # noqa: E731
            single = lambda: timed(cli + ["match", src, tgt, "-o", str(work / "m.txt"), "--k-init", "20"], env, cache)  # noqa: E731
            tc, tp = paired(classical, pyfm, args.runs)
            rows.append((f"classical match, {label}", tc, "pyFM fresh process", tp, tp / tc))
            ts, tp1 = paired(single, pyfm, args.runs)
            rows.append((f"classical --k-init 20, {label}", ts, "pyFM fresh process", tp1, tp1 / ts))
            tm, tc2 = paired(model, classical, args.runs)
            rows.append((f"--model pretrained, {label}", tm, "classical match", tc2, tm / tc2))
        batch = work / "pairs.txt"
        batch.write_text("".join(f"{a} {b}\n" for a, b in batch_pairs))
        (work / "pyfm_batch").mkdir(exist_ok=True)
        n = len(batch_pairs)
        tb = timed(cli + ["match", "--pairs", str(batch), "-o", str(work / "out")], env, cache) / n
        tpb = timed([sys.executable, str(work / "pyfm.py"), str(batch), str(work / "pyfm_batch")]) / n
        tb1 = timed(cli + ["match", "--pairs", str(batch), "-o", str(work / "out"), "--k-init", "20"], env, cache) / n
        rows.append((f"match --pairs, {n} pairs of {args.batch} shapes, per pair", tb, "pyFM loop in one process, per pair", tpb, tpb / tb))
        rows.append(("match --pairs --k-init 20, per pair", tb1, "pyFM loop in one process, per pair", tpb, tpb / tb1))
        th, _ = paired(lambda: timed(cli + ["--help"]), lambda: 0.0, args.runs)
        rows.append(("torchfmap --help", th, "", float("nan"), float("nan")))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\n{'command':<44s} {'s':>7s}   {'against':<36s} {'s':>7s}  {'ratio':>6s}")
    for name, t, other, t_other, ratio in rows:
        print(f"{name:<44s} {t:7.2f}   {other:<36s} {t_other:7.2f}  {ratio:6.2f}")
    print("(ratio: against / torchfmap for pyFM rows, torchfmap / classical for the model row)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
