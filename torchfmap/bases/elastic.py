"""The elastic basis (Hartwig, Sassen, Azencot, Rumpf, Ben-Chen 2023) as a :class:`~torchfmap.SpectralBasis`:
the normal parts of a thin shell's softest vibration modes (:mod:`torchfmap.shell` says how), which
see creases and thin extremities where the Laplacian's eigenfunctions do not. Next to the Laplacian
eigenbasis they make the hybrid bases of Bastian et al. (2024).
"""
from __future__ import annotations

from typing import Any

import torch

from ..shell import BENDING_WEIGHT, shell_hessian, solve_elastic
from ..spectral import SpectralBasis
from ._common import ShapeInput, as_prepared, check_k, to_basis

__all__ = ["elastic_basis", "shell_hessian", "solve_elastic"]


def elastic_basis(shape: ShapeInput, k: int, *, bending: float = BENDING_WEIGHT, dtype: torch.dtype | None = None,
                  device: torch.device | str | None = None, **prepare_kwargs: Any) -> SpectralBasis:
    """``k`` elastic functions of the prepared shape (cached): the normal parts of the shell's
    ``k`` softest non-rigid modes (:func:`solve_elastic`).

    Args:
        shape: a mesh (:class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or
            path; prepared with ``prepare_kwargs``: unit area, centred). Point clouds have no shell.
        k: number of functions; bending: the bending weight (:func:`shell_hessian`).

    Returns:
        :class:`~torchfmap.SpectralBasis` with ``evals`` ``[k]`` (units 1/area), ``evecs`` ``[n, k]``
        M-orthonormal and ``mass`` ``[n]`` the lumped mass.
    """
    p = as_prepared(shape, prepare_kwargs)
    evals, evecs = p.elastic_arrays(check_k(p, k), bending)
    return to_basis(evals, evecs, p.operators()[1], dtype, device)
