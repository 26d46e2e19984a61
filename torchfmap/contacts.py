"""Contacts in point clouds: Laplacian edges that join two surfaces which only touch.

Where a hand rests on a thigh, or two legs touch, the nearest neighbours of a point cloud reach
across the gap, and the cloud's Laplacian (Sharp & Crane 2020, :func:`~torchfmap.operators.laplacian_and_mass`)
diffuses heat straight from one part to the other: its eigenbasis, and every map read through
it, then treats the two parts as glued. A mesh has no such edges. :func:`cut_contacts` removes
the edges a learned detector marks as contacts.

The detector is a gradient-boosted tree ensemble over 46 local-geometry features of each edge
(:func:`edge_features`: principal-component shape of both ends' neighbourhoods at 8, 16 and 32
neighbours, how far the edge leaves each end's tangent plane, how parallel the two normals are,
the edge length against the local spacing), fitted on the FAUST_r training shapes (000–079) as
point clouds (their vertices, and their decimations' vertices: unevenly spread), labelled from
their meshes: an edge is a contact when the geodesic between its ends is more than
:data:`CONTACT_RATIO` times their distance. It is shipped as plain arrays
(``pretrained/contacts.npz``) and evaluated here with numpy; ``python -m
torchfmap.training.contacts`` refits it (needs scikit-learn), on the edges of the 10-neighbour
Laplacians the shipped point-cloud model reads. On the held-out tr_reg_097 it marks 98.6 % of the
contact edges and 5.5 % of the others at :data:`CONTACT_THRESHOLD`; after the cut has given small
pieces their edges back, 66 % and 3.7 % are removed (benchmarks/RESULTS.md).

The cut is off by default (``cloud_contacts`` of :class:`~torchfmap.PreparedShape` and of the
training data). A model trained with it records it, and :func:`~torchfmap.match` then refines its
maps in the uncut bases (:data:`~torchfmap.defaults.CUT_CLOUD_REZOOM_FROM`). Such a model
(configs/faust_r_points_cut.yaml) gains on the touching shapes but not on the mean: FAUST_r point
clouds, 190 test pairs, 2.54 against 2.48 for the shipped model (benchmarks/RESULTS.md).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.special import expit
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["ContactDetector", "load_contact_detector", "detector_digest", "edge_features", "upper_edges", "cut_edges",
           "cut_contacts", "CONTACT_RATIO", "CONTACT_THRESHOLD"]

#: an edge whose ends are more than this many times further apart along the surface than in space
#: is a contact (the detector's training label)
CONTACT_RATIO = 4.0
#: probability above which an edge is cut. The cut whose cloud Laplacian comes closest to the mesh's
#: (the share of the mesh's first 30 eigenfunctions its basis spans, benchmarks/contact_threshold.py,
#: with a detector fitted on FAUST_r 000–039 and scored on 040–079) lies at 3–5 times the threshold
#: of 0.99 recall on the training edges (0.0093 for the shipped detector); the recall there cuts too
#: many edges falsely.
CONTACT_THRESHOLD = 0.049
#: a piece the cuts leave with fewer than this share of the points gets its edges back (a finger
#: hanging by a few edges is worse than a contact left in: one-off trials on FAUST_r, 2026-12-22)
MIN_PIECE = 0.01
_SCALES = (8, 16, 32)
DEFAULT_DETECTOR = Path(__file__).resolve().parent / "pretrained" / "contacts.npz"


@dataclass(frozen=True)
class ContactDetector:
    """A binary gradient-boosted tree ensemble as flat arrays (all trees' nodes concatenated).

    Attributes:
        feature, threshold, left, right, is_leaf, value: ``[n_nodes]`` per node: the feature it
            splits on, ``x[feature] <= threshold`` goes ``left`` (global node ids), the leaf's
            additive value (log-odds).
        roots: ``[n_trees]`` the root node of each tree; baseline: the log-odds before any tree.
    """

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    is_leaf: np.ndarray
    value: np.ndarray
    roots: np.ndarray
    baseline: float

    def probability(self, features: np.ndarray) -> np.ndarray:
        """``[E]`` probability that each edge is a contact, from its ``[E, 46]`` :func:`edge_features`."""
        x = np.asarray(features, dtype=np.float64)
        node = np.broadcast_to(self.roots, (x.shape[0], self.roots.size)).copy()  # [E, T]
        rows = np.arange(x.shape[0])[:, None]
        for _ in range(64):  # deeper than any tree: 63 leaves
            inner = ~self.is_leaf[node]
            if not inner.any():
                break
            go_left = x[rows, self.feature[node]] <= self.threshold[node]
            node = np.where(inner, np.where(go_left, self.left[node], self.right[node]), node)
        logit = self.baseline + self.value[node].sum(1)
        return expit(logit)

    def save(self, path: str | os.PathLike) -> None:
        """Write the arrays to ``path`` (``.npz``), atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, feature=self.feature, threshold=self.threshold, left=self.left, right=self.right,
                            is_leaf=self.is_leaf, value=self.value, roots=self.roots,
                            baseline=np.float64(self.baseline))
        os.replace(tmp, path)


def detector_digest(path: str | os.PathLike | None = None) -> str:
    """A short digest of the shipped detector's file (or ``path``'s): what cached operators cut by
    it are keyed with, so that a refitted detector is never read through stale caches."""
    return hashlib.sha1(Path(DEFAULT_DETECTOR if path is None else path).read_bytes()).hexdigest()[:12]


def load_contact_detector(path: str | os.PathLike | None = None) -> ContactDetector:
    """The shipped detector, or the one saved at ``path`` by :meth:`ContactDetector.save`."""
    with np.load(DEFAULT_DETECTOR if path is None else path) as z:
        return ContactDetector(z["feature"].astype(np.int64), z["threshold"].astype(np.float64),
                               z["left"].astype(np.int64), z["right"].astype(np.int64), z["is_leaf"].astype(bool),
                               z["value"].astype(np.float64), z["roots"].astype(np.int64), float(z["baseline"]))


def _point_features(points: np.ndarray) -> dict[str, np.ndarray]:
    """Per point, at each of :data:`_SCALES` neighbours: the normal, the principal variances'
    shares, the spread of the neighbours off the tangent plane, the neighbourhood's offset from
    the point and its radius (all lengths over the local spacing or the radius: scale-free)."""
    dist, nbr = cKDTree(points).query(points, max(_SCALES) + 1)
    spacing = np.maximum(dist[:, 1:5].mean(1), 1e-12)
    out = {"spacing": spacing}
    for k in _SCALES:
        nb = points[nbr[:, : k + 1]]
        centre = nb.mean(1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb - centre, nb - centre) / (k + 1)
        var, vec = np.linalg.eigh(cov)
        var = np.maximum(var, 1e-30)
        normal = vec[:, :, 0]
        radius = np.maximum(dist[:, k], 1e-12)
        height = np.einsum("nki,ni->nk", points[nbr[:, 1 : k + 1]] - points[:, None], normal)
        out[f"n{k}"] = normal
        out[f"l0_{k}"] = var[:, 0] / var.sum(1)
        out[f"l1_{k}"] = var[:, 1] / var.sum(1)
        out[f"hstd_{k}"] = height.std(1) / radius
        out[f"hbi_{k}"] = (np.abs(height) > 0.3 * radius[:, None]).mean(1)
        out[f"off_{k}"] = np.linalg.norm(centre[:, 0] - points, axis=1) / radius
        out[f"r_{k}"] = radius / spacing
    return out


def edge_features(points: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``[E, 46]`` float32 features of the edges ``rows[e]``–``cols[e]`` of a cloud ``[n, 3]``.

    Symmetric in the two ends (each per-point quantity enters as its min and max over them) and
    free of position, rotation and scale, except through the neighbour counts."""
    points = np.asarray(points, dtype=np.float64)
    pf = _point_features(points)
    e = points[cols] - points[rows]
    length = np.linalg.norm(e, axis=1)
    unit = e / np.maximum(length, 1e-12)[:, None]
    feats = [length / np.sqrt(pf["spacing"][rows] * pf["spacing"][cols])]
    for k in _SCALES:
        n = pf[f"n{k}"]
        a, b = np.abs((n[rows] * unit).sum(1)), np.abs((n[cols] * unit).sum(1))
        feats += [np.minimum(a, b), np.maximum(a, b), np.abs((n[rows] * n[cols]).sum(1))]
        for key in ("l0", "l1", "hstd", "hbi", "off", "r"):
            x, y = pf[f"{key}_{k}"][rows], pf[f"{key}_{k}"][cols]
            feats += [np.minimum(x, y), np.maximum(x, y)]
    return np.stack(feats, 1).astype(np.float32)


def upper_edges(stiffness: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, cols, weights)`` ``[E]`` of the edges ``i < j`` of a stiffness ``[n, n]`` (weights
    ``−W_ij``), in the order :func:`cut_edges` reads marks in."""
    L = sp.coo_matrix(stiffness)
    upper = L.row < L.col
    return L.row[upper].astype(np.int64), L.col[upper].astype(np.int64), -L.data[upper]


def cut_edges(stiffness: sp.spmatrix, marked: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The stiffness ``[n, n]`` without the ``marked`` ``[E]`` edges of :func:`upper_edges`, and
    which of them were removed ``[E]`` bool: a piece the cuts would separate with fewer than
    :data:`MIN_PIECE` of the points keeps all its edges. Rows still sum to zero."""
    rows, cols, w = upper_edges(stiffness)
    n = stiffness.shape[0]
    cut = np.asarray(marked, dtype=bool).copy()
    kept = sp.coo_matrix((np.ones(int((~cut).sum())), (rows[~cut], cols[~cut])), shape=(n, n))
    _, label = connected_components(kept, directed=False)
    small = np.bincount(label)[label] < MIN_PIECE * n
    cut &= ~(small[rows] | small[cols])
    W = sp.coo_matrix((w[~cut], (rows[~cut], cols[~cut])), shape=(n, n)).tocsr()
    W = W + W.T
    return (sp.diags(np.asarray(W.sum(1)).ravel()) - W).tocsr(), cut


def cut_contacts(points: np.ndarray, stiffness: sp.spmatrix, *, detector: ContactDetector | None = None,
                 threshold: float = CONTACT_THRESHOLD) -> tuple[sp.csr_matrix, int]:
    """The stiffness ``[n, n]`` (positive semi-definite, rows summing to zero) of a point cloud
    ``[n, 3]`` with its contact edges removed (:func:`cut_edges` of the edges whose detector
    probability exceeds ``threshold``), and how many were removed. Masses are left as they are.
    """
    rows, cols, _ = upper_edges(stiffness)
    if rows.size == 0:
        return sp.csr_matrix(stiffness), 0
    p = (load_contact_detector() if detector is None else detector).probability(edge_features(points, rows, cols))
    L, removed = cut_edges(stiffness, p > threshold)
    return L, int(removed.sum())
