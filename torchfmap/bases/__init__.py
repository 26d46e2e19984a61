"""Bases beyond the Laplace–Beltrami eigenbasis, each a drop-in :class:`~torchfmap.SpectralBasis`.

Every constructor takes a :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape`
or file path and a size ``k``, works on the prepared (unit-area, centred) shape like the matcher,
and returns ``evals`` ``[k]``, ``evecs`` ``[n, k]`` (M-orthonormal) and ``mass`` ``[n]``, so it
goes wherever a basis goes: projection, reconstruction, :func:`~torchfmap.fmap.solve_fmap` (its
Laplacian-commutativity mask reads ``evals``) and :func:`~torchfmap.fmap.zoomout` (which grows
through the columns in order). What ``evals`` are, per basis:

========================  =================================================================
``laplacian``             the Laplacian's eigenvalues
``hamiltonian``           the eigenvalues of ``L + V`` (:func:`hamiltonian_basis`)
``lmh``                   Dirichlet energies ``ψᵀWψ`` (:func:`localized_manifold_harmonics`)
``cmh``                   eigenvalues, then the coordinates' Rayleigh quotients (:func:`coordinate_manifold_harmonics`)
``cmm``                   Dirichlet energies ``ψᵀWψ`` (:func:`compressed_manifold_modes`)
``elastic``               the thin shell's vibration eigenvalues (:func:`elastic_basis`)
========================  =================================================================

    from torchfmap.bases import basis
    B = basis("a.off", "cmh", 100)          # or hamiltonian_basis(shape, 30, region=mask), ...
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..spectral import SpectralBasis
from ._common import ShapeInput, as_prepared, check_k
from .compressed import compressed_manifold_modes
from .coordinate import coordinate_manifold_harmonics
from .elastic import elastic_basis, shell_hessian
from .hamiltonian import hamiltonian_basis, step_potential
from .localized import localized_manifold_harmonics

__all__ = [
    "BASES",
    "basis",
    "compressed_manifold_modes",
    "coordinate_manifold_harmonics",
    "elastic_basis",
    "hamiltonian_basis",
    "laplacian_basis",
    "localized_manifold_harmonics",
    "shell_hessian",
    "step_potential",
]


def laplacian_basis(shape: ShapeInput, k: int, **opts: Any) -> SpectralBasis:
    """The ``k`` lowest Laplace–Beltrami eigenpairs of the prepared shape (cached), as
    :meth:`PreparedShape.basis <torchfmap.prepared.PreparedShape.basis>` gives them; ``opts``:
    ``dtype``, ``device``, ``mass`` and the prepare options."""
    at = {name: opts.pop(name) for name in ("dtype", "device", "mass") if name in opts}
    p = as_prepared(shape, opts)
    return p.basis(check_k(p, k), **at)


#: name → constructor ``f(shape, k, **opts) -> SpectralBasis``.
BASES: dict[str, Callable[..., SpectralBasis]] = {
    "laplacian": laplacian_basis,
    "hamiltonian": hamiltonian_basis,
    "lmh": localized_manifold_harmonics,
    "cmh": coordinate_manifold_harmonics,
    "cmm": compressed_manifold_modes,
    "elastic": elastic_basis,
}


def basis(shape: ShapeInput, name: str, k: int, **opts: Any) -> SpectralBasis:
    """The basis ``name`` (a key of :data:`BASES`) of ``shape`` with ``k`` functions; ``opts`` go
    to its constructor (``region=`` for ``hamiltonian`` and ``lmh``, ``mu=`` for ``cmm``, ...)."""
    if name not in BASES:
        raise ValueError(f"unknown basis {name!r} (expected one of {', '.join(BASES)})")
    return BASES[name](shape, k, **opts)
