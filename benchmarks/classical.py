"""Classical pipeline: torchfmap vs pyFM on the same FAUST_r pairs, in one run.

    python benchmarks/classical.py [--pairs test|faust_test|both] [--limit N] [--every N] [--no-pyfm] [--reuse-bases]

For each pair (A, B) both methods map every vertex of A to a vertex of B, starting from the
shapes in memory, with WKS (100 energies, every 5th), k = 20 and ZoomOut 20 → 100 in steps of 5.
By default each pair computes its bases from scratch (the torchfmap cache is disabled, pyFM gets
new meshes), so the seconds are end to end. ``--reuse-bases`` computes each shape's basis once
(torchfmap's disk cache, pyFM's processed ``TriMesh``): the errors are the same, the run over all
680 pairs much shorter, and the seconds then exclude the bases. Errors are mean geodesic errors on
B normalised by √area(B), ×100, computed by the same code for both, all pairs with the same
target sharing its geodesic solves.
"""
from __future__ import annotations

import os

# One BLAS/OpenMP thread for both methods unless the caller says otherwise: on the shared 2-core
# machine pyFM's multi-threaded scipy calls oversubscribed the CPU and ran ~6x slower per pair.
# Must be set before numpy (and torch) are imported.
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
from torchfmap.data import faust_split, pairs as all_pairs, read_pairs_file
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.matching import match_shapes



def run_pyfm(sa, sb, args, meshes=None):
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    def mesh(s):
        if meshes is None:
            return TriMesh(s.verts, s.faces, area_normalize=True, center=True)
        if s.name not in meshes:
            meshes[s.name] = TriMesh(s.verts, s.faces, area_normalize=True, center=True)
        return meshes[s.name]

    # mesh1 = target B, mesh2 = source A: pyFM's p2p_21 is then A → B.
    m1, m2 = mesh(sb), mesh(sa)
    fm = FunctionalMapping(m1, m2)
    fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, verbose=False)
    fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=args.pyfm_orient, verbose=False)
    FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
    return fm.get_p2p(FM=FM, n_jobs=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--pairs", choices=["test", "faust_test", "both"], default="both")
    ap.add_argument("--limit", type=int, default=None, help="first N pairs of each set")
    ap.add_argument("--every", type=int, default=1, help="every N-th pair of each set (spread over all shapes)")
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--pyfm-orient", type=float, default=0.0)
    ap.add_argument("--reuse-bases", action="store_true", help="compute each shape's basis once (seconds then exclude bases)")
    ap.add_argument("--out", default="runs/bench/classical.jsonl",
                    help="per-pair results (JSON lines); an existing file is resumed, so use a new name for a "
                        "run with other settings")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    sets = {}
    if args.pairs in ("test", "both"):
        sets["test_pairs.txt (300)"] = read_pairs_file(data / "test_pairs.txt")
    if args.pairs in ("faust_test", "both"):
        sets["080-099 ordered (380)"] = all_pairs(faust_split("test"))
    shapes, corr = {}, {}

    def get(name):
        if name not in shapes:
            shapes[name] = tfm.load_shape(data / "off" / f"{name}.off")
            corr[name] = np.loadtxt(data / "corres" / f"{name}.vts", dtype=np.int64) - 1
        return shapes[name]

    methods = ["torchfmap"] + ([] if args.no_pyfm else ["pyFM"])
    meshes = {} if args.reuse_bases else None
    # Results go to a JSON-lines file as they come, so an interrupted run resumes where it stopped.
    out = Path(args.out)
    done = load_results(out, lambda r: (r["set"], r["method"], r["source"], r["target"]))
    rows = []
    with open(out, "a") as log:
        for set_name, pair_list in sets.items():
            pair_list = pair_list[:: args.every][: args.limit] if args.limit else pair_list[:: args.every]
            # Pairs sorted by target: one geodesic solver alive at a time.
            order = sorted(range(len(pair_list)), key=lambda j: pair_list[j][1])
            geo_name, geo = None, None
            for j in order:
                a, b = pair_list[j]
                for method in methods:
                    key = (set_name, method, a, b)
                    if key in done:
                        continue
                    sa, sb = get(a), get(b)
                    t = time.perf_counter()
                    if method == "torchfmap":
                        p2p = match_shapes(sa, sb, cache=args.reuse_bases).p2p_s2t
                    else:
                        p2p = run_pyfm(sa, sb, args, meshes)
                    sec = time.perf_counter() - t
                    if geo_name != b:
                        geo_name, geo = b, GeodesicDistances(sb)
                    err = 100 * float(evaluate_pairs({b: (sb, geo)}, [(b, p2p, corr[a], corr[b])])[0].mean())
                    done[key] = r = {"set": set_name, "method": method, "source": a, "target": b, "error": err, "seconds": sec}
                    log.write(json.dumps(r) + "\n")
                    log.flush()
                    print(f"  {method:9s} {a} -> {b}: {err:6.2f}  {sec:5.2f} s", flush=True)
            for method in methods:
                res = [done[(set_name, method, a, b)] for a, b in pair_list if (set_name, method, a, b) in done]
                errs = np.array([r["error"] for r in res])
                secs = np.array([r["seconds"] for r in res])
                worst = res[int(np.argmax(errs))]
                print(f"  {method}: mean {errs.mean():.2f}, worst {worst['source']} -> {worst['target']} ({errs.max():.2f}), "
                      f"{np.mean(errs > 10) * 100:.0f} % of pairs above 10", flush=True)
                rows.append((set_name, method, len(res), float(errs.mean()), float(np.median(errs)), float(secs.mean())))
    print("\n| pairs | method | n | mean error ×100 | median | s / pair |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
