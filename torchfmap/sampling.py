"""Vertex subsampling."""
from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_sampling"]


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
