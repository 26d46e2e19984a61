"""Map algebra and transfer of functions and labels."""
from __future__ import annotations

import torch

__all__ = [
    "compose", "invert", "transfer_function", "transfer_labels", "transfer_labels_p2p",
    "shape_difference_area", "shape_difference_conformal",
]


def compose(C_xy: torch.Tensor, C_yz: torch.Tensor) -> torch.Tensor:
    """``C_xz = C_yz C_xy`` ``[k_z, k_x]`` from ``C_xy`` ``[k_y, k_x]`` and ``C_yz`` ``[k_z, k_y]``."""
    if C_yz.shape[-1] != C_xy.shape[-2]:
        raise ValueError(f"cannot compose maps of sizes {list(C_xy.shape)} then {list(C_yz.shape)}")
    return C_yz @ C_xy


def invert(C_xy: torch.Tensor, orthogonal: bool = True) -> torch.Tensor:
    """``C_yx`` ``[k_x, k_y]``: the transpose (exact for isometries, ``C`` orthonormal) or the pseudo-inverse."""
    return C_xy.transpose(-1, -2) if orthogonal else torch.linalg.pinv(C_xy)


def transfer_function(f_x: torch.Tensor, C_xy: torch.Tensor, basis_x, basis_y) -> torch.Tensor:
    """Carry functions ``f_x`` ``[n_x]``/``[n_x, d]`` to Y through ``C_xy``: ``Φ_y C_xy Φ_x⁺ f_x``.

    ``basis_x``, ``basis_y``: :class:`torchfmap.SpectralBasis` (at least as many pairs as ``C``).
    """
    ky, kx = C_xy.shape
    a = basis_x.truncate(kx).project(f_x.to(basis_x.evecs.dtype))
    return basis_y.truncate(ky).reconstruct(C_xy @ a)


def transfer_labels(labels_x: torch.Tensor, C_xy: torch.Tensor, basis_x, basis_y, n_labels: int | None = None) -> torch.Tensor:
    """Segment labels ``[n_x]`` (int) to ``[n_y]``: each segment's indicator is carried by the map and
    every point of Y takes the segment of largest value."""
    n_labels = int(labels_x.max()) + 1 if n_labels is None else n_labels
    ind = torch.nn.functional.one_hot(labels_x.long(), n_labels).to(basis_x.evecs.dtype)
    return transfer_function(ind, C_xy, basis_x, basis_y).argmax(-1)


def transfer_labels_p2p(labels_x: torch.Tensor, p2p_yx: torch.Tensor) -> torch.Tensor:
    """Labels (or any per-vertex values) ``[n_x, ...]`` pulled back through ``p2p_yx`` ``[n_y]``."""
    return labels_x[p2p_yx]


def shape_difference_area(C_xy: torch.Tensor) -> torch.Tensor:
    """Area-based shape difference ``V = Cᵀ C`` ``[k_x, k_x]`` (Rustamov et al. 2013); ``I`` for area-preserving maps.

    ``C_xy`` ``[k_y, k_x]`` in bases orthonormal for each shape's mass (``pointmap_to_fmap`` with
    ``mass_y``); a uniform scaling of Y by ``s`` gives ``s² I``. Take ``k_y ≈ 2 k_x``: a square
    truncated map loses the energy of its last modes (``V``'s smallest eigenvalue 0.77 instead of 1.0
    on a locally inflated sphere), which blurs differences between shapes
    (:mod:`torchfmap.analysis.differences`).
    """
    return C_xy.transpose(-1, -2) @ C_xy


def shape_difference_conformal(C_xy: torch.Tensor, evals_x: torch.Tensor, evals_y: torch.Tensor) -> torch.Tensor:
    """Conformal shape difference ``R = Λ_x⁺ Cᵀ Λ_y C`` ``[k_x, k_x]``; ``I`` on the non-constant modes of conformal maps.

    ``evals_x`` ``[≥ k_x]``, ``evals_y`` ``[≥ k_y]``: the bases' eigenvalues (``Λ⁺`` zeroes the constant
    mode, so row 0 of ``R`` is 0); invariant under uniform scaling. ``k_y ≈ 2 k_x``, as for
    :func:`shape_difference_area`.
    """
    ky, kx = C_xy.shape[-2:]
    inv = torch.where(evals_x[..., :kx] > 1e-10 * evals_x[..., :kx].abs().max(), 1.0 / evals_x[..., :kx], torch.zeros_like(evals_x[..., :kx]))
    return inv[..., :, None] * (C_xy.transpose(-1, -2) @ (evals_y[..., :ky, None] * C_xy))
