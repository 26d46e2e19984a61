"""Vertex subsampling."""
from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_sampling"]


def farthest_point_sampling(verts: np.ndarray, n_samples: int, start: int = 0) -> np.ndarray:
    """Indices ``[n_samples]`` of a Euclidean farthest-point sample of ``verts`` ``[n, 3]`` (deterministic from ``start``)."""
    n = verts.shape[0]
    if n_samples >= n:
        return np.arange(n)
    idx = np.empty(n_samples, dtype=np.int64)
    idx[0] = start
    dist = np.linalg.norm(verts - verts[start], axis=1)
    for i in range(1, n_samples):
        idx[i] = int(np.argmax(dist))
        np.minimum(dist, np.linalg.norm(verts - verts[idx[i]], axis=1), out=dist)
    return idx
