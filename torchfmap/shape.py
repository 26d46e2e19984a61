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
from .operators import laplacian_and_mass

__all__ = ["Shape", "ShapeError", "load_shape", "save_shape", "validate_shape"]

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
        v = self.verts[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def area(self) -> float:
        """Total surface area (units²); for a point cloud, the area of its robust Laplacian mass."""
        if self.faces is None:
            return float(laplacian_and_mass(self)[1].sum())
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

    def _label(self) -> str:
        return self.path or self.name or "shape"


def _count_components(n: int, faces: np.ndarray) -> int:
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    return int(connected_components(adj, directed=False)[0])


def validate_shape(shape: Shape, *, allow_components: bool = False, allow_boundary: bool = True) -> None:
    """Raise :class:`ShapeError` naming the first problem found.

    Checks: at least 3 vertices, finite coordinates, face indices in ``[0, n)``, no repeated index in
    a face, no zero-area face, no edge shared by more than two faces, no vertex outside every face,
    and a single connected component (several components give several zero eigenvalues; pass
    ``allow_components=True`` to accept them with a warning).
    """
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
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if rep.any():
        raise ShapeError(f"{label}: {int(rep.sum())} faces repeat a vertex, first is face {int(np.argmax(rep))}")
    areas = shape.face_areas()
    scale = np.ptp(v, axis=0).max() ** 2
    zero = areas <= 1e-14 * scale
    if zero.any():
        raise ShapeError(
            f"{label}: {int(zero.sum())} faces have zero area, first is face {int(np.argmax(zero))} {f[int(np.argmax(zero))].tolist()}"
        )
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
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
    ncomp = _count_components(n, f)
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
