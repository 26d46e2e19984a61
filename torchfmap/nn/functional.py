"""Differentiable functional-map operations (pure functions, like ``torch.nn.functional``).

Batched: features ``[B, n, d]``, bases ``[B, n, k]``, masses ``[B, n]``. Shapes of different sizes
are padded to a common ``n`` with zero mass (padded vertices then drop out of every projection) and,
for soft maps, a boolean vertex mask ``[B, n]``.
"""
from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from ..fmap.solve import laplacian_mask, solve_rowwise

__all__ = [
    "spectral_projection", "regularized_fmap", "regularized_fmap_pair",
    "soft_pointmap", "soft_pointmap_apply", "soft_fmap", "pointmap_to_fmap_soft",
]


def spectral_projection(feat: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Spectral coefficients ``Φᵀ M F``: feat ``[B, n, d]``, evecs ``[B, n, k]``, mass ``[B, n]`` → ``[B, k, d]``."""
    if feat.shape[-2] != evecs.shape[-2] or mass.shape[-1] != evecs.shape[-2]:
        raise ValueError(
            f"vertex counts differ: features {feat.shape[-2]}, basis {evecs.shape[-2]}, mass {mass.shape[-1]}"
        )
    return evecs.transpose(-1, -2) @ (mass.unsqueeze(-1) * feat)


def regularized_fmap(
    coef_x: torch.Tensor,
    coef_y: torch.Tensor,
    evals_x: torch.Tensor,
    evals_y: torch.Tensor,
    lam: float | torch.Tensor,
    mask: str = "resolvent",
) -> torch.Tensor:
    """Regularised functional map (Donati et al. 2020; Cao et al. 2023): ``C_xy`` ``[B, k_y, k_x]``.

    Minimises ``‖C A − B‖² + λ Σ_ij D_ij C_ij²`` exactly: every row solves
    ``(A Aᵀ + λ diag(D_i)) c_i = A b_i``, all rows and batch items in one batched solve.

    Args:
        coef_x: ``A`` ``[B, k_x, d]``; coef_y: ``B`` ``[B, k_y, d]``; evals_x ``[B, k_x]``;
        evals_y ``[B, k_y]``; lam: regularisation weight; mask: ``"resolvent"`` or ``"difference"``.
    """
    return solve_rowwise(coef_x, coef_y, laplacian_mask(evals_x, evals_y, mask), lam)


def regularized_fmap_pair(
    coef_x: torch.Tensor, coef_y: torch.Tensor, evals_x: torch.Tensor, evals_y: torch.Tensor, lam: float | torch.Tensor, mask: str = "resolvent"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Both directions: ``(C_xy [B, k_y, k_x], C_yx [B, k_x, k_y])``."""
    return (
        regularized_fmap(coef_x, coef_y, evals_x, evals_y, lam, mask),
        regularized_fmap(coef_y, coef_x, evals_y, evals_x, lam, mask),
    )


def _logits(feat_y: torch.Tensor, feat_x: torch.Tensor, tau: float | torch.Tensor, mask_x: torch.Tensor | None) -> torch.Tensor:
    # Cosine similarity of normalised features: bounded logits make the temperature meaningful.
    logits = _scaled_features(feat_y, tau) @ torch.nn.functional.normalize(feat_x, dim=-1).transpose(-1, -2)
    if mask_x is not None:
        logits = logits.masked_fill(~mask_x[..., None, :], float("-inf"))
    return logits


def soft_pointmap(
    feat_y: torch.Tensor,
    feat_x: torch.Tensor,
    tau: float | torch.Tensor = 0.07,
    *,
    sinkhorn_iters: int = 0,
    hard: bool = False,
    mask_x: torch.Tensor | None = None,
    mask_y: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dense soft point map ``Π_yx`` ``[B, n_y, n_x]`` (rows sum to 1).

    Args:
        feat_y: ``[B, n_y, d]``; feat_x: ``[B, n_x, d]`` per-vertex features.
        tau: temperature on cosine similarities (dimensionless).
        sinkhorn_iters: log-domain Sinkhorn iterations towards a doubly-stochastic map (0: softmax).
        hard: straight-through one-hot of the row argmax (forward hard, backward soft).
        mask_x, mask_y: ``[B, n]`` booleans of real (unpadded) vertices.
    """
    logits = _logits(feat_y, feat_x, tau, mask_x)
    if sinkhorn_iters > 0:
        log_p = logits
        for _ in range(sinkhorn_iters):
            log_p = log_p - torch.logsumexp(log_p, dim=-1, keepdim=True)
            cols = log_p if mask_y is None else log_p.masked_fill(~mask_y[..., :, None], float("-inf"))
            if mask_x is not None:
                # A masked-out column of X is all −inf: its logsumexp would be −inf and its backward
                # NaN (even behind the clamp). Its normaliser is irrelevant (−inf − c = −inf): use 0s.
                cols = cols.masked_fill(~mask_x[..., None, :], 0.0)
            # A masked-out column has logsumexp −inf; clamping keeps −inf − (−inf) from making NaNs.
            log_p = log_p - torch.logsumexp(cols, dim=-2, keepdim=True).clamp_min(-1e30)
        P = torch.softmax(log_p, dim=-1)
    else:
        P = torch.softmax(logits, dim=-1)
    if mask_y is not None:
        P = P * mask_y[..., :, None]
    if hard:
        one_hot = torch.nn.functional.one_hot(P.argmax(-1), P.shape[-1]).to(P.dtype)
        P = one_hot + P - P.detach()
    return P


def _scaled_features(feat: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
    """Unit-norm rows divided by ``tau``. Dividing the ``[n, d]`` features rather than the
    ``[n_y, n_x]`` logits saves several full passes over the n² matrix (the division and, for a
    learnable temperature, its backward), which dominated the dense soft map's time."""
    return torch.nn.functional.normalize(feat, dim=-1) / tau


def _apply_chunk(fy: torch.Tensor, fx: torch.Tensor, f_x: torch.Tensor, mask_x: torch.Tensor | None) -> torch.Tensor:
    logits = fy @ fx.transpose(-1, -2)
    if mask_x is not None:
        logits = logits.masked_fill(~mask_x[..., None, :], float("-inf"))
    return torch.softmax(logits, dim=-1) @ f_x


def soft_pointmap_apply(
    feat_y: torch.Tensor,
    feat_x: torch.Tensor,
    f_x: torch.Tensor,
    tau: float | torch.Tensor = 0.07,
    *,
    chunk: int = 1024,
    mask_x: torch.Tensor | None = None,
    mask_y: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Π_yx f_x`` ``[B, n_y, c]`` for ``f_x`` ``[B, n_x, c]`` without materialising ``Π``.

    Rows of Y are processed ``chunk`` at a time and each chunk is recomputed in the backward pass
    (activation checkpointing), so forward and backward memory is ``O(chunk · n_x)`` instead of
    ``O(n_y · n_x)``: a 50k × 50k map fits in a few hundred MiB. Matches :func:`soft_pointmap`
    without Sinkhorn to rounding, masks included.

    Args:
        mask_x, mask_y: ``[B, n]`` booleans of real (unpadded) vertices, as in :func:`soft_pointmap`:
            padded columns get no mass, padded rows are zero.
    """
    fy = _scaled_features(feat_y, torch.as_tensor(tau, dtype=feat_y.dtype, device=feat_y.device))
    fx = torch.nn.functional.normalize(feat_x, dim=-1)
    # One chunk: checkpointing would only recompute the forward, the memory bound is the same.
    need_ckpt = fy.shape[-2] > chunk and torch.is_grad_enabled() and (fy.requires_grad or fx.requires_grad or f_x.requires_grad)
    outs = []
    for s in range(0, fy.shape[-2], chunk):
        part = fy[..., s : s + chunk, :]
        if need_ckpt:
            outs.append(checkpoint(_apply_chunk, part, fx, f_x, mask_x, use_reentrant=False))
        else:
            outs.append(_apply_chunk(part, fx, f_x, mask_x))
    out = torch.cat(outs, dim=-2)
    return out if mask_y is None else out * mask_y[..., :, None]


def pointmap_to_fmap_soft(P: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor, mass_y: torch.Tensor) -> torch.Tensor:
    """``C_xy = Φ_yᵀ M_y Π_yx Φ_x`` ``[B, k_y, k_x]`` from a dense soft map ``P`` ``[B, n_y, n_x]``."""
    return evecs_y.transpose(-1, -2) @ (mass_y.unsqueeze(-1) * (P @ evecs_x))


def soft_fmap(
    feat_y: torch.Tensor,
    feat_x: torch.Tensor,
    evecs_x: torch.Tensor,
    evecs_y: torch.Tensor,
    mass_y: torch.Tensor,
    tau: float | torch.Tensor = 0.07,
    *,
    chunk: int = 1024,
    mask_x: torch.Tensor | None = None,
    mask_y: torch.Tensor | None = None,
) -> torch.Tensor:
    """Functional map of the soft point map, ``Φ_y⁺ Π_yx Φ_x`` ``[B, k_y, k_x]``, memory-scalable
    (:func:`soft_pointmap_apply`; ``mask_x``, ``mask_y`` ``[B, n]`` for padded batches)."""
    pulled = soft_pointmap_apply(feat_y, feat_x, evecs_x, tau, chunk=chunk, mask_x=mask_x, mask_y=mask_y)
    return evecs_y.transpose(-1, -2) @ (mass_y.unsqueeze(-1) * pulled)
