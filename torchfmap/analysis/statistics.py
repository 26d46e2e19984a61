"""Statistics of shapes in correspondence: Procrustes alignment, PCA shape models, samples along modes.

A collection in correspondence is a tensor ``verts`` ``[B, n, 3]``: row ``j`` of every shape is the
same point (bring shapes there with :func:`to_template`). Per-vertex ``weights`` ``[n]`` (for
example vertex areas, so that densely sampled regions do not dominate) enter every sum; they are
normalised to sum to 1, so the *size* of a shape, ``√(Σ_j w_j |x_j − c|²)`` with ``c`` its weighted
centroid, is its RMS distance to the centroid (in the units of ``verts``).

Functions take torch tensors or numpy arrays and answer in the same kind (numpy in, numpy out),
keeping the input's dtype and device.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..align import kabsch, kabsch_rotation
from ..points import as_tensor, back, check_points, normalised_weights

if TYPE_CHECKING:
    from ..shape import Shape

__all__ = [
    "generalized_procrustes",
    "pca",
    "pca_coefficients",
    "procrustes",
    "render_modes",
    "sample_mode",
    "to_template",
]


def _centre(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x`` ``[..., n, 3]`` minus its weighted centroid."""
    return x - (w[:, None] * x).sum(-2, keepdim=True)


def _size(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``[...]`` weighted RMS radius of centred ``x`` ``[..., n, 3]``."""
    return (w[:, None] * x * x).sum((-2, -1)).sqrt()


def _rotations(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations ``R`` ``[..., 3, 3]`` (det +1) minimising ``Σ_j w_j |R x_j − y_j|²`` for centred
    ``x``, ``y`` ``[..., n, 3]``, and the maximised correlation ``Σ_j w_j y_jᵀ R x_j`` (for the scale):
    :func:`torchfmap.align.kabsch_rotation`, the package's one Kabsch step."""
    return kabsch_rotation(x, y, w)


def procrustes(
    source: Any, target: Any, *, scale: bool = True, weights: Any = None
) -> tuple[Any, Any, Any]:
    """The similarity (or rigid motion) that best carries ``source`` onto ``target`` in weighted least squares.

    Minimises ``Σ_j w_j |s R x_j + t − y_j|²`` over rotations ``R`` (det +1, never a reflection),
    ``s > 0`` (``1`` when ``scale=False``) and ``t``: :func:`torchfmap.align.kabsch`, returned in
    this module's order.

    Args:
        source, target: ``[n, 3]`` points in correspondence (row ``j`` of each is the same point).
        scale: also fit a uniform scale.
        weights: ``[n]`` non-negative per-point weights (default uniform).

    Returns:
        ``(R [3, 3], s [], t [3])``; apply as ``s * source @ R.T + t``.
    """
    x, np_dtype = as_tensor(source, "source")
    y, _ = as_tensor(target, "target")
    y = y.to(dtype=x.dtype, device=x.device)
    check_points(x, "source", batched=False)
    check_points(y, "target", batched=False)
    if x.shape != y.shape:
        raise ValueError(f"source and target must have the same shape, got {list(x.shape)} and {list(y.shape)}")
    w = normalised_weights(weights, x.shape[0], x)
    R, t, s = kabsch(x, y, scale=True, weights=w) if scale else (*kabsch(x, y, weights=w), None)
    if s is None:
        s = torch.ones((), dtype=x.dtype, device=x.device)
    return back(R, np_dtype), back(s, np_dtype), back(t, np_dtype)


def generalized_procrustes(
    verts: Any,
    *,
    scale: bool = True,
    weights: Any = None,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> tuple[Any, Any]:
    """Generalised Procrustes analysis: align a collection to its own mean shape.

    Every shape is centred (weighted centroid at the origin) and rotated (det +1) onto the current
    mean, which is then re-estimated as the average of the aligned shapes, until the mean
    moves less than ``tol`` relative to its size (Gower 1975).

    With ``scale=True`` (default, classical GPA: shape is what remains after removing translation,
    rotation and scale) each shape is first brought to unit size, then scaled by its full Procrustes
    fit to the mean at each step; the returned mean has **unit size** (RMS distance 1 from its
    centroid, weighted by ``weights``): the Procrustes mean of Kendall's shape space, up to how
    distances are measured. With ``scale=False`` shapes keep their sizes (only translation and
    rotation are removed) and the mean is in the units of ``verts``.

    With scale removal, each aligned shape is its unit-size version times its full Procrustes scale
    ``β_i = cos ρ_i ≤ 1`` (``ρ_i`` the Procrustes distance to the mean), as in classical GPA.

    The iteration starts from the first shape, so the result is oriented (nearly) like it.

    Args:
        verts: ``[B, n, 3]`` shapes in correspondence, ``B ≥ 2`` (torch tensor or numpy array).
        scale: remove scale as well as position and orientation.
        weights: ``[n]`` non-negative per-vertex weights (default uniform).
        tol: convergence tolerance on the relative change of the mean (RMS over vertices).
        max_iter: maximum number of alignment rounds.

    Returns:
        ``(aligned [B, n, 3], mean [n, 3])``, same kind, dtype and device as ``verts``.
    """
    x, np_dtype = as_tensor(verts, "verts")
    check_points(x, "verts", batched=True)
    if x.shape[0] < 2:
        raise ValueError(f"generalized_procrustes needs at least 2 shapes, got {x.shape[0]}")
    if max_iter < 1 or not tol > 0:
        raise ValueError(f"max_iter must be at least 1 and tol positive, got {max_iter} and {tol}")
    w = normalised_weights(weights, x.shape[1], x[0])
    x = _centre(x, w)
    size = _size(x, w)
    if (size <= torch.finfo(x.dtype).eps * x.abs().amax((-2, -1)).clamp_min(1)).any():
        raise ValueError("a shape of the collection has all its (weighted) points at one place")
    if scale:
        x = x / size[:, None, None]
    mean = x[0]
    aligned = x
    for _ in range(max_iter):
        R, tr = _rotations(x, mean.expand_as(x), w)
        aligned = x @ R.transpose(-1, -2)
        if scale:
            # Full Procrustes fit of each unit-size shape to the unit-size mean: β_i = cos ρ_i.
            aligned = aligned * (tr / _size(x, w).square())[:, None, None]
        new = aligned.mean(0)
        if scale:
            new = new / _size(new, w)
        change = _size(new - mean, w) / _size(new, w)
        mean = new
        if change < tol:
            break
    return back(aligned, np_dtype), back(mean, np_dtype)


def pca(aligned: Any, k: int, *, weights: Any = None) -> tuple[Any, Any, Any]:
    """Principal modes of variation of aligned shapes (a point-distribution model).

    The modes are orthonormal for the weighted inner product ``⟨u, v⟩ = Σ_j w_j u_j · v_j`` (weights
    summing to 1): a mode has RMS vertex length 1, so ``√variances[i]`` is the RMS displacement of the
    vertices at one standard deviation along mode ``i``. Variances use the unbiased ``1 / (B − 1)``.
    Each mode's sign is chosen so that its largest-magnitude coordinate is positive.

    Args:
        aligned: ``[B, n, 3]`` shapes in correspondence, normally from :func:`generalized_procrustes`.
        k: number of modes, ``1 ≤ k ≤ B − 1``.
        weights: ``[n]`` non-negative per-vertex weights (default uniform).

    Returns:
        ``(mean [n, 3], modes [k, n, 3], variances [k])``, variances descending (units of ``aligned`` squared).
    """
    x, np_dtype = as_tensor(aligned, "aligned")
    check_points(x, "aligned", batched=True)
    B, n, _ = x.shape
    if not 1 <= k <= B - 1:
        raise ValueError(f"k must be between 1 and B - 1 = {B - 1} for {B} shapes, got {k}")
    w = normalised_weights(weights, n, x[0])
    mean = x.mean(0)
    data = ((x - mean) * w.sqrt()[:, None]).reshape(B, 3 * n)
    # Economy SVD of the B × 3n data matrix: cheap for a few hundred shapes of any size.
    U, S, _ = torch.linalg.svd(data, full_matrices=False)
    # modes_i = Σ_b U_bi (x_b − mean) / S_i equals Vh_i / √w where w > 0, and also gives the
    # vertices of zero weight their regression on the mode's coefficients instead of 0 / 0.
    modes = torch.einsum("bk,bnd->knd", U[:, :k] / S[:k].clamp_min(torch.finfo(S.dtype).tiny), x - mean)
    flat = modes.reshape(k, -1)
    sign = torch.gather(flat, 1, flat.abs().argmax(1, keepdim=True)).sign()
    modes = modes * torch.where(sign == 0, torch.ones_like(sign), sign)[:, :, None]
    variances = S[:k].square() / (B - 1)
    return back(mean, np_dtype), back(modes, np_dtype), back(variances, np_dtype)


def pca_coefficients(shapes: Any, mean: Any, modes: Any, *, weights: Any = None) -> Any:
    """Coordinates ``[B, k]`` of aligned shapes ``[B, n, 3]`` (or one ``[n, 3]`` → ``[k]``) along
    ``modes`` ``[k, n, 3]`` about ``mean`` ``[n, 3]`` (weighted inner product of :func:`pca`);
    divide by ``√variances`` for standard deviations."""
    x, np_dtype = as_tensor(shapes, "shapes")
    m, _ = as_tensor(mean, "mean")
    u, _ = as_tensor(modes, "modes")
    m, u = m.to(dtype=x.dtype, device=x.device), u.to(dtype=x.dtype, device=x.device)
    single = x.dim() == 2
    x = x[None] if single else x
    check_points(x, "shapes", batched=True)
    if m.shape != x.shape[1:] or u.dim() != 3 or u.shape[1:] != x.shape[1:]:
        raise ValueError(f"mean {list(m.shape)} and modes {list(u.shape)} do not fit shapes {list(x.shape)}")
    w = normalised_weights(weights, x.shape[1], x[0])
    coef = torch.einsum("bnd,knd,n->bk", x - m, u, w)
    return back(coef[0] if single else coef, np_dtype)


def sample_mode(mean: Any, modes: Any, variances: Any, mode: int, sigmas: Sequence[float] | Any) -> Any:
    """Shapes ``[len(sigmas), n, 3]``: ``mean + σ √variances[mode] · modes[mode]`` for each σ in ``sigmas``.

    Args:
        mean: ``[n, 3]``; modes: ``[k, n, 3]``; variances: ``[k]`` (from :func:`pca`).
        mode: which mode, ``0 ≤ mode < k``.
        sigmas: ``[S]`` positions along the mode, in standard deviations (e.g. ``(-2, 0, 2)``).
    """
    m, np_dtype = as_tensor(mean, "mean")
    u, _ = as_tensor(modes, "modes")
    var, _ = as_tensor(variances, "variances")
    u, var = u.to(dtype=m.dtype, device=m.device), var.to(dtype=m.dtype, device=m.device).reshape(-1)
    if u.dim() != 3 or u.shape[1:] != m.shape or var.shape[0] != u.shape[0]:
        raise ValueError(f"mean {list(m.shape)}, modes {list(u.shape)} and variances {list(var.shape)} do not fit")
    if not 0 <= mode < u.shape[0]:
        raise ValueError(f"mode must be in [0, {u.shape[0] - 1}], got {mode}")
    if (var < 0).any():
        raise ValueError("variances must be non-negative")
    s = torch.as_tensor(np.asarray(sigmas, dtype=np.float64) if not isinstance(sigmas, torch.Tensor) else sigmas)
    s = s.to(dtype=m.dtype, device=m.device).reshape(-1)
    out = m[None] + (s * var[mode].sqrt())[:, None, None] * u[mode][None]
    return back(out, np_dtype)


def to_template(verts: Sequence[Any], p2p_t2i: Sequence[Any], template: Shape | None = None) -> np.ndarray:
    """Bring a collection to the template's vertices: shape ``i`` resampled as ``verts[i][p2p_t2i[i]]``.

    Args:
        verts: ``B`` arrays ``[n_i, 3]``, the shapes' vertices.
        p2p_t2i: ``B`` int arrays ``[n_t]``: for each template vertex, its vertex on shape ``i``
            (``p2p_yx`` with Y = template), ``-1`` where unknown (e.g. a partial ground truth).
        template: the template mesh; needed only where some entries are ``-1``: those vertices are
            filled by harmonic interpolation (cotangent Laplacian of the template) of the known
            positions, which keeps the resampled surface smooth.

    Returns:
        ``[B, n_t, 3]`` float64 numpy array, in correspondence row by row.
    """
    if len(verts) != len(p2p_t2i):
        raise ValueError(f"got {len(verts)} shapes but {len(p2p_t2i)} maps")
    if len(verts) == 0:
        raise ValueError("to_template needs at least one shape")
    maps = [np.asarray(p, dtype=np.int64).reshape(-1) for p in p2p_t2i]
    n_t = maps[0].shape[0]
    solver = None
    out = np.empty((len(verts), n_t, 3))
    for i, (v, p) in enumerate(zip(verts, maps)):
        v = np.asarray(v, dtype=np.float64)
        if p.shape[0] != n_t:
            raise ValueError(f"map {i} has {p.shape[0]} entries but map 0 has {n_t}")
        if p.max(initial=-1) >= v.shape[0] or p.min(initial=0) < -1:
            raise ValueError(f"map {i} has vertex ids outside [-1, {v.shape[0]})")
        known = p >= 0
        out[i, known] = v[p[known]]
        if known.all():
            continue
        if template is None or template.faces is None:
            raise ValueError(f"map {i} has {int((~known).sum())} unknown entries (-1): pass the template mesh to "
                             "fill them")
        if template.n_verts != n_t:
            raise ValueError(f"the template has {template.n_verts} vertices but the maps have {n_t} entries")
        if solver is None or not np.array_equal(solver[0], known):
            solver = (known, _harmonic_filler(template, known))
        out[i, ~known] = solver[1](out[i, known])
    return out


def _harmonic_filler(template: Shape, known: np.ndarray):
    """A function taking values ``[n_known, d]`` to the harmonic extension ``[n_unknown, d]`` on the template."""
    import scipy.sparse.linalg as spla

    from ..operators import cotan_stiffness

    if not known.any():
        raise ValueError("every entry of a map is unknown (-1)")
    W = cotan_stiffness(template.verts, template.faces).tocsr()
    unk = ~known
    # Dirichlet problem W_uu x_u = −W_uk x_k; a tiny diagonal term keeps pieces of unknown vertices
    # that touch no known vertex solvable (they take a constant, the mean position, by continuity).
    W_uu = W[unk][:, unk] + 1e-12 * abs(W.diagonal()).mean() * _eye(int(unk.sum()))
    W_uk = W[unk][:, known]
    lu = spla.splu(W_uu.tocsc())
    return lambda vk: lu.solve(-(W_uk @ vk))


def _eye(n: int):
    import scipy.sparse as sp

    return sp.identity(n, format="csr")


def render_modes(
    mean: Any,
    modes: Any,
    variances: Any,
    faces: np.ndarray,
    path: str | os.PathLike,
    *,
    n_modes: int = 3,
    sigmas: Sequence[float] = (-2.0, 0.0, 2.0),
    title: str | None = None,
    up: str = "y",
    azimuth: float = 0.0,
    dpi: int = 100,
    size: float = 2.6,
) -> None:
    """Write a PNG of a morphable model: one row per mode, one column per σ (the mean at σ = 0).

    Each vertex is coloured by its distance ``|x − mean|`` to its place on the mean (light yellow:
    unmoved; red: the largest displacement in the figure), so that what a mode moves stands out;
    every panel shares one camera and scale.

    Args:
        mean: ``[n, 3]``; modes: ``[k, n, 3]``; variances: ``[k]`` (from :func:`pca`).
        faces: ``[m, 3]`` triangles of the common connectivity (the template's).
        path: the PNG file to write.
        n_modes: how many leading modes to show (at most ``k``).
        sigmas: positions along each mode, in standard deviations.
        title: optional figure title; up, azimuth: camera (see :mod:`torchfmap.viz`).
        dpi, size: resolution and panel height in inches.
    """
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    from ..viz import _draw_mesh, _save, _view_rotation

    m = np.asarray(back(*as_tensor(mean, "mean")), dtype=np.float64)
    u = np.asarray(back(*as_tensor(modes, "modes")), dtype=np.float64)
    var = np.asarray(back(*as_tensor(variances, "variances")), dtype=np.float64).reshape(-1)
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min(initial=0) < 0 or faces.max(initial=-1) >= m.shape[0]:
        raise ValueError(f"faces must be [m, 3] indices into the {m.shape[0]} vertices of the mean")
    n_modes = min(int(n_modes), u.shape[0])
    if n_modes < 1:
        raise ValueError("n_modes must be at least 1")
    R = _view_rotation(up, azimuth)
    shapes = [[sample_mode(m, u, var, i, [s])[0] for s in sigmas] for i in range(n_modes)]
    cams = [[(v - m.mean(0)) @ R.T for v in row] for row in shapes]
    allc = np.concatenate([c for row in cams for c in row])
    lo, hi = allc[:, :2].min(0), allc[:, :2].max(0)
    centre, half = 0.5 * (lo + hi), 0.52 * (hi - lo).max()
    disp_max = max(float(np.linalg.norm(v - m, axis=1).max()) for row in shapes for v in row) or 1.0
    cmap = colormaps["YlOrRd"]
    fig = Figure(figsize=(size * len(sigmas) * 0.75, size * n_modes + (0.5 if title else 0.1)), dpi=dpi)
    axes = np.asarray(fig.subplots(n_modes, len(sigmas), squeeze=False))
    for i in range(n_modes):
        for j, s in enumerate(sigmas):
            ax = axes[i, j]
            # From 0.15: the unmoved colour stays light but not white, so the shading still shows the body.
            col = cmap(0.15 + 0.85 * np.linalg.norm(shapes[i][j] - m, axis=1) / disp_max)[:, :3]
            _draw_mesh(ax, cams[i][j] - np.r_[centre, 0.0], faces, col)
            ax.set_xlim(-half * 0.75, half * 0.75)
            ax.set_ylim(-half, half)
            ax.set_aspect("equal")
            ax.set_axis_off()
            ax.set_title(f"mode {i + 1}: {s:+g}σ" if s else f"mode {i + 1}: mean", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.92 if title else 0.96, wspace=0.02, hspace=0.12)
    _save(fig, path, dpi)
