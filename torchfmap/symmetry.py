"""Intrinsic reflectional symmetry, per-vertex asymmetry, and left–right flip detection.

    from torchfmap.symmetry import symmetry_map, flip_check
    sym = symmetry_map("human.off")      # sym.p2p[i]: the vertex that is vertex i's mirror image
    sym.asymmetry                        # [n] how far the shape is from its mirror at each vertex
    rep = flip_check(res.p2p_s2t, "a.off", "b.off")   # is a source→target map left–right flipped?
    p2p = rep.corrected if rep.flipped else res.p2p_s2t

**Symmetry** (Ovsjanikov et al. 2008 in the functional form of Ren et al. 2018): the shape is
matched to itself. Descriptor preservation and Laplacian commutativity are satisfied by every
self-isometry, the identity included; the orientation term, built with reversed normals on one
side, asks the map to *anti*-commute with the descriptors' orientation operators, which the
identity cannot do (``‖I O + O I‖ = 2‖O‖``) and an orientation-reversing isometry (the mirror)
does exactly. ZoomOut then refines it; a symmetric map is a fixed point of ZoomOut, and since an
isometric involution ``s`` has an orthogonal ``C`` with ``C² = I``, i.e. ``C = Cᵀ``, each
ZoomOut step replaces ``C`` by ``(C + Cᵀ)/2``, which pulls the map towards an involution.
Bent poses sometimes give a map that is the mirror on part of the body and the identity on the
rest; one map is therefore solved per initial size (6, 10, 15) and the kept one is the least
distorting, with a penalty on the share of the surface it fixes (a mirror fixes only a thin band
along its symmetry plane).

**Flips**: a map onto a left–right symmetric target is ambiguous up to the target's symmetry
``S``: ``T`` and ``S∘T`` are equally good for every intrinsic criterion (descriptors,
orthogonality, distortion). Only orientation tells them apart, so :func:`orientation_score`
measures, without ground truth, the share of the source surface whose local image keeps its
orientation relative to the outward normals, and :func:`flip_check` compares ``T`` with ``S∘T``.

Distances are those of the unit-area shape, i.e. geodesic distance ÷ √area (multiply by 100 for
the figures in this project's tables).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from .defaults import SYMMETRY_K_FINAL
from .fmap.convert import adjoint_fmap_to_pointmap, pointmap_to_fmap
from .fmap.solve import orientation_operators, solve_fmap
from .gradients import tangent_frames, vertex_normals
from .prepared import PreparedShape, ensure_bases, prepare
from .timing import StageTimer

__all__ = ["SymmetryResult", "symmetry_map", "asymmetry", "FlipReport", "flip_check", "orientation_score"]


@dataclass
class SymmetryResult:
    """What :func:`symmetry_map` returns.

    Attributes:
        p2p: ``[n]`` int64, ``p2p[i]`` the vertex that is vertex ``i``'s mirror image (0-based).
        fmap: ``C`` ``[k, k]`` float64: the orientation-reversing self-map after refinement
            (``C = Φ⁺ Π Φ`` of ``p2p``, symmetrised), ``a ↦ C a`` the coefficients of ``f∘s``.
        asymmetry: ``[n]`` float64 per-vertex asymmetry (see :func:`asymmetry`), in units of
            √area (×100 for the project's tables); ``None`` if not asked for.
        fixed_fraction: share of the surface (area-weighted) whose mirror lies within 0.02 √area
            of itself (Euclidean); a mirror fixes only the symmetry plane's thin band, the
            identity everything.
        involution_fraction: share of the vertices with ``s(s(x))`` within 0.02 √area of ``x``.
        k_init: the size of the solved map that was kept (see :func:`symmetry_map`).
        timings: seconds per stage.
    """

    p2p: np.ndarray
    fmap: torch.Tensor
    asymmetry: np.ndarray | None = None
    fixed_fraction: float = 0.0
    involution_fraction: float = 0.0
    k_init: int = 0
    timings: dict[str, float] = field(default_factory=dict)


def _mesh(shape: Any, what: str = "shape") -> PreparedShape:
    X = prepare(shape)
    if X.faces is None:
        raise ValueError(f"{X.label}: {what} is a point cloud; intrinsic symmetry and flip detection need "
                         "a triangle mesh (the orientation-reversing term reads the faces' normals)")
    return X


_MIRROR_BAND = 0.05  # area share a mirror fixes (its symmetry plane's band) at most, measured ~3 % on FAUST_r


def _symmetrise(C: torch.Tensor) -> torch.Tensor:
    # An isometric involution has an orthogonal C with C² = I, hence C = Cᵀ.
    return 0.5 * (C + C.T)


def _self_zoomout(C: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor, k_final: int, step: int,
                  samples: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """ZoomOut of a self-map ``C`` ``[k0, k0]`` to ``k_final``, symmetrised at every step.

    Returns ``(C [k_final, k_final], p2p [n])`` at full resolution."""
    phi, m = (evecs, mass) if samples is None else (evecs[samples], None)
    k = C.shape[0]
    while k < k_final:
        p2p = adjoint_fmap_to_pointmap(C, phi, phi)
        k = min(k + step, k_final)
        C = _symmetrise(pointmap_to_fmap(p2p, phi[:, :k], phi[:, :k], m))
    p2p = adjoint_fmap_to_pointmap(C, evecs, evecs)
    # Two full-resolution passes remove the aliasing of the sampled iterations.
    for _ in range(2):
        C = _symmetrise(pointmap_to_fmap(p2p, evecs[:, :k_final], evecs[:, :k_final], mass))
        p2p = adjoint_fmap_to_pointmap(C, evecs, evecs)
    return C, p2p


def _fixed_fraction(verts: np.ndarray, p2p: np.ndarray, mass: np.ndarray, tol: float = 0.02) -> float:
    near = np.linalg.norm(verts - verts[p2p], axis=1) < tol
    return float(mass[near].sum() / mass.sum())


def symmetry_map(
    shape: Any,
    *,
    k_init: int | Sequence[int] = (6, 10, 15),
    k_final: int = SYMMETRY_K_FINAL,
    step: int = 5,
    descriptors: str = "wks",
    n_descr: int = 100,
    descr_step: int = 5,
    w_desc: float = 1.0,
    w_lap: float = 1.0,
    w_dcomm: float = 1e-1,
    w_orient: float = 1.0,
    zoomout_samples: int | None = 1500,
    compute_asymmetry: bool = True,
    asymmetry_samples: int = 32,
    geodesics: str = "heat",
    fixed_weight: float = 0.25,
    verbose: bool = False,
) -> SymmetryResult:
    """The intrinsic left–right symmetry of a mesh: for each vertex, its mirror image.

    One orientation-reversing map is solved and refined per size in ``k_init``; the candidate kept
    has the least ``mean distortion + fixed_weight × max(0, fixed share − 0.05)`` (mean
    :func:`asymmetry`, in √area; the fixed share is the area within 0.02 √area of its image, and
    only its excess over a mirror's own band counts; candidates fixing more than half of the
    surface are dropped unless all do). Several sizes are needed because on bent poses a
    single size sometimes converges to a map that is the mirror on part of the body and the
    identity elsewhere (FAUST_r tr_reg_007, 014, 028, 048: each of the sizes 6, 10, 15, 20 fails
    on one of them). Such a map has a low distortion (the identity has none) but fixes 10–30 %
    of the surface, where a mirror fixes ~3 % (a thin band along its plane); the weight 0.25 was
    set on those four shapes and tr_reg_010 (they need 0.13–3).

    Args:
        shape: a file path, :class:`~torchfmap.Shape` or :class:`~torchfmap.prepared.PreparedShape`
            (a triangle mesh; a point cloud raises ``ValueError``).
        k_init: size(s) of the solved orientation-reversing map (the dense solve grows as ``k⁴``).
        k_final, step: ZoomOut's final size and increment.
        descriptors, n_descr, descr_step: the spectral descriptors (as in :func:`torchfmap.match`).
        w_desc, w_lap, w_dcomm, w_orient: energy weights (see :func:`~torchfmap.fmap.solve_fmap`);
            the Laplacian weight is 100× the matcher's: a self-map of a near-isometric shape is
            nearly diagonal, and the strong mask keeps it so (it fixed tr_reg_028).
        zoomout_samples: farthest-point samples for the intermediate ZoomOut steps (``None``: all).
        compute_asymmetry: also return the per-vertex :func:`asymmetry`; asymmetry_samples and
            geodesics (``"heat"`` or ``"exact"``) set it and the candidates' distortion.
        fixed_weight: weight of the fixed share against the mean distortion (√area) in the choice.
        verbose: print the stages and each candidate's scores.

    Returns:
        :class:`SymmetryResult`, indexed by the vertices of the shape as given (a prepared shape
        that merged duplicate vertices is mapped back through its ``to_core`` / ``from_core``).
        A ``RuntimeWarning`` is issued when the kept map still fixes more than half of the
        surface, i.e. is close to the identity (a shape without a reflectional symmetry).
    """
    from .eval import GeodesicDistances

    tick = StageTimer(verbose)

    X = _mesh(shape)
    sizes = [int(k_init)] if isinstance(k_init, (int, np.integer)) else [int(k) for k in k_init]
    if not sizes or not all(1 <= k <= k_final for k in sizes):
        raise ValueError(f"need 1 <= k_init <= k_final, got k_init={k_init}, k_final={k_final}")
    if step < 1:
        raise ValueError(f"step must be at least 1, got {step}")
    X.check_k(k_final, "k_final")
    ensure_bases([X], k_final)
    b = X.basis(k_final)
    spec = (descriptors, int(n_descr), int(descr_step), k_final)
    descr = X.descriptors(*spec)
    samples = None
    if zoomout_samples is not None and zoomout_samples < X.n_verts:
        samples = torch.as_tensor(X.samples(int(zoomout_samples)))
    mass_np = X.operators()[1]
    geo = GeodesicDistances(X.shape, geodesics, memo=True)  # rows from the samples are shared by the candidates
    tick("prepare")
    candidates = []
    for k in sizes:
        b0 = b.truncate(k)
        a = b0.project(descr)
        O = X.orientation_operators(*spec, k)
        # Reversed normals on the "target" copy: commuting with them makes the map orientation-reversing.
        O_rev = orientation_operators(X.verts, X.faces, descr, b0.evecs, reverse=True)
        dcomm = X.commutativity_operators(*spec, k) if w_dcomm > 0 else None
        C0 = solve_fmap(a, a, b0.evals, b0.evals, w_desc=w_desc, w_lap=w_lap, w_dcomm=w_dcomm,
                        dcomm_ops=(dcomm, dcomm) if dcomm is not None else None, w_orient=w_orient,
                        orient_ops=(O, O_rev))
        C, p2p_t = _self_zoomout(_symmetrise(C0), b.evecs, b.mass, k_final, step, samples)
        p2p = p2p_t.numpy().astype(np.int64)
        fixed = _fixed_fraction(X.verts, p2p, mass_np)
        distortion = _asymmetry_core(X, p2p, asymmetry_samples, geo)
        candidates.append((k, C, p2p, fixed, distortion))
        if verbose:
            print(f"  k_init {k:3d}: fixed {fixed:.3f}, mean distortion {float(distortion.mean()):.4f}")
    tick("solve+refine")
    mirrors = [c for c in candidates if c[3] <= 0.5] or candidates
    # Only the fixed share beyond a mirror's own band counts: a map fixing less is no better for it.
    best = min(mirrors, key=lambda c: float(c[4].mean()) + fixed_weight * max(0.0, c[3] - _MIRROR_BAND))
    k, C, p2p, fixed, distortion = best
    if fixed > 0.5:
        warnings.warn(f"{X.label}: the symmetry map fixes {100 * fixed:.0f}% of the surface: it is close to the "
                      "identity (the shape may have no reflectional symmetry)", RuntimeWarning, stacklevel=2)
    invol = float(np.mean(np.linalg.norm(X.verts - X.verts[p2p[p2p]], axis=1) < 0.02))
    to_core, from_core = X.to_core, X.from_core
    return SymmetryResult(from_core[p2p[to_core]], C, distortion[to_core] if compute_asymmetry else None,
                          fixed, invol, k, tick.timings)


def _asymmetry_core(X: PreparedShape, p2p: np.ndarray, n_samples: int, geo: Any) -> np.ndarray:
    """:func:`asymmetry` on the prepared shape's own vertices, with distances from ``geo``."""
    ys = X.samples(min(int(n_samples), X.n_verts))
    d_y = np.stack([geo.from_source(int(v)) for v in ys])  # d_y[j, x] = d(y_j, x)
    d_sy = np.stack([geo.from_source(int(v)) for v in p2p[ys]])  # d_sy[j, x'] = d(s(y_j), x')
    return np.abs(d_y - d_sy[:, p2p]).mean(0).astype(np.float64)


def asymmetry(shape: Any, p2p: np.ndarray, *, n_samples: int = 32, geodesics: str = "heat") -> np.ndarray:
    """Per-vertex metric distortion of a self-map ``s`` (``p2p`` ``[n]``): how far the shape is
    from its mirror image at each vertex.

    ``a(x) = mean_j |d(x, y_j) − d(s(x), s(y_j))|`` over ``n_samples`` farthest-point samples
    ``y_j``, on the unit-area shape: units of √area (×100 for the project's tables; 0 where the
    shape is exactly symmetric; a bump on one side raises it at the bump and at its mirror
    image). Costs ``2 n_samples`` geodesic solves.

    Args:
        shape: path, Shape or PreparedShape (a mesh); p2p: ``[n]`` the symmetry map, indexed by
            the vertices of the shape as given.
        n_samples: farthest-point samples ``y_j``; geodesics: ``"heat"`` (fast) or ``"exact"``.

    Returns:
        ``[n]`` float64.
    """
    from .eval import GeodesicDistances

    X = _mesh(shape)
    to_core, from_core = X.to_core, X.from_core
    p2p = np.asarray(p2p, dtype=np.int64)
    if p2p.shape != (to_core.shape[0],):
        raise ValueError(f"p2p must have shape [{to_core.shape[0]}], got {list(p2p.shape)}")
    core = to_core[p2p[from_core]]
    return _asymmetry_core(X, core, n_samples, GeodesicDistances(X.shape, geodesics, memo=True))[to_core]


# ----------------------------------------------------------------------------------- orientation
def _outward_frames(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-handed tangent frames ``(e1, e2)`` ``[n, 3]`` about the area-weighted vertex normals,
    turned outward when the mesh encloses a negative signed volume (so that two closed meshes
    compare alike whatever their file's winding)."""
    v, f = np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    normals = vertex_normals(v, f)
    if np.einsum("ij,ij->", v[f[:, 0]], np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])) < 0:  # 6 × volume
        normals = -normals
    frames = tangent_frames(v, f, normals)
    return frames[:, 0], frames[:, 1]


def _ring_pairs(n: int, faces: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)``: every vertex with each vertex at most ``rings`` edges away (itself excluded)."""
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    A = sp.csr_matrix((np.ones(2 * i.size), (np.r_[i, j], np.r_[j, i])), shape=(n, n))
    A.data[:] = 1.0
    R = A.copy()
    for _ in range(rings - 1):
        R = R + R @ A
        R.data[:] = 1.0
    R = R.tocoo()
    keep = R.row != R.col
    return R.row[keep], R.col[keep]


def orientation_score(p2p_s2t: np.ndarray, source: Any, target: Any, *, rings: int = 3) -> float:
    """Share of the source surface whose image keeps its orientation: near 1 for an
    orientation-preserving map, near 0 for a left–right flipped one, ½ for noise. No ground truth.

    At each source vertex ``v`` the map's differential is fitted by least squares on its
    ``rings``-ring neighbourhood: neighbours ``u`` in ``v``'s tangent frame, their images
    ``T(u)`` in ``T(v)``'s tangent frame on the target, both frames right-handed about the
    outward normals; the sign of the fitted 2×2 Jacobian's determinant says whether orientation
    is kept. A ring rather than a single triangle makes the test robust to vertex-scale noise
    in the map. Vertices whose neighbourhood collapses to a point are left out.

    Args:
        p2p_s2t: ``[n_source]`` target vertex of each source vertex.
        source, target: paths, Shapes or PreparedShapes (meshes).
        rings: neighbourhood radius in edges.

    Returns:
        The area-weighted fraction in ``[0, 1]``.
    """
    S, T = _mesh(source, "source"), _mesh(target, "target")
    p2p = np.asarray(p2p_s2t, dtype=np.int64)
    to_s, from_s, to_t = S.to_core, S.from_core, T.to_core
    if p2p.shape != (to_s.shape[0],):
        raise ValueError(f"p2p_s2t must have shape [{to_s.shape[0]}] (one entry per source vertex), got {list(p2p.shape)}")
    if p2p.min() < 0 or p2p.max() >= to_t.shape[0]:
        raise ValueError(f"p2p_s2t indexes vertices outside the target's 0..{to_t.shape[0] - 1}")
    p2p = to_t[p2p[from_s]]  # between the prepared (cleaned) meshes
    xs, xt = S.verts, T.verts
    e1s, e2s = _outward_frames(xs, S.faces)
    e1t, e2t = _outward_frames(xt, T.faces)
    rows, cols = _ring_pairs(S.n_verts, S.faces, rings)
    ds = xs[cols] - xs[rows]
    w = p2p[rows]
    dt = xt[p2p[cols]] - xt[w]
    p = np.stack([(ds * e1s[rows]).sum(1), (ds * e2s[rows]).sum(1)], 1)  # [nnz, 2] source tangent coords
    q = np.stack([(dt * e1t[w]).sum(1), (dt * e2t[w]).sum(1)], 1)  # [nnz, 2] target tangent coords
    # J = (Σ q pᵀ)(Σ p pᵀ)⁻¹ and Σ p pᵀ is positive definite: sign det J = sign det Σ q pᵀ.
    M = np.zeros((S.n_verts, 2, 2))
    np.add.at(M, rows, q[:, :, None] * p[:, None, :])
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    scale = np.zeros(S.n_verts)
    np.add.at(scale, rows, (p**2).sum(1) * (q**2).sum(1))
    valid = np.abs(det) > 1e-6 * scale  # a collapsed image has no orientation
    mass = S.operators()[1]
    total = mass[valid].sum()
    return float(mass[valid & (det > 0)].sum() / total) if total > 0 else 0.5


@dataclass
class FlipReport:
    """What :func:`flip_check` returns.

    Attributes:
        score: :func:`orientation_score` of the map ``T`` (near 1: orientation kept).
        flipped_score: the same for ``S∘T`` (``T`` followed by the target's symmetry ``S``).
        flipped: whether ``T`` looks left–right flipped (``flipped_score > score + margin``).
        corrected: ``[n_source]`` the map to use: ``S∘T`` if flipped, else ``T`` itself.
        symmetry: ``[n_target]`` the target symmetry ``S`` used.
    """

    score: float
    flipped_score: float
    flipped: bool
    corrected: np.ndarray
    symmetry: np.ndarray


def flip_check(p2p_s2t: np.ndarray, source: Any, target: Any, target_symmetry: np.ndarray | None = None, *,
               margin: float = 0.0, rings: int = 3, **symmetry_options: Any) -> FlipReport:
    """Whether a source→target map is left–right flipped, without ground truth.

    ``T`` and ``S∘T`` (``S`` the target's intrinsic symmetry) are equally good for every
    intrinsic criterion; their :func:`orientation_score` tells them apart, and the one that
    keeps orientation is kept.

    Args:
        p2p_s2t: ``[n_source]`` target vertex of each source vertex.
        source, target: paths, Shapes or PreparedShapes (meshes).
        target_symmetry: ``[n_target]`` the target's symmetry map; computed with
            :func:`symmetry_map` (``symmetry_options`` passed on, no asymmetry) if ``None``.
        margin: how much better ``S∘T`` must score to call ``T`` flipped.
        rings: neighbourhood of :func:`orientation_score`.

    Returns:
        :class:`FlipReport`.
    """
    T = _mesh(target, "target")
    S = _mesh(source, "source")
    p2p = np.asarray(p2p_s2t, dtype=np.int64)
    if target_symmetry is None:
        symmetry_options.setdefault("compute_asymmetry", False)
        target_symmetry = symmetry_map(T, **symmetry_options).p2p
    sym = np.asarray(target_symmetry, dtype=np.int64)
    n_t = T.n_original
    if sym.shape != (n_t,):
        raise ValueError(f"target_symmetry must have shape [{n_t}], got {list(sym.shape)}")
    alt = sym[p2p]
    score = orientation_score(p2p, S, T, rings=rings)
    alt_score = orientation_score(alt, S, T, rings=rings)
    flipped = alt_score > score + margin
    return FlipReport(score, alt_score, bool(flipped), alt if flipped else p2p.copy(), sym)
