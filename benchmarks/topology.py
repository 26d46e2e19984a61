"""Topology of functions on FAUST_r: persistence timings, a Reeb graph drawn over a mesh, persistence diagrams.

    python benchmarks/topology.py [--data ../shared/data/FAUST_r] [--shapes 10] [--levels 20]
                                  [--png runs/bench/topology.png]

Timings per shape (5k vertices, one thread): ``persistence`` of the height (+y) and of the scaled
HKS at t = 0.01 × area (superlevel: ``-HKS``), i.e. building the lower-star simplex tree and gudhi's
reduction; ``reeb_graph`` of the height and its pruning; ``persistence_signature`` (8 times, 10
entries each) on a 100-eigenpair basis (the basis itself not timed). Also printed: the Betti
numbers of each mesh and the leaves of its pruned height Reeb graph (5 for a person with free arms).

Pictures: ``--png`` gets the first shape's Reeb graphs (height; geodesic distance from the top of
the head, heat method), drawn over the mesh coloured by the function; ``<png stem>_diagram.png``
gets the persistence diagrams (height, geodesic distance, HKS superlevel) of the same shape.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _results import FAUST_R, existing_data

from torchfmap import PreparedShape
from torchfmap import topology as T
from torchfmap.descriptors import hks
from torchfmap.eval import GeodesicDistances
from torchfmap.viz import _draw_mesh, _save, _view_rotation


def _best_of(fn, repeat: int = 3) -> tuple[float, object]:
    """(fastest wall time in seconds over ``repeat`` calls, the last result)."""
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def draw_reeb(ax, verts: np.ndarray, faces: np.ndarray, f: np.ndarray, graph: T.ReebGraph, title: str,
              R: np.ndarray) -> None:
    """The mesh coloured by ``f`` (viridis), the graph's nodes (size ~ vertices) and links on top."""
    from matplotlib import colormaps

    cam = verts @ R.T
    centre = 0.5 * (cam.min(0) + cam.max(0))
    cam = cam - centre
    t = (f - f.min()) / max(float(np.ptp(f)), 1e-300)
    _draw_mesh(ax, cam, faces, np.asarray(colormaps["viridis"](t))[:, :3] * 0.75 + 0.25, shading=0.35)
    nodes = graph.positions @ R.T - centre
    for a, b in graph.edges:
        ax.plot(nodes[[a, b], 0], nodes[[a, b], 1], color="black", lw=1.6, zorder=3)
    deg = graph.degrees()
    colour = np.where(deg == 1, "tab:red", np.where(deg >= 3, "tab:orange", "white"))
    ax.scatter(nodes[:, 0], nodes[:, 1], s=8 + 60 * np.sqrt(graph.sizes / graph.sizes.max()), c=colour,
               edgecolors="black", linewidths=0.6, zorder=4)
    half = 0.52 * float(np.ptp(cam[:, :2], 0).max())
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)


def draw_diagram(ax, pairs: list, title: str) -> None:
    """Births against deaths per dimension; essential classes on a line above the finite ones."""
    finite = [d for _, _, d in pairs if not math.isinf(d)] + [b for _, b, _ in pairs]
    lo, hi = min(finite), max(finite)
    top = hi + 0.08 * (hi - lo)
    ax.plot([lo, top], [lo, top], color="0.6", lw=0.8)
    ax.axhline(top, color="0.6", lw=0.8, ls="--")
    for dim, colour in zip((0, 1, 2), ("tab:blue", "tab:orange", "tab:green")):
        d = T.diagram(pairs, dim)
        if len(d):
            ax.scatter(d[:, 0], np.where(np.isinf(d[:, 1]), top, d[:, 1]), s=12, c=colour, label=f"H{dim}", zorder=3)
    ax.set_xlabel("birth")
    ax.set_ylabel("death (dashed: never)")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=FAUST_R)
    ap.add_argument("--shapes", type=int, default=10, help="the first N shapes of off/")
    ap.add_argument("--levels", type=int, default=20, help="Reeb graph intervals")
    ap.add_argument("--png", default="runs/bench/topology.png", help="'' for no pictures")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    torch.set_num_threads(1)
    files = sorted((data / "off").glob("*.off"))[: args.shapes]
    rows = []
    print(f"{'shape':<12} {'n':>5} {'betti':>9} {'pers h':>8} {'pers hks':>8} {'reeb':>7} {'sig':>7}  leaves")
    first = None
    for path in files:
        s = PreparedShape.load(path, normalize=False)  # FAUST_r units: 1 ≈ body height, +y up
        height = s.verts[:, 1]
        basis = s.basis(100)
        h01 = hks(basis.evals, basis.evecs, times=torch.tensor([0.01 * s.shape.area()], dtype=basis.evals.dtype))
        h01 = h01[:, 0].numpy()
        t_h, _ = _best_of(lambda s=s, f=height: T.persistence(s, f))
        t_k, _ = _best_of(lambda s=s, f=-h01: T.persistence(s, f))
        t_r, graph = _best_of(lambda s=s, f=height: T.reeb_graph(s, f, args.levels).pruned(0.02))
        t_s, _ = _best_of(lambda s=s, b=basis: T.persistence_signature(s, b, n_times=8, n_top=10), repeat=1)
        betti = T.betti_numbers(s)
        rows.append((t_h, t_k, t_r, t_s))
        print(f"{path.stem:<12} {s.n_verts:>5} {betti!s:>9} {t_h * 1e3:>6.1f}ms {t_k * 1e3:>6.1f}ms "
              f"{t_r * 1e3:>5.1f}ms {t_s * 1e3:>5.0f}ms  {len(graph.leaves())}")
        if first is None:
            first = (s, height, h01)
    r = np.asarray(rows) * 1e3
    print(f"{'median':<12} {'':>5} {'':>9} {np.median(r[:, 0]):>6.1f}ms {np.median(r[:, 1]):>6.1f}ms "
          f"{np.median(r[:, 2]):>5.1f}ms {np.median(r[:, 3]):>5.0f}ms")
    print(f"{'max':<12} {'':>5} {'':>9} {r[:, 0].max():>6.1f}ms {r[:, 1].max():>6.1f}ms "
          f"{r[:, 2].max():>5.1f}ms {r[:, 3].max():>5.0f}ms")
    if args.png and first is not None:
        pictures(first, args.levels, Path(args.png))
    return 0


def pictures(first, levels: int, png: Path) -> None:
    from matplotlib.figure import Figure

    s, height, h01 = first
    head = int(np.argmax(height))
    geo = GeodesicDistances(s.shape, method="heat").from_source(head)
    R = _view_rotation("y", 0.0)
    fig = Figure(figsize=(8, 5.2), dpi=120)
    axes = fig.subplots(1, 2)
    for ax, f, name in zip(axes, (height, geo), ("height", "geodesic distance from the head")):
        g = T.reeb_graph(s, f, levels).pruned(0.02)
        draw_reeb(ax, s.verts, s.faces, f, g, f"{s.name}: {name}\n{g.n_nodes} nodes, {len(g.leaves())} leaves, "
                  f"{g.n_loops} loops", R)
    fig.suptitle(f"Reeb graphs ({levels} intervals, branches under 2% of the vertices pruned)", fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.86, wspace=0.02)
    _save(fig, png, 120)
    fig = Figure(figsize=(11, 3.8), dpi=120)
    axes = fig.subplots(1, 3)
    for ax, f, name in zip(axes, (height, geo, -h01), ("height", "geodesic distance from the head", "−HKS (t = 0.01 area)")):
        draw_diagram(ax, T.persistence(s, f, min_persistence=1e-3 * float(np.ptp(f))), name)
    fig.suptitle(f"{s.name}: persistence diagrams of the lower-star filtration (persistence > 0.1% of the range)",
                 fontsize=10)
    fig.tight_layout()
    diagram_png = png.with_name(png.stem + "_diagram.png")
    _save(fig, diagram_png, 120)
    print(f"wrote {png} and {diagram_png}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
