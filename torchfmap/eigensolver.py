"""Generalized sparse symmetric eigensolver for ``W φ = λ M φ`` (smallest eigenvalues).

Shift-invert Lanczos on the symmetrically scaled standard problem ``M^-½ W M^-½ ψ = λ ψ`` with one
sparse LU factorisation of ``W + σM``. Compared with ``eigsh(W, k, M, sigma=...)`` this drops the
B-inner products and the generalized-mode bookkeeping, and, given vertex positions, also tries a
geometric nested-dissection order (:mod:`torchfmap.ordering`) without pivoting (``W + σM`` is SPD)
and keeps whichever ordering fills the factors less (``benchmarks/basis.py`` has the timings).

The Lanczos iteration is our own (:func:`_lanczos`), without restarts: each vector is
orthogonalised once against the basis, after the three-term recurrence, and the basis is rotated
only once at the end. ARPACK's implicit restarts, which spend most of its time re-orthogonalising
and rotating a basis of ``2k + 20`` vectors, needed about 280 solves for ``k = 100`` where this
needs about 250, and twice the time per step. Single-vector Lanczos can miss copies of exactly
repeated eigenvalues (symmetric meshes: an icosphere, a surface of revolution), so a result that
shows repeated eigenvalues is redone with ARPACK on the same factorisation. Block Krylov variants
(block 2–8) needed 10–50 % more solves and OpenBLAS's two-thread tall-skinny products were slower
than its matrix–vector ones.

The orthogonalisation is memory-bound and grows with the square of the basis size, so with two free
CPUs the spectrum is cut in two slices solved at the same time, one BLAS thread each: the lower
one here, the upper one (eigenvalues nearest a shift placed by Weyl's law) in a forked process.
Each has a bit more than half the pairs. The slices overlap, and they are stitched at a gap of the
overlap where both are complete.
"""
from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .ordering import nested_dissection

__all__ = ["eigsh_smallest", "relative_residuals", "can_fork", "forked", "single_threaded_blas"]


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
    workers: int | None = None,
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
        workers: ``2`` solves two slices of the spectrum at the same time, one in a forked child
            process (lumped mass only); ``1`` never does. ``None`` (default): 2 where that is
            safe and pays (Linux, two or more CPUs available, no other Python thread running, not
            a daemonic pool worker, ``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` not set to 1,
            ``k ≥ 40`` and ``n ≥ 2000``). The result is the same to rounding either way; if the slices do
            not cover the ``k`` smallest eigenvalues (the split is placed by Weyl's law, which
            assumes a surface without boundary) the single-slice solve runs instead.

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
    if not diag_mass:
        solve = _shifted_solver(W + sigma * Msp, coords, spd=sigma > 0)
        mu, evecs = spla.eigsh(
            W.tocsc(), k, Msp.tocsc(), sigma=-sigma, tol=tol, v0=np.random.default_rng(0).standard_normal(n),
            OPinv=spla.LinearOperator((n, n), matvec=solve, dtype=np.float64),
        )
        order = np.argsort(mu)  # eigsh in shift-invert mode returns the eigenvalues themselves
        return mu[order], _fix_signs(evecs[:, order])
    if _slicing_pays(workers, n, k):
        sliced = _two_slices(W, M, k, tol, sigma, coords)
        if sliced is not None:
            return sliced[0], _fix_signs(sliced[1])
    evals, evecs = _nearest(W, M, k, -sigma, tol, coords)
    return evals, _fix_signs(evecs)


def _nearest(W: sp.spmatrix, M: np.ndarray, k: int, tau: float, tol: float, coords: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` eigenpairs of ``W φ = λ M φ`` (lumped ``M`` ``[n]``) with ``λ`` nearest ``tau``, ascending.

    Lanczos on ``M^-½ (W − τM)⁻¹ M^-½``, whose largest-magnitude eigenvalues are ``1 / (λ − τ)``:
    :func:`_lanczos` first, ARPACK on the same factorisation where that does not converge or the
    mesh looks symmetric (see :func:`_has_repeated`).
    """
    n = W.shape[0]
    solve = _shifted_solver(W - tau * sp.diags(M), coords, spd=tau < 0)
    d = np.sqrt(M)

    def op(x: np.ndarray) -> np.ndarray:
        return d * solve(d * x)

    # A seeded random start makes runs repeatable. It must not be an eigenvector (the constant
    # mode would be): Lanczos from an invariant subspace silently loses repeated eigenvalues.
    v0 = np.random.default_rng(0).standard_normal(n)
    found = _lanczos(op, n, k, tol, v0)
    if found is None or _has_repeated(tau + 1.0 / found[0]):
        nu, psi = spla.eigsh(
            spla.LinearOperator((n, n), matvec=op, dtype=np.float64), k, which="LM", ncv=min(n, 2 * k + 20), tol=tol, v0=v0
        )
    else:
        nu, psi = found
    evals = tau + 1.0 / nu
    order = np.argsort(evals)
    return evals[order], psi[:, order] / d[:, None]


def _lanczos(op: Callable[[np.ndarray], np.ndarray], n: int, k: int, tol: float, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``k`` largest-magnitude eigenpairs ``(θ [k], y [n, k])`` of the symmetric operator ``op``,
    or ``None`` if they have not converged within ``3k + 60`` steps.

    Lanczos without restarts, with full reorthogonalisation: after the three-term recurrence one
    classical Gram–Schmidt pass against the whole basis, and a second one only where the first
    removed much (the "twice is enough" test). ARPACK's implicit restarts spend most of its time
    re-orthogonalising and rotating its basis; here each vector is orthogonalised once, with two
    memory-bound matrix–vector products, and the basis is only rotated once, at the end, by a
    matrix product. A pair has converged when its Ritz estimate ``|β e_mᵀ s|`` is at most
    ``tol |θ|`` (ARPACK's test).

    Single-vector Lanczos finds copies of an exactly repeated eigenvalue only through rounding
    errors, so it can miss some; callers check with :func:`_has_repeated`.
    """
    steps = min(n, 3 * k + 60)
    V = np.empty((steps + 1, n))
    alpha, beta = np.zeros(steps), np.zeros(steps)
    V[0] = v0 / np.linalg.norm(v0)
    check = min(steps, 2 * k)
    every = max(4, k // 16)
    rng = np.random.default_rng(1)
    for j in range(steps):
        w = op(V[j])
        a = V[j] @ w
        w -= a * V[j]
        if j:
            w -= beta[j - 1] * V[j - 1]
        norm0 = np.linalg.norm(w)
        basis = V[: j + 1]
        for _ in range(2):
            h = basis @ w
            w -= h @ basis
            a += h[j]
            norm = np.linalg.norm(w)
            if norm > 0.717 * norm0:
                break
            norm0 = norm
        alpha[j] = a
        if norm <= 1e-12 * max(abs(a), 1e-300):
            # An invariant subspace: go on from a new random direction (β = 0 splits T).
            w = rng.standard_normal(n)
            for _ in range(2):
                w -= (basis @ w) @ basis
            beta[j], V[j + 1] = 0.0, w / np.linalg.norm(w)
        else:
            beta[j], V[j + 1] = norm, w / norm
        m = j + 1
        if m == check or m == steps:
            theta, S = sla.eigh_tridiagonal(alpha[:m], beta[: m - 1])
            top = np.argsort(-np.abs(theta))[:k]
            if np.all(np.abs(beta[j] * S[-1, top]) <= tol * np.abs(theta[top])):
                return theta[top], (S[:, top].T @ V[:m]).T
            check = min(steps, m + every)
    return None


def _has_repeated(evals: np.ndarray) -> bool:
    """Whether two of ``evals`` agree to 1e-9 of the largest: a symmetric mesh, whose repeated
    eigenvalues single-vector Lanczos may have found only some copies of."""
    e = np.sort(evals)
    return bool(np.any(np.diff(e) <= 1e-9 * np.abs(e).max()))


def can_fork() -> bool:
    """Whether work may be split with a forked child process here: Linux, two or more CPUs
    available, no other Python thread running (forking is only safe while no other thread can hold
    a lock the child would need), not a daemonic pool worker, and not told to use one thread
    (``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` = 1: a worker of a pool that shares out the cores)."""
    one_thread = os.environ.get("OPENBLAS_NUM_THREADS", os.environ.get("OMP_NUM_THREADS")) == "1"
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return (sys.platform.startswith("linux") and cpus >= 2 and not one_thread and threading.active_count() == 1
            and not mp.current_process().daemon)


def _slicing_pays(workers: int | None, n: int, k: int) -> bool:
    if workers is not None:
        if workers not in (1, 2):
            raise ValueError(f"workers must be None, 1 or 2, got {workers}")
        return workers == 2 and "fork" in mp.get_all_start_methods()
    return k >= 40 and n >= 2000 and can_fork()


@contextlib.contextmanager
def forked(fn: Callable, *args) -> Iterator[Callable[[], object]]:
    """Run ``fn(*args)`` in a forked child process while the ``with`` block runs.

    Yields ``result()``, which waits for the child and returns what ``fn`` returned, the exception
    it raised, or ``None`` if the child died. Leaving the block before ``result()`` has returned
    (an error, an interrupt) stops the child; the child is always reaped.
    """
    ctx = mp.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child_main, args=(send, fn, args), daemon=True)
    child.start()
    send.close()
    got: list = []

    def result():
        try:
            got.append(receive.recv())
        except EOFError:  # the child died (killed, out of memory)
            got.append(None)
        return got[0]

    try:
        yield result
    finally:
        receive.close()
        if not got:
            child.terminate()
        child.join()


def _child_main(send, fn: Callable, args: tuple) -> None:
    # Ctrl-C reaches the whole process group: the parent decides, and stops this child itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        send.send(fn(*args))
    except Exception as exc:  # reported to the parent, which decides what to do
        send.send(exc)
    finally:
        send.close()


def _slice_plan(k: int, area: float) -> tuple[int, float, int]:
    """``(k_low, tau, c)``: the lower slice takes the ``k_low`` smallest pairs, the upper one the ``c``
    nearest ``tau``. Weyl's law ``λ_i ≈ 4π i / area`` places them so that, past their guard pairs,
    they overlap by about 0.12 k and the upper one reaches 1.1 k (slack for the law's error, about
    10 % on FAUST)."""
    k_low = int(np.ceil(0.55 * k))
    lo, hi = k_low - 0.12 * k, 1.1 * k
    c = int(np.ceil(hi - lo))
    c += 2 * _guard(c)
    return k_low + _guard(k_low), 4.0 * np.pi * 0.5 * (lo + hi) / area, c


def _two_slices(W: sp.spmatrix, M: np.ndarray, k: int, tol: float, sigma: float, coords: np.ndarray | None):
    """``(evals, evecs)`` from two slices solved at once, or ``None`` if they do not cover ``k``."""
    k_low, tau, c = _slice_plan(k, float(M.sum()))
    if c >= W.shape[0] - 1:
        return None
    # Each process gets one BLAS thread: two processes on two cores, no oversubscription.
    with single_threaded_blas(), forked(_nearest, W, M, c, tau, tol, coords) as upper:
        low = _nearest(W, M, k_low, -sigma, tol, coords)
        high = upper()
    if not isinstance(high, tuple):  # the upper slice failed: one slice instead
        return None
    return _stitch(low, high, tau, k)


def _guard(count: int) -> int:
    """How many of a slice's outermost pairs are not trusted. ARPACK can return a wrong member of a
    cluster of (nearly) repeated eigenvalues that the wanted count cuts through (seen on an
    icosphere: a copy of a 5-fold eigenvalue replaced by the next one), only ever among the last few."""
    return max(2, int(np.ceil(0.05 * count)))


def _stitch(low: tuple[np.ndarray, np.ndarray], high: tuple[np.ndarray, np.ndarray], tau: float, k: int):
    """Join the smallest pairs ``low`` and the pairs ``high`` nearest ``tau``, or ``None`` if they
    leave a gap, have no clear cut, or give fewer than ``k``.

    Without their outermost :func:`_guard` pairs, ``low`` holds every eigenvalue below its largest
    kept one and ``high`` every one closer to ``tau`` than its farthest kept one. The cut goes in
    the widest gap between ``high``'s eigenvalues inside that overlap, so that no cluster of
    (nearly) repeated eigenvalues is split between the slices.
    """
    la, xa = low
    lb, xb = high
    top = la[len(la) - _guard(len(la)) - 1]  # low is complete below this
    dist = np.sort(np.abs(lb - tau))
    radius = dist[len(lb) - _guard(len(lb)) - 1]  # high is complete closer to tau than this
    bottom = tau - radius
    if top <= bottom:
        return None
    points = np.concatenate([[bottom], lb[(lb > bottom) & (lb < top)], [top]])
    gaps = np.diff(points)
    g = int(np.argmax(gaps))
    if gaps[g] <= 1e-6 * top:  # the whole overlap is one cluster
        return None
    cut = 0.5 * (points[g] + points[g + 1])
    keep_a, keep_b = la < cut, (lb >= cut) & (np.abs(lb - tau) < radius)
    if keep_a.sum() + keep_b.sum() < k:
        return None
    evals = np.concatenate([la[keep_a], lb[keep_b]])[:k]
    evecs = np.concatenate([xa[:, keep_a], xb[:, keep_b]], axis=1)[:, :k]
    return evals, evecs


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit every loaded OpenBLAS (NumPy's and SciPy's copies) to one thread, then restore it.

    What threadpoolctl does, for the two libraries NumPy and SciPy wheels ship; anything else is
    left as it is.
    """
    restore = []
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line})
    except OSError:
        paths = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("", "64_"):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None) or getattr(lib, f"openblas_get_num_threads{suffix}", None)
            set_ = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None) or getattr(lib, f"openblas_set_num_threads{suffix}", None)
            if get is not None and set_ is not None:
                restore.append((set_, get()))
                set_(1)
                break
    try:
        yield
    finally:
        for set_, n in restore:
            set_(n)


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
