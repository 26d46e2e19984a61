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
from .remesh import collapse

__all__ = ["ScanLike", "scan_like", "scan_like_with_info", "marching_cubes_remesh", "floating_blob", "topology"]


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


def topology(faces: np.ndarray, n_verts: int | None = None) -> dict:
    """Topology of a triangle mesh: ``{"components", "euler", "genus", "pinched", "boundary_edges",
    "non_manifold_edges"}``. ``euler`` is V − E + F over the referenced vertices; ``genus`` is
    ``(2·components − euler) / 2`` (meaningful for a closed, edge-manifold mesh without pinched
    vertices); ``pinched`` counts the vertices whose one-ring is not a single fan (a closed
    edge-manifold surface can still touch itself at such a vertex, lowering ``euler``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1 if n_verts is None else int(n_verts)
    used = np.unique(f)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # half-edges, face of each = row % F
    nf = f.shape[0]
    face_of = np.tile(np.arange(nf), 3)
    und = np.sort(he, axis=1)
    key = und[:, 0] * n + und[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    uniq, start, counts = np.unique(ks, return_index=True, return_counts=True)
    # fans: corners (face, vertex) joined across each edge shared by exactly two faces
    corner_id = np.arange(3 * nf).reshape(nf, 3)
    two = start[counts == 2]
    e1, e2 = order[two], order[two + 1]
    fa, fb = face_of[e1], face_of[e2]
    rows, cols = [], []
    for end in (0, 1):
        vtx = und[e1, end]
        ca = corner_id[fa, np.argmax(f[fa] == vtx[:, None], axis=1)]
        cb = corner_id[fb, np.argmax(f[fb] == vtx[:, None], axis=1)]
        rows.append(ca)
        cols.append(cb)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    adj = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(3 * nf, 3 * nf))
    n_fan, fan = connected_components(adj, directed=False)
    fans_per_vertex = np.zeros(n, np.int64)
    pairs = np.unique(np.stack([f.ravel(), fan], 1), axis=0)
    np.add.at(fans_per_vertex, pairs[:, 0], 1)
    comps = _components(n, f)[1]
    n_comp = int(np.unique(comps[used]).size)
    euler = int(used.size - uniq.size + nf)
    return {"components": n_comp, "euler": euler, "genus": (2 * n_comp - euler) / 2,
            "pinched": int((fans_per_vertex > 1).sum()), "boundary_edges": int((counts == 1).sum()),
            "non_manifold_edges": int((counts > 2).sum())}


def _decimate_manifold(shape: Shape, n_verts: int, euler: int | None = None) -> Shape:
    """Quadric decimation (fast_simplification, as :func:`~torchfmap.data.remesh.decimate`) to about
    ``n_verts`` vertices (``2 n_verts`` faces: a closed mesh of genus g has F = 2V + 4g − 4), keeping
    a manifold result: ``decimate``'s conservative schedule (``agg=2``) leaves a non-manifold edge on
    some marching-cubes bodies (FAUST_r 080 at every nearby face count), so other schedules are
    tried in turn and the first result that is edge-manifold, one component, without pinched
    vertices (every one-ring a single fan) and, with ``euler``, of that Euler characteristic is
    returned."""
    from ..errors import ShapeError

    n_faces = 2 * n_verts
    tried = []
    for agg in (2, 5, 3, 7, 1):
        v, f = collapse(shape.verts, shape.faces, n_faces, agg)
        if len(f) > 1.05 * n_faces or len(f) == 0:
            tried.append(f"agg={agg}: {len(f)} faces")
            continue
        top = topology(f, len(v))
        tried.append(f"agg={agg}: {top}")
        if (top["non_manifold_edges"] or top["boundary_edges"] or top["components"] != 1 or top["pinched"]
                or (euler is not None and top["euler"] != euler)):
            continue
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        if used.all():
            return Shape(v, f, name=f"{shape.name}_dec{len(f)}")
    raise ShapeError(f"{shape._label()}: no decimation to about {n_verts} vertices stayed manifold, connected, "
                     f"without pinched vertices" + (f" and of Euler characteristic {euler}" if euler is not None else "")
                     + f" ({'; '.join(tried)})")


def _winding_grid(verts: np.ndarray, faces: np.ndarray, origin: np.ndarray, pitch: float,
                  dims: tuple[int, int, int]) -> np.ndarray:
    """``[nx, ny, nz]`` int32 winding number of the closed mesh at the grid points
    ``origin + pitch · (i, j, k)``, by casting a ray along +z through every grid column and summing
    the signed crossings (+1 entering through a face whose normal points down, −1 leaving) below each
    point. Exact at the grid points (no dilation by a voxel, so parts a fraction of a voxel apart stay
    apart); the caller offsets the grid so that no ray meets an edge or vertex exactly."""
    nx, ny, nz = dims
    a, b, c = (verts[faces[:, i]] for i in range(3))
    d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = d != 0
    a, b, c, d = a[keep], b[keep], c[keep], d[keep]
    xy = np.stack([a[:, :2], b[:, :2], c[:, :2]], 1)
    lo = np.ceil((xy.min(1) - origin[:2]) / pitch).astype(np.int64)
    hi = np.floor((xy.max(1) - origin[:2]) / pitch).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [nx - 1, ny - 1])
    ni, nj = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    cnt = ni * nj
    t = np.repeat(np.arange(cnt.size), cnt)
    local = np.arange(t.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ii = lo[t, 0] + local // nj[t]
    jj = lo[t, 1] + local % nj[t]
    px, py = origin[0] + ii * pitch, origin[1] + jj * pitch
    at, bt, ct, dt = a[t], b[t], c[t], d[t]
    w0 = ((bt[:, 0] - px) * (ct[:, 1] - py) - (bt[:, 1] - py) * (ct[:, 0] - px)) / dt
    w1 = ((ct[:, 0] - px) * (at[:, 1] - py) - (ct[:, 1] - py) * (at[:, 0] - px)) / dt
    w2 = 1.0 - w0 - w1
    hit = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    z = (w0 * at[:, 2] + w1 * bt[:, 2] + w2 * ct[:, 2])[hit]
    sign = np.where(dt[hit] > 0, -1, 1).astype(np.int32)  # normal up: leaving (outward normals)
    k = np.ceil((z - origin[2]) / pitch).astype(np.int64)
    ok = k < nz
    k = np.maximum(k, 0)
    delta = np.zeros((nx, ny, nz), np.int32)
    np.add.at(delta, (ii[hit][ok], jj[hit][ok], k[ok]), sign[ok])
    return np.cumsum(delta, axis=2, dtype=np.int32)


def _surface_samples(verts: np.ndarray, faces: np.ndarray, spacing: float, cap: int = 3_000_000) -> np.ndarray:
    """Points on every triangle on a barycentric grid of about ``spacing`` (at most ``cap`` in all)."""
    a, b, c = (verts[faces[:, i]] for i in range(3))
    edge = max(float(np.linalg.norm(b - a, axis=1).max()), float(np.linalg.norm(c - b, axis=1).max()),
               float(np.linalg.norm(a - c, axis=1).max()))
    m = int(np.ceil(edge / spacing))
    m = max(1, min(m, int(np.sqrt(2 * cap / max(len(faces), 1)))))
    i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    sel = i + j <= m
    u, w = i[sel] / m, j[sel] / m
    pts = a[:, None] + u[None, :, None] * (b - a)[:, None] + w[None, :, None] * (c - a)[:, None]
    return np.vstack([pts.reshape(-1, 3), verts])


def _separate(verts: np.ndarray, faces: np.ndarray, gap: float, iters: int = 30) -> tuple[np.ndarray, int]:
    """``(verts', n_close)``: the vertices moved so that parts of the surface that touch, nearly
    touch or pass through each other (a hand sunk into a hip, an arm against the chest) come at
    least about ``gap`` apart: each vertex whose point ``gap / 2`` off along its normal lies inside
    the solid (winding number on a grid of ``gap / 2``) moves inward along its normal (a quarter of
    ``gap`` per iteration, the displacement smoothed over the one-ring). The connectivity is kept;
    ``n_close`` is the count of such vertices left after ``iters`` iterations (0 on success)."""
    from scipy.sparse import coo_matrix

    v = np.array(verts, dtype=np.float64)
    n = v.shape[0]
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    deg = np.asarray(adj.sum(1)).ravel()
    p = gap / 2
    bad = np.zeros(n, bool)
    for _ in range(iters + 1):
        lo, hi = v.min(0) - 3 * gap, v.max(0) + 3 * gap
        origin = lo + p * np.array([0.3183098861837907, 0.2718281828459045, 0.1414213562373095])
        dims = tuple(int(x) for x in np.ceil((hi - origin) / p).astype(np.int64) + 1)
        inside = _winding_grid(v, faces, origin, p, dims) != 0
        nrm = _vertex_normals(v, faces)
        q = np.clip(np.rint((v + 0.5 * gap * nrm - origin) / p).astype(np.int64), 0, np.array(dims) - 1)
        bad = inside[tuple(q.T)]
        if not bad.any():
            break
        d = bad.astype(np.float64)
        for _ in range(2):
            d = np.maximum(d, (d + adj @ d) / (1 + deg))
        v -= (0.25 * gap) * d[:, None] * nrm
    return v, int(bad.sum())


def _signed_distance_grid(verts: np.ndarray, faces: np.ndarray, pitch: float, pad: int = 3,
                          band: int = 2, carve: float = 2.3) -> tuple[np.ndarray, np.ndarray]:
    """``(field [nx, ny, nz] float32, origin [3])``: a signed distance (positive inside) on a grid of
    ``pitch`` around the mesh: its sign from the winding number (exact at every grid point), its
    magnitude the distance to dense surface samples within ``band`` voxels of a sign change (clamped
    to ``band`` voxels farther out). Where the mesh passes through itself (winding number 2: in a
    registration a hand can sink into a hip), the overlap and ``carve`` voxels around it are cut
    out of the solid, so each part gets a dent there and the parts stay apart: a union would join
    them into a handle at any resolution."""
    from scipy.ndimage import binary_dilation

    lo, hi = verts.min(0), verts.max(0)
    # An irrational sub-voxel offset: no z-ray passes exactly through a vertex or an edge.
    origin = lo - pad * pitch + pitch * np.array([0.3183098861837907, 0.2718281828459045, 0.1414213562373095])
    dims = tuple(int(x) for x in np.ceil((hi - origin) / pitch).astype(np.int64) + pad + 1)
    winding = np.abs(_winding_grid(verts, faces, origin, pitch, dims))
    inside = winding > 0
    overlap = winding > 1  # where the mesh passes through itself (a hand into a hip)
    del winding
    edge = np.zeros_like(inside)
    for ax in range(3):
        diff = np.diff(inside, axis=ax)
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[ax], sl_b[ax] = slice(0, -1), slice(1, None)
        edge[tuple(sl_a)] |= diff
        edge[tuple(sl_b)] |= diff
    near = binary_dilation(edge, iterations=band)
    idx = np.argwhere(near)
    tree = cKDTree(_surface_samples(verts, faces, pitch / 4))
    dist = tree.query(origin + idx * pitch)[0]
    field = np.full(inside.shape, band * pitch, np.float32)
    field[tuple(idx.T)] = np.minimum(dist, band * pitch)
    field[~inside] *= -1
    if overlap.any():
        # Carve the overlap and a margin of `carve` voxels around it out of the solid (CSG
        # intersection with the distance to it), so the two parts come apart instead of fusing.
        from scipy.ndimage import distance_transform_edt

        idx = np.argwhere(overlap)
        m = int(np.ceil(carve)) + band + 2
        lo_i = np.maximum(idx.min(0) - m, 0)
        hi_i = np.minimum(idx.max(0) + m + 1, overlap.shape)
        box = tuple(slice(a, b) for a, b in zip(lo_i, hi_i))
        dist_o = distance_transform_edt(~overlap[box]).astype(np.float32) * pitch
        field[box] = np.minimum(field[box], dist_o - carve * pitch)
    return field, origin


def marching_cubes_remesh(shape: Shape, pitch: float | None = None, *, sigma: float = 0.0,
                          n_verts: int | str | None = "input", extra_piece: bool = True, piece_size: float = 0.02,
                          seed: int = 0, retries: int = 2) -> tuple[Shape, np.ndarray]:
    """Remesh ``shape`` through a voxel grid and marching cubes, as scanner pipelines and users'
    FAUST remeshings do, keeping its topology.

    A signed distance field is computed on a grid of ``pitch``: its sign from the winding number of
    the mesh at every grid point (rays along z, exact: parts that nearly touch stay apart as long as
    a grid point falls between them), its magnitude the distance to the surface near it. Its zero
    level set is extracted by marching cubes (scikit-image) and only the largest component kept
    (a part thinner than a voxel can come off); with ``n_verts`` it is then decimated (quadric edge
    collapse) to about that many vertices. The topology of the result's main component (Euler
    characteristic, no pinched vertex, closed and edge-manifold) is checked against the input's
    largest component after marching cubes and after decimation; on a mismatch the grid is refined
    (``pitch / 1.5``, up to ``retries`` times) and a :class:`~torchfmap.errors.ShapeError` raised if
    it still differs (e.g. an input whose parts intersect). With ``extra_piece`` one small closed
    blob floats just off the surface, so the result has exactly 2 connected components.

    Args:
        shape: a closed triangle mesh (units of its file), outward or inward normals.
        pitch: grid spacing in the shape's units; default ``0.0025 ×`` the largest bounding-box
            extent (2.5 mm on a 1 m tall FAUST body).
        sigma: Gaussian smoothing of the signed distance field, in voxels (default 0: none; the
            field is already smooth, and smoothing can join parts that nearly touch: the topology
            check then refines the grid).
        n_verts: ``"input"`` to decimate to about ``shape.n_verts`` vertices, an int for that many,
            ``None`` to keep the marching-cubes resolution.
        extra_piece: add one small floating blob (radius ``piece_size × √area``), a second component.
        seed: where the blob goes.
        retries: how many times to refine the grid on a topology mismatch.

    Returns:
        ``(new_shape, nearest)``: the remeshed :class:`Shape` and ``[new_shape.n_verts]`` int64, for
        each new vertex the nearest original vertex in space. This ground truth is a transfer by
        nearest vertex, not exact: it carries a quantisation of about half an edge length; the
        blob's vertices get their nearest original vertex too, which is meaningless for evaluation
        beyond "near there".

    Raises:
        ImportError: scikit-image (``skimage``) or fast_simplification is missing.
        ShapeError: no grid down to ``pitch / 1.5**retries`` kept the input's topology.
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("marching_cubes_remesh() needs scikit-image: pip install scikit-image") from e
    import trimesh
    from scipy.ndimage import gaussian_filter

    from ..errors import ShapeError

    if shape.faces is None:
        raise ValueError(f"{shape._label()}: marching_cubes_remesh needs a triangle mesh, not a point cloud")
    v0, f0 = shape.verts, shape.faces
    # the input's topology (its largest component: the one kept)
    count, labels = _components(v0.shape[0], f0)
    main_label = np.bincount(labels[f0[:, 0]], minlength=count).argmax()
    want = topology(f0[labels[f0[:, 0]] == main_label], v0.shape[0])
    if want["boundary_edges"] or want["non_manifold_edges"]:
        raise ShapeError(f"{shape._label()}: marching_cubes_remesh needs a closed manifold mesh ({want})")
    if pitch is None:
        pitch = 0.0025 * float(np.ptp(v0, axis=0).max())
    target = None if n_verts is None else (shape.n_verts if n_verts == "input" else int(n_verts))
    history = []
    out = None
    # each grid first with the near-touching parts pushed apart, then (that can thin a part below a
    # voxel, e.g. an ear against the head) without
    for attempt, push in [(a, push) for a in range(retries + 1) for push in (True, False)]:
        p = float(pitch) / 1.5 ** attempt
        vs = _separate(v0, f0, 2.5 * p)[0] if push else v0
        field, origin = _signed_distance_grid(vs, f0, p, pad=int(np.ceil(3 * sigma)) + 3)
        if sigma > 0:
            field = gaussian_filter(field, sigma)
        mv, mf, _, _ = marching_cubes(field, level=0.0, allow_degenerate=False)
        mv = mv * p + origin
        mf = np.asarray(mf, dtype=np.int64)[:, ::-1]  # skimage winds inward for a field positive inside
        tm = trimesh.Trimesh(mv, mf, process=True)  # merges any coincident vertices
        tm.update_faces(tm.nondegenerate_faces())
        tm.remove_unreferenced_vertices()
        parts = tm.split(only_watertight=False)
        if len(parts) > 1:
            tm = max(parts, key=lambda m: m.area)
        if tm.volume < 0:
            tm.invert()
        cand = Shape(np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64),
                     name=f"{shape.name}_mc")
        top = topology(cand.faces, cand.n_verts)
        if top != {**want, "components": 1}:
            history.append(f"pitch {p:.4g}{' pushed apart' if push else ''}: marching cubes gave {top}")
            continue
        if target is not None and cand.n_verts > 1.05 * target:
            try:
                cand = _decimate_manifold(cand, target, euler=want["euler"])
            except ShapeError as e:
                history.append(f"pitch {p:.4g}{' pushed apart' if push else ''}: {e}")
                continue
        out = cand
        break
    if out is None:
        raise ShapeError(f"{shape._label()}: marching_cubes_remesh could not keep the input's topology {want}: "
                         + "; ".join(history))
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
