"""A morphable model of FAUST_r: shapes brought to a template's vertices, Procrustes, PCA, modes rendered.

    python benchmarks/morphable.py [--data ../shared/data/FAUST_r] [--template tr_reg_000]
                                    [--collection people|poses|all] [--pose 0] [--person 0]
                                    [--modes 3] [--keep-scale] [--png runs/bench/morphable_people.png]

``people``: the 10 people in one pose (``--pose``), a body-shape model; ``poses``: one person's 10
poses (``--person``), a pose model; ``all``: the 100 scans. Each shape is resampled at the template's
vertices through the ground truth (``corres/*.vts``: template vertex → shape vertex; the template
vertices no ``.vts`` row covers are filled by harmonic interpolation over the template mesh), aligned
by generalised Procrustes (vertex areas of the template as weights; scale removed unless
``--keep-scale``) and analysed by PCA.

Printed: the variance of each mode (share of the total, and √variance as the RMS vertex displacement
at 1σ), the Procrustes residual spread, and the leave-one-out reconstruction error with 1..``--modes``
modes (a shape left out of the model, projected on its modes: RMS vertex error, in the units of the
aligned shapes and ÷ √area of the mean ×100). Written: mean and ±2σ along the first modes (``--png``).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import FAUST_R, existing_data

from torchfmap.analysis import (
    generalized_procrustes,
    pca,
    pca_coefficients,
    render_modes,
    to_template,
)
from torchfmap.data.datasets import ground_truth_map, read_vts
from torchfmap.operators import face_areas, mass_matrix
from torchfmap.shape import load_shape


def collection_names(kind: str, pose: int, person: int) -> list[str]:
    if kind == "people":
        ids = [10 * p + pose for p in range(10)]
    elif kind == "poses":
        ids = [10 * person + q for q in range(10)]
    else:
        ids = list(range(100))
    return [f"tr_reg_{i:03d}" for i in ids]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--template", default="tr_reg_000")
    ap.add_argument("--collection", choices=("people", "poses", "all"), default="people")
    ap.add_argument("--pose", type=int, default=0, help="the pose of the 'people' collection")
    ap.add_argument("--person", type=int, default=0, help="the person of the 'poses' collection")
    ap.add_argument("--modes", type=int, default=3)
    ap.add_argument("--keep-scale", action="store_true", help="remove only position and orientation")
    ap.add_argument("--png", default=None, help="default runs/bench/morphable_<collection>.png ('' for none)")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    t0 = time.perf_counter()
    template = load_shape(data / "off" / f"{args.template}.off")
    corr_t = read_vts(data / "corres" / f"{args.template}.vts", template.n_verts)
    names = collection_names(args.collection, args.pose, args.person)
    verts, maps = [], []
    for name in names:
        s = load_shape(data / "off" / f"{name}.off")
        corr = read_vts(data / "corres" / f"{name}.vts", s.n_verts)
        verts.append(s.verts)
        maps.append(ground_truth_map(corr, corr_t, template.n_verts).p2p_yx)  # template vertex -> shape vertex
    covered = float(np.mean(maps[0] >= 0))
    common = to_template(verts, maps, template)
    weights = mass_matrix(template.verts, template.faces)
    aligned, mean = generalized_procrustes(common, scale=not args.keep_scale, weights=weights)
    k = min(args.modes, len(names) - 1)
    m, modes, var = pca(aligned, len(names) - 1, weights=weights)
    total = float(var.sum())
    sqrt_area = float(np.sqrt(face_areas(m, template.faces).sum()))
    print(f"{args.collection}: {len(names)} shapes on {template.n_verts} template vertices "
          f"({100 * covered:.0f} % covered by the .vts rows, the rest harmonic), "
          f"scale {'kept' if args.keep_scale else 'removed'}, {time.perf_counter() - t0:.1f} s")
    w = weights / weights.sum()
    spread = np.sqrt(np.einsum("bnd,n->b", (aligned - mean) ** 2, w))
    print(f"Procrustes residual (RMS vertex distance to the mean): mean {spread.mean():.4f}, max {spread.max():.4f} "
          f"(mean shape √area {sqrt_area:.4f})")
    for i in range(k):
        print(f"mode {i + 1}: {100 * var[i] / total:5.1f} % of the variance, 1σ = {np.sqrt(var[i]):.4f} RMS "
              f"({100 * np.sqrt(var[i]) / sqrt_area:.2f} ×100 ÷ √area)")
    # Leave-one-out generalisation: how well a model of the others explains a new shape.
    loo = np.zeros((len(names), k + 1))
    for j in range(len(names)):
        rest = np.delete(aligned, j, axis=0)
        mj, uj, _ = pca(rest, min(k, len(rest) - 1), weights=weights)
        x = aligned[j]
        coef = pca_coefficients(x, mj, uj, weights=weights)
        for q in range(min(k, len(rest) - 1) + 1):
            rec = mj + np.einsum("k,knd->nd", coef[:q], uj[:q])
            loo[j, q] = np.sqrt(np.einsum("nd,n->", (x - rec) ** 2, w))
    print("leave-one-out RMS error with 0.." + str(k) + " modes: " +
          ", ".join(f"{e:.4f} ({100 * e / sqrt_area:.2f})" for e in loo.mean(0)))
    png = f"runs/bench/morphable_{args.collection}.png" if args.png is None else args.png
    if png:
        what = {"people": f"10 people, pose {args.pose}", "poses": f"person {args.person}, 10 poses",
                "all": "100 scans"}[args.collection]
        render_modes(m, modes, var, template.faces, png, n_modes=k, title=f"FAUST_r morphable model: {what}")
        print(f"wrote {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
