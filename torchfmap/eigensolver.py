"""Generalized sparse symmetric eigensolver for ``W φ = λ M φ`` (smallest eigenvalues).

Shift-invert Lanczos on the symmetrically scaled standard problem ``M^-½ W M^-½ ψ = λ ψ``, with
one sparse factorisation ``P (W + σM) Pᵀ = L D Lᵀ`` (SuperLU, symmetric minimum-degree order, no
pivoting: it fills less than COLAMD or a nested dissection, see :func:`_shifted_solver`). Compared
with ``eigsh(W, k, M, sigma=...)`` this drops the B-inner products and the generalized-mode
bookkeeping (``benchmarks/basis.py`` has the timings).

The Lanczos iteration is our own (:func:`_lanczos`), without restarts: each vector is
orthogonalised once against the basis, after the three-term recurrence, and the basis is rotated
only once at the end. ARPACK's implicit restarts, which spend most of its time re-orthogonalising
and rotating a basis of ``2k + 20`` vectors, needed about 280 solves for ``k = 100`` where this
needs about 250, and twice the time per step. Single-vector Lanczos can miss copies of exactly
repeated eigenvalues (symmetric meshes: an icosphere, a surface of revolution), so a result that
shows repeated eigenvalues is redone with ARPACK on the same factorisation. A null space known in
advance (an elastic energy's six rigid motions, exactly repeated zeros) is projected out of the
iteration instead (``kernel``), which halves the elastic basis's solve. Block Lanczos (block
2–8) needed 10–50 % more solves, and OpenBLAS's tall-skinny products did not make up for it.

The orthogonalisation is memory-bound and grows with the square of the basis size, so with two free
CPUs the spectrum is cut in two slices solved at the same time, one BLAS thread each: the lowest
half here, the rest in a forked process, around a shift inside the spectrum. There the
factorisation of ``W − τM`` counts the eigenvalues below ``τ`` (Sylvester's law of inertia), so
every pair of the upper slice has a known index: the slice takes exactly the pairs it must, and
the two slices are joined by index, checked against each other where they overlap.
"""
from __future__ import annotations

import mmap
import multiprocessing as mp
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .parallel import can_fork, forked, single_threaded_blas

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
    workers: int | None = None,
    kernel: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of ``W φ = λ M φ`` with ``W`` symmetric PSD and ``M`` SPD.

    Args:
        W: ``[n, n]`` sparse stiffness.
        M: ``[n]`` lumped mass or ``[n, n]`` sparse (FEM) mass.
        k: number of pairs, ``1 ≤ k < n``.
        tol: relative accuracy of the Ritz values of the shift-inverted operator (ARPACK's test).
        sigma: shift, default ``1e-2 / trace(M)`` (below the first non-zero eigenvalue of any
            connected surface, whatever its units; eigenvalues scale as 1/area).
        workers: ``2`` solves two slices of the spectrum at the same time, one in a forked child
            process (lumped mass only); ``1`` never does. ``None`` (default): 2 where that is
            safe and pays (Linux, two or more CPUs available, no other Python thread running, not
            a daemonic pool worker, ``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` not set to 1,
            ``n ≥ 2000`` and ``k ≥ 60``, or ``k ≥ 40`` from ``n = 4000``). The result is the same
            to rounding either way; if the slices cannot be joined with every eigenvalue accounted
            for, the single-slice solve runs instead.
        kernel: ``[n, r]`` vectors known to span the null space of ``W`` (an elastic energy's rigid
            motions), lumped mass only. They come back as the first ``r`` pairs, M-orthonormalised,
            and the iteration runs on their M-orthogonal complement: an exactly repeated zero
            eigenvalue would otherwise send the solve to ARPACK (see :func:`_has_repeated`). With a
            kernel, ``workers=None`` means one slice.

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
        return evals, fix_signs(evecs)
    if sigma is None:
        sigma = 1e-2 / float(Msp.diagonal().sum())
    if not diag_mass:
        solve, _ = _shifted_solver(W + sigma * Msp)
        mu, evecs = spla.eigsh(
            W.tocsc(), k, Msp.tocsc(), sigma=-sigma, tol=tol, v0=np.random.default_rng(0).standard_normal(n),
            OPinv=spla.LinearOperator((n, n), matvec=solve, dtype=np.float64),
        )
        order = np.argsort(mu)  # eigsh in shift-invert mode returns the eigenvalues themselves
        return mu[order], fix_signs(evecs[:, order])
    U = None if kernel is None else _scaled_kernel(kernel, M, k)
    # The slices' shift is placed by the Laplacian's Weyl law, far too high in an elastic spectrum
    # (on a FAUST shape 143 eigenvalues lie below the shift placed for 86 pairs): one slice unless asked.
    if _slicing_pays(workers if U is None else (workers or 1), n, k):
        evals, evecs = _two_slices(W, M, k, tol, sigma, U)
    else:
        evals, evecs = _lowest(W, M, k, sigma, tol, kernel=U)
    return evals, fix_signs(evecs)


def _scaled_kernel(kernel: np.ndarray, M: np.ndarray, k: int) -> np.ndarray:
    """An orthonormal basis ``[n, r]`` of ``M^½ kernel``: the kernel in the scaled problem's space."""
    K = np.asarray(kernel, dtype=np.float64)
    if K.ndim != 2 or K.shape[0] != M.shape[0] or not 1 <= K.shape[1] < k:
        raise ValueError(f"kernel must be [{M.shape[0]}, r] with 1 <= r < k = {k}, got {list(K.shape)}")
    U, s, _ = np.linalg.svd(np.sqrt(M)[:, None] * K, full_matrices=False)
    if s[-1] <= 1e-10 * s[0]:
        raise ValueError("kernel: its columns are linearly dependent")
    return U


def _deflate(op: Callable[[np.ndarray], np.ndarray], U: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """``x ↦ P op(P x)`` with ``P = I − U Uᵀ``: ``op`` on the orthogonal complement of ``U``."""
    def project(x: np.ndarray) -> np.ndarray:
        return x - U @ (U.T @ x)

    return lambda x: project(op(project(x)))


def _kernel_pairs(W: sp.spmatrix, M: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's Rayleigh–Ritz pairs ``(evals [r], evecs [n, r])`` (eigenvalues zero to rounding)."""
    K = U / np.sqrt(M)[:, None]
    mu, R = np.linalg.eigh(K.T @ (W @ K))
    return mu, K @ R


def _lowest(W: sp.spmatrix, M: np.ndarray, k: int, sigma: float, tol: float, lanczos: bool = True,
            kernel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of ``W φ = λ M φ`` (lumped ``M`` ``[n]``), ascending.

    Lanczos on ``M^-½ (W + σM)⁻¹ M^-½``, whose largest eigenvalues are ``1 / (λ + σ)``:
    :func:`_lanczos` first (unless ``lanczos=False``), ARPACK on the same factorisation where that
    does not converge or the mesh looks symmetric (see :func:`_has_repeated`). ``kernel``: the
    scaled kernel ``U`` (:func:`_scaled_kernel`), whose pairs come first and which the iteration
    leaves out.
    """
    n = W.shape[0]
    op, negative = _scaled_inverse(W + sigma * sp.diags(M), M)
    if negative:
        raise ValueError(f"W + {sigma:.3g} M has {negative} negative eigenvalues: W is not positive semi-definite (a negative potential?)")
    v0, r = _start(n), 0
    if kernel is not None:
        op, r = _deflate(op, kernel), kernel.shape[1]
        v0 = v0 - kernel @ (kernel.T @ v0)
    found = _lanczos(op, n, (0, k - r), tol, v0) if lanczos else None
    if found is None or _has_repeated(1.0 / found[0] - sigma):
        nu, psi = spla.eigsh(
            spla.LinearOperator((n, n), matvec=op, dtype=np.float64), k - r, which="LA", ncv=min(n, 2 * (k - r) + 20),
            tol=tol, v0=v0
        )
    else:
        nu, psi = found
    evals = 1.0 / nu - sigma
    order = np.argsort(evals)
    evals, evecs = evals[order], psi[:, order] / np.sqrt(M)[:, None]
    if kernel is None:
        return evals, evecs
    zero = _kernel_pairs(W, M, kernel)
    return np.concatenate([zero[0], evals]), np.concatenate([zero[1], evecs], axis=1)


def _start(n: int) -> np.ndarray:
    # A seeded random start makes runs repeatable. It must not be an eigenvector (the constant
    # mode would be): Lanczos from an invariant subspace silently loses repeated eigenvalues.
    return np.random.default_rng(0).standard_normal(n)


def _scaled_inverse(A: sp.spmatrix, M: np.ndarray) -> tuple[Callable[[np.ndarray], np.ndarray], int | None]:
    """``(x ↦ M^½ A⁻¹ M^½ x, number of negative eigenvalues of A or None)``: the symmetric operator
    the Lanczos iteration runs on, for lumped ``M`` ``[n]``."""
    solve, negative = _shifted_solver(A)
    d = np.sqrt(M)
    return (lambda x: d * solve(d * x)), negative


def _lanczos(
    op: Callable[[np.ndarray], np.ndarray], n: int, want: tuple[int, int], tol: float, v0: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``want = (a, b)`` most negative and most positive eigenpairs ``(θ [a + b], y [n, a + b])``
    of the symmetric operator ``op``, or ``None`` if they have not converged within
    ``3 (a + b) + 60`` steps.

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
    count = want[0] + want[1]
    steps = min(n, 3 * count + 60)
    V = np.empty((steps + 1, n))
    alpha, beta = np.zeros(steps), np.zeros(steps)
    V[0] = v0 / np.linalg.norm(v0)
    check = min(steps, 2 * count)
    every = max(4, count // 16)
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
            if m < count:
                check = min(steps, count)
                continue
            theta, S = sla.eigh_tridiagonal(alpha[:m], beta[: m - 1])  # ascending
            sel = np.r_[0 : want[0], m - want[1] : m]
            if np.all(np.abs(beta[j] * S[-1, sel]) <= tol * np.abs(theta[sel])):
                return theta[sel], (S[:, sel].T @ V[:m]).T
            check = min(steps, m + every)
    return None


def _has_repeated(evals: np.ndarray) -> bool:
    """Whether two of ``evals`` agree to 1e-9 of the largest: a symmetric mesh, whose repeated
    eigenvalues single-vector Lanczos may have found only some copies of."""
    e = np.sort(evals)
    return bool(np.any(np.diff(e) <= 1e-9 * np.abs(e).max()))


def _slicing_pays(workers: int | None, n: int, k: int) -> bool:
    if workers is not None:
        if workers not in (1, 2):
            raise ValueError(f"workers must be None, 1 or 2, got {workers}")
        return workers == 2 and "fork" in mp.get_all_start_methods()
    # measured: slicing loses below these (a second factorisation and a fork for few pairs)
    return n >= 2000 and (k >= 60 or (k >= 40 and n >= 4000)) and can_fork()


def _slice_plan(k: int, area: float) -> tuple[int, int, float]:
    """``(k_low, i_low, tau)``: the lower slice gives the ``k_low`` smallest pairs; the upper one,
    centred at ``tau``, those of index ``i_low`` to ``k − 1``, so that the two overlap by about
    0.08 k. Weyl's law ``λ_i ≈ 4π i / area`` places ``tau`` halfway; it only shares out the work,
    since the upper slice counts the eigenvalues below ``tau`` exactly (:func:`_upper_slice`)."""
    k_low = int(np.ceil(0.55 * k))
    i_low = max(0, k_low - int(np.ceil(0.08 * k)))
    return k_low, i_low, 4.0 * np.pi * 0.5 * (i_low + k) / area


def _two_slices(W: sp.spmatrix, M: np.ndarray, k: int, tol: float, sigma: float,
                kernel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(evals, evecs)`` from two slices solved at once, or from one slice if they cannot be joined."""
    k_low, i_low, tau = _slice_plan(k, float(M.sum()))
    r = 0 if kernel is None else kernel.shape[1]
    if k_low + k - i_low + 4 * _guard(k) >= W.shape[0] or k_low <= r:
        return _lowest(W, M, k, sigma, tol, kernel=kernel)
    # The upper slice's vectors come back through memory shared with the child (an anonymous
    # mmap is shared across fork), not pickled through the pipe: 10 MB at 20k vertices.
    n, cap = W.shape[0], k - i_low + 2 * _guard(k - i_low)
    shared = np.frombuffer(mmap.mmap(-1, 8 * n * cap), dtype=np.float64).reshape(cap, n)
    # Each process gets one BLAS thread: two processes on two cores, no oversubscription.
    with single_threaded_blas(), forked(_upper_slice_into, shared, W, M, k, i_low, tau, tol, kernel) as upper:
        evals, evecs = _lowest(W, M, k_low + _guard(k_low), sigma, tol, kernel=kernel)
        high = upper()
    if isinstance(high, tuple):
        if high[1] is None:
            high = (high[0], shared[: len(high[0])].T, high[2])
        joined = _stitch((evals[:k_low], evecs[:, :k_low]), high, k)
        if joined is not None:
            return joined
    # One slice instead. Repeated eigenvalues in the lower slice mean a symmetric mesh, where
    # Lanczos would only be redone by ARPACK: straight to ARPACK then.
    return _lowest(W, M, k, sigma, tol, lanczos=not _has_repeated(evals[r:]), kernel=kernel)


def _upper_slice_into(out: np.ndarray, *args):
    """:func:`_upper_slice`, with the vectors written to the rows of ``out`` ``[cap, n]`` (and
    ``None`` in their place) where they fit."""
    high = _upper_slice(*args)
    if high is None or len(high[0]) > len(out):
        return high
    out[: len(high[0])] = high[1].T
    return high[0], None, high[2]


def _upper_slice(W: sp.spmatrix, M: np.ndarray, k: int, i_low: int, tau: float, tol: float,
                 kernel: np.ndarray | None = None):
    """The eigenpairs of index ``i_low`` to ``k − 1`` (0-based, ascending) from Lanczos at the
    shift ``tau``: ``(evals, evecs, first)`` with ``evals[i]`` of index ``first + i``, or ``None``.

    The factorisation ``P (W − τM) Pᵀ = L D Lᵀ`` counts the eigenvalues below ``tau``: the negative
    entries of ``D`` (Sylvester's law of inertia). That fixes how many of the pairs nearest ``tau``
    are wanted on each side, wherever Weyl's law put ``tau``, and gives every pair its index. Each
    side's outermost :func:`_guard` pairs are computed but not returned. ``None`` where the
    factorisation had to pivot (no count), Lanczos did not converge, the pairs hold repeated
    eigenvalues (see :func:`_has_repeated`) or are not accurate. ``kernel``: as for :func:`_lowest`;
    the inertia counts its pairs, so ``None`` where the slice would reach down into them.
    """
    op, below = _scaled_inverse(W - tau * sp.diags(M), M)
    if below is None:
        return None
    g = _guard(k - i_low)
    g_below = g if below > i_low else 0  # none needed below index 0
    n_below = min(below, max(below - i_low, 0) + g_below)
    n_above = max(k - below, 0) + g
    v0 = _start(W.shape[0])
    if kernel is not None:
        if below - n_below < kernel.shape[1]:
            return None
        op, v0 = _deflate(op, kernel), v0 - kernel @ (kernel.T @ v0)
    found = _lanczos(op, W.shape[0], (n_below, n_above), tol, v0)
    if found is None:
        return None
    evals = tau + 1.0 / found[0]
    evecs = found[1] / np.sqrt(M)[:, None]
    order = np.argsort(evals)
    # A shift very close to an eigenvalue leaves the pairs farthest from it inaccurate (their
    # share of each Lanczos vector drowns in rounding): check the two at each end.
    ends = np.r_[order[:2], order[-2:]]
    if _has_repeated(evals) or relative_residuals(W, M, evals[ends], evecs[:, ends]).max() > 1e-8:
        return None
    keep = order[g_below : len(order) - g]
    return evals[keep], evecs[:, keep], below - n_below + g_below


def _guard(count: int) -> int:
    """How many of a slice's outermost pairs are not trusted. Lanczos, like ARPACK, can return a
    wrong member of a cluster of (nearly) repeated eigenvalues that the wanted count cuts through
    (seen with ARPACK on an icosphere: a copy of a 5-fold eigenvalue replaced by the next one),
    and a late-converging eigenvalue displaces the outermost ones first."""
    return max(2, int(np.ceil(0.05 * count)))


def _stitch(low: tuple[np.ndarray, np.ndarray], high: tuple[np.ndarray, np.ndarray, int], k: int):
    """Join the smallest pairs ``low`` (indices ``0, 1, …``) and the indexed pairs
    ``high = (evals, evecs, first)`` (indices ``first, first + 1, …``) into the ``k`` smallest, or
    ``None`` if they do not overlap, do not reach ``k``, disagree, or have no clear cut.

    In the overlap both must give the same eigenvalue for the same index: that checks the lower
    slice's count against the upper one's inertia. The cut goes at the widest gap of the overlap,
    so that no cluster of (nearly) repeated eigenvalues is split between the slices, whose vectors
    for it would span slightly different subspaces.
    """
    la, xa = low
    lb, xb, first = high
    if first >= len(la) or first + len(lb) < k:
        return None
    both = np.arange(first, len(la))
    if np.any(np.abs(la[both] - lb[both - first]) > 1e-8 * np.abs(lb).max()):
        return None
    # a cut c takes indices < c from low and ≥ c from high; its gap λ_c − λ_(c−1) is read in high
    cuts = np.arange(first + 1, len(la) + 1)
    if len(cuts) == 0:
        return None
    gaps = lb[cuts - first] - lb[cuts - 1 - first]
    if gaps.max() <= 1e-6 * np.abs(lb).max():  # the whole overlap is one cluster
        return None
    c = int(cuts[np.argmax(gaps)])
    evals = np.concatenate([la[:c], lb[c - first : k - first]])
    evecs = np.concatenate([xa[:, :c], xb[:, c - first : k - first]], axis=1)
    return evals, evecs


def _shifted_solver(A: sp.spmatrix) -> tuple[Callable[[np.ndarray], np.ndarray], int | None]:
    """``(x ↦ A⁻¹ x for x [n] or [n, r], number of negative eigenvalues of A or None)``, by one
    sparse factorisation of the symmetric ``A``.

    The factorisation is ``P A Pᵀ = L D Lᵀ``: SuperLU without pivoting (diagonal pivots only), in
    the minimum-degree order of ``A + Aᵀ``. It fills less than SuperLU's default COLAMD order or a
    geometric nested dissection on every mesh measured (human scans and tori of 5k to 50k
    vertices: 0.16M against 0.21M and 0.31M non-zeros on FAUST, 4.4M against 10.2M and 5.8M on
    a 50k-vertex torus), and the solves, repeated a few hundred times, cost in proportion to the
    fill. ``D``'s signs give the inertia. For an indefinite ``A`` an unpivoted factorisation can be
    inaccurate; a test solve checks it, and a pivoted COLAMD factorisation (no inertia) replaces it
    where it fails.
    """
    A = sp.csc_matrix(A)
    try:
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError:  # an exactly zero pivot
        lu = None
    if lu is not None and np.array_equal(lu.perm_r, lu.perm_c):
        b = np.random.default_rng(2).standard_normal(A.shape[0])
        x = lu.solve(b)
        scale = abs(A).sum(axis=0).max() * np.abs(x).sum() + np.abs(b).sum()  # backward error, 1-norms
        if np.all(np.isfinite(x)) and np.abs(A @ x - b).sum() <= 1e-10 * scale:
            return lu.solve, int(np.count_nonzero(lu.U.diagonal() < 0))
    return spla.splu(A).solve, None


def fix_signs(evecs: np.ndarray) -> np.ndarray:
    """Columns with their largest-magnitude entry positive (deterministic, permutation-equivariant)."""
    idx = np.argmax(np.abs(evecs), axis=0)
    signs = np.sign(evecs[idx, np.arange(evecs.shape[1])])
    signs[signs == 0] = 1.0
    return evecs * signs[None, :]
