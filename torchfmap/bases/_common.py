"""What every basis constructor shares: the prepared shape, regions on it, and the tensors out."""
from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from ..eigensolver import fix_signs  # noqa: F401  (the bases import it from here)
from ..prepared import PreparedShape, prepare
from ..shape import Shape
from ..spectral import SpectralBasis

ShapeInput = Shape | PreparedShape | str | os.PathLike


def as_prepared(shape: ShapeInput, prepare_kwargs: dict[str, Any] | None = None) -> PreparedShape:
    """The :class:`~torchfmap.prepared.PreparedShape` of ``shape`` (returned as is if prepared):
    every basis lives on its normalised (unit-area, centred) vertices, like the matcher's."""
    return prepare(shape, **(prepare_kwargs or {}))


def check_k(p: PreparedShape, k: int) -> int:
    """``k`` as an int after checking ``1 ≤ k ≤ n − 1``."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k must be an integer, got {k!r}")
    p.check_k(int(k))
    return int(k)


def region_indicator(p: PreparedShape, region: Any) -> np.ndarray:
    """``[n_verts]`` float64 0/1 indicator on the prepared shape of ``region``: a boolean mask or
    integer indices over the vertices as given (``p.n_original``)."""
    r = np.asarray(region)
    n = p.n_original
    if r.dtype == bool:
        if r.shape != (n,):
            raise ValueError(f"region mask must have shape [{n}] (one entry per vertex), got {list(r.shape)}")
        idx = np.flatnonzero(r)
    elif r.ndim == 1 and (r.size == 0 or np.issubdtype(r.dtype, np.integer)):
        idx = r.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"region index {int(idx[(idx < 0) | (idx >= n)][0])} is out of range for {p.label} "
                             f"({n} vertices, 0-based)")
    else:
        raise ValueError(f"region must be a boolean mask [{n}] or a 1-D array of vertex indices, "
                         f"got dtype {r.dtype} and shape {list(r.shape)}")
    u = np.zeros(p.n_verts)
    u[p.to_core[idx]] = 1.0
    if not u.any():
        raise ValueError(f"region is empty on {p.label}")
    if u.all():
        raise ValueError(f"region covers every vertex of {p.label}: nothing to localise away from")
    return u


def on_core(p: PreparedShape, values: Any, what: str) -> np.ndarray:
    """``[n_verts]`` float64 per-vertex ``values`` given on the vertices as given (``[n_original]``)
    or already on the prepared shape's (``[n_verts]``)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape == (p.n_verts,):
        return v
    if v.shape == (p.n_original,):
        return v[p.from_core]
    raise ValueError(f"{what} must have shape [{p.n_original}] (one value per vertex), got {list(v.shape)}")


def weyl_scale(k: int, area: float) -> float:
    """``4π k / area``: Weyl's estimate of the ``k``-th Laplacian eigenvalue on a surface of
    ``area`` (units 1/area), the natural size of a penalty that must dominate ``k`` modes."""
    return 4.0 * math.pi * k / area


def rayleigh_quotients(W: sp.spmatrix, evecs: np.ndarray) -> np.ndarray:
    """``[k]`` Dirichlet energies ``φᵀ W φ`` of M-normalised columns (units 1/area): the Laplacian's
    Rayleigh quotients, what each basis reports as ``evals`` where its functions are not
    Laplacian eigenfunctions."""
    return np.einsum("ij,ij->j", evecs, W @ evecs)


def mass_orthonormalize(F: np.ndarray, mass: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """``[n, r]`` M-orthonormal basis of the span of ``F`` ``[n, c]`` (``r ≤ c``: directions with
    singular value below ``rtol`` of the largest are dropped)."""
    d = np.sqrt(mass)[:, None]
    U, s, _ = np.linalg.svd(d * F, full_matrices=False)
    keep = s > rtol * max(float(s.max(initial=0.0)), np.finfo(np.float64).tiny)
    return U[:, keep] / d


def to_basis(evals: np.ndarray, evecs: np.ndarray, mass: np.ndarray, dtype: torch.dtype | None = None,
             device: torch.device | str | None = None) -> SpectralBasis:
    """A :class:`~torchfmap.SpectralBasis` of float64 arrays (``dtype`` default float64)."""
    to = {"dtype": dtype or torch.float64, "device": device}
    return SpectralBasis(torch.as_tensor(np.ascontiguousarray(evals), **to),
                         torch.as_tensor(np.ascontiguousarray(evecs), **to), torch.as_tensor(mass, **to))
