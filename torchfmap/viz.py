"""Offscreen pictures (matplotlib's Agg canvas, no pyplot or display needed): correspondences,
segmentations, collections, accuracy curves, functional maps.

Meshes are drawn with a painter's algorithm: triangles are projected orthographically onto the
image plane, sorted far to near and filled with flat, lightly shaded face colours in one
:class:`~matplotlib.collections.PolyCollection`. This needs no OpenGL and draws a 5k-vertex mesh in
well under a second.

Camera convention: ``"front"`` looks down the −z axis with +y up (the usual convention of OFF/OBJ
body scans such as FAUST); ``azimuth`` turns the shapes about the up axis before projecting.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from .shape import Shape

__all__ = ["coordinate_colors", "transfer_colors", "render_correspondence", "render_labels", "render_shapes",
           "plot_pck", "plot_matrix"]

_UP_AXES = {"x": 0, "y": 1, "z": 2}


def coordinate_colors(verts: np.ndarray) -> np.ndarray:
    """``[n, 3]`` RGB in ``[0, 1]``: each coordinate min–max normalised over the shape."""
    v = np.asarray(verts, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    return (v - lo) / np.where(hi > lo, hi - lo, 1.0)


def transfer_colors(source_colors: np.ndarray, target: Shape, p2p: np.ndarray) -> np.ndarray:
    """Colours of the target's vertices pulled through a source → target map.

    Args:
        source_colors: ``[n_source, c]`` colour (or any feature) per source vertex.
        target: the target shape.
        p2p: ``[n_source]`` target vertex of each source vertex.

    Returns:
        ``[n_target, c]``: a target vertex hit by the map gets the mean colour of the source vertices
        sent to it; a vertex that no source vertex reaches gets the colour of the nearest hit target
        vertex (Euclidean nearest neighbour on the target), so the picture has no holes.
    """
    from scipy.spatial import cKDTree

    p2p = np.asarray(p2p, dtype=np.int64)
    col = np.asarray(source_colors, dtype=np.float64)
    n_t = target.n_verts
    sums = np.zeros((n_t, col.shape[1]))
    np.add.at(sums, p2p, col)
    counts = np.bincount(p2p, minlength=n_t).astype(np.float64)
    hit = counts > 0
    out = np.empty_like(sums)
    out[hit] = sums[hit] / counts[hit, None]
    if not hit.all():
        hit_ids = np.flatnonzero(hit)
        _, nn = cKDTree(target.verts[hit_ids]).query(target.verts[~hit])
        out[~hit] = out[hit_ids[nn]]
    return out


def _view_rotation(up: str, azimuth: float) -> np.ndarray:
    """Rotation taking world coordinates to camera coordinates (x right, y up, z towards the viewer)."""
    if up not in _UP_AXES:
        raise ValueError(f"up must be one of {sorted(_UP_AXES)}, got {up!r}")
    # Cyclic permutation putting the chosen up axis on camera y (keeps a right-handed frame).
    u = _UP_AXES[up]
    perm = [(u + 2) % 3, u, (u + 1) % 3]
    P = np.eye(3)[perm]
    a = np.deg2rad(azimuth)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Ry @ P


def _draw_mesh(ax, verts_cam: np.ndarray, faces: np.ndarray | None, vert_colors: np.ndarray,
               shading: float = 0.45, point_size: float = 2.0) -> None:
    """Painter's algorithm on projected triangles; a point cloud is drawn as depth-sorted dots."""
    if faces is None:
        order = np.argsort(verts_cam[:, 2])
        ax.scatter(verts_cam[order, 0], verts_cam[order, 1], c=np.clip(vert_colors[order], 0, 1),
                   s=point_size, linewidths=0)
        return
    tri = verts_cam[faces]  # [m, 3, 3]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    # Two-sided headlight shading: face orientation may be inconsistent in user meshes.
    light = (1.0 - shading) + shading * np.abs(normals[:, 2])
    fc = np.clip(vert_colors[faces].mean(1) * light[:, None], 0.0, 1.0)
    order = np.argsort(tri[:, :, 2].mean(1))  # far (small z) first
    pc = PolyCollection(tri[order, :, :2], facecolors=fc[order], edgecolors=fc[order],
                        linewidths=0.2, antialiased=False)
    ax.add_collection(pc)


def render_correspondence(
    source: Shape,
    target: Shape,
    p2p: np.ndarray,
    path: str | os.PathLike,
    title: str | None = None,
    *,
    up: str = "y",
    azimuth: float = 0.0,
    dpi: int = 120,
    size: float = 4.0,
) -> None:
    """Write a PNG showing a correspondence: source (left) and target (right), same camera.

    The source is coloured by its normalised xyz coordinates (RGB); the target by the source colours
    pulled through the map (see :func:`transfer_colors`). Where the map is good the target's colours
    vary as smoothly as the source's and land on the same body parts.

    Args:
        source, target: the shapes (meshes or point clouds).
        p2p: ``[n_source]`` int, for each source vertex its target vertex (the command-line convention).
        path: the PNG file to write (parent folders are created).
        title: optional figure title.
        up: world axis drawn upwards (``"y"`` for FAUST-like scans).
        azimuth: degrees to turn both shapes about the up axis (0: front view, looking down −z).
        dpi, size: resolution and height of each panel in inches.

    Raises:
        ValueError: if ``p2p`` does not have one entry per source vertex or indexes outside the target.
    """
    p2p = np.asarray(p2p)
    if p2p.ndim != 1 or p2p.shape[0] != source.n_verts:
        raise ValueError(f"the map has {p2p.reshape(-1).shape[0]} entries but the source has {source.n_verts} vertices")
    if not np.issubdtype(p2p.dtype, np.integer):
        raise ValueError("the map must hold integer vertex indices")
    if p2p.size and (p2p.min() < 0 or p2p.max() >= target.n_verts):
        raise ValueError(f"the map has target indices outside [0, {target.n_verts})")
    src_col = coordinate_colors(source.verts)
    render_shapes([source, target], [src_col, transfer_colors(src_col, target, p2p)], path, title,
                  titles=[f"{label}: {s.name or 'shape'}\n{s.n_verts} vertices"
                          for label, s in (("source", source), ("target", target))],
                  up=up, azimuth=azimuth, dpi=dpi, size=size)


def render_shapes(shapes: Sequence[Shape], colors: Sequence[np.ndarray], path: str | os.PathLike,
                  title: str | None = None, *, titles: Sequence[str] | None = None, up: str = "y",
                  azimuth: float = 0.0, dpi: int = 120, size: float = 4.0) -> None:
    """Write a PNG of shapes side by side, same camera and scale, each with its vertex colours.

    Args:
        shapes: the shapes (meshes or point clouds); colors: ``[n_i, 3]`` RGB in ``[0, 1]`` per shape.
        path: the PNG file to write; title: figure title; titles: one per panel (default the names).
        up, azimuth: the view, as :func:`render_correspondence`; dpi, size: resolution and panel height (inches).
    """
    if len(colors) != len(shapes) or any(len(c) != s.n_verts for c, s in zip(colors, shapes)):
        raise ValueError("give one [n_verts, 3] colour array per shape")
    R = _view_rotation(up, azimuth)
    cams = []
    for s in shapes:
        v = s.verts @ R.T
        cams.append(v - 0.5 * (v.min(0) + v.max(0)))  # centre each shape's bounding box
    # Same camera and scale for every panel: limits cover the largest shape.
    ext = np.max([c[:, :2].max(0) - c[:, :2].min(0) for c in cams], axis=0)
    hx, hy = 0.52 * max(ext[0], 1e-12), 0.52 * max(ext[1], 1e-12)
    width = size * float(np.clip(hx / hy, 0.8, 2.0))  # room for the panel titles
    fig = Figure(figsize=(len(shapes) * width, size + (0.7 if title else 0.4)), dpi=dpi)
    axes = np.atleast_1d(fig.subplots(1, len(shapes)))
    names = titles if titles is not None else [s.name or "shape" for s in shapes]
    for ax, cam, s, col, label in zip(axes, cams, shapes, colors, names):
        _draw_mesh(ax, cam, s.faces, np.asarray(col, dtype=np.float64))
        ax.set_xlim(-hx, hx)
        ax.set_ylim(-hy, hy)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.86 if title else 0.9, wspace=0.02)
    _save(fig, path, dpi)


def render_labels(source: Shape, target: Shape, labels_source: np.ndarray, labels_target: np.ndarray,
                  path: str | os.PathLike, title: str | None = None, *, up: str = "y", azimuth: float = 0.0) -> None:
    """Source and target side by side, same camera and scale, coloured by segment label (tab20).

    Args:
        labels_source: ``[n_source]`` int; labels_target: ``[n_target]`` int (the same ids mean the
            same colours); up, azimuth: the view, as :func:`render_correspondence`.
    """
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    colors = [np.asarray(cmap(np.asarray(lab) % 20))[:, :3] for lab in (labels_source, labels_target)]
    render_shapes([source, target], colors, path, title, titles=[f"source: {source.name}", f"target: {target.name}"],
                  up=up, azimuth=azimuth)


def plot_pck(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | os.PathLike,
    title: str | None = "Correspondence accuracy",
) -> None:
    """Write a PNG of accuracy (PCK) curves.

    Args:
        curves: label → ``(thresholds [T], accuracy [T])`` as returned by
            :func:`torchfmap.eval.pck_curve` (thresholds are geodesic errors / √area).
        path: the PNG file to write.
        title: the plot title (``None`` for none).
    """
    fig = Figure(figsize=(5.5, 4.2), dpi=120)
    ax = fig.subplots()
    for label, (t, acc) in curves.items():
        t, acc = np.asarray(t, dtype=float), np.asarray(acc, dtype=float)
        if t.size > 1 and t[-1] > t[0]:
            auc = float(np.sum(0.5 * (acc[1:] + acc[:-1]) * np.diff(t)) / (t[-1] - t[0]))
        else:
            auc = float("nan")
        ax.plot(t, 100.0 * acc, lw=2, label=f"{label} (AUC {auc:.3f})")
    ax.set_xlabel("geodesic error / √area")
    ax.set_ylabel("% correspondences within error")
    ax.set_ylim(0, 100)
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    _save(fig, path, 120)


def plot_matrix(C, path: str | os.PathLike, title: str | None = "Functional map") -> None:
    """Write a PNG heatmap of a functional map (or any matrix), diverging colours centred on 0.

    Args:
        C: ``[k_y, k_x]`` array or tensor (moved to the CPU).
        path: the PNG file to write.
        title: the plot title (``None`` for none).
    """
    if hasattr(C, "detach"):
        C = C.detach().cpu().numpy()
    C = np.asarray(C, dtype=float)
    if C.ndim != 2:
        raise ValueError(f"plot_matrix needs a 2-D matrix, got shape {list(C.shape)}")
    vmax = float(np.abs(C).max()) if C.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    fig = Figure(figsize=(5.2, 4.5), dpi=120)
    ax = fig.subplots()
    im = ax.imshow(C, cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    ax.set_xlabel(f"columns ({C.shape[1]})")
    ax.set_ylabel(f"rows ({C.shape[0]})")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    _save(fig, path, 120)


def _save(fig: Figure, path: str | os.PathLike, dpi: int) -> None:
    p = os.fspath(path)
    parent = os.path.dirname(p)
    if parent:
        os.makedirs(parent, exist_ok=True)
    FigureCanvasAgg(fig)  # offscreen Agg canvas; no pyplot, no global backend state
    fig.savefig(p, dpi=dpi, format="png")
