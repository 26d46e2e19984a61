"""Functional map networks: cycle consistency, the consistent latent basis, and Consistent ZoomOut.

A network is N shapes and functional maps on some ordered pairs of them. The edge ``(i, j)``
carries functions on shape ``i`` to shape ``j``: ``C_ij`` ``[k_j, k_i]`` (the package convention
with X = i, Y = j), and its point map ``p2p_ji`` ``[n_j]`` sends each vertex of ``j`` to a vertex
of ``i`` (``C_ij = Φ_j⁺ Π_ji Φ_i``).

The latent basis (Wang et al. 2013; Huang, Wang & Guibas 2014) gives every shape ``i`` a matrix
``Y_i`` ``[k_i, m]`` whose columns are the coefficients of ``m`` functions that correspond on all
shapes at once. It minimises ``Σ w_ij ‖C_ij Y_i − Y_j‖²_F`` subject to ``Σ_i d_i Y_iᵀ Y_i = I``
(``d_i`` the total weight of the edges at shape ``i``; then whitened to ``Σ_i Y_iᵀ Y_i = N·I``): the
``m`` generalised eigenvectors of smallest eigenvalue of the block matrix ``W`` with

    W_ii = Σ_{(i,j)} w_ij C_ijᵀ C_ij + Σ_{(h,i)} w_hi I,   W_ij = −w_ij C_ijᵀ,   W_ji = −w_ij C_ij.

The maps ``C_ij = Y_j Y_i⁺`` are then cycle-consistent by construction (``C_jl C_ij = C_il``
whenever ``Y_j`` has full column rank). Consistent ZoomOut (Huang, Ren, Ovsjanikov et al. 2020)
grows the maps as ZoomOut does, but takes every point map from the latent embeddings ``Φ_i Y_i``
of the current network, so each pair's map is corrected by all the others.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .convert import knn, pointmap_to_fmap

__all__ = [
    "ConsistentZoomOutResult",
    "consistent_latent_basis",
    "consistent_zoomout",
    "cycle_consistency_error",
    "cycle_weights", "isometry_weights",
    "latent_fmaps",
    "latent_pointmaps",
    "pointmap_cycle_error",
    "symmetrize_pairs",
]

Edge = tuple[int, int]

#: Above this size of ``W`` (rows), the latent basis is found by sparse shift-invert Lanczos
#: instead of a dense symmetric eigensolver (dense: 0.2 s at 1000 rows, about 10 s at 5000).
_DENSE_LIMIT = 4000
_WEIGHTINGS = ("uniform", "cycle", "isometry", "both")


def _triangles(edges: set[Edge]) -> list[tuple[int, int, int]]:
    """Ordered triples ``(i, j, l)`` of distinct shapes with edges ``(i, j)``, ``(j, l)`` and ``(i, l)``."""
    out_of: dict[int, list[int]] = {}
    for i, j in edges:
        out_of.setdefault(i, []).append(j)
    return [(i, j, l) for i, j in sorted(edges) for l in out_of.get(j, ()) if l != i and (i, l) in edges]


def _square(C: torch.Tensor, k: int | None) -> torch.Tensor:
    return C if k is None else C[:k, :k]


def cycle_consistency_error(fmaps: Mapping[Edge, torch.Tensor], k: int | None = None) -> float:
    """Mean relative path-invariance error of a network over its triangles (dimensionless).

    For every ordered triple of distinct shapes ``(i, j, l)`` whose three maps are present,
    ``‖C_jl C_ij − C_il‖_F / ‖C_il‖_F``: going ``i → j → l`` or ``i → l`` directly carries a
    function the same way. Zero (to rounding) for maps that factor through a latent basis;
    an isometric collection's ground-truth maps reach it only up to discretisation.

    Args:
        fmaps: ``{(i, j): C_ij [k_j, k_i]}``.
        k: compare the leading ``k × k`` blocks only (default: the maps as they are; the sizes
            along each triangle must then agree).

    Returns:
        The mean over triangles; ``nan`` when the network has no triangle.
    """
    tri = _triangles(set(fmaps))
    if not tri:
        return math.nan
    errs = []
    for i, j, l in tri:
        a, b, c = _square(fmaps[(i, j)], k), _square(fmaps[(j, l)], k), _square(fmaps[(i, l)], k)
        if b.shape[1] != a.shape[0] or (b @ a).shape != c.shape:
            raise ValueError(f"maps of triangle {(i, j, l)} have sizes {list(a.shape)}, {list(b.shape)}, "
                             f"{list(c.shape)} that do not compose; pass k to compare square blocks")
        errs.append(float(torch.linalg.norm(b @ a - c) / torch.linalg.norm(c).clamp_min(1e-300)))
    return float(np.mean(errs))


def pointmap_cycle_error(p2p: Mapping[Edge, torch.Tensor], verts: Sequence[torch.Tensor]) -> float:
    """Mean distance between the two ways round each triangle of point maps (units of ``verts``).

    For every triangle ``(i, j, l)`` (edges as in :func:`cycle_consistency_error`), each vertex
    ``v`` of ``l`` goes to ``i`` through ``j`` (``p2p_ji[p2p_lj[v]]``) and directly
    (``p2p_li[v]``); the Euclidean distance between the two vertices of ``i`` is averaged over the
    vertices and the triangles. Point maps from nearest neighbours are never exactly consistent,
    so this reads the size of the disagreement: on unit-area shapes it is a fraction of √area.

    Args:
        p2p: ``{(i, j): p2p_ji [n_j]}`` int64, each vertex of ``j`` to a vertex of ``i``.
        verts: ``[n_i, 3]`` vertex positions of each shape.

    Returns:
        The mean distance; ``nan`` when the network has no triangle.
    """
    tri = _triangles(set(p2p))
    if not tri:
        return math.nan
    errs = []
    for i, j, l in tri:
        through = p2p[(i, j)][p2p[(j, l)]]
        errs.append(float(torch.linalg.norm(verts[i][through] - verts[i][p2p[(i, l)]], dim=-1).mean()))
    return float(np.mean(errs))


def _components(n: int, edges: Sequence[Edge]) -> list[list[int]]:
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in edges:
        parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for a in range(n):
        groups.setdefault(root(a), []).append(a)
    return list(groups.values())


def _check_network(fmaps: Mapping[Edge, torch.Tensor], n_shapes: int) -> None:
    if not fmaps:
        raise ValueError("the network has no maps")
    for i, j in fmaps:
        if not (0 <= i < n_shapes and 0 <= j < n_shapes) or i == j:
            raise ValueError(f"edge {(i, j)} must join two different shapes among 0..{n_shapes - 1}")
    parts = _components(n_shapes, list(fmaps))
    if len(parts) > 1:
        raise ValueError(f"the maps do not connect the collection: shapes {parts[0]} are apart from {parts[1]}")


def consistent_latent_basis(fmaps: Mapping[Edge, torch.Tensor], n_shapes: int, m: int,
                            weights: Mapping[Edge, float] | None = None, k: int | None = None) -> list[torch.Tensor]:
    """The consistent latent basis ``Y_i`` ``[k_i, m]`` of each shape (Wang et al. 2013, Huang et al. 2014).

    The ``m`` generalised eigenvectors of smallest eigenvalue of the network's quadratic form
    ``W`` (module docstring) against its degrees ``D`` (``D_ii = d_i I``, ``d_i`` the total weight
    of the edges at shape ``i``), then whitened so that ``Σ_i Y_iᵀ Y_i = N·I``: each ``Y_i`` is
    close to orthonormal columns and every latent embedding ``Φ_i Y_i`` is on one scale. The
    degrees keep a shape whose maps all weigh little from drawing the latent basis onto itself
    (with ``Σ Y_iᵀ Y_i = N·I`` alone, its block of ``W`` is nearly zero, so it would); for a
    consistent network the solution is the same either way (``Y_j = C_ij Y_i``).

    Args:
        fmaps: ``{(i, j): C_ij [k_j, k_i]}``, connecting all ``n_shapes`` shapes through edges of
            positive weight; sizes may differ between shapes but each shape's size must be the
            same in all its maps.
        n_shapes: N.
        m: latent dimension, ``1 ≤ m ≤ min_i k_i``.
        weights: ``{(i, j): w_ij ≥ 0}`` (default 1 for every edge; edges left out weigh 0).
        k: use the leading ``k × k`` block of every map.

    Returns:
        ``[Y_0, …, Y_{N−1}]``, float64 tensors on the maps' device.
    """
    w = {e: 1.0 if weights is None else float(weights.get(e, 0.0)) for e in fmaps}
    for e, v in w.items():
        if v < 0 or not math.isfinite(v):
            raise ValueError(f"weight of edge {e} must be a finite non-negative number, got {v}")
    _check_network({e: C for e, C in fmaps.items() if w[e] > 0}, n_shapes)
    maps = {e: _square(C, k).double() for e, C in fmaps.items() if w[e] > 0}
    sizes: dict[int, int] = {}
    for (i, j), C in maps.items():
        for s, size in ((i, C.shape[1]), (j, C.shape[0])):
            if sizes.setdefault(s, size) != size:
                raise ValueError(f"shape {s} has basis size {sizes[s]} in one map and {size} in another")
    if not 1 <= m <= min(sizes.values()):
        raise ValueError(f"latent dimension m={m} must lie in [1, smallest map size {min(sizes.values())}]")
    offsets = np.concatenate([[0], np.cumsum([sizes[s] for s in range(n_shapes)])])
    device = next(iter(maps.values())).device
    total = int(offsets[-1])
    W = torch.zeros(total, total, dtype=torch.float64, device=device)
    degree = torch.zeros(total, dtype=torch.float64, device=device)
    for (i, j), C in maps.items():
        si, sj = slice(offsets[i], offsets[i + 1]), slice(offsets[j], offsets[j + 1])
        W[si, si] += w[(i, j)] * (C.T @ C)
        W[sj, sj] += w[(i, j)] * torch.eye(sizes[j], dtype=W.dtype, device=device)
        W[si, sj] -= w[(i, j)] * C.T
        W[sj, si] -= w[(i, j)] * C
        degree[si] += w[(i, j)]
        degree[sj] += w[(i, j)]
    # D^(-1/2) W D^(-1/2) z = λ z, y = D^(-1/2) z: the generalised problem as a standard one.
    scale = degree.rsqrt()
    A = scale[:, None] * W * scale[None, :]
    A = 0.5 * (A + A.T)
    vecs = torch.linalg.eigh(A)[1][:, :m] if total <= _DENSE_LIMIT else _sparse_smallest(A, m)
    vecs = scale[:, None] * vecs
    # Whitening: any Y R (R invertible) gives the same maps Y_j Y_i⁺; this R makes Σ Y_iᵀ Y_i = N I.
    evals, evecs = torch.linalg.eigh(vecs.T @ vecs / n_shapes)
    vecs = vecs @ (evecs * evals.clamp_min(1e-300).rsqrt()) @ evecs.T
    return [vecs[offsets[s]:offsets[s + 1]] for s in range(n_shapes)]


def _sparse_smallest(W: torch.Tensor, m: int) -> torch.Tensor:
    """``m`` eigenvectors of smallest eigenvalue of the PSD matrix ``W``, by shift-invert Lanczos
    just below 0 (W is block-sparse: dense blocks on the network's edges only)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    Ws = sp.csc_matrix(W.cpu().numpy())
    vals, vecs = eigsh(Ws, k=m, sigma=-1e-6, which="LM")
    order = np.argsort(vals)
    return torch.as_tensor(vecs[:, order], dtype=W.dtype, device=W.device)


def latent_fmaps(Y: Sequence[torch.Tensor], edges: Sequence[Edge] | None = None) -> dict[Edge, torch.Tensor]:
    """Cycle-consistent maps ``C_ij = Y_j Y_i⁺`` ``[k_j, k_i]`` from a latent basis.

    Args:
        Y: ``[k_i, m]`` per shape; edges: the ``(i, j)`` pairs wanted (default every ordered pair).
    """
    n = len(Y)
    edges = [(i, j) for i in range(n) for j in range(n) if i != j] if edges is None else list(edges)
    pinv = {i: torch.linalg.pinv(Y[i]) for i in {e[0] for e in edges}}
    return {(i, j): Y[j] @ pinv[i] for i, j in edges}


def latent_pointmaps(Y: Sequence[torch.Tensor], evecs: Sequence[torch.Tensor],
                     edges: Sequence[Edge]) -> dict[Edge, torch.Tensor]:
    """Point maps ``p2p_ji`` ``[n_j]`` by nearest neighbours in the latent embeddings ``Φ_i Y_i``.

    Args:
        Y: ``[k_i, m]`` per shape; evecs: ``[n_i, ≥k_i]`` per shape (all vertices or a sample);
        edges: the ``(i, j)`` pairs wanted.

    Returns:
        ``{(i, j): p2p_ji}``: for each row of ``evecs[j]``, the nearest row of ``evecs[i]``.
    """
    # Single precision: neighbours only need ranking, and knn then skips its re-ranking pass
    # (the search is most of Consistent ZoomOut's time).
    emb = {s: (evecs[s][:, :Y[s].shape[0]].to(Y[s].dtype) @ Y[s]).float() for s in {v for e in edges for v in e}}
    into: dict[int, list[int]] = {}
    for i, j in edges:
        into.setdefault(i, []).append(j)
    out = {}
    for i, js in into.items():
        # One search per reference shape, its queries stacked: fewer, larger products.
        idx = knn(torch.cat([emb[j] for j in js]), emb[i])[1]
        for j, p in zip(js, torch.split(idx, [emb[j].shape[0] for j in js])):
            out[(i, j)] = p
    return {e: out[e] for e in edges}


def cycle_weights(fmaps: Mapping[Edge, torch.Tensor], k: int | None = None) -> dict[Edge, float]:
    """Edge weights from the triangles through each edge: ``exp(−(d / median d)² / 2)``.

    ``d_ij`` is the median of :func:`cycle_consistency_error`'s triangle errors over the triangles
    that contain edge ``(i, j)`` (a robust stand-in for the cycle-consistency weights of Huang et
    al. 2020): a wrong map sits in many inconsistent triangles and weighs little; an edge in no
    triangle gets weight 1.

    Args:
        fmaps: ``{(i, j): C_ij [k_j, k_i]}``; k: compare leading ``k × k`` blocks.

    Returns:
        ``{(i, j): w_ij}`` in ``(0, 1]``.
    """
    per_edge: dict[Edge, list[float]] = {e: [] for e in fmaps}
    for i, j, l in _triangles(set(fmaps)):
        a, b, c = _square(fmaps[(i, j)], k), _square(fmaps[(j, l)], k), _square(fmaps[(i, l)], k)
        err = float(torch.linalg.norm(b @ a - c) / torch.linalg.norm(c).clamp_min(1e-300))
        for e in ((i, j), (j, l), (i, l)):
            per_edge[e].append(err)
    d = {e: float(np.median(v)) for e, v in per_edge.items() if v}
    if not d:
        return {e: 1.0 for e in fmaps}
    scale = max(float(np.median(list(d.values()))), 1e-12)
    return {e: math.exp(-0.5 * (d[e] / scale) ** 2) if e in d else 1.0 for e in fmaps}


def isometry_weights(fmaps: Mapping[Edge, torch.Tensor], k: int | None = None,
                     sharpness: float = 2.0) -> dict[Edge, float]:
    """Edge weights from how far each map is from orthogonal: ``exp(−sharpness (e / median e)²)``.

    ``e_ij = ‖C_ijᵀ C_ij − I‖_F / √k`` (0 for an area-preserving map between isometric shapes).
    Maps of near-isometric shapes that swap parts (an arm for an arm, a leg for a leg, the usual
    failure on humans) fold and stretch and lose orthogonality: on 90 classical FAUST_r maps of one
    person, ``e`` at k = 20 was 0.10 (median) for the right maps and 0.30 for the wrong ones.

    Args:
        fmaps: ``{(i, j): C_ij}``; k: use the leading ``k × k`` blocks; sharpness: how fast the
            weight falls with the error (relative to the median).

    Returns:
        ``{(i, j): w_ij}`` in ``(0, 1]``.
    """
    e = {}
    for edge, C in fmaps.items():
        C = _square(C, k)
        eye = torch.eye(C.shape[1], dtype=C.dtype, device=C.device)
        e[edge] = float(torch.linalg.norm(C.T @ C - eye)) / math.sqrt(C.shape[1])
    scale = max(float(np.median(list(e.values()))), 1e-12)
    return {edge: math.exp(-sharpness * (v / scale) ** 2) for edge, v in e.items()}


def symmetrize_pairs(fmaps: Mapping[Edge, torch.Tensor], k: int | None = None) -> dict[Edge, torch.Tensor]:
    """For each pair of shapes mapped both ways, ``C_ji = C_ijᵀ`` from the map closer to orthogonal.

    For near-isometric shapes the maps are close to orthogonal, so the inverse of a map is its
    transpose; keeping the better direction of each pair (smaller ``‖CᵀC − I‖_F``) is the
    reduced space of Consistent ZoomOut's isometric variant (Huang et al. 2020).

    Args:
        fmaps: ``{(i, j): C_ij [k, k]}``; k: work with leading ``k × k`` blocks.

    Returns:
        A new dict with the same edges (square ``[k, k]`` maps).
    """
    out = {e: _square(C, k) for e, C in fmaps.items()}
    for i, j in list(out):
        if i < j and (j, i) in out:
            a, b = out[(i, j)], out[(j, i)]
            eye = torch.eye(a.shape[1], dtype=a.dtype, device=a.device)
            if torch.linalg.norm(a.T @ a - eye) <= torch.linalg.norm(b.T @ b - eye):
                out[(j, i)] = a.T
            else:
                out[(i, j)] = b.T
    return out


@dataclass
class ConsistentZoomOutResult:
    """What :func:`consistent_zoomout` returns.

    Attributes:
        fmaps: ``{(i, j): C_ij [k_final, k_final]}`` cycle-consistent maps ``Y_j Y_i⁺``.
        p2p: ``{(i, j): p2p_ji [n_j]}`` full-resolution point maps from the final latent embeddings.
        latent: ``Y_i`` ``[k_final, m]`` of each shape.
        weights: the edge weights of the last latent basis.
    """

    fmaps: dict[Edge, torch.Tensor]
    p2p: dict[Edge, torch.Tensor]
    latent: list[torch.Tensor]
    weights: dict[Edge, float]


def consistent_zoomout(fmaps: Mapping[Edge, torch.Tensor], evecs: Sequence[torch.Tensor],
                       mass: Sequence[torch.Tensor], k_init: int, k_final: int, step: int = 5, *,
                       latent_ratio: float = 0.9, samples: Sequence[torch.Tensor] | None = None,
                       weighting: str = "both", isometric: bool = True,
                       pairs: Sequence[Edge] | None = None,
                       callback: Callable[[int], None] | None = None) -> ConsistentZoomOutResult:
    """Consistent ZoomOut (Huang, Ren, Ovsjanikov et al. 2020): ZoomOut on a whole network at once.

    At each size ``k`` (``k_init``, ``k_init + step``, …, ``k_final``): the maps' leading
    ``k × k`` blocks (made pairwise transposes with ``isometric``, weighted by ``weighting``)
    give a latent basis of ``m = ⌈latent_ratio · k⌉`` functions; point maps of every edge by
    nearest neighbours of the latent embeddings ``Φ_i Y_i``; their functional maps at the next
    size. The final point maps are extracted at full resolution, and, when the iterations ran on
    samples, the maps are projected once more at full resolution and the latent basis solved
    again (as :func:`~torchfmap.fmap.refine.zoomout` removes the sampling's aliasing).

    Args:
        fmaps: ``{(i, j): C_ij}`` initial maps of at least ``k_init × k_init`` (larger maps are
            truncated), connecting all shapes.
        evecs: ``[n_i, ≥k_final]`` M-orthonormal eigenvectors per shape; mass: ``[n_i]`` per shape.
        k_init, k_final, step: sizes, as ZoomOut's.
        latent_ratio: ``m / k`` in ``(0, 1]``; below 1 the latent basis leaves out the directions
            the network agrees on least.
        samples: ``[s_i]`` vertex indices per shape for the intermediate iterations (``None``: all).
        weighting: edge weights, recomputed at every size: ``"cycle"`` (:func:`cycle_weights`),
            ``"isometry"`` (:func:`isometry_weights`), ``"both"`` (their product) or ``"uniform"``.
        isometric: apply :func:`symmetrize_pairs` at every size.
        pairs: the edges whose final maps are returned (default: the edges of ``fmaps``; any
            ordered pair of shapes may be asked for, the latent basis maps them all).
        callback: called with each size ``k`` once its latent basis is solved (progress bars).

    Returns:
        :class:`ConsistentZoomOutResult`.
    """
    n = len(evecs)
    if len(mass) != n or (samples is not None and len(samples) != n):
        raise ValueError(f"evecs, mass and samples must have one entry per shape; got {len(evecs)}, {len(mass)}"
                         f"{'' if samples is None else f', {len(samples)}'}")
    if not 1 <= k_init <= k_final or step < 1:
        raise ValueError(f"need 1 <= k_init <= k_final and step >= 1, got k_init={k_init}, k_final={k_final}, "
                         f"step={step}")
    if not 0 < latent_ratio <= 1:
        raise ValueError(f"latent_ratio must lie in (0, 1], got {latent_ratio}")
    if weighting not in _WEIGHTINGS:
        raise ValueError(f"unknown weighting {weighting!r} (expected one of {', '.join(_WEIGHTINGS)})")
    for s, e in enumerate(evecs):
        if e.shape[1] < k_final:
            raise ValueError(f"shape {s} has {e.shape[1]} basis functions but k_final is {k_final}")
    for e, C in fmaps.items():
        if min(C.shape) < k_init:
            raise ValueError(f"map {e} of size {list(C.shape)} is smaller than k_init={k_init}")
    _check_network(fmaps, n)
    edges = sorted(fmaps)
    sub = list(evecs) if samples is None else [ev[torch.as_tensor(s, device=ev.device)] for ev, s in zip(evecs, samples)]

    def latent(maps: Mapping[Edge, torch.Tensor], k: int) -> tuple[list[torch.Tensor], dict[Edge, float]]:
        maps = symmetrize_pairs(maps, k) if isometric else {e: C[:k, :k] for e, C in maps.items()}
        w = {e: 1.0 for e in maps}
        if weighting in ("cycle", "both"):
            w = cycle_weights(maps)
        if weighting in ("isometry", "both"):
            iso = isometry_weights(maps)
            w = {e: w[e] * iso[e] for e in maps}
        return consistent_latent_basis(maps, n, max(1, math.ceil(latent_ratio * k)), w), w

    def project(p2p: Mapping[Edge, torch.Tensor], bases: Sequence[torch.Tensor], k: int, m_y) -> dict:
        return {(i, j): pointmap_to_fmap(p, bases[i][:, :k], bases[j][:, :k], None if m_y is None else m_y[j])
                for (i, j), p in p2p.items()}

    maps: dict[Edge, torch.Tensor] = {e: C[:k_init, :k_init].double() for e, C in fmaps.items()}
    k = k_init
    while True:
        Y, w = latent(maps, k)
        if callback is not None:
            callback(k)
        if k == k_final:
            break
        k_next = min(k + step, k_final)
        maps = project(latent_pointmaps(Y, sub, edges), sub, k_next, mass if samples is None else None)
        k = k_next
    if samples is not None:
        maps = project(latent_pointmaps(Y, evecs, edges), evecs, k_final, mass)
        Y, w = latent(maps, k_final)
    wanted = edges if pairs is None else list(pairs)
    return ConsistentZoomOutResult(latent_fmaps(Y, wanted), latent_pointmaps(Y, evecs, wanted), Y, w)
