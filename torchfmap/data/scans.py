"""Scanner-like inputs with exact ground truth, to test the repairs of :func:`~torchfmap.shape.clean_shape`
and the matchers on meshes as scanners and remeshers give them.

* :func:`scan_like`: the shape itself (its vertices first and in order, so any ground truth that
  indexes it still holds) followed by small floating fragments near the surface, like the
  many-component scans of SHREC'19 (its ``15.off`` has 11 components);
* :func:`marching_cubes_remesh`: the shape voxelised, smoothed and re-extracted by marching cubes
  (optionally decimated back to about its vertex count and given one small floating piece, like
  the two-component marching-cubes remeshings of FAUST users have), with the ground truth of every
  new vertex transferred by nearest vertex.

Pure numpy / scipy / trimesh; :func:`marching_cubes_remesh` also needs scikit-image.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..shape import Shape, _components

__all__ = ["ScanLike", "scan_like", "scan_like_with_info", "marching_cubes_remesh", "floating_blob"]


@dataclass
class ScanLike:
    """A :func:`scan_like` shape and where its pieces came from.

    Attributes:
        shape: the degraded :class:`Shape`: ``n_original`` original vertices first, then the pieces.
        n_original: vertices of the input (the first ``n_original`` of ``shape``).
        piece_of: ``[shape.n_verts]`` int64: ``-1`` for an original vertex, else the piece index.
        source_vertex: ``[shape.n_verts]`` int64: the original vertex each vertex was copied from
            (itself for original vertices; for a piece vertex the original vertex it is a displaced
            copy of, or the nearest one for a blob).
    """

    shape: Shape
    n_original: int
    piece_of: np.ndarray
    source_vertex: np.ndarray


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[n, 3]`` area-weighted unit vertex normals (zero for isolated vertices)."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    vn = np.zeros_like(verts)
    for c in range(3):
        np.add.at(vn, faces[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def floating_blob(center: np.ndarray, radius: float, subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A small closed icosphere: ``(verts [v, 3], faces [f, 3])`` centred at ``center`` (units of ``center``)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=float(radius))
    return np.asarray(m.vertices, dtype=np.float64) + np.asarray(center, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _patch(verts: np.ndarray, faces: np.ndarray, tree: cKDTree, seed_vertex: int, radius: float) -> np.ndarray:
    """Faces ``[p, 3]`` (original ids) of the connected patch around ``seed_vertex`` within ``radius``."""
    near = np.asarray(tree.query_ball_point(verts[seed_vertex], radius), dtype=np.int64)
    inside = np.zeros(verts.shape[0], bool)
    inside[near] = True
    cand = faces[inside[faces].all(1)]
    if cand.shape[0] == 0:
        return cand
    # Keep the component through the seed vertex (a Euclidean ball can reach across a gap,
    # e.g. between the legs).
    used, inv = np.unique(cand, return_inverse=True)
    count, labels = _components(used.shape[0], inv.reshape(-1, 3))
    where = np.searchsorted(used, seed_vertex)
    if where >= used.shape[0] or used[where] != seed_vertex:
        return cand[:0]
    keep = labels[inv.reshape(-1, 3)[:, 0]] == labels[where]
    return cand[keep]


def scan_like_with_info(shape: Shape, *, n_pieces: int = 10, piece_size: float = 0.03, offset: float = 0.02,
                        noise: float = 0.0, blobs: float = 0.3, seed: int = 0) -> ScanLike:
    """:func:`scan_like` with the provenance of every vertex (:class:`ScanLike`).

    Args:
        shape: a triangle mesh (one component, or several: the pieces add to them).
        n_pieces: floating fragments to add (each one connected component).
        piece_size: radius of a fragment, as a fraction of ``√area(shape)`` (dimensionless).
        offset: how far each fragment floats off the surface along the normal, as a fraction of
            ``√area(shape)``; each fragment also gets a random extra of up to half of it and a
            small random rotation-free shift along the surface.
        noise: standard deviation of Gaussian vertex noise on the ORIGINAL vertices, as a fraction
            of the mean edge length (0: the original vertices are kept bit for bit).
        blobs: fraction of the fragments that are small closed icospheres instead of copied patches.
        seed: random seed (the result is a deterministic function of the arguments).
    """
    if shape.faces is None:
        raise ValueError(f"{shape._label()}: scan_like needs a triangle mesh, not a point cloud")
    if n_pieces < 0:
        raise ValueError(f"n_pieces must be >= 0, got {n_pieces}")
    rng = np.random.default_rng(seed)
    v, f = shape.verts, shape.faces
    n = v.shape[0]
    scale = float(np.sqrt(shape.area()))
    normals = _vertex_normals(v, f)
    tree = cKDTree(v)
    base = v.copy()
    if noise > 0:
        edge = float(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean())
        base = base + rng.normal(scale=noise * edge, size=base.shape)
    verts, faces = [base], [f]
    piece_of, source = [np.full(n, -1, np.int64)], [np.arange(n, dtype=np.int64)]
    total = n
    radius = piece_size * scale
    for p in range(n_pieces):
        for _ in range(20):  # a seed vertex whose patch has a few faces
            s = int(rng.integers(n))
            lift = offset * scale * (1.0 + 0.5 * rng.random())
            if rng.random() < blobs:
                r = radius * (0.4 + 0.4 * rng.random())
                pv, pf = floating_blob(v[s] + normals[s] * (lift + r), r, subdivisions=1)
                src = tree.query(pv)[1].astype(np.int64)
                break
            pf_orig = _patch(v, f, tree, s, radius * (0.6 + 0.8 * rng.random()))
            if pf_orig.shape[0] >= 4:
                src, inv = np.unique(pf_orig, return_inverse=True)
                shift = rng.normal(scale=0.3 * radius, size=3)
                shift -= normals[s] * (shift @ normals[s])  # along the surface only
                pv = v[src] + normals[s] * lift + shift
                pf = inv.reshape(-1, 3)
                break
        else:  # pragma: no cover - only for tiny meshes
            r = radius * 0.5
            pv, pf = floating_blob(v[s] + normals[s] * (lift + r), r, subdivisions=1)
            src = tree.query(pv)[1].astype(np.int64)
        verts.append(pv)
        faces.append(pf + total)
        piece_of.append(np.full(pv.shape[0], p, np.int64))
        source.append(np.asarray(src, dtype=np.int64))
        total += pv.shape[0]
    out = Shape(np.vstack(verts), np.vstack(faces), name=f"{shape.name}_scan{seed}")
    return ScanLike(out, n, np.concatenate(piece_of), np.concatenate(source))


def scan_like(shape: Shape, *, n_pieces: int = 10, piece_size: float = 0.03, offset: float = 0.02,
              noise: float = 0.0, blobs: float = 0.3, seed: int = 0) -> Shape:
    """A scanner-like copy of ``shape``: its own vertices first and in order (so a ground truth
    indexing ``shape`` indexes the result unchanged), then ``n_pieces`` small floating fragments
    near the surface (patches of the surface copied and lifted off it along the normal, and small
    closed blobs), each its own connected component; optionally a little vertex noise.

    A one-component input gives ``1 + n_pieces`` components. A vertex ``>= shape.n_verts`` lies on a
    fragment: to evaluate a map into the result on the clean shape, take such a vertex to its
    nearest original vertex (or use :func:`scan_like_with_info`'s ``source_vertex``).

    Args: see :func:`scan_like_with_info` (sizes are fractions of ``√area(shape)``; ``noise`` a
    fraction of the mean edge length).

    Returns:
        a :class:`Shape` named ``{shape.name}_scan{seed}`` with ``[n + Σ piece vertices, 3]`` vertices.
    """
    return scan_like_with_info(shape, n_pieces=n_pieces, piece_size=piece_size, offset=offset, noise=noise,
                               blobs=blobs, seed=seed).shape


def _decimate_manifold(shape: Shape, n_verts: int) -> Shape:
    """Quadric decimation (fast_simplification, as :func:`~torchfmap.data.remesh.decimate`) to about
    ``n_verts`` vertices (``2 n_verts`` faces: a closed mesh of genus g has F = 2V + 4g − 4), keeping
    a manifold result: ``decimate``'s conservative schedule (``agg=2``) leaves a non-manifold edge on
    some marching-cubes bodies (FAUST_r 080 at every nearby face count), so other schedules are
    tried in turn and the first manifold, one-component result is returned."""
    from ..errors import ShapeError
    from ..shape import _non_manifold_edges

    try:
        import fast_simplification
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("marching_cubes_remesh(n_verts=...) needs fast_simplification: pip install fast_simplification") from e
    n_faces = 2 * n_verts
    for agg in (2, 5, 3, 7, 1):
        v, f = shape.verts.astype(np.float32), shape.faces.astype(np.int32)
        for _ in range(6):
            if len(f) <= 1.01 * n_faces:
                break
            v, f = fast_simplification.simplify(v, f, target_reduction=1.0 - n_faces / len(f), agg=agg)
        v, f = np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
        if len(f) > 1.05 * n_faces or _non_manifold_edges(f)[0].shape[0] or _components(len(v), f)[0] != 1:
            continue
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        if used.all():
            return Shape(v, f, name=f"{shape.name}_dec{len(f)}")
    raise ShapeError(f"{shape._label()}: no decimation to about {n_verts} vertices stayed manifold and connected")


def marching_cubes_remesh(shape: Shape, pitch: float | None = None, *, sigma: float = 1.0,
                          n_verts: int | str | None = "input", extra_piece: bool = True, piece_size: float = 0.02,
                          seed: int = 0) -> tuple[Shape, np.ndarray]:
    """Remesh ``shape`` through a voxel grid and marching cubes, as scanner pipelines and users'
    FAUST remeshings do.

    The mesh is voxelised at ``pitch`` (trimesh ``voxelized(pitch).fill()``), the occupancy smoothed
    by a Gaussian of ``sigma`` voxels, and its 0.5 level set extracted by marching cubes
    (scikit-image). Only the largest extracted component is kept (smoothing can cut off a sliver);
    with ``n_verts`` it is then decimated (quadric edge collapse, :func:`~torchfmap.data.remesh.decimate`)
    to about that many vertices; with ``extra_piece`` one small closed blob floats just off the
    surface, so the result has exactly 2 connected components. Every component is closed.

    Args:
        shape: a closed triangle mesh (units of its file).
        pitch: voxel size in the shape's units; default ``0.005 ×`` the largest bounding-box extent
            (5 mm on a 1 m tall FAUST body: about 4–5× the input's vertices before decimation).
        sigma: Gaussian smoothing of the occupancy, in voxels (0: none; the surface then shows the
            voxel steps).
        n_verts: ``"input"`` to decimate to about ``shape.n_verts`` vertices, an int for that many,
            ``None`` to keep the marching-cubes resolution.
        extra_piece: add one small floating blob (radius ``piece_size × √area``), a second component.
        seed: where the blob goes.

    Returns:
        ``(new_shape, nearest)``: the remeshed :class:`Shape` and ``[new_shape.n_verts]`` int64, for
        each new vertex the nearest original vertex in space. This ground truth is a transfer by
        nearest vertex, not exact: it carries a quantisation of about half an edge length (and the
        surface moves by up to about a voxel); the blob's vertices get their nearest original vertex
        too, which is meaningless for evaluation beyond "near there".

    Raises:
        ImportError: scikit-image (``skimage``) or fast_simplification is missing.
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("marching_cubes_remesh() needs scikit-image: pip install scikit-image") from e
    import trimesh
    from scipy.ndimage import gaussian_filter

    if shape.faces is None:
        raise ValueError(f"{shape._label()}: marching_cubes_remesh needs a triangle mesh, not a point cloud")
    v0, f0 = shape.verts, shape.faces
    if pitch is None:
        pitch = 0.005 * float(np.ptp(v0, axis=0).max())
    mesh = trimesh.Trimesh(v0, f0, process=False)
    grid = mesh.voxelized(float(pitch)).fill()
    occ = np.asarray(grid.matrix, dtype=np.float64)
    pad = int(np.ceil(3 * sigma)) + 2
    occ = np.pad(occ, pad)
    if sigma > 0:
        occ = gaussian_filter(occ, sigma)
    mv, mf, _, _ = marching_cubes(occ, level=0.5, allow_degenerate=False)
    # Index space → world: the grid maps voxel index i to the centre grid.indices_to_points(i).
    origin = np.asarray(grid.indices_to_points(np.zeros((1, 3), dtype=np.int64)), dtype=np.float64)[0]
    mv = (mv - pad) * float(pitch) + origin
    mf = np.asarray(mf, dtype=np.int64)[:, ::-1]  # skimage winds inward for this level set: outward normals
    tm = trimesh.Trimesh(mv, mf, process=True)  # merges any coincident vertices
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
    parts = tm.split(only_watertight=False)
    if len(parts) > 1:
        tm = max(parts, key=lambda m: m.area)
    out = Shape(np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64),
                name=f"{shape.name}_mc")
    if n_verts is not None:
        target = shape.n_verts if n_verts == "input" else int(n_verts)
        if out.n_verts > 1.05 * target:
            out = _decimate_manifold(out, target)
    if extra_piece:
        rng = np.random.default_rng(seed)
        normals = _vertex_normals(out.verts, out.faces)
        s = int(rng.integers(out.n_verts))
        r = piece_size * float(np.sqrt(out.area()))
        bv, bf = floating_blob(out.verts[s] + normals[s] * 2.5 * r, r, subdivisions=1)
        out = Shape(np.vstack([out.verts, bv]), np.vstack([out.faces, bf + out.n_verts]), name=out.name)
    out.name = f"{shape.name}_mc"
    nearest = cKDTree(v0).query(out.verts)[1].astype(np.int64)
    return out, nearest
