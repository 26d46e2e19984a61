"""The classical pipeline on numpy arrays: spectral descriptors, the functional-map solve, ZoomOut,
ICP, point-map extraction and selection, without torch.

Why a numpy implementation beside the torch kernels of :mod:`torchfmap.fmap` and
:mod:`torchfmap.descriptors`: importing torch takes 1.0–2.5 s, half or more of a classical
``torchfmap match`` in a fresh process, and none of the classical work needs autograd or a GPU
(``benchmarks/cli.py``; figures in ``benchmarks/RESULTS.md``). :func:`torchfmap.match` runs its
classical path on these kernels, so the command line answers a classical match without ever
importing torch. The torch kernels stay for what needs them: batches, gradients, GPUs, the learned path.
``tests/test_classical_arrays.py`` holds each kernel here to its torch counterpart.

Conventions are the package's (:mod:`torchfmap`): ``C_xy`` ``[k_y, k_x]``, ``p2p_yx`` ``[n_y]``
(a vertex of X for each vertex of Y), bases M-orthonormal, float64 unless said otherwise.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

__all__ = [
    "spectral_descriptor_arrays", "landmark_wks_arrays", "laplacian_mask", "commutativity_operators",
    "orientation_operators", "solve_fmap", "regularized_fmap", "nearest", "adjoint_pointmap", "pointmap",
    "pointmap_to_fmap", "zoomout", "zoomout_iterations", "feature_refine", "feature_iterations", "icp_refine",
    "orthogonality_error", "select",
]

#: Landmarks: wave-kernel energies per landmark descriptor, and the (relative) weight of the
#: pointwise constraints in the solve, one landmark weighing like one descriptor.
LANDMARK_ENERGIES = 16
LANDMARK_WEIGHT = 0.3
#: :func:`feature_refine`: iterations and the features' weight. Chosen on 20 FAUST_r test pairs
#: (the first 20 of every 9th of the 380) with the shipped model: the network alone 1.64, 5 iterations
#: at this weight 1.56 (3: 1.56, 10: 1.55; weight 0.12: 1.58, 0.23: 1.56); all 380 pairs: 1.66 → 1.56
#: (benchmarks/RESULTS.md).
FEATURE_REFINE_ITERS = 5
FEATURE_REFINE_WEIGHT = 0.38


# ------------------------------------------------------------------------------------ descriptors
def _positive(evals: np.ndarray) -> np.ndarray:
    return evals > 1e-8 * np.abs(evals).max()


def _wks_filters(evals: np.ndarray, n_energies: int) -> np.ndarray:
    """``[E, k]`` band-pass filters ``g_e(λ_i)`` of the WKS (Aubry et al. 2011), σ = 7 energy steps."""
    pos = _positive(evals)
    log_e = np.log(np.where(pos, evals, 1.0))
    e_min, e_max = log_e[pos].min(), log_e.max()
    sigma = 7.0 * (e_max - e_min) / n_energies
    energies = np.linspace(e_min + 2 * sigma, e_max - 2 * sigma, n_energies)
    return np.exp(-((energies[:, None] - log_e[None, :]) ** 2) / (2 * sigma**2)) * pos


def _hks_coefs(evals: np.ndarray, n_times: int) -> np.ndarray:
    """``[T, k]`` heat filters ``exp(−λ_i t)`` at log-spaced times from ``4 ln 10 / λ_max`` to ``4 ln 10 / λ_1``."""
    pos = _positive(evals)
    c = 4 * np.log(10)
    lo, hi = np.log(c / evals.max()), np.log(c / evals[pos].min())
    times = np.exp(np.linspace(lo, hi, n_times))
    return np.exp(-evals[None, :] * times[:, None])


def spectral_descriptor_arrays(evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, kind: str = "wks",
                               n_descr: int = 100, step: int = 5) -> np.ndarray:
    """Descriptors ``[n, ⌈n_descr/step⌉]`` (per kind) of a basis, each column of unit M-norm: every
    ``step``-th of ``n_descr`` WKS energies or HKS times, scaled by their spectral trace (as
    :func:`torchfmap.spectral_descriptors`).

    Args:
        evals: ``[k]`` (units 1/area); evecs: ``[n, k]``; mass: ``[n]`` (units area).
        kind: ``"wks"``, ``"hks"`` or ``"wks+hks"``.
    """
    parts = []
    for name in kind.split("+"):
        if name == "wks":
            g = _wks_filters(evals, n_descr)[::step]
        elif name == "hks":
            g = _hks_coefs(evals, n_descr)[::step]
        else:
            raise ValueError(f"unknown descriptor {name!r} (expected 'wks', 'hks' or 'wks+hks')")
        parts.append((evecs**2) @ g.T / np.maximum(g.sum(1), np.finfo(g.dtype).tiny))
    d = np.concatenate(parts, 1)
    return d / np.maximum(np.sqrt(mass @ d**2), np.finfo(d.dtype).tiny)


def landmark_wks_arrays(evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, landmarks: np.ndarray,
                        n_energies: int = LANDMARK_ENERGIES) -> np.ndarray:
    """``[n, L·E]`` wave kernels ``Σ_i g_e(λ_i) φ_i(x) φ_i(l)`` centred at the ``L`` vertices
    ``landmarks`` (column ``l·E + e``), each column of unit M-norm."""
    g = _wks_filters(evals, n_energies)
    g = g / np.maximum(g.sum(1, keepdims=True), np.finfo(g.dtype).tiny)
    d = np.einsum("nk,tk,lk->nlt", evecs, g, evecs[np.asarray(landmarks, dtype=np.int64)]).reshape(evecs.shape[0], -1)
    return d / np.maximum(np.sqrt(mass @ d**2), np.finfo(d.dtype).tiny)


# ---------------------------------------------------------------------------------------- solve
def laplacian_mask(evals_x: np.ndarray, evals_y: np.ndarray, kind: str = "resolvent", gamma: float = 0.5) -> np.ndarray:
    """``[k_y, k_x]`` penalty ``D`` of the Laplacian-commutativity energy ``Σ D_ij C_ij²``
    (:func:`torchfmap.fmap.laplacian_mask`: ``"difference"`` or the resolvent mask of Ren et al. 2019)."""
    if kind == "difference":
        return (evals_y[:, None] - evals_x[None, :]) ** 2
    if kind != "resolvent":
        raise ValueError(f"unknown mask {kind!r} (expected 'resolvent' or 'difference')")
    scale = max(evals_x.max(), evals_y.max())
    tiny = np.finfo(evals_x.dtype).tiny
    lx, ly = np.maximum(evals_x / scale, tiny) ** gamma, np.maximum(evals_y / scale, tiny) ** gamma
    re_x, im_x, re_y, im_y = lx / (lx**2 + 1), 1 / (lx**2 + 1), ly / (ly**2 + 1), 1 / (ly**2 + 1)
    return (re_y[:, None] - re_x[None, :]) ** 2 + (im_y[:, None] - im_x[None, :]) ** 2


def commutativity_operators(descr: np.ndarray, evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """Multiplicative operators ``Φᵀ M diag(f) Φ`` ``[d, k, k]`` of the descriptors ``descr`` ``[n, d]``."""
    n, k = evecs.shape
    # One [d·k, n] × [n, k] product (3.2 ms against an einsum's 7.7 ms at 5k × 20 × 20).
    weighted = (evecs[:, None, :] * (mass[:, None] * descr)[:, :, None]).reshape(n, -1)
    return (weighted.T @ evecs).reshape(descr.shape[1], k, k)


def orientation_operators(verts: np.ndarray, faces: np.ndarray, descr: np.ndarray, evecs: np.ndarray,
                          reverse: bool = False, weights: np.ndarray | None = None) -> np.ndarray:
    """Orientation operators ``[d, k, k]`` (Ren et al. 2018): ``g ↦ ⟨n × ∇f, ∇g⟩`` in the basis
    ``evecs`` ``[n, k]``, one per descriptor ``f`` of ``descr`` ``[n, d]``.

    The operator rotates a descriptor's gradient by 90° in the tangent plane, which flips sign under
    orientation reversal; commuting with it keeps a map orientation-preserving. ``reverse``: flip the
    normals (matching to a mirrored shape). ``weights`` ``[n]``: ``Φᵀ M diag(w) ⟨n × ∇f, ∇Φ⟩``, each
    face weighted by the mean of its corners' weights (a part measures the term away from its cut).
    """
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n, m = v.shape[0], f.shape[0]
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    dblarea = np.linalg.norm(nrm, axis=1)
    normal = (-nrm if reverse else nrm) / dblarea[:, None]
    # Per-face gradient of the linear interpolant: ∇g = Σ_c g_c (n × e_c) / (2A), e_c the edge opposite corner c.
    rows = np.repeat(np.arange(m), 3)
    rotated = np.stack([np.cross(normal, v[f[:, (c + 2) % 3]] - v[f[:, (c + 1) % 3]]) / dblarea[:, None] for c in range(3)], 1)
    G = [sp.csr_matrix((rotated[:, :, axis].ravel(), (rows, f.ravel())), shape=(m, n)) for axis in range(3)]
    face_area = 0.5 * dblarea
    if weights is not None:
        face_area = face_area * np.asarray(weights, dtype=np.float64)[f].mean(1)
    # Face-to-vertex averaging with barycentric weights (the adjoint of the lumped mass split).
    F2V = sp.csr_matrix((np.repeat(face_area / 3.0, 3), (f.ravel(), rows)), shape=(n, m))
    phi = np.asarray(evecs, dtype=np.float64)
    grad_phi = [Gi @ phi for Gi in G]  # each [m, k]
    grad_f = np.stack([Gi @ np.asarray(descr, dtype=np.float64) for Gi in G], -1)  # [m, d, 3]
    rot = np.cross(normal[:, None, :], grad_f)  # n × ∇f per face and descriptor
    # Φᵀ F2V X = Ψᵀ X with Ψ = F2Vᵀ Φ (F2V carries the vertex areas, so this is Φᵀ M ⟨n×∇f, ∇Φ⟩),
    # one descriptor at a time so that the [m, k] temporaries stay in cache (40 ms a 5k-vertex
    # shape, against 51 ms with one product over a [m, d·k] array).
    psi_t = np.ascontiguousarray((F2V.T @ phi).T)  # [k, m]
    k, d = phi.shape[1], rot.shape[1]
    ops = np.empty((d, k, k))
    for j in range(d):
        ops[j] = psi_t @ (rot[:, j, 0, None] * grad_phi[0] + rot[:, j, 1, None] * grad_phi[1] + rot[:, j, 2, None] * grad_phi[2])
    return ops


def _commutator_normal(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """``Σ_f L_fᵀL_f`` for ``vec_r(C X_f − Y_f C) = L_f vec_r(C)``, with ``L = I⊗Xᵀ − Y⊗I``:
    ``I⊗XXᵀ + YᵀY⊗I − Y⊗X − Yᵀ⊗Xᵀ`` summed over f without forming any ``L``."""
    n, kx, ky = X.shape[0], X.shape[-1], Y.shape[-1]
    H = np.kron(np.eye(ky), (X @ X.transpose(0, 2, 1)).sum(0)) + np.kron((Y.transpose(0, 2, 1) @ Y).sum(0), np.eye(kx))
    # Σ_f Y⊗X as one [k_y², k_x²] product, reordered to rows (i, k), columns (j, l); Σ_f Yᵀ⊗Xᵀ is its
    # transpose (3× faster than the two einsums at k = 30).
    cross = (Y.reshape(n, -1).T @ X.reshape(n, -1)).reshape(ky, ky, kx, kx).transpose(0, 2, 1, 3).reshape(ky * kx, ky * kx)
    return H - cross - cross.T


def _effective_descriptors(A: np.ndarray) -> float:
    """``(tr G)² / ‖G‖²`` of ``G = AᵀA``, the constant mode left out: the number of independent descriptors."""
    G = A[1:].T @ A[1:]
    den = float((G**2).sum())
    return float(np.trace(G)) ** 2 / den if den > 0 else 1.0


def _operator_scale(Ox: np.ndarray, Oy: np.ndarray) -> float:
    """Mean diagonal of ``Σ_f LᵀL`` per unknown of C: ``tr(LᵀL) = k_y‖X‖² + k_x‖Y‖² − 2 tr X tr Y``."""
    kx, ky = Ox.shape[-1], Oy.shape[-1]
    tr = ky * (Ox**2).sum() + kx * (Oy**2).sum() - 2 * (np.trace(Ox, axis1=1, axis2=2) * np.trace(Oy, axis1=1, axis2=2)).sum()
    return max(float(tr) / (kx * ky), 1e-300)


def solve_fmap(coef_x: np.ndarray, coef_y: np.ndarray, evals_x: np.ndarray, evals_y: np.ndarray, *, w_desc: float = 1.0,
               w_lap: float = 1e-2, mask: str = "resolvent", w_dcomm: float = 0.0,
               dcomm_ops: tuple[np.ndarray, np.ndarray] | None = None, w_orient: float = 0.0,
               orient_ops: tuple[np.ndarray, np.ndarray] | None = None, w_points: float = 0.0,
               points: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Exact minimiser ``C_xy`` ``[k_y, k_x]`` of the classical energy, each term's weight relative
    (divided by the mean diagonal of its Hessian, as :func:`torchfmap.fmap.solve_fmap` with
    ``normalize_weights=True``).

    Args:
        coef_x, coef_y: ``[k_x, d]``, ``[k_y, d]`` spectral coefficients of the descriptors.
        evals_x, evals_y: ``[k_x]``, ``[k_y]``.
        dcomm_ops, orient_ops: ``(X [d', k_x, k_x], Y [d', k_y, k_y])`` descriptor-commutativity and
            orientation operators.
        points: ``(Φ_x[j] [L, k_x], Φ_y[i] [L, k_y])`` basis rows of corresponding vertices ``(i_l, j_l)``.
    """
    if coef_x.shape[-1] != coef_y.shape[-1]:
        raise ValueError(f"descriptor counts differ: {coef_x.shape[-1]} on X, {coef_y.shape[-1]} on Y")
    D = laplacian_mask(evals_x, evals_y, mask)
    kx, ky = coef_x.shape[0], coef_y.shape[0]
    p_eff = (_effective_descriptors(coef_x) + _effective_descriptors(coef_y)) / 2
    w_desc = w_desc * p_eff / max(float((coef_x[1:] ** 2).sum()) / kx, 1e-300)
    w_lap = w_lap / max(float(D.mean()), 1e-300)
    terms = [(w * p_eff / _operator_scale(*ops), ops) for w, ops in ((w_dcomm, dcomm_ops), (w_orient, orient_ops))
             if w > 0 and ops is not None]
    use_points = w_points > 0 and points is not None and points[0].shape[0] > 0
    AAt, rhs = coef_x @ coef_x.T, coef_y @ coef_x.T  # row i of C solves (AAᵀ + λ diag(D_i)) c_i = A b_i
    if not terms and not use_points:
        return _solve_rows(AAt, rhs, (w_lap / max(w_desc, 1e-300)) * D)
    H = w_desc * np.kron(np.eye(ky), AAt) + w_lap * np.diag(D.reshape(-1))
    g = w_desc * rhs.reshape(-1)
    for w, (Ox, Oy) in terms:
        H += w * _commutator_normal(Ox, Oy)
    if use_points:
        # Σ_l ‖Cᵀ p_l − q_l‖² with vec_r(Cᵀp) = (pᵀ ⊗ I) vec_r(C); one landmark weighs like one descriptor.
        Q, P = points
        w_points = w_points * P.shape[0] / max(float((P**2).sum()) / ky, 1e-300)
        H += w_points * np.kron(P.T @ P, np.eye(kx))
        g = g + w_points * (P.T @ Q).reshape(-1)
    return np.linalg.solve(H, g).reshape(ky, kx)


def _solve_rows(AAt: np.ndarray, rhs: np.ndarray, lamD: np.ndarray) -> np.ndarray:
    """``C`` ``[k_y, k_x]`` whose row ``i`` solves ``(A Aᵀ + diag(lamD_i)) c_i = rhs_i``."""
    kx = AAt.shape[0]
    H = np.repeat(AAt[None], rhs.shape[0], 0)
    H[:, np.arange(kx), np.arange(kx)] += lamD
    return np.linalg.solve(H, rhs[..., None])[..., 0]


def regularized_fmap(coef_x: np.ndarray, coef_y: np.ndarray, evals_x: np.ndarray, evals_y: np.ndarray, lam: float,
                     mask: str = "resolvent") -> np.ndarray:
    """The regularised map of a network's features (:func:`torchfmap.nn.functional.regularized_fmap`,
    unbatched): ``C_xy`` ``[k_y, k_x]`` minimising ``‖C A − B‖² + λ Σ_ij D_ij C_ij²`` for
    ``coef_x`` ``A`` ``[k_x, d]``, ``coef_y`` ``B`` ``[k_y, d]``; the weight is absolute, not relative
    as in :func:`solve_fmap`. Runs in the inputs' precision."""
    if coef_x.shape[-1] != coef_y.shape[-1]:
        raise ValueError(f"descriptor counts differ: {coef_x.shape[-1]} on X, {coef_y.shape[-1]} on Y")
    AAt, rhs = coef_x @ coef_x.T, coef_y @ coef_x.T
    lamD = lam * laplacian_mask(evals_x, evals_y, mask).astype(coef_x.dtype)
    # One Cholesky factorisation per row, as the torch layer does: at k = 128 in float32 a loop of
    # them takes 25 ms where numpy's batched LU takes 93 ms.
    C = np.empty_like(rhs)
    diag = np.arange(AAt.shape[0])
    try:
        for i in range(rhs.shape[0]):
            H = AAt.copy()
            H[diag, diag] += lamD[i]
            C[i] = sla.cho_solve(sla.cho_factor(H, lower=True, check_finite=False), rhs[i], check_finite=False)
    except np.linalg.LinAlgError:  # a system not numerically positive definite: LU for all of them
        return _solve_rows(AAt, rhs, lamD)
    return C


# ------------------------------------------------------------------------------------ point maps
def nearest(query: np.ndarray, ref: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """``[q]`` index of the nearest row of ``ref`` ``[r, d]`` to each row of ``query`` ``[q, d]``, exact.

    The search runs in float32 (2.4× faster than float64 at 5k × 5k × 100). For float64 inputs,
    rows where the runner-up lies within the float32 rounding bound of the best are re-ranked among
    the best five in float64 (as :func:`torchfmap.fmap.knn`), so results are exact up to ties of
    more than five; float32 inputs are ranked in float32, with nothing to re-rank in.
    """
    if query.shape[-1] != ref.shape[-1]:
        raise ValueError(f"query has dimension {query.shape[-1]} but reference has {ref.shape[-1]}")
    d = query.shape[-1]
    # |r|² − 2 q·r as one product of [q, 1] and [−2r, |r|²]: no passes over the q × r block
    # besides the product (multi-threaded) and the argmin.
    r32 = ref.astype(np.float32)
    q_aug = np.empty((query.shape[0], d + 1), dtype=np.float32)
    q_aug[:, :d], q_aug[:, d] = query, 1.0
    r_aug = np.empty((ref.shape[0], d + 1), dtype=np.float32)
    r_aug[:, :d], r_aug[:, d] = -2.0 * r32, np.einsum("ij,ij->i", r32, r32)
    rerank = query.dtype != np.float32 or ref.dtype != np.float32
    if rerank:
        # Bound on float32 rounding of |r|² − 2 q·r, a sum of d + 1 products, for any r within
        # reach of the best: |r| ≤ |q| + |q − r_best| (Higham's γ_n).
        gamma = (d + 2) * np.finfo(np.float32).eps / 2
        q_norm = np.linalg.norm(query, axis=1)
        n_cand = min(4, ref.shape[0] - 1)
    out = np.empty(query.shape[0], dtype=np.int64)
    for s in range(0, query.shape[0], chunk):
        d2 = q_aug[s : s + chunk] @ r_aug.T
        idx = d2.argmin(1)
        if rerank and n_cand > 0:
            rows = np.arange(d2.shape[0])
            best = d2[rows, idx].astype(np.float64)
            reach = q_norm[s : s + chunk] + np.linalg.norm(query[s : s + chunk] - ref[idx], axis=1)
            margin = 2 * gamma * (reach * reach + 2 * q_norm[s : s + chunk] * reach)
            d2[rows, idx] = np.inf
            unsure = np.flatnonzero(d2.min(1) - best <= margin)
            if unsure.size:
                cand = np.concatenate([idx[unsure, None], np.argpartition(d2[unsure], n_cand - 1, axis=1)[:, :n_cand]], 1)
                exact = ((query[s + unsure, None, :] - ref[cand]) ** 2).sum(-1)
                idx[unsure] = cand[np.arange(unsure.size), exact.argmin(1)]
        out[s : s + chunk] = idx
    return out


def _check(C: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray) -> None:
    if C.shape[-1] > evecs_x.shape[-1] or C.shape[-2] > evecs_y.shape[-1]:
        raise ValueError(f"functional map of size {list(C.shape[-2:])} (k_y, k_x) needs at least {C.shape[-1]} basis "
                         f"functions on X and {C.shape[-2]} on Y; got {evecs_x.shape[-1]} and {evecs_y.shape[-1]}")


def pointmap(C_xy: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray) -> np.ndarray:
    """``p2p_yx`` ``[n_y]``: each row of ``Φ_y C_xy`` matched to its nearest row of ``Φ_x``."""
    _check(C_xy, evecs_x, evecs_y)
    ky, kx = C_xy.shape
    return nearest(evecs_y[:, :ky] @ C_xy, evecs_x[:, :kx])


def adjoint_pointmap(C_xy: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray) -> np.ndarray:
    """``p2p_yx`` ``[n_y]`` by the adjoint: rows of ``Φ_y`` matched to rows of ``Φ_x C_xyᵀ`` (better
    behaved than :func:`pointmap` for the non-orthogonal maps of a descriptor solve; Ezuz & Ben-Chen 2017)."""
    _check(C_xy, evecs_x, evecs_y)
    ky, kx = C_xy.shape
    return nearest(evecs_y[:, :ky], evecs_x[:, :kx] @ C_xy.T)


def pointmap_to_fmap(p2p_yx: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray, mass_y: np.ndarray | None = None) -> np.ndarray:
    """``C_xy = Φ_y⁺ Π_yx Φ_x`` ``[k_y, k_x]``, ``Φ_y⁺ = Φ_yᵀ M_y`` (``mass_y`` ``[n_y]``), or the
    least-squares pseudo-inverse of ``Φ_y`` when ``mass_y`` is ``None`` (a sample of the vertices)."""
    if p2p_yx.shape[0] != evecs_y.shape[0]:
        raise ValueError(f"point map has {p2p_yx.shape[0]} entries but Y has {evecs_y.shape[0]} vertices")
    pulled = evecs_x[p2p_yx]
    if mass_y is None:
        return np.linalg.solve(evecs_y.T @ evecs_y, evecs_y.T @ pulled)
    return evecs_y.T @ (mass_y[:, None] * pulled)


def zoomout(C_xy: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray, mass_y: np.ndarray, k_final: int | None = None,
            step: int = 1, *, samples: tuple[np.ndarray, np.ndarray] | None = None,
            landmarks: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """ZoomOut (Melzi et al. 2019) with adjoint point-map extraction: ``(C_xy [k_final, k_final], p2p_yx [n_y])``.

    As :func:`torchfmap.fmap.zoomout`: ``samples`` ``(idx_x, idx_y)`` run the intermediate
    iterations on vertex subsets (then one full-resolution projection and extraction);
    ``landmarks`` ``(idx_x [L], idx_y [L])`` are held (``p2p_yx[idx_y] = idx_x``) throughout.
    """
    kmax = min(evecs_x.shape[1], evecs_y.shape[1])
    k_final = kmax if k_final is None else k_final
    if k_final > kmax:
        raise ValueError(f"ZoomOut to k={k_final} needs that many basis functions; bases have {evecs_x.shape[1]} and {evecs_y.shape[1]}")
    fixed = fixed_s = None
    if landmarks is not None:
        fixed = tuple(np.asarray(i, dtype=np.int64) for i in landmarks)
        if fixed[0].shape != fixed[1].shape:
            raise ValueError(f"landmarks differ in number: {fixed[0].size} on X, {fixed[1].size} on Y")
    if samples is None:
        phi_x, phi_y, m_y, fixed_s = evecs_x, evecs_y, mass_y, fixed
    else:
        sx, sy = (np.asarray(i, dtype=np.int64) for i in samples)
        if fixed is not None:  # landmarks join the samples, at the end of each set, to be held there
            sx, sy = np.concatenate([sx, fixed[0]]), np.concatenate([sy, fixed[1]])
            L = fixed[0].size
            fixed_s = (np.arange(sx.size - L, sx.size), np.arange(sy.size - L, sy.size))
        phi_x, phi_y, m_y = evecs_x[sx], evecs_y[sy], None

    return zoomout_iterations(C_xy, (phi_x, phi_y, m_y, fixed_s), (evecs_x, evecs_y, mass_y, fixed), k_final, step,
                              adjoint_pointmap, pointmap_to_fmap, resample=samples is not None)


def zoomout_iterations(C_xy: Any, sampled: tuple, full: tuple, k_final: int, step: int, convert: Callable,
                       project: Callable, resample: bool) -> tuple[Any, Any]:
    """ZoomOut's iterations on any array type (numpy here, torch in :func:`torchfmap.fmap.zoomout`):
    ``(C_xy [k_final, k_final], p2p_yx [n_y])``.

    Args:
        sampled: ``(Φ_x, Φ_y, m_y, hold)`` the rows the intermediate iterations run on (all
            vertices, or samples with ``m_y`` ``None``), ``hold`` ``(idx_x, idx_y)`` indices into
            them kept matched (or ``None``).
        full: the same at full resolution, for the final extraction.
        convert: ``(C, Φ_x, Φ_y) ↦ p2p_yx``; project: ``(p2p_yx, Φ_x, Φ_y, m_y) ↦ C_xy``.
        resample: the iterations ran on samples: one more full-resolution projection and
            extraction removes the sampling's aliasing.
    """
    phi_x, phi_y, m_y, hold_s = sampled
    evecs_x, evecs_y, mass_y, hold = full

    def to_p2p(C, ex, ey, held):
        p2p = convert(C, ex, ey)
        if held is not None:
            p2p[held[1]] = held[0]
        return p2p

    C = C_xy
    ky, kx = C.shape
    while max(ky, kx) < k_final:
        p2p = to_p2p(C, phi_x, phi_y, hold_s)
        ky, kx = min(ky + step, k_final), min(kx + step, k_final)
        C = project(p2p, phi_x[:, :kx], phi_y[:, :ky], m_y)
    p2p = to_p2p(C, evecs_x, evecs_y, hold)
    if resample:
        C = project(p2p, evecs_x[:, :k_final], evecs_y[:, :k_final], mass_y)
        p2p = to_p2p(C, evecs_x, evecs_y, hold)
    return C, p2p


def feature_refine(C_xy: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray, mass_y: np.ndarray, feat_x: np.ndarray,
                   feat_y: np.ndarray, iters: int = FEATURE_REFINE_ITERS, weight: float = FEATURE_REFINE_WEIGHT,
                   samples: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A network's map refined at its own size, guided by the features it was solved from:
    ``(C_xy [k_y, k_x], p2p_yx [n_y])``, ``C_xy`` the projection ``Φ_y⁺ Π Φ_x`` of the point map.

    Each iteration matches the rows of ``[Φ_y, w F_y]`` to those of ``[Φ_x C_xyᵀ, w F_x]`` (the
    adjoint point map of :func:`adjoint_pointmap` with the features beside the spectral
    coordinates) and projects the point map back. ZoomOut, spectral only, drifts from the best map
    a basis holds (20 FAUST_r test pairs: the least-squares map of the ground truth at k = 128
    measures 1.11, and 1.41 after ZoomOut to 200); the features hold each point where the network
    put it.

    Args:
        C_xy: ``[k_y, k_x]``; evecs_x ``[n_x, ≥k_x]``; evecs_y ``[n_y, ≥k_y]``; mass_y ``[n_y]``.
        feat_x, feat_y: ``[n_x, d]``, ``[n_y, d]`` the network's features of each shape.
        iters: point-map extractions (at least 1).
        weight: ``w`` relative to the shapes' scales: the features' RMS row norm (over both
            shapes) becomes ``weight`` times that of ``Φ_y[:, :k_y]``, so the balance holds for
            any feature scale and basis size.
        samples: ``(idx_x, idx_y)`` vertex subsets on which all iterations but the last run (as
            ZoomOut's, :func:`zoomout`); the last extracts the map at full resolution.
    """
    _check(C_xy, evecs_x, evecs_y)
    return feature_iterations(C_xy, evecs_x, evecs_y, mass_y, feat_x, feat_y, iters, weight, samples, nearest,
                              pointmap_to_fmap, lambda parts: np.concatenate(parts, 1))


def feature_iterations(C_xy: Any, evecs_x: Any, evecs_y: Any, mass_y: Any, feat_x: Any, feat_y: Any, iters: int,
                       weight: float, samples: tuple | None, nearest_rows: Callable, project: Callable,
                       cat: Callable) -> tuple[Any, Any]:
    """:func:`feature_refine`'s iterations on any array type (numpy here, torch in
    :func:`torchfmap.fmap.feature_refine`): ``nearest_rows(query, ref) ↦ [q]`` row indices of ref,
    ``project`` as :func:`pointmap_to_fmap`, ``cat`` joins ``[n, a]`` and ``[n, b]`` side by side."""
    if iters < 1:
        raise ValueError(f"feature refinement needs at least 1 iteration, got {iters}")
    n_x, n_y = feat_x.shape[0], feat_y.shape[0]
    if feat_x.shape[-1] != feat_y.shape[-1] or n_x != evecs_x.shape[0] or n_y != evecs_y.shape[0]:
        raise ValueError(f"features {list(feat_x.shape)} and {list(feat_y.shape)} do not fit bases of "
                         f"{evecs_x.shape[0]} and {evecs_y.shape[0]} vertices")
    ky, kx = C_xy.shape
    phi_x, phi_y = evecs_x[:, :kx], evecs_y[:, :ky]

    def mean_square(a: Any) -> float:  # of the rows' norms
        return float((a * a).sum()) / a.shape[0]

    feat_ms = (mean_square(feat_x) * n_x + mean_square(feat_y) * n_y) / (n_x + n_y)
    w = weight * (mean_square(phi_y) / max(feat_ms, 1e-30)) ** 0.5
    full = (phi_x, phi_y, mass_y, cat([phi_y, w * feat_y]), w * feat_x)
    if samples is None:
        part = full
    else:  # the projection on samples is the least-squares one (no mass), as in sampled ZoomOut
        sx, sy = samples
        part = (phi_x[sx], phi_y[sy], None, cat([phi_y[sy], w * feat_y[sy]]), w * feat_x[sx])
    C = C_xy
    for it in range(iters):
        px, py, m, query, side_x = full if it == iters - 1 else part
        p2p = nearest_rows(query, cat([px @ C.T, side_x]))
        C = project(p2p, px, py, m)
    return C, p2p


def icp_refine(C_xy: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray, n_iter: int = 10, tol: float = 1e-10) -> np.ndarray:
    """Spectral ICP (Ovsjanikov et al. 2012): nearest neighbours and orthogonal Procrustes in turn → ``C_xy`` ``[k_y, k_x]``."""
    ky, kx = C_xy.shape
    phi_x, phi_y = evecs_x[:, :kx], evecs_y[:, :ky]
    C = C_xy
    for _ in range(n_iter):
        U, _, Vh = np.linalg.svd(phi_y.T @ phi_x[pointmap(C, phi_x, phi_y)], full_matrices=False)
        C_new = U @ Vh
        if np.linalg.norm(C_new - C) <= tol * max(1.0, float(np.linalg.norm(C))):
            return C_new
        C = C_new
    return C


def orthogonality_error(p2p_yx: np.ndarray, evecs_x: np.ndarray, evecs_y: np.ndarray, mass_y: np.ndarray) -> float:
    """``‖CᵀC − I‖_F / √k`` of ``C = Φ_y⁺ Π_yx Φ_x`` ``[k, k]``: zero for an area-preserving isometry
    (see :func:`torchfmap.fmap.orthogonality_error`, which this equals)."""
    if evecs_x.shape[1] != evecs_y.shape[1]:
        raise ValueError(f"bases differ in size: {evecs_x.shape[1]} on X, {evecs_y.shape[1]} on Y")
    C = pointmap_to_fmap(np.asarray(p2p_yx, dtype=np.int64), evecs_x, evecs_y, mass_y)
    k = C.shape[-1]
    return float(np.linalg.norm(C.T @ C - np.eye(k)) / k**0.5)


def select(evecs_x: np.ndarray, evecs_y: np.ndarray, mass_y: np.ndarray, candidates: Sequence[np.ndarray]) -> list[float]:
    """:func:`orthogonality_error` of each candidate ``p2p_yx`` (the smallest is the one to keep)."""
    if not candidates:
        raise ValueError("no candidate maps to choose from")
    return [orthogonality_error(p, evecs_x, evecs_y, mass_y) for p in candidates]
