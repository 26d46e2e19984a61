"""Tangent frames and per-vertex gradient operators, and the operator bundle DiffusionNet consumes.

The gradient of a scalar function ``f`` ``[n]`` at vertex ``i`` is estimated in the tangent plane
of ``i`` by least squares over its neighbourhood (mesh 1-ring edges, or ``k`` nearest neighbours for
a point cloud), as in DiffusionNet (Sharp et al. 2022): with ``a_ij ∈ R²`` the edge ``v_j − v_i``
written in the tangent basis of ``i``, ``∇f(i) = argmin_g Σ_j (a_ijᵀ g − (f_j − f_i))²``. The result
is exact for functions linear in space on a flat neighbourhood. The two components form sparse
operators ``gradX``, ``gradY`` ``[n, n]`` (units 1/length); the 3D gradient is
``gradX f · basisX + gradY f · basisY``.

The operators of a prepared shape are built and cached by
:meth:`torchfmap.prepared.PreparedShape.diffusion_operators`. Only :func:`to_torch_sparse` imports
torch, so that the command line's background children build the arrays while torch loads.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    import torch


__all__ = [
    "vertex_normals",
    "tangent_frames",
    "neighbourhood_edges",
    "gradient_operators",
    "gradient_arrays",
    "to_torch_sparse",
    "DiffusionOperators",
]


def _knn(verts: np.ndarray, k: int) -> np.ndarray:
    """``[n, k]`` indices of the ``k`` nearest other points of each point."""
    from scipy.spatial import cKDTree

    k = min(k, verts.shape[0] - 1)
    _, idx = cKDTree(verts).query(verts, k=k + 1)
    # The point itself is normally column 0, but with duplicate points it may appear elsewhere.
    self_col = idx == np.arange(verts.shape[0])[:, None]
    keep = ~self_col
    keep[self_col.sum(1) == 0, -1] = False  # no self found: drop the farthest to keep k columns
    return idx[keep].reshape(verts.shape[0], k)


def _pca_normals(verts: np.ndarray, k: int = 30, enclosed: bool = True) -> np.ndarray:
    """``[n, 3]`` unit normals from the smallest principal direction of each kNN neighbourhood,
    pointing away from :func:`_inward_directions` (with ``enclosed=False``, or where that finds no
    inside, away from the centroid)."""
    nbr = _knn(verts, k)
    pts = verts[nbr] - verts[nbr].mean(1, keepdims=True)  # [n, k, 3]
    cov = np.einsum("nki,nkj->nij", pts, pts)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vecs[:, :, 0]
    inward = None
    if enclosed:
        spacing = float(np.median(np.linalg.norm(verts[nbr[:, 0]] - verts, axis=1)))
        inward = _inward_directions(verts, spacing)
    if inward is None:
        inward = verts.mean(0) - verts
    flip = np.einsum("ij,ij->i", normals, inward) > 0
    normals[flip] *= -1
    return normals


_MAX_VOXELS = 8_000_000


def _inward_directions(verts: np.ndarray, spacing: float) -> np.ndarray | None:
    """``[n, 3]`` a direction into the solid at each point of a cloud sampling a closed surface, or
    ``None`` where the cloud encloses no volume (an open scan).

    The points are thickened into a shell of radius ``r`` on a voxel grid; the outside is the
    component of the rest that holds the grid's corner, and the gradient of the distance to the
    outside points inward at every point, limbs and hands included. Orienting normals away from
    the centroid, as before, flipped 30–33 % of them on FAUST_r's point clouds, this 4–6 %
    (benchmarks/RESULTS.md): DiffusionNet's gradient features read the normal's sign as the
    surface's handedness, so flipped regions look mirrored to the network. ``r`` starts at twice
    the median spacing and grows until the shell closes (an inside of at least a tenth of what is
    not outside)."""
    from scipy import ndimage as ndi

    lo, hi = verts.min(0), verts.max(0)
    pitch = max(spacing / 2, float(np.prod(hi - lo + 8 * spacing) / _MAX_VOXELS) ** (1 / 3), 1e-12)
    for rel in (2.0, 2.5, 3.0, 4.0):
        r = max(rel * spacing, 1.5 * pitch)
        pad = int(np.ceil(r / pitch)) + 2
        origin = lo - pad * pitch
        dims = tuple(int(d) for d in np.ceil((hi - origin) / pitch).astype(np.int64) + pad + 1)
        occupied = np.zeros(dims, bool)
        occupied[tuple(np.rint((verts - origin) / pitch).astype(np.int64).T)] = True
        free = ndi.distance_transform_edt(~occupied) * pitch >= r
        labels, _ = ndi.label(free)
        outside = labels == labels[0, 0, 0]
        if (free & ~outside).sum() >= 0.1 * (~outside).sum():
            break
    else:
        return None
    depth = ndi.distance_transform_edt(~outside)
    at = ((verts - origin) / pitch).T
    return np.stack([ndi.map_coordinates(g, at, order=1) for g in np.gradient(depth)], 1)


def vertex_normals(verts: np.ndarray, faces: np.ndarray | None, *, k_neighbors: int = 30) -> np.ndarray:
    """Unit vertex normals ``[n, 3]`` (dimensionless).

    Meshes: the area-weighted average of the adjacent face normals (the sum of the unnormalised
    face cross products). Point clouds (``faces is None``): the PCA normal of the ``k_neighbors``
    nearest neighbours, oriented away from the solid the cloud encloses (away from the centroid
    for an open cloud). Vertices whose mesh normal vanishes fall
    back to the PCA normal.
    """
    verts = np.asarray(verts, dtype=np.float64)
    if faces is None:
        return _pca_normals(verts, k_neighbors)
    faces = np.asarray(faces, dtype=np.int64)
    v = verts[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # [m, 3], norm = 2 × area
    normals = np.zeros_like(verts)
    for c in range(3):
        np.add.at(normals, faces[:, c], fn)
    length = np.linalg.norm(normals, axis=1)
    scale = np.linalg.norm(fn, axis=1).max() if len(fn) else 1.0
    bad = length <= 1e-12 * scale
    if bad.any():
        # A few vertices of a mesh: the centroid rule, not a voxel pass over the whole shape.
        normals[bad] = _pca_normals(verts, k_neighbors, enclosed=False)[bad]
        length[bad] = 1.0
    return normals / length[:, None]


def tangent_frames(verts: np.ndarray, faces: np.ndarray | None, normals: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal frames ``[n, 3, 3]``: rows ``basisX``, ``basisY``, ``normal`` of each vertex.

    ``basisX`` is ``e_x`` (or ``e_y`` where the normal is near ``±e_x``) projected onto the
    tangent plane and normalised; ``basisY = normal × basisX`` (right-handed). The choice of
    ``basisX`` is arbitrary; DiffusionNet's gradient features are invariant to it.
    """
    if normals is None:
        normals = vertex_normals(verts, faces)
    normals = np.asarray(normals, dtype=np.float64)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    cand = np.zeros_like(normals)
    near_x = np.abs(normals[:, 0]) > 0.9
    cand[~near_x, 0] = 1.0
    cand[near_x, 1] = 1.0
    bx = cand - np.einsum("ij,ij->i", cand, normals)[:, None] * normals
    bx /= np.linalg.norm(bx, axis=1, keepdims=True)
    by = np.cross(normals, bx)
    return np.stack([bx, by, normals], axis=1)


def neighbourhood_edges(verts: np.ndarray, faces: np.ndarray | None, *, k_neighbors: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges ``(src, dst)`` (each ``[e]`` int64) of the gradient stencils.

    Meshes: every mesh edge in both directions (the 1-ring). Point clouds: each point to its
    ``k_neighbors`` nearest neighbours.
    """
    if faces is None:
        nbr = _knn(np.asarray(verts, dtype=np.float64), k_neighbors)
        src = np.repeat(np.arange(nbr.shape[0]), nbr.shape[1])
        return src, nbr.ravel().astype(np.int64)
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    e = np.unique(e, axis=0)
    return e[:, 0], e[:, 1]


def gradient_operators(
    verts: np.ndarray,
    faces: np.ndarray | None,
    frames: np.ndarray,
    *,
    k_neighbors: int = 30,
    eps: float = 1e-8,
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Tangent-plane gradient components ``(gradX, gradY)``, each sparse ``[n, n]`` (units 1/length).

    ``(gradX @ f)[i]`` and ``(gradY @ f)[i]`` are the components of the least-squares gradient of
    ``f`` at vertex ``i`` along ``frames[i, 0]`` and ``frames[i, 1]``, fitted over the neighbourhood
    of :func:`neighbourhood_edges`. Rows sum to zero (constants have zero gradient).

    Args:
        verts: ``[n, 3]`` positions.
        faces: ``[m, 3]`` triangles, or ``None`` for a point cloud (kNN stencils).
        frames: ``[n, 3, 3]`` from :func:`tangent_frames`.
        k_neighbors: stencil size for point clouds.
        eps: Tikhonov regularisation, relative to the mean eigenvalue of each stencil's 2×2 normal
            matrix ``Σ_j a_ij a_ijᵀ``, so that degenerate stencils (collinear neighbours) stay well
            posed; exactness on linear functions holds up to a relative error of about ``eps``.
    """
    verts = np.asarray(verts, dtype=np.float64)
    n = verts.shape[0]
    src, dst = neighbourhood_edges(verts, faces, k_neighbors=k_neighbors)
    e = verts[dst] - verts[src]  # [E, 3]
    ax = np.einsum("ij,ij->i", e, frames[src, 0])
    ay = np.einsum("ij,ij->i", e, frames[src, 1])
    # Per-vertex normal matrix G_i = Σ_j a_ij a_ijᵀ (2×2, symmetric).
    gxx = np.bincount(src, ax * ax, minlength=n)
    gxy = np.bincount(src, ax * ay, minlength=n)
    gyy = np.bincount(src, ay * ay, minlength=n)
    reg = eps * 0.5 * (gxx + gyy) + 1e-300
    gxx, gyy = gxx + reg, gyy + reg
    det = gxx * gyy - gxy * gxy
    det[~(det > 0)] = np.inf  # a vertex without neighbours: zero gradient rows
    ixx, ixy, iyy = gyy / det, -gxy / det, gxx / det
    # Edge weights w_ij = G_i⁻¹ a_ij: ∇f(i) = Σ_j w_ij (f_j − f_i).
    wx = ixx[src] * ax + ixy[src] * ay
    wy = ixy[src] * ax + iyy[src] * ay
    rows = np.concatenate([src, src])
    cols = np.concatenate([dst, src])

    def build(w: np.ndarray) -> sp.csr_matrix:
        m = sp.coo_matrix((np.concatenate([w, -w]), (rows, cols)), shape=(n, n)).tocsr()  # duplicates summed
        m.sort_indices()
        return m

    return build(wx), build(wy)


@dataclass
class DiffusionOperators:
    """Everything a DiffusionNet forward needs for one shape (torch tensors).

    Attributes:
        mass: ``[n]`` lumped vertex areas (units length²).
        evals: ``[k]`` Laplace–Beltrami eigenvalues, ascending (units 1/length²).
        evecs: ``[n, k]`` eigenvectors, ``evecsᵀ diag(mass) evecs = I``.
        gradX, gradY: sparse CSR ``[n, n]`` tangent gradient components (units 1/length).
        frames: ``[n, 3, 3]`` rows ``basisX``, ``basisY``, ``normal`` per vertex.
    """

    mass: torch.Tensor
    evals: torch.Tensor
    evecs: torch.Tensor
    gradX: torch.Tensor
    gradY: torch.Tensor
    frames: torch.Tensor

    @property
    def n(self) -> int:
        return int(self.mass.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    def as_args(self) -> tuple[torch.Tensor, ...]:
        """``(mass, evals, evecs, gradX, gradY)``, the operator arguments of ``DiffusionNet.forward``."""
        return self.mass, self.evals, self.evecs, self.gradX, self.gradY

    def to(self, *args, **kwargs) -> "DiffusionOperators":
        """Move/cast every tensor like :meth:`torch.Tensor.to`."""
        return DiffusionOperators(*(t.to(*args, **kwargs) for t in (self.mass, self.evals, self.evecs, self.gradX, self.gradY, self.frames)))


def gradient_arrays(verts: np.ndarray, faces: np.ndarray | None, *, k_neighbors: int = 30) -> dict[str, np.ndarray]:
    """Frames and gradient operators of a shape as arrays (what the cache stores).

    Returns:
        ``frames`` ``[n, 3, 3]`` (:func:`tangent_frames`) and the shared COO pattern ``rows``,
        ``cols`` ``[e]`` with the values ``vals_x``, ``vals_y`` ``[e]`` of ``gradX``, ``gradY``
        (:func:`gradient_operators`, units 1/length).
    """
    frames = tangent_frames(verts, faces)
    gx, gy = gradient_operators(verts, faces, frames, k_neighbors=k_neighbors)
    # Both are built from the same (row, col) list, so they share one CSR pattern: store it once.
    if not (np.array_equal(gx.indptr, gy.indptr) and np.array_equal(gx.indices, gy.indices)):
        raise RuntimeError("gradX and gradY sparsity patterns differ")  # cannot happen: same (row, col) input
    rows = np.repeat(np.arange(verts.shape[0], dtype=np.int64), np.diff(gx.indptr))
    return {"rows": rows, "cols": gx.indices.astype(np.int64), "vals_x": gx.data, "vals_y": gy.data, "frames": frames}


def to_torch_sparse(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, n: int, dtype: torch.dtype,
                    device: torch.device | str | None = None) -> torch.Tensor:
    """A sparse CSR tensor ``[n, n]`` from COO arrays (duplicates summed)."""
    import torch  # the arrays are built without it, so forked children can compute them while torch loads

    m = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    m.sort_indices()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.as_tensor(m.indptr, dtype=torch.int64),
            torch.as_tensor(m.indices, dtype=torch.int64),
            torch.as_tensor(m.data, dtype=dtype),
            size=(n, n),
            device=device,
        )
