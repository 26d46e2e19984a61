#!/usr/bin/env python
"""Robustness to remeshing: the same FAUST_r test pairs on the shapes as given and remeshed.

    python benchmarks/remeshing.py [--model pretrained] [--every 9] [--classical] [--write DIR]

The 20 test shapes (080–099) are remeshed two ways (:mod:`torchfmap.data.remesh`): quadric
decimation to half the faces (~2.5k vertices) and the same decimation followed by a midpoint
subdivision (~10k vertices, no edge in common with the original triangulation). Ground truth is
transferred by nearest vertex; the table reports that transfer's own offset (it is added to every
error) next to the mean geodesic errors (×100, normalised by √area) of the model alone and with
ZoomOut (and of the classical pipeline with ``--classical``), and the ratio of each to its error on
the original meshes. Every ``--every``-th of the 380 ordered pairs is used (43 by default), the
same pairs for every mesh set; source and target are both remeshed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import torchfmap as tfm
from torchfmap.data import faust_split, pairs as all_pairs, read_vts, write_dataset
from torchfmap.data.remesh import ground_truth_offset, remesh_with_correspondence
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.learned import load_model
from torchfmap.matching import match_with_model
from torchfmap.matching import match_shapes

from _results import FAUST_R, existing_data

VARIANTS = ("original", "decimate", "decimate+subdivide")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--model", default="pretrained")
    ap.add_argument("--every", type=int, default=9, help="use every N-th of the 380 ordered test pairs")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--classical", action="store_true", help="also run the classical pipeline")
    ap.add_argument("--k-final", type=int, default=None, help="ZoomOut target size (default: zoomout_size of the model's k)")
    ap.add_argument("--write", default=None, metavar="DIR", help="also write each remeshed set as DIR/VARIANT/{off,corres}")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    names = faust_split("test")
    pair_list = all_pairs(names)[:: args.every]
    model = load_model(args.model)
    base = {n: tfm.load_shape(data / "off" / f"{n}.off") for n in names}
    corr = {n: read_vts(data / "corres" / f"{n}.vts") for n in names}
    methods = ["model", "model+zoomout"] + (["classical"] if args.classical else [])
    rows, reference = [], {}
    for variant in args.variants.split(","):
        t0 = time.perf_counter()
        if variant == "original":
            shapes, gts, offset = base, corr, 0.0
        else:
            remeshed = {n: remesh_with_correspondence(base[n], corr[n], variant) for n in names}
            shapes, gts = ({n: r[i] for n, r in remeshed.items()} for i in (0, 1))
            offset = float(np.mean([ground_truth_offset(base[n], corr[n], shapes[n], gts[n]) for n in names]))
            if args.write:
                write_dataset(Path(args.write) / variant.replace("+", "_"), [shapes[n] for n in names], [gts[n] for n in names], pair_list)
        n_verts = int(np.mean([s.n_verts for s in shapes.values()]))
        print(f"{variant}: {n_verts} vertices on average (remeshing {time.perf_counter() - t0:.1f} s)", flush=True)
        geos = {}
        for method in methods:
            errs, secs = [], []
            for a, b in pair_list:
                t = time.perf_counter()
                if method == "classical":
                    p2p = match_shapes(shapes[a], shapes[b]).p2p_s2t
                else:
                    p2p = (match_with_model(shapes[a], shapes[b], model, k_final=args.k_final or "auto", step=5)
                           if method == "model+zoomout" else match_with_model(shapes[a], shapes[b], model, refine="none")).p2p_s2t
                secs.append(time.perf_counter() - t)
                geos.setdefault(b, GeodesicDistances(shapes[b]))
                errs.append(100 * evaluate_pairs({b: (shapes[b], geos[b])}, [(b, p2p, gts[a], gts[b])])[0].mean())
            mean = float(np.mean(errs))
            reference.setdefault(method, mean)
            rows.append((variant, n_verts, method, len(errs), mean, float(np.median(errs)), mean / reference[method],
                         100 * offset, float(np.mean(secs))))
            print(f"  {method:14s} mean {mean:6.2f}  median {np.median(errs):5.2f}  {np.mean(secs):5.2f} s/pair", flush=True)
    print(f"\nmodel: {args.model}; {len(pair_list)} pairs (every {args.every}th ordered pair of 080-099)\n")
    print("| meshes | vertices | method | pairs | mean error ×100 | median | ratio to original | GT transfer offset ×100 | s / pair |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.2f} | {r[7]:.2f} | {r[8]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
