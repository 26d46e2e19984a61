#!/usr/bin/env python
"""What each choice of the training recipe costs: the same config with one change, stopped early.

Every variant trains ``--config`` with its overrides (``train.py --set ...``) and stops at the
first validation at or after ``--stop-at`` (``stop_at_step``: the learning-rate schedule stays the
full run's, so all variants, and the full run, are compared at the same point of the same
schedule). Prints a markdown table: validation error (×100, the config's validation pairs) at the
stop, and training speed. Runs resume (``--resume auto``), and finished variants are read back, so
the command can be re-run after an interruption.

    python benchmarks/recipe.py --config configs/faust_r_wks.yaml --stop-at 1000 [--jobs 2]
        [--only k30 nsoft500] [--baseline-run runs/faust_r_wks]

``--baseline-run`` takes the baseline row from the validation history of an existing full run of
the same config instead of training it again (same seed and deterministic training: the same
numbers up to thread scheduling).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

VARIANTS: dict[str, tuple[str, list[str]]] = {
    "baseline": ("the config as it is", []),
    "k50": ("functional maps of size k = 50", ["model.k=50"]),
    "k30": ("functional maps of size k = 30", ["model.k=30"]),
    "nsoft1500": ("1500 sampled vertices per shape in the soft coupling term", ["model.n_soft=1500"]),
    "nsoft500": ("500 sampled vertices per shape in the soft coupling term", ["model.n_soft=500"]),
    "width64": ("DiffusionNet width 64", ["model.width=64"]),
    "bf16": ("bf16 mixed precision for the network", ["trainer.precision=bf16-mixed"]),
    "shapes40": ("train on 40 shapes, 000-039", ["data.train={start: 0, stop: 40, format: 'tr_reg_{:03d}'}"]),
    "xyz": ("xyz input with random rotations about the up axis (instead of WKS)", ["data.input=xyz"]),
    "lap1e-3": ("Laplacian commutativity loss, w_lap = 1e-3 (instead of 0)", ["model.w_lap=1e-3"]),
    "lap1e-2": ("Laplacian commutativity loss, w_lap = 1e-2", ["model.w_lap=1e-2"]),
    "lap1e-1": ("Laplacian commutativity loss, w_lap = 1e-1", ["model.w_lap=1e-1"]),
    "lapres1e-1": ("Laplacian loss in the resolvent form (dimensionless), w_lap = 0.1",
                   ["model.w_lap=0.1", "model.lap_mask=resolvent"]),
    "lapres1": ("Laplacian loss in the resolvent form, w_lap = 1", ["model.w_lap=1", "model.lap_mask=resolvent"]),
    "discr": ("each training shape also decimated to half and as a point cloud (data.discretizations)",
              ["data.discretizations=[decimate, pointcloud]"]),
    "decim": ("each training shape also decimated to half (data.discretizations: [decimate])",
              ["data.discretizations=[decimate]"]),
    "orth0": ("no orthogonality loss (w_orth = 0 instead of 1)", ["model.w_orth=0"]),
    "orth0.1": ("orthogonality weight 0.1", ["model.w_orth=0.1"]),
    "nobij": ("no bijectivity loss (w_bij = 0 instead of 1)", ["model.w_bij=0"]),
    "nocouple": ("no coupling loss (w_couple = 0 instead of 1)", ["model.w_couple=0"]),
}


def history_at(path: Path, step: int) -> dict | None:
    """The first validation record at or after ``step`` in a ``val_history.jsonl``."""
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("step", 0) >= step]
    return min(rows, key=lambda r: r["step"]) if rows else None


def mean_rate(path: Path, step: int) -> float | None:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rates = [r["steps_per_s"] for r in rows if r.get("step", 0) <= step and r.get("steps_per_s")]
    return sum(rates) / len(rates) if rates else None


def launch(name: str, args) -> subprocess.Popen:
    out = Path(args.root) / name
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", args.config, "--out", str(out), "--resume", "auto",
           "--set", f"stop_at_step={args.stop_at}", "validate_before=false", *VARIANTS[name][1]]
    log = open(out.with_suffix(".log"), "a")
    print(f"  start {name}: {' '.join(cmd[2:])}", file=sys.stderr, flush=True)
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "faust_r_wks.yaml"))
    ap.add_argument("--stop-at", type=int, default=1000)
    ap.add_argument("--root", default="runs/recipe", help="one output folder per variant under this")
    ap.add_argument("--only", nargs="*", default=None, choices=sorted(VARIANTS))
    ap.add_argument("--jobs", type=int, default=1, help="variants trained at the same time")
    ap.add_argument("--baseline-run", default=None, help="existing full run of the same config: its history gives the baseline")
    args = ap.parse_args()

    names = args.only or list(VARIANTS)
    found: dict[str, tuple[dict, Path]] = {}
    if args.baseline_run and "baseline" in names:
        hist = Path(args.baseline_run) / "val_history.jsonl"
        rec = history_at(hist, args.stop_at)
        if rec is None:
            print(f"{hist}: no validation at step >= {args.stop_at} yet", file=sys.stderr)
            return 2
        found["baseline"] = (rec, hist)
    todo = [n for n in names if n not in found]
    running: dict[str, subprocess.Popen] = {}
    t0 = time.perf_counter()
    while todo or running:
        for n in list(todo):
            hist = Path(args.root) / n / "val_history.jsonl"
            rec = history_at(hist, args.stop_at)
            if rec is not None:
                found[n] = (rec, hist)
                todo.remove(n)
            elif len(running) < args.jobs:
                running[n] = launch(n, args)
                todo.remove(n)
        for n, proc in list(running.items()):
            if proc.poll() is not None:
                del running[n]
                hist = Path(args.root) / n / "val_history.jsonl"
                rec = history_at(hist, args.stop_at)
                if proc.returncode != 0 or rec is None:
                    print(f"  {n} failed (exit {proc.returncode}); see {Path(args.root) / n}.log", file=sys.stderr)
                else:
                    found[n] = (rec, hist)
                    print(f"  done {n}: {rec['val_geo_err']:.2f} ({(time.perf_counter() - t0) / 60:.1f} min)", file=sys.stderr, flush=True)
        time.sleep(2 if running else 0)

    print(f"# recipe comparison: {Path(args.config).name}, each variant stopped at step {args.stop_at} of the full schedule\n")
    print("| variant | change | val geo err ×100 | steps/s (mean over validations) |")
    print("|---|---|---|---|")
    for n in names:
        if n not in found:
            print(f"| {n} | {VARIANTS[n][0]} | failed | |")
            continue
        rec, hist = found[n]
        rate = mean_rate(hist, rec["step"])
        print(f"| {n} | {VARIANTS[n][0]} | {rec['val_geo_err']:.2f} (step {rec['step']}) | {rate:.2f} |" if rate else
              f"| {n} | {VARIANTS[n][0]} | {rec['val_geo_err']:.2f} (step {rec['step']}) | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
