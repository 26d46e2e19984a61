"""Which sizes of the classical solve to run, and how well ‖CᵀC − I‖ picks among them.

    python benchmarks/solve_sizes.py [--scan 40] [--every 47] [--candidates k20,k30,k40,k20o0,k30o0]
                                     [--out runs/bench/solve_sizes.jsonl]

Pairs: the first ``--scan`` pairs of FAUST_r's ``test_pairs.txt``, the flipped pairs of
``benchmarks/landmarks.py`` (081→093, 088→095, 089→090) and 081→082, and every ``--every``-th
ordered pair of 080–099 (eight pairs). Each candidate is one classical match
(``torchfmap.match(source, target, k_init=K[, w_orient=0])``, ZoomOut to 100): ``k20`` … ``k40``
the solve size, ``o0`` without the orientation term. Per pair and candidate: the exact geodesic
error (300 evenly spread ground-truth points, ÷ √area ×100) and ``‖CᵀC − I‖`` of the point map in
the 100-vector bases (:func:`torchfmap.fmap.orthogonality_error`, no ground truth). The table
gives each candidate's mean, then each set of two or three candidates with the mean error of the
one it selects by the smallest ‖CᵀC − I‖ (as ``torchfmap.match`` does with several ``k_init``),
the pairs above 8, and what picking with ground truth would give.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import itertools
import json
import time

import numpy as np
import torch

from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.data import pairs as all_pairs
from torchfmap.data import read_pairs_file, read_vts
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.fmap import orthogonality_error

CANDIDATES = {"k20": dict(k_init=20), "k30": dict(k_init=30), "k40": dict(k_init=40),
              "k20o0": dict(k_init=20, w_orient=0.0), "k30o0": dict(k_init=30, w_orient=0.0)}
EXTRA = [("tr_reg_081", "tr_reg_082"), ("tr_reg_081", "tr_reg_093"), ("tr_reg_088", "tr_reg_095"),
         ("tr_reg_089", "tr_reg_090")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--scan", type=int, default=40, help="first N pairs of test_pairs.txt")
    ap.add_argument("--every", type=int, default=47, help="every N-th ordered pair of 080-099 (eight of them)")
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--out", default="runs/bench/solve_sizes.jsonl", help="JSON lines, resumed if present")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    names = args.candidates.split(",")
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        raise SystemExit(f"unknown candidates {unknown} (known: {', '.join(CANDIDATES)})")
    listed = list(read_pairs_file(data / "test_pairs.txt"))[:args.scan]
    protocol = list(all_pairs([f"tr_reg_{i:03d}" for i in range(80, 100)]))[::args.every][:8]
    pairs = list(dict.fromkeys([tuple(p) for p in listed] + EXTRA + [tuple(p) for p in protocol]))
    done = load_results(args.out, key=lambda r: (r["pair"], r["cand"]))
    shapes = {}

    def get(n):
        if n not in shapes:
            s = tfm.load_shape(data / "off" / f"{n}.off")
            shapes[n] = (s, tfm.prepare(s), read_vts(data / "corres" / f"{n}.vts", s.n_verts))
        return shapes[n]

    geos = {}
    with open(args.out, "a") as out:
        for a, b in pairs:
            (_, Y, ca), (sb, X, cb) = get(a), get(b)
            rows = np.linspace(0, ca.size - 1, 300).round().astype(np.int64)
            bx, by = X.basis(100), Y.basis(100)
            for name in names:
                if (f"{a}->{b}", name) in done:
                    continue
                t = time.perf_counter()
                res = tfm.match(Y, X, **CANDIDATES[name])
                sec = time.perf_counter() - t
                geo = geos.setdefault(b, GeodesicDistances(sb))
                err = 100 * float(geodesic_error(sb, res.p2p_s2t, ca[rows], cb[rows], geo=geo).mean())
                core = torch.as_tensor(X.to_core[res.p2p_s2t[Y.from_core]])  # the prepared shapes' vertices
                orth = float(orthogonality_error(core, bx.evecs, by.evecs, by.mass))
                rec = dict(pair=f"{a}->{b}", cand=name, error=err, orth=orth, s=sec)
                done[(rec["pair"], name)] = rec
                out.write(json.dumps(rec) + "\n")
                out.flush()
            print(f"{a} -> {b}: " + "  ".join(f"{n} {done[(f'{a}->{b}', n)]['error']:.2f}/"
                                              f"{done[(f'{a}->{b}', n)]['orth']:.3f}" for n in names), flush=True)
    keys = [f"{a}->{b}" for a, b in pairs]
    err = np.array([[done[(k, n)]["error"] for n in names] for k in keys])
    orth = np.array([[done[(k, n)]["orth"] for n in names] for k in keys])
    sec = np.array([[done[(k, n)]["s"] for n in names] for k in keys])
    print(f"\n{len(keys)} FAUST_r pairs, exact errors x100\n")
    print("| candidates | mean | median | pairs > 8 | picked by ground truth | s / pair |")
    print("|---|---|---|---|---|---|")
    for r in (1, 2, 3):
        for combo in itertools.combinations(range(len(names)), r):
            c = list(combo)
            pick = np.array(c)[orth[:, c].argmin(1)]
            e = err[np.arange(len(keys)), pick]
            label = " + ".join(names[i] for i in c)
            print(f"| {label} | {e.mean():.2f} | {np.median(e):.2f} | {(e > 8).sum()} | {err[:, c].min(1).mean():.2f} "
                  f"| {sec[:, c].sum(1).mean():.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
