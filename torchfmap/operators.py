"""Discrete Laplace–Beltrami operators: cotangent stiffness, lumped and FEM mass, point-cloud Laplacian.

Conventions: ``W`` is the positive semi-definite stiffness (``W = -L`` for the usual negative
cotangent Laplacian), ``M`` the mass; the generalized problem is ``W φ = λ M φ``.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.sparse as sp

from .errors import ShapeError

__all__ = ["cotan_stiffness", "mass_matrix", "laplacian_and_mass", "face_areas"]


class ShapeLike(Protocol):
    verts: np.ndarray
    faces: np.ndarray | None

#: Neighbours per point of the point-cloud Laplacian (Sharp & Crane 2020) unless a caller says
#: otherwise: robust_laplacian's default. A model records the count it was trained with
#: (``config["cloud_neighbors"]``), and point clouds are prepared with it for that model.
CLOUD_NEIGHBORS = 30


def _label(shape: ShapeLike) -> str:
    # Shape._label for a Shape (not imported: shape.py imports this module)
    return shape._label() if hasattr(shape, "_label") else "shape"


def face_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[m]`` areas of the triangles ``faces`` ``[m, 3]`` over ``verts`` ``[n, 3]`` (units²)."""
    v = verts[faces]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def cotan_stiffness(verts: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Cotangent stiffness ``W`` ``[n, n]`` (symmetric, PSD, rows sum to 0).

    ``W_ij = -(cot α_ij + cot β_ij) / 2`` for the angles opposite edge ``ij``. Dimensionless
    (invariant to uniform scaling of ``verts``).
    """
    n = verts.shape[0]
    v = verts[faces]  # [m, 3 corners, 3]
    W_rows, W_cols, W_vals = [], [], []
    for c in range(3):
        i, j = (c + 1) % 3, (c + 2) % 3  # edge (i, j) is opposite corner c
        u = v[:, i] - v[:, c]
        w = v[:, j] - v[:, c]
        cross = np.linalg.norm(np.cross(u, w), axis=1)
        cot = np.einsum("ij,ij->i", u, w) / np.maximum(cross, 1e-300)
        W_rows.append(faces[:, i])
        W_cols.append(faces[:, j])
        W_vals.append(-0.5 * cot)
    rows = np.concatenate(W_rows)
    cols = np.concatenate(W_cols)
    vals = np.concatenate(W_vals)
    off = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    off = off + off.T
    diag = -np.asarray(off.sum(1)).ravel()
    return (off + sp.diags(diag)).tocsr()


def mass_matrix(verts: np.ndarray, faces: np.ndarray, kind: str = "lumped") -> sp.csr_matrix | np.ndarray:
    """Mass of a triangle mesh (units²).

    Args:
        kind: ``"lumped"`` (barycentric: a third of the adjacent triangle areas per vertex),
            returned as a ``[n]`` vector; or ``"fem"`` (linear finite elements), a sparse ``[n, n]``.
    """
    n = verts.shape[0]
    a = face_areas(verts, faces)
    if kind == "lumped":
        return np.bincount(faces.ravel(), weights=np.repeat(a / 3.0, 3), minlength=n)
    if kind == "fem":
        rows = np.concatenate([faces[:, [0, 1, 2, 0, 1, 2, 0, 1, 2]].ravel()])
        cols = np.concatenate([faces[:, [0, 0, 0, 1, 1, 1, 2, 2, 2]].ravel()])
        local = np.array([2, 1, 1, 1, 2, 1, 1, 1, 2], dtype=np.float64) / 12.0
        vals = (a[:, None] * local[None, :]).ravel()
        return sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    raise ValueError(f"unknown mass kind {kind!r} (expected 'lumped' or 'fem')")


def laplacian_and_mass(
    shape: "ShapeLike", *, laplacian: str = "cotan", mass: str = "lumped", n_neighbors: int | None = None,
    cut_contacts: bool = False,
) -> tuple[sp.csr_matrix, np.ndarray | sp.csr_matrix]:
    """Stiffness ``W`` ``[n, n]`` and mass (``[n]`` lumped or ``[n, n]`` FEM) of a shape.

    Args:
        shape: anything with ``verts`` ``[n, 3]`` and ``faces`` ``[m, 3]`` or ``None`` (a
            :class:`~torchfmap.Shape`).
        laplacian: ``"cotan"`` (meshes) or ``"robust"`` (Sharp & Crane 2020 tufted Laplacian, for
            point clouds and non-manifold meshes; needs the ``robust_laplacian`` package). Point
            clouds always use ``"robust"``.
        mass: ``"lumped"`` or ``"fem"`` (FEM only with ``laplacian="cotan"``).
        n_neighbors: neighbourhood size of the point-cloud Laplacian (default :data:`CLOUD_NEIGHBORS`).
        cut_contacts: for a point cloud, remove the edges that join two surfaces which only touch
            (:func:`torchfmap.contacts.cut_contacts`); a mesh has none.

    A point cloud's operators do not depend on where it lies (they are built on its centred points).
    """
    if shape.faces is None or laplacian == "robust":
        try:
            import robust_laplacian
        except ImportError:  # pragma: no cover - depends on the environment
            raise ShapeError(
                f"{_label(shape)}: point clouds and laplacian='robust' need the robust_laplacian package "
                "(pip install robust_laplacian)"
            ) from None
        if mass != "lumped":
            raise ValueError("laplacian='robust' only provides a lumped mass")
        if shape.faces is None:
            # Built on the centred points: robust_laplacian's point-cloud operators move with the
            # cloud's position (FAUST_r 080 moved by 0.1: 40 % of the entries, the area by 0.5 %),
            # though not with its scale.
            points = np.asarray(shape.verts, dtype=np.float64)
            points = points - points.mean(0)
            L, M = robust_laplacian.point_cloud_laplacian(points, n_neighbors=n_neighbors or CLOUD_NEIGHBORS)
            if cut_contacts:
                from .contacts import cut_contacts as cut

                L = cut(points, L)[0]
        else:
            L, M = robust_laplacian.mesh_laplacian(shape.verts, shape.faces)
        return sp.csr_matrix(L), np.asarray(M.diagonal()).ravel()
    if laplacian != "cotan":
        raise ValueError(f"unknown laplacian {laplacian!r} (expected 'cotan' or 'robust')")
    return cotan_stiffness(shape.verts, shape.faces), mass_matrix(shape.verts, shape.faces, mass)
