"""Generalized sparse symmetric eigensolver for ``W φ = λ M φ`` (smallest eigenvalues).

Shift-invert Lanczos (ARPACK) on the symmetrically scaled standard problem
``M^-½ W M^-½ ψ = λ ψ`` with one sparse LU factorisation of ``W + σM``. Compared with
``eigsh(W, k, M, sigma=...)`` this drops ARPACK's B-inner products and its generalized-mode
bookkeeping, and, given vertex positions, also tries a geometric nested-dissection order
(:mod:`torchfmap.ordering`) without pivoting (``W + σM`` is SPD) and keeps whichever ordering
fills the factors less (``benchmarks/basis.py`` has the timings). A smaller Lanczos basis
(``ncv ≈ 1.6k``) was faster still but lost copies of repeated eigenvalues on symmetric meshes, and
a block Krylov variant with BLAS-3 orthogonalisation needed about twice as many solves.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .ordering import nested_dissection

__all__ = ["eigsh_smallest", "relative_residuals"]


def relative_residuals(W: sp.spmatrix, M: np.ndarray | sp.spmatrix, evals: np.ndarray, evecs: np.ndarray) -> np.ndarray:
    """``‖Wφ − λMφ‖ / ‖Wφ‖`` for each column φ of ``evecs`` ``[n, k]``.

    For zero modes (``λ ≤ 1e-8 λ_max``) the ratio is meaningless (``Wφ ≈ 0``); there the
    denominator is ``λ_max ‖Mφ‖`` instead.
    """
    Mx = M[:, None] * evecs if isinstance(M, np.ndarray) else M @ evecs
    Wx = W @ evecs
    r = np.linalg.norm(Wx - Mx * evals[None, :], axis=0)
    lam_max = max(float(np.abs(evals).max()), np.finfo(np.float64).tiny)
    zero = np.abs(evals) <= 1e-8 * lam_max
    denom = np.where(zero, lam_max * np.linalg.norm(Mx, axis=0), np.linalg.norm(Wx, axis=0))
    return r / np.maximum(denom, np.finfo(np.float64).tiny)


def eigsh_smallest(
    W: sp.spmatrix,
    M: np.ndarray | sp.spmatrix,
    k: int,
    *,
    tol: float = 1e-12,
    sigma: float | None = None,
    coords: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of ``W φ = λ M φ`` with ``W`` symmetric PSD and ``M`` SPD.

    Args:
        W: ``[n, n]`` sparse stiffness.
        M: ``[n]`` lumped mass or ``[n, n]`` sparse (FEM) mass.
        k: number of pairs, ``1 ≤ k < n``.
        tol: ARPACK's relative accuracy of the Ritz values of the shift-inverted operator.
        sigma: shift, default ``1e-2 / trace(M)`` (below the first non-zero eigenvalue of any
            connected surface, whatever its units; eigenvalues scale as 1/area).
        coords: ``[n, 3]`` vertex positions: also try a nested-dissection ordering and keep the
            sparser factorisation (the result is the same to rounding). ``None``: SuperLU's
            COLAMD ordering only.

    Returns:
        ``evals`` ``[k]`` ascending (units: 1/area) and ``evecs`` ``[n, k]``, M-orthonormal,
        signs fixed so that each vector's largest-magnitude entry is positive.
    """
    n = W.shape[0]
    if not 1 <= k < n:
        raise ValueError(f"k must be in [1, {n - 1}] for a shape with {n} vertices, got k={k}")
    diag_mass = isinstance(M, np.ndarray)
    Msp = sp.diags(M) if diag_mass else sp.csr_matrix(M)
    if n <= max(3 * k, 500):
        # Small problems: a dense generalized solve is exact and faster.
        evals, evecs = sla.eigh(W.toarray(), Msp.toarray(), subset_by_index=[0, k - 1])
        return evals, _fix_signs(evecs)
    if sigma is None:
        sigma = 1e-2 / float(Msp.diagonal().sum())
    solve = _shifted_solver(W + sigma * Msp, coords, spd=sigma > 0)
    if diag_mass:
        d = np.sqrt(M)
        op = spla.LinearOperator((n, n), matvec=lambda x: d * solve(d * x), dtype=np.float64)
        # A seeded random start makes runs repeatable. It must not be an eigenvector (the constant
        # mode would be): Lanczos from an invariant subspace silently loses repeated eigenvalues.
        v0 = np.random.default_rng(0).standard_normal(n)
        mu, psi = spla.eigsh(op, k, which="LM", ncv=min(n, 2 * k + 20), tol=tol, v0=v0)
        evecs = psi / d[:, None]
    else:
        mu, evecs = spla.eigsh(
            W.tocsc(), k, Msp.tocsc(), sigma=-sigma, tol=tol, v0=np.random.default_rng(0).standard_normal(n),
            OPinv=spla.LinearOperator((n, n), matvec=solve, dtype=np.float64),
        )
        mu = 1.0 / (mu + sigma)
    evals = 1.0 / mu - sigma
    order = np.argsort(evals)
    return evals[order], _fix_signs(evecs[:, order])


def _shifted_solver(A: sp.spmatrix, coords: np.ndarray | None, spd: bool):
    """``x ↦ A⁻¹ x`` for vectors ``[n]``, by one sparse LU factorisation of ``A``.

    With ``coords``, both SuperLU's COLAMD ordering and a geometric nested dissection are
    factorised and the sparser factors are kept: the solves, repeated a few hundred times, cost in
    proportion to the fill, and neither ordering wins everywhere. Nested dissection halves the fill
    on the generated surfaces (5.8M against 10.2M non-zeros at 50k vertices); COLAMD does better on
    FAUST's human scans (1.27M against 1.64M at 20k), whose limbs make median-plane cuts long.
    """
    colamd = spla.splu(sp.csc_matrix(A))
    if coords is None:
        return colamd.solve
    perm = nested_dissection(A, coords)
    Ap = sp.csr_matrix(A)[perm][:, perm].tocsc()
    lu = None
    if spd:  # an SPD matrix needs no pivoting, and without it SuperLU keeps the symmetric ordering
        try:
            lu = spla.splu(Ap, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        except RuntimeError:  # an exactly zero pivot: not SPD after all
            lu = None
        if lu is not None and not np.all(lu.U.diagonal() > 0):  # not SPD (e.g. a negative potential)
            lu = None
    if lu is None:
        lu = spla.splu(Ap, permc_spec="NATURAL")
    if lu.L.nnz + lu.U.nnz >= colamd.L.nnz + colamd.U.nnz:
        return colamd.solve
    del colamd

    def solve(b: np.ndarray) -> np.ndarray:
        x = np.empty_like(b)
        x[perm] = lu.solve(b[perm])
        return x

    return solve


def _fix_signs(evecs: np.ndarray) -> np.ndarray:
    idx = np.argmax(np.abs(evecs), axis=0)
    signs = np.sign(evecs[idx, np.arange(evecs.shape[1])])
    signs[signs == 0] = 1.0
    return evecs * signs[None, :]
