"""Functional-map energies and their exact minimisers.

Unknown: ``C_xy`` ``[B, k_y, k_x]``. Given spectral descriptors ``A = Φ_xᵀ M_x F_x`` ``[B, k_x, d]``
and ``Bc = Φ_yᵀ M_y F_y`` ``[B, k_y, d]``, the energy is

    w_desc ‖C A − Bc‖² + w_lap Σ_ij D_ij C_ij² + w_dcomm Σ_f ‖C X_f − Y_f C‖² + w_orient Σ_f ‖C O^x_f − O^y_f C‖²

with ``D`` a Laplacian mask (plain eigenvalue differences, i.e. ``‖CΛ_x − Λ_yC‖²``, or the resolvent
mask of Ren et al. 2019), ``X_f, Y_f`` multiplicative operators ``Φᵀ M diag(f) Φ`` (Nogneng &
Ovsjanikov 2017) and ``O_f`` orientation operators (Ren et al. 2018). It is quadratic in ``C``.
Without the coupling (operator) terms it separates into one ``k_x × k_x`` system per row of ``C``,
solved as one batched linear solve (:func:`solve_rowwise`, shared with the differentiable layer);
with them, the normal equations of ``vec(C)`` are solved densely (fine for ``k ≤ ~50``, which is
where these terms are used: the refinement then goes to higher ``k``).
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["laplacian_mask", "solve_rowwise", "solve_fmap", "descriptor_commutativity_operators", "orientation_operators"]


def laplacian_mask(evals_x: torch.Tensor, evals_y: torch.Tensor, kind: str = "resolvent", gamma: float = 0.5) -> torch.Tensor:
    """Penalty ``D`` ``[..., k_y, k_x]`` with ``Σ D_ij C_ij²`` the Laplacian-commutativity energy.

    Args:
        evals_x: ``[..., k_x]``, evals_y: ``[..., k_y]`` eigenvalues (units 1/area).
        kind: ``"difference"``: ``(λ^y_i − λ^x_j)²``, exactly ``‖C Λ_x − Λ_y C‖²``;
            ``"resolvent"``: the resolvent mask of Ren et al. 2019 on eigenvalues normalised by the
            largest of both shapes (dimensionless, in ``[0, 2]``).
        gamma: resolvent exponent.
    """
    if kind == "difference":
        return (evals_y[..., :, None] - evals_x[..., None, :]) ** 2
    if kind != "resolvent":
        raise ValueError(f"unknown mask {kind!r} (expected 'resolvent' or 'difference')")
    scale = torch.maximum(evals_x.amax(-1, keepdim=True), evals_y.amax(-1, keepdim=True))
    # Clamp at the smallest normal number rather than 0: x**γ has an infinite derivative at 0, which
    # made the gradient w.r.t. the eigenvalues −inf/NaN for an exact zero eigenvalue (value change ≤ tiny**γ).
    tiny = torch.finfo(scale.dtype).tiny
    lx = (evals_x / scale).clamp_min(tiny) ** gamma
    ly = (evals_y / scale).clamp_min(tiny) ** gamma
    re_x, im_x = lx / (lx**2 + 1), 1 / (lx**2 + 1)
    re_y, im_y = ly / (ly**2 + 1), 1 / (ly**2 + 1)
    return (re_y[..., :, None] - re_x[..., None, :]) ** 2 + (im_y[..., :, None] - im_x[..., None, :]) ** 2


class _RowwiseSolve(torch.autograd.Function):
    """``C[..., i, :] = (G + diag(Dλ[..., i, :]))⁻¹ R[..., i, :]`` for SPD ``G`` ``[..., k_x, k_x]``.

    Forward: one batched Cholesky factorisation of all ``k_y`` systems (LU if one is not positive
    definite in floating point). Backward reuses the factor: with ``Γ = H⁻¹ ∂C`` row by row,
    ``∂R = Γ``, ``∂G = −Σ_i γ_i c_iᵀ = −Γᵀ C`` and ``∂Dλ = −Γ ⊙ C``, so the ``[k_y, k_x, k_x]`` gradient
    of the system matrices is never formed. Under ``create_graph`` the backward is itself a
    differentiable solve (double backward works, at the cost of a second factorisation).
    """

    @staticmethod
    def forward(ctx, G: torch.Tensor, R: torch.Tensor, lamD: torch.Tensor) -> torch.Tensor:
        H = _systems(G, R, lamD)
        factor = None
        if H.device.type == "cpu" and H.dtype in (torch.float32, torch.float64):
            if _potrf_upper_cpu(H) is not None:
                factor = ("chol_u", H)
            else:
                H = _systems(G, R, lamD)  # the failed in-place factorisation overwrote H
        else:
            L, info = torch.linalg.cholesky_ex(H)
            if not bool((info > 0).any()):
                factor = ("chol", L)
        if factor is None:
            # Not numerically SPD (e.g. fewer descriptors than k_x and a zero mask entry): LU.
            factor = ("lu", *_lu_factor(H))
        C = _factor_solve(factor, R)
        ctx.factor = factor
        ctx.save_for_backward(G, lamD, C)
        return C

    @staticmethod
    def backward(ctx, grad_C: torch.Tensor):
        G, lamD, C = ctx.saved_tensors
        if torch.is_grad_enabled():
            Gam = _RowwiseSolve.apply(G, grad_C, lamD)  # H symmetric: H⁻ᵀ = H⁻¹
        else:
            Gam = _factor_solve(ctx.factor, grad_C, adjoint=True)
        gG = gR = gD = None
        if ctx.needs_input_grad[0]:
            gG = -(Gam.transpose(-1, -2) @ C)
            gG = _sum_to(gG, G.shape)
        if ctx.needs_input_grad[1]:
            gR = Gam
        if ctx.needs_input_grad[2]:
            gD = _sum_to(-(Gam * C), lamD.shape)
        return gG, gR, gD


def _lu_factor(H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.linalg.lu_factor`` of ``[..., k, k]``. On the CPU one matrix at a time: the batched
    MKL path returns invalid pivots or hangs with several threads and k ≳ 150 (pytorch#142815)."""
    if H.device.type != "cpu" or H.dim() == 2:
        return torch.linalg.lu_factor(H)
    flat = H.reshape(-1, *H.shape[-2:])
    parts = [torch.linalg.lu_factor(h) for h in flat]
    LU = torch.stack([p[0] for p in parts]).reshape(H.shape)
    piv = torch.stack([p[1] for p in parts]).reshape(*H.shape[:-1])
    return LU, piv


def _factor_solve(factor: tuple, R: torch.Tensor, adjoint: bool = False) -> torch.Tensor:
    """Rows of ``R`` ``[..., k_y, k_x]`` solved against the factorised systems (``adjoint``: ``Hᵀ``).

    The Cholesky factors are of symmetric matrices, so only LU distinguishes ``H`` from ``Hᵀ``:
    ``lu_solve(adjoint=True)`` stays exact even if ``H`` is only symmetric up to rounding.
    """
    kind = factor[0]
    if kind == "chol_u":
        return _chol_solve_upper(factor[1], R)
    if kind == "chol":
        return _chol_solve(factor[1], R)
    return torch.linalg.lu_solve(factor[1], factor[2], R.unsqueeze(-1), adjoint=adjoint).squeeze(-1)


def _systems(G: torch.Tensor, R: torch.Tensor, lamD: torch.Tensor) -> torch.Tensor:
    """The ``[..., k_y, k_x, k_x]`` matrices ``G + diag(lamD[..., i, :])``, C-contiguous."""
    ky, kx = R.shape[-2], R.shape[-1]
    # numpy's rule, not torch.broadcast_shapes: that imports sympy on first use (0.4 s in a fresh process)
    batch = np.broadcast_shapes(tuple(G.shape[:-2]), tuple(R.shape[:-2]), tuple(lamD.shape[:-2]))
    # empty + copy_ is several times faster than clone() of the expanded view
    H = torch.empty((*batch, ky, kx, kx), dtype=R.dtype, device=R.device)
    H.copy_(G.unsqueeze(-3).expand_as(H))
    H.diagonal(dim1=-2, dim2=-1).add_(lamD)
    return H


def _chol_solve(L: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Rows of ``R`` ``[..., k_y, k_x]`` solved against ``L Lᵀ`` (``L`` ``[..., k_y, k_x, k_x]``).

    Two batched triangular solves; the second as a right-side solve with ``L`` itself, which avoids
    transposing (copying) the factor and is several times faster than ``cholesky_solve`` here.
    """
    y = torch.linalg.solve_triangular(L, R.unsqueeze(-1), upper=False)
    return torch.linalg.solve_triangular(L, y.transpose(-1, -2), upper=False, left=False).squeeze(-2)


def _potrf_upper_cpu(H: torch.Tensor) -> torch.Tensor | None:
    """In-place Cholesky of the C-contiguous symmetric ``H`` ``[..., k, k]`` on the CPU: returns
    ``H`` holding ``U`` (``Uᵀ U = H``) in its upper triangle, or ``None`` if a matrix is not
    numerically positive definite (``H`` is then overwritten).

    LAPACK ``potrf`` per matrix, called on the transposed (Fortran-ordered) view, which is the
    same symmetric matrix: no copy, and the other triangle is left as it is.
    ``torch.linalg.cholesky`` copies each matrix to column-major order and then zeroes the other
    triangle, which together took as long as the factorisation itself at k = 200.
    """
    from scipy.linalg import lapack

    a = H.numpy().reshape(-1, H.shape[-1], H.shape[-1])
    potrf = lapack.get_lapack_funcs("potrf", (a,))
    for i in range(a.shape[0]):
        c, info = potrf(a[i].T, lower=1, overwrite_a=1, clean=0)
        if info != 0:
            return None
        if not np.shares_memory(c, a[i]):  # f2py made a copy after all: write the factor back
            a[i].T[...] = c
    return H


def _chol_solve_upper(U: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Rows of ``R`` ``[..., k_y, k_x]`` solved against ``Uᵀ U`` (only the upper triangle of ``U``
    ``[..., k_y, k_x, k_x]`` is read)."""
    y = torch.linalg.solve_triangular(U, R.unsqueeze(-2), upper=True, left=False)  # yᵀ = rᵀ U⁻¹
    return torch.linalg.solve_triangular(U, y.transpose(-1, -2), upper=True).squeeze(-1)


def _sum_to(x: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum a broadcast gradient back to ``shape``."""
    if x.shape == shape:
        return x
    lead = x.dim() - len(shape)
    x = x.sum(tuple(range(lead))) if lead > 0 else x
    dims = tuple(i for i, s in enumerate(shape) if s == 1 and x.shape[i] != 1)
    return x.sum(dims, keepdim=True) if dims else x


def solve_rowwise(coef_x: torch.Tensor, coef_y: torch.Tensor, mask: torch.Tensor, lam: float | torch.Tensor) -> torch.Tensor:
    """Minimiser of ``‖C A − Bc‖² + λ Σ_ij D_ij C_ij²``: row ``i`` solves ``(A Aᵀ + λ diag(D_i)) c_i = A b_i``.

    The ``k_y`` systems are symmetric positive definite (for ``λ D ≥ 0`` and ``A Aᵀ`` or ``λ D_i``
    positive definite): they are solved by one batched Cholesky factorisation, which the custom
    backward reuses (LU where a system is not numerically positive definite).

    Args:
        coef_x: ``A`` ``[B, k_x, d]``; coef_y: ``Bc`` ``[B, k_y, d]``; mask: ``D`` ``[B, k_y, k_x]``.
        lam: weight ``λ ≥ 0`` (float or 0-d tensor).

    Returns:
        ``C_xy`` ``[B, k_y, k_x]``, differentiable in all inputs.
    """
    if coef_x.shape[-1] != coef_y.shape[-1]:
        raise ValueError(f"descriptor counts differ: {coef_x.shape[-1]} on X, {coef_y.shape[-1]} on Y")
    AAt = coef_x @ coef_x.transpose(-1, -2)  # [B, k_x, k_x]
    rhs = coef_y @ coef_x.transpose(-1, -2)  # [B, k_y, k_x]: row i is A b_i
    return _RowwiseSolve.apply(AAt, rhs, lam * mask)


def _commutator_normal(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """``Σ_f L_fᵀL_f`` for ``vec_r(C X_f − Y_f C) = L_f vec_r(C)`` (row-major vec of ``C`` ``[k_y, k_x]``).

    X ``[F, k_x, k_x]``, Y ``[F, k_y, k_y]``. With ``L = I⊗Xᵀ − Y⊗I``:
    ``LᵀL = I⊗XXᵀ + YᵀY⊗I − Y⊗X − Yᵀ⊗Xᵀ``, summed over f without forming any ``L``.
    """
    kx, ky = X.shape[-1], Y.shape[-1]
    eye_x = torch.eye(kx, dtype=X.dtype, device=X.device)
    eye_y = torch.eye(ky, dtype=X.dtype, device=X.device)
    H = torch.kron(eye_y, (X @ X.transpose(-1, -2)).sum(0)) + torch.kron((Y.transpose(-1, -2) @ Y).sum(0), eye_x)
    cross = torch.einsum("fij,fkl->ikjl", Y, X) + torch.einsum("fji,flk->ikjl", Y, X)
    return H - cross.reshape(ky * kx, ky * kx)


def _effective_descriptors(*coefs: torch.Tensor) -> float:
    """Effective number of independent descriptors ``(tr G)² / ‖G‖²`` of ``G = AᵀA`` (constant mode excluded)."""
    vals = []
    for A in coefs:
        G = A[1:].T @ A[1:]
        den = float((G**2).sum())
        vals.append(float(torch.trace(G)) ** 2 / den if den > 0 else 1.0)
    return sum(vals) / len(vals)


def _operator_scale(ops: tuple[torch.Tensor, torch.Tensor]) -> float:
    """Mean diagonal of ``Σ_f LᵀL`` (the Hessian of the commutativity term) per unknown of C."""
    Ox, Oy = ops
    kx, ky = Ox.shape[-1], Oy.shape[-1]
    # trace(LᵀL) = k_y‖X‖² + k_x‖Y‖² − 2 tr(X) tr(Y)
    tr = ky * (Ox**2).sum() + kx * (Oy**2).sum() - 2 * (Ox.diagonal(dim1=-2, dim2=-1).sum(-1) * Oy.diagonal(dim1=-2, dim2=-1).sum(-1)).sum()
    return max(float(tr) / (kx * ky), 1e-300)


def solve_fmap(
    coef_x: torch.Tensor,
    coef_y: torch.Tensor,
    evals_x: torch.Tensor,
    evals_y: torch.Tensor,
    *,
    w_desc: float = 1.0,
    w_lap: float = 1e-2,
    mask: str = "resolvent",
    w_dcomm: float = 0.0,
    dcomm_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
    w_orient: float = 0.0,
    orient_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
    w_points: float = 0.0,
    points: tuple[torch.Tensor, torch.Tensor] | None = None,
    normalize_weights: bool = True,
) -> torch.Tensor:
    """Exact minimiser ``C_xy`` of the classical energy (see module docstring).

    Args:
        coef_x, coef_y: ``[k_x, d]``, ``[k_y, d]`` (or batched ``[B, ·, d]``) spectral descriptors.
        evals_x, evals_y: ``[k_x]``, ``[k_y]`` (or ``[B, ·]``).
        dcomm_ops: ``(X, Y)`` with ``X`` ``[d', k_x, k_x]`` and ``Y`` ``[d', k_y, k_y]`` multiplicative
            operators (:func:`descriptor_commutativity_operators`).
        orient_ops: ``(O_x, O_y)`` orientation operators of the same shapes (:func:`orientation_operators`).
        w_points, points: pointwise constraints ``Σ_l ‖Φ_y[i_l] C − Φ_x[j_l]‖²`` for corresponding
            vertices ``(i_l, j_l)`` (landmarks), given as the basis rows ``(Φ_x[j] [L, k_x], Φ_y[i] [L, k_y])``:
            the delta function at ``j_l`` must pull back to the one at ``i_l``.
        normalize_weights: divide each term by the mean diagonal of its Hessian (its curvature per
            entry of C), so the weights are relative and independent of units, k and descriptor
            scale. With ``False`` the weights multiply the raw energies.

    Returns:
        ``C_xy`` ``[k_y, k_x]`` (``[B, k_y, k_x]`` for batched input).
    """
    batched = coef_x.dim() == 3
    if not batched:
        coef_x, coef_y, evals_x, evals_y = coef_x[None], coef_y[None], evals_x[None], evals_y[None]
    D = laplacian_mask(evals_x, evals_y, mask)
    kx, ky = coef_x.shape[1], coef_y.shape[1]
    terms = [(w, ops) for w, ops in ((w_dcomm, dcomm_ops), (w_orient, orient_ops)) if w > 0 and ops is not None]
    if normalize_weights:
        # Each weight is divided by the mean diagonal of its term's Hessian (curvature per entry of
        # C): I ⊗ AAᵀ for descriptors (constant mode left out, it carries no information), D for
        # the mask. Descriptor-driven terms are then multiplied by the effective number of
        # independent descriptors, so adding redundant descriptors does not shift the balance.
        p_eff = _effective_descriptors(coef_x[0], coef_y[0])
        w_desc = w_desc * p_eff / max(float((coef_x[:, 1:] ** 2).sum()) / (coef_x.shape[0] * kx), 1e-300)
        w_lap = w_lap / max(float(D.mean()), 1e-300)
        terms = [(w * p_eff / _operator_scale(ops), ops) for w, ops in terms]
    use_points = w_points > 0 and points is not None and points[0].shape[0] > 0
    if use_points and normalize_weights:
        # The Hessian (PᵀP) ⊗ I has mean diagonal ‖P‖²/k_y; one landmark weighs like one descriptor.
        w_points = w_points * points[1].shape[0] / max(float((points[1] ** 2).sum()) / ky, 1e-300)
    if not terms and not use_points:
        C = solve_rowwise(coef_x, coef_y, D, w_lap / max(w_desc, 1e-300))
        return C if batched else C[0]
    if coef_x.shape[0] != 1:
        raise ValueError("operator terms and pointwise constraints are solved one pair at a time")
    A, Bc = coef_x[0], coef_y[0]
    eye_y = torch.eye(ky, dtype=A.dtype, device=A.device)
    H = w_desc * torch.kron(eye_y, A @ A.T) + w_lap * torch.diag(D[0].reshape(-1))
    g = w_desc * (Bc @ A.T).reshape(-1)
    for w, (Ox, Oy) in terms:
        H = H + w * _commutator_normal(Ox, Oy)
    if use_points:
        # Σ_l ‖Cᵀ p_l − q_l‖² with vec_r(Cᵀp) = (pᵀ ⊗ I) vec_r(C): Hessian (PᵀP) ⊗ I, linear term vec_r(PᵀQ).
        Q, P = points[0].to(A.dtype), points[1].to(A.dtype)
        H = H + w_points * torch.kron(P.T @ P, torch.eye(kx, dtype=A.dtype, device=A.device))
        g = g + w_points * (P.T @ Q).reshape(-1)
    C = torch.linalg.solve(H, g).reshape(ky, kx)
    return C[None] if batched else C


def descriptor_commutativity_operators(descr: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Multiplicative operators ``Φᵀ M diag(f) Φ`` ``[d, k, k]`` for descriptors ``descr`` ``[n, d]``."""
    n, k = evecs.shape
    # One [d·k, n] × [n, k] product: 3.2 ms against the equivalent einsum's 7.7 ms at 5k × 20 × 20.
    weighted = (evecs[:, None, :] * (mass[:, None] * descr)[:, :, None]).reshape(n, -1)
    return (weighted.T @ evecs).reshape(descr.shape[1], k, k)


def orientation_operators(
    verts: np.ndarray, faces: np.ndarray, descr: torch.Tensor, evecs: torch.Tensor, reverse: bool = False,
    weights: np.ndarray | torch.Tensor | None = None,
) -> torch.Tensor:
    """Orientation operators ``[d, k, k]`` (Ren et al. 2018): ``g ↦ ⟨n × ∇f, ∇g⟩`` in the basis
    ``evecs`` ``[n, k]``, one per descriptor ``f`` of ``descr`` ``[n, d]``, in ``evecs``' dtype and device.

    For a descriptor ``f`` the operator rotates its gradient by 90° in the tangent plane, which
    flips sign under orientation reversal; commuting with it keeps a map orientation-preserving.
    ``reverse=True`` flips the normals (for matching to a mirrored shape). ``weights`` ``[n]``:
    ``Φᵀ M diag(w) ⟨n × ∇f, ∇Φ⟩`` instead, each face weighted by the mean of its corners' weights
    (a partial shape measures the term away from its cut, where descriptors are unreliable).
    Computed on the CPU in float64 by :func:`torchfmap.classical.orientation_operators`.
    """
    from ..classical import orientation_operators as on_arrays

    w = weights.detach().cpu().numpy() if isinstance(weights, torch.Tensor) else weights
    ops = on_arrays(verts, faces, descr.detach().cpu().numpy(), evecs.detach().cpu().numpy(), reverse=reverse, weights=w)
    return torch.as_tensor(ops, dtype=evecs.dtype, device=evecs.device)
