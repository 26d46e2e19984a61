"""Shape space of FAUST_r from shape differences to a base shape (Rustamov et al. 2013).

    python benchmarks/shape_space.py [--data ../shared/data/FAUST_r] [--base tr_reg_000] [--k 30] [--ky 60]
                                     [--maps gt|pretrained] [--png runs/bench/shape_space.png]

Every shape ``i`` of ``off/`` (100 scans: person ``i // 10``, pose ``i % 10``) is prepared (unit area),
and the map from the base X to it comes from the ground truth (``corres/*.vts``; the vertices the
``.vts`` rows miss follow their nearest covered vertex) or, with ``--maps pretrained``, from
``torchfmap.match(shape, base, model="pretrained")``. Then ``C = C_xy`` ``[ky, k]`` (``Φ_y⁺ Π_yx Φ_x``,
``ky > k`` so that the truncation does not eat the high modes), the area difference ``V = CᵀC`` and
the conformal difference ``R = Λ_x⁺ CᵀΛ_yC`` ``[k, k]`` on the base's basis, their log-Euclidean
features, and a PCA embedding.

Printed: for each difference, the leave-one-out nearest-neighbour accuracy of pose and of person, in
the full feature space and in the 2-D embedding, and the silhouette of each labelling (full space);
chance is 0.10. Written: the embedding coloured by pose and by person (``--png``), and the leading
eigenfunctions of both differences for one pair (``--png`` with ``_regions``), the regions where
that shape differs most from the base.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import FAUST_R, existing_data

from torchfmap.analysis import (
    area_ratio,
    difference_features,
    distortion_functions,
    render_functions,
    shape_space,
)
from torchfmap.data.datasets import ground_truth_map, read_vts
from torchfmap.fmap import (
    pointmap_to_fmap,
    shape_difference_area,
    shape_difference_conformal,
)
from torchfmap.prepared import PreparedShape

ROOT = Path(__file__).resolve().parents[1]


def prepare(path: Path) -> PreparedShape:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate-vertex repairs of some FAUST_r meshes
        return PreparedShape.load(path)


def gt_map(data: Path, x: PreparedShape, y: PreparedShape) -> np.ndarray:
    """``p2p_yx`` ``[n_y]`` on the prepared vertices, from the ``.vts`` rows; uncovered vertices of Y
    take the image of their nearest covered vertex."""
    from scipy.spatial import cKDTree

    cx = x.to_core[read_vts(data / "corres" / f"{x.name}.vts", x.n_original)]
    cy = y.to_core[read_vts(data / "corres" / f"{y.name}.vts", y.n_original)]
    p2p = ground_truth_map(cx, cy, y.n_verts).p2p_yx
    known = np.flatnonzero(p2p >= 0)
    _, nn = cKDTree(y.verts[known]).query(y.verts[p2p < 0])
    p2p[p2p < 0] = p2p[known[nn]]
    return p2p


def loo_nn_accuracy(F: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out 1-nearest-neighbour accuracy of ``labels`` ``[B]`` from features ``[B, f]``."""
    D = np.linalg.norm(F[:, None] - F[None], axis=-1)
    np.fill_diagonal(D, np.inf)
    return float(np.mean(labels[D.argmin(1)] == labels))


def silhouette(F: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette ``(b − a) / max(a, b)`` (a: mean distance within the class, b: to the nearest other class)."""
    D = np.linalg.norm(F[:, None] - F[None], axis=-1)
    s = []
    for i in range(len(F)):
        same = labels == labels[i]
        same[i] = False
        a = D[i, same].mean()
        b = min(D[i, labels == c].mean() for c in np.unique(labels) if c != labels[i])
        s.append((b - a) / max(a, b))
    return float(np.mean(s))


def plot(coords: dict, pose: np.ndarray, person: np.ndarray, explained: dict, path: Path, title: str) -> None:
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    from torchfmap.viz import _save

    fig = Figure(figsize=(9.5, 8.5), dpi=110)
    axes = fig.subplots(2, 2)
    cmap = colormaps["tab10"]
    for r, kind in enumerate(coords):
        for c, (name, lab) in enumerate((("pose", pose), ("person", person))):
            ax = axes[r, c]
            xy = coords[kind]
            for v in np.unique(lab):
                sel = lab == v
                ax.scatter(xy[sel, 0], xy[sel, 1], color=cmap(int(v) % 10), s=26, label=str(v), edgecolors="k",
                           linewidths=0.3)
            ev = explained[kind]
            ax.set_xlabel(f"PC 1 ({100 * ev[0]:.0f} %)")
            ax.set_ylabel(f"PC 2 ({100 * ev[1]:.0f} %)")
            ax.set_title(f"{kind} difference, coloured by {name}", fontsize=10)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.legend(title=name, fontsize=7, title_fontsize=8, ncol=2, loc="best")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    _save(fig, path, 110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--base", default="tr_reg_000")
    ap.add_argument("--k", type=int, default=30, help="modes of the base shape (the differences are k × k)")
    ap.add_argument("--ky", type=int, default=60, help="modes of each other shape (rows of C)")
    ap.add_argument("--maps", choices=("gt", "pretrained"), default="gt")
    ap.add_argument("--png", default="runs/bench/shape_space.png")
    ap.add_argument("--regions-of", default="tr_reg_055", help="the shape whose differences to the base are rendered")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    names = sorted(p.stem for p in (data / "off").glob("tr_reg_*.off"))
    if args.base not in names:
        print(f"base {args.base} not in {data / 'off'}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    base = prepare(data / "off" / f"{args.base}.off")
    bx = base.basis(args.k)
    V, R, t_map = [], [], 0.0
    by_name = {}
    for name in names:
        y = prepare(data / "off" / f"{name}.off")
        by = y.basis(args.ky)
        t1 = time.perf_counter()
        if args.maps == "gt":
            p2p = gt_map(data, base, y)
        else:
            from torchfmap.matching import match

            res = match(y, base, model="pretrained")  # p2p_s2t: each vertex of y -> base = p2p_yx
            # In file indices (original vertices) both ways: back to the prepared vertices.
            p2p = base.to_core[np.asarray(res.p2p_s2t)[y.from_core]]
        t_map += time.perf_counter() - t1
        C = pointmap_to_fmap(torch.as_tensor(p2p), bx.evecs, by.evecs, by.mass)
        V.append(shape_difference_area(C))
        R.append(shape_difference_conformal(C, bx.evals, by.evals))
        by_name[name] = (V[-1], R[-1])
    V, R = torch.stack(V), torch.stack(R)
    idx = np.array([int(n.split("_")[-1]) for n in names])
    pose, person = idx % 10, idx // 10
    feats = {"area": difference_features(V), "conformal": difference_features(R, evals_x=bx.evals)}
    coords, explained = {}, {}
    print(f"{len(names)} shapes, base {args.base}, k = {args.k}, ky = {args.ky}, maps: {args.maps} "
          f"({time.perf_counter() - t0:.0f} s, maps {t_map:.0f} s)")
    print(f"{'difference':<11} {'1-NN pose':>10} {'1-NN person':>12} {'2-D pose':>9} {'2-D person':>11} "
          f"{'silh. pose':>11} {'silh. person':>13}")
    for kind, F in feats.items():
        xy, ev = shape_space(F, 2)
        coords[kind], explained[kind] = xy.numpy(), ev.numpy()
        Fn = F.numpy()
        print(f"{kind:<11} {loo_nn_accuracy(Fn, pose):>10.2f} {loo_nn_accuracy(Fn, person):>12.2f} "
              f"{loo_nn_accuracy(coords[kind], pose):>9.2f} {loo_nn_accuracy(coords[kind], person):>11.2f} "
              f"{silhouette(Fn, pose):>11.2f} {silhouette(Fn, person):>13.2f}")
    if args.png:
        png = Path(args.png)
        plot(coords, pose, person, explained, png,
             f"FAUST_r shape space: differences to {args.base} ({args.maps} maps, k = {args.k})")
        print(f"wrote {png}")
        if args.regions_of in by_name:
            Vi, Ri = by_name[args.regions_of]
            va, fa = distortion_functions(Vi, bx.evecs, 2)
            vc, fc = distortion_functions(Ri, bx.evecs, 2, evals_x=bx.evals)
            rho = area_ratio(Vi, bx.evecs).clamp_min(1e-3).log2()
            funcs = torch.stack([rho, fa[:, 0], fa[:, 1], fc[:, 0], fc[:, 1]], 1)
            titles = ["log2 area ratio", f"area μ = {va[0]:.2f}", f"area μ = {va[1]:.2f}",
                      f"conformal μ = {vc[0]:.2f}", f"conformal μ = {vc[1]:.2f}"]
            out = png.with_name(png.stem + "_regions.png")
            render_functions(base.shape, funcs, out, titles=titles, azimuths=(0.0, 180.0),
                             title=f"where {args.regions_of} differs most from {args.base} "
                                   "(eigenfunctions on the base)")
            print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
