"""Partial functional maps (after Rodolà et al. 2017, "Partial functional correspondence", CGF).

A part Y of a full shape X (both at the same scale: prepare the part with the full shape's
``scale``) is matched to X. Conventions are the package's, with X = FULL and Y = PART:

- ``p2p_yx`` ``[n_y]``: for each part vertex, its full vertex;
- ``C_xy`` ``[k_y, k_x]`` = ``Φ_y⁺ Π_yx Φ_x`` pulls functions on the full shape back to the part.

Why the map is rectangular and slanted: the part has area ``r·area(X)``, so by Weyl's law
(``λ_i ≈ 4π i / area``) its ``i``-th eigenvalue is about the full shape's ``(i/r)``-th. A full
eigenfunction ``φ_j`` restricted to the part has the frequency ``λ^x_j`` and lives on the part's
first ``≈ r·j`` eigenfunctions: the first ``k_x`` full functions need only ``k_y ≈ r·k_x`` part
functions (the map's rank), and ``C`` concentrates along the line ``i ≈ (k_y/k_x) j``.

The solve alternates (as the paper does) between

- ``C`` with the membership ``v`` fixed: descriptors pulled back from X to Y must agree with the
  part's (weighted so that the part's boundary, where spectral descriptors change, counts less),
  descriptors on Y pushed forward by ``Cᵀ`` must agree with the full shape's restricted by ``v``
  (``Cᵀ Φ_yᵀ M_y F ≈ Φ_xᵀ M_x (v ⊙ G)``), plus the Laplacian-commutativity mask (whose eigenvalues,
  at the shared scale, already slant), a slant mask, and descriptor-commutativity and
  orientation-preserving terms measured in the part's interior (boundary-weighted on the part);
- ``v`` ``[n_x]`` with ``C`` fixed: the same push-forward term, ``∫ v ≈ area(Y)``, smoothness
  ``vᵀ W v`` (a Dirichlet energy, the simpler stand-in for the paper's total-variation term) and
  ``0 ≤ v ≤ 1``, by projected accelerated gradient.

Then a partial ZoomOut grows ``k_x`` with ``k_y`` following the part's spectrum, extracting the
point map only among full vertices inside the estimated region (``v > 0.5``) and re-estimating
``v`` from the map as it sharpens. Last, geodesic trilateration
(:func:`~torchfmap.fmap.distances.geodesic_refine`, anchored away from the cut) moves back the
regions the spectral steps sent astray, where the rest of the part is right, and the partial
ZoomOut runs once more from the corrected map to smooth what trilateration leaves coarse.

What was measured while building it (FAUST_r, a part of one pose to another pose of the person):
spectral descriptors are what limits it. Low-energy WKS are global and a cut changes them
everywhere; with ideal descriptors (the full shape's, pulled back) the same solve + ZoomOut gives
1.4 (×100 geodesic error) where the real part's WKS give 4–40 depending on the cut, hence
:func:`partial_wks` (upper energies only) and the boundary weights. Unweighted orientation
operators of a part pushed the map towards the left–right flip (hence
:func:`~torchfmap.fmap.orientation_operators` with the part's ``weights``).

Which ``k_init`` and WKS energy range avoid that failure (a whole region, often a limb, sent to
the wrong place) varies from cut to cut, so :func:`match_partial` by default solves a few
candidates (:data:`AUTO_CANDIDATES`) and keeps the one with the lowest ground-truth-free
:func:`candidate_score`: the metric distortion of the map (heat-method geodesics on both meshes)
plus a small orientation term (:func:`~torchfmap.symmetry.orientation_score`, which rejects
left–right flips, isometries the distortion cannot see). Maps found another way compete too
(``extra_maps``: the matcher adds, for a part with holes, the part with its holes filled matched
as a whole shape, :func:`~torchfmap.data.partial.fill_holes`). With a network's features
(``agreement``), each score is multiplied by how far the map strays from the features
(:func:`feature_disagreement`): the distortion alone ranks some wrong maps, nearly isometric, first.

Everything is float64-safe and device-agnostic (tensors follow the bases' dtype and device); the
features are any per-vertex functions (spectral descriptors or a network's features).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..defaults import PARTIAL_GEODESIC_ITERS, PARTIAL_K_FINAL, PARTIAL_K_INIT
from ..operators import face_areas
from ..timing import StageTimer
from .convert import knn, pointmap_to_fmap
from .distances import _np, geodesic_anchors, geodesic_refine, heat_solver, metric_distortion
from .solve import (
    _effective_descriptors,
    descriptor_commutativity_operators,
    laplacian_mask,
    orientation_operators,
)

__all__ = [
    "PartialResult",
    "area_ratio",
    "AUTO_CANDIDATES",
    "boundary_weights",
    "candidate_score",
    "estimate_rank",
    "feature_disagreement",
    "match_partial",
    "membership_from_pointmap",
    "metric_distortion",
    "nearest_feature_distances",
    "partial_pointmap",
    "partial_wks",
    "partial_zoomout",
    "slant_mask",
    "solve_partial_fmap",
    "update_membership",
]


@dataclass
class PartialResult:
    """What :func:`match_partial` returns.

    Attributes:
        p2p_part2full: ``[n_part]`` int64, for each part vertex its full vertex (``p2p_yx``).
        fmap: ``C_xy`` ``[k_part, k_full]``: full coefficients → part coefficients (after refinement).
        membership: ``[n_full]`` in ``[0, 1]``, the soft indicator of the region the part covers.
        rank: ``k_part`` of the solved (initial) map, estimated from the area ratio.
        area_ratio: ``area(part) / area(full)``.
        timings: seconds per stage.
    """

    p2p_part2full: torch.Tensor
    fmap: torch.Tensor
    membership: torch.Tensor
    rank: int
    area_ratio: float
    timings: dict[str, float] = field(default_factory=dict)
    candidates: list[dict] = field(default_factory=list)


# --------------------------------------------------------------------------------- rank and slant
def area_ratio(mass_part: torch.Tensor, mass_full: torch.Tensor) -> float:
    """``area(part) / area(full)`` from the lumped masses ``[n_part]``, ``[n_full]`` (same scale)."""
    return float(mass_part.sum() / mass_full.sum())


def estimate_rank(evals_part: torch.Tensor, evals_full: torch.Tensor, ratio: float | None = None,
                  method: str = "weyl") -> int:
    """The number of part eigenfunctions the first ``k_full = len(evals_full)`` full ones map to.

    Args:
        evals_part: ``[k_p]`` part eigenvalues (units 1/area, at the full shape's scale).
        evals_full: ``[k_full]`` full eigenvalues.
        ratio: ``area(part)/area(full)`` (needed by ``"weyl"``).
        method: ``"weyl"``: ``round(ratio · k_full)`` (Weyl's law ``λ_i ≈ 4π i / area``);
            ``"spectrum"``: the number of part eigenvalues not above the largest full one (the
            paper's count, which also sees what the boundary does to the part's spectrum).

    Returns:
        the rank, in ``[1, k_p]``.
    """
    k_p = int(evals_part.shape[-1])
    if method == "weyl":
        if ratio is None:
            raise ValueError("method 'weyl' needs the area ratio")
        r = round(float(ratio) * int(evals_full.shape[-1]))
    elif method == "spectrum":
        r = int((evals_part <= evals_full.max() * (1 + 1e-9)).sum())
    else:
        raise ValueError(f"unknown method {method!r} (expected 'weyl' or 'spectrum')")
    return max(1, min(r, k_p))


def slant_mask(k_part: int, k_full: int, slope: float | None = None, width: float = 3.0, *,
               dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """Penalty ``S`` ``[k_part, k_full]`` in ``[0, 1)``: 0 on the line ``i = slope · j`` (indices
    from 0), rising as ``1 − exp(−d²/width²)`` with the distance ``d`` (in index units) to it.

    ``slope`` defaults to ``k_part / k_full`` (the rectangle's diagonal: a map whose ``k_part`` is
    the estimated rank); for a square map of a part, pass the area ratio.
    """
    s = k_part / k_full if slope is None else float(slope)
    i = torch.arange(k_part, dtype=dtype, device=device)[:, None]
    j = torch.arange(k_full, dtype=dtype, device=device)[None, :]
    d = (i - s * j).abs() / math.sqrt(1.0 + s * s)
    return 1.0 - torch.exp(-(d / width) ** 2)


def boundary_weights(verts: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor, radius: float = 0.1,
                     floor: float = 0.05) -> torch.Tensor:
    """``[n]`` weights in ``[floor, 1]``: ``1 − exp(−(d/radius)²)`` of the distance ``d`` along
    edges to the mesh's boundary (units of ``verts``; all ones for a closed mesh).

    Spectral descriptors of a part differ from its full shape's near the cut (Neumann boundary
    conditions change every eigenfunction there): the paper down-weights the boundary, as this does.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    v = np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64)
    n = v.shape[0]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    bnd = np.unique(uniq[count == 1])
    if bnd.size == 0:
        return torch.ones(n, dtype=torch.float64)
    w = np.linalg.norm(v[uniq[:, 0]] - v[uniq[:, 1]], axis=1)
    g = sp.coo_matrix((w, (uniq[:, 0], uniq[:, 1])), shape=(n, n)).tocsr()
    d = dijkstra(g, directed=False, indices=bnd, min_only=True)
    return torch.as_tensor(np.maximum(floor, 1.0 - np.exp(-(d / radius) ** 2)), dtype=torch.float64)


def partial_wks(basis_part, basis_full, n_energies: int = 100, first: int = 40, step: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """``(desc_part [n_y, d], desc_full [n_x, d])``: WKS of both shapes on the full shape's energy
    grid and normalisation (:func:`~torchfmap.descriptors.spectral_descriptors` with ``reference``),
    keeping energies ``first, first + step, …`` of ``n_energies``.

    Why only the upper energies: low-energy WKS are global and a cut changes them everywhere (on
    FAUST_r, a 26 % cut: relative error 0.75–2 near the cut, 0.1–0.3 far from it); from about the
    40th of 100 energies on a 200-eigenpair grid they are local enough. Use bases of about 200
    eigenpairs (the part's at the full shape's scale).
    """
    from ..descriptors import spectral_descriptors

    full = spectral_descriptors(basis_full, "wks", n_energies, 1)[:, first::step]
    part = spectral_descriptors(basis_part, "wks", n_energies, 1, reference=basis_full)[:, first::step]
    return part, full


# ------------------------------------------------------------------------------------ the C-step
def _with_constant(feat: torch.Tensor) -> torch.Tensor:
    # The constant function is the part's indicator once pushed forward: it ties C to v.
    return torch.cat([torch.ones_like(feat[:, :1]), feat], 1)


def solve_partial_fmap(
    evecs_full: torch.Tensor, mass_full: torch.Tensor, evals_full: torch.Tensor,
    evecs_part: torch.Tensor, mass_part: torch.Tensor, evals_part: torch.Tensor,
    desc_full: torch.Tensor, desc_part: torch.Tensor, *,
    membership: torch.Tensor | None = None,
    weights_part: torch.Tensor | None = None,
    w_pull: float = 1.0, w_push: float = 1.0, w_lap: float = 1e-2, w_slant: float = 1e-2, slant_width: float = 3.0,
    w_orient: float = 0.0, orient_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
    w_dcomm: float = 0.0, dcomm_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """The C-step: exact minimiser ``C_xy`` ``[k_y, k_x]`` of the partial energy with ``v`` fixed.

    Sizes come from the bases given: ``k_x = evecs_full.shape[1]``, ``k_y = evecs_part.shape[1]``
    (pass ``k_y`` = :func:`estimate_rank`). The energy (each term divided by the mean diagonal of
    its Hessian, so weights are relative, as in :func:`~torchfmap.fmap.solve_fmap`):

    - pull: ``Σ_y m_y w_y ‖(Φ_y C Φ_xᵀ M_x G)(y) − F(y)‖²``: full descriptors pulled back to the
      part, compared pointwise with the weights ``w`` (small at the boundary);
    - push (only with ``membership``): ``‖Cᵀ Φ_yᵀ M_y F₁ − Φ_xᵀ M_x (v ⊙ G₁)‖²`` with ``F₁, G₁`` the
      descriptors and the constant function;
    - Laplacian mask (resolvent, on the shared-scale eigenvalues) and slant mask
      (:func:`slant_mask`) ``Σ_ij D_ij C_ij²``;
    - orientation: ``Σ_f ‖Q C O^x_f − O^y_f C‖²`` with ``orient_ops = (O_x [d, k_x, k_x], O_y [d, k_y, k_y])``,
      ``Q = Φ_yᵀ M_y diag(w) Φ_y`` and ``O_y`` weighted the same way
      (:func:`~torchfmap.fmap.orientation_operators` with the part's ``weights``): commutativity measured in the part's interior;
    - descriptor commutativity: the same with ``dcomm_ops = (X_f, Y_f)``, ``X_f = Φ_xᵀ M_x diag(g_f) Φ_x``
      and ``Y_f = Φ_yᵀ M_y diag(w f_f) Φ_y`` (:func:`~torchfmap.fmap.descriptor_commutativity_operators`
      of ``w ⊙ desc_part``).

    Args:
        evecs_full ``[n_x, k_x]``, mass_full ``[n_x]``, evals_full ``[k_x]``; the same for the part.
        desc_full ``[n_x, d]``, desc_part ``[n_y, d]``: per-vertex features, comparable values.
        membership: ``[n_x]`` in ``[0, 1]`` or ``None``; weights_part: ``[n_y]`` or ``None`` (ones).

    Returns:
        ``C_xy`` ``[k_y, k_x]``.
    """
    phi_x, phi_y = evecs_full, evecs_part
    kx, ky = phi_x.shape[1], phi_y.shape[1]
    dt = phi_x.dtype
    G, F = desc_full.to(dt), desc_part.to(dt)
    w = torch.ones_like(mass_part) if weights_part is None else weights_part.to(mass_part)
    B = phi_x.T @ (mass_full[:, None] * G)  # [k_x, d]
    Q = phi_y.T @ ((mass_part * w)[:, None] * phi_y)  # [k_y, k_y]
    p_eff = _effective_descriptors(B, phi_y.T @ (mass_part[:, None] * F))
    H_pull = torch.kron(Q, B @ B.T)  # row-major vec(C): C[i, :] is contiguous
    g_pull = (phi_y.T @ ((mass_part * w)[:, None] * F) @ B.T).reshape(-1)
    scale = float(torch.diagonal(H_pull).mean()) or 1.0
    H = (w_pull * p_eff / scale) * H_pull
    g = (w_pull * p_eff / scale) * g_pull
    if membership is not None and w_push > 0:
        A1 = phi_y.T @ (mass_part[:, None] * _with_constant(F))  # [k_y, d+1]
        B1 = phi_x.T @ ((mass_full * membership.to(dt))[:, None] * _with_constant(G))  # [k_x, d+1]
        eye_x = torch.eye(kx, dtype=dt, device=phi_x.device)
        # ‖Cᵀ A − B‖² = Σ_j ‖Aᵀ C[:, j] − B[j]‖²: Hessian A Aᵀ ⊗ I, gradient A Bᵀ.
        H_push = torch.kron(A1 @ A1.T, eye_x)
        s_push = float(torch.diagonal(H_push).mean()) or 1.0
        H = H + (w_push * p_eff / s_push) * H_push
        g = g + (w_push * p_eff / s_push) * (A1 @ B1.T).reshape(-1)
    D = laplacian_mask(evals_full, evals_part, "resolvent")
    H = H + torch.diag((w_lap / max(float(D.mean()), 1e-300)) * D.reshape(-1))
    if w_slant > 0:
        S = slant_mask(ky, kx, width=slant_width, dtype=dt, device=phi_x.device)
        H = H + torch.diag((w_slant / max(float(S.mean()), 1e-300)) * S.reshape(-1))
    if w_orient > 0 and orient_ops is not None:
        Ox, Oy = (o.to(dt) for o in orient_ops)
        Ox, Oy = Ox[:, :kx, :kx], Oy[:, :ky, :ky]
        H_or = _weighted_commutator_normal(Q, Ox, Oy)
        H = H + (w_orient * p_eff / (float(torch.diagonal(H_or).mean()) or 1.0)) * H_or
    if w_dcomm > 0 and dcomm_ops is not None:
        Xf, Yf = (o.to(dt) for o in dcomm_ops)
        H_dc = _weighted_commutator_normal(Q, Xf[:, :kx, :kx], Yf[:, :ky, :ky])
        H = H + (w_dcomm * p_eff / (float(torch.diagonal(H_dc).mean()) or 1.0)) * H_dc
    return torch.linalg.solve(H, g).reshape(ky, kx)


def _weighted_commutator_normal(Q: torch.Tensor, X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """``Σ_f L_fᵀL_f`` for ``vec_r(Q C X_f − Y_f C) = L_f vec_r(C)``, ``L = Q⊗X_fᵀ − Y_f⊗I``.

    Q ``[k_y, k_y]`` (the part's weighted Gram matrix: the commutator is measured in the part's
    interior), X ``[F, k_x, k_x]``, Y ``[F, k_y, k_y]``. Expanded: ``QᵀQ⊗XXᵀ + YᵀY⊗I − QᵀY⊗X − YᵀQ⊗Xᵀ``.
    """
    kx, ky = X.shape[-1], Y.shape[-1]
    eye_x = torch.eye(kx, dtype=X.dtype, device=X.device)
    H = torch.kron(Q.T @ Q, (X @ X.transpose(-1, -2)).sum(0)) + torch.kron((Y.transpose(-1, -2) @ Y).sum(0), eye_x)
    QY = Q.T @ Y  # [F, k_y, k_y]
    cross = torch.einsum("fij,fkl->ikjl", QY, X)
    cross = cross + cross.permute(2, 3, 0, 1)  # the transposed term YᵀQ ⊗ Xᵀ
    return H - cross.reshape(ky * kx, ky * kx)


# ------------------------------------------------------------------------------------ the v-step
def _sparse(W, like: torch.Tensor) -> torch.Tensor:
    if isinstance(W, torch.Tensor):
        return W.to(dtype=like.dtype, device=like.device)
    coo = W.tocoo()
    idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.int64, device=like.device)
    return torch.sparse_coo_tensor(idx, torch.as_tensor(coo.data, dtype=like.dtype, device=like.device), coo.shape,
                                   check_invariants=True).coalesce()


def update_membership(
    C_xy: torch.Tensor, evecs_full: torch.Tensor, mass_full: torch.Tensor,
    evecs_part: torch.Tensor, mass_part: torch.Tensor,
    desc_full: torch.Tensor | None = None, desc_part: torch.Tensor | None = None, *,
    stiffness_full=None, evals_full: torch.Tensor | None = None, init: torch.Tensor | None = None,
    w_desc: float = 1.0, w_area: float = 1.0, w_smooth: float = 0.1, n_iter: int = 200,
) -> torch.Tensor:
    """The v-step: membership ``v`` ``[n_x]`` in ``[0, 1]`` with ``C`` fixed.

    Minimises, over ``0 ≤ v ≤ 1`` (projected Nesterov gradient, step from a power iteration),

    ``‖Cᵀ Φ_yᵀ M_y F₁ − Φ_xᵀ M_x (v ⊙ G₁)‖² / ‖Cᵀ Φ_yᵀ M_y F₁‖² + w_area ((∫v − area(Y)) / area(Y))²
    + w_smooth vᵀ W v / (λ_k area(Y))``

    with ``F₁ = [1, desc_part]``, ``G₁ = [1, desc_full]`` (the descriptors scaled by ``w_desc``
    against the constant function, which alone says "the part's image is here"), ``W`` the full
    shape's stiffness (sparse, scipy or torch) and ``λ_k`` its largest eigenvalue in the basis: a
    band-limited indicator scores about 1, so ``w_smooth`` is relative.

    Args:
        C_xy: ``[k_y, k_x]``; evecs_full ``[n_x, ≥k_x]``; evecs_part ``[n_y, ≥k_y]``; masses ``[n]``.
        desc_full ``[n_x, d]``, desc_part ``[n_y, d]``: optional features.
        stiffness_full: ``[n_x, n_x]`` sparse, or ``None`` (smoothness through the basis: ``v`` is
            then the minimiser within the basis' span plus the box, without a Dirichlet term).
        evals_full: ``[≥k_x]`` (the smoothness normaliser; default 1).
        init: ``[n_x]`` starting point (default the push-forward of the part's indicator).

    Returns:
        ``v`` ``[n_x]``.
    """
    ky, kx = C_xy.shape
    phi_x, phi_y = evecs_full[:, :kx], evecs_part[:, :ky]
    dt = phi_x.dtype
    m_x, m_y = mass_full.to(dt), mass_part.to(dt)
    cols_y, cols_x = [torch.ones_like(m_y)[:, None]], [torch.ones_like(m_x)[:, None]]
    if desc_full is not None and desc_part is not None and w_desc > 0:
        # Descriptors of unit M-norm on the full shape carry about 1/√area per vertex, the constant
        # 1: rescale them so that w_desc weighs each descriptor against the indicator.
        s = float(torch.sqrt(m_x.sum())) * w_desc
        cols_y.append(s * desc_part.to(dt))
        cols_x.append(s * desc_full.to(dt))
    F1, G1 = torch.cat(cols_y, 1), torch.cat(cols_x, 1)
    T = C_xy.T @ (phi_y.T @ (m_y[:, None] * F1))  # [k_x, c]: pushed-forward coefficients
    t_norm = float((T**2).sum()) or 1.0
    a_y = float(m_y.sum())
    W = None if stiffness_full is None else _sparse(stiffness_full, phi_x)
    lam = 1.0 if evals_full is None else float(evals_full[:kx].max())
    c_area, c_smooth = w_area / a_y**2, w_smooth / (lam * a_y)

    def grad(v: torch.Tensor) -> torch.Tensor:
        R = phi_x.T @ ((m_x * v)[:, None] * G1) - T  # [k_x, c]
        out = (2.0 / t_norm) * m_x * ((phi_x @ R) * G1).sum(1)
        out = out + 2.0 * c_area * (float(m_x @ v) - a_y) * m_x
        if W is not None:
            out = out + 2.0 * c_smooth * torch.sparse.mm(W, v[:, None])[:, 0]
        return out

    def hess_vec(u: torch.Tensor) -> torch.Tensor:
        R = phi_x.T @ ((m_x * u)[:, None] * G1)
        out = (2.0 / t_norm) * m_x * ((phi_x @ R) * G1).sum(1) + 2.0 * c_area * float(m_x @ u) * m_x
        if W is not None:
            out = out + 2.0 * c_smooth * torch.sparse.mm(W, u[:, None])[:, 0]
        return out

    gen = torch.Generator(device="cpu").manual_seed(0)
    u = torch.rand(m_x.shape[0], generator=gen, dtype=dt).to(phi_x.device)
    L = 1.0
    for _ in range(30):
        hu = hess_vec(u)
        L = float(torch.linalg.norm(hu)) or 1.0
        u = hu / L
    step = 1.0 / (1.1 * L)
    if init is None:
        # Push-forward of the part's indicator, band-limited, as a starting guess.
        init = (phi_x @ T[:, 0]).clamp(0, 1)
    v = init.to(dt).clamp(0, 1)
    z, t = v.clone(), 1.0
    for _ in range(n_iter):
        v_new = (z - step * grad(z)).clamp(0, 1)
        t_new = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
        z = v_new + ((t - 1) / t_new) * (v_new - v)
        v, t = v_new, t_new
    return v


def membership_from_pointmap(p2p_yx: torch.Tensor, evecs_full: torch.Tensor, mass_full: torch.Tensor,
                             evals_full: torch.Tensor, mass_part: torch.Tensor, t: float | None = None) -> torch.Tensor:
    """``v`` ``[n_x]`` in ``[0, 1]`` from a point map: the pushed-forward area density of the part,
    heat-diffused in the full basis (time ``t``, default ``4/λ_k``, about the basis' resolution),
    then thresholded at the level that keeps ``area(Y)`` and smoothed back in ``[0, 1]``.

    Args:
        p2p_yx: ``[n_y]`` full vertex of each part vertex; evecs_full ``[n_x, k]``;
        mass_full ``[n_x]``; evals_full ``[k]``; mass_part ``[n_y]``.
    """
    m_x = mass_full.to(evecs_full.dtype)
    rho = torch.zeros_like(m_x).index_add_(0, p2p_yx.to(m_x.device), mass_part.to(m_x))  # area landed on each vertex
    lam = evals_full.to(m_x)
    t = 4.0 / float(lam.max()) if t is None else t
    coef = evecs_full.T @ rho  # Φᵀ M (ρ / m) = Φᵀ ρ
    dens = evecs_full @ (torch.exp(-t * lam) * coef)
    # The level whose super-level set has the part's area: an indicator of the right size.
    order = torch.argsort(dens, descending=True)
    cum = torch.cumsum(m_x[order], 0)
    idx = int(torch.searchsorted(cum, mass_part.sum().to(cum)).clamp(max=cum.shape[0] - 1))
    level = float(dens[order[idx]])
    spread = 0.25 * max(float(dens.max()) - level, 1e-12)
    return torch.sigmoid((dens - level) / spread * 2.0)


# --------------------------------------------------------------------------------- point maps, ZoomOut
def partial_pointmap(C_xy: torch.Tensor, evecs_full: torch.Tensor, evecs_part: torch.Tensor,
                     region: torch.Tensor | None = None, adjoint: bool = True) -> torch.Tensor:
    """``p2p_yx`` ``[n_y]`` from ``C_xy`` ``[k_y, k_x]``, each part vertex sent to a full vertex
    of ``region`` (``[n_x]`` bool; ``None``: all).

    ``adjoint``: rows of ``Φ_y`` against rows of ``Φ_x Cᵀ`` (robust for non-orthogonal maps);
    else rows of ``Φ_y C`` against rows of ``Φ_x``.
    """
    ky, kx = C_xy.shape
    phi_x, phi_y = evecs_full[:, :kx], evecs_part[:, :ky]
    cand = torch.arange(phi_x.shape[0], device=phi_x.device)
    if region is not None and bool(region.any()):
        cand = cand[region.to(phi_x.device)]
    if adjoint:
        idx = knn(phi_y, phi_x[cand] @ C_xy.T)[1]
    else:
        idx = knn(phi_y @ C_xy, phi_x[cand])[1]
    return cand[idx]


def partial_zoomout(
    C_xy: torch.Tensor, evecs_full: torch.Tensor, mass_full: torch.Tensor, evals_full: torch.Tensor,
    evecs_part: torch.Tensor, mass_part: torch.Tensor, evals_part: torch.Tensor, *,
    membership: torch.Tensor | None = None, k_final: int | None = None, step: int = 5, threshold: float = 0.5,
    update_every: int = 4, region_margin: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ZoomOut for a part: grow ``k_x`` by ``step`` up to ``k_final``, ``k_y`` following the
    part's spectrum (:func:`estimate_rank` ``"spectrum"``: the map stays slanted), nearest
    neighbours only among full vertices with ``v > threshold``.

    Every ``update_every`` iterations (and at the end) ``v`` is re-estimated from the current
    point map (:func:`membership_from_pointmap`), so that a first region that was too small or
    shifted can move with the map.

    Args:
        C_xy: ``[k0_y, k0_x]``; evecs_full ``[n_x, K_x]``, mass_full ``[n_x]``, evals_full ``[K_x]``;
        the same for the part (``K_y`` enough for the rank at ``k_final``).
        membership: ``[n_x]`` initial ``v`` (``None``: no restriction until the first update).
        region_margin: lower the threshold by this much for the nearest-neighbour search.

    Returns:
        ``(C_xy [k_y, k_final], p2p_yx [n_y], v [n_x])``.
    """
    K_x, K_y = evecs_full.shape[1], evecs_part.shape[1]
    k_final = K_x if k_final is None else int(k_final)
    if k_final > K_x:
        raise ValueError(f"partial ZoomOut to k={k_final} needs that many full basis functions; got {K_x}")
    v = membership
    C = C_xy
    ky, kx = C.shape
    it = 0
    while True:
        region = None if v is None else v > (threshold - region_margin)
        p2p = partial_pointmap(C, evecs_full, evecs_part, region)
        if kx >= k_final:
            break
        kx = min(kx + step, k_final)
        ky = max(ky, estimate_rank(evals_part, evals_full[:kx], method="spectrum"))
        ky = min(ky, K_y)
        C = evecs_part[:, :ky].T @ (mass_part[:, None] * evecs_full[p2p, :kx])
        it += 1
        if update_every and it % update_every == 0:
            v = membership_from_pointmap(p2p, evecs_full[:, :kx], mass_full, evals_full[:kx], mass_part)
    v_final = membership_from_pointmap(p2p, evecs_full[:, :kx], mass_full, evals_full[:kx], mass_part)
    return C, p2p, v_final



# ------------------------------------------------------------------------------ candidate selection
def _prepared_meshes(verts_part, faces_part, verts_full, faces_full) -> tuple:
    from ..prepared import PreparedShape
    from ..shape import Shape

    return tuple(PreparedShape(Shape(_np(v), _np(f, np.int64)), cache=False)
                 for v, f in ((verts_part, faces_part), (verts_full, faces_full)))


def candidate_score(p2p_yx, verts_part, faces_part, verts_full, faces_full, *, n_samples: int = 30,
                    w_orientation: float = 0.1, solvers: tuple | None = None,
                    prepared: tuple | None = None) -> tuple[float, float, float]:
    """``(score, distortion, orientation)`` of a part → full map, lower score better:
    :func:`metric_distortion` (÷ √area of the full shape) ``+ w_orientation · (1 − orientation)``
    with :func:`~torchfmap.symmetry.orientation_score` (share of the part whose image keeps its
    orientation). ``solvers``: see :func:`metric_distortion`; ``prepared``: ``(part, full)``
    :class:`~torchfmap.PreparedShape` of the meshes, to share between calls."""
    from ..symmetry import orientation_score

    p2p = _np(p2p_yx, np.int64)
    d = metric_distortion(p2p, verts_part, faces_part, verts_full, faces_full, n_samples=n_samples, solvers=solvers)
    d /= math.sqrt(float(face_areas(_np(verts_full), _np(faces_full, np.int64)).sum()))
    if prepared is None:
        prepared = _prepared_meshes(verts_part, faces_part, verts_full, faces_full)
    o = orientation_score(p2p, *prepared)
    return d + w_orientation * (1.0 - o), d, o


def nearest_feature_distances(feat_part: torch.Tensor, feat_full: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """``[n_y]``: for each part vertex, the distance from its features ``feat_part [n_y, d]`` to the
    nearest of ``feat_full [n_x, d]`` (in chunks of ``chunk`` part vertices: never ``n_y × n_x``)."""
    feat_full = feat_full.to(feat_part)
    return torch.cat([torch.cdist(f, feat_full).min(dim=1).values for f in feat_part.split(chunk)])


def feature_disagreement(p2p_yx, feat_part: torch.Tensor, feat_full: torch.Tensor,
                         nearest: torch.Tensor | None = None) -> float:
    """How far a part → full map strays from per-vertex features (dimensionless, ``≥ 1``):
    ``mean_i ‖f_y(i) − f_x(p2p(i))‖ / mean_i min_j ‖f_y(i) − f_x(j)‖``; 1 when every part vertex
    goes to its nearest neighbour in feature space.

    Args:
        p2p_yx: ``[n_y]`` full vertex of each part vertex.
        feat_part ``[n_y, d]``, feat_full ``[n_x, d]``: the features (a network's).
        nearest: ``[n_y]`` :func:`nearest_feature_distances` of these features, to share between maps.
    """
    if nearest is None:
        nearest = nearest_feature_distances(feat_part, feat_full)
    p2p = torch.as_tensor(_np(p2p_yx, np.int64), device=feat_part.device)
    along = (feat_part - feat_full.to(feat_part)[p2p]).norm(dim=1)
    return float(along.mean() / nearest.to(along).mean().clamp_min(torch.finfo(along.dtype).tiny))


# ------------------------------------------------------------------------------------ entry point
def _match_partial_one(
    basis_part, basis_full, desc_part: torch.Tensor, desc_full: torch.Tensor, *,
    stiffness_full=None,
    verts_part: np.ndarray | None = None, faces_part: np.ndarray | None = None,
    verts_full: np.ndarray | None = None, faces_full: np.ndarray | None = None,
    weights_part: torch.Tensor | None = None, boundary_radius: float = 0.1,
    orient_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
    dcomm_ops: tuple[torch.Tensor, torch.Tensor] | None = None,
    k_init: int = PARTIAL_K_INIT, k_final: int = PARTIAL_K_FINAL, step: int = 5, n_alternations: int = 1,
    w_pull: float = 1.0, w_push: float = 1.0, w_lap: float = 0.1, w_slant: float = 0.1,
    w_orient: float = 1.0, w_dcomm: float = 1.0, w_smooth: float = 0.1, w_area: float = 1.0, refine: bool = True,
    geodesic_iters: int = PARTIAL_GEODESIC_ITERS, solvers: tuple | None = None,
    anchors: tuple[np.ndarray, np.ndarray] | None = None, p2p_init: np.ndarray | torch.Tensor | None = None,
    rezoom: bool = True,
) -> PartialResult:
    """One solve + refinement of :func:`match_partial` (no candidates). Match a part Y to a full shape X: for each part vertex, its full vertex.

    Args:
        basis_part, basis_full: objects with ``evals`` ``[K]``, ``evecs`` ``[n, K]``, ``mass``
            ``[n]`` (:class:`~torchfmap.SpectralBasis`), both shapes **at the same scale** (the
            part prepared with the full shape's scale). The full basis needs ``K ≥ k_final``; the
            part's at least the rank at ``k_final`` (about ``r·k_final``; more is harmless).
        desc_part ``[n_y, d]``, desc_full ``[n_x, d]``: per-vertex features with comparable values
            (spectral descriptors on the full shape's energy grid,
            ``spectral_descriptors(part_basis, reference=full_basis)``, or a network's features).
        stiffness_full: ``[n_x, n_x]`` sparse cotan stiffness of X (scipy or torch) for the
            membership's smoothness; ``None`` skips that term.
        verts_part ``[n_y, 3]``, faces_part ``[m_y, 3]``, verts_full, faces_full: the meshes (at the
            bases' scale). With the part's mesh, ``weights_part`` defaults to
            :func:`boundary_weights` (``boundary_radius``, units of the unit-area full shape); with
            both meshes and ``w_orient > 0``, the orientation operators of the features are built
            (:func:`~torchfmap.fmap.orientation_operators`, the part's with its ``weights``).
        weights_part: ``[n_y]`` data weights; default as above, else ones.
        orient_ops: ``(O_x [d, ≥k_init, ≥k_init], O_y [d, ≥rank, ≥rank])`` given instead of built.
        dcomm_ops: ``(X_f, Y_f)`` descriptor-commutativity operators (see :func:`solve_partial_fmap`)
            given instead of built from the features (with ``w_dcomm > 0``).
        k_init: full-side size of the solved map (its part side is the rank from the area ratio).
        k_final, step: partial ZoomOut's final full-side size and increment; refine: run it.
        n_alternations: C-step / v-step rounds after the first C-step.
        w_*: relative weights (see :func:`solve_partial_fmap` and :func:`update_membership`).
        geodesic_iters: rounds of :func:`~torchfmap.fmap.distances.geodesic_refine` after ZoomOut
            (needs both meshes; 0: none), anchored away from the part's boundary (``weights_part``);
            the map and ``v`` are then re-read from the refined point map.
        solvers, anchors: the heat solvers ``(part, full)`` and the part's anchors of
            :func:`~torchfmap.fmap.distances.geodesic_refine`, shared between candidates.
        p2p_init: ``[n_y]`` a point map found elsewhere: no solve and no ZoomOut, only the
            geodesic refinement (the features are then unused).
        rezoom: after the geodesic refinement, run the partial ZoomOut once more from ``k_init``
            (:func:`match_partial` scores its candidates before it and runs it on the kept one).

    Returns:
        :class:`PartialResult` (``p2p_part2full`` on the bases' device).
    """
    tick = StageTimer()

    bases = _bases(basis_part, basis_full)
    Phx, mx, ex, Phy, my, ey = bases
    dt, dev = Phx.dtype, Phx.device
    desc_full, desc_part = desc_full.to(device=dev, dtype=dt), desc_part.to(device=dev, dtype=dt)
    k_init = min(k_init, Phx.shape[1])
    ratio = area_ratio(my, mx)
    kx = k_init
    ky = estimate_rank(ey, ex[:kx], ratio, method="weyl")
    if weights_part is None and faces_part is not None:
        weights_part = boundary_weights(verts_part, faces_part, radius=boundary_radius)
    if weights_part is not None:
        weights_part = weights_part.to(device=dev, dtype=dt)
    meshes = (verts_part, faces_part, verts_full, faces_full)
    if p2p_init is not None:
        p2p = torch.as_tensor(p2p_init, dtype=torch.int64, device=dev)
        if p2p.shape != (Phy.shape[0],):
            raise ValueError(f"p2p_init has shape {tuple(p2p.shape)}, expected ({Phy.shape[0]},): a full vertex per part vertex")
        C, v = _from_pointmap(p2p, bases, min(k_final, Phx.shape[1]))
    else:
        C, p2p, v = _solve_and_zoom(Phx, mx, ex, Phy, my, ey, desc_full, desc_part, meshes, kx, ky, tick,
                                    stiffness_full=stiffness_full, weights_part=weights_part, orient_ops=orient_ops,
                                    dcomm_ops=dcomm_ops, k_final=k_final, step=step, n_alternations=n_alternations,
                                    w_pull=w_pull, w_push=w_push, w_lap=w_lap, w_slant=w_slant, w_orient=w_orient,
                                    w_dcomm=w_dcomm, w_smooth=w_smooth, w_area=w_area, refine=refine)
    if geodesic_iters > 0 and all(m is not None for m in meshes):
        # ZoomOut keeps what the spectral solve got wrong region by region (a limb sent to its
        # twin); distances from the right majority of the part move it back.
        p2p = geodesic_refine(p2p, *meshes, n_iter=geodesic_iters, weights_y=weights_part,
                              solvers=solvers, anchors=anchors)
        tick("geodesic")
        if rezoom and refine and k_final > kx:
            C, p2p, v = _rezoom(p2p, bases, kx, k_final, step)
            tick("rezoom")
        else:
            C, v = _from_pointmap(p2p, bases, C.shape[1])
    return PartialResult(p2p.to(torch.int64), C, v, ky, ratio, tick.timings)


def _bases(basis_part, basis_full) -> tuple:
    """``(Φ_x, m_x, λ_x, Φ_y, m_y, λ_y)``: both bases' tensors, the part's on the full basis' dtype
    and device."""
    Phx = basis_full.evecs
    return (Phx, basis_full.mass, basis_full.evals,
            *(a.to(device=Phx.device, dtype=Phx.dtype) for a in (basis_part.evecs, basis_part.mass, basis_part.evals)))


def _from_pointmap(p2p: torch.Tensor, bases: tuple, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(C_xy, v)`` of a point map at full size ``k``, the part's size from its spectrum;
    ``bases``: :func:`_bases`."""
    Phx, mx, ex, Phy, my, ey = bases
    ky = min(Phy.shape[1], estimate_rank(ey, ex[:k], method="spectrum"))
    return pointmap_to_fmap(p2p, Phx[:, :k], Phy[:, :ky], my), membership_from_pointmap(p2p, Phx[:, :k], mx, ex[:k], my)


def _rezoom(p2p: torch.Tensor, bases: tuple, k_init: int, k_final: int, step: int) -> tuple:
    """``(C_xy, p2p_yx, v)``: the partial ZoomOut from ``k_init`` once more, started from the map
    that geodesic trilateration corrected. Trilateration is coarse (each vertex on its own, from
    heat-method distances) and ZoomOut smooths it: on FAUST_r cuts 3.6 -> 2.5."""
    Phx, mx, ex, Phy, my, ey = bases
    C, v = _from_pointmap(torch.as_tensor(p2p, dtype=torch.int64, device=Phx.device), bases, k_init)
    return partial_zoomout(C, Phx, mx, ex, Phy, my, ey, membership=v, k_final=k_final, step=step)


def _solve_and_zoom(Phx, mx, ex, Phy, my, ey, desc_full, desc_part, meshes, kx, ky, tick, *, stiffness_full,
                    weights_part, orient_ops, dcomm_ops, k_final, step, n_alternations, w_pull, w_push, w_lap,
                    w_slant, w_orient, w_dcomm, w_smooth, w_area, refine) -> tuple:
    """The spectral part of :func:`_match_partial_one`: ``(C_xy, p2p_yx, v)`` after the solve, the
    C-step / v-step alternations and the partial ZoomOut."""
    verts_part, faces_part, verts_full, faces_full = meshes
    if orient_ops is None and w_orient > 0 and faces_part is not None and faces_full is not None:
        orient_ops = (orientation_operators(verts_full, faces_full, desc_full, Phx[:, :kx]),
                      orientation_operators(verts_part, faces_part, desc_part, Phy[:, :ky], weights=weights_part))
    if dcomm_ops is None and w_dcomm > 0:
        wy = torch.ones_like(my) if weights_part is None else weights_part
        dcomm_ops = (descriptor_commutativity_operators(desc_full, Phx[:, :kx], mx),
                     descriptor_commutativity_operators(desc_part * wy[:, None], Phy[:, :ky], my))
    if orient_ops is not None and orient_ops[1].shape[-1] < ky:
        raise ValueError(f"part orientation operators have size {orient_ops[1].shape[-1]} but the rank is {ky}")
    tick("operators")
    solve_args = {"weights_part": weights_part, "w_pull": w_pull, "w_push": w_push, "w_lap": w_lap,
                  "w_slant": w_slant, "w_orient": w_orient, "orient_ops": orient_ops, "w_dcomm": w_dcomm,
                  "dcomm_ops": dcomm_ops}
    bx = (Phx[:, :kx], mx, ex[:kx])
    by = (Phy[:, :ky], my, ey[:ky])
    C = solve_partial_fmap(*bx, *by, desc_full, desc_part, **solve_args)
    tick("solve")
    p2p = partial_pointmap(C, Phx, Phy)
    v = membership_from_pointmap(p2p, Phx[:, :kx], mx, ex[:kx], my)
    for _ in range(n_alternations):
        v = update_membership(C, Phx, mx, Phy, my, desc_full, desc_part, stiffness_full=stiffness_full,
                              evals_full=ex, init=v, w_smooth=w_smooth, w_area=w_area)
        C = solve_partial_fmap(*bx, *by, desc_full, desc_part, membership=v, **solve_args)
        p2p = partial_pointmap(C, Phx, Phy, v > 0.5)
        v = membership_from_pointmap(p2p, Phx[:, :kx], mx, ex[:kx], my)
    tick("alternate")
    if refine and k_final > kx:
        C, p2p, v = partial_zoomout(C, Phx, mx, ex, Phy, my, ey, membership=v if n_alternations else None,
                                    k_final=k_final, step=step)
    tick("refine")
    return C, p2p, v


# Candidates of :func:`match_partial`: ``(k_init, first WKS energy)``; ``None``: the ``k_init``, the
# descriptors given.
AUTO_CANDIDATES: tuple[tuple[int | None, int | None], ...] = ((None, None), (30, 60), (40, 20))


def match_partial(basis_part, basis_full, desc_part: torch.Tensor, desc_full: torch.Tensor, *,
                  candidates: str | tuple | list | None = "auto", n_score_samples: int = 30,
                  w_orientation_score: float = 0.1, wks_candidates: bool = False,
                  extra_maps: dict[str, np.ndarray | torch.Tensor] | None = None,
                  score: Callable[[np.ndarray], float] | None = None,
                  agreement: tuple[torch.Tensor, torch.Tensor] | None = None, **kwargs) -> PartialResult:
    """Match a part Y to a full shape X: for each part vertex, its full vertex.

    Runs the solve + partial ZoomOut of :func:`_match_partial_one` (all its keyword arguments
    are accepted: bases, meshes, weights, ``k_init``, ``k_final``…) for several candidates and keeps
    the one with the lowest :func:`candidate_score` (metric distortion of the map, heat-method
    geodesics on both meshes, plus ``w_orientation_score · (1 − orientation score)``): no ground
    truth. The typical failure of a single solve is a whole region sent to the wrong place (a
    swapped limb, a flipped region), and which ``k_init`` and WKS energy range avoid it varies
    from cut to cut; a wrong region distorts geodesic distances, a left–right flip reverses the
    orientation.

    Args:
        candidates: ``"auto"`` (:data:`AUTO_CANDIDATES`, only for the classical descriptors
            ``partial_wks(basis_part, basis_full)``; other features get one solve), a sequence of ``(k_init, first)`` pairs,
            ``first`` the first WKS energy of :func:`partial_wks` on these bases (``None``: the
            descriptors given; ``k_init`` ``None``: the one given), or ``None``: one solve with the
            descriptors given. Energy candidates are used only when the descriptors given are
            ``partial_wks(basis_part, basis_full)`` and no ``orient_ops``/``dcomm_ops`` are given
            (else the descriptors given), and selection
            needs both meshes (else one solve).
        wks_candidates: with other features (a network's), also run the classical candidates
            (``candidates="auto"``: the given features' solve, the default :func:`partial_wks`
            solve and those of :data:`AUTO_CANDIDATES`), so that the selection can fall back on
            the classical descriptors where the features mislead.
        n_score_samples: farthest-point samples of the part for the distortion.
        w_orientation_score: weight of the orientation term in the score.
        extra_maps: ``{name: p2p_yx [n_y]}``, point maps found elsewhere (for example the part with
            its holes filled, matched as a whole shape), geodesically refined and scored with the
            solves (``p2p_init`` of :func:`_match_partial_one`).
        score: a candidate's score (lower is better) from its point map ``[n_y]`` (int64 numpy),
            used instead of :func:`candidate_score` (``distortion`` and ``orientation`` are then
            ``None`` in the report); the matcher passes the whole-shape ``‖CᵀC − I‖`` of the part
            with its holes filled.
        agreement: ``(features_part [n_y, d], features_full [n_x, d])``: each candidate's score
            (either kind) is multiplied by :func:`feature_disagreement` of its map. The matcher
            passes a network's features: on the FAUST_r partial benchmark the distortion alone kept
            a wrong map, closer to an isometry than the right one, on cuts (082 -> 083: 37.2), and
            the filled part's ``‖CᵀC − I‖`` barely separates the candidates of holed parts.

    Returns:
        :class:`PartialResult` of the selected candidate; its ``candidates`` lists every candidate's
        ``name`` (``"features"``, ``"wks<first>/k<k_init>"`` or the ``extra_maps`` key), ``k_init``,
        ``first``, ``score``, ``distortion``, ``orientation``, ``disagreement`` (``None`` without
        ``agreement``), ``seconds`` and ``kept`` (whether it is the one returned).
    """
    import time

    meshes = [kwargs.get(k) for k in ("verts_part", "faces_part", "verts_full", "faces_full")]
    extra = dict(extra_maps or {})
    if (candidates is None and not extra) or any(m is None for m in meshes):
        return _match_partial_one(basis_part, basis_full, desc_part, desc_full, **kwargs)
    if candidates is None:
        candidates = [(None, None)]
    auto = isinstance(candidates, str) and candidates == "auto"
    specs = list(AUTO_CANDIDATES if auto else candidates)
    k_given = int(kwargs.pop("k_init", 30))
    wks_ok = False
    given_ops = kwargs.get("orient_ops") is not None or kwargs.get("dcomm_ops") is not None
    if any(f is not None for _, f in specs) and not given_ops:  # given operators belong to the given features
        try:
            ref_part, ref_full = partial_wks(basis_part, basis_full)
            wks_ok = (ref_part.shape == desc_part.shape and ref_full.shape == desc_full.shape
                      and torch.allclose(ref_full.to(desc_full), desc_full, rtol=1e-6, atol=1e-9)
                      and torch.allclose(ref_part.to(desc_part), desc_part, rtol=1e-6, atol=1e-9))
        except Exception:  # bases too small for the WKS grid: keep the descriptors given
            wks_ok = False
    if auto and not wks_ok and not wks_candidates:  # other features (a network's): the single solve they were tuned for
        specs = [(None, None)]
    elif auto and not wks_ok:
        # The given features' solve, and every classical candidate: the default WKS energies
        # (which the given features replace) among them.
        specs = [(None, None), (None, 40), *AUTO_CANDIDATES[1:]]
    seen, runs = set(), []
    for k_init, first in specs:
        k_init = k_given if k_init is None else int(k_init)
        first = first if wks_ok or (wks_candidates and not given_ops) else None
        if (k_init, first) not in seen:
            seen.add((k_init, first))
            runs.append((k_init, first))
    solvers = (heat_solver(*meshes[:2]), heat_solver(*meshes[2:]))
    if kwargs.get("weights_part") is None:  # once for every candidate and the anchors
        kwargs["weights_part"] = boundary_weights(*meshes[:2], radius=kwargs.get("boundary_radius", 0.1))
    if kwargs.get("geodesic_iters", PARTIAL_GEODESIC_ITERS) > 0 and "anchors" not in kwargs:
        kwargs["anchors"] = geodesic_anchors(_np(meshes[0]), solvers[0], weights_y=kwargs["weights_part"])
    kwargs.setdefault("solvers", solvers)
    if len(runs) == 1 and not extra:
        return _match_partial_one(basis_part, basis_full, desc_part, desc_full, k_init=runs[0][0], **kwargs)
    prepared = _prepared_meshes(*meshes) if score is None else None
    nearest = None if agreement is None else nearest_feature_distances(*agreement)
    best, best_score, report = None, math.inf, []
    jobs = [("features" if f is None else f"wks{f}/k{k}", k, f, None) for k, f in runs]
    jobs += [(name, k_given, None, m) for name, m in extra.items()]
    for name, k_init, first, p2p_init in jobs:
        t = time.perf_counter()
        dy, dx = (desc_part, desc_full) if first is None else partial_wks(basis_part, basis_full, first=first)
        res = _match_partial_one(basis_part, basis_full, dy, dx, k_init=k_init, p2p_init=p2p_init, rezoom=False,
                                 **kwargs)
        if score is None:
            value, dist, orient = candidate_score(res.p2p_part2full, *meshes, n_samples=n_score_samples,
                                                  w_orientation=w_orientation_score, solvers=solvers,
                                                  prepared=prepared)
        else:
            value, dist, orient = float(score(_np(res.p2p_part2full, np.int64))), None, None
        disagreement = None
        if agreement is not None:
            disagreement = feature_disagreement(res.p2p_part2full, *agreement, nearest=nearest)
            value *= disagreement
        report.append({"name": name, "k_init": k_init, "first": first, "score": value, "distortion": dist,
                       "orientation": orient, "disagreement": disagreement, "seconds": time.perf_counter() - t})
        if best is None or value < best_score:
            best, best_score, kept = res, value, len(report) - 1
    for i, r in enumerate(report):
        r["kept"] = i == kept
    best.candidates = report
    best.timings["candidates"] = sum(r["seconds"] for r in report)
    k0, k_final = report[kept]["k_init"], kwargs.get("k_final", PARTIAL_K_FINAL)
    if (kwargs.get("geodesic_iters", PARTIAL_GEODESIC_ITERS) > 0 and kwargs.get("refine", True)
            and k_final > k0):
        # Candidates are scored before this last ZoomOut: scored after it, a worse one won on
        # a FAUST_r cut (080 -> 081: 6.8 kept against 3.6).
        t = time.perf_counter()
        C, p2p, v = _rezoom(best.p2p_part2full, _bases(basis_part, basis_full), k0, k_final, kwargs.get("step", 5))
        best.p2p_part2full, best.fmap, best.membership = p2p.to(torch.int64), C, v
        best.timings["rezoom"] = time.perf_counter() - t
    return best
