"""Tangent vector fields as operators on functions (Azencot, Ben-Chen, Chazal, Ovsjanikov, SGP 2013).

A tangent field ``V`` acts on functions as the derivation ``D_V f = ⟨V, ∇f⟩``. In a reduced basis
``Φ`` ``[n, k]`` (M-orthonormal, ``Φᵀ M Φ = I``) it becomes a ``[k, k]`` matrix acting on
coefficient vectors, ``D_V (Φ a) ≈ Φ (D a)``, with

    ``D_ij = ∫_M φ_i ⟨V, ∇φ_j⟩ = Σ_f A_f φ̄_i(f) ⟨V_f, ∇φ_j|_f⟩``,

``V_f`` constant per face, ``∇φ_j|_f`` the gradient of the piecewise-linear interpolant of ``φ_j``
on face ``f``, ``φ̄_i(f)`` the mean of ``φ_i`` over the face's corners and ``A_f`` its area. The
sum is exact for the integral of ``φ_i ⟨V_f, ∇φ_j⟩`` over each face (the gradient is constant
there), and the lumped mass is the same face-area split, so ``D = Φᵀ M (M⁻¹ B) Φ = Φ⁺ (M⁻¹ B) Φ``.

What follows from this view, all on ``[k, k]`` matrices:

- :func:`operator_to_field`, the way back: a tangent field ``V`` satisfies ``V = (D_V x, D_V y,
  D_V z)`` for the coordinate functions, so the operator applied to the projected coordinates
  gives the field's three components;
- :func:`transport_field`: a functional map ``C_xy`` ``[k_y, k_x]`` carries the operator of a field
  on X to Y, ``D_y = C_xy D_x C_xy⁺``;
- :func:`flow` and :func:`advect`: ``exp(t D_V)`` composes a function with the flow of ``V``
  (``f ∘ φ_t``); advection carries the function along it (``f ∘ φ_{−t}``, the solution of
  ``∂_t f + ⟨V, ∇f⟩ = 0``).

Fields are in the units of the shape's vertices (for a :class:`~torchfmap.PreparedShape`, its
normalised vertices) per unit time; the operators in units of 1/time. Everything runs in the
dtype and on the device of the basis.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from .gradients import vertex_normals

if TYPE_CHECKING:
    from .spectral import SpectralBasis

__all__ = [
    "advect",
    "derivation_operator",
    "face_field",
    "face_gradients",
    "flow",
    "gradient_field",
    "operator_to_field",
    "transport_field",
]


class _MeshLike(Protocol):  # a Shape or a PreparedShape
    verts: np.ndarray
    faces: np.ndarray | None


def _mesh(shape: _MeshLike, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(verts [n, 3], faces [m, 3] int64)`` of a mesh as tensors of ``like``'s dtype and device."""
    if shape.faces is None:
        raise ValueError("vector fields need a triangle mesh, got a point cloud (no faces)")
    verts = torch.as_tensor(np.asarray(shape.verts), dtype=like.dtype, device=like.device)
    faces = torch.as_tensor(np.asarray(shape.faces), dtype=torch.int64, device=like.device)
    return verts, faces


def face_gradients(verts: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-face gradients of the hat functions of a triangle mesh.

    Args:
        verts: ``[n, 3]`` positions; faces: ``[m, 3]`` int64 triangles.

    Returns:
        ``(grads [m, 3, 3], areas [m], normals [m, 3])``: ``grads[f, c]`` is the gradient (units
        1/length, in the plane of the face) of the hat function of corner ``c`` of face ``f``, so
        that the gradient of a piecewise-linear ``u`` on ``f`` is ``Σ_c u[faces[f, c]] grads[f, c]``;
        the face areas (units length²) and unit normals.
    """
    v = verts[faces]  # [m, 3, 3]
    cross = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    double_area = torch.linalg.norm(cross, dim=1)
    if bool((double_area <= 0).any()):
        raise ValueError(f"{int((double_area <= 0).sum())} faces have zero area (clean the mesh first)")
    normals = cross / double_area[:, None]
    # The hat function of corner c rises across the opposite edge: its gradient is N × e_c / 2A
    # with e_c = v_{c+2} − v_{c+1} (counter-clockwise about N).
    opposite = v[:, [2, 0, 1]] - v[:, [1, 2, 0]]  # [m, 3, 3]
    grads = torch.linalg.cross(normals[:, None, :].expand_as(opposite), opposite, dim=2) / double_area[:, None, None]
    return grads, 0.5 * double_area, normals


def face_field(shape: _MeshLike, field: torch.Tensor | np.ndarray, *, location: str | None = None,
               like: torch.Tensor | None = None) -> torch.Tensor:
    """A field as one tangent vector per face ``[m, 3]``.

    Args:
        shape: a mesh (``Shape`` or ``PreparedShape``) with ``n`` vertices and ``m`` faces.
        field: ``[m, 3]`` per face or ``[n, 3]`` per vertex (units length/time). Per-vertex vectors
            are projected onto the vertex tangent planes (area-weighted vertex normals) and
            averaged over each face's corners; every face vector is then projected onto its face
            plane (the normal part is what ``⟨V, ∇f⟩`` ignores anyway).
        location: ``"faces"`` or ``"verts"`` where ``m == n`` makes the shape ambiguous, else inferred.
        like: a tensor whose dtype and device the result takes (default: float64 on the CPU, or the
            field's own if it is a floating tensor).
    """
    if like is None:
        own = isinstance(field, torch.Tensor) and field.is_floating_point()
        like = field if own else torch.zeros((), dtype=torch.float64)
    verts, faces = _mesh(shape, like)
    n, m = verts.shape[0], faces.shape[0]
    field = torch.as_tensor(field, dtype=like.dtype, device=like.device)
    if field.dim() != 2 or field.shape[1] != 3 or field.shape[0] not in (n, m):
        raise ValueError(f"field must be [n_faces={m}, 3] or [n_verts={n}, 3], got {list(field.shape)}")
    if location is None:
        if n == m:
            raise ValueError(f"the mesh has as many faces as vertices ({n}): say location='faces' or 'verts'")
        location = "faces" if field.shape[0] == m else "verts"
    if location not in ("faces", "verts"):
        raise ValueError(f"location must be 'faces' or 'verts', got {location!r}")
    if field.shape[0] != (m if location == "faces" else n):
        raise ValueError(f"a field on {location} needs {m if location == 'faces' else n} rows, got {field.shape[0]}")
    if not bool(torch.isfinite(field).all()):
        raise ValueError("field has non-finite values")
    if location == "verts":
        vn = torch.as_tensor(vertex_normals(np.asarray(shape.verts), np.asarray(shape.faces)),
                             dtype=like.dtype, device=like.device)
        field = field - (field * vn).sum(1, keepdim=True) * vn
        field = field[faces].mean(1)
    _, _, normals = face_gradients(verts, faces)
    return field - (field * normals).sum(1, keepdim=True) * normals


def _basis_on_faces(shape: _MeshLike, basis: SpectralBasis) -> tuple[torch.Tensor, ...]:
    """``(grad Φ [m, 3, k], face mean of Φ [m, k], areas [m], normals [m, 3])`` of a basis on a mesh."""
    evecs = basis.evecs
    verts, faces = _mesh(shape, evecs)
    if evecs.shape[0] != verts.shape[0]:
        raise ValueError(f"the basis has {evecs.shape[0]} vertices but the shape has {verts.shape[0]}")
    grads, areas, normals = face_gradients(verts, faces)
    corner = evecs[faces]  # [m, 3, k]
    return torch.einsum("mcx,mck->mxk", grads, corner), corner.mean(1), areas, normals


def derivation_operator(shape: _MeshLike, basis: SpectralBasis, field: torch.Tensor | np.ndarray, *,
                        location: str | None = None) -> torch.Tensor:
    """The derivation ``f ↦ ⟨V, ∇f⟩`` of a tangent field in a basis, ``D`` ``[k, k]`` (units 1/time).

    ``D_ij = ∫ φ_i ⟨V, ∇φ_j⟩`` (face-area-weighted, ``φ_i`` averaged on faces), so that for
    ``f = Φ a``, ``⟨V, ∇f⟩ ≈ Φ (D a)`` in the mass inner product. For a divergence-free field ``D``
    is antisymmetric up to discretisation; for a Killing field it commutes with ``diag(evals)``.

    Args:
        shape: the mesh the basis lives on (``Shape`` or ``PreparedShape``: ``verts`` ``[n, 3]``,
            ``faces`` ``[m, 3]``).
        basis: a :class:`~torchfmap.SpectralBasis` of the shape (``evecs`` ``[n, k]``, M-orthonormal).
        field: ``[m, 3]`` per face or ``[n, 3]`` per vertex (see :func:`face_field`), units length/time.
        location: ``"faces"`` or ``"verts"``, only needed when ``m == n``.

    Returns:
        ``D`` ``[k, k]`` in the basis's dtype and device (differentiable in ``field``).
    """
    grad_phi, phi_bar, areas, _ = _basis_on_faces(shape, basis)
    v = face_field(shape, field, location=location, like=basis.evecs)
    directional = torch.einsum("mx,mxk->mk", v, grad_phi)  # ⟨V_f, ∇φ_j⟩ [m, k]
    return (phi_bar * areas[:, None]).T @ directional


def operator_to_field(shape: _MeshLike, basis: SpectralBasis, D: torch.Tensor) -> torch.Tensor:
    """The tangent field ``[m, 3]`` whose derivation is ``D`` ``[k, k]`` (units length/time).

    For a tangent ``V``, ``⟨V, ∇x⟩ = V_x`` (the gradient of a coordinate is the tangent part of its
    axis), so ``V = (D_V x, D_V y, D_V z)``: ``D`` applied to the coefficients of the vertex
    coordinates, reconstructed on the vertices, averaged on faces and projected onto the face
    planes. This works on any topology (harmonic fields of a torus included), costs ``O(n k)``
    and is exact for fields whose components lie in the span of the basis; an operator that is
    not a derivation gives the field whose derivation best matches it on the coordinates.
    """
    if D.dim() != 2 or D.shape[0] != D.shape[1] or D.shape[0] != basis.k:
        raise ValueError(f"D must be [k, k] with k = {basis.k} (the basis size), got {list(D.shape)}")
    verts, faces = _mesh(shape, basis.evecs)
    coords = basis.project(verts)  # [k, 3]
    comps = basis.reconstruct(D.to(basis.evecs) @ coords)  # [n, 3] values of (D x, D y, D z)
    _, _, normals = face_gradients(verts, faces)
    v = comps[faces].mean(1)
    return v - (v * normals).sum(1, keepdim=True) * normals


def gradient_field(shape: _MeshLike, f: torch.Tensor | np.ndarray, *, rotated: bool = False) -> torch.Tensor:
    """The per-face gradient ``∇f`` ``[m, 3]`` of a piecewise-linear function ``f`` ``[n]``, or with
    ``rotated`` its quarter turn ``N × ∇f`` (divergence-free: it flows along the level sets of ``f``).

    Units: those of ``f`` per length. Result in ``f``'s dtype and device if ``f`` is a floating
    tensor, else float64 on the CPU.
    """
    like = f if isinstance(f, torch.Tensor) and f.is_floating_point() else torch.zeros((), dtype=torch.float64)
    verts, faces = _mesh(shape, like)
    f = torch.as_tensor(f, dtype=like.dtype, device=like.device)
    if f.shape != (verts.shape[0],):
        raise ValueError(f"f must be [n_verts={verts.shape[0]}], got {list(f.shape)}")
    grads, _, normals = face_gradients(verts, faces)
    g = torch.einsum("mc,mcx->mx", f[faces], grads)
    return torch.linalg.cross(normals, g) if rotated else g


def transport_field(C_xy: torch.Tensor, D_x: torch.Tensor, *, orthonormal: bool = False) -> torch.Tensor:
    """Carry the operator of a field on X to Y through a functional map: ``D_y = C_xy D_x C_xy⁺``.

    Args:
        C_xy: ``[k_y, k_x]`` functional map (coefficients on X → coefficients on Y, the package's
            convention).
        D_x: ``[k_x, k_x]`` derivation operator on X (:func:`derivation_operator`).
        orthonormal: use ``C_xyᵀ`` for the inverse (a map between isometric shapes with
            orthonormal bases), else the pseudo-inverse.

    Returns:
        ``D_y`` ``[k_y, k_y]``; :func:`operator_to_field` on Y turns it into a field there.
    """
    if C_xy.dim() != 2 or D_x.dim() != 2 or D_x.shape[0] != D_x.shape[1]:
        raise ValueError(f"C_xy must be [k_y, k_x] and D_x [k_x, k_x], got {list(C_xy.shape)} and {list(D_x.shape)}")
    if C_xy.shape[1] != D_x.shape[0]:
        raise ValueError(f"C_xy has k_x = {C_xy.shape[1]} columns but D_x is {D_x.shape[0]} x {D_x.shape[0]}")
    inverse = C_xy.T if orthonormal else torch.linalg.pinv(C_xy)
    return C_xy @ D_x @ inverse


def flow(D: torch.Tensor, a: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
    """``exp(t D) a``: coefficients of ``f ∘ φ_t``, ``φ_t`` the flow of the field of ``D``.

    Args:
        D: ``[k, k]`` derivation operator (units 1/time).
        a: ``[k]`` or ``[k, d]`` coefficients of the functions at time 0.
        t: a time, or ``[T]`` times.

    Returns:
        The shape of ``a`` for a scalar ``t``, else ``[T, *a.shape]``.
    """
    if D.dim() != 2 or D.shape[0] != D.shape[1]:
        raise ValueError(f"D must be a square [k, k] matrix, got {list(D.shape)}")
    if a.shape[0] != D.shape[0]:
        raise ValueError(f"a has {a.shape[0]} coefficients but D is {D.shape[0]} x {D.shape[0]}")
    t = torch.as_tensor(t, dtype=D.dtype, device=D.device)
    if t.dim() > 1:
        raise ValueError(f"t must be a scalar or [T] times, got shape {list(t.shape)}")
    expm = torch.linalg.matrix_exp(t.reshape(-1, 1, 1) * D)  # [T, k, k]
    out = expm @ (a.unsqueeze(-1) if a.dim() == 1 else a)
    out = out.squeeze(-1) if a.dim() == 1 else out
    return out[0] if t.dim() == 0 else out


def advect(shape: _MeshLike, basis: SpectralBasis, field: torch.Tensor | np.ndarray,
           f: torch.Tensor | np.ndarray, t: float | torch.Tensor, *, location: str | None = None) -> torch.Tensor:
    """A function on the vertices carried along a field for time ``t``: ``Φ exp(−t D_V) Φ⁺ f``.

    The result solves ``∂_t f + ⟨V, ∇f⟩ = 0`` in the basis: a bump moves in the direction of
    ``V`` (for the rotation ``V = ẑ × p``, counter-clockwise about z by the angle ``t``).

    Args:
        shape, basis, field, location: as :func:`derivation_operator`.
        f: ``[n]`` or ``[n, d]`` function(s) on the vertices.
        t: a time, or ``[T]`` times.

    Returns:
        ``[n]``/``[n, d]`` for a scalar ``t``, else ``[T, n]``/``[T, n, d]``: the advected
        functions, band-limited to the basis.
    """
    f = torch.as_tensor(f, dtype=basis.evecs.dtype, device=basis.evecs.device)
    D = derivation_operator(shape, basis, field, location=location)
    coeffs = flow(-D, basis.project(f), t)
    if f.dim() == 1 and coeffs.dim() == 2:  # [T, k] from several times
        return coeffs @ basis.evecs.T
    return basis.evecs @ coeffs
