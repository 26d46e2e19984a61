"""Thin ``nn.Module`` wrappers of :mod:`torchfmap.nn.functional` (like ``torch.nn`` over ``torch.nn.functional``)."""
from __future__ import annotations

import math

import torch
from torch import nn

from . import functional as F

__all__ = ["SpectralProjection", "RegularizedFMap", "SoftPointMap"]


class SpectralProjection(nn.Module):
    """Per-vertex features ``[B, n, d]`` → coefficients ``Φᵀ M F`` ``[B, k, d]``."""

    def forward(self, feat: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        return F.spectral_projection(feat, evecs, mass)


class RegularizedFMap(nn.Module):
    """Closed-form regularised functional maps in both directions.

    Args:
        lam: weight of the Laplacian mask; mask: ``"resolvent"`` or ``"difference"``;
        bidirectional: also return ``C_yx``.
    """

    def __init__(self, lam: float = 1e-3, mask: str = "resolvent", bidirectional: bool = True):
        super().__init__()
        self.lam, self.mask, self.bidirectional = lam, mask, bidirectional

    def forward(self, coef_x, coef_y, evals_x, evals_y):
        if self.bidirectional:
            return F.regularized_fmap_pair(coef_x, coef_y, evals_x, evals_y, self.lam, self.mask)
        return F.regularized_fmap(coef_x, coef_y, evals_x, evals_y, self.lam, self.mask)


class SoftPointMap(nn.Module):
    """Soft point map from features with a learnable temperature (stored as ``log τ``).

    ``forward`` gives the dense ``Π_yx`` ``[B, n_y, n_x]``; :meth:`fmap` gives ``Φ_y⁺ Π_yx Φ_x``
    through the chunked path without materialising ``Π``.
    """

    def __init__(self, tau: float = 0.07, learn_tau: bool = True, sinkhorn_iters: int = 0, hard: bool = False, chunk: int = 1024):
        super().__init__()
        log_tau = torch.tensor(math.log(tau))
        self.log_tau = nn.Parameter(log_tau) if learn_tau else nn.Buffer(log_tau)
        self.sinkhorn_iters, self.hard, self.chunk = sinkhorn_iters, hard, chunk

    @property
    def tau(self) -> torch.Tensor:
        return self.log_tau.exp()

    def forward(self, feat_y, feat_x, mask_x=None, mask_y=None):
        return F.soft_pointmap(feat_y, feat_x, self.tau, sinkhorn_iters=self.sinkhorn_iters, hard=self.hard, mask_x=mask_x, mask_y=mask_y)

    def fmap(self, feat_y, feat_x, evecs_x, evecs_y, mass_y, mask_x=None, mask_y=None):
        return F.soft_fmap(feat_y, feat_x, evecs_x, evecs_y, mass_y, self.tau, chunk=self.chunk, mask_x=mask_x, mask_y=mask_y)
