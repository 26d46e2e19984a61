"""Surfaces of revolution about z on a vertex grid, for closed-form checks: every rotation about z
by a multiple of ``2π / n_around`` maps the mesh onto itself, so the rotation field commutes with
its Laplacian up to discretisation."""
from __future__ import annotations

import numpy as np

from ..shape import Shape

__all__ = ["grid_faces", "torus", "spheroid"]


def grid_faces(rows: int, cols: int, wrap_rows: bool) -> np.ndarray:
    """Two triangles per cell of a ``rows × cols`` vertex grid (vertex ``i * cols + j``), periodic
    in the columns and, with ``wrap_rows``, in the rows: ``[2 · rows' · cols, 3]`` int64."""
    i, j = np.meshgrid(np.arange(rows if wrap_rows else rows - 1), np.arange(cols), indexing="ij")
    a = i * cols + j
    b = i * cols + (j + 1) % cols
    c = ((i + 1) % rows) * cols + j
    d = ((i + 1) % rows) * cols + (j + 1) % cols
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def torus(n_major: int = 96, n_minor: int = 40, R: float = 1.0, r: float = 0.35) -> Shape:
    """A torus about z of radii ``R`` and ``r`` (``n_major · n_minor`` vertices), invariant under
    rotations by ``2π / n_major``."""
    phi, theta = np.meshgrid(2 * np.pi * np.arange(n_minor) / n_minor, 2 * np.pi * np.arange(n_major) / n_major,
                             indexing="ij")
    rho = R + r * np.cos(phi)
    verts = np.stack([rho * np.cos(theta), rho * np.sin(theta), r * np.sin(phi)], -1).reshape(-1, 3)
    return Shape(verts, grid_faces(n_minor, n_major, wrap_rows=True), name="torus")


def spheroid(n_rings: int = 40, n_around: int = 64, c: float = 1.6) -> Shape:
    """A prolate spheroid ``x² + y² + (z / c)² = 1`` (genus 0): ``n_rings`` latitude rings of
    ``n_around`` vertices plus two poles."""
    polar = np.pi * np.arange(1, n_rings + 1) / (n_rings + 1)
    pol, az = np.meshgrid(polar, 2 * np.pi * np.arange(n_around) / n_around, indexing="ij")
    ring = np.stack([np.sin(pol) * np.cos(az), np.sin(pol) * np.sin(az), c * np.cos(pol)], -1).reshape(-1, 3)
    n = ring.shape[0]
    verts = np.concatenate([ring, [[0, 0, c], [0, 0, -c]]])
    j = np.arange(n_around)
    top = np.stack([np.full(n_around, n), j, (j + 1) % n_around], -1)
    last = (n_rings - 1) * n_around
    bottom = np.stack([np.full(n_around, n + 1), last + (j + 1) % n_around, last + j], -1)
    return Shape(verts, np.concatenate([grid_faces(n_rings, n_around, wrap_rows=False), top, bottom]), name="spheroid")
