"""Fit the point-cloud contact detector (:mod:`torchfmap.contacts`) on meshes with their vertices
as clouds, and ship it as plain arrays.

    python -m torchfmap.training.contacts ../shared/data/FAUST_r --shapes 0-80 --out torchfmap/pretrained/contacts.npz

Each mesh gives two clouds: its vertices, and the vertices of its decimation to half the faces
(unevenly spread, as scanners' clouds are). An edge of a cloud's Laplacian is labelled a contact
when the mesh geodesic between its ends (Dijkstra on the mesh's edges) exceeds
:data:`~torchfmap.contacts.CONTACT_RATIO` times their distance. The classifier is scikit-learn's
``HistGradientBoostingClassifier`` (needs scikit-learn; seeded, so a refit gives the same
arrays on the same library versions and edge order). The edges are those of
:data:`FIT_NEIGHBORS`-neighbour Laplacians, the ones the shipped point-cloud model reads. Printed:
the threshold that keeps a recall of 0.99 on these edges and the rates at
:data:`~torchfmap.contacts.CONTACT_THRESHOLD` (chosen with benchmarks/contact_threshold.py).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from tqdm.auto import tqdm

from ..contacts import CONTACT_RATIO, CONTACT_THRESHOLD, ContactDetector, edge_features, upper_edges
from ..operators import laplacian_and_mass
from ..shape import Shape, load_shape


#: neighbour count of the clouds' Laplacians the detector is fitted on: the shipped point-cloud
#: model's (``cloud_neighbors`` of its config). A detector fitted on the edges of 30-neighbour
#: Laplacians sees longer edges than those it then cuts.
FIT_NEIGHBORS = 10


def contact_labels(mesh: Shape, rows: np.ndarray, cols: np.ndarray, chunk: int = 400) -> np.ndarray:
    """``[E]`` bool: whether the mesh geodesic between vertices ``rows[e]`` and ``cols[e]`` exceeds
    :data:`CONTACT_RATIO` times their Euclidean distance (or is out of reach: another component)."""
    V, F = mesh.verts, mesh.faces
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    G = sp.coo_matrix((np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1), (e[:, 0], e[:, 1])), shape=(len(V),) * 2)
    G = G.tocsr().maximum(G.tocsr().T)
    euclid = np.linalg.norm(V[rows] - V[cols], axis=1)
    geo = np.full(len(rows), np.inf)
    limit = (CONTACT_RATIO + 1) * euclid.max()  # beyond it every edge is a contact anyway
    for start in range(0, len(V), chunk):
        mine = (rows >= start) & (rows < start + chunk)
        if mine.any():
            D = dijkstra(G, indices=np.arange(start, min(start + chunk, len(V))), limit=limit)
            geo[mine] = D[rows[mine] - start, cols[mine]]
    return geo > CONTACT_RATIO * np.maximum(euclid, 1e-12)


def cloud_edges(points: np.ndarray, n_neighbors: int = FIT_NEIGHBORS) -> tuple[np.ndarray, np.ndarray]:
    """The edges ``(rows, cols)``, ``rows < cols``, of a cloud's Laplacian (:func:`~torchfmap.laplacian_and_mass`)."""
    return upper_edges(laplacian_and_mass(Shape(points, None), n_neighbors=n_neighbors)[0])[:2]


def edge_dataset(meshes: list[Shape], n_neighbors: int = FIT_NEIGHBORS) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[E, 46]`` and labels ``[E]`` of the Laplacian edges of every mesh's vertices and
    of its decimation's (:func:`~torchfmap.data.remesh.remesh_manifold`), as clouds."""
    from ..data.remesh import remesh_manifold

    X, Y = [], []
    for mesh in tqdm(meshes, desc="contact edges"):
        for m in (mesh, remesh_manifold(mesh, "decimate")):
            points = m.verts - m.verts.mean(0)
            rows, cols = cloud_edges(points, n_neighbors)
            X.append(edge_features(points, rows, cols))
            Y.append(contact_labels(m, rows, cols))
    return np.concatenate(X), np.concatenate(Y)


def fit_detector(X: np.ndarray, Y: np.ndarray, seed: int = 0) -> ContactDetector:
    """A gradient-boosted tree ensemble on ``(X, Y)``, as :class:`~torchfmap.contacts.ContactDetector` arrays."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    clf = HistGradientBoostingClassifier(max_iter=200, learning_rate=0.1, max_leaf_nodes=63, random_state=seed)
    clf.fit(X, Y)
    parts: dict[str, list] = {k: [] for k in ("feature", "threshold", "left", "right", "is_leaf", "value")}
    roots, offset = [], 0
    for (tree,) in clf._predictors:  # one tree per boosting round for a binary target
        nodes = tree.nodes
        if nodes["is_categorical"].any():  # pragma: no cover - the features are all numerical
            raise ValueError("categorical splits are not supported")
        roots.append(offset)
        parts["feature"].append(nodes["feature_idx"].astype(np.int64))
        parts["threshold"].append(nodes["num_threshold"].astype(np.float64))
        parts["left"].append(nodes["left"].astype(np.int64) + offset)
        parts["right"].append(nodes["right"].astype(np.int64) + offset)
        parts["is_leaf"].append(nodes["is_leaf"].astype(bool))
        parts["value"].append(nodes["value"].astype(np.float64))
        offset += len(nodes)
    return ContactDetector(**{k: np.concatenate(v) for k, v in parts.items()}, roots=np.asarray(roots, np.int64),
                           baseline=float(np.ravel(clf._baseline_prediction)[0]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="folder with off/tr_reg_XXX.off meshes")
    ap.add_argument("--shapes", default="0-80", help="ids START-STOP of the meshes to fit on (default 0-80)")
    ap.add_argument("--neighbors", type=int, default=FIT_NEIGHBORS)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    start, stop = map(int, args.shapes.split("-"))
    meshes = [load_shape(Path(args.dataset) / "off" / f"tr_reg_{i:03d}.off") for i in range(start, stop)]
    X, Y = edge_dataset(meshes, args.neighbors)
    detector = fit_detector(X, Y)
    p = detector.probability(X)
    threshold = float(np.quantile(p[Y], 0.01))
    print(f"{len(Y)} edges, {Y.mean():.2%} contacts; {detector.roots.size} trees; recall 0.99 at threshold "
          f"{threshold:.4f}, where {np.mean(p[~Y] > threshold):.2%} of the other edges are cut; at "
          f"{CONTACT_THRESHOLD}: recall {np.mean(p[Y] > CONTACT_THRESHOLD):.2%}, "
          f"{np.mean(p[~Y] > CONTACT_THRESHOLD):.2%} of the others")
    detector.save(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
