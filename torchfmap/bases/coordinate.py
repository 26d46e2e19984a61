"""Coordinate manifold harmonics (Marin, Melzi, Rodolà, Castellani 2020).

The Laplacian eigenbasis ``Φ`` ``[n, k − 3]`` extended by the three vertex coordinates, each
with its part in ``span(Φ)`` removed in the mass inner product: the basis spans ``x, y, z``
exactly, so a shape's embedding is reconstructed with no truncation error, while the first
``k − 3`` columns stay the usual smooth eigenfunctions.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..spectral import SpectralBasis
from ._common import (
    ShapeInput,
    as_prepared,
    check_k,
    fix_signs,
    mass_orthonormalize,
    to_basis,
)

__all__ = ["coordinate_manifold_harmonics"]


def coordinate_manifold_harmonics(shape: ShapeInput, k: int, *, dtype: torch.dtype | None = None,
                                  device: torch.device | str | None = None, **prepare_kwargs: Any) -> SpectralBasis:
    """``k`` functions: the first ``k − r`` Laplacian eigenfunctions, then ``r`` coordinate functions.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or path;
            the coordinates are those of the prepared shape (unit area, centred), which differ
            from the file's by a scale and a translation (the constant is in ``Φ``), so both are
            spanned.
        k: total number of functions, ``k ≥ 4``.

    Returns:
        :class:`~torchfmap.SpectralBasis` with ``evecs`` ``[n, k]`` M-orthonormal: columns
        ``0 … k − r − 1`` the Laplacian eigenfunctions (``evals`` their eigenvalues, units 1/area),
        columns ``k − r … k − 1`` the coordinates orthogonalised against them and rotated among
        themselves to diagonalise the Dirichlet energy, ascending (``evals`` their Rayleigh
        quotients ``ψᵀ W ψ``, units 1/area, usually above the Laplacian part's). ``r = 3``, or
        fewer for a flat shape whose coordinates are already spanned. ``truncate(j)`` with
        ``j ≤ k − r`` gives the plain Laplacian basis (ZoomOut meets the coordinates in its last
        step).
    """
    p = as_prepared(shape, prepare_kwargs)
    k = check_k(p, k)
    if k < 4:
        raise ValueError(f"coordinate manifold harmonics need k >= 4 (3 coordinates and the constant), got {k}")
    W, mass = p.operators()
    X = np.asarray(p.verts, dtype=np.float64)
    r = 3
    while True:
        evals, Phi, _ = p.basis_arrays(k - r)
        R = X.copy()
        for _ in range(2):  # twice is enough for Gram–Schmidt against Φ
            R -= Phi @ (Phi.T @ (mass[:, None] * R))
        Q = mass_orthonormalize(R, mass, rtol=1e-8)
        if Q.shape[1] == r:
            break
        r = Q.shape[1]  # a flat shape: fewer independent coordinate residues, more eigenfunctions
        if r == 0:
            return to_basis(*p.basis_arrays(k)[:2], mass, dtype, device)
    # Rotating within span(Q) keeps the span (and so the exact reconstruction); diagonalising
    # the Dirichlet energy there makes the evals true Rayleigh quotients of uncoupled columns.
    rq, V = np.linalg.eigh(Q.T @ (W @ Q))
    Q = fix_signs(Q @ V)
    return to_basis(np.r_[evals, rq], np.hstack([Phi, Q]), mass, dtype, device)
