#!/usr/bin/env python
"""Learned models on FAUST_r as meshes and as point clouds: how much a model loses to the
point-cloud Laplacian, and what training on other discretisations buys back.

    python benchmarks/pointclouds.py --models runs/recipe_loss/baseline/last.ckpt runs/recipe_loss/discr/last.ckpt
        [--every 47] [--limit 8] [--refine none|zoomout]

Pairs: every ``--every``-th of the 380 ordered FAUST_r test pairs of 080–099 (``--limit`` of them),
each matched as meshes and as face-less point clouds of the same vertices by
``torchfmap.match(source, target, model=MODEL, refine=...)``. Exact geodesic errors on the mesh
target ×100; the table gives each model's means and the ratio point cloud / mesh.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import warnings

import numpy as np
from _results import FAUST_R, existing_data

import torchfmap as tfm
from torchfmap.data import pairs as all_pairs
from torchfmap.data import read_vts
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.shape import ShapeWarning


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--models", nargs="+", default=["pretrained"])
    ap.add_argument("--every", type=int, default=47)
    ap.add_argument("--limit", type=int, default=8)
    ap.add_argument("--refine", default="none", choices=["none", "zoomout"])
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    warnings.simplefilter("ignore", ShapeWarning)  # a duplicate point or two merged in the clouds
    pairs = all_pairs([f"tr_reg_{i:03d}" for i in range(80, 100)])[::args.every][:args.limit]
    nets = {m: tfm.load_model(m) for m in args.models}
    errs = {(m, kind): [] for m in args.models for kind in ("mesh", "cloud")}
    for a, b in pairs:
        sa, sb = (tfm.load_shape(data / "off" / f"{n}.off") for n in (a, b))
        clouds = (tfm.Shape(sa.verts, None, name=f"{a}_pc"), tfm.Shape(sb.verts, None, name=f"{b}_pc"))
        ca, cb = (read_vts(data / "corres" / f"{n}.vts", s.n_verts) for n, s in ((a, sa), (b, sb)))
        geo = GeodesicDistances(sb)
        line = []
        for m, net in nets.items():
            for kind, (s, t) in (("mesh", (sa, sb)), ("cloud", clouds)):
                p2p = tfm.match(s, t, model=net, refine=args.refine).p2p_s2t
                errs[(m, kind)].append(100 * float(geodesic_error(sb, p2p, ca, cb, geo=geo).mean()))
                line.append(f"{kind} {errs[(m, kind)][-1]:6.2f}")
        print(f"  {a} -> {b}: " + "  ".join(line), flush=True)
    print(f"\n| model | meshes | point clouds | ratio | pairs (refine={args.refine}) |")
    print("|---|---|---|---|---|")
    for m in args.models:
        e_m, e_c = np.mean(errs[(m, "mesh")]), np.mean(errs[(m, "cloud")])
        print(f"| {m} | {e_m:.2f} | {e_c:.2f} | {e_c / e_m:.2f}× | {len(pairs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
