"""Evaluation: geodesic errors of point maps against ground truth, accuracy (PCK) curves."""
from __future__ import annotations

from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np

from .shape import Shape

__all__ = ["GeodesicDistances", "geodesic_error", "evaluate_pairs", "pck_curve"]


class GeodesicDistances:
    """Geodesic distances on one mesh by the heat method (Crane et al. 2013, via potpourri3d),
    computed from a source only when asked; never a dense n × n matrix."""

    def __init__(self, shape: Shape, memo: bool = False):
        """``memo``: keep every distance column computed (``n`` floats each), for callers that
        evaluate many maps onto this target one at a time; at most ``n × n`` floats."""
        import potpourri3d as pp3d

        self._memo: dict[int, np.ndarray] | None = {} if memo else None

        if shape.faces is None:
            self._solver = pp3d.PointCloudHeatSolver(shape.verts)
            self._fn = self._solver.compute_distance
        else:
            self._solver = pp3d.MeshHeatMethodDistanceSolver(shape.verts, shape.faces)
            self._fn = self._solver.compute_distance
        self.sqrt_area = float(np.sqrt(shape.area()))

    def from_source(self, v: int) -> np.ndarray:
        """``[n]`` distances from vertex ``v`` (units of the mesh)."""
        if self._memo is None:
            return np.asarray(self._fn(int(v)))
        col = self._memo.get(int(v))
        if col is None:
            col = self._memo[int(v)] = np.asarray(self._fn(int(v)), dtype=np.float32)
        return col


def geodesic_error(
    target: Shape, p2p: np.ndarray, corr_source: np.ndarray, corr_target: np.ndarray, geo: GeodesicDistances | None = None
) -> np.ndarray:
    """Per-point errors ``d_T(p2p[corr_source[i]], corr_target[i]) / √area(T)`` ``[p]`` (dimensionless).

    Args:
        target: the target mesh; p2p: ``[n_source]`` target vertex of each source vertex;
        corr_source, corr_target: ``[p]`` ground-truth vertex ids (0-based), row i is the same point.
    """
    return evaluate_pairs({0: (target, geo)}, [(0, p2p, corr_source, corr_target)])[0]


def evaluate_pairs(targets: dict, jobs: Sequence[tuple]) -> list[np.ndarray]:
    """Errors for many maps, sharing each target's geodesic computations.

    Args:
        targets: key → ``(Shape, GeodesicDistances | None)``.
        jobs: ``(target_key, p2p [n_s], corr_source [p], corr_target [p])`` tuples.

    Returns:
        one ``[p]`` error array per job (normalised by √area of its target).
    """
    geos = {}
    for key, (shape, geo) in targets.items():
        geos[key] = geo if geo is not None else GeodesicDistances(shape)
    results: list[np.ndarray | None] = [None] * len(jobs)
    by_target: dict = defaultdict(list)
    for j, (key, p2p, cs, ct) in enumerate(jobs):
        p2p = np.asarray(p2p)
        if np.asarray(cs).max() >= p2p.shape[0]:
            raise ValueError(f"ground truth indexes vertex {int(np.max(cs))} but the map has only {p2p.shape[0]} entries")
        by_target[key].append((j, p2p[np.asarray(cs)], np.asarray(ct)))
        results[j] = np.zeros(len(cs))
    for key, items in by_target.items():
        geo = geos[key]
        # Group needed look-ups by ground-truth target vertex: one heat solve per distinct vertex.
        need: dict[int, list] = defaultdict(list)
        for j, pred, ct in items:
            for i, (a, b) in enumerate(zip(pred, ct)):
                need[int(b)].append((j, i, int(a)))
        for b, lookups in need.items():
            d = geo.from_source(b)
            for j, i, a in lookups:
                results[j][i] = d[a]
        for j, _, _ in items:
            results[j] /= geo.sqrt_area
    return results  # type: ignore[return-value]


def pck_curve(errors: Iterable[np.ndarray], thresholds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of points with error ≤ t for each threshold: ``(thresholds [T], accuracy [T])``."""
    e = np.concatenate([np.ravel(x) for x in errors])
    thresholds = np.linspace(0, 0.25, 101) if thresholds is None else thresholds
    return thresholds, (e[None, :] <= thresholds[:, None]).mean(1)
