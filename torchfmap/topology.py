"""Topology of functions on shapes: persistence diagrams, Betti numbers, Reeb graphs and
persistence-based descriptors.

Persistence is that of the **lower-star filtration** of a per-vertex function ``f`` on a triangle
mesh: a vertex enters at ``f(v)``, an edge or a triangle at the largest value of its vertices, so
the sublevel sets ``{f ≤ c}`` grow through the critical values of ``f``. The reduction is gudhi's
(:class:`gudhi.SimplexTree`, coefficients in Z/11, which give the rational Betti numbers of any
mesh without 11-torsion, i.e. of every surface). A pair ``(dim, birth, death)`` is a class of
dimension ``dim`` (0: components, 1: loops, 2: closed surfaces) born at ``birth`` and dying at
``death``; classes that never die (the homology of the mesh itself) have ``death = inf``.

The Reeb graph here is the discrete, Mapper-like approximation (the cover of the range of ``f``
by disjoint intervals): it tends to the true Reeb graph as the intervals shrink, as long as each
interval stays wider than the variation of ``f`` along one mesh edge.

Signatures: :func:`persistence_signature` (one vector per shape) and
:func:`vertex_persistence_signature` (``[n, T]`` per vertex), both from the superlevel persistence
of the heat kernel signature at several times, whose maxima are the tips of protrusions (feet,
hands, head). Both are invariant to vertex renumbering and rigid motion (HKS is intrinsic) and the
per-shape one is stable: by the stability theorem of persistence, a change of at most ε in HKS
moves each entry by at most 2ε.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

if TYPE_CHECKING:
    import gudhi
    import torch

    from .spectral import SpectralBasis

__all__ = [
    "ReebGraph",
    "betti_numbers",
    "diagram",
    "lower_star_tree",
    "persistence",
    "persistence_signature",
    "reeb_graph",
    "vertex_persistence",
    "vertex_persistence_signature",
]

Pair = tuple[int, float, float]


def _mesh(shape: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(verts [n, 3] float64, faces [m, 3] int64)`` of a Shape, a PreparedShape or a ``(verts, faces)`` pair."""
    if isinstance(shape, (tuple, list)) and len(shape) == 2:
        verts, faces = shape
    elif hasattr(shape, "verts") and hasattr(shape, "faces"):
        verts, faces = shape.verts, shape.faces
    else:
        raise ValueError(f"expected a Shape, a PreparedShape or (verts, faces), got {type(shape).__name__}")
    if faces is None:
        raise ValueError("topology needs a triangle mesh, got a point cloud (no faces)")
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must be [n, 3], got {list(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces must be a non-empty [m, 3] array, got {list(faces.shape)}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"face indices out of range [0, {len(verts)})")
    return verts, faces


def _values(f: Any, n: int) -> np.ndarray:
    """``f`` as a float64 numpy array ``[n]`` (a torch tensor is detached and moved to the CPU)."""
    if hasattr(f, "detach"):
        f = f.detach().cpu().numpy()
    f = np.asarray(f, dtype=np.float64)
    if f.shape != (n,):
        raise ValueError(f"f must have one value per vertex, shape [{n}], got {list(f.shape)}")
    if not np.all(np.isfinite(f)):
        raise ValueError("f has NaN or infinite values")
    return f


def _edges(faces: np.ndarray) -> np.ndarray:
    """``[e, 2]`` the unique undirected edges of the faces, each as (smaller, larger) index."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])  # one integer per edge: a 1-d unique is several times faster
    return np.stack([key // n, key % n], 1)


def lower_star_tree(shape: Any, f: Any) -> gudhi.SimplexTree:
    """The lower-star filtration of ``f`` as a :class:`gudhi.SimplexTree` (vertices, edges, triangles).

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.PreparedShape` (its prepared
            vertices) or ``(verts [n, 3], faces [m, 3])``.
        f: ``[n]`` a value per vertex (numpy or torch).

    Returns:
        a simplex tree whose every simplex has the filtration value max of ``f`` on its vertices.
    """
    import gudhi

    verts, faces = _mesh(shape)
    f = _values(f, len(verts))
    edges = _edges(faces)
    st = gudhi.SimplexTree()
    # Batches by dimension, lowest first: insert_batch keeps the smallest value of a repeated
    # simplex, so faces inserted before their cofaces keep their own (lower) values.
    st.insert_batch(np.arange(len(verts))[None, :], f)
    st.insert_batch(edges.T, f[edges].max(1))
    st.insert_batch(faces.T, f[faces].max(1))
    return st


def persistence(shape: Any, f: Any, *, dims: Iterable[int] | None = None,
                min_persistence: float = 0.0) -> list[Pair]:
    """Persistence diagram of the lower-star filtration of ``f`` on a mesh.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.PreparedShape` or ``(verts, faces)``
            (for a prepared shape, ``f`` lives on its cleaned vertices: ``f_original[prepared.from_core]``).
        f: ``[n]`` a value per vertex (any units; births and deaths are in the same units).
        dims: keep only these homology dimensions (0, 1, 2); default all.
        min_persistence: keep only pairs with ``death − birth`` strictly above it (the default
            drops the zero-length pairs of regular vertices).

    Returns:
        ``[(dim, birth, death), ...]`` sorted by dimension, then by decreasing persistence;
        ``death`` is ``inf`` for the essential classes (the mesh's own homology).
    """
    if min_persistence < 0:
        raise ValueError(f"min_persistence must be >= 0, got {min_persistence}")
    st = lower_star_tree(shape, f)
    # persistence_dim_max: without it gudhi stops below the top dimension and drops H2.
    raw = st.persistence(min_persistence=min_persistence, persistence_dim_max=True)
    keep = None if dims is None else {int(d) for d in dims}
    out = [(int(d), float(b), float(e)) for d, (b, e) in raw if keep is None or d in keep]
    out.sort(key=lambda p: (p[0], -(p[2] - p[1])))
    return out


def diagram(pairs: Iterable[Pair], dim: int) -> np.ndarray:
    """``[m, 2]`` (birth, death) of the pairs of dimension ``dim`` (as gudhi's distances take them)."""
    rows = [(b, d) for k, b, d in pairs if k == dim]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


def betti_numbers(shape: Any) -> tuple[int, int, int]:
    """``(b0, b1, b2)`` of a triangle mesh: components, independent loops, closed components.

    Read off the essential classes of a constant function's filtration (any function gives the
    same): e.g. ``(1, 0, 1)`` for a sphere, ``(1, 2, 1)`` for a torus, ``(1, 0, 0)`` for a disk.
    Every vertex counts, so a vertex that no face uses is a component of its own.
    """
    verts, _ = _mesh(shape)
    pairs = persistence(shape, np.zeros(len(verts)))
    counts = [0, 0, 0]
    for d, _, death in pairs:
        if math.isinf(death):
            counts[d] += 1
    return counts[0], counts[1], counts[2]


def vertex_persistence(shape: Any, f: Any, *, superlevel: bool = False) -> np.ndarray:
    """``[n]`` the persistence of the 0-dimensional class each vertex gives birth to.

    A local minimum of ``f`` (a local maximum with ``superlevel``) starts a component of the
    sublevel (superlevel) set; it gets ``death − birth`` of that component, the global one gets
    ``max f − min f`` (the pairing of extended persistence), every other vertex 0. Units of ``f``.
    """
    verts, _ = _mesh(shape)
    g = -_values(f, len(verts)) if superlevel else _values(f, len(verts))
    st = lower_star_tree(shape, g)
    st.compute_persistence(persistence_dim_max=True)
    regular, essential = st.lower_star_persistence_generators()
    out = np.zeros(len(verts))
    if len(regular) and len(regular[0]):
        born, died = regular[0][:, 0], regular[0][:, 1]
        # Ties in f give zero-length pairs; np.maximum keeps a vertex's real class if it has one.
        np.maximum.at(out, born, g[died] - g[born])
    if len(essential) and len(essential[0]):
        out[essential[0]] = g.max() - g.min()
    return out


# --------------------------------------------------------------------------------------- Reeb graph
@dataclass
class ReebGraph:
    """A discrete Reeb graph of a function on a mesh.

    Attributes:
        values: ``[m]`` mean of ``f`` over each node's vertices (units of ``f``).
        positions: ``[m, 3]`` mean position of each node's vertices (for drawing; a ring-shaped
            level set has its mean inside the ring).
        edges: ``[e, 2]`` node pairs ``(i, j)``, ``i < j``.
        node_of_vertex: ``[n]`` the node each mesh vertex belongs to.
        levels: ``[m]`` the interval (0 … n_levels − 1) of each node.
        sizes: ``[m]`` number of vertices in each node.
        bin_edges: ``[n_levels + 1]`` the interval bounds in units of ``f``.
    """

    values: np.ndarray
    positions: np.ndarray
    edges: np.ndarray
    node_of_vertex: np.ndarray
    levels: np.ndarray
    sizes: np.ndarray
    bin_edges: np.ndarray

    @property
    def n_nodes(self) -> int:
        return len(self.values)

    def degrees(self) -> np.ndarray:
        """``[m]`` number of edges at each node."""
        return np.bincount(self.edges.ravel(), minlength=self.n_nodes)

    def leaves(self) -> np.ndarray:
        """Indices of the degree-1 nodes (the ends of branches: extrema of ``f``)."""
        return np.flatnonzero(self.degrees() == 1)

    def branch_points(self) -> np.ndarray:
        """Indices of the nodes of degree ≥ 3 (where the level sets split or merge)."""
        return np.flatnonzero(self.degrees() >= 3)

    @property
    def n_components(self) -> int:
        return int(connected_components(self._adjacency(), directed=False)[0])

    @property
    def n_loops(self) -> int:
        """Cycle rank ``e − m + components``: the loops of the graph (a torus's standing height gives 1)."""
        return int(len(self.edges) - self.n_nodes + self.n_components)

    def pruned(self, min_fraction: float = 0.02) -> ReebGraph:
        """The graph with its small side branches cut off (a standard Reeb graph simplification).

        A branch is a chain from a leaf up to (not including) the first node of degree ≥ 3. The
        branch with the fewest vertices is merged into that node while it holds fewer than
        ``min_fraction`` of all vertices, then the next, until none is that small (fingers go, the
        limbs stay). Merged vertices move to the node they hang from (``node_of_vertex``), whose
        value and position become the size-weighted means.
        """
        if not 0 <= min_fraction < 1:
            raise ValueError(f"min_fraction must be in [0, 1), got {min_fraction}")
        alive = np.ones(self.n_nodes, dtype=bool)
        owner = np.arange(self.n_nodes)  # the node each original node's vertices now belong to
        sizes = self.sizes.astype(np.float64).copy()
        values, positions = self.values * sizes, self.positions * sizes[:, None]  # sums, divided at the end
        edges = [tuple(e) for e in self.edges]
        limit = min_fraction * self.sizes.sum()
        while True:
            nbrs: dict[int, list[int]] = {int(i): [] for i in np.flatnonzero(alive)}
            for a, b in edges:
                nbrs[a].append(b)
                nbrs[b].append(a)
            best = None
            for leaf in (i for i, nb in nbrs.items() if len(nb) == 1):
                chain, prev, cur = [leaf], leaf, nbrs[leaf][0]
                while len(nbrs[cur]) == 2:
                    chain.append(cur)
                    prev, cur = cur, next(x for x in nbrs[cur] if x != prev)
                if len(nbrs[cur]) < 3:  # the whole graph is one path: nothing to cut
                    continue
                total = sizes[chain].sum()
                if total < limit and (best is None or total < best[0]):
                    best = (total, chain, cur)
            if best is None:
                break
            _, chain, root = best
            for c in chain:
                sizes[root] += sizes[c]
                values[root] += values[c]
                positions[root] += positions[c]
                owner[owner == c] = root
                alive[c] = False
            edges = [(a, b) for a, b in edges if alive[a] and alive[b]]
        keep = np.flatnonzero(alive)
        new_id = np.full(self.n_nodes, -1)
        new_id[keep] = np.arange(len(keep))
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        return ReebGraph(values[keep] / sizes[keep], positions[keep] / sizes[keep, None], np.sort(new_id[e], axis=1),
                         new_id[owner[self.node_of_vertex]], self.levels[keep], sizes[keep].astype(np.int64),
                         self.bin_edges)

    def _adjacency(self) -> sp.csr_matrix:
        m = self.n_nodes
        e = self.edges
        return sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m)).tocsr()


def reeb_graph(shape: Any, f: Any, n_levels: int = 20) -> ReebGraph:
    """Discrete Reeb graph of ``f``: components of its level slabs, linked where the mesh links them.

    The range of ``f`` is cut into ``n_levels`` equal, disjoint intervals; the vertices in each
    interval split into the connected components of the mesh edges that stay inside it, one node
    each; two nodes are linked when a mesh edge joins their vertices. This is a Mapper-like
    approximation of the Reeb graph (Mapper with disjoint intervals): choose ``n_levels`` so that an
    interval is several mesh edges wide in ``f``, otherwise a level set falls apart into pieces.
    A triangle whose vertices lie in three intervals bounds a disk, not a loop: it is collapsed
    away with one of its links (the longest), so that a spike of one vertex reads as a branch.

    Examples: the height ``verts[:, 2]``; the geodesic distance from a vertex
    (``torchfmap.eval.GeodesicDistances(shape).from_source(v)``); an HKS column.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.PreparedShape` or ``(verts, faces)``.
        f: ``[n]`` a value per vertex.
        n_levels: the number of intervals (≥ 1).

    Returns:
        a :class:`ReebGraph`.
    """
    if int(n_levels) < 1:
        raise ValueError(f"n_levels must be >= 1, got {n_levels}")
    verts, faces = _mesh(shape)
    n = len(verts)
    f = _values(f, n)
    lo, hi = float(f.min()), float(f.max())
    bounds = np.linspace(lo, hi if hi > lo else lo + 1.0, int(n_levels) + 1)
    level = np.clip(np.searchsorted(bounds, f, side="right") - 1, 0, int(n_levels) - 1)
    edges = _edges(faces)
    inside = level[edges[:, 0]] == level[edges[:, 1]]
    e_in = edges[inside]
    adj = sp.coo_matrix((np.ones(len(e_in)), (e_in[:, 0], e_in[:, 1])), shape=(n, n))
    # Edges crossing intervals are left out, so every component lies within one interval.
    n_nodes, node = connected_components(adj, directed=False)
    sizes = np.bincount(node, minlength=n_nodes)
    values = np.bincount(node, weights=f, minlength=n_nodes) / sizes
    positions = np.stack([np.bincount(node, weights=verts[:, i], minlength=n_nodes) for i in range(3)], 1) / sizes[:, None]
    node_level = np.zeros(n_nodes, dtype=np.int64)
    node_level[node] = level
    links = np.sort(node[edges[~inside]], axis=1)
    links = np.unique(links, axis=0) if len(links) else np.zeros((0, 2), dtype=np.int64)
    cells = np.sort(node[faces], axis=1)
    cells = cells[(cells[:, 0] != cells[:, 1]) & (cells[:, 1] != cells[:, 2])]
    links = _collapse(links, np.unique(cells, axis=0), node_level)
    return ReebGraph(values, positions, links, node.astype(np.int64), node_level, sizes, bounds)


def _collapse(links: np.ndarray, cells: np.ndarray, level: np.ndarray) -> np.ndarray:
    """``[e', 2]`` the links left after collapsing the triangles that span three nodes.

    A mesh triangle with its vertices in three intervals joins three nodes; its three links bound
    a disk, not a loop of the Reeb graph (a one-vertex spike would otherwise read as a loop). Such
    a triangle and a link that only it contains are removed together (an elementary collapse,
    which keeps the homotopy type), the link spanning the most intervals first, until no triangle
    has a free link.
    """
    import heapq

    if len(cells) == 0:
        return links.astype(np.int64)
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(links)}
    alive = np.ones(len(links), dtype=bool)
    tris_of: list[set[int]] = [set() for _ in links]
    sides = []
    for t, (a, b, c) in enumerate(cells.tolist()):
        ids = (index[(a, b)], index[(b, c)], index[(a, c)])
        sides.append(ids)
        for i in ids:
            tris_of[i].add(t)
    span = np.abs(level[links[:, 0]] - level[links[:, 1]])
    heap = [(-int(span[i]), i) for i in range(len(links)) if len(tris_of[i]) == 1]
    heapq.heapify(heap)
    while heap:
        _, i = heapq.heappop(heap)
        if not alive[i] or len(tris_of[i]) != 1:
            continue
        (t,) = tris_of[i]
        alive[i] = False
        for j in sides[t]:
            tris_of[j].discard(t)
            if alive[j] and len(tris_of[j]) == 1:
                heapq.heappush(heap, (-int(span[j]), j))
    return links[alive].astype(np.int64)


# --------------------------------------------------------------------------------------- signatures
def _hks(basis: SpectralBasis, times: torch.Tensor | None, n_times: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(hks [n, T], times [T])`` scaled HKS (see :func:`torchfmap.descriptors.hks`)."""
    import torch

    from .descriptors import hks, hks_times

    if times is None:
        times = hks_times(basis.evals, n_times)
    times = torch.as_tensor(times, dtype=basis.evals.dtype, device=basis.evals.device).reshape(-1)
    if len(times) == 0 or not bool((times > 0).all()):
        raise ValueError("times must be a non-empty list of positive diffusion times")
    return hks(basis.evals, basis.evecs, times=times), times


def _check_basis(shape: Any, basis: SpectralBasis) -> None:
    verts, _ = _mesh(shape)
    if basis.n != len(verts):
        raise ValueError(f"basis has {basis.n} vertices, the shape {len(verts)}")


def persistence_signature(shape: Any, basis: SpectralBasis, times: torch.Tensor | None = None, *,
                          n_times: int = 8, n_top: int = 10) -> torch.Tensor:
    """A per-shape vector: for each HKS time, the ``n_top`` largest persistences of its maxima.

    For each time ``t`` the scaled HKS ``h_t`` (:func:`~torchfmap.hks`) is filtered by superlevel
    sets (lower star of ``−h_t``); its 0-dimensional diagram has one class per local maximum (the
    essential one counted with persistence ``max h_t − min h_t``). The persistences, sorted in
    decreasing order and padded with zeros to ``n_top``, are the entries for ``t``. Large
    persistences at small ``t`` count the protrusions of the shape; at large ``t`` its coarse
    lobes. Invariant to vertex renumbering and rigid motion; 2ε-stable under a change of at most ε
    of the HKS.

    Args:
        shape: the mesh of ``basis`` (a :class:`~torchfmap.PreparedShape`, Shape or ``(verts, faces)``).
        basis: its :class:`~torchfmap.SpectralBasis` (e.g. ``prepared.basis(100)``).
        times: ``[T]`` diffusion times (units area); default ``n_times`` log-spaced
            (:func:`~torchfmap.descriptors.hks_times`). Give the same times to compare shapes.
        n_top: entries per time.

    Returns:
        ``[T * n_top]`` in the dtype and device of ``basis`` (units of the scaled HKS), time-major.
    """
    import torch

    if int(n_top) < 1:
        raise ValueError(f"n_top must be >= 1, got {n_top}")
    _check_basis(shape, basis)
    h, times = _hks(basis, times, n_times)
    h_np = h.detach().cpu().numpy()
    rows = np.zeros((len(times), int(n_top)))
    for j in range(len(times)):
        p = np.sort(vertex_persistence(shape, h_np[:, j], superlevel=True))[::-1][: int(n_top)]
        rows[j, : len(p)] = p
    return torch.as_tensor(rows.reshape(-1), dtype=basis.evals.dtype, device=basis.evals.device)


def vertex_persistence_signature(shape: Any, basis: SpectralBasis, times: torch.Tensor | None = None, *,
                                 n_times: int = 8, smooth: bool = True) -> torch.Tensor:
    """A per-vertex descriptor ``[n, T]``: the persistence of the HKS maxima, spread around them.

    For each time ``t``, :func:`vertex_persistence` of the scaled HKS ``h_t`` under superlevel
    filtration puts the persistence of each local maximum on its vertex (0 elsewhere). With
    ``smooth`` these spikes are spread by the heat kernel at the same time ``t`` and rescaled by
    ``4πt`` so that an isolated spike of height p keeps a peak of about p:
    ``s_t(x) = 4πt Σ_v p_v k_t(x, v)`` (the point masses do not depend on the mesh resolution).

    Args:
        shape, basis, times, n_times: as :func:`persistence_signature`.
        smooth: spread the spikes (``False``: the raw, sparse per-vertex persistences).

    Returns:
        ``[n, T]`` in the dtype and device of ``basis`` (units of the scaled HKS).
    """
    import torch

    _check_basis(shape, basis)
    h, times = _hks(basis, times, n_times)
    h_np = h.detach().cpu().numpy()
    spikes = np.stack([vertex_persistence(shape, h_np[:, j], superlevel=True) for j in range(len(times))], 1)
    out = torch.as_tensor(spikes, dtype=basis.evals.dtype, device=basis.evals.device)
    if smooth:
        phi = basis.evecs
        decay = torch.exp(-basis.evals[:, None] * times[None, :])  # [k, T]
        out = (4 * math.pi * times) * (phi @ (decay * (phi.T @ out)))
    return out
