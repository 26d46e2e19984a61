"""Compressed manifold modes (Neumann, Varanasi, Theobalt, Magnor, Wacker 2014).

Sparse, localised, M-orthonormal functions minimising

    tr(Ψᵀ W Ψ) + μ Σ_j ∫ |ψ_j|   subject to   Ψᵀ M Ψ = I

(the ``L1`` norm weighted by the lumped mass, so that it is an integral and does not depend on
the sampling). The problem is non-convex; it is solved by the ADMM splitting of the paper:
``Ψ = X = E = S`` with ``X`` on the orthonormality constraint (a generalised Procrustes step:
one thin SVD), ``E`` carrying the ``L1`` term (soft thresholding at ``μ/ρ``: the mass cancels)
and ``S`` the Dirichlet energy (one sparse factorisation of ``W + ρM``, reused every iteration).
The iteration starts from the Laplacian eigenbasis, the minimiser at ``μ = 0``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..cache import load_entry, save_entry
from ..eigensolver import _shifted_solver
from ..spectral import SpectralBasis
from ._common import (
    ShapeInput,
    as_prepared,
    check_k,
    fix_signs,
    rayleigh_quotients,
    to_basis,
    weyl_scale,
)

__all__ = ["CMMResult", "cmm_admm", "compressed_manifold_modes"]

#: Default ADMM penalty in units of Weyl's ``k``-th eigenvalue ``4π k / area``: 3 failed to
#: converge on a 642-vertex sphere (k = 30), 5 and 10 converged (10 is kept for margin).
RHO_FACTOR = 10.0
_CMM_VERSION = 1  # bump when the iteration changes (invalidates cached modes)


@dataclass
class CMMResult:
    """What :func:`cmm_admm` returns: ``X`` ``[n, k]`` M-orthonormal modes, ``E`` ``[n, k]`` their
    exactly sparse copy, ``iterations`` run and the final relative primal residual ``‖X − E‖_M / √k``."""

    X: np.ndarray
    E: np.ndarray
    iterations: int
    residual: float


def cmm_admm(W, mass: np.ndarray, X0: np.ndarray, mu: float, rho: float, *, max_iter: int = 2000,
             tol: float = 1e-5) -> CMMResult:
    """ADMM for compressed manifold modes from ``X0`` ``[n, k]`` (M-orthonormal).

    Args:
        W: ``[n, n]`` sparse stiffness; mass: ``[n]`` lumped mass.
        mu: weight of the ``L1`` term (units area^-3/2); rho: ADMM penalty (units 1/area).
        max_iter, tol: stop when the primal and dual residuals, relative to ``√k`` (the M-norm of
            an orthonormal ``[n, k]``), are both below ``tol``.
    """
    k = X0.shape[1]
    solve, _ = _shifted_solver((W + rho * _diag(mass)).tocsc())
    d = np.sqrt(mass)[:, None]
    X, S, E = X0.copy(), X0.copy(), X0.copy()
    Ux, Ue = np.zeros_like(X0), np.zeros_like(X0)
    thresh = mu / rho
    scale = np.sqrt(k)
    res = np.inf
    it = 0
    for it in range(1, max_iter + 1):
        # S: argmin tr(SᵀWS) + ρ/2 ‖X + Ux − S‖²_M + ρ/2 ‖E + Ue − S‖²_M
        S_old = S
        S = solve(0.5 * rho * mass[:, None] * (X + Ux + E + Ue))
        # X: the M-orthonormal matrix nearest S − Ux in the M-norm (generalised Procrustes)
        X = _polar(d * (S - Ux)) / d
        # E: the mass-weighted L1 proximal step (the mass multiplies both terms, so it cancels)
        Z = S - Ue
        E = np.sign(Z) * np.maximum(np.abs(Z) - thresh, 0.0)
        Ux += X - S
        Ue += E - S
        primal = max(_mnorm(X - S, mass), _mnorm(E - S, mass)) / scale
        dual = _mnorm(S - S_old, mass) / scale
        res = _mnorm(X - E, mass) / scale
        if primal < tol and dual < tol:
            break
    return CMMResult(X, E, it, res)


def _polar(Y: np.ndarray) -> np.ndarray:
    """The orthonormal polar factor ``Y (YᵀY)^-½`` of ``Y`` ``[n, k]`` (``n ≫ k``): a ``k × k``
    eigendecomposition instead of a thin SVD of ``Y``, several times cheaper."""
    w, V = np.linalg.eigh(Y.T @ Y)
    w = np.maximum(w, np.finfo(np.float64).eps * max(float(w[-1]), np.finfo(np.float64).tiny))
    return Y @ ((V / np.sqrt(w)) @ V.T)


def _diag(v: np.ndarray):
    import scipy.sparse as sp

    return sp.diags(v)


def _mnorm(A: np.ndarray, mass: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("i,ij,ij->", mass, A, A)))


def compressed_manifold_modes(shape: ShapeInput, k: int, mu: float = 300.0, *, rho: float | None = None,
                              max_iter: int = 1000, tol: float = 1e-4, dtype: torch.dtype | None = None,
                              device: torch.device | str | None = None, **prepare_kwargs: Any) -> SpectralBasis:
    """``k`` compressed manifold modes of the prepared shape (see the module docstring).

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or path.
        k: number of modes.
        mu: sparsity weight, dimensionless: the ``L1`` term is weighted by ``mu / area^{3/2}``
            (``mu`` itself on a prepared, unit-area shape), so that one value localises alike on
            any shape; a mode of support area ``a`` costs about ``c/a`` in energy and ``μ√a`` in
            ``L1``, so larger ``mu`` gives smaller supports; ``mu → 0`` gives back (a rotation of)
            the Laplacian eigenbasis.
        rho: ADMM penalty (units 1/area), default :data:`RHO_FACTOR` ``· 4π k / area`` (Weyl's
            k-th eigenvalue). It must exceed about twice the largest Dirichlet energy of the modes:
            below that the Procrustes step flips the sign of the high modes at the fixed point
            and the iteration does not converge; far above it, it converges slowly.
        max_iter, tol: ADMM stopping rule (:func:`cmm_admm`).

    Returns:
        :class:`~torchfmap.SpectralBasis`: ``evecs`` ``[n, k]`` the ADMM's ``X``, M-orthonormal to
        rounding and within ``tol`` of its exactly sparse copy ``E`` (so most entries are ~0);
        ``evals`` ``[k]`` the Dirichlet energies ``ψᵀ W ψ`` (units 1/area), ascending (columns
        sorted by them): the Laplacian's Rayleigh quotients, which the commutativity mask compares.
        Kept in the prepared shape's disk cache (unless it was prepared with ``cache=False``),
        keyed by every option.
    """
    p = as_prepared(shape, prepare_kwargs)
    k = check_k(p, k)
    if not (np.isfinite(mu) and mu >= 0):
        raise ValueError(f"mu must be a non-negative number, got {mu}")
    W, mass = p.operators()
    area = float(mass.sum())
    rho = RHO_FACTOR * weyl_scale(k, area) if rho is None else float(rho)
    if not (np.isfinite(rho) and rho > 0):
        raise ValueError(f"rho must be a positive number, got {rho}")
    entry = f"{p.key}-cmm-v{_CMM_VERSION}-k{k}-mu{mu!r}-rho{rho!r}-it{int(max_iter)}-tol{tol!r}"
    stored = load_entry(entry, p.cache_dir) if p.cache else None
    if stored is None:
        _, Phi, _ = p.basis_arrays(k)
        X = fix_signs(cmm_admm(W, mass, Phi, mu * area ** -1.5, rho, max_iter=max_iter, tol=tol).X)
        if p.cache:  # tens of seconds at k = 100 on 5k vertices: worth keeping beside the eigenbasis
            save_entry(entry, {"modes": X}, p.cache_dir)
    else:
        X = stored["modes"]
    ev = rayleigh_quotients(W, X)
    order = np.argsort(ev, kind="stable")
    return to_basis(ev[order], X[:, order], mass, dtype, device)
