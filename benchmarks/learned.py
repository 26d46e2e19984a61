#!/usr/bin/env python
"""A trained model on the FAUST_r test protocol: all 380 ordered pairs of 080–099.

    python benchmarks/learned.py [--model pretrained] [--every N] [--no-classical] [--finetune N] [--out runs/bench/learned.jsonl]

For every pair (source → target), in one run and on the same maps:

* ``network``: the model's functional map (k = the model's k), adjoint point-map extraction;
* ``network + ZoomOut``: then ZoomOut to ``zoomout_size(k)`` (100 for k = 50, 200 for k = 128) in
  steps of 5 (on 1500 samples, final step at full resolution) — what ``torchfmap match --model``
  does by default;
* ``classical``: :func:`torchfmap.matching.match_shapes` with its defaults;
* ``network + ZoomOut, classical check``: of the two maps above, the one with the smaller
  ``‖CᵀC − I‖`` (:func:`torchfmap.fmap.select_pointmap`), as ``--with-classical`` does.

Errors: mean geodesic error on the target, normalised by √area, ×100. Seconds: per pair, with the
operators and bases already cached (the first use of each shape computes them; that time is
excluded by a warm-up pass over the shapes). Results are appended to a JSON-lines file as they come,
so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.data import faust_split, pairs as all_pairs, read_pairs_file, read_vts
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.fmap import select_pointmap
from torchfmap.learned import load_model, zoomout_size
from torchfmap.matching import match_with_model
from torchfmap.matching import match_shapes

METHODS = ("network", "network + ZoomOut", "classical", "network + ZoomOut, classical check")
ROTATION = "network + ZoomOut, rotation search"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--model", default="pretrained")
    ap.add_argument("--pairs", default=None, help="pairs file (default: all ordered pairs of 080-099)")
    ap.add_argument("--every", type=int, default=1, help="every N-th pair")
    ap.add_argument("--k-final", type=int, default=None, help="ZoomOut size (default: zoomout_size of the model's k)")
    ap.add_argument("--rotations", type=int, default=1,
                    help="N > 1: only the row 'network + ZoomOut, rotation search' (match_with_model(rotations=N))")
    ap.add_argument("--finetune", type=int, default=0,
                    help="add a row: N steps of per-pair unsupervised fine-tuning, then ZoomOut")
    ap.add_argument("--no-classical", action="store_true", help="only the network rows (no classical map, no check)")
    ap.add_argument("--out", default="runs/bench/learned.jsonl", help="per-pair results; an existing file is resumed")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    pair_list = (read_pairs_file(args.pairs) if args.pairs else all_pairs(faust_split("test")))[:: args.every]
    names = sorted({n for p in pair_list for n in p})
    shapes = {n: tfm.load_shape(data / "off" / f"{n}.off") for n in names}
    corr = {n: read_vts(data / "corres" / f"{n}.vts") for n in names}
    model = load_model(args.model)
    if args.k_final is None:
        args.k_final = zoomout_size(int(model.config["k"]))
    t0 = time.perf_counter()
    shapes = {n: tfm.PreparedShape(s) for n, s in shapes.items()}  # each shape prepared once, its bases kept
    for n in names:  # warm-up: operators and bases, so the seconds below exclude them
        match_with_model(shapes[n], shapes[n], model, k_final=args.k_final)
    print(f"{len(pair_list)} pairs of {len(names)} shapes; operators and bases ready in {time.perf_counter() - t0:.0f} s", flush=True)
    out = Path(args.out)
    done = load_results(out, lambda r: (r["source"], r["target"]))
    geo_name = geo = None
    finetuned = f"network + fine-tune {args.finetune} + ZoomOut"
    methods = (ROTATION,) if args.rotations > 1 else METHODS[:2] if args.no_classical else METHODS
    methods = (*methods, finetuned) if args.finetune > 0 else methods
    with open(out, "a") as log:
        for a, b in sorted(pair_list, key=lambda p: p[1]):
            if (a, b) in done:
                continue
            sa, sb = shapes[a], shapes[b]
            secs, maps = {}, {}
            best, scores = 0, []
            if args.rotations > 1:
                t = time.perf_counter()
                maps[ROTATION] = match_with_model(sa, sb, model, k_final=args.k_final, step=5, rotations=args.rotations).p2p_s2t
                secs[ROTATION] = time.perf_counter() - t
            else:
                t = time.perf_counter()
                maps["network"] = match_with_model(sa, sb, model, refine="none").p2p_s2t
                secs["network"] = time.perf_counter() - t
                t = time.perf_counter()
                maps["network + ZoomOut"] = match_with_model(sa, sb, model, k_final=args.k_final, step=5).p2p_s2t
                secs["network + ZoomOut"] = time.perf_counter() - t
            if args.finetune > 0:
                t = time.perf_counter()
                maps[finetuned] = match_with_model(sa, sb, model, k_final=args.k_final, step=5, finetune_steps=args.finetune).p2p_s2t
                secs[finetuned] = time.perf_counter() - t
            if args.rotations <= 1 and not args.no_classical:
                t = time.perf_counter()
                maps["classical"] = match_shapes(sa, sb).p2p_s2t
                secs["classical"] = time.perf_counter() - t
                t = time.perf_counter()
                bx = tfm.compute_basis(sb.normalized(area=True, center=True), args.k_final)
                by = tfm.compute_basis(sa.normalized(area=True, center=True), args.k_final)
                cands = [torch.as_tensor(maps["network + ZoomOut"]), torch.as_tensor(maps["classical"])]
                best, scores = select_pointmap(cands, bx.evecs, by.evecs, by.mass)
                maps[METHODS[3]] = cands[best].numpy()
                secs[METHODS[3]] = secs["network + ZoomOut"] + secs["classical"] + time.perf_counter() - t
            if geo_name != b:
                geo_name, geo = b, GeodesicDistances(sb.shape)
            errs = evaluate_pairs({b: (sb.shape, geo)}, [(b, maps[m], corr[a], corr[b]) for m in methods])
            kept = ROTATION if args.rotations > 1 else ["network + ZoomOut", "classical"][best]
            r = {"source": a, "target": b, "kept": kept, "scores": scores,
                 "error": {m: 100 * float(e.mean()) for m, e in zip(methods, errs)}, "seconds": secs}
            done[(a, b)] = r
            log.write(json.dumps(r) + "\n")
            log.flush()
            print(f"  {a} -> {b}: " + "  ".join(f"{r['error'][m]:6.2f}" for m in methods) + f"  (kept {r['kept']})", flush=True)
    res = [done[p] for p in pair_list if p in done]
    print(f"\nmodel: {args.model}; {len(res)} pairs\n")
    print("| method | mean error ×100 | median | pairs above 10 | s / pair |")
    print("|---|---|---|---|---|")
    for m in [m for m in (*METHODS, ROTATION, finetuned) if all(m in r["error"] for r in res)]:
        e = np.array([r["error"][m] for r in res])
        s = np.array([r["seconds"][m] for r in res])
        print(f"| {m} | {e.mean():.2f} | {np.median(e):.2f} | {int((e > 10).sum())} | {s.mean():.2f} |")
    if args.rotations <= 1 and not args.no_classical:
        kept = sum(r["kept"] == "classical" for r in res)
        print(f"\nthe check kept the classical map on {kept} of {len(res)} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
