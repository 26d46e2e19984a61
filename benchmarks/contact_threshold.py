#!/usr/bin/env python
"""Which cut of a point cloud's contacts brings its Laplacian closest to its mesh's: the contact
detector (:mod:`torchfmap.contacts`) at several thresholds, on FAUST_r shapes as the clouds of their
vertices.

    python benchmarks/contact_threshold.py [--detector FILE] [--shapes 40-79] [--every 2]
        [--thresholds 0.0138,0.04,0.066,0.13] [--neighbors 10] [--k 30] [--decimated]

For each shape and each cut (none; each threshold; the oracle, which cuts exactly the edges the
mesh labels as contacts, :func:`torchfmap.training.contacts.contact_labels`): the share of the
mesh's first ``--k`` eigenfunctions (unit area, lumped mass) that the cloud's first ``k + 10``
span (1: the same subspace; the functional map lives there), the mean relative error of the
eigenvalues λ1..λ(k−1), and the shares of contact and other edges the cut removes. Choose the
threshold on shapes the detector was not fitted on: fit one on 000–039
(``python -m torchfmap.training.contacts DATA --shapes 0-40 --out FILE``) and score 040–079.
``--decimated``: the clouds are the vertices of the meshes decimated to half their faces
(:func:`torchfmap.data.remesh_manifold`; unevenly spread), against those meshes.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys

import numpy as np
import scipy.sparse as sp
from _results import FAUST_R, existing_data

import torchfmap as tfm
from torchfmap.contacts import cut_edges, edge_features, load_contact_detector, upper_edges
from torchfmap.data import remesh_manifold
from torchfmap.eigensolver import eigsh_smallest
from torchfmap.operators import laplacian_and_mass
from torchfmap.training.contacts import contact_labels


def agreement(mesh_basis: tuple[np.ndarray, np.ndarray], mass: np.ndarray, L: sp.spmatrix, cloud_mass: np.ndarray,
              k: int) -> tuple[float, float]:
    """``(subspace share, eigenvalue error)`` of the cloud operator ``(L, cloud_mass)`` against the
    mesh's first ``k`` eigenpairs ``mesh_basis`` (mass-orthonormal under ``mass``)."""
    evals, evecs = eigsh_smallest(L, cloud_mass, k + 10, workers=1)
    q = np.linalg.qr(np.sqrt(mass)[:, None] * evecs)[0]
    share = ((q.T @ (np.sqrt(mass)[:, None] * mesh_basis[1])) ** 2).sum(0).mean()
    return float(share), float(np.mean(np.abs(evals[1:k] / mesh_basis[0][1:k] - 1)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--detector", default=None,
                    help="a detector saved by torchfmap.training.contacts (default: the shipped one)")
    ap.add_argument("--shapes", default="40-79", help="FAUST_r ids FIRST-LAST")
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--thresholds", default="0.0138,0.04,0.066,0.13")
    ap.add_argument("--neighbors", type=int, default=10)
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--decimated", action="store_true", help="the vertices of the decimated meshes as clouds")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    detector = load_contact_detector(args.detector)
    thresholds = [float(t) for t in args.thresholds.split(",")]
    first, last = map(int, args.shapes.split("-"))
    table: dict[str, list] = {}
    for i in range(first, last + 1, args.every):
        mesh = tfm.load_shape(data / "off" / f"tr_reg_{i:03d}.off").scaled_to_area(1.0)
        if args.decimated:
            mesh = remesh_manifold(mesh, "decimate")
        W, mass = laplacian_and_mass(mesh)
        basis = eigsh_smallest(W, mass, args.k, workers=1)
        cloud = tfm.Shape(mesh.verts, None)
        L, cloud_mass = laplacian_and_mass(cloud, n_neighbors=args.neighbors)
        points = cloud.verts - cloud.verts.mean(0)
        rows, cols, _ = upper_edges(L)
        label = contact_labels(mesh, rows, cols)
        p = detector.probability(edge_features(points, rows, cols))
        cuts = {"none": np.zeros_like(label), "oracle": label} | {f"{t:g}": p > t for t in thresholds}
        for name, marked in cuts.items():
            cut, removed = cut_edges(L, marked)
            share, err = agreement(basis, mass, cut, cloud_mass, args.k)
            table.setdefault(name, []).append((share, err, removed[label].mean() if label.any() else 0.0,
                                              removed[~label].mean()))
        print(f"tr_reg_{i:03d}: {label.mean():.2%} of {label.size} edges are contacts", file=sys.stderr)
    kind = "decimated" if args.decimated else "even"
    print(f"\nFAUST_r {args.shapes} (every {args.every}), {kind} {args.neighbors}-neighbour clouds, k = {args.k}\n")
    print("| cut | subspace share (mean) | (min) | eigenvalue error | contacts removed | others removed |")
    print("|---|---|---|---|---|---|")
    for name, r in table.items():
        a = np.asarray(r)
        print(f"| {name} | {a[:, 0].mean():.4f} | {a[:, 0].min():.4f} | {a[:, 1].mean():.4f} | {a[:, 2].mean():.1%} | "
              f"{a[:, 3].mean():.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
