"""Shape differences (Rustamov et al. 2013): where and how a map distorts, and shape spaces built from them.

A functional map ``C_xy`` ``[k_y, k_x]`` from a base shape X to a shape Y (from the point map
``p2p_yx``, see the package docstring) gives two operators on X's spectral coefficients, both
``[k_x, k_x]`` (:mod:`torchfmap.fmap.algebra`):

- the **area-based** difference ``V = Cᵀ C``: ``⟨a, V b⟩ = ⟨F a, F b⟩_Y``, how the L² inner product
  changes. With the full basis and a point map it is the multiplication by the area ratio
  ``ρ = dA_Y / dA_X`` pulled back to X (see :func:`area_ratio`);
- the **conformal** difference ``R = Λ_x⁺ Cᵀ Λ_y C``: the same for the Dirichlet (H¹) inner product.
  It is blind to the constant mode (row 0 is zero) and to a uniform scaling of Y.

Both are ``I`` for an isometry; away from ``I`` their eigenvectors are the functions on X whose
norm the map changes most, so they point at the regions of largest distortion. Because every
difference of a collection lives on the base shape's basis, the differences of N shapes to one base
are comparable, and embed the collection in a shape space (:func:`shape_space`).
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from ..shape import Shape

__all__ = [
    "area_ratio",
    "difference_eigenpairs",
    "difference_features",
    "distortion_functions",
    "render_functions",
    "shape_space",
]

_REL_ZERO = 1e-10  # eigenvalues below this fraction of the largest count as the constant mode (as in algebra.py)


def _check_square(D: torch.Tensor, name: str = "difference") -> None:
    if D.dim() < 2 or D.shape[-1] != D.shape[-2]:
        raise ValueError(f"a shape {name} must be square [k, k], got {list(D.shape)}")
    if not D.is_floating_point():
        raise ValueError(f"a shape {name} must be floating point, got {D.dtype}")


def _nonconstant(evals_x: torch.Tensor, k: int) -> torch.Tensor:
    """``[k]`` bool: the modes of X with a non-zero eigenvalue (those the conformal difference sees)."""
    if evals_x.shape[-1] < k:
        raise ValueError(f"evals_x has {evals_x.shape[-1]} eigenvalues but the difference is {k} × {k}")
    ev = evals_x[..., :k]
    return ev > _REL_ZERO * ev.abs().max()


def _symmetric_conformal(R: torch.Tensor, evals_x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Λ^{1/2} R Λ^{-1/2}`` on the non-constant modes ``[..., k', k']``, the mask ``[k]``).

    ``R = Λ⁺ S`` with ``S = Cᵀ Λ_y C`` symmetric, so this similar matrix is ``Λ^{-1/2} S Λ^{-1/2}``:
    symmetric, same eigenvalues as ``R`` there, and Euclidean for the Dirichlet inner product.
    """
    if evals_x.dim() != 1:
        raise ValueError(f"evals_x must have shape [k], got {list(evals_x.shape)}")
    k = R.shape[-1]
    keep = _nonconstant(evals_x.to(R), k)
    sq = evals_x[:k][keep].to(R).sqrt()
    Rk = R[..., keep, :][..., :, keep]
    S = sq[:, None] * Rk / sq[None, :]
    return 0.5 * (S + S.transpose(-1, -2)), keep


def area_ratio(V: torch.Tensor, evecs_x: torch.Tensor) -> torch.Tensor:
    """The area ratio ``ρ = dA_Y / dA_X`` ``[n_x]`` on X, read from the area-based difference.

    ``V`` is the multiplication by ``ρ`` in the basis, so its first column holds the coefficients of
    ``ρ φ_0`` and ``ρ = (Φ V[:, 0]) / φ_0`` (``φ_0`` the constant eigenfunction): a low-pass
    estimate with ``k`` basis functions, exact for a constant ratio (``s²`` for a scaling by ``s``).

    Args:
        V: ``[k, k]`` area-based difference ``Cᵀ C`` on X's basis (``C = C_xy``).
        evecs_x: ``[n_x, ≥k]`` M-orthonormal eigenvectors of X, the first one constant.

    Returns:
        ``[n_x]`` unitless ratio (1: area kept; 2: twice the area on Y).
    """
    _check_square(V)
    k = V.shape[-1]
    if evecs_x.dim() != 2 or evecs_x.shape[1] < k:
        raise ValueError(f"evecs_x must be [n, ≥{k}], got {list(evecs_x.shape)}")
    phi0 = evecs_x[:, 0]
    spread = (phi0.max() - phi0.min()) / phi0.abs().max().clamp_min(torch.finfo(phi0.dtype).tiny)
    if spread > 1e-6:
        raise ValueError("the first eigenvector of X is not constant: pass the Laplace–Beltrami basis of a connected "
                         "shape")
    return (evecs_x[:, :k].to(V) @ V[..., :, 0]) / phi0.mean().to(V)


def difference_eigenpairs(D: torch.Tensor, *, evals_x: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues and eigenvectors of a shape difference, the most distorted first.

    Args:
        D: ``[k, k]`` area-based difference (symmetric), or conformal difference when ``evals_x`` is given.
        evals_x: ``[≥k]`` eigenvalues of X, for a conformal difference: its eigenproblem is then solved
            on the non-constant modes as ``Cᵀ Λ_y C u = μ Λ_x u`` (symmetric, real ``μ``).

    Returns:
        ``values`` ``[k']`` and ``coeffs`` ``[k, k']`` (each column of unit Euclidean norm: an
        L²-normalised function ``Φ u`` on X), ordered by ``|log μ|`` descending, i.e. the functions
        whose (area or Dirichlet) norm the map changes most first. ``k' = k``, or ``k − 1`` for a
        conformal difference (the constant mode's coefficient is 0).
    """
    _check_square(D)
    if D.dim() != 2:
        raise ValueError(f"difference_eigenpairs takes one difference [k, k], got {list(D.shape)}")
    if evals_x is None:
        vals, vecs = torch.linalg.eigh(0.5 * (D + D.T))
    else:
        S, keep = _symmetric_conformal(D, evals_x)
        vals, w = torch.linalg.eigh(S)
        u = w / evals_x[: D.shape[-1]][keep].to(D).sqrt()[:, None]  # back to coefficients on Φ
        vecs = torch.zeros(D.shape[-1], u.shape[1], dtype=D.dtype, device=D.device)
        vecs[keep] = u / u.norm(dim=0, keepdim=True)
    tiny = torch.finfo(vals.dtype).tiny
    order = torch.argsort(vals.clamp_min(tiny).log().abs(), descending=True)
    return vals[order], vecs[:, order]


def distortion_functions(
    D: torch.Tensor, evecs_x: torch.Tensor, n: int = 3, *, evals_x: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``n`` leading eigenfunctions of a shape difference on X: where the map distorts most.

    A value ``μ > 1`` means that the map enlarges (area difference) or stretches (conformal
    difference) the region where its function is concentrated; ``μ < 1`` that it shrinks it.

    Args:
        D: ``[k, k]`` difference; evecs_x: ``[n_x, ≥k]`` eigenvectors of X; n: how many functions.
        evals_x: ``[≥k]`` eigenvalues of X when ``D`` is a conformal difference.

    Returns:
        ``values`` ``[n]`` and ``functions`` ``[n_x, n]`` (unit L² norm on X; sign arbitrary).
    """
    vals, coeffs = difference_eigenpairs(D, evals_x=evals_x)
    if not 1 <= n <= vals.shape[0]:
        raise ValueError(f"n must be between 1 and {vals.shape[0]}, got {n}")
    k = D.shape[-1]
    return vals[:n], evecs_x[:, :k].to(D) @ coeffs[:, :n]


def difference_features(
    D: torch.Tensor, *, evals_x: torch.Tensor | None = None, log: bool = True
) -> torch.Tensor:
    """Vectors ``[B, f]`` whose Euclidean distances are the distances between differences ``[B, k, k]``.

    Each difference is made symmetric (a conformal one, with ``evals_x``, as ``Λ^{1/2} R Λ^{-1/2}`` on
    the non-constant modes), then taken to ``log D`` (``log=True``, the log-Euclidean metric of
    symmetric positive matrices: a map and its inverse land at opposite points, ``I`` at 0) or to
    ``D − I``; the upper triangle is kept with off-diagonal entries times √2, so that the feature
    distance is the Frobenius distance. Eigenvalues are clamped at ``1e-6`` before the logarithm
    (poor maps can make a truncated difference singular).

    Args:
        D: ``[B, k, k]`` (or ``[k, k]``) differences of the collection to one base shape.
        evals_x: ``[≥k]`` eigenvalues of the base shape, when ``D`` are conformal differences.
        log: the log-Euclidean features rather than ``D − I``.

    Returns:
        ``[B, f]`` with ``f = k(k+1)/2`` (or ``k'(k'+1)/2`` for conformal differences).
    """
    _check_square(D)
    D = D[None] if D.dim() == 2 else D
    if D.dim() != 3:
        raise ValueError(f"differences must be [B, k, k], got {list(D.shape)}")
    S = _symmetric_conformal(D, evals_x)[0] if evals_x is not None else 0.5 * (D + D.transpose(-1, -2))
    m = S.shape[-1]
    if log:
        vals, vecs = torch.linalg.eigh(S)
        S = (vecs * vals.clamp_min(1e-6).log()[:, None, :]) @ vecs.transpose(-1, -2)
    else:
        S = S - torch.eye(m, dtype=S.dtype, device=S.device)
    iu = torch.triu_indices(m, m, device=S.device)
    # Built in S's dtype: scalar arguments to torch.where would round √2 to float32.
    scale = torch.full(iu.shape[1:], 2.0**0.5, dtype=S.dtype, device=S.device)
    scale[iu[0] == iu[1]] = 1.0
    return S[:, iu[0], iu[1]] * scale


def shape_space(features: torch.Tensor, dim: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """PCA embedding of a collection: coordinates ``[B, dim]`` and the fraction of variance of each axis ``[dim]``.

    With the features of :func:`difference_features`, this is classical multidimensional scaling of
    the Frobenius (or log-Euclidean) distances between shape differences.

    Args:
        features: ``[B, f]`` one row per shape (e.g. :func:`difference_features`).
        dim: embedding dimension, ``1 ≤ dim ≤ min(B − 1, f)``.
    """
    if features.dim() != 2:
        raise ValueError(f"features must be [B, f], got {list(features.shape)}")
    B, f = features.shape
    if not 1 <= dim <= min(B - 1, f):
        raise ValueError(f"dim must be between 1 and {min(B - 1, f)} for {B} shapes of {f} features, got {dim}")
    X = features - features.mean(0)
    U, S, _ = torch.linalg.svd(X, full_matrices=False)
    total = S.square().sum().clamp_min(torch.finfo(S.dtype).tiny)
    return U[:, :dim] * S[:dim], S[:dim].square() / total


def render_functions(
    shape: Shape,
    functions: np.ndarray | torch.Tensor,
    path: str | os.PathLike,
    *,
    titles: Sequence[str] | None = None,
    title: str | None = None,
    symmetric: bool = True,
    cmap: str = "RdBu_r",
    up: str = "y",
    azimuths: Sequence[float] = (0.0,),
    dpi: int = 100,
    size: float = 3.2,
) -> None:
    """Write a PNG of per-vertex functions on a mesh: one column per function, one row per view.

    Args:
        shape: the mesh the functions live on (e.g. the base shape of a difference).
        functions: ``[n]`` or ``[n, m]`` values per vertex (e.g. :func:`distortion_functions`, or the
            log of :func:`area_ratio`).
        path: the PNG file to write.
        titles: ``m`` panel titles; title: a figure title.
        symmetric: colour scale centred on 0 (``[−max|f|, max|f|]``, for signed functions); else min–max.
        cmap: a matplotlib colormap name; up, azimuths: the camera (see :mod:`torchfmap.viz`), one
            row of panels per azimuth in degrees.
        dpi, size: resolution and panel height in inches.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from ..viz import _draw_mesh, _save, _view_rotation

    f = functions.detach().cpu().numpy() if isinstance(functions, torch.Tensor) else np.asarray(functions)
    f = f.astype(np.float64).reshape(f.shape[0], -1)
    if f.shape[0] != shape.n_verts:
        raise ValueError(f"the functions have {f.shape[0]} values but the shape has {shape.n_verts} vertices")
    if titles is not None and len(titles) != f.shape[1]:
        raise ValueError(f"got {len(titles)} titles for {f.shape[1]} functions")
    if not len(azimuths):
        raise ValueError("azimuths must name at least one view")
    colormap = colormaps[cmap]
    rows, cols = len(azimuths), f.shape[1]
    fig = Figure(figsize=(size * 0.8 * cols, size * rows + (0.5 if title else 0.2)), dpi=dpi)
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False))
    for r, az in enumerate(azimuths):
        cam = shape.verts @ _view_rotation(up, az).T
        cam = cam - 0.5 * (cam.min(0) + cam.max(0))
        half = 0.52 * max(float((cam[:, :2].max(0) - cam[:, :2].min(0)).max()), 1e-12)
        for c in range(cols):
            v = f[:, c]
            lo, hi = (-np.abs(v).max(), np.abs(v).max()) if symmetric else (v.min(), v.max())
            norm = Normalize(lo, hi if hi > lo else lo + 1.0)
            ax = axes[r, c]
            _draw_mesh(ax, cam, shape.faces, colormap(norm(v))[:, :3])
            ax.set_xlim(-half * 0.8, half * 0.8)
            ax.set_ylim(-half, half)
            ax.set_aspect("equal")
            ax.set_axis_off()
            if r == 0 and titles is not None:
                ax.set_title(titles[c], fontsize=8)
            if r == rows - 1:
                fig.colorbar(ScalarMappable(norm, colormap), ax=ax, orientation="horizontal", fraction=0.04, pad=0.01)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.04, top=0.9 if title else 0.95, wspace=0.02, hspace=0.05)
    _save(fig, path, dpi)
