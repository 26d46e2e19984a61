"""Unsupervised functional-map losses (SURFMNet, Deep Shells, ULRSSM families).

Every loss takes batched maps ``C`` ``[B, k_y, k_x]`` and returns a scalar (``reduction="mean"``
over the batch, ``"sum"``) or ``[B]`` (``"none"``). Squared Frobenius norms throughout.
"""
from __future__ import annotations

import torch

__all__ = [
    "orthogonality_loss", "partial_orthogonality_loss", "laplacian_commutativity_loss", "bijectivity_loss",
    "descriptor_commutativity_loss", "coupling_loss", "dirichlet_loss", "FMapLoss",
]


def _reduce(x: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "mean":
        return x.mean()
    if reduction == "sum":
        return x.sum()
    if reduction == "none":
        return x
    raise ValueError(f"unknown reduction {reduction!r} (expected 'mean', 'sum' or 'none')")


def _sqnorm(x: torch.Tensor) -> torch.Tensor:
    return (x**2).flatten(-2).sum(-1)


def orthogonality_loss(C: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """``‖CᵀC − I‖²``: zero iff the map preserves the L² inner product (area-preserving)."""
    eye = torch.eye(C.shape[-1], dtype=C.dtype, device=C.device)
    return _reduce(_sqnorm(C.transpose(-1, -2) @ C - eye), reduction)


def partial_orthogonality_loss(C: torch.Tensor, rank: int | torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """``‖C Cᵀ − diag(1, …, 1, 0, …, 0)‖²`` (``rank`` ones) for a map ``C`` ``[B, k_p, k_f]`` from a
    full shape's functions to a part's (Rodolà et al. 2017): the part's first ``rank``
    eigenfunctions have counterparts among the full shape's first ``k_f``, the others do not
    (with ``rank ≈ k_f · area(part)/area(full)``, Weyl's law,
    :func:`torchfmap.fmap.partial.estimate_rank`). ``rank``: an int or ``[B]``."""
    k_p = C.shape[-2]
    r = torch.as_tensor(rank, device=C.device).reshape(-1, 1)
    target = torch.diag_embed((torch.arange(k_p, device=C.device)[None, :] < r).to(C.dtype))
    return _reduce(_sqnorm(C @ C.transpose(-1, -2) - target), reduction)


def laplacian_commutativity_loss(C: torch.Tensor, evals_x: torch.Tensor, evals_y: torch.Tensor, reduction: str = "mean",
                                 mask: str = "difference") -> torch.Tensor:
    """``Σ_ij D_ij C_ij²`` for ``C`` ``[B, k_y, k_x]``, each side with its own eigenvalues (so
    rectangular maps are handled correctly); zero for isometries.

    ``mask="difference"``: ``D_ij = (λ^y_i − λ^x_j)²``, exactly ``‖C Λ_x − Λ_y C‖²``, in units
    1/area² (about 10⁶ times the other losses at k = 128 on unit-area shapes, so its weight must
    be small). ``mask="resolvent"``: the resolvent mask of Ren et al. 2019 on eigenvalues normalised
    by the largest (:func:`torchfmap.fmap.solve.laplacian_mask`): dimensionless, in ``[0, 2]``, the
    penalty the regularised solve itself uses.

    Args:
        evals_x: ``[B, ≥k_x]``, evals_y: ``[B, ≥k_y]`` (units 1/area: normalise shapes to unit area
            to make weights comparable).
    """
    from ..fmap.solve import laplacian_mask

    ky, kx = C.shape[-2:]
    return _reduce(((C**2) * laplacian_mask(evals_x[..., :kx], evals_y[..., :ky], mask)).flatten(-2).sum(-1), reduction)


def bijectivity_loss(C_xy: torch.Tensor, C_yx: torch.Tensor, reduction: str = "mean", both: bool = True) -> torch.Tensor:
    """``‖C_yx C_xy − I‖²`` (+ ``‖C_xy C_yx − I‖²`` if ``both``): the two maps invert each other."""
    eye_x = torch.eye(C_xy.shape[-1], dtype=C_xy.dtype, device=C_xy.device)
    loss = _sqnorm(C_yx @ C_xy - eye_x)
    if both:
        eye_y = torch.eye(C_xy.shape[-2], dtype=C_xy.dtype, device=C_xy.device)
        loss = loss + _sqnorm(C_xy @ C_yx - eye_y)
    return _reduce(loss, reduction)


def descriptor_commutativity_loss(C: torch.Tensor, ops_x: torch.Tensor, ops_y: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """``Σ_f ‖C X_f − Y_f C‖²`` with multiplicative operators ``ops_x`` ``[B, F, k_x, k_x]``, ``ops_y`` ``[B, F, k_y, k_y]``."""
    Cf = C.unsqueeze(1)
    return _reduce(((Cf @ ops_x - ops_y @ Cf) ** 2).flatten(1).sum(-1), reduction)


def coupling_loss(C_xy: torch.Tensor, C_soft: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """``‖C_xy − Φ_y⁺ Π_yx Φ_x‖²``: the functional map agrees with the soft point map's (Cao et al. 2023)."""
    return _reduce(_sqnorm(C_xy - C_soft), reduction)


def dirichlet_loss(pulled: torch.Tensor, stiffness_y: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Dirichlet energy ``tr(Fᵀ W_y F)`` of ``F = Π_yx X`` ``[B, n_y, c]`` (e.g. the pulled-back
    coordinates of X): small for smooth maps. ``stiffness_y``: ``[n_y, n_y]`` (sparse or dense) or a
    list of B of them."""
    mats = stiffness_y if isinstance(stiffness_y, (list, tuple)) else [stiffness_y] * pulled.shape[0]
    energies = torch.stack([(pulled[b] * (mats[b] @ pulled[b])).sum() for b in range(pulled.shape[0])])
    return _reduce(energies, reduction)


class FMapLoss(torch.nn.Module):
    """Weighted sum of the unsupervised losses; returns ``(total, {name: value})``.

    Weights of zero skip a term; ``lap_mask``: the form of the Laplacian term
    (:func:`laplacian_commutativity_loss`); ``w_partial_orth``: the weight of
    :func:`partial_orthogonality_loss` in :meth:`partial`. Expected keyword inputs: ``C_xy``, ``C_yx``, ``evals_x``,
    ``evals_y`` and, for coupling, ``C_soft_xy`` / ``C_soft_yx``; for the refinement term
    (``w_refine``), ``C_ref_xy`` / ``C_ref_yx``: targets without gradient, the network's maps
    refined with its own features or a teacher's (:meth:`torchfmap.nn.FMapNet.refined_fmaps`),
    read like the coupling.
    """

    def __init__(self, w_bij: float = 1.0, w_orth: float = 1.0, w_lap: float = 0.0, w_couple: float = 1.0,
                 lap_mask: str = "difference", w_partial_orth: float = 1.0, w_refine: float = 0.0):
        super().__init__()
        self.weights = {"bij": w_bij, "orth": w_orth, "lap": w_lap, "couple": w_couple, "partial_orth": w_partial_orth,
                        "refine": w_refine}
        self.lap_mask = lap_mask

    def forward(self, C_xy, C_yx, evals_x=None, evals_y=None, C_soft_xy=None, C_soft_yx=None, C_ref_xy=None,
                C_ref_yx=None):
        terms: dict[str, torch.Tensor] = {}
        w = self.weights
        if w["bij"]:
            terms["bij"] = bijectivity_loss(C_xy, C_yx)
        if w["orth"]:
            terms["orth"] = orthogonality_loss(C_xy) + orthogonality_loss(C_yx)
        if w["lap"]:
            terms["lap"] = (laplacian_commutativity_loss(C_xy, evals_x, evals_y, mask=self.lap_mask)
                            + laplacian_commutativity_loss(C_yx, evals_y, evals_x, mask=self.lap_mask))
        if w["couple"] and C_soft_xy is not None:
            terms["couple"] = coupling_loss(C_xy, C_soft_xy) + (coupling_loss(C_yx, C_soft_yx) if C_soft_yx is not None else 0.0)
        if w["refine"] and C_ref_xy is not None:
            terms["refine"] = coupling_loss(C_xy, C_ref_xy.detach()) + coupling_loss(C_yx, C_ref_yx.detach())
        return self._total(terms, C_xy)

    def partial(self, C_xy, rank, C_soft_xy=None):
        """The loss of a pair whose ``y`` is a part of a full ``x``: only what stays true for a part,
        :func:`partial_orthogonality_loss` of ``C_xy`` ``[B, k_p, k_f]`` and the coupling of
        ``C_xy`` with the part → full soft map (bijectivity, and the map from the part's
        functions, have no meaning there); returns ``(total, {name: value})``."""
        terms = {}
        if self.weights["partial_orth"]:
            terms["partial_orth"] = partial_orthogonality_loss(C_xy, rank)
        if self.weights["couple"] and C_soft_xy is not None:
            terms["couple"] = coupling_loss(C_xy, C_soft_xy)
        return self._total(terms, C_xy)

    def _total(self, terms: dict[str, torch.Tensor], like: torch.Tensor):
        total = sum((self.weights[k] * v for k, v in terms.items()), like.new_zeros(()))
        return total, {k: v.detach() for k, v in terms.items()}
