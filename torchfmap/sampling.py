"""Vertex subsampling."""
from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_sampling", "geodesic_farthest_points"]


def farthest_point_sampling(verts: np.ndarray, n_samples: int, start: int = 0) -> np.ndarray:
    """Indices ``[n_samples]`` of a Euclidean farthest-point sample of ``verts`` ``[n, 3]`` (deterministic from ``start``)."""
    n = verts.shape[0]
    if n_samples >= n:
        return np.arange(n)
    # Squared distances on separate contiguous coordinate arrays with preallocated buffers: the loop
    # is bound by per-call overhead, and this is 9× faster than np.linalg.norm on an [n, 3] array.
    x, y, z = (np.ascontiguousarray(verts[:, i], dtype=np.float64) for i in range(3))
    idx = np.empty(n_samples, dtype=np.int64)
    idx[0] = j = start
    dist = np.full(n, np.inf)
    d, t = np.empty(n), np.empty(n)
    for i in range(1, n_samples):
        np.subtract(x, x[j], out=d)
        np.multiply(d, d, out=d)
        for c in (y, z):
            np.subtract(c, c[j], out=t)
            np.multiply(t, t, out=t)
            d += t
        np.minimum(dist, d, out=dist)
        j = int(dist.argmax())
        idx[i] = j
    return idx


def geodesic_farthest_points(verts: np.ndarray, faces: np.ndarray, n_samples: int,
                             candidates: np.ndarray | None = None) -> np.ndarray:
    """``[n_samples]`` vertex indices spread by geodesic farthest-point sampling (heat method,
    ``potpourri3d``), for choosing landmarks: intrinsic, so a bent pose gets the same points.

    The first point is the candidate farthest from ``candidates[0]`` (an extremity), each next one
    the candidate farthest from those chosen. On FAUST humans the first five are the head, the
    feet and the hands; Euclidean sampling of a pose with the hands low can leave a foot out.

    Args:
        verts: ``[n, 3]``; faces: ``[m, 3]`` (a mesh); n_samples: how many.
        candidates: ``[c]`` vertex indices to choose among (default all).
    """
    import potpourri3d as pp3d

    cand = np.arange(verts.shape[0]) if candidates is None else np.asarray(candidates, dtype=np.int64)
    if not 1 <= n_samples <= cand.shape[0]:
        raise ValueError(f"n_samples must lie in [1, {cand.shape[0]}], got {n_samples}")
    solver = pp3d.MeshHeatMethodDistanceSolver(np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    dist = solver.compute_distance(int(cand[0]))
    picked: list[int] = []
    for i in range(n_samples):
        j = int(cand[int(np.argmax(dist[cand]))])
        picked.append(j)
        if i + 1 < n_samples:
            d_j = solver.compute_distance(j)
            dist = d_j if i == 0 else np.minimum(dist, d_j)  # the sweep from candidates[0] only finds the first
    return np.asarray(picked, dtype=np.int64)
