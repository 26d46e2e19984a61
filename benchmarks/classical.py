"""Classical pipeline: torchfmap vs pyFM on the same FAUST_r pairs, in one run.

    python benchmarks/classical.py [--pairs test|faust_test|both] [--limit N] [--no-pyfm]

For each pair (A, B) both methods map every vertex of A to a vertex of B, starting from the
shapes on disk (bases included in the time: the torchfmap cache is disabled here), with WKS (100
energies, every 5th), k = 20 and ZoomOut 20 → 100 in steps of 5. Errors are mean geodesic errors on
B normalised by √area(B), ×100, computed by the same code for both.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import torchfmap as tfm
from torchfmap.data import faust_split, pairs as all_pairs, read_pairs_file
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.pipeline import match_shapes

ROOT = Path(__file__).resolve().parents[1]


def run_pyfm(sa, sb, args):
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    # mesh1 = target B, mesh2 = source A: pyFM's p2p_21 is then A → B.
    m1 = TriMesh(sb.verts, sb.faces, area_normalize=True, center=True)
    m2 = TriMesh(sa.verts, sa.faces, area_normalize=True, center=True)
    fm = FunctionalMapping(m1, m2)
    fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, verbose=False)
    fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=args.pyfm_orient, verbose=False)
    FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
    return fm.get_p2p(FM=FM, n_jobs=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "FAUST_r"))
    ap.add_argument("--pairs", choices=["test", "faust_test", "both"], default="both")
    ap.add_argument("--limit", type=int, default=None, help="first N pairs of each set")
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--pyfm-orient", type=float, default=0.0)
    args = ap.parse_args()
    data = Path(args.data)
    if not data.exists():
        print(f"no FAUST_r at {data}", file=sys.stderr)
        return 2
    sets = {}
    if args.pairs in ("test", "both"):
        sets["test_pairs.txt (300)"] = read_pairs_file(data / "test_pairs.txt")
    if args.pairs in ("faust_test", "both"):
        sets["080-099 ordered (380)"] = all_pairs(faust_split("test"))
    shapes, corr, geos = {}, {}, {}

    def get(name):
        if name not in shapes:
            shapes[name] = tfm.load_shape(data / "off" / f"{name}.off")
            corr[name] = np.loadtxt(data / "corres" / f"{name}.vts", dtype=np.int64) - 1
        return shapes[name]

    methods = ["torchfmap"] + ([] if args.no_pyfm else ["pyFM"])
    rows = []
    for set_name, pair_list in sets.items():
        pair_list = pair_list[: args.limit] if args.limit else pair_list
        for method in methods:
            errs, secs = [], []
            for a, b in pair_list:
                sa, sb = get(a), get(b)
                t = time.perf_counter()
                if method == "torchfmap":
                    p2p = match_shapes(sa, sb, cache=False).p2p
                else:
                    p2p = run_pyfm(sa, sb, args)
                secs.append(time.perf_counter() - t)
                if b not in geos:
                    geos[b] = GeodesicDistances(sb)
                errs.append(evaluate_pairs({b: (sb, geos[b])}, [(b, p2p, corr[a], corr[b])])[0].mean() * 100)
                print(f"  {method:9s} {a} -> {b}: {errs[-1]:6.2f}  {secs[-1]:5.2f} s", flush=True)
            rows.append((set_name, method, len(pair_list), float(np.mean(errs)), float(np.median(errs)), float(np.mean(secs))))
    print("\n| pairs | method | n | mean error ×100 | median | s / pair |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
