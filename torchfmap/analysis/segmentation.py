"""Segmentation of meshes, co-segmentation of collections, and label transfer with its accuracy.

- :func:`spectral_segmentation`: k-means in a spectral embedding of one shape (the eigenbasis
  scaled as the Global Point Signature, Rustamov 2007, or log-HKS), optionally made of connected
  pieces.
- :func:`voronoi_segments`: the geodesic Voronoi regions of farthest-point samples (the label
  transfer benchmark's segmentation).
- :func:`cosegment_by_transfer`, :func:`cosegment_joint`: consistent labels over a collection,
  from a reference segmentation pulled through point maps, or from one k-means of every shape's
  embedding carried into a template's spectral coordinates by its functional map.
- :func:`ground_truth_labels` and :func:`label_accuracy`: score labels carried across a map
  (:func:`torchfmap.transfer`) against known correspondences.

Labels are ``int64`` arrays, one per vertex, numbered ``0 .. n_labels - 1``; ``-1`` marks "no
label" (a vertex without ground truth). Maps follow the package convention: ``p2p_yx`` ``[n_y]``
gives each vertex of Y a vertex of X, ``C_xy`` ``[k_y, k_x]`` carries coefficients on X to Y.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = [
    "connected_segments", "cosegment_by_transfer", "cosegment_joint", "ground_truth_labels", "kmeans",
    "label_accuracy", "spectral_embedding", "spectral_segmentation", "voronoi_regions", "voronoi_segments",
]

EMBEDDINGS = ("eigen", "hks")


# ----------------------------------------------------------------------------------- clustering
def kmeans(points: np.ndarray, n_clusters: int, *, weights: np.ndarray | None = None, seed: int = 0,
           n_init: int = 4, max_iter: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Weighted k-means (Lloyd's iterations from k-means++ seeds, best of ``n_init`` by inertia).

    Args:
        points: ``[n, d]``; n_clusters: ``K`` with ``1 <= K <= n``.
        weights: ``[n]`` non-negative point weights (vertex areas make the result independent of
            how finely a region is meshed); default all ones.
        seed: the random generator's seed (the result is deterministic for a seed).

    Returns:
        ``labels`` ``[n]`` int64 in ``[0, K)`` and ``centres`` ``[K, d]``.
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"points must be [n, d], got shape {list(x.shape)}")
    n = x.shape[0]
    if not 1 <= n_clusters <= n:
        raise ValueError(f"n_clusters must lie in [1, {n}], got {n_clusters}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != n or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights must be {n} non-negative values with a positive sum")
    rng = np.random.default_rng(seed)
    x_sq = (x * x).sum(1)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for _ in range(max(1, n_init)):
        centres = _kmeans_pp(x, x_sq, w, n_clusters, rng)
        labels = np.full(n, -1)
        for _ in range(max_iter):
            d2 = np.maximum(x_sq[:, None] - 2.0 * x @ centres.T + (centres * centres).sum(1)[None, :], 0.0)
            new = d2.argmin(1)
            if np.array_equal(new, labels):
                break
            labels = new
            mass = np.bincount(labels, weights=w, minlength=n_clusters)
            sums = np.stack([np.bincount(labels, weights=w * x[:, j], minlength=n_clusters)
                             for j in range(x.shape[1])], 1)
            empty = mass <= 0
            centres = np.where(empty[:, None], centres, sums / np.where(empty, 1.0, mass)[:, None])
            if empty.any():  # an emptied cluster restarts at the worst-served point
                far = np.argsort(-(w * d2[np.arange(n), labels]))[: int(empty.sum())]
                centres[empty] = x[far]
        inertia = float((w * d2[np.arange(n), labels]).sum())
        if best is None or inertia < best[0]:
            best = (inertia, labels.astype(np.int64), centres)
    return best[1], best[2]


def _kmeans_pp(x: np.ndarray, x_sq: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeds ``[k, d]``: each next seed drawn with probability ∝ weight × squared distance."""
    first = rng.choice(x.shape[0], p=w / w.sum())
    idx = [first]
    d2 = np.maximum(x_sq - 2.0 * x @ x[first] + x_sq[first], 0.0)
    for _ in range(1, k):
        p = w * d2
        total = p.sum()
        j = int(rng.choice(x.shape[0], p=p / total)) if total > 0 else int(rng.integers(x.shape[0]))
        idx.append(j)
        d2 = np.minimum(d2, np.maximum(x_sq - 2.0 * x @ x[j] + x_sq[j], 0.0))
    return x[idx].copy()


# ------------------------------------------------------------------------------ one shape
def _prepared(shape: Any, cache: bool = True):
    from ..prepared import prepare

    return prepare(shape, cache=cache)


def spectral_embedding(basis, kind: str = "eigen", k: int | None = None, n_times: int = 16) -> np.ndarray:
    """Per-vertex spectral coordinates for clustering.

    Args:
        basis: a :class:`~torchfmap.SpectralBasis` (``evals`` ``[K]`` ascending, ``evecs`` ``[n, K]``).
        kind: ``"eigen"``: ``φ_i(x) / √λ_i`` for the first ``k`` non-constant eigenfunctions (the
            Global Point Signature, whose distances approximate commute times: coarse
            structure weighs most); ``"hks"``: the log heat kernel signature at ``n_times`` times
            from the first ``k`` pairs, each column standardised (symmetric points get the same
            value, so mirror parts share a cluster).
        k: eigenpairs used (default all of the basis but the constant one for ``"eigen"``, all for ``"hks"``).

    Returns:
        ``[n, d]`` float64 (``d = k`` for ``"eigen"``, ``n_times`` for ``"hks"``).
    """
    import torch

    if kind not in EMBEDDINGS:
        raise ValueError(f"unknown embedding {kind!r} (expected one of {EMBEDDINGS})")
    evals = basis.evals.detach().cpu().to(torch.float64)
    evecs = basis.evecs.detach().cpu().to(torch.float64)
    if kind == "eigen":
        k = evals.shape[0] - 1 if k is None else int(k)
        if not 1 <= k <= evals.shape[0] - 1:
            raise ValueError(f"k must lie in [1, {evals.shape[0] - 1}] for a basis of {evals.shape[0]} pairs, got {k}")
        lam = evals[1 : k + 1].clamp_min(1e-12 * float(evals[-1].abs()))
        return (evecs[:, 1 : k + 1] / lam.sqrt()).numpy()
    from ..descriptors import hks

    k = evals.shape[0] if k is None else int(k)
    if not 2 <= k <= evals.shape[0]:
        raise ValueError(f"k must lie in [2, {evals.shape[0]}] for a basis of {evals.shape[0]} pairs, got {k}")
    h = torch.log(hks(evals[:k], evecs[:, :k], n_times=n_times).clamp_min(1e-300)).numpy()
    return (h - h.mean(0)) / np.maximum(h.std(0), 1e-12)


def spectral_segmentation(shape: Any, n_segments: int, *, embedding: str = "eigen", k: int | None = None,
                          seed: int = 0, connected: bool = True, min_piece: float = 0.02,
                          cache: bool = True) -> np.ndarray:
    """Segments of a mesh by area-weighted k-means in a spectral embedding.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or a path.
        n_segments: clusters of the k-means.
        embedding: ``"eigen"`` (GPS coordinates) or ``"hks"``, see :func:`spectral_embedding`.
        k: eigenfunctions used: default ``n_segments`` for ``"eigen"`` (the spectral clustering
            rule: ``K`` clusters need about ``K`` eigenfunctions), 100 for ``"hks"``.
        seed: k-means seed.
        connected: make every segment one connected piece (:func:`connected_segments`).
        min_piece: with ``connected``, a cluster's piece smaller than this fraction of the area
            joins its neighbour; larger pieces become segments of their own, so the count can
            exceed ``n_segments`` (mirror parts of an HKS clustering, for instance).

    Returns:
        ``[n_original]`` int64 labels, one per vertex of the shape as given (a vertex of a piece
        dropped when the shape was prepared takes its stand-in's label).
    """
    if embedding not in EMBEDDINGS:
        raise ValueError(f"unknown embedding {embedding!r} (expected one of {EMBEDDINGS})")
    if n_segments < 1:
        raise ValueError(f"n_segments must be at least 1, got {n_segments}")
    P = _prepared(shape, cache)
    if k is None:
        k = n_segments if embedding == "eigen" else 100
    k = min(int(k), P.n_verts - 2)
    basis = P.basis(k + 1 if embedding == "eigen" else k)
    x = spectral_embedding(basis, embedding, k)
    mass = basis.mass.detach().cpu().numpy()
    labels, _ = kmeans(x, n_segments, weights=mass, seed=seed)
    if connected and P.faces is not None:
        labels = connected_segments(labels, P.faces, weights=mass, min_piece=min_piece)
    return labels[P.to_core]


def connected_segments(labels: np.ndarray, faces: np.ndarray, *, weights: np.ndarray | None = None,
                       min_piece: float = 0.02, max_rounds: int = 100) -> np.ndarray:
    """Split labels into connected pieces and merge the small ones into their neighbours.

    Two vertices of one label are in the same piece when the mesh edges joining vertices of that
    label connect them. A piece below ``min_piece`` of the total weight (and not a label's largest)
    takes the label of the neighbouring segment it shares most edges with; other extra pieces get
    new labels. Repeated until stable, then labels are renumbered ``0 .. n - 1`` in order of their
    first vertex.

    Args:
        labels: ``[n]`` int; faces: ``[m, 3]``; weights: ``[n]`` vertex areas (default ones).

    Returns:
        ``[n]`` int64 labels whose segments are each connected (within each mesh component).
    """
    lab = np.asarray(labels, dtype=np.int64).copy()
    f = np.asarray(faces, dtype=np.int64)
    n = lab.shape[0]
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ValueError(f"faces index vertices outside [0, {n})")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    threshold = min_piece * w.sum()
    for _ in range(max_rounds):
        same = lab[e[:, 0]] == lab[e[:, 1]]
        g = sp.coo_matrix((np.ones(int(same.sum())), (e[same, 0], e[same, 1])), shape=(n, n))
        n_pieces, piece = connected_components(g, directed=False)
        piece_w = np.bincount(piece, weights=w, minlength=n_pieces)
        piece_lab = np.zeros(n_pieces, dtype=np.int64)
        piece_lab[piece] = lab
        # Each label keeps its heaviest piece; the others are the extras.
        order = np.lexsort((-piece_w, piece_lab))
        first = np.ones(n_pieces, dtype=bool)
        first[1:] = piece_lab[order[1:]] != piece_lab[order[:-1]]
        extra = np.zeros(n_pieces, dtype=bool)
        extra[order[~first]] = True
        small = extra & (piece_w < threshold)
        # A small piece joins the label it shares most edges with, counting only pieces that stay
        # (merging two small pieces into each other could swap them forever); a small piece with
        # only small neighbours waits for a later round.
        cross = ~same
        a, b = piece[e[cross, 0]], piece[e[cross, 1]]
        src, dst = np.concatenate([a, b]), np.concatenate([b, a])
        keep = small[src] & ~small[dst]
        merged = bool(keep.any())
        if merged:
            pairs, counts = np.unique(np.stack([src[keep], piece_lab[dst[keep]]], 1), axis=0, return_counts=True)
            order = np.lexsort((-counts, pairs[:, 0]))
            first_pair = np.ones(order.size, dtype=bool)
            first_pair[1:] = pairs[order[1:], 0] != pairs[order[:-1], 0]
            target_lab = piece_lab.copy()
            chosen = pairs[order[first_pair]]
            target_lab[chosen[:, 0]] = chosen[:, 1]
            lab = target_lab[piece]
        big_extra = extra & ~small
        if big_extra.any():
            nxt = lab.max() + 1
            for p in np.flatnonzero(big_extra):
                lab[piece == p] = nxt
                nxt += 1
        if not merged and not big_extra.any():
            break
    _, first_vertex = np.unique(lab, return_index=True)
    rank = np.empty(lab.max() + 1, dtype=np.int64)
    rank[lab[np.sort(first_vertex)]] = np.arange(first_vertex.shape[0])
    return rank[lab]


def voronoi_regions(verts: np.ndarray, faces: np.ndarray, samples: np.ndarray, *, method: str = "heat") -> np.ndarray:
    """Label ``i`` for every vertex geodesically nearest to ``samples[i]``.

    Args:
        verts: ``[n, 3]``; faces: ``[m, 3]``; samples: ``[s]`` distinct vertex indices.
        method: ``"heat"`` (the heat method, ``potpourri3d``: one factorisation, fast) or
            ``"exact"`` (MMP through :class:`~torchfmap.GeodesicDistances`, ~70 ms a sample on 5k vertices).

    Returns:
        ``[n]`` int64 labels in ``[0, s)``; ``labels[samples[i]] == i``.
    """
    samples = np.asarray(samples, dtype=np.int64).reshape(-1)
    n = np.asarray(verts).shape[0]
    if samples.size == 0 or samples.min() < 0 or samples.max() >= n:
        raise ValueError(f"samples must be a non-empty set of vertex indices in [0, {n})")
    if np.unique(samples).size != samples.size:
        raise ValueError("samples must be distinct vertices")
    v, f = np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if method == "heat":
        import potpourri3d as pp3d

        solver = pp3d.MeshHeatMethodDistanceSolver(v, f)
        dist = np.stack([np.asarray(solver.compute_distance(int(s))) for s in samples], 1)
    elif method == "exact":
        from ..eval import GeodesicDistances
        from ..shape import Shape

        geo = GeodesicDistances(Shape(v, f), "exact")
        dist = np.stack([geo.from_source(int(s)) for s in samples], 1)
    else:
        raise ValueError(f"unknown geodesic method {method!r} (expected 'heat' or 'exact')")
    labels = dist.argmin(1)
    labels[samples] = np.arange(samples.size)  # heat distances are only approximately 0 at a source
    return labels.astype(np.int64)


def voronoi_segments(verts: np.ndarray, faces: np.ndarray, n_segments: int = 12, seed_vertex: int = 0, *,
                     method: str = "heat", return_samples: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Geodesic Voronoi regions of ``n_segments`` farthest-point samples.

    The samples are :func:`~torchfmap.sampling.geodesic_farthest_points` started from the vertex
    farthest from ``seed_vertex`` (on a human from vertex 0: head, feet, hands first); each vertex
    takes the label of its geodesically nearest sample (:func:`voronoi_regions`).

    Args:
        verts: ``[n, 3]``; faces: ``[m, 3]``; n_segments: samples (= regions);
        seed_vertex: where the farthest-point sweep starts; method: ``"heat"`` or ``"exact"``.
        return_samples: also return the ``[n_segments]`` sample vertices (region ``i`` holds ``samples[i]``).

    Returns:
        ``[n]`` int64 labels in ``[0, n_segments)`` (and the samples with ``return_samples``).
    """
    from ..sampling import geodesic_farthest_points

    n = np.asarray(verts).shape[0]
    if not 0 <= seed_vertex < n:
        raise ValueError(f"seed_vertex must lie in [0, {n}), got {seed_vertex}")
    cand = np.concatenate([[seed_vertex], np.delete(np.arange(n), seed_vertex)])
    samples = geodesic_farthest_points(verts, faces, n_segments, candidates=cand)
    labels = voronoi_regions(verts, faces, samples, method=method)
    return (labels, samples) if return_samples else labels


# ------------------------------------------------------------------------------ evaluation
def ground_truth_labels(labels_x: np.ndarray, corr_x: np.ndarray, corr_y: np.ndarray, n_y: int) -> np.ndarray:
    """The labels Y should get from ``labels_x`` ``[n_x]`` by the ground-truth correspondence.

    Args:
        corr_x, corr_y: ``[p]`` 0-based vertex ids, row ``i`` the same point on X and Y (as
            :func:`torchfmap.data.datasets.read_vts` reads them); n_y: vertices of Y.

    Returns:
        ``[n_y]`` int64: the label of the X vertex at the same point, ``-1`` where Y's vertex has
        no ground truth (the first row wins where several rows share a Y vertex).
    """
    from ..data.datasets import ground_truth_map

    lab = np.asarray(labels_x, dtype=np.int64).reshape(-1)
    gt = ground_truth_map(corr_x, corr_y, n_y)
    if gt.idx_x.size and gt.idx_x.max() >= lab.size:
        raise ValueError(f"corr_x has ids out of range for {lab.size} labels")
    out = np.full(int(n_y), -1, dtype=np.int64)
    known = gt.p2p_yx >= 0
    out[known] = lab[gt.p2p_yx[known]]
    return out


def label_accuracy(pred: np.ndarray, truth: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Fraction of vertices whose predicted label equals the truth, over the vertices with ``truth >= 0``.

    Args:
        pred, truth: ``[n]`` int labels; weights: ``[n]`` per-vertex weights (e.g. areas; default ones).

    Returns:
        accuracy in ``[0, 1]`` (dimensionless).
    """
    p, t = np.asarray(pred).reshape(-1), np.asarray(truth).reshape(-1)
    if p.shape != t.shape:
        raise ValueError(f"pred has {p.size} labels but truth has {t.size}")
    w = np.ones(t.size) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    known = t >= 0
    if not known.any():
        raise ValueError("truth has no labelled vertex")
    return float((w * (p == t))[known].sum() / w[known].sum())


# ------------------------------------------------------------------------------ collections
def cosegment_by_transfer(reference_labels: np.ndarray, p2p_to_reference: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Consistent labels for a collection: the reference segmentation pulled back to every shape.

    Args:
        reference_labels: ``[n_ref]`` int labels of the reference shape.
        p2p_to_reference: for each shape ``i``, ``[n_i]`` the reference vertex of each of its
            vertices (``match(shape_i, reference).p2p_s2t``, or a collection's consistent maps).

    Returns:
        ``[n_i]`` int64 labels per shape, numbered as the reference's.
    """
    lab = np.asarray(reference_labels, dtype=np.int64).reshape(-1)
    out = []
    for i, p2p in enumerate(p2p_to_reference):
        p2p = np.asarray(p2p, dtype=np.int64)
        if p2p.size and (p2p.min() < 0 or p2p.max() >= lab.size):
            raise ValueError(f"map {i} has reference vertex ids outside [0, {lab.size})")
        out.append(lab[p2p])
    return out


def cosegment_joint(template_basis, bases: Sequence[Any], fmaps: Sequence[Any], n_segments: int, *,
                    k: int | None = None, seed: int = 0, faces: Sequence[np.ndarray | None] | None = None,
                    min_piece: float = 0.02) -> list[np.ndarray]:
    """Co-segmentation by one k-means of every shape's vertices in the template's spectral coordinates.

    A vertex ``v`` of shape ``i`` is carried to the template as the row ``Φ_i[v] C_i`` of its
    eigenfunctions through ``C_i`` (``[k_i, k_0]``: template coefficients → shape ``i`` coefficients,
    the map whose nearest rows give the point map shape ``i`` → template, i.e.
    ``match(shape_i, template).fmap_t2s``), then scaled like the template's GPS embedding
    (:func:`spectral_embedding`); all shapes and the template are clustered together, each weighed
    by its vertex areas, so that a label means the same part everywhere.

    Args:
        template_basis: the template's :class:`~torchfmap.SpectralBasis` (``≥ k + 1`` pairs).
        bases: the other shapes' bases (``≥`` the rows of their map); fmaps: one ``C_i`` per shape.
        n_segments: clusters; k: non-constant template eigenfunctions used (default ``n_segments``).
        faces: optional ``[m_i, 3]`` per shape, template first (``len(bases) + 1``): make each
            shape's segments connected (:func:`connected_segments`; a piece split off may get a
            new label local to its shape).

    Returns:
        labels: template first, then one ``[n_i]`` int64 array per shape in ``bases`` order (prepared vertices).
    """
    import torch

    if len(bases) != len(fmaps):
        raise ValueError(f"{len(bases)} bases but {len(fmaps)} functional maps")
    k = n_segments if k is None else int(k)
    k0 = template_basis.evals.shape[0]
    if not 1 <= k <= k0 - 1:
        raise ValueError(f"k must lie in [1, {k0 - 1}] for a template basis of {k0} pairs, got {k}")
    lam = template_basis.evals.detach().cpu().to(torch.float64)[1 : k + 1]
    scale = 1.0 / lam.clamp_min(1e-12 * float(lam[-1].abs())).sqrt()
    rows = [template_basis.evecs.detach().cpu().to(torch.float64)[:, 1 : k + 1] * scale]
    weights = [template_basis.mass.detach().cpu().to(torch.float64)]
    for i, (b, C) in enumerate(zip(bases, fmaps)):
        C = torch.as_tensor(C).detach().cpu().to(torch.float64)
        ki, kc = C.shape
        if kc < k + 1:
            raise ValueError(f"map {i} has {kc} template columns; k = {k} needs at least {k + 1}")
        if b.evecs.shape[1] < ki:
            raise ValueError(f"map {i} has {ki} rows but its basis only {b.evecs.shape[1]} eigenfunctions")
        emb = b.evecs.detach().cpu().to(torch.float64)[:, :ki] @ C[:, 1 : k + 1]
        rows.append(emb * scale)
        weights.append(b.mass.detach().cpu().to(torch.float64))
    sizes = [r.shape[0] for r in rows]
    # Each shape weighs the same in total, whatever its area and vertex count.
    w = torch.cat([m / m.sum() for m in weights]).numpy()
    labels, _ = kmeans(torch.cat(rows).numpy(), n_segments, weights=w, seed=seed)
    out = np.split(labels, np.cumsum(sizes)[:-1])
    if faces is not None:
        if len(faces) != len(out):
            raise ValueError(f"faces for {len(faces)} shapes but {len(out)} shapes (template first)")
        out = [lab if f is None else _connected_keep_names(lab, f, wi.numpy(), min_piece)
               for lab, f, wi in zip(out, faces, weights)]
    return out


def _connected_keep_names(labels: np.ndarray, faces: np.ndarray, weights: np.ndarray, min_piece: float) -> np.ndarray:
    """:func:`connected_segments` keeping the shared label numbers: each new segment takes the
    original label of most of its vertices, unless that label's main piece has it already."""
    new = connected_segments(labels, faces, weights=weights, min_piece=min_piece)
    out = np.empty_like(labels)
    used: set[int] = set()
    pieces = np.unique(new)
    sizes = np.array([weights[new == p].sum() for p in pieces])
    nxt = int(labels.max()) + 1
    for p in pieces[np.argsort(-sizes)]:
        sel = new == p
        orig = int(np.bincount(labels[sel], weights=weights[sel]).argmax())
        if orig in used:
            orig, nxt = nxt, nxt + 1
        used.add(orig)
        out[sel] = orig
    return out
