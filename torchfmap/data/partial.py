"""Partial shapes with exact ground truth: plane cuts and holes.

Each generator removes part of a mesh's surface and returns a :class:`PartialShape`: the remaining
mesh (faces re-indexed, no unreferenced vertex, one connected component, edge- and
vertex-manifold) and ``kept``, the original index of each remaining vertex. Vertex positions are
copied, never moved, so part vertex ``i`` *is* original vertex ``kept[i]``: composing ``kept`` with
the original's ground truth gives the part's.

Fractions are of the original's surface **area** (not of its vertex count), the quantity the
partial functional map reads (Weyl's law ties the map's rank to the area ratio).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from ..shape import Shape, _edge_counts

__all__ = ["PARTS", "PartialShape", "boundary_loops", "check_part_kind", "fill_holes", "holes", "part_ground_truth", "plane_cut",
           "random_part", "submesh"]

#: Kinds of part :func:`random_part` draws.
PARTS = ("cut", "holes")


@dataclass
class PartialShape:
    """A part of a mesh.

    Attributes:
        shape: the part (a :class:`~torchfmap.Shape`, vertex ``i`` at the original's ``kept[i]``).
        kept: ``[n_part]`` int64 increasing indices into the original's vertices.
        removed_fraction: area removed ÷ original area (in ``[0, 1)``).
    """

    shape: Shape
    kept: np.ndarray
    removed_fraction: float

    @property
    def area_fraction(self) -> float:
        """Area kept ÷ original area."""
        return 1.0 - self.removed_fraction


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """``[b, 2]`` edges used by exactly one face."""
    edges, count = _edge_counts(faces)
    return edges[count == 1]


def _clean(faces: np.ndarray, n: int) -> np.ndarray:
    """The faces of the largest manifold component of a face subset of a manifold mesh.

    A face subset of an edge-manifold mesh stays edge-manifold but may pinch at a vertex (two fans
    meeting at one vertex: more than two boundary edges there). Pinched vertices and their faces are
    dropped until none is left; components are then taken through shared *edges*, so that a
    component never hangs on a single vertex.
    """
    faces = np.asarray(faces, dtype=np.int64)
    while faces.shape[0]:
        b = _boundary_edges(faces)
        deg = np.bincount(b.ravel(), minlength=n)
        pinched = deg > 2
        if not pinched.any():
            break
        faces = faces[~pinched[faces].any(1)]
    if not faces.shape[0]:
        return faces
    # Faces adjacent through an edge: pair the two faces of each interior edge.
    m = faces.shape[0]
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(m), 3)
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks, fs = key[order], fid[order]
    same = ks[1:] == ks[:-1]
    adj = sp.coo_matrix((np.ones(int(same.sum())), (fs[:-1][same], fs[1:][same])), shape=(m, m))
    n_comp, label = connected_components(adj, directed=False)
    if n_comp > 1:
        faces = faces[label == np.bincount(label).argmax()]
        # The component cannot pinch anew: its vertices' fans are those it had.
    return faces


def submesh(shape: Shape, keep_vertex: np.ndarray) -> tuple[Shape, np.ndarray]:
    """The largest manifold component of the faces whose three vertices are kept.

    Args:
        shape: a triangle mesh (``[n, 3]`` vertices, ``[m, 3]`` faces).
        keep_vertex: ``[n]`` bool, the vertices allowed to remain.

    Returns:
        ``(part, kept)``: the re-indexed mesh and ``kept`` ``[n_part]`` int64 original indices.
    """
    if shape.faces is None:
        raise ValueError("partial shapes are cut from triangle meshes, not point clouds")
    keep_vertex = np.asarray(keep_vertex, dtype=bool)
    faces = shape.faces[keep_vertex[shape.faces].all(1)]
    faces = _clean(faces, shape.n_verts)
    if not faces.shape[0]:
        raise ValueError(f"{shape.name or 'shape'}: nothing is left of the mesh")
    kept = np.unique(faces)
    new_index = np.full(shape.n_verts, -1, dtype=np.int64)
    new_index[kept] = np.arange(kept.size)
    part = Shape(shape.verts[kept].copy(), new_index[faces], name=f"{shape.name}-partial" if shape.name else "partial")
    return part, kept.astype(np.int64)


def _vertex_area(shape: Shape) -> np.ndarray:
    a = shape.face_areas()
    return np.bincount(shape.faces.ravel(), weights=np.repeat(a / 3.0, 3), minlength=shape.n_verts)


def _removed(shape: Shape, keep_vertex: np.ndarray, total: float) -> tuple[float, Shape, np.ndarray]:
    part, kept = submesh(shape, keep_vertex)
    return 1.0 - part.area() / total, part, kept


def _fit_threshold(shape: Shape, score: np.ndarray, fraction: float, lo: float, hi: float,
                   iters: int = 30) -> tuple[float, Shape, np.ndarray]:
    """Bisection on ``t`` so that removing the vertices with ``score < t`` removes ``fraction``
    of the area (measured after cleaning, which may remove more: the fit accounts for it)."""
    total = shape.area()
    best = None
    for _ in range(iters):
        t = 0.5 * (lo + hi)
        got, part, kept = _removed(shape, score >= t, total)
        if best is None or abs(got - fraction) < abs(best[0] - fraction):
            best = (got, part, kept)
        if abs(got - fraction) < 2e-3:
            break
        if got < fraction:
            lo = t
        else:
            hi = t
    return best  # type: ignore[return-value]


def plane_cut(shape: Shape, fraction: float, normal: np.ndarray | None = None, seed: int = 0,
              tol: float = 0.03, tries: int = 20) -> PartialShape:
    """Remove the vertices on one side of a plane so that about ``fraction`` of the area goes.

    Args:
        shape: a triangle mesh.
        fraction: area to remove ÷ the shape's area, in ``(0, 1)``.
        normal: ``[3]`` the plane's normal (the side it points to is removed); default a random
            direction from ``seed``. The plane's offset is fitted to ``fraction``.
        seed: random seed of the direction.
        tol: accepted ``|removed − fraction|``. A plane may split the rest in several components
            (keeping the largest removes more): with a random normal, other directions are then
            tried, up to ``tries``; the closest result is returned.

    Returns:
        :class:`PartialShape`.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    rng = np.random.default_rng(seed)

    def scores():
        for _ in range(1 if normal is not None else tries):
            n = rng.normal(size=3) if normal is None else np.asarray(normal, dtype=np.float64)
            # −height along the normal: the highest vertices (score < t) are removed.
            score = -(shape.verts @ (n / np.linalg.norm(n)))
            yield score, float(score.min()) - 1e-9, float(score.max()) + 1e-9

    return _closest_fit(shape, scores(), fraction, tol)


def _closest_fit(shape: Shape, scores, fraction: float, tol: float) -> PartialShape:
    """The cut of the first ``(score, lo, hi)`` whose fitted threshold removes ``fraction`` of the
    area to within ``tol``, else of the closest one."""
    best = None
    for score, lo, hi in scores:
        got, part, kept = _fit_threshold(shape, score, fraction, lo, hi)
        if best is None or abs(got - fraction) < abs(best[0] - fraction):
            best = (got, part, kept)
        if abs(got - fraction) <= tol:
            break
    got, part, kept = best  # type: ignore[misc]
    return PartialShape(part, kept, float(got))


def _edge_graph(shape: Shape) -> sp.csr_matrix:
    f = shape.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(shape.verts[e[:, 0]] - shape.verts[e[:, 1]], axis=1)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(shape.n_verts,) * 2).tocsr()
    return g.maximum(g.T)


def holes(shape: Shape, n_holes: int, fraction: float, seed: int = 0, tol: float = 0.03,
          tries: int = 20) -> PartialShape:
    """Remove ``n_holes`` geodesic discs (edge-graph distances) of one common radius around
    spread-out random centres, totalling about ``fraction`` of the area.

    Args:
        shape: a triangle mesh.
        n_holes: number of discs (≥ 1).
        fraction: area to remove ÷ the shape's area, in ``(0, 1)``.
        seed: random seed of the centres. Centres are drawn one by one, each the farthest
            (geodesically) from the previous ones among a random half of the vertices, so that
            discs rarely merge.
        tol, tries: as for :func:`plane_cut` (a disc may cut off a limb, which the largest
            component then drops; other centres are tried).

    Returns:
        :class:`PartialShape`.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    if n_holes < 1:
        raise ValueError(f"n_holes must be at least 1, got {n_holes}")
    rng = np.random.default_rng(seed)
    graph = _edge_graph(shape)

    def scores():
        for _ in range(tries):
            centres = [int(rng.integers(shape.n_verts))]
            dist = dijkstra(graph, indices=centres[0])
            for _ in range(n_holes - 1):
                pool = rng.random(shape.n_verts) < 0.5
                centres.append(int(np.argmax(np.where(pool, dist, -1.0))))
                dist = np.minimum(dist, dijkstra(graph, indices=centres[-1]))
            yield dist, 0.0, float(dist.max())

    return _closest_fit(shape, scores(), fraction, tol)


def check_part_kind(kind: str) -> None:
    """Refuse, with a ``ValueError`` naming it, a kind of part that is not one of :data:`PARTS`."""
    if kind not in PARTS:
        raise ValueError(f"unknown part kind {kind!r} (expected one of {', '.join(PARTS)})")


def random_part(shape: Shape, kind: str, seed: int = 0) -> PartialShape:
    """A random part of the kinds the partial benchmark and partial training use: ``"cut"``, a
    plane removing 25–40 % of the area; ``"holes"``, 3–6 discs removing 10–25 % (drawn from ``seed``)."""
    check_part_kind(kind)
    rng = np.random.default_rng(seed)
    if kind == "cut":
        return plane_cut(shape, float(rng.uniform(0.25, 0.40)), seed=seed)
    return holes(shape, int(rng.integers(3, 7)), float(rng.uniform(0.10, 0.25)), seed=seed)


def part_ground_truth(corr: np.ndarray, kept: np.ndarray, n_verts: int) -> np.ndarray:
    """The ground-truth rows ``corr`` ``[p]`` of a shape with ``n_verts`` vertices, re-indexed to
    its part (``kept``): the part's vertex for each row, ``-1`` where the row's vertex was removed."""
    inv = np.full(n_verts, -1, dtype=np.int64)
    inv[kept] = np.arange(kept.size)
    return inv[np.asarray(corr, dtype=np.int64)]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary loops of a vertex-manifold triangle mesh ``faces`` ``[m, 3]``: each an
    ``[l]`` int64 array of vertices in the order of its faces' winding (empty list when closed)."""
    f = np.asarray(faces, dtype=np.int64)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(f.max()) + 1
    key = half[:, 0] * n + half[:, 1]
    border = half[~np.isin(half[:, 1] * n + half[:, 0], key)]  # half-edges without a twin
    if not border.size:
        return []
    nxt = np.full(n, -1, dtype=np.int64)
    if np.unique(border[:, 0]).size != border.shape[0]:
        raise ValueError("the boundary pinches at a vertex (two boundary edges leave it): not vertex-manifold")
    nxt[border[:, 0]] = border[:, 1]
    loops, seen = [], np.zeros(n, dtype=bool)
    for start in border[:, 0]:
        if seen[start]:
            continue
        loop, v = [], int(start)
        while not seen[v]:
            seen[v] = True
            loop.append(v)
            v = int(nxt[v])
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def fill_holes(shape: Shape) -> Shape:
    """The mesh with every boundary loop closed by a fan around one new vertex at the loop's
    centroid: a closed mesh whose first ``shape.n_verts`` vertices are the original's, in order.

    A part with small holes is then nearly its full shape again (same topology, a flat patch for
    each hole), so a matcher of whole shapes can match it; read the map on the first
    ``shape.n_verts`` vertices. New faces keep the neighbouring faces' orientation.
    """
    if shape.faces is None:
        raise ValueError("fill_holes needs a triangle mesh, not a point cloud")
    loops = boundary_loops(shape.faces)
    if not loops:
        return shape
    n = shape.n_verts
    centres = np.stack([shape.verts[lp].mean(0) for lp in loops])
    # A boundary half-edge (a, b) belongs to a face winding a -> b: the cap's face is (b, a, c).
    caps = [np.stack([np.roll(lp, -1), lp, np.full(lp.size, n + i)], 1) for i, lp in enumerate(loops)]
    return Shape(np.concatenate([shape.verts, centres]), np.concatenate([shape.faces, *caps]),
                 name=f"{shape.name}-filled" if shape.name else "filled")
