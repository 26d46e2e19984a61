"""Shapes: triangle meshes and point clouds, their loading, saving and validation.

Vertex order is never changed (``process=False``): dense ground truth indexes it.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import ShapeError
from .operators import face_areas, laplacian_and_mass

__all__ = ["Shape", "ShapeError", "ShapeWarning", "CleanedShape", "clean_shape", "load_shape", "save_shape",
           "validate_shape"]

MESH_SUFFIXES = {".off", ".ply", ".obj", ".stl"}
CLOUD_SUFFIXES = {".xyz", ".txt", ".pts"}


@dataclass
class Shape:
    """A triangle mesh (``faces`` given) or a point cloud (``faces is None``).

    Attributes:
        verts: ``[n, 3]`` float64 vertex positions (units of the file).
        faces: ``[m, 3]`` int64 vertex indices (0-based), or ``None`` for a point cloud.
        name: a label, by default the file stem.
    """

    verts: np.ndarray
    faces: np.ndarray | None = None
    name: str = ""
    path: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.verts = np.ascontiguousarray(np.asarray(self.verts, dtype=np.float64))
        if self.faces is not None:
            self.faces = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int64))
            if self.faces.size == 0:
                self.faces = None

    @property
    def n_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def n_faces(self) -> int:
        return 0 if self.faces is None else int(self.faces.shape[0])

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None

    def face_areas(self) -> np.ndarray:
        """``[m]`` triangle areas (units²)."""
        if self.faces is None:
            raise ShapeError(f"{self._label()}: a point cloud has no faces")
        return face_areas(self.verts, self.faces)

    def area(self, n_neighbors: int | None = None) -> float:
        """Total surface area (units²); for a point cloud, the area of its robust Laplacian mass
        (over ``n_neighbors`` neighbours, default :data:`~torchfmap.operators.CLOUD_NEIGHBORS`)."""
        if self.faces is None:
            return float(laplacian_and_mass(self, n_neighbors=n_neighbors)[1].sum())
        return float(self.face_areas().sum())

    def normalized(self, *, area: bool = True, center: bool = True) -> "Shape":
        """A copy centred at the area-weighted centroid and/or scaled to unit total area."""
        verts = self.verts.copy()
        if center:
            if self.faces is None:
                verts -= verts.mean(0)
            else:
                a = self.face_areas()
                centroids = verts[self.faces].mean(1)
                verts -= (a[:, None] * centroids).sum(0) / a.sum()
        if area:
            verts /= np.sqrt(Shape(verts, self.faces).area())
        return Shape(verts, None if self.faces is None else self.faces.copy(), self.name, self.path)

    def scaled_to_area(self, area: float) -> "Shape":
        """A copy scaled about the origin to total area ``area`` (units²): how a part is brought to
        its full shape's units, or one of two shapes stored at different scales to the other's."""
        if not np.isfinite(area) or area <= 0:
            raise ValueError(f"{self._label()}: target area must be positive and finite, got {area}")
        verts = self.verts * np.sqrt(area / self.area())
        return Shape(verts, None if self.faces is None else self.faces.copy(), self.name, self.path)

    def _label(self) -> str:
        return self.path or self.name or "shape"


class ShapeWarning(UserWarning):
    """A shape was repaired or reduced to be usable (duplicate vertices merged, degenerate faces
    dropped, small components carried by nearest neighbour, …); the message says what was done."""


def _components(n: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """``(count, label [n])`` of the connected components of a mesh's vertices (through its faces)."""
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    count, labels = connected_components(adj, directed=False)
    return int(count), labels


def _check_usable(shape: Shape) -> None:
    """Raise :class:`ShapeError` on what no repair can fix: wrong array shapes, fewer than 3
    vertices, non-finite coordinates, face indices out of range."""
    label = shape._label()
    v, f = shape.verts, shape.faces
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(f"{label}: vertices must be [n, 3], got {list(v.shape)}")
    if v.shape[0] < 3:
        raise ShapeError(f"{label}: needs at least 3 vertices, has {v.shape[0]}")
    bad = ~np.isfinite(v).all(1)
    if bad.any():
        raise ShapeError(
            f"{label}: {int(bad.sum())} vertices have non-finite coordinates (NaN or inf), first at vertex {int(np.argmax(bad))}"
        )
    if f is None:
        return
    n = v.shape[0]
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"{label}: faces must be triangles [m, 3], got {list(f.shape)}")
    if f.min() < 0 or f.max() >= n:
        i = int(np.argmax((f < 0).any(1) | (f >= n).any(1)))
        raise ShapeError(
            f"{label}: face {i} has vertex index {f[i].tolist()} out of range for {n} vertices"
        )


def _zero_area(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[m]`` bool: faces whose area is zero to rounding (relative to the bounding box)."""
    return face_areas(verts, faces) <= 1e-14 * np.ptp(verts, axis=0).max() ** 2


def _edge_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(edges [e, 2], face counts [e])`` of every edge, ``i < j``, in lexicographic order.

    Edges are keyed as one integer ``i·n + j`` for a 1-D unique: 4× faster than unique rows
    (5 ms against 21 ms on a 10k-face mesh), which matters because every prepared shape counts them.
    """
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    keys, counts = np.unique(e.min(1) * n + e.max(1), return_counts=True)
    return np.stack([keys // n, keys % n], 1), counts


def _non_manifold_edges(faces: np.ndarray) -> np.ndarray:
    """``[e, 2]`` the edges shared by more than two faces."""
    edges, counts = _edge_counts(faces)
    return edges[counts > 2]


@dataclass
class CleanedShape:
    """A shape reduced to what the spectral problem can be solved on (:func:`clean_shape`).

    Attributes:
        core: the cleaned :class:`Shape` (its vertices keep the original order among themselves).
        to_core: ``[n_original]`` int64: the core vertex standing for each original vertex (itself,
            the vertex a duplicate was merged into, or for a vertex of a dropped piece the nearest
            core vertex in space).
        from_core: ``[n_core]`` int64: the original index of each core vertex.
        non_manifold: the core has edges shared by more than two faces (use the robust Laplacian).
        notes: what was done, in words (empty when the shape was used as it is).
    """

    core: Shape
    to_core: np.ndarray
    from_core: np.ndarray
    non_manifold: bool = False
    notes: list[str] = field(default_factory=list)


def clean_shape(shape: Shape, *, min_component_area: float | None = None) -> CleanedShape:
    """Repair a mesh or point cloud as scanners and remeshers give them, keeping track of every
    original vertex.

    Merges duplicate vertices (equal coordinates) unless that would make edges non-manifold,
    drops faces that repeat a vertex, have zero area or repeat another face, and keeps the main connected component (the largest by area), or
    with ``min_component_area`` every component holding at least that fraction of the area (each
    extra component adds a zero eigenvalue). Vertices of dropped pieces and vertices in no face
    are carried by the nearest kept vertex in space. Non-manifold edges are kept and flagged (the
    robust Laplacian of Sharp & Crane 2020 handles them). Nothing here reorders vertices.

    Args:
        shape: a loaded shape (:func:`load_shape` with ``validate=False`` is enough).
        min_component_area: fraction in ``(0, 1]`` of the total area a component needs to be kept
            besides the largest (default: the largest only).

    Returns:
        :class:`CleanedShape`; ``notes`` say what changed, in one clause each.

    Raises:
        ShapeError: for input no repair can fix (non-finite coordinates, bad indices, too few
            vertices, no face of positive area).
    """
    _check_usable(shape)
    label = shape._label()
    v, f = shape.verts, shape.faces
    n = v.shape[0]
    notes: list[str] = []
    uniq, first, rep = np.unique(v, axis=0, return_index=True, return_inverse=True)
    canon = first[rep.ravel()]  # each vertex → the first vertex with its coordinates
    if f is None:
        if uniq.shape[0] < n:
            notes.append(f"merged {n - uniq.shape[0]} duplicate points")
        keep = np.sort(first)
        if keep.shape[0] < 3:
            raise ShapeError(f"{label}: has {keep.shape[0]} distinct points, needs at least 3")
        return _cleaned(shape, keep, None, canon, notes, False)
    if uniq.shape[0] < n:
        # Duplicates join a triangle soup back into one surface; but where they are the two sides
        # of a seam that the faces already keep apart (FAUST_r has a few), merging would glue the
        # surface into non-manifold edges: they are then left as they are.
        if _non_manifold_edges(canon[f]).shape[0] > _non_manifold_edges(f).shape[0]:
            canon = np.arange(n)
        else:
            notes.append(f"merged {n - uniq.shape[0]} duplicate vertices")
    f = canon[f]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    degenerate |= _zero_area(v, f)
    _, first_face = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    repeated = np.ones(f.shape[0], bool)
    repeated[first_face] = False
    repeated &= ~degenerate
    if degenerate.any():
        notes.append(f"dropped {int(degenerate.sum())} faces of zero area")
    if repeated.any():
        notes.append(f"dropped {int(repeated.sum())} repeated faces")
    f = f[~degenerate & ~repeated]
    if f.shape[0] == 0:
        raise ShapeError(f"{label}: no face has positive area")
    count, labels = _components(n, f)
    comp_area = np.bincount(labels[f[:, 0]], weights=face_areas(v, f), minlength=count)
    kept_comp = np.zeros(count, bool)
    kept_comp[np.argmax(comp_area)] = True
    if min_component_area is not None:
        if not 0 < min_component_area <= 1:
            raise ValueError(f"min_component_area must lie in (0, 1], got {min_component_area}")
        kept_comp |= comp_area >= min_component_area * comp_area.sum()
    in_face = np.zeros(n, bool)
    in_face[f.ravel()] = True
    n_pieces = int((comp_area > 0).sum())
    if n_pieces > 1:
        share = comp_area[kept_comp].sum() / comp_area.sum()
        notes.append(f"{n_pieces} connected components: solved on {'the largest' if kept_comp.sum() == 1 else f'{int(kept_comp.sum())} of them'}"
                     f" ({100 * share:.1f} % of the area)")
    keep = np.flatnonzero(in_face & kept_comp[labels])
    f = f[kept_comp[labels[f[:, 0]]]]
    carried = int(np.unique(canon).shape[0] - keep.shape[0])  # neither kept nor welded into a kept vertex
    if carried:
        notes.append(f"{carried} vertices outside it carried by their nearest vertex on it")
    nm_edges = _non_manifold_edges(f)
    if nm_edges.shape[0]:
        notes.append(f"{nm_edges.shape[0]} non-manifold edges: robust Laplacian")
    return _cleaned(shape, keep, f, canon, notes, bool(nm_edges.shape[0]))


def _cleaned(shape: Shape, keep: np.ndarray, faces: np.ndarray | None, canon: np.ndarray, notes: list[str],
             non_manifold: bool) -> CleanedShape:
    n = shape.n_verts
    index = np.full(n, -1, dtype=np.int64)
    index[keep] = np.arange(keep.shape[0])
    to_core = index[canon]
    lost = np.flatnonzero(to_core < 0)
    if lost.size:
        from scipy.spatial import cKDTree

        to_core[lost] = cKDTree(shape.verts[keep]).query(shape.verts[lost])[1]
    core = Shape(shape.verts[keep], None if faces is None else index[faces], shape.name, shape.path)
    return CleanedShape(core, to_core, keep.astype(np.int64), non_manifold, notes)


def validate_shape(shape: Shape, *, allow_components: bool = False, allow_boundary: bool = True) -> None:
    """Raise :class:`ShapeError` naming the first problem found.

    Checks: at least 3 vertices, finite coordinates, face indices in ``[0, n)``, no repeated index in
    a face, no zero-area face, no edge shared by more than two faces, no vertex outside every face,
    and a single connected component (several components give several zero eigenvalues; pass
    ``allow_components=True`` to accept them with a warning).
    """
    _check_usable(shape)
    label = shape._label()
    v, f = shape.verts, shape.faces
    if f is None:
        return
    n = v.shape[0]
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if rep.any():
        raise ShapeError(f"{label}: {int(rep.sum())} faces repeat a vertex, first is face {int(np.argmax(rep))}")
    zero = _zero_area(v, f)
    if zero.any():
        raise ShapeError(
            f"{label}: {int(zero.sum())} faces have zero area, first is face {int(np.argmax(zero))} {f[int(np.argmax(zero))].tolist()}"
        )
    uniq, counts = _edge_counts(f)
    nm = counts > 2
    if nm.any():
        e = uniq[np.argmax(nm)].tolist()
        raise ShapeError(
            f"{label}: {int(nm.sum())} non-manifold edges (shared by more than two faces), first is edge {e} "
            f"in {int(counts[np.argmax(nm)])} faces; use laplacian='robust' for such meshes"
        )
    if not allow_boundary and (counts == 1).any():
        raise ShapeError(f"{label}: has {int((counts == 1).sum())} boundary edges")
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    if not used.all():
        raise ShapeError(
            f"{label}: {int((~used).sum())} of {n} vertices belong to no face, first is vertex {int(np.argmax(~used))}"
        )
    ncomp = _components(n, f)[0]
    if ncomp > 1:
        msg = f"{label}: has {ncomp} connected components, so its Laplacian has {ncomp} zero eigenvalues"
        if not allow_components:
            raise ShapeError(msg + " (pass allow_components=True to accept)")
        warnings.warn(msg, stacklevel=2)


def load_shape(
    path: str | os.PathLike,
    *,
    validate: bool = True,
    allow_components: bool = False,
) -> Shape:
    """Load a mesh (OFF, PLY, OBJ, STL) or point cloud (PLY without faces, XYZ/TXT/PTS) as is.

    Args:
        path: the file.
        validate: run :func:`validate_shape` (raise :class:`ShapeError` on bad input).
        allow_components: accept several connected components (with a warning).

    Returns:
        A :class:`Shape` with vertices in the file's order (no merging, no reordering), as
        the file has it: :class:`~torchfmap.PreparedShape` centres and scales it.
    """
    p = Path(path)
    if not p.exists():
        raise ShapeError(f"{p}: no such file")
    if p.is_dir():
        raise ShapeError(f"{p}: is a directory, not a shape file")
    suffix = p.suffix.lower()
    if suffix in CLOUD_SUFFIXES:
        try:
            verts = np.loadtxt(p, dtype=np.float64, ndmin=2)[:, :3]
        except Exception as exc:  # noqa: BLE001 - any parse failure is the same user error
            raise ShapeError(f"{p}: unreadable point cloud ({exc})") from None
        faces = None
    elif suffix == ".off" and (plain := _read_plain_off(p)) is not None:
        verts, faces = plain
    elif suffix in MESH_SUFFIXES:
        if p.stat().st_size == 0:
            raise ShapeError(f"{p}: empty file")
        import trimesh

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                geom = trimesh.load(p, process=False, maintain_order=True, force=None)
        except Exception as exc:  # noqa: BLE001
            raise ShapeError(f"{p}: unreadable {suffix[1:].upper()} file ({type(exc).__name__}: {exc})") from None
        if isinstance(geom, trimesh.Scene):
            geoms = list(geom.geometry.values())
            if not geoms:
                raise ShapeError(f"{p}: unreadable {suffix[1:].upper()} file (no vertices or faces found)")
            if len(geoms) != 1:
                raise ShapeError(f"{p}: holds {len(geoms)} separate geometries; expected one mesh")
            geom = geoms[0]
        verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
        faces = getattr(geom, "faces", None)
        faces = None if faces is None or len(faces) == 0 else np.asarray(faces, dtype=np.int64)
    else:
        raise ShapeError(f"{p}: unknown shape format '{suffix}' (expected one of {sorted(MESH_SUFFIXES | CLOUD_SUFFIXES)})")
    if verts.shape[0] == 0:
        raise ShapeError(f"{p}: empty file (no vertices)")
    shape = Shape(verts, faces, name=p.stem, path=str(p))
    if validate:
        validate_shape(shape, allow_components=allow_components)
    return shape


def _read_plain_off(path: Path) -> tuple[np.ndarray, np.ndarray | None] | None:
    """``(verts, faces)`` of an OFF file of the plain kind (``OFF`` line, counts, xyz rows,
    triangle rows, no comments or colours), or ``None`` for any other, which trimesh then reads.

    Parsing the numbers in one call takes 10 ms for a 5k-vertex mesh where trimesh takes 0.6 s,
    and spares the command line the import of trimesh (0.6 s more).
    """
    data = path.read_bytes()
    head, _, body = data.partition(b"\n")
    if head.strip() != b"OFF" or b"#" in data:
        return None
    counts = body.split(maxsplit=3)
    try:
        nv, nf = int(counts[0]), int(counts[1])
        values = np.fromstring(counts[3], dtype=np.float64, sep=" ") if len(counts) > 3 else np.zeros(0)
    except (ValueError, IndexError):
        return None
    if nv <= 0 or values.size != 3 * nv + 4 * nf:
        return None
    verts = values[: 3 * nv].reshape(nv, 3)
    rows = values[3 * nv :].reshape(nf, 4)
    if nf and not np.all(rows[:, 0] == 3):
        return None
    return verts, (rows[:, 1:].astype(np.int64) if nf else None)


def save_shape(shape: Shape, path: str | os.PathLike) -> None:
    """Write a shape (format from the suffix: OFF, PLY, OBJ; point clouds as PLY or XYZ), atomically."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    suffix = p.suffix.lower()
    if suffix in CLOUD_SUFFIXES:
        np.savetxt(tmp, shape.verts, fmt="%.9g")
    else:
        import trimesh

        if shape.faces is None:
            obj = trimesh.PointCloud(shape.verts)
        else:
            obj = trimesh.Trimesh(shape.verts, shape.faces, process=False)
        with open(tmp, "wb") as fh:
            obj.export(fh, file_type=suffix[1:])
    os.replace(tmp, p)
