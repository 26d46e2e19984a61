"""Localized manifold harmonics (Melzi, Rodolà, Castellani, Bronstein 2018).

The ``k`` functions ``Ψ`` minimising

    tr(Ψᵀ W Ψ) + μ_R tr(Ψᵀ M diag(1 − u) Ψ) + μ_⊥ ‖Φᵀ M Ψ‖²   subject to   Ψᵀ M Ψ = I,

with ``u`` the region's indicator and ``Φ`` ``[n, k_g]`` a given M-orthonormal global basis (the
Laplacian's first ``k_g`` eigenfunctions by default): smooth, concentrated on the region, and
orthogonal to what ``Φ`` already spans, so that ``[Φ, Ψ]`` adds detail on the region to a global
basis. The minimisers are the lowest eigenvectors of ``(W + μ_R M diag(1 − u) + μ_⊥ MΦΦᵀM) ψ = λ M ψ``;
the rank-``k_g`` term is dense, so the shift-invert solve uses one sparse factorisation and the
Woodbury identity instead of forming it.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ..eigensolver import _shifted_solver
from ..spectral import SpectralBasis
from ._common import (
    ShapeInput,
    as_prepared,
    check_k,
    fix_signs,
    rayleigh_quotients,
    region_indicator,
    to_basis,
    weyl_scale,
)

__all__ = ["localized_manifold_harmonics"]

#: Default penalties in units of ``4π k / area(region)`` (Weyl's k-th eigenvalue of the region).
MU_REGION_FACTOR = 10.0
MU_ORTH_FACTOR = 10.0


def _penalised_lowest(W: sp.spmatrix, mass: np.ndarray, penalty: np.ndarray, U: np.ndarray, mu_orth: float,
                      k: int, tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """``k`` lowest eigenpairs of ``(W + M diag(penalty) + μ_⊥ U Uᵀ) ψ = λ M ψ`` (``U`` ``[n, r]``)."""
    n = W.shape[0]
    sigma = 1e-2 / float(mass.sum())
    A = (W + sp.diags(mass * (penalty + sigma))).tocsc()
    solve, _ = _shifted_solver(A)
    if U.shape[1]:
        AiU = solve(U)
        # Woodbury: (A + μ U Uᵀ)⁻¹ = A⁻¹ − A⁻¹U (I/μ + Uᵀ A⁻¹ U)⁻¹ Uᵀ A⁻¹
        cap = np.linalg.inv(np.eye(U.shape[1]) / mu_orth + U.T @ AiU)

        def inv(x: np.ndarray) -> np.ndarray:
            y = solve(x)
            return y - AiU @ (cap @ (U.T @ y))
    else:
        inv = solve
    d = np.sqrt(mass)
    op = spla.LinearOperator((n, n), matvec=lambda x: d * inv(d * x), dtype=np.float64)
    nu, psi = spla.eigsh(op, k, which="LA", ncv=min(n, 2 * k + 20), tol=tol,
                         v0=np.random.default_rng(0).standard_normal(n))
    evals = 1.0 / nu - sigma
    order = np.argsort(evals)
    return evals[order], psi[:, order] / d[:, None]


def localized_manifold_harmonics(shape: ShapeInput, k: int, region: Any, *, global_basis: SpectralBasis | int = 20,
                                 mu_region: float | None = None, mu_orth: float | None = None,
                                 include_global: bool = False, dtype: torch.dtype | None = None,
                                 device: torch.device | str | None = None, **prepare_kwargs: Any) -> SpectralBasis:
    """Localized manifold harmonics of ``region`` (Melzi et al. 2018), see the module docstring.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or path.
        k: total number of functions returned (with ``include_global``, global ones included).
        region: boolean mask ``[n]`` or vertex indices (vertices as given).
        global_basis: the basis to be orthogonal to: a :class:`~torchfmap.SpectralBasis` on the
            prepared shape (``[n, k_g]`` M-orthonormal), or ``k_g``: the first ``k_g`` Laplacian
            eigenfunctions (``0``: no orthogonality, a Hamiltonian basis).
        mu_region, mu_orth: penalty weights (units 1/area), default ``10 · 4π k_loc / area(region)``
            with ``k_loc`` the number of localized functions.
        include_global: return ``[Φ, Ψ]`` (``k_g`` global then ``k − k_g`` localized functions)
            instead of ``k`` localized ones.

    Returns:
        :class:`~torchfmap.SpectralBasis`: ``evecs`` ``[n, k]`` M-orthonormal (the localized ones
        orthogonal to ``Φ`` up to ``1/μ_⊥``; they are re-orthogonalised against it exactly),
        ``evals`` ``[k]`` the Dirichlet energies ``ψᵀ W ψ`` (units 1/area; for ``Φ`` its
        eigenvalues): the Laplacian's Rayleigh quotients, which the commutativity mask compares.
    """
    p = as_prepared(shape, prepare_kwargs)
    k = check_k(p, k)
    u = region_indicator(p, region)
    W, mass = p.operators()
    if isinstance(global_basis, SpectralBasis):
        Phi = global_basis.evecs.detach().cpu().double().numpy()
        phi_evals = global_basis.evals.detach().cpu().double().numpy()
        if Phi.shape[0] != p.n_verts:
            raise ValueError(f"global_basis has {Phi.shape[0]} vertices but {p.label} has {p.n_verts}")
    else:
        k_g = int(global_basis)
        if k_g < 0:
            raise ValueError(f"global_basis must be a SpectralBasis or a count >= 0, got {global_basis}")
        if k_g:
            phi_evals, Phi, _ = p.basis_arrays(k_g)
        else:
            phi_evals, Phi = np.zeros(0), np.zeros((p.n_verts, 0))
    k_g = Phi.shape[1]
    k_loc = k - k_g if include_global else k
    if k_loc < 1 or k_g + k_loc >= p.n_verts:
        raise ValueError(f"k={k} leaves no localized function beside {k_g} global ones" if k_loc < 1 else
                         f"{k_g} global and {k_loc} localized functions do not fit {p.n_verts} vertices")
    scale = weyl_scale(k_loc, float(mass @ u))
    mu_r = MU_REGION_FACTOR * scale if mu_region is None else float(mu_region)
    mu_o = MU_ORTH_FACTOR * scale if mu_orth is None else float(mu_orth)
    if not (mu_r >= 0 and mu_o > 0 and np.isfinite(mu_r) and np.isfinite(mu_o)):
        raise ValueError(f"mu_region must be >= 0 and mu_orth > 0, got {mu_r} and {mu_o}")
    _, Psi = _penalised_lowest(W, mass, mu_r * (1.0 - u), mass[:, None] * Phi, mu_o, k_loc)
    if k_g:
        # The penalty leaves a residue of order 1/μ_⊥ in span(Φ); a drop-in basis must be orthonormal.
        for _ in range(2):
            Psi = Psi - Phi @ (Phi.T @ (mass[:, None] * Psi))
        G = Psi.T @ (mass[:, None] * Psi)
        w, V = np.linalg.eigh(G)
        Psi = Psi @ (V / np.sqrt(w)) @ V.T
    Psi = fix_signs(Psi)
    ev = rayleigh_quotients(W, Psi)
    order = np.argsort(ev, kind="stable")
    Psi, ev = Psi[:, order], ev[order]
    if include_global:
        return to_basis(np.r_[phi_evals, ev], np.hstack([Phi, Psi]), mass, dtype, device)
    return to_basis(ev, Psi, mass, dtype, device)
