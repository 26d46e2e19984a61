"""Remeshings of a shape with transferred ground truth, to test that a method does not depend on
the triangulation it was trained or tuned on.

A remeshed shape has new vertices, so its ground truth is transferred by nearest vertex: row ``i``
of the new correspondence is the new vertex closest (in space) to the old one. That adds a
quantisation error of about half an edge length, which :func:`ground_truth_offset` measures so
results can be read against it.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..shape import Shape, ShapeError, validate_shape

__all__ = ["decimate", "collapse", "subdivide", "remesh", "remesh_manifold", "remesh_with_correspondence",
           "transfer_correspondence", "ground_truth_offset", "REMESH_KINDS"]

#: Remeshing recipes understood by :func:`remesh`.
REMESH_KINDS = ("decimate", "decimate+subdivide", "subdivide")


def decimate(shape: Shape, n_faces: int) -> Shape:
    """Quadric-error edge-collapse decimation (Garland & Heckbert) to about ``n_faces`` faces.

    Vertices move to their quadric-optimal positions, so the result is a genuinely new
    triangulation, not a subset of the input's vertices. Needs the ``fast_simplification``
    package (``pip install fast_simplification``, in the ``test`` and ``bench`` extras).

    Raises:
        ImportError: ``fast_simplification`` is missing.
        ShapeError: the decimated mesh fails validation (collapsed faces, non-manifold edges).
    """
    if shape.faces is None:
        raise ValueError(f"{shape._label()}: decimation needs a triangle mesh, not a point cloud")
    if not 4 <= n_faces < shape.faces.shape[0]:
        raise ValueError(f"{shape._label()}: cannot decimate {shape.faces.shape[0]} faces to {n_faces}")
    # agg=2, a conservative collapse schedule: the default (7) left non-manifold edges on 16 of the
    # 20 FAUST_r test shapes at 50 %, agg=2 on none.
    v, f = collapse(shape.verts, shape.faces, n_faces, agg=2)
    out = Shape(v, f, name=f"{shape.name}_dec{len(f)}")
    validate_shape(out)
    return out


def collapse(verts: np.ndarray, faces: np.ndarray, n_faces: int, agg: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """``(verts [n', 3] float64, faces [m', 3] int64)``: quadric edge collapses
    (``fast_simplification``, aggressiveness ``agg``) to about ``n_faces`` faces, with no check of
    the result. A schedule can stop short of the target on smooth shapes, so it runs again on its
    own output (a few passes at most)."""
    try:
        import fast_simplification
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("decimation needs the fast_simplification package: pip install fast_simplification") from e
    v, f = verts.astype(np.float32), faces.astype(np.int32)
    for _ in range(6):
        if len(f) <= 1.01 * n_faces:
            break
        v, f = fast_simplification.simplify(v, f, target_reduction=1.0 - n_faces / len(f), agg=agg)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def subdivide(shape: Shape) -> Shape:
    """Midpoint 1 → 4 subdivision: every edge gains a vertex on its midpoint (the old vertices keep
    their indices and come first), so the density and the valences change but not the surface."""
    import trimesh

    if shape.faces is None:
        raise ValueError(f"{shape._label()}: subdivision needs a triangle mesh, not a point cloud")
    v, f = trimesh.remesh.subdivide(shape.verts, shape.faces)
    return Shape(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64), name=f"{shape.name}_sub")


def remesh(shape: Shape, kind: str, fraction: float = 0.5) -> Shape:
    """One of the recipes of :data:`REMESH_KINDS`.

    * ``"decimate"``: quadric decimation to ``fraction`` of the faces (about half the vertices by default);
    * ``"decimate+subdivide"``: the decimation, then one subdivision: twice the input's vertices (by
      default) on a triangulation that shares none of its edges;
    * ``"subdivide"``: one midpoint subdivision (four times the faces).
    """
    n = shape.faces.shape[0] if shape.faces is not None else 0
    if kind == "decimate":
        return decimate(shape, max(4, int(round(fraction * n))))
    if kind == "decimate+subdivide":
        out = subdivide(decimate(shape, max(4, int(round(fraction * n)))))
        out.name = f"{shape.name}_decsub"
        return out
    if kind == "subdivide":
        return subdivide(shape)
    raise ValueError(f"unknown remeshing {kind!r} (expected one of {', '.join(REMESH_KINDS)})")


#: face fractions :func:`remesh_manifold` tries, in order, around the asked-for one
NEARBY_FRACTIONS = (1.0, 0.96, 1.04, 0.9, 1.1)


def remesh_manifold(shape: Shape, kind: str, fraction: float = 0.5) -> Shape:
    """:func:`remesh`, retried at slightly other face counts (``fraction`` times
    :data:`NEARBY_FRACTIONS`) when a decimation comes out with a non-manifold edge: quadric
    decimation now and then leaves one (FAUST_r 021 at half the faces), a slightly different face
    count does not. Raises the first attempt's :class:`ShapeError` when every count fails."""
    first = None
    for factor in NEARBY_FRACTIONS if "decimate" in kind else (1.0,):
        try:
            return remesh(shape, kind, fraction * factor)
        except ShapeError as exc:
            first = first or exc
    raise first


def transfer_correspondence(old: Shape, corr: np.ndarray, new: Shape) -> np.ndarray:
    """Ground truth of ``new`` from that of ``old``: for each row ``i``, the vertex of ``new``
    nearest to vertex ``corr[i]`` of ``old``.

    Args:
        old: the shape ``corr`` indexes; corr: ``[p]`` int64 vertex ids of ``old``; new: the remeshed shape.

    Returns:
        ``[p]`` int64 vertex ids of ``new``.
    """
    corr = np.asarray(corr, dtype=np.int64)
    if corr.size and (corr.min() < 0 or corr.max() >= old.n_verts):
        raise ShapeError(f"{old._label()}: correspondence indexes vertex {int(corr.max())} of {old.n_verts}")
    return cKDTree(new.verts).query(old.verts[corr])[1].astype(np.int64)


def remesh_with_correspondence(shape: Shape, corr: np.ndarray, kind: str,
                               fraction: float = 0.5) -> tuple[Shape, np.ndarray]:
    """:func:`remesh` ``shape`` and carry its ground truth to the new vertices
    (:func:`transfer_correspondence`): ``(new shape, [p] int64 vertex ids of it)``. The transfer
    moves each ground-truth point to its nearest new vertex; :func:`ground_truth_offset` measures
    what that adds to every error."""
    new = remesh(shape, kind, fraction)
    return new, transfer_correspondence(shape, corr, new)


def ground_truth_offset(old: Shape, corr: np.ndarray, new: Shape, new_corr: np.ndarray) -> float:
    """Mean Euclidean distance between the old ground-truth points and their transferred vertices,
    divided by √area of ``new`` (the units of the geodesic error; multiply by 100 to compare)."""
    d = np.linalg.norm(old.verts[np.asarray(corr)] - new.verts[np.asarray(new_corr)], axis=1)
    return float(d.mean() / np.sqrt(new.area()))
