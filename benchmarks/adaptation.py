#!/usr/bin/env python
"""Test-time adaptation: the shipped model with and without per-pair fine-tuning, on sets it did and
did not train for.

    python benchmarks/adaptation.py [--steps 30] [--every 47] [--limit 8] [--sets faust,pointcloud,synthetic]
        [--model pretrained] [--shapes 80-99] [--refine zoomout] [--out runs/bench/adaptation.jsonl]
        [--png docs/adaptation.png]

Sets: ``faust``: every ``--every``-th of the 380 ordered FAUST_r test pairs of 080–099 (``--limit``
of them; ``--shapes 0-79``: of the training shapes' pairs instead); ``pointcloud``: the same pairs
as face-less point clouds (the FAUST_r vertices; the model was trained on meshes);
``decimated_pointcloud``: the same pairs as the vertices of their meshes decimated to half the faces
(``torchfmap.data.remesh_with_correspondence(shape, corr, "decimate")``: unevenly spread points,
denser where the surface curves, as scanners' are), ground truth moved to the nearest
vertex, errors on the decimated target mesh; ``decimated``: those decimated meshes with their faces
(what the uneven clouds' error compares with: the same points, read as a mesh); ``synthetic``:
consecutive pairs of 12 generated bodies (``torchfmap.data.shape_family(12, seed=3)``, identity
ground truth). Each pair is matched by
``torchfmap.match(source, target, model=..., finetune_steps=0 | --steps, refine=--refine)`` (by
default ZoomOut to 200 both ways; ``--refine features``: the network's map refined with its
features); errors are exact geodesic errors on the target ×100 (for a point cloud, on the mesh its
points are the vertices of, as published point-cloud tables measure them; ``--pc-heat``: heat
geodesics on the point cloud itself, which the figures before 2026-12-21 used). Records are appended to ``--out``
so an interrupted run resumes. ``--png``: the point-cloud pair with the largest error without
adaptation, drawn on its meshes: the source coloured by its coordinates, the target by those colours
through the map without and with adaptation.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from _results import FAUST_R, load_results

import torchfmap as tfm
from torchfmap.data import pairs as all_pairs
from torchfmap.data import read_vts, shape_family
from torchfmap.data.remesh import remesh_with_correspondence
from torchfmap.eval import geodesic_error
from torchfmap.shape import ShapeWarning


def cases(sets: list[str], data, every: int, limit: int, pc_heat: bool = False, shapes: range = range(80, 100),
          skip: int = 0):
    """``(set, name, source, target, corr_source, corr_target, measured_on)`` for every pair to run
    (``measured_on``: the shape whose geodesics measure the errors; ``shapes``: the FAUST_r ids paired;
    ``skip``: the first pairs of the selection left out, to split a run between processes)."""
    faust = [(a, b) for a, b in all_pairs([f"tr_reg_{i:03d}" for i in shapes])][::every][skip:skip + limit]
    decimated: dict[str, tuple] = {}

    def decimate(name: str, shape, corr):
        """The mesh at half its faces with its ground truth moved to the nearest vertex (an offset of
        about 0.5 x100, benchmarks/remeshing.py), once per shape: each shape is in many pairs."""
        if name not in decimated:
            decimated[name] = remesh_with_correspondence(shape, corr, "decimate")
        return decimated[name]

    for kind in [s for s in sets if s in ("faust", "pointcloud", "decimated", "decimated_pointcloud")]:
        if data is None:
            print(f"no FAUST_r at {FAUST_R}: set {kind} skipped", file=sys.stderr)
            continue
        for a, b in faust:
            sa, sb = (tfm.load_shape(data / "off" / f"{n}.off") for n in (a, b))
            ca, cb = (read_vts(data / "corres" / f"{n}.vts", s.n_verts) for n, s in ((a, sa), (b, sb)))
            if kind.startswith("decimated"):  # errors are then measured on the decimated target
                (sa, ca), (sb, cb) = decimate(a, sa, ca), decimate(b, sb, cb)
            mesh_b = sb
            if kind.endswith("pointcloud"):
                sa, sb = tfm.Shape(sa.verts, None, name=f"{a}_pc"), tfm.Shape(sb.verts, None, name=f"{b}_pc")
            yield kind, f"{a}->{b}", sa, sb, ca, cb, sb if pc_heat else mesh_b
    if "synthetic" in sets:
        bodies = shape_family(12, seed=3)
        ids = np.arange(bodies[0].n_verts)
        for i in range(0, 12, 2):
            yield "synthetic", f"{bodies[i].name}->{bodies[i + 1].name}", bodies[i], bodies[i + 1], ids, ids, bodies[i + 1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--model", default="pretrained")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--every", type=int, default=47)
    ap.add_argument("--limit", type=int, default=8)
    ap.add_argument("--skip", type=int, default=0, help="leave out the first N selected pairs (split a run)")
    ap.add_argument("--sets", default="faust,pointcloud,synthetic")
    ap.add_argument("--out", default="runs/bench/adaptation.jsonl")
    ap.add_argument("--pc-heat", action="store_true", help="measure point-cloud maps by heat geodesics on the point cloud")
    ap.add_argument("--refine", default="zoomout", choices=["zoomout", "features", "none"],
                    help="the matcher's refinement (default zoomout)")
    ap.add_argument("--png", default=None, help="draw the worst point-cloud pair before and after adaptation")
    ap.add_argument("--shapes", default="80-99",
                    help="FAUST_r ids to pair, FIRST-LAST (default the test shapes; 0-79: the training shapes, "
                         "where a choice can be made without the test set)")
    args = ap.parse_args()
    first, last = (int(v) for v in args.shapes.split("-"))
    warnings.simplefilter("ignore", ShapeWarning)  # the point clouds' one duplicate point is merged
    data = Path(args.data) if Path(args.data).exists() else None  # the generated set runs without it
    key = lambda r: (r["set"], r["pair"], r["steps"], r.get("refine", "zoomout"))  # noqa: E731
    done = load_results(args.out, key)
    model = tfm.load_model(args.model)
    with open(args.out, "a") as out:
        for kind, name, sa, sb, ca, cb, on in cases(args.sets.split(","), data, args.every, args.limit, args.pc_heat,
                                                             range(first, last + 1), args.skip):
            for steps in (0, args.steps):
                if (kind, name, steps, args.refine) in done:
                    continue
                t0 = time.perf_counter()
                res = tfm.match(sa, sb, model=model, finetune_steps=steps or None, refine=args.refine)
                sec = time.perf_counter() - t0
                err = 100 * float(geodesic_error(on, res.p2p_s2t, ca, cb).mean())
                rec = dict(set=kind, pair=name, steps=steps, refine=args.refine, error=err, method=res.method,
                           scores=res.scores, s=sec)
                done[key(rec)] = rec
                out.write(json.dumps(rec) + "\n")
                out.flush()
                print(f"  {kind:10s} {name:28s} steps {steps:3d}: {err:6.2f}  ({res.method}, {sec:.0f} s)", flush=True)
    print(f"\n| set | pairs | without | with {args.steps} steps | worst pair without → with | "
          "pairs better / worse (by > 0.05) | adapted map kept | s / pair with |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in args.sets.split(","):
        names = sorted({r["pair"] for r in done.values() if r["set"] == kind and r["steps"] == 0
                        and r.get("refine", "zoomout") == args.refine
                        and (kind, r["pair"], args.steps, args.refine) in done})
        if not names:
            continue
        e0 = np.array([done[(kind, n, 0, args.refine)]["error"] for n in names])
        e1 = np.array([done[(kind, n, args.steps, args.refine)]["error"] for n in names])
        kept = sum(done[(kind, n, args.steps, args.refine)]["method"] == "adapted" for n in names)
        sec = np.mean([done[(kind, n, args.steps, args.refine)]["s"] for n in names])
        w = int(np.argmax(e0))
        print(f"| {kind} | {len(names)} | {e0.mean():.2f} | {e1.mean():.2f} | {e0[w]:.2f} → {e1[w]:.2f} "
              f"({names[w]}) | {(e1 < e0 - 0.05).sum()} / {(e1 > e0 + 0.05).sum()} | {kept} | {sec:.0f} |")
        if args.png and kind == "pointcloud":
            draw(args.png, model, names[w], e0[w], e1[w], args.steps, data)
    return 0


def draw(path: str, model, pair: str, e0: float, e1: float, steps: int, data) -> None:
    from torchfmap.viz import coordinate_colors, render_shapes, transfer_colors

    a, b = pair.split("->")
    sa, sb = (tfm.load_shape(data / "off" / f"{n}.off") for n in (a, b))
    pa, pb = tfm.Shape(sa.verts, None, name=f"{a}_pc"), tfm.Shape(sb.verts, None, name=f"{b}_pc")
    colors = coordinate_colors(sa.verts)
    maps = [tfm.match(pa, pb, model=model, finetune_steps=n or None).p2p_s2t for n in (0, steps)]
    render_shapes([sa, sb, sb], [colors] + [transfer_colors(colors, sb, m) for m in maps], path,
                  f"{a} → {b} as point clouds, the shipped model",
                  titles=[f"source {a}", f"as trained: {e0:.2f}", f"adapted, {steps} steps: {e1:.2f}"])
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
