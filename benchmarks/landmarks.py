"""Landmarks on flipped pairs: torchfmap with 5 ground-truth landmarks vs pyFM with the same ones.

    python benchmarks/landmarks.py [--scan 60] [--threshold 8] [--extra tr_reg_081:tr_reg_093,...] [--no-pyfm]
                                   [--model pretrained]

Pairs: the FAUST_r pairs whose classical map (no landmarks) is flipped: the given ``--extra`` pairs
(default 081→093, 088→095, 089→090, pairs of the 080–099 ordered protocol: none of them is in
``test_pairs.txt`` in either direction) plus every pair among the first ``--scan`` of
``test_pairs.txt`` whose classical error is above ``--threshold``.

Landmarks: 5 rows r of the ground truth, source vertex ``ca[r]`` ↔ target vertex ``cb[r]``, the
rows of the points ``torchfmap.sampling.geodesic_farthest_points(A.verts, A.faces, 5, candidates=ca)``
chooses (on FAUST: head, feet, hands); ``--euclidean``: ``r = farthest_point_sampling(A.verts[ca], 5)``.

Rows per pair: torchfmap classical without landmarks, with them (``torchfmap.match(...,
landmarks=[[ca[r], cb[r]]])``), with ``--model NAME`` also the learned path with them
(``torchfmap.match(..., model=NAME, landmarks=...)``: the landmarks held through its ZoomOut), and
pyFM with the same landmarks, called as
``benchmarks/classical.py`` calls it (WKS 100 energies every 5th, K = 20, ZoomOut 20 → 100 by 5),
with ``FunctionalMapping.preprocess(..., landmarks=L)``: pyFM's ``L`` is ``[p, 2]`` with column 0 on
its mesh1 and column 1 on its mesh2; mesh1 is the target B and mesh2 the source A (so ``p2p_21``
is A → B), hence ``L = [[cb[r], ca[r]]]``. Before the table, pyFM with landmarks runs on an easy
pair (000 → 004) and must give a small error: a check that its output is read in the right
direction. Errors: mean geodesic error on B / √area(B) × 100 (exact geodesics).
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
from torchfmap.data import read_pairs_file, read_vts
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.sampling import farthest_point_sampling, geodesic_farthest_points

EXTRA = "tr_reg_081:tr_reg_093,tr_reg_088:tr_reg_095,tr_reg_089:tr_reg_090"


def run_pyfm(sa, sb, landmarks_ab: np.ndarray | None = None) -> np.ndarray:
    """pyFM's map A → B ``[n_A]`` with benchmarks/classical.py's settings; ``landmarks_ab``:
    ``[L, 2]`` (vertex of A, vertex of B)."""
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    m1 = TriMesh(sb.verts, sb.faces, area_normalize=True, center=True)  # mesh1 = target B
    m2 = TriMesh(sa.verts, sa.faces, area_normalize=True, center=True)  # mesh2 = source A
    fm = FunctionalMapping(m1, m2)
    lm = None if landmarks_ab is None else np.asarray(landmarks_ab)[:, ::-1].copy()  # (mesh1 = B, mesh2 = A)
    fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, landmarks=lm, verbose=False)
    fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=0.0, verbose=False)
    FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
    return fm.get_p2p(FM=FM, n_jobs=1)  # p2p_21: for each vertex of mesh2 (A), its vertex on mesh1 (B)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--scan", type=int, default=60, help="first N pairs of test_pairs.txt to search for flips")
    ap.add_argument("--threshold", type=float, default=8.0, help="classical error above which a pair counts as flipped")
    ap.add_argument("--extra", default=EXTRA, help="comma-separated SOURCE:TARGET pairs always included")
    ap.add_argument("--n-landmarks", type=int, default=5)
    ap.add_argument("--euclidean", action="store_true",
                    help="choose the landmarks by Euclidean instead of geodesic farthest-point sampling")
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--model", default=None, help="also match with this model and the same landmarks")
    ap.add_argument("--out", default=None, help="per-pair results (JSON lines, resumed; default "
                    "runs/bench/landmarks_geodesic.jsonl, or landmarks.jsonl with --euclidean)")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    shapes, corr, geos = {}, {}, {}
    net = None if args.model is None else tfm.load_model(args.model)

    def get(name):
        if name not in shapes:
            shapes[name] = tfm.load_shape(data / "off" / f"{name}.off")
            corr[name] = read_vts(data / "corres" / f"{name}.vts", shapes[name].n_verts)
        return shapes[name]

    def error(b, p2p, a):
        if b not in geos:
            geos.clear()  # one exact solver alive at a time
            geos[b] = GeodesicDistances(get(b))
        return 100 * float(geodesic_error(get(b), p2p, corr[a], corr[b], geo=geos[b]).mean())

    def landmarks(a, b):
        if args.euclidean:
            r = farthest_point_sampling(get(a).verts[corr[a]], args.n_landmarks)
        else:
            row_of = {int(v): i for i, v in enumerate(corr[a])}
            picked = geodesic_farthest_points(get(a).verts, get(a).faces, args.n_landmarks, candidates=corr[a])
            r = np.array([row_of[int(v)] for v in picked])
        return np.stack([corr[a][r], corr[b][r]], 1)

    out = Path(args.out or f"runs/bench/landmarks{'' if args.euclidean else '_geodesic'}.jsonl")
    done = load_results(out, lambda r: (r["method"], r["source"], r["target"]))
    log = open(out, "a")

    def run(method, a, b):
        key = (method, a, b)
        if key not in done:
            sa, sb = get(a), get(b)
            t = time.perf_counter()
            if method == "torchfmap":
                p2p = tfm.match(sa, sb).p2p_s2t
            elif method == "torchfmap+lm":
                p2p = tfm.match(sa, sb, landmarks=landmarks(a, b)).p2p_s2t
            elif net is not None and method == f"{args.model}+lm":
                p2p = tfm.match(sa, sb, net, landmarks=landmarks(a, b)).p2p_s2t
            elif method == "pyFM+lm":
                p2p = run_pyfm(sa, sb, landmarks(a, b))
            else:
                raise ValueError(method)
            sec = time.perf_counter() - t
            done[key] = r = {"method": method, "source": a, "target": b, "error": error(b, p2p, a), "seconds": sec}
            log.write(json.dumps(r) + "\n")
            log.flush()
            print(f"  {method:13s} {a} -> {b}: {r['error']:6.2f}  {sec:5.2f} s", flush=True)
        return done[key]

    # Direction check of pyFM's output on an easy pair.
    if not args.no_pyfm:
        chk = run("pyFM+lm", "tr_reg_000", "tr_reg_004")
        ok = chk["error"] < 5
        print(f"pyFM direction check 000 -> 004 with landmarks: {chk['error']:.2f} ({'ok' if ok else 'FAILED'})")
        if not ok:
            return 1

    listed = read_pairs_file(data / "test_pairs.txt")
    chosen = [tuple(p.split(":")) for p in args.extra.split(",") if p]
    for a, b in chosen:
        where = "listed" if (a, b) in listed else ("listed reversed" if (b, a) in listed else "not in test_pairs.txt")
        print(f"  extra pair {a} -> {b}: {where}")
    print(f"searching the first {args.scan} pairs of test_pairs.txt for classical errors > {args.threshold}")
    for a, b in listed[: args.scan]:
        if run("torchfmap", a, b)["error"] > args.threshold and (a, b) not in chosen:
            chosen.append((a, b))
    methods = ["torchfmap", "torchfmap+lm"] + ([f"{args.model}+lm"] if net is not None else []) + ([] if args.no_pyfm else ["pyFM+lm"])
    for a, b in chosen:
        for m in methods:
            run(m, a, b)
    log.close()

    print(f"\n{len(chosen)} flipped pairs, {args.n_landmarks} ground-truth landmarks (farthest-point rows of the correspondence)\n")
    print("| pair | " + " | ".join(f"{m} error ×100 | s" for m in methods) + " |")
    print("|---|" + "---|---|" * len(methods))
    for a, b in chosen:
        cells = " | ".join(f"{done[(m, a, b)]['error']:.2f} | {done[(m, a, b)]['seconds']:.1f}" for m in methods)
        print(f"| {a[-3:]} → {b[-3:]} | {cells} |")
    means = {m: (np.mean([done[(m, a, b)]["error"] for a, b in chosen]), np.mean([done[(m, a, b)]["seconds"] for a, b in chosen]))
             for m in methods}
    print("| **mean** | " + " | ".join(f"**{means[m][0]:.2f}** | {means[m][1]:.1f}" for m in methods) + " |")
    worst = max(done[("torchfmap+lm", a, b)]["error"] for a, b in chosen)
    print(f"\ntarget: every torchfmap+lm pair <= 2.5: {'met' if worst <= 2.5 else 'NOT met'} (worst {worst:.2f})")
    if net is not None:
        worst_m = max(done[(f"{args.model}+lm", a, b)]["error"] for a, b in chosen)
        print(f"with --model {args.model}: every pair <= 2.5: {'met' if worst_m <= 2.5 else 'NOT met'} (worst {worst_m:.2f})")
    if not args.no_pyfm:
        ok = means["torchfmap+lm"][0] <= means["pyFM+lm"][0]
        print(f"target: torchfmap+lm mean <= pyFM+lm mean: {'met' if ok else 'NOT met'} "
              f"({means['torchfmap+lm'][0]:.2f} vs {means['pyFM+lm'][0]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
