"""Spectral bases of shapes: the Laplace–Beltrami eigenbasis and its modified variants.

A :class:`SpectralBasis` holds ``evals`` ``[k]`` (ascending, units 1/area), ``evecs`` ``[n, k]``
(M-orthonormal: ``Φᵀ M Φ = I``) and ``mass`` ``[n]`` (lumped mass, units area) as torch tensors.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from .cache import cache_key, load_entry, save_entry
from .eigensolver import can_fork, eigsh_smallest, forked, single_threaded_blas
from .operators import laplacian_and_mass
from .shape import Shape

__all__ = ["SpectralBasis", "compute_basis", "compute_bases", "project", "reconstruct"]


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


def _solve(shape: Shape, k: int, laplacian: str, mass: str, potential: np.ndarray | None,
           workers: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    W, M = laplacian_and_mass(shape, laplacian=laplacian, mass=mass)
    if k >= shape.n_verts:
        raise ValueError(f"k={k} eigenpairs requested but {shape._label()} has only {shape.n_verts} vertices (k ≤ n − 1)")
    if potential is not None:
        # Hamiltonian basis (Choukroun et al. 2018): W + M diag(v), localising the basis where v is small.
        Mdiag = M if isinstance(M, np.ndarray) else np.asarray(M.sum(1)).ravel()
        W = (W + sp.diags(Mdiag * potential)).tocsr()
    # A potential lifts the spectrum off Weyl's law, which shares the work between spectrum slices: one slice.
    workers = 1 if potential is not None else workers
    evals, evecs = eigsh_smallest(W, M, k, workers=workers)
    lumped = M if isinstance(M, np.ndarray) else np.asarray(M.sum(1)).ravel()
    return evals, evecs, lumped


def compute_basis(
    shape: Shape,
    k: int,
    *,
    laplacian: str = "cotan",
    mass: str = "lumped",
    potential: np.ndarray | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> SpectralBasis:
    """The ``k`` lowest eigenpairs of ``W φ = λ M φ`` on ``shape`` as it is (no rescaling).

    Args:
        shape: a mesh or point cloud.
        k: number of eigenpairs (``k ≤ n − 1``).
        laplacian: ``"cotan"`` or ``"robust"`` (see :func:`torchfmap.operators.laplacian_and_mass`).
        mass: ``"lumped"`` (barycentric, default) or ``"fem"``.
        potential: optional ``[n]`` non-negative potential for a Hamiltonian basis ``W + M diag(v)``.
        dtype, device: of the returned tensors (computed in float64 regardless).
        cache: read/write the disk cache (:mod:`torchfmap.cache`). A cached basis with more
            eigenpairs is truncated instead of recomputed.
        cache_dir: cache directory override.

    Returns:
        :class:`SpectralBasis` with ``evals`` ``[k]``, ``evecs`` ``[n, k]``, ``mass`` ``[n]``.
    """
    key = _basis_key(shape, laplacian, mass, potential)
    arrays = _cached(key, k, cache_dir) if cache else None
    if arrays is None:
        arrays = _solve(shape, k, laplacian, mass, potential)
        if cache:
            _store(key, arrays, cache_dir)
    return _to_basis(arrays, dtype, device)


def compute_bases(
    shapes: Sequence[Shape],
    k: int,
    *,
    laplacian: str = "cotan",
    mass: str = "lumped",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> list[SpectralBasis]:
    """:func:`compute_basis` of each shape, the same results, two shapes at a time where possible.

    Where two or more bases have to be computed and :func:`torchfmap.eigensolver.can_fork` allows
    it, each pair is solved at once, one in a forked child process, one BLAS thread each (on two
    cores this beats two bases one after the other, each split in two spectrum slices, since
    slices cost extra solves). A shape given twice is solved once.

    Args:
        shapes: meshes or point clouds; k: eigenpairs per shape (``k ≤ n − 1`` for each).
        laplacian, mass, dtype, device, cache, cache_dir: as for :func:`compute_basis`.

    Returns:
        one :class:`SpectralBasis` per shape, in order.
    """
    keys = [_basis_key(s, laplacian, mass, None) for s in shapes]
    shape_of = dict(zip(keys, shapes))  # one shape per distinct key: a repeated shape is solved once
    arrays = {key: _cached(key, k, cache_dir) if cache else None for key in shape_of}
    todo = [key for key, a in arrays.items() if a is None]
    while todo:
        a = todo.pop(0)
        if todo and can_fork():
            b = todo.pop(0)
            with single_threaded_blas(), forked(_solve, shape_of[b], k, laplacian, mass, None, 1) as other:
                arrays[a] = _solve(shape_of[a], k, laplacian, mass, None, 1)
                arrays[b] = other()
            if isinstance(arrays[b], Exception):
                raise arrays[b]
            if arrays[b] is None:  # the child died: solve here
                arrays[b] = _solve(shape_of[b], k, laplacian, mass, None)
            done = (a, b)
        else:
            arrays[a] = _solve(shape_of[a], k, laplacian, mass, None)
            done = (a,)
        if cache:
            for key in done:
                _store(key, arrays[key], cache_dir)
    return [_to_basis(arrays[key], dtype, device) for key in keys]


def _basis_key(shape: Shape, laplacian: str, mass: str, potential: np.ndarray | None) -> str:
    params = {"laplacian": laplacian, "mass": mass}
    if potential is not None:
        potential = np.asarray(potential, dtype=np.float64)
        if potential.shape != (shape.n_verts,):
            raise ValueError(f"potential must have shape [{shape.n_verts}], got {list(potential.shape)}")
        if not np.all(np.isfinite(potential)):
            raise ValueError(f"potential for {shape._label()} has {int(np.sum(~np.isfinite(potential)))} non-finite values")
        if potential.min() < 0:
            # W + M diag(v) would not be positive semi-definite: the solver's shift assumes it is.
            raise ValueError(f"potential for {shape._label()} must be non-negative, its minimum is {potential.min():.4g}")
        params["potential"] = __import__("hashlib").sha256(potential.tobytes()).hexdigest()
    return cache_key("basis", shape.verts, shape.faces, params)


def _cached(key: str, k: int, cache_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A cached basis with at least ``k`` pairs, truncated to ``k``, or ``None``."""
    entry = load_entry(key, cache_dir)
    if entry is None or entry["evals"].shape[0] < k:
        return None
    return entry["evals"][:k], entry["evecs"][:, :k], entry["mass"]


def _store(key: str, arrays: tuple[np.ndarray, np.ndarray, np.ndarray], cache_dir) -> None:
    evals, evecs, lumped = arrays
    save_entry(key, {"evals": evals, "evecs": evecs, "mass": lumped}, cache_dir)


def _to_basis(arrays: tuple[np.ndarray, np.ndarray, np.ndarray], dtype: torch.dtype, device) -> SpectralBasis:
    to = dict(dtype=dtype, device=device)
    evals, evecs, lumped = arrays
    return SpectralBasis(torch.as_tensor(evals, **to), torch.as_tensor(evecs, **to), torch.as_tensor(lumped, **to))
