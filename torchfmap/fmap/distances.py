"""Point maps judged and refined by geodesic distances: metric distortion and trilateration.

A near-isometric map ``T: Y → X`` keeps geodesic distances, ``d_Y(a, b) ≈ d_X(T(a), T(b))``. Both
functions here read that through heat-method distances (``potpourri3d``, one prefactored solver a
mesh, a few milliseconds a source on 5k vertices), with no ground truth:

- :func:`metric_distortion` measures how far a map is from an isometry (a region sent to the
  wrong place distorts distances from everywhere else);
- :func:`geodesic_refine` improves a map whose *majority* is right: each vertex of ``Y`` is sent to
  the vertex of ``X`` whose distances to the images of a set of anchors best match its own distances
  to the anchors (trilateration), anchors whose images disagree with the others being dropped.

Distances are intrinsic to what each mesh *has*: on a part, a path may have to go around a hole
or stop at a cut, so the part's distances are never shorter than the full shape's. Trilateration
uses anchors away from the part's boundary and all of them at once, which averages that out; on
FAUST_r parts it took the partial path's error on cuts from 15.2 to about 3.6
(``benchmarks/partial.py``, see ``benchmarks/RESULTS.md``).
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["geodesic_anchors", "geodesic_refine", "heat_solver", "metric_distortion"]


def _np(a, dtype=np.float64) -> np.ndarray:
    return np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=dtype)


def heat_solver(verts, faces=None):
    """A prefactored heat-method distance solver of a mesh ``verts [n, 3]``, ``faces [m, 3]``
    (``potpourri3d.MeshHeatMethodDistanceSolver``) or, with ``faces`` ``None``, of a point cloud
    (``potpourri3d.PointCloudHeatSolver``, on its tufted Laplacian); share it between calls."""
    import potpourri3d as pp3d

    if faces is None:
        return pp3d.PointCloudHeatSolver(_np(verts))
    return pp3d.MeshHeatMethodDistanceSolver(_np(verts), _np(faces, np.int64))


def _distances(solver, sources: np.ndarray) -> np.ndarray:
    """``[len(sources), n]`` heat-method distances from each source vertex."""
    return np.stack([solver.compute_distance(int(i)) for i in sources])


def metric_distortion(p2p_yx: np.ndarray | torch.Tensor, verts_y, faces_y, verts_x, faces_x, *,
                      n_samples: int = 30, solvers: tuple | None = None) -> float:
    """Mean ``|d_Y(s, y) − d_X(T(s), T(y))|`` over ``n_samples`` farthest-point samples ``s`` of
    ``Y`` and all vertices ``y`` of ``Y`` (heat-method geodesics, units of the meshes): how far the
    map ``T`` (``p2p_yx`` ``[n_y]``, for each ``Y`` vertex its ``X`` vertex) is from an isometry.

    A region sent to the wrong place (a swapped limb) distorts distances from the samples a lot; a
    left–right flip of a whole symmetric shape does not (it is an isometry), which is what
    :func:`~torchfmap.symmetry.orientation_score` sees. ``solvers``: ``(Y's, X's)``
    :func:`heat_solver`, to share between calls.
    """
    from ..sampling import farthest_point_sampling

    p2p = _np(p2p_yx, np.int64)
    vy = _np(verts_y)
    sy, sx = solvers if solvers is not None else (heat_solver(verts_y, faces_y), heat_solver(verts_x, faces_x))
    s = farthest_point_sampling(vy, min(n_samples, vy.shape[0]))
    dy, dx = _distances(sy, s), _distances(sx, p2p[s])
    return float(np.abs(dy - dx[:, p2p]).mean())


def geodesic_refine(p2p_yx: np.ndarray | torch.Tensor, verts_y, faces_y, verts_x, faces_x, *,
                    n_anchors: int = 64, n_iter: int = 4, keep: float = 0.7,
                    weights_y: np.ndarray | torch.Tensor | None = None, solvers: tuple | None = None,
                    anchors: tuple[np.ndarray, np.ndarray] | None = None, chunk: int = 1024):
    """Refine a point map ``Y → X`` by geodesic trilateration from anchors.

    Each round: the anchors' images ``T(a_i)`` give distance functions ``d_X(T(a_i), ·)`` on ``X``;
    an anchor is trusted when its distances to the other anchors are kept by the map (its median
    ``|d_Y(a_i, a_j) − d_X(T(a_i), T(a_j))|`` among the lowest ``keep`` fraction); every ``Y`` vertex
    ``y`` then goes to ``argmin_x Σ_i (d_Y(a_i, y) − d_X(T(a_i), x))²`` over the trusted anchors.
    A wrong region moves when the anchors elsewhere place it; a map wrong almost everywhere, or
    a left–right flip of a symmetric shape (an isometry), stays as it is.

    Args:
        p2p_yx: ``[n_y]`` int, for each ``Y`` vertex its ``X`` vertex (array or tensor).
        verts_y ``[n_y, 3]``, faces_y ``[m_y, 3]``, verts_x ``[n_x, 3]``, faces_x ``[m_x, 3]``: the
            meshes, at one scale (a part prepared at its full shape's scale); faces ``None`` for a
            point cloud.
        n_anchors: farthest-point anchors on ``Y``; n_iter: rounds; keep: the trusted fraction.
        weights_y: ``[n_y]`` (for example :func:`~torchfmap.fmap.partial.boundary_weights`):
            anchors are drawn where it exceeds 0.5 (away from a part's cut), all vertices when
            ``None`` or when too few qualify.
        solvers: ``(Y's, X's)`` :func:`heat_solver`; anchors: ``(anchor vertices [a], their
            distances on Y [a, n_y])`` from an earlier call (the part side does not depend on the
            map, so candidates share it).
        chunk: rows of ``Y`` per block of the ``[n_y, n_x]`` cost (memory ``8·chunk·n_x`` bytes).

    Returns:
        ``[n_y]`` int64 refined map, a tensor on ``p2p_yx``'s device if it was a tensor.
    """
    p2p = _np(p2p_yx, np.int64)
    vy = _np(verts_y)
    if p2p.shape != (vy.shape[0],):
        raise ValueError(f"p2p_yx has shape {tuple(p2p.shape)}, expected ({vy.shape[0]},): one X vertex per Y vertex")
    sy, sx = solvers if solvers is not None else (heat_solver(verts_y, faces_y), heat_solver(verts_x, faces_x))
    if anchors is None:
        anchors = geodesic_anchors(vy, sy, n_anchors, weights_y)
    a, Dy = anchors
    Ay = Dy.T  # [n_y, a]
    for _ in range(max(0, int(n_iter))):
        Dx = _distances(sx, p2p[a])  # [a, n_x]
        med = np.median(np.abs(Dy[:, a] - Dx[:, p2p[a]]), axis=1)
        trusted = med <= np.quantile(med, keep)
        A, B = Ay[:, trusted], Dx[trusted].T
        b2 = (B * B).sum(1)
        new = np.empty_like(p2p)
        for i in range(0, A.shape[0], chunk):
            # ‖a − b‖² up to the row constant ‖a‖², which the argmin over x ignores.
            new[i:i + chunk] = (b2[None] - 2.0 * (A[i:i + chunk] @ B.T)).argmin(1)
        if np.array_equal(new, p2p):
            break
        p2p = new
    if isinstance(p2p_yx, torch.Tensor):
        return torch.as_tensor(p2p, device=p2p_yx.device)
    return p2p


def geodesic_anchors(verts_y: np.ndarray, solver_y, n_anchors: int = 64,
                     weights_y: np.ndarray | torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(anchors [a], distances [a, n_y])``: farthest-point anchors of ``Y`` (where ``weights_y >
    0.5`` when given and at least ``n_anchors`` vertices qualify) and their heat-method distances;
    the ``anchors`` argument of :func:`geodesic_refine`."""
    from ..sampling import farthest_point_sampling

    vy = _np(verts_y)
    cand = np.arange(vy.shape[0])
    if weights_y is not None:
        inner = np.flatnonzero(_np(weights_y) > 0.5)
        if inner.size >= n_anchors:
            cand = inner
    a = cand[farthest_point_sampling(vy[cand], min(n_anchors, cand.size))]
    return a, _distances(solver_y, a)
