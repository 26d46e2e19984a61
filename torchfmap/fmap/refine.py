"""Refinement of functional maps: spectral ICP and ZoomOut."""
from __future__ import annotations

import torch

from ..classical import FEATURE_REFINE_ITERS, FEATURE_REFINE_WEIGHT, feature_iterations, zoomout_iterations
from .convert import _check, adjoint_fmap_to_pointmap, fmap_to_pointmap, knn, pointmap_to_fmap

__all__ = ["icp_refine", "zoomout", "feature_refine"]


def icp_refine(C_xy: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor, n_iter: int = 10, tol: float = 1e-10) -> torch.Tensor:
    """Spectral ICP (Ovsjanikov et al. 2012): alternate nearest neighbours and orthogonal Procrustes.

    Args:
        C_xy: ``[k_y, k_x]`` initial map; evecs_x ``[n_x, ≥k_x]``; evecs_y ``[n_y, ≥k_y]``.

    Returns:
        The refined ``C_xy`` ``[k_y, k_x]`` (orthonormal rows or columns).
    """
    ky, kx = C_xy.shape
    phi_x, phi_y = evecs_x[:, :kx], evecs_y[:, :ky]
    C = C_xy
    for _ in range(n_iter):
        p2p = fmap_to_pointmap(C, phi_x, phi_y)
        # argmin over orthogonal C of ‖Φ_y C − Φ_x[p2p]‖: Procrustes on Φ_yᵀ Φ_x[p2p].
        U, _, Vh = torch.linalg.svd(phi_y.T @ phi_x[p2p], full_matrices=False)
        C_new = U @ Vh
        if torch.linalg.norm(C_new - C) <= tol * max(1.0, float(torch.linalg.norm(C))):
            return C_new
        C = C_new
    return C


def zoomout(
    C_xy: torch.Tensor,
    evecs_x: torch.Tensor,
    evecs_y: torch.Tensor,
    mass_y: torch.Tensor,
    k_final: int | None = None,
    step: int = 1,
    *,
    adjoint: bool = True,
    samples: tuple[torch.Tensor, torch.Tensor] | None = None,
    landmarks: tuple[torch.Tensor, torch.Tensor] | None = None,
    return_p2p: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """ZoomOut (Melzi et al. 2019): grow ``C`` from its size to ``k_final`` by ``step``, alternating
    point-map extraction and projection into the next larger bases.

    Args:
        C_xy: ``[k0_y, k0_x]`` initial map; evecs_x ``[n_x, K_x]``; evecs_y ``[n_y, K_y]``; mass_y ``[n_y]``.
        k_final: final size (default ``min(K_x, K_y)``); both sides grow together from their start.
        step: eigenfunctions added per iteration.
        adjoint: extract point maps with :func:`adjoint_fmap_to_pointmap` (robust to the
            non-orthogonal maps a descriptor solve gives) instead of :func:`fmap_to_pointmap`.
        samples: ``(idx_x, idx_y)`` vertex subsets on which the intermediate iterations run
            (sampled ZoomOut: the nearest-neighbour cost drops by ``n_x n_y / (s_x s_y)``; the
            projection then uses the least-squares pseudo-inverse of ``Φ_y`` on the samples). The
            final map is always extracted at full resolution.
        landmarks: ``(idx_x [L], idx_y [L])`` corresponding vertices kept through every iteration
            (``p2p_yx[idx_y] = idx_x``, and both are added to the samples).
        return_p2p: also return the final ``p2p_yx`` ``[n_y]`` (full resolution).

    Returns:
        ``C_xy`` ``[k_final, k_final]`` (and ``p2p_yx``).
    """
    kmax = min(evecs_x.shape[1], evecs_y.shape[1])
    k_final = kmax if k_final is None else k_final
    if k_final > kmax:
        raise ValueError(f"ZoomOut to k={k_final} needs that many basis functions; bases have {evecs_x.shape[1]} and {evecs_y.shape[1]}")
    convert = adjoint_fmap_to_pointmap if adjoint else fmap_to_pointmap
    fixed = fixed_s = None
    if landmarks is not None:
        fixed = (torch.as_tensor(landmarks[0], device=evecs_x.device).long(),
                 torch.as_tensor(landmarks[1], device=evecs_x.device).long())
        if fixed[0].shape != fixed[1].shape:
            raise ValueError(f"landmarks differ in number: {fixed[0].numel()} on X, {fixed[1].numel()} on Y")
    if samples is None:
        phi_x, phi_y, m_y = evecs_x, evecs_y, mass_y
        fixed_s = fixed
    else:
        sx, sy = samples
        if fixed is not None:
            # Landmarks join the samples, at the end of each set, so they can be held in place there.
            sx, sy = torch.cat([sx, fixed[0]]), torch.cat([sy, fixed[1]])
            L = fixed[0].numel()
            fixed_s = (torch.arange(sx.numel() - L, sx.numel(), device=sx.device),
                       torch.arange(sy.numel() - L, sy.numel(), device=sy.device))
        phi_x, phi_y, m_y = evecs_x[sx], evecs_y[sy], None

    C, p2p = zoomout_iterations(C_xy, (phi_x, phi_y, m_y, fixed_s), (evecs_x, evecs_y, mass_y, fixed), k_final, step,
                                convert, pointmap_to_fmap, resample=samples is not None)
    return (C, p2p) if return_p2p else C


def feature_refine(C_xy: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor, mass_y: torch.Tensor | None,
                   feat_x: torch.Tensor, feat_y: torch.Tensor, iters: int = FEATURE_REFINE_ITERS,
                   weight: float = FEATURE_REFINE_WEIGHT,
                   samples: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A network's map refined at its own size with the features it was solved from:
    ``(C_xy [k_y, k_x], p2p_yx [n_y])``; the torch twin of :func:`torchfmap.classical.feature_refine`
    (which says why and how), on the inputs' device.

    Args:
        C_xy: ``[k_y, k_x]``; evecs_x ``[n_x, ≥k_x]``; evecs_y ``[n_y, ≥k_y]``; mass_y ``[n_y]`` (``None``:
            the least-squares projection, for bases restricted to samples);
        feat_x, feat_y: ``[n_x, d]``, ``[n_y, d]``; iters: point-map extractions; weight: the
            features' RMS row norm relative to that of ``Φ_y[:, :k_y]``; samples: ``(idx_x, idx_y)``
            vertex subsets for all iterations but the last.
    """
    _check(C_xy, evecs_x, evecs_y)
    return feature_iterations(C_xy, evecs_x, evecs_y, mass_y, feat_x, feat_y, iters, weight, samples,
                              lambda q, r: knn(q, r)[1], pointmap_to_fmap, lambda parts: torch.cat(parts, 1))
