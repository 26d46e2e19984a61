#!/usr/bin/env python
"""How far a point cloud's Laplacian is from its mesh's, and why: FAUST_r shapes as the point clouds
of their vertices.

    python benchmarks/cloud_laplacian.py [--shapes 0-79] [--every 4] [--neighbors 8,10,15,30] [--contacts [K]]

For each shape, the robust point-cloud Laplacian (``robust_laplacian.point_cloud_laplacian``, what
:func:`torchfmap.laplacian_and_mass` builds for a point cloud) with each neighbour count, against the
cotangent Laplacian of the mesh the points are the vertices of: the largest relative difference
among the eigenvalues λ1..λ10 (both shapes at unit area; the bottom of the spectrum, which sets the
functional map) and the median over λ1..λ20. Choose a count on the training shapes (``0-79``):
the mesh is known there.

``--contacts``: where the difference comes from. A short circuit is a pair of ``k`` nearest
that are more than 6 edges apart on the mesh (parts that touch, at
less than an edge length: a hand on a thigh). The table gives their number, the share whose mesh
normals face each other (what an oriented-normal test could cut) and the share whose estimated
normals do (:func:`torchfmap.gradients.vertex_normals` of the points), and the spectrum of a
point-cloud Laplacian built as robust_laplacian builds it (each point's tangent-plane Delaunay
star among its neighbours, the union of the stars' triangles, the tufted Laplacian of that
triangle soup) with the short circuits cut using the mesh (an oracle: what a perfect detector
would give) or with the neighbours whose estimated normals face away cut ("splits": the cut leaves
the cloud in pieces).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from _results import FAUST_R
from scipy.spatial import Delaunay, cKDTree

import torchfmap as tfm
from torchfmap.gradients import vertex_normals


def low_spectrum(W: sp.spmatrix, mass: np.ndarray, k: int = 21) -> np.ndarray:
    """``[k - 1]`` eigenvalues λ1.. of ``W φ = λ M φ`` at unit area (λ0 = 0 dropped)."""
    vals = sla.eigsh(W.tocsc(), k, sp.diags(mass).tocsc(), sigma=-1e-8)[0]
    return np.sort(vals)[1:] * mass.sum()


def deviation(vals: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """``(max over λ1..λ10, median over all)`` of ``|λ / λ_ref − 1|``."""
    r = np.abs(vals / ref - 1)
    return float(r[:10].max()), float(np.median(r))


def star_soup(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """``[m, 3]`` distinct triangles: each point's Delaunay star among its kept neighbours,
    triangulated in its tangent plane (``normals`` ``[n, 3]``; ``neighbours``, ``keep`` ``[n, k]``)."""
    tris = []
    for i in range(len(points)):
        js = np.concatenate([[i], neighbours[i][keep[i]]])
        if len(js) < 3:
            continue
        n = normals[i]
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        d = points[js] - points[i]
        try:
            simplices = Delaunay(np.stack([d @ a, d @ b], 1)).simplices
        except Exception:  # scipy.spatial.QhullError: the star is degenerate (collinear neighbours)
            continue
        tris.append(js[simplices[(simplices == 0).any(1)]])
    return np.unique(np.sort(np.concatenate(tris), 1), axis=0)


def within_rings(shape: tfm.Shape, rings: int) -> sp.csr_matrix:
    """``[n, n]`` nonzero where two vertices are at most ``rings`` edges apart on the mesh."""
    n, f = shape.n_verts, shape.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), (n, n))
    adj = ((adj + adj.T + sp.eye(n)) > 0).astype(np.float32).tocsr()
    reach = adj
    for _ in range(rings - 1):
        reach = ((reach @ adj) > 0).astype(np.float32)
    return reach.tocsr()


def contacts(shape: tfm.Shape, k: int, ref: np.ndarray) -> dict:
    import robust_laplacian

    points = shape.verts - shape.verts.mean(0)
    neighbours = cKDTree(points).query(points, k + 1)[1][:, 1:]
    rows = np.repeat(np.arange(shape.n_verts), k)
    near = within_rings(shape, 6)
    short = (np.asarray(near[rows, neighbours.ravel()]).ravel() == 0).reshape(neighbours.shape)
    mesh_n, est_n = vertex_normals(shape.verts, shape.faces), vertex_normals(shape.verts, None)
    facing = lambda nrm: (nrm[:, None, :] * nrm[neighbours]).sum(2) < 0  # noqa: E731
    out = dict(short=int(short.sum()), mesh_facing=float(facing(mesh_n)[short].mean()),
               est_facing=float(facing(est_n)[short].mean()))
    for name, keep in (("oracle", ~short), ("est_normals", ~facing(est_n))):
        W, M = robust_laplacian.mesh_laplacian(points, star_soup(points, est_n, neighbours, keep))
        vals = low_spectrum(sp.csr_matrix(W), np.asarray(M.diagonal()).ravel())
        # λ1 ≈ 0: the cut split the cloud into pieces
        out[name] = "splits" if vals[0] < 1e-3 * ref[0] else f"{deviation(vals, ref)[0]:.2f}"
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--shapes", default="0-79", help="FAUST_r ids, FIRST-LAST")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--neighbors", default="8,10,15,30")
    ap.add_argument("--contacts", type=int, nargs="?", const=15, default=None, metavar="K",
                    help="count the short circuits among K nearest neighbours (default 15) and cut them")
    args = ap.parse_args()
    data = Path(args.data)
    if not (data / "off").is_dir():
        print(f"no FAUST_r at {data}", file=sys.stderr)
        return 1
    first, last = (int(v) for v in args.shapes.split("-"))
    counts = [int(v) for v in args.neighbors.split(",")]
    head = " | ".join(f"{c} neighbours" for c in counts)
    extra = " | short circuits | mesh normals facing | estimated facing | oracle cut | normal cut" if args.contacts else ""
    print(f"| shape | {head}{extra} |\n|---|{'---|' * (len(counts) + (5 if args.contacts else 0))}")
    table = {c: [] for c in counts}
    for i in range(first, last + 1, args.every):
        shape = tfm.load_shape(data / "off" / f"tr_reg_{i:03d}.off", validate=False)
        W, M = tfm.laplacian_and_mass(shape)
        ref = low_spectrum(W, M)
        cells = []
        for c in counts:
            table[c].append(deviation(low_spectrum(*tfm.laplacian_and_mass(tfm.Shape(shape.verts, None),
                                                                              n_neighbors=c)), ref))
            cells.append("%.2f / %.3f" % table[c][-1])
        if args.contacts:
            r = contacts(shape, args.contacts, ref)
            cells += [str(r["short"]), f"{r['mesh_facing']:.2f}", f"{r['est_facing']:.2f}", r["oracle"], r["est_normals"]]
        print(f"| {i:03d} | " + " | ".join(cells) + " |", flush=True)
    print("\nper count: mean of the max over λ1..λ10, shapes above 0.4, mean of the median over λ1..λ20")
    for c in counts:
        a = np.array(table[c])
        print(f"  {c:3d} neighbours: {a[:, 0].mean():.3f}, {(a[:, 0] > 0.4).sum()} of {len(a)}, {a[:, 1].mean():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
