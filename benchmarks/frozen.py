#!/usr/bin/env python
"""A shipped model run frozen (numpy, no torch: :mod:`torchfmap.frozen`) against the same model on
torch, on FAUST_r test pairs: the same maps?

    python benchmarks/frozen.py [--models pretrained,pretrained_pointcloud] [--every 19] [--limit 20]

For each model and pair, ``torchfmap.match`` runs twice on the same prepared shapes: with the
:class:`~torchfmap.nn.FMapNet` of :func:`torchfmap.load_model` (the torch path) and with the
model's name (the frozen path, what the command line runs). A model whose name ends in
``pointcloud`` is matched between the face-less point clouds of the vertices. Printed: the share
of source vertices mapped to the same target vertex, the mean geodesic error ×100 (exact
geodesics) of each path, and the seconds a pair (bases cached, warm process).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from _results import FAUST_R, existing_data

import torchfmap as tfm
from torchfmap.data import faust_split, pairs as all_pairs, read_vts
from torchfmap.eval import GeodesicDistances, evaluate_pairs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--models", default="pretrained,pretrained_pointcloud")
    ap.add_argument("--every", type=int, default=19, help="every N-th of the 380 test pairs")
    ap.add_argument("--limit", type=int, default=20, help="at most this many pairs")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    pair_list = all_pairs(faust_split("test"))[:: args.every][: args.limit]
    names = sorted({n for p in pair_list for n in p})
    meshes = {n: tfm.load_shape(data / "off" / f"{n}.off") for n in names}
    corr = {n: read_vts(data / "corres" / f"{n}.vts") for n in names}
    geo = {n: GeodesicDistances(meshes[n]) for n in names}
    print(f"{len(pair_list)} pairs of {len(names)} shapes\n")
    print("| model | shapes | same vertex | torch error ×100 | frozen error ×100 | torch s / pair | frozen s / pair |")
    print("|---|---|---|---|---|---|---|")
    for name in args.models.split(","):
        clouds = name.endswith("pointcloud")
        shapes = {n: tfm.PreparedShape(tfm.Shape(s.verts, None) if clouds else s) for n, s in meshes.items()}
        net = tfm.load_model(name)
        for n in names:  # warm-up: bases and operators
            tfm.match(shapes[n], shapes[n], name)
        same, errs, secs = [], {"torch": [], "frozen": []}, {"torch": 0.0, "frozen": 0.0}
        for a, b in pair_list:
            maps = {}
            for path, model in (("torch", net), ("frozen", name)):
                t0 = time.perf_counter()
                maps[path] = tfm.match(shapes[a], shapes[b], model).p2p_s2t
                secs[path] += time.perf_counter() - t0
            same.append(float(np.mean(maps["torch"] == maps["frozen"])))
            for path, e in zip(maps, evaluate_pairs({b: (meshes[b], geo[b])},
                                                     [(b, maps[p], corr[a], corr[b]) for p in maps])):
                errs[path].append(100 * float(e.mean()))
            print(f"  {name} {a} -> {b}: same {same[-1]:.3f}  torch {errs['torch'][-1]:.2f}  "
                  f"frozen {errs['frozen'][-1]:.2f}", file=sys.stderr, flush=True)
        n = len(pair_list)
        print(f"| {name} | {'point clouds' if clouds else 'meshes'} | {np.mean(same):.4f} (min {np.min(same):.4f}) "
              f"| {np.mean(errs['torch']):.3f} | {np.mean(errs['frozen']):.3f} | {secs['torch'] / n:.2f} "
              f"| {secs['frozen'] / n:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
