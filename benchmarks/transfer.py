"""Label-transfer accuracy on FAUST_r: Voronoi segments of a source carried to a target by the classical map.

    python benchmarks/transfer.py [--per-group 20] [--n-segments 12] [--ks 100,50,30] [--png runs/bench/transfer.png]

Segments: the geodesic Voronoi regions of 12 farthest points on the source
(``torchfmap.analysis.segmentation.voronoi_segments``, heat method, sweep from vertex 0).
Ground truth of a target vertex: the label of the source vertex at the same body point
(``corres/*.vts``, ``ground_truth_labels``); accuracy = fraction of the target vertices with ground
truth that get it.

Pairs: ``test_pairs.txt`` lists 100 pairs of one person in two poses, then 200 pairs of two people
in two poses; ``--per-group N`` takes N evenly spaced pairs of each group.

``--model pretrained`` runs both matches with the shipped learned model instead.

Ways of transfer, from the two classical matches ``st = match(S, T)`` and ``ts = match(T, S)``
(WKS, k = 20, ZoomOut 20 → 100):

- ``pull``: ``labels[ts.p2p_s2t]``, each target vertex takes the label of its source vertex;
- ``push``: ``st.p2p_s2t`` read backwards: each target vertex takes the area-weighted majority of
  the source vertices sent to it (unreached ones: their nearest reached vertex);
- ``fmap-pull@k``: each segment's indicator carried by ``ts.fmap_t2s`` (source coefficients →
  target coefficients), its leading ``k × k`` block, then the arg-max on the target;
- ``fmap-push@k``: the same with ``st.fmap_t2s`` transposed (the push-forward of functions).

``pull`` and ``fmap-pull`` need the match T → S; ``push`` and ``fmap-push`` use the map S → T that
``torchfmap match`` writes. Times are of the transfer alone (the matches are timed apart).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.analysis.segmentation import (
    ground_truth_labels,
    label_accuracy,
    voronoi_segments,
)
from torchfmap.data import read_pairs_file, read_vts
from torchfmap.viz import render_labels

TARGET = 0.92


def map_argument(kind: str, res) -> dict:
    """The map keywords of :func:`torchfmap.transfer` for a way of transfer, from the match it reads
    (``match(T, S)`` for the pulls, ``match(S, T)`` for the pushes)."""
    return {"pull": {"map_t2s": res.p2p_s2t}, "push": {"map_s2t": res.p2p_s2t},
            "fmap-pull": {"fmap_s2t": res.fmap_t2s, "via": "fmap"},
            "fmap-push": {"fmap_s2t": res.fmap_t2s.T, "via": "fmap"}}[kind]


def carry(labels: np.ndarray, S, T, mode: str, res) -> np.ndarray:
    kind, _, k = mode.partition("@")
    return tfm.transfer(labels, S, T, labels=True, k=int(k) if k else None, **map_argument(kind, res))


def run_pair(a: str, b: str, group: str, modes: list[str], S, T, labels: np.ndarray, corr: dict,
             model: str | None) -> dict:
    """Both classical matches of the pair and the accuracy and time of every way of transfer."""
    truth = ground_truth_labels(labels, corr[a], corr[b], T.n_original)
    t0 = time.perf_counter()
    st = tfm.match(S, T, model)
    t1 = time.perf_counter()
    ts = tfm.match(T, S, model)
    t2 = time.perf_counter()
    acc, sec = {}, {}
    for m in modes:
        t = time.perf_counter()
        pred = carry(labels, S, T, m, ts if "pull" in m else st)
        sec[m] = time.perf_counter() - t
        acc[m] = label_accuracy(pred, truth)
    return {"source": a, "target": b, "group": group, "model": model or "classical",
            "n_segments": int(labels.max()) + 1, "accuracy": acc,
            "seconds": sec, "match_st_s": t1 - t0, "match_ts_s": t2 - t1}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--per-group", type=int, default=20, help="pairs of each group (same person, different people)")
    ap.add_argument("--n-segments", type=int, default=12)
    ap.add_argument("--model", default=None, help="a learned model for both matches (default: the classical pipeline)")
    ap.add_argument("--ks", default="100,50,30", help="functional map sizes for the fmap transfers")
    ap.add_argument("--png", default="runs/bench/transfer.png",
                    help="picture of the first pair's transfer ('' for none)")
    ap.add_argument("--out", default="runs/bench/transfer.jsonl", help="per-pair results (JSON lines, resumed)")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    ks = [int(k) for k in args.ks.split(",") if k]
    listed = read_pairs_file(data / "test_pairs.txt")
    same = [p for p in listed if int(p[0][-3:]) // 10 == int(p[1][-3:]) // 10]
    diff = [p for p in listed if int(p[0][-3:]) // 10 != int(p[1][-3:]) // 10]

    def spread(pairs: list, n: int) -> list:
        return [pairs[i] for i in np.linspace(0, len(pairs) - 1, min(n, len(pairs))).round().astype(int)]

    groups = {"same person": spread(same, args.per_group), "different people": spread(diff, args.per_group)}
    modes = ["pull", "push"] + [f"fmap-pull@{k}" for k in ks] + [f"fmap-push@{k}" for k in ks]

    prepared, corr, segs = {}, {}, {}

    def get(name: str):
        if name not in prepared:
            prepared[name] = tfm.PreparedShape.load(data / "off" / f"{name}.off")
            corr[name] = read_vts(data / "corres" / f"{name}.vts", prepared[name].n_original)
        return prepared[name]

    def segments(name: str) -> np.ndarray:
        if name not in segs:
            s = get(name).original
            segs[name] = voronoi_segments(s.verts, s.faces, args.n_segments, seed_vertex=0)
        return segs[name]

    out = Path(args.out)
    method = args.model or "classical"
    done = load_results(out, lambda r: (r["source"], r["target"], r["n_segments"], r.get("model", "classical")))
    with open(out, "a") as log:
        for group, pairs in groups.items():
            print(f"{group}: {len(pairs)} pairs", flush=True)
            for a, b in pairs:
                key = (a, b, args.n_segments, method)
                if key in done and all(m in done[key]["accuracy"] for m in modes):
                    continue
                done[key] = r = run_pair(a, b, group, modes, get(a), get(b), segments(a), corr, args.model)
                log.write(json.dumps(r) + "\n")
                log.flush()
                acc = r["accuracy"]
                print(f"  {a} -> {b}: " + "  ".join(f"{m} {acc[m]:.3f}" for m in modes[:2] + modes[2 :: len(ks)])
                      + f"  (matches {r['match_st_s']:.1f} + {r['match_ts_s']:.1f} s)", flush=True)

    print(f"\nLabel transfer on FAUST_r, Voronoi regions of {args.n_segments} geodesic farthest points on the source, "
          f"{method} maps; accuracy = fraction of target vertices labelled as the ground truth says\n")
    print("| group | pairs | way | mean | median | min | pairs >= 0.92 | transfer s |")
    print("|---|---|---|---|---|---|---|---|")
    rows = {g: [done[(a, b, args.n_segments, method)] for a, b in pairs] for g, pairs in groups.items()}
    rows["all"] = rows["same person"] + rows["different people"]
    summary = {}
    for g, rs in rows.items():
        for m in modes:
            a = np.array([r["accuracy"][m] for r in rs])
            s = np.array([r["seconds"][m] for r in rs])
            summary[(g, m)] = float(a.mean())
            print(f"| {g} | {len(rs)} | {m} | {a.mean():.3f} | {np.median(a):.3f} | {a.min():.3f} | "
                  f"{int((a >= TARGET).sum())}/{len(rs)} | {s.mean():.3f} |")
    match_s = np.mean([r["match_st_s"] for r in rows["all"]] + [r["match_ts_s"] for r in rows["all"]])
    print(f"\nmean time of one match ({method}): {match_s:.2f} s")
    best = max(modes, key=lambda m: summary[("all", m)])
    push_best = max(["push"] + [f"fmap-push@{k}" for k in ks], key=lambda m: summary[("all", m)])
    print(f"best way over all pairs: {best} (mean {summary[('all', best)]:.3f}); "
          f"best from the map S -> T alone: {push_best} (mean {summary[('all', push_best)]:.3f})")
    for g in groups:
        acc = np.array([r["accuracy"][best] for r in rows[g]])
        print(f"target: {g}, {best}, mean accuracy >= {TARGET}: {'met' if acc.mean() >= TARGET else 'NOT met'} "
              f"(mean {acc.mean():.3f}, median {np.median(acc):.3f}, "
              f"{int((acc >= TARGET).sum())}/{acc.size} pairs >= {TARGET})")

    if args.png:
        a, b = groups["same person"][0]
        lab = segments(a)
        S, T = get(a), get(b)
        pred = carry(lab, S, T, best, tfm.match(T, S, args.model) if "pull" in best else tfm.match(S, T, args.model))
        truth = ground_truth_labels(lab, corr[a], corr[b], T.n_original)
        render_labels(S.original, T.original, lab, pred, Path(args.png),
                      f"{args.n_segments} Voronoi segments {a} -> {b} ({method}, {best}), "
                      f"accuracy {label_accuracy(pred, truth):.3f}")
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
