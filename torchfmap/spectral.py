"""Spectral bases of shapes: the Laplace–Beltrami eigenbasis and its modified variants.

A :class:`SpectralBasis` holds ``evals`` ``[k]`` (ascending, units 1/area), ``evecs`` ``[n, k]``
(M-orthonormal: ``Φᵀ M Φ = I``) and ``mass`` ``[n]`` (lumped mass, units area) as torch tensors.
Bases are solved and cached by :mod:`torchfmap.prepared` (:func:`~torchfmap.compute_basis`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["SpectralBasis", "project", "reconstruct"]


@dataclass
class SpectralBasis:
    """Eigenbasis of a shape.

    Attributes:
        evals: ``[k]`` eigenvalues, ascending, first ≈ 0 for a closed connected surface.
        evecs: ``[n, k]`` eigenvectors, ``evecsᵀ diag(mass) evecs = I``.
        mass: ``[n]`` lumped vertex areas (for a FEM mass basis, its row sums).
    """

    evals: torch.Tensor
    evecs: torch.Tensor
    mass: torch.Tensor

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def n(self) -> int:
        return int(self.evecs.shape[0])

    def truncate(self, k: int) -> "SpectralBasis":
        """The first ``k`` pairs (no recomputation)."""
        if k > self.k:
            raise ValueError(f"cannot truncate a basis of {self.k} eigenpairs to {k}")
        return SpectralBasis(self.evals[:k], self.evecs[:, :k], self.mass)

    def to(self, *args, **kwargs) -> "SpectralBasis":
        """Move/cast like :meth:`torch.Tensor.to` (e.g. ``basis.to(torch.float32)``, ``basis.to('cuda')``)."""
        return SpectralBasis(self.evals.to(*args, **kwargs), self.evecs.to(*args, **kwargs), self.mass.to(*args, **kwargs))

    def project(self, f: torch.Tensor) -> torch.Tensor:
        """Coefficients ``Φᵀ M f``: ``f`` ``[n]`` or ``[n, d]`` → ``[k]`` or ``[k, d]``."""
        return project(f, self.evecs, self.mass)

    def reconstruct(self, a: torch.Tensor) -> torch.Tensor:
        """Functions ``Φ a``: ``a`` ``[k]`` or ``[k, d]`` → ``[n]`` or ``[n, d]``."""
        return reconstruct(a, self.evecs)


def project(f: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Spectral coefficients ``Φᵀ M f`` of ``f`` ``[n]``/``[n, d]`` on ``evecs`` ``[n, k]``, ``mass`` ``[n]``."""
    if f.shape[0] != evecs.shape[0]:
        raise ValueError(f"function has {f.shape[0]} values but the basis has {evecs.shape[0]} vertices")
    if f.dim() == 1:
        return evecs.T @ (mass * f)
    return evecs.T @ (mass[:, None] * f)


def reconstruct(a: torch.Tensor, evecs: torch.Tensor) -> torch.Tensor:
    """Functions ``Φ a`` from coefficients ``a`` ``[k]``/``[k, d]`` on ``evecs`` ``[n, k]``."""
    if a.shape[0] != evecs.shape[1]:
        raise ValueError(f"{a.shape[0]} coefficients but the basis has {evecs.shape[1]} functions")
    return evecs @ a
