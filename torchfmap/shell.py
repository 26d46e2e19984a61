"""A thin shell's Hessian and its vibration modes: the elastic basis (Hartwig, Sassen, Azencot, Rumpf,
Ben-Chen 2023), without torch (the matcher's frozen path reads it).

The lowest eigenvectors of the Hessian of a discrete shell energy at rest, ``H v = λ (M ⊗ I₃) v``,
are displacement fields ``[n, 3]``; their normal components are scalar functions that, unlike the
Laplacian's, see the embedding: creases and thin extremities carry the low modes. Used next to
the Laplacian eigenbasis, they make the hybrid bases of Bastian et al. (2024).

At rest the energy's Hessian is its Gauss–Newton part, so it is assembled from first derivatives:
- membrane: linear elasticity of each triangle (Lamé ``μ = λ = 1``) in its metric variation
  ``δg = Eᵀ D + Dᵀ E`` (``E`` the triangle's edge vectors, ``D`` their displacements);
- bending: ``Σ_e w ‖e‖² / (A₁ + A₂) ∇θ_e ∇θ_eᵀ`` over interior edges (``θ_e`` the dihedral angle,
  its gradient by Bridson, Marino and Fedkiw 2003), ``w`` the bending weight. On a unit-area
  shape, ``w ≪ 1`` is a thin shell: its softest modes bend without stretching.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .eigensolver import eigsh_smallest, fix_signs
from .gradients import vertex_normals

__all__ = ["BENDING_WEIGHT", "rigid_motions", "shell_hessian", "solve_elastic"]

#: Bending weight relative to the membrane on a unit-area shape (the elastic basis paper's default).
BENDING_WEIGHT = 1e-4
#: Rigid motions: the Hessian's kernel, left out of the basis.
RIGID_MODES = 6


def _membrane_blocks(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``[f, 9, 9]`` per-triangle Hessians of the linearised membrane energy (dofs vertex-major)."""
    p0, p1, p2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    G = np.stack([np.stack([(e1 * e1).sum(1), (e1 * e2).sum(1)], -1),
                  np.stack([(e1 * e2).sum(1), (e2 * e2).sum(1)], -1)], -2)
    area = 0.5 * np.sqrt(np.maximum(np.linalg.det(G), 0.0))
    Gi = np.linalg.inv(G)
    B = np.array([[[1.0, 0.0], [0.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]]])
    GB = np.einsum("fab,ibc->fiac", Gi, B)  # Gi B_i for the three entries of δg
    tr_pair = np.einsum("fiab,fjba->fij", GB, GB)
    tr = np.einsum("fiaa->fi", GB)
    # ε = ½ G⁻¹ δg, density μ tr(ε²) + λ/2 tr(ε)² (μ = λ = 1): its Hessian in (δg11, δg12, δg22).
    K = area[:, None, None] * (0.5 * tr_pair + 0.25 * tr[:, :, None] * tr[:, None, :])
    z = np.zeros_like(e1)
    # ∂δg/∂(u0, u1, u2): δg11 = 2 e1·d1, δg12 = e1·d2 + e2·d1, δg22 = 2 e2·d2 with d_i = u_i − u0.
    J = np.stack([np.concatenate([-2 * e1, 2 * e1, z], 1),
                  np.concatenate([-(e1 + e2), e2, e1], 1),
                  np.concatenate([-2 * e2, z, 2 * e2], 1)], 1)
    return np.einsum("fia,fij,fjb->fab", J, K, J)


def _interior_edges(F: np.ndarray) -> np.ndarray:
    """``[e, 4]`` ``(i, j, k, l)`` for every edge ``ij`` shared by triangles ``ijk`` and ``jil``."""
    f = F.shape[0]
    he = np.concatenate([F[:, [0, 1, 2]], F[:, [1, 2, 0]], F[:, [2, 0, 1]]])  # (from, to, opposite)
    key_fwd = he[:, 0].astype(np.int64) * (F.max() + 1) + he[:, 1]
    key_rev = he[:, 1].astype(np.int64) * (F.max() + 1) + he[:, 0]
    order = np.argsort(key_fwd)
    pos = np.searchsorted(key_fwd[order], key_rev)
    pos = np.minimum(pos, 3 * f - 1)
    twin = order[pos]
    has = (key_fwd[twin] == key_rev) & (he[:, 0] < he[:, 1])
    a, b = np.flatnonzero(has), twin[has]
    return np.stack([he[a, 0], he[a, 1], he[a, 2], he[b, 2]], 1)


def _bending_blocks(V: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``[e, 12, 12]`` Gauss–Newton Hessians ``‖e‖²/(A₁+A₂) ∇θ ∇θᵀ`` of the dihedral angles of
    ``edges`` ``(i, j, k, l)`` (dofs in the order i, j, k, l)."""
    x3, x4, x1, x2 = (V[edges[:, c]] for c in range(4))
    E = x4 - x3
    elen = np.linalg.norm(E, axis=1)
    N1 = np.cross(x1 - x3, x1 - x4)
    N2 = np.cross(x2 - x4, x2 - x3)
    n1sq, n2sq = (N1 * N1).sum(1), (N2 * N2).sum(1)
    a1, a2 = N1 / n1sq[:, None], N2 / n2sq[:, None]
    t = E / elen[:, None]
    u1 = elen[:, None] * a1
    u2 = elen[:, None] * a2
    u3 = ((x1 - x4) * t).sum(1)[:, None] * a1 + ((x2 - x4) * t).sum(1)[:, None] * a2
    u4 = -((x1 - x3) * t).sum(1)[:, None] * a1 - ((x2 - x3) * t).sum(1)[:, None] * a2
    grad = np.concatenate([u3, u4, u1, u2], 1)  # dofs of i, j, k, l
    areas = 0.5 * (np.sqrt(n1sq) + np.sqrt(n2sq))
    w = elen ** 2 / areas
    return w[:, None, None] * grad[:, :, None] * grad[:, None, :]


def _assemble(blocks: np.ndarray, verts: np.ndarray, n: int) -> sp.csr_matrix:
    dof = (3 * verts[:, :, None] + np.arange(3)).reshape(len(verts), -1)
    rows = np.repeat(dof, dof.shape[1], axis=1).ravel()
    cols = np.tile(dof, (1, dof.shape[1])).ravel()
    return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * n, 3 * n))


def rigid_motions(verts: np.ndarray) -> np.ndarray:
    """``[3n, 6]``: the infinitesimal rigid motions as vertex-major displacement fields (three
    translations, then the rotations about the axes through the origin); the kernel of
    :func:`shell_hessian`."""
    V = np.asarray(verts, dtype=np.float64)
    translations = [np.tile(np.eye(3)[c], len(V)) for c in range(3)]
    return np.stack(translations + [np.cross(np.eye(3)[c], V).ravel() for c in range(3)], axis=1)


def shell_hessian(verts: np.ndarray, faces: np.ndarray, bending: float = BENDING_WEIGHT) -> sp.csr_matrix:
    """``[3n, 3n]`` Hessian of the discrete shell energy at rest (dofs vertex-major: ``3 i + c``).

    Args:
        verts: ``[n, 3]`` float64 (units: length); faces: ``[f, 3]``; bending: the bending weight
            (units length², against the membrane's 1; see the module docstring).

    Returns:
        symmetric positive semi-definite sparse matrix whose kernel holds the six rigid motions
        (and no more on a closed or open mesh that is not flat: a flat patch also bends freely at
        ``bending = 0``).
    """
    V = np.asarray(verts, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    n = V.shape[0]
    H = _assemble(_membrane_blocks(V, F), F, n)
    if bending > 0:
        edges = _interior_edges(F)
        H = H + bending * _assemble(_bending_blocks(V, edges), edges, n)
    return ((H + H.T) * 0.5).tocsr()


def solve_elastic(verts: np.ndarray, faces: np.ndarray, mass: np.ndarray, k: int, bending: float = BENDING_WEIGHT,
                  label: str = "the mesh") -> tuple[np.ndarray, np.ndarray]:
    """``(evals [k], evecs [n, k])``: the elastic basis of a mesh.

    Solves ``H v = λ (M ⊗ I₃) v`` (:func:`shell_hessian`, ``mass`` ``[n]`` the lumped mass) for the
    softest modes, with the six rigid ones given as its kernel (:func:`rigid_motions`), drops
    those and keeps each mode's normal part, made
    M-orthogonal to the columns before it (Gram–Schmidt in the mode order, so the basis grows
    through the softest modes first, as ZoomOut expects). A mode whose normal part the softer ones
    already span (an in-plane stretch) is skipped. ``evals``: the kept modes' eigenvalues (units
    1/area on a unit-area shape; what the solve's commutativity mask compares); signs fixed so that
    each column's largest-magnitude entry is positive.
    """
    verts = np.asarray(verts, dtype=np.float64)
    H = shell_hessian(verts, faces, bending)
    normals = vertex_normals(verts, faces)
    n = verts.shape[0]
    for extra in (max(8, k // 4), max(32, k)):
        want = min(k + RIGID_MODES + extra, 3 * n - 1)
        evals, modes = eigsh_smallest(H, np.repeat(mass, 3), want, kernel=rigid_motions(verts))
        normal_parts = np.einsum("nc,ncj->nj", normals, modes[:, RIGID_MODES:].reshape(n, 3, -1))
        Q, kept = _ordered_orthonormal(normal_parts, mass, k)
        if Q is not None:
            return evals[RIGID_MODES:][kept], fix_signs(Q)
    raise ValueError(f"{label}: the normal parts of its {want - RIGID_MODES} softest elastic modes span fewer "
                     f"than {k} functions")


def _ordered_orthonormal(F: np.ndarray, mass: np.ndarray, k: int, rtol: float = 1e-3):
    """``(Q [n, k], kept [k])``: modified Gram–Schmidt in the M inner product over the columns of
    ``F`` in order, skipping a column whose remainder is below ``rtol`` of its norm; ``(None,
    None)`` if fewer than ``k`` columns survive."""
    Q, kept = [], []
    for j in range(F.shape[1]):
        v = F[:, j].copy()
        norm0 = np.sqrt(v @ (mass * v))
        for q in Q:
            v -= (q @ (mass * v)) * q
        for q in Q:  # twice is enough
            v -= (q @ (mass * v)) * q
        norm = np.sqrt(v @ (mass * v))
        if norm > rtol * norm0:
            Q.append(v / norm)
            kept.append(j)
            if len(Q) == k:
                return np.stack(Q, 1), np.array(kept)
    return None, None
