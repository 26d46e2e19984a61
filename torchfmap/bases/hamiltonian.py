"""Hamiltonian bases (Choukroun, Shtern, Bronstein, Kimmel 2018): eigenfunctions of ``L + V``.

``W φ + M diag(v) φ = λ M φ`` with a non-negative potential ``v`` (units 1/area). A step potential
of height ``τ`` outside a region confines every mode with ``λ ≪ τ`` to the region: the
Schrödinger picture of a particle in a box. A zero potential gives the Laplacian eigenbasis.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..spectral import SpectralBasis
from ._common import (
    ShapeInput,
    as_prepared,
    check_k,
    on_core,
    region_indicator,
    to_basis,
    weyl_scale,
)

__all__ = ["hamiltonian_basis", "step_potential"]

#: Default step height, in units of Weyl's estimate of the k-th eigenvalue of the region
#: (``4π k / area(region)``): ten times it leaves the region's k lowest modes less than a percent
#: of their mass outside on the meshes tested.
STRENGTH_FACTOR = 10.0


def step_potential(indicator: np.ndarray, mass: np.ndarray, k: int, strength: float | None = None) -> np.ndarray:
    """``[n]`` potential, ``strength`` (units 1/area) outside the region ``indicator`` ``[n]`` (0/1)
    and 0 inside; ``None``: :data:`STRENGTH_FACTOR` × ``4π k / area(region)``."""
    if strength is None:
        strength = STRENGTH_FACTOR * weyl_scale(k, float(mass @ indicator))
    if not (np.isfinite(strength) and strength >= 0):
        raise ValueError(f"strength must be a non-negative number, got {strength}")
    return float(strength) * (1.0 - indicator)


def hamiltonian_basis(shape: ShapeInput, k: int, potential: Any = None, *, region: Any = None,
                      strength: float | None = None, dtype: torch.dtype | None = None,
                      device: torch.device | str | None = None, **prepare_kwargs: Any) -> SpectralBasis:
    """The ``k`` lowest eigenpairs of the Hamiltonian ``W + M diag(v)`` of the prepared shape.

    Args:
        shape: a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or file
            path (prepared with ``prepare_kwargs``: unit area, centred).
        k: number of eigenpairs.
        potential: ``[n]`` non-negative potential (units 1/area of the prepared shape), one value
            per vertex as given; or leave it out and give ``region``.
        region: boolean mask ``[n]`` or vertex indices: the potential is then the step
            ``strength · (1 − 1_region)`` (:func:`step_potential`), which localises the basis on the region.
        strength: step height (units 1/area), default ``10 · 4π k / area(region)``.

    Returns:
        :class:`~torchfmap.SpectralBasis`: ``evals`` ``[k]`` the Hamiltonian's eigenvalues (units
        1/area; the Laplacian's where ``v = 0``, and what the commutativity mask then compares:
        commutativity with ``L + V``), ``evecs`` ``[n, k]`` M-orthonormal, ``mass`` ``[n]``.
        Solved once and kept in the prepared shape's cache, keyed by the potential.
    """
    p = as_prepared(shape, prepare_kwargs)
    k = check_k(p, k)
    if (potential is None) == (region is None):
        raise ValueError("give exactly one of potential or region")
    if region is not None:
        v = step_potential(region_indicator(p, region), p.operators()[1], k, strength)
    else:
        if strength is not None:
            raise ValueError("strength applies to a region's step potential; scale the potential instead")
        v = on_core(p, potential, "potential")
    evals, evecs, mass = p.basis_arrays(k, potential=v)
    return to_basis(evals, evecs, mass, dtype, device)
