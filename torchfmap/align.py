"""Rigid alignment: Kabsch/Umeyama with known correspondences, ICP without them.

:func:`kabsch` is the package's one closed-form fit of a rotation (det +1, never a reflection),
a translation and optionally a uniform scale to points in correspondence (Kabsch 1976, Arun et
al. 1987, Umeyama 1991); :mod:`torchfmap.analysis.statistics` (Procrustes, GPA) calls it.
:func:`rigid_icp` finds the motion without correspondences: nearest neighbours in a k-d tree,
optionally trimmed (Chetverikov et al. 2002), from several initial rotations, keeping the one
with the lowest (trimmed) RMS. :func:`align_shape` moves a :class:`~torchfmap.Shape` onto another
and :func:`prealign_rotation` / :func:`prealign_rotations` give the rotation(s) that bring one
prepared shape onto another's orientation, for models that read coordinates (``faust_r_xyz``).

Every motion is applied to row vectors: ``moved = s * P @ R.T + t``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .points import as_tensor, back, check_points, normalised_weights

if TYPE_CHECKING:
    from .prepared import PreparedShape
    from .shape import Shape

__all__ = ["ICPResult", "align_shape", "kabsch", "kabsch_rotation", "prealign_rotation", "prealign_rotations",
           "register_rigid",
           "rigid_icp", "rotation_angle", "start_rotations"]


# ------------------------------------------------------------------------------------------ Kabsch
def kabsch_rotation(x: Any, y: Any, weights: Any = None) -> tuple[Any, Any]:
    """The rotation ``R`` (det +1) minimising ``Σ_j w_j |R x_j − y_j|²`` for *centred* points.

    Args:
        x, y: ``[n, 3]`` or ``[B, n, 3]`` points in correspondence, each already centred at its
            weighted centroid (no translation is fitted here).
        weights: ``[n]`` (or ``[B, n]``) non-negative weights, normalised to sum to 1 (default uniform).

    Returns:
        ``(R [..., 3, 3], corr [...])``: ``corr = Σ_j w_j y_jᵀ R x_j``, the maximised correlation;
        the optimal uniform scale of ``x`` onto ``y`` is ``corr / Σ_j w_j |x_j|²``.
    """
    xt, np_dtype = as_tensor(x, "x")
    yt, _ = as_tensor(y, "y")
    yt = yt.to(dtype=xt.dtype, device=xt.device)
    w = normalised_weights(weights, xt.shape[-2], xt)
    cov = yt.transpose(-1, -2) @ (w[..., :, None] * xt)  # [..., 3, 3] = Σ w y xᵀ
    U, S, Vh = torch.linalg.svd(cov)
    # If the best orthogonal fit is a reflection, flipping the axis of the smallest singular value
    # gives the best rotation; for planar or collinear points this picks the proper one of the two
    # equally good fits.
    d = torch.linalg.det(U @ Vh).sign()
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(S.shape, dtype=S.dtype, device=S.device)
    D[..., -1] = d
    R = (U * D[..., None, :]) @ Vh
    return back(R, np_dtype), back((S * D).sum(-1), np_dtype)


def kabsch(P: Any, Q: Any, scale: bool = False, weights: Any = None) -> tuple[Any, ...]:
    """The rigid motion (or similarity) best carrying ``P`` onto ``Q`` in weighted least squares.

    Minimises ``Σ_j w_j |s R p_j + t − q_j|²`` over rotations ``R`` (det +1, never a reflection,
    even for planar, collinear or mirrored inputs), translations ``t`` and, with ``scale=True``,
    ``s > 0`` (Umeyama 1991); otherwise ``s = 1``.

    Args:
        P, Q: ``[n, 3]`` (or batched ``[B, n, 3]``) points in correspondence, torch or numpy.
        scale: also fit a uniform scale.
        weights: ``[n]`` (or ``[B, n]``) non-negative per-point weights (default uniform).

    Returns:
        ``(R [3, 3], t [3])``, with ``Q ≈ P @ R.T + t``; with ``scale=True``, ``(R, t, s [])`` with
        ``Q ≈ s * P @ R.T + t`` (batched: a leading ``[B]`` on each). Same kind (torch or numpy),
        dtype and device as ``P``; ``t`` in the units of ``Q``.
    """
    p, np_dtype = as_tensor(P, "P")
    q, _ = as_tensor(Q, "Q")
    check_points(p, "P")
    check_points(q, "Q")
    q = q.to(dtype=p.dtype, device=p.device)
    if p.shape != q.shape:
        raise ValueError(f"P and Q must have the same shape, got {list(p.shape)} and {list(q.shape)}")
    w = normalised_weights(weights, p.shape[-2], p)
    wc = w[..., :, None]
    cp, cq = (wc * p).sum(-2), (wc * q).sum(-2)
    x = p - cp[..., None, :]
    R, corr = kabsch_rotation(x, q - cq[..., None, :], w)
    if scale:
        s = corr / (wc * x * x).sum((-2, -1)).clamp_min(torch.finfo(p.dtype).tiny)
    else:
        s = torch.ones(corr.shape, dtype=p.dtype, device=p.device)
    t = cq - s[..., None] * (R @ cp[..., :, None])[..., 0]
    out = (back(R, np_dtype), back(t, np_dtype))
    return (*out, back(s, np_dtype)) if scale else out


def rotation_angle(R_a: Any, R_b: Any | None = None) -> float:
    """Angle (radians, in ``[0, π]``) of the rotation ``R_aᵀ R_b`` (of ``R_a`` alone when ``R_b`` is
    ``None``): the geodesic distance between two ``[3, 3]`` rotations."""
    a = np.asarray(R_a.detach().cpu() if isinstance(R_a, torch.Tensor) else R_a, dtype=np.float64)
    if R_b is not None:
        a = a.T @ np.asarray(R_b.detach().cpu() if isinstance(R_b, torch.Tensor) else R_b, dtype=np.float64)
    # The antisymmetric part keeps small angles accurate where arccos of the trace would lose them.
    sin = 0.5 * np.linalg.norm([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])
    cos = 0.5 * (np.trace(a) - 1.0)
    return float(math.atan2(sin, cos))


# ------------------------------------------------------------------------------------------- starts
def _octahedral() -> np.ndarray:
    """The 24 rotations of the cube (signed permutation matrices of det +1), identity first, then by angle."""
    import itertools

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.stack(sorted(mats, key=lambda M: (round(rotation_angle(M), 9), tuple(M.ravel()))))


def _super_fibonacci(n: int) -> np.ndarray:
    """``[n, 3, 3]`` near-uniform rotations of SO(3), deterministic (Alexa 2022, super-Fibonacci spirals)."""
    phi, psi = math.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, R_ = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2 * math.pi * s / phi, 2 * math.pi * s / psi
    w, x, y, z = (r * np.sin(a), r * np.cos(a), R_ * np.sin(b), R_ * np.cos(b))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def start_rotations(n: int) -> np.ndarray:
    """``[n, 3, 3]`` initial rotations for multi-start ICP, the identity first.

    ``n ≤ 24``: the first ``n`` rotations of the cube's group, by increasing angle (24: the whole
    group, which leaves no rotation farther than 62.8° from one of them); ``n > 24``: the identity
    and ``n − 1`` near-uniform rotations (a super-Fibonacci spiral).
    """
    if n < 1:
        raise ValueError(f"the number of starts must be at least 1, got {n}")
    if n <= 24:
        return _octahedral()[:n]
    return np.concatenate([np.eye(3)[None], _super_fibonacci(n - 1)])


# ----------------------------------------------------------------------------------------------- ICP
@dataclass
class ICPResult:
    """The outcome of :func:`register_rigid`.

    Attributes:
        R: ``[3, 3]`` rotation (det +1); t: ``[3]`` translation (target units); s: uniform scale
            (1 unless fitted). The source moves as ``s * source @ R.T + t``.
        rms: RMS distance (target units) of the kept (untrimmed) source points to their nearest
            target points, at the final motion.
        iterations: ICP iterations of the final refinement.
        converged: whether the motion stopped changing (below ``tol``) before ``max_iter``.
        start: index into :func:`start_rotations` of the start that won.
        start_rms: ``[n_starts]`` trimmed RMS of every start after the coarse stage.
        start_R: ``[n_starts, 3, 3]`` the rotation each start reached in the coarse stage.
    """

    R: np.ndarray
    t: np.ndarray
    s: float
    rms: float
    iterations: int
    converged: bool
    start: int = 0
    start_rms: np.ndarray | None = None
    start_R: np.ndarray | None = None


def _numpy_points(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a tensor or an array of numbers") from None
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ValueError(f"{name} must have shape [n, 3] with n >= 3, got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite coordinates")
    return a


def _kept(dist: np.ndarray, trim: float | None) -> np.ndarray:
    """Indices of the pairs kept: all, or the ``1 − trim`` fraction with the smallest distances."""
    if not trim:
        return np.arange(dist.shape[0])
    n_keep = max(3, round((1.0 - trim) * dist.shape[0]))
    if n_keep >= dist.shape[0]:
        return np.arange(dist.shape[0])
    return np.argpartition(dist, n_keep - 1)[:n_keep]


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """The rotation ``exp([w]×)`` ``[3, 3]`` of the rotation vector ``w`` ``[3]`` (radians)."""
    theta = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(theta) / theta * K + (1 - math.cos(theta)) / theta**2 * (K @ K)


def _plane_step(x: np.ndarray, y: np.ndarray, n: np.ndarray, scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Increment ``(dR, dt, ds)`` minimising the linearised point-to-plane energy
    ``Σ (((1 + σ)(x + ω×x) + τ − y)·n)²``; ``ds = 1 + σ`` (1 without ``scale``).

    The small-angle system is solved exactly and its rotation vector ``ω`` turned into a true
    rotation, so the iterate stays in SO(3).
    """
    cols = [np.cross(x, n), n] + ([np.einsum("ij,ij->i", x, n)[:, None]] if scale else [])
    A = np.concatenate(cols, 1)  # [m, 6 or 7]: d/dω (ω×x)·n = (x×n)·ω, d/dτ = n, d/dσ = x·n
    b = -np.einsum("ij,ij->i", x - y, n)
    H = A.T @ A
    # A tiny ridge keeps the system solvable for surfaces that slide along themselves (planes, spheres).
    H += 1e-12 * np.trace(H) / len(H) * np.eye(len(H))
    xi = np.linalg.solve(H, A.T @ b)
    return _rodrigues(xi[:3]), xi[3:6], 1.0 + (float(xi[6]) if scale else 0.0)


class _Target:
    """Nearest-point queries on the target: its points (a k-d tree), or, given faces, its surface.

    On a mesh the closest surface point is searched among the triangles around the three nearest
    vertices: at the true motion every residual of a source sampled anywhere on the target
    surface is then 0, where pairing with vertices leaves a bias of the order of the edge length.
    """

    def __init__(self, verts: np.ndarray, faces: np.ndarray | None, normals: np.ndarray | None,
                 k_vertices: int = 3) -> None:
        self.verts, self.faces, self.normals, self.k = verts, faces, normals, min(k_vertices, len(verts))
        self.tree = cKDTree(verts)
        if faces is None:
            return
        flat = faces.ravel()
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=verts.shape[0])
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        ring = np.full((verts.shape[0], max(int(counts.max()), 1)), -1, dtype=np.int64)
        ring[flat[order], np.arange(flat.size) - first[flat[order]]] = order // 3
        # Rows padded with their first face, so that every slot is a real triangle (a repeat is harmless).
        self.ring = np.where(ring < 0, ring[:, :1], ring)
        self.lonely = counts == 0
        self.a = verts[faces[:, 0]]
        self.ab, self.ac = verts[faces[:, 1]] - self.a, verts[faces[:, 2]] - self.a
        self.d00 = (self.ab * self.ab).sum(1)
        self.d01 = (self.ab * self.ac).sum(1)
        self.d11 = (self.ac * self.ac).sum(1)
        fn = np.cross(self.ab, self.ac)
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)

    def _on_faces(self, x: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(points [m, 3], face [m])``: the closest point to ``x`` ``[m, 3]`` on the faces ``F`` ``[m, V]``.

        All in barycentric coordinates ``q = a + v·ab + w·ac``: the projection when it falls inside,
        else the closest point of each edge; squared distances from the Gram entries.
        """
        ap = x[:, None] - self.a[F]
        ab, ac = self.ab[F], self.ac[F]
        d20, d21, dpp = (ap * ab).sum(-1), (ap * ac).sum(-1), (ap * ap).sum(-1)
        d00, d01, d11 = self.d00[F], self.d01[F], self.d11[F]
        tiny = np.finfo(np.float64).tiny
        with np.errstate(divide="ignore", invalid="ignore"):
            den = d00 * d11 - d01 * d01
            v_in, w_in = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
            s_ab = np.clip(d20 / np.maximum(d00, tiny), 0, 1)
            s_ac = np.clip(d21 / np.maximum(d11, tiny), 0, 1)
            s_bc = np.clip((d21 - d20 - d01 + d00) / np.maximum(d11 - 2 * d01 + d00, tiny), 0, 1)
        zero = np.zeros_like(s_ab)
        v = np.stack([v_in, s_ab, zero, 1 - s_bc], -1)  # [m, V, 4]: inside, edges ab, ac, bc
        w = np.stack([w_in, zero, s_ac, s_bc], -1)
        d2 = (dpp[..., None] - 2 * (v * d20[..., None] + w * d21[..., None]) + v * v * d00[..., None]
              + 2 * v * w * d01[..., None] + w * w * d11[..., None])
        inside = (v_in >= 0) & (w_in >= 0) & (v_in + w_in <= 1)  # False for degenerate faces (NaN)
        d2[..., 0] = np.where(inside, d2[..., 0], np.inf)
        flat = np.argmin(d2.reshape(len(x), -1), 1)
        rows, slot, kind = np.arange(len(x)), flat // 4, flat % 4
        face = F[rows, slot]
        vv, ww = v[rows, slot, kind], w[rows, slot, kind]
        return self.a[face] + vv[:, None] * self.ab[face] + ww[:, None] * self.ac[face], face

    def closest(self, x: np.ndarray, surface: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """``(points [m, 3], normals [m, 3] or None, distances [m])`` nearest to ``x`` ``[m, 3]``."""
        if self.faces is None or not surface:
            dist, j = self.tree.query(x)
            return self.verts[j], None if self.normals is None else self.normals[j], dist
        _, J = self.tree.query(x, k=self.k)
        J = J.reshape(len(x), -1)
        pts, face = self._on_faces(x, self.ring[J].reshape(len(x), -1))
        nrm = self.face_normals[face]
        lone = self.lonely[J[:, 0]]
        if lone.any():  # a nearest vertex in no face keeps the vertex pairing
            pts[lone] = self.verts[J[lone, 0]]
            if self.normals is not None:
                nrm[lone] = self.normals[J[lone, 0]]
        return pts, nrm, np.linalg.norm(pts - x, axis=1)


def _icp_loop(src: np.ndarray, target: _Target, plane: bool, R: np.ndarray, t: np.ndarray, s: float, *,
              max_iter: int, tol: float, trim: float | None, scale: bool, size: float,
              surface: bool = True) -> tuple[np.ndarray, np.ndarray, float, float, int, bool]:
    """ICP from ``(R, t, s)``: ``(R, t, s, trimmed rms, iterations, converged)``."""
    converged, it, prev = False, 0, None
    for it in range(1, max_iter + 1):
        moved = s * src @ R.T + t
        y, n, dist = target.closest(moved, surface)
        keep = _kept(dist, trim)
        if not plane:
            fit = kabsch(src[keep], y[keep], scale=scale)
            R_new, t_new, s_new = fit[0], fit[1], float(fit[2]) if scale else 1.0
        else:
            dR, dt, ds = _plane_step(moved[keep], y[keep], n[keep], scale)
            R_new, t_new, s_new = dR @ R, ds * (dR @ t) + dt, ds * s
        # Step size: the rotation change plus the displacement it causes, relative to the shape's size.
        step = rotation_angle(R, R_new) + (np.linalg.norm(t_new - t) + abs(s_new - s) * size) / size
        # Point-to-point on vertex pairs that did not change is at its fixed point: the next fit is the same.
        same = not plane and target.faces is None and prev is not None and np.array_equal(keep, prev[0]) \
            and np.array_equal(y[keep], prev[1])
        R, t, s, prev = R_new, t_new, s_new, (keep, y[keep])
        if step < tol or same:
            converged = True
            break
    _, _, dist = target.closest(s * src @ R.T + t, surface)
    rms = float(np.sqrt(np.mean(dist[_kept(dist, trim)] ** 2)))
    return R, t, s, rms, it, converged


def register_rigid(source_verts: Any, target_verts: Any, *, target_faces: Any = None, max_iter: int = 100,
                   tol: float = 1e-9, trim: float | None = None, n_starts: int = 24,
                   init: tuple[Any, Any] | None = None, scale: bool = False, method: str = "plane",
                   target_normals: Any = None, n_coarse: int = 1000, coarse_iter: int = 20,
                   seed: int = 0) -> ICPResult:
    """Rigid ICP of ``source_verts`` onto ``target_verts``, with trimming and multi-start; all information.

    Each iteration pairs every moved source point with its nearest target point (a k-d tree) or,
    with ``target_faces``, its closest point on the target surface (searched among the triangles
    around the nearest vertex); drops the ``trim`` fraction of pairs with the largest distances
    (trimmed ICP, Chetverikov et al. 2002: parts of the source absent from the target do not pull
    on the fit); and fits the motion to the rest: point-to-plane (``method="plane"``, the
    default; Chen & Medioni 1991: the distance along the target normal, linearised, a few
    iterations where point-to-point takes tens or hundreds on smooth shapes) or point-to-point
    by :func:`kabsch` (``method="point"``).

    With ``target_faces`` the vertex-pair iterations are followed by point-to-plane iterations
    on the surface (along face normals) until they converge too.

    Multi-start (``n_starts > 1``): every rotation of :func:`start_rotations` (about the source
    centroid, after ``init``) runs ``coarse_iter`` iterations of ``n_coarse`` random source points
    against the target's vertices; the start with the lowest trimmed RMS is then refined with
    every point. The first start (``init`` itself) is kept unless another does
    better by 1 %, so that a symmetric shape does not jump to an equally good, farther solution.

    Args:
        source_verts: ``[n_s, 3]`` points to move (torch or numpy); target_verts: ``[n_t, 3]``.
        target_faces: ``[m, 3]`` triangles of the target: pair with surface points, not vertices
            (unbiased where the two are sampled differently, e.g. two scans of one object).
        max_iter: iterations of the final refinement; tol: stop when the rotation changes by less
            than ``tol`` radians plus the translation by less than ``tol`` times the source's RMS radius.
        trim: fraction in ``[0, 1)`` of the worst pairs dropped at each iteration (``None``: none);
            about the fraction of the source that the target lacks.
        n_starts: initial rotations tried (1: plain local ICP from ``init``).
        init: ``(R [3, 3], t [3])`` initial motion; default the identity rotation and the
            translation putting the source's centroid on the target's.
        scale: also fit a uniform scale, starting (without ``init``) from the ratio of the RMS
            radii of the two point sets (so meant for a target that covers the whole source).
        method: ``"plane"`` or ``"point"``; target_normals: ``[n_t, 3]`` vertex normals for
            ``"plane"`` (default: from the faces, else PCA normals of 30 neighbours,
            :func:`torchfmap.gradients.vertex_normals`); on the surface the face normals are used.
        n_coarse, coarse_iter: size and length of the multi-start stage; seed: its random subsample.

    Returns:
        :class:`ICPResult` (numpy, float64; ``t`` and ``rms`` in target units).
    """
    src, tgt = _numpy_points(source_verts, "source_verts"), _numpy_points(target_verts, "target_verts")
    if method not in ("point", "plane"):
        raise ValueError(f"unknown ICP method {method!r} (expected 'point' or 'plane')")
    if trim is not None and not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be a fraction in [0, 1), got {trim}")
    if max_iter < 1 or coarse_iter < 1 or not tol > 0:
        raise ValueError(f"max_iter and coarse_iter must be at least 1 and tol positive, got {max_iter}, "
                         f"{coarse_iter} and {tol}")
    faces = None
    if target_faces is not None:
        faces = np.asarray(target_faces, dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0 or faces.min() < 0 or faces.max() >= len(tgt):
            raise ValueError(f"target_faces must be [m, 3] indices into the {len(tgt)} target vertices")
    normals = None
    if target_normals is not None:
        normals = _numpy_points(target_normals, "target_normals")
        if normals.shape != tgt.shape:
            raise ValueError(f"target_normals has shape {list(normals.shape)} but target_verts {list(tgt.shape)}")
    elif method == "plane" or faces is not None:
        from .gradients import vertex_normals

        normals = vertex_normals(tgt, faces)
    c_src, c_tgt = src.mean(0), tgt.mean(0)
    if init is None:
        R0, t0 = np.eye(3), c_tgt - c_src
    else:
        R0, t0 = (np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=np.float64) for a in init)
        if R0.shape != (3, 3) or t0.shape != (3,) or not np.allclose(R0.T @ R0, np.eye(3), atol=1e-6) \
                or np.linalg.det(R0) < 0:
            raise ValueError("init must be (R, t): a [3, 3] rotation (det +1) and a [3] translation")
    size = float(np.sqrt(((src - c_src) ** 2).sum(1).mean())) or 1.0
    s0 = float(np.sqrt(((tgt - c_tgt) ** 2).sum(1).mean())) / size if scale and init is None else 1.0
    target = _Target(tgt, faces, normals)
    pivot = R0 @ c_src + t0  # where init puts the source centroid: the starts turn about it
    plane = method == "plane"
    starts = start_rotations(n_starts)
    best, start_rms, start_R = 0, None, None
    if n_starts > 1:
        rng = np.random.default_rng(seed)
        sub = src if src.shape[0] <= n_coarse else src[rng.choice(src.shape[0], n_coarse, replace=False)]
        start_rms, start_R = np.empty(n_starts), np.empty((n_starts, 3, 3))
        for i, S in enumerate(starts):
            Ri = S @ R0
            start_R[i], _, _, start_rms[i], _, _ = _icp_loop(sub, target, plane, Ri, pivot - s0 * Ri @ c_src, s0,
                                                             max_iter=coarse_iter, tol=tol, trim=trim, scale=scale,
                                                             size=size, surface=False)
        start_rms = np.where(np.isfinite(start_rms), start_rms, np.inf)  # a start may diverge
        cand = int(np.argmin(start_rms))
        if start_rms[cand] < 0.99 * start_rms[0] - 1e-12 * size:
            best = cand
    Rb = starts[best] @ R0
    R, t, s, rms, it, conv = _icp_loop(src, target, plane, Rb, pivot - s0 * Rb @ c_src, s0, max_iter=max_iter,
                                       tol=tol, trim=trim, scale=scale, size=size, surface=False)
    if faces is not None:
        # Polish on the surface, point-to-plane (a few iterations: it converges quadratically);
        # vertex pairs are cheaper and already brought the motion close.
        # Capped: near the optimum the closest triangles can swap back and forth for many iterations
        # that no longer change the motion beyond 1e-6.
        R, t, s, rms, more, conv = _icp_loop(src, target, True, R, t, s, max_iter=min(max_iter, 30), tol=tol, trim=trim,
                                             scale=scale, size=size, surface=True)
        it += more
    return ICPResult(R, t, float(s), rms, it, conv, best, start_rms, start_R)


def rigid_icp(source_verts: Any, target_verts: Any, *, target_faces: Any = None, max_iter: int = 100,
              tol: float = 1e-9, trim: float | None = None, n_starts: int = 24, init: tuple[Any, Any] | None = None,
              scale: bool = False, method: str = "plane", target_normals: Any = None) -> tuple[Any, ...]:
    """The rigid motion aligning ``source_verts`` ``[n_s, 3]`` onto ``target_verts`` ``[n_t, 3]`` by ICP.

    Multi-start (24 rotations by default), optionally trimmed ICP without correspondences; every
    option as in :func:`register_rigid`, which also returns the RMS, iterations and chosen start.

    Returns:
        ``(R [3, 3], t [3])`` with ``source @ R.T + t`` on the target; with ``scale=True``
        ``(R, t, s)``, applied as ``s * source @ R.T + t``. Torch tensors (dtype and device of
        ``source_verts``) for a tensor source, else float64 numpy arrays.
    """
    res = register_rigid(source_verts, target_verts, target_faces=target_faces, max_iter=max_iter, tol=tol,
                         trim=trim, n_starts=n_starts, init=init, scale=scale, method=method,
                         target_normals=target_normals)
    out: tuple[Any, ...] = (res.R, res.t) + ((np.asarray(res.s),) if scale else ())
    if isinstance(source_verts, torch.Tensor):
        out = tuple(torch.as_tensor(a, dtype=source_verts.dtype, device=source_verts.device) for a in out)
    return out


# ------------------------------------------------------------------------------------------- shapes
def align_shape(source: Shape, target: Shape, **icp: Any) -> tuple[Shape, ICPResult]:
    """``source`` moved rigidly onto ``target`` by :func:`register_rigid` (same faces and vertex order),
    and the registration's :class:`ICPResult`.

    A mesh target is matched on its surface (``target_faces``).

    Args:
        source, target: :class:`~torchfmap.Shape` (meshes or point clouds) in the same units.
        **icp: options of :func:`register_rigid` (``trim``, ``n_starts``, ``scale``, ``max_iter``, ...).

    Returns:
        a new :class:`~torchfmap.Shape` named ``<source>_aligned``, and the :class:`ICPResult`.
    """
    from .shape import Shape as _Shape

    if target.faces is not None:
        icp = {"target_faces": target.faces, **icp}
    res = register_rigid(source.verts, target.verts, **icp)
    verts = res.s * source.verts @ res.R.T + res.t
    faces = None if source.faces is None else source.faces.copy()
    return _Shape(verts, faces, name=f"{source.name}_aligned" if source.name else "aligned"), res


def prealign_rotation(moving: PreparedShape, fixed: PreparedShape, **icp: Any) -> np.ndarray:
    """The rotation ``R`` ``[3, 3]`` that turns ``moving``'s normalised vertices (``moving.verts @ R.T``)
    into ``fixed``'s orientation, by multi-start rigid ICP of the two prepared shapes.

    Prepared shapes are centred at their area centroid and of unit area, so only the rotation
    matters: apply it to the coordinate channels of a network input (``feat[..., :3] @ R.T``); the
    intrinsic operators stay as they are. Reliable for the same object in a similar pose; between
    different poses the lowest trimmed RMS can be a wrong orientation (FAUST_r 007 onto 002: turned
    upside down, 178°), so a caller should compare candidate orientations by map quality.

    Args:
        moving, fixed: :class:`~torchfmap.prepared.PreparedShape`.
        **icp: options of :func:`register_rigid` (default here: 24 starts, ``trim=0.1``).

    Returns:
        ``[3, 3]`` float64 rotation (det +1).
    """
    icp = {"trim": 0.1, **icp}
    return register_rigid(moving.verts, fixed.verts, **icp).R


def prealign_rotations(moving: PreparedShape, fixed: PreparedShape, n: int = 3, *, min_angle: float = math.pi / 4,
                       **icp: Any) -> list[np.ndarray]:
    """Up to ``n`` distinct rotations ``R`` ``[3, 3]`` (``moving.verts @ R.T``) that fit ``moving``
    onto ``fixed`` by rigid ICP, the best (lowest trimmed RMS) first: candidates for a caller that
    ranks them by something other than the RMS, such as the quality of a map.

    Between different poses of one body the lowest RMS is not always the right orientation (FAUST_r
    007 onto 002: upside down), yet the right one is among the few best local fits. The starts of
    :func:`register_rigid` are ranked by their coarse RMS; a start whose coarse rotation lies within
    ``min_angle`` radians of a better one's is the same fit and is skipped; the ``n`` distinct best
    are refined with every point.

    Args:
        moving, fixed: :class:`~torchfmap.prepared.PreparedShape` (centred, unit area).
        n: rotations returned at most; min_angle: radians between two kept rotations.
        **icp: options of :func:`register_rigid` (default here: 24 starts, ``trim=0.1``).

    Returns:
        list of ``[3, 3]`` float64 rotations (det +1), at least one.
    """
    if n < 1:
        raise ValueError(f"need n >= 1 rotations, got {n}")
    icp = {"trim": 0.1, "n_starts": 24, **icp}
    src, tgt = np.asarray(moving.verts, dtype=np.float64), np.asarray(fixed.verts, dtype=np.float64)
    first = register_rigid(src, tgt, **icp)
    kept = [first.R]
    if first.start_rms is not None:
        c_src, c_tgt = src.mean(0), tgt.mean(0)
        coarse = [first.start_R[first.start]]
        for i in np.argsort(first.start_rms):
            if len(kept) == n:
                break
            Ri = first.start_R[i]
            if not np.isfinite(first.start_rms[i]) or min(rotation_angle(Ri, K) for K in coarse) < min_angle:
                continue
            coarse.append(Ri)
            res = register_rigid(src, tgt, **{**icp, "n_starts": 1, "init": (Ri, c_tgt - Ri @ c_src)})
            if min(rotation_angle(res.R, K) for K in kept) >= min_angle:
                kept.append(res.R)
    return kept
