"""Evaluation: geodesic errors of point maps against ground truth, accuracy (PCK) curves, and the
loop over a dataset's pairs that ``torchfmap eval`` runs.

Errors are exact geodesic distances on the target (the MMP algorithm, Mitchell, Mount &
Papadimitriou 1987, through ``pygeodesic``), as published tables use, divided by √area. The heat
method (Crane et al. 2013, ``potpourri3d``) is kept for large meshes and for point clouds: on
FAUST_r it reads about 9 % low (1.91 against 2.09 on 200 points of tr_reg_082 → tr_reg_099 with
the shipped model), so its figures are not comparable with published ones.
"""
from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .shape import Shape

__all__ = ["GeodesicDistances", "geodesic_error", "evaluate_pairs", "pck_curve", "Evaluation", "evaluate_dataset"]

METHODS = ("exact", "heat")


class GeodesicDistances:
    """Geodesic distances on one shape, computed from a source only when asked; never a dense
    ``n × n`` matrix.

    Args:
        shape: the mesh (point clouds always use the heat method).
        method: ``"exact"`` (MMP, default) or ``"heat"``.
        memo: keep every whole distance row computed (``n`` float32 each) and answer every lookup
            from whole rows: for the heat method, whose rows cost the same at any radius, when many
            maps onto this target are evaluated one at a time. Exact lookups without it propagate
            only as far as needed, which is cheaper for good maps.
    """

    def __init__(self, shape: Shape, method: str = "exact", memo: bool = False) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown geodesic method {method!r} (expected one of {METHODS})")
        self.method = "heat" if shape.faces is None else method
        self.sqrt_area = float(np.sqrt(shape.area()))
        self._memo: dict[int, np.ndarray] | None = {} if memo else None
        if self.method == "exact":
            from pygeodesic.geodesic import PyGeodesicAlgorithmExact

            self._exact = PyGeodesicAlgorithmExact(shape.verts, shape.faces)
        else:
            import potpourri3d as pp3d

            self._heat = (pp3d.PointCloudHeatSolver(shape.verts) if shape.faces is None
                          else pp3d.MeshHeatMethodDistanceSolver(shape.verts, shape.faces))

    def from_source(self, v: int) -> np.ndarray:
        """``[n]`` distances from vertex ``v`` to every vertex (units of the mesh)."""
        if self._memo is not None and int(v) in self._memo:
            return self._memo[int(v)]
        if self.method == "heat":
            row = np.asarray(self._heat.compute_distance(int(v)), dtype=np.float64)
        else:
            row = self._exact.geodesicDistances(np.array([int(v)]), None)[0]
        if self._memo is not None:
            self._memo[int(v)] = row = row.astype(np.float32)
        return row

    def lookup(self, v: int, targets: np.ndarray) -> np.ndarray:
        """Distances from vertex ``v`` to the vertices ``targets`` ``[t]``.

        Exact distances propagate only as far as the farthest target needs: to 0.1 √area, else
        0.5 √area, else the whole surface, so that the small errors of a good map cost little
        (0.6 ms against 70 ms for a whole row on a 5k-vertex mesh). With ``memo``, whole rows.
        """
        targets = np.asarray(targets)
        if self.method == "heat" or self._memo is not None:
            return self.from_source(v)[targets]
        wanted, where = np.unique(targets, return_inverse=True)
        for radius in (0.1 * self.sqrt_area, 0.5 * self.sqrt_area):
            try:
                d = self._exact.geodesicDistances(np.array([int(v)]), wanted, radius)[0]
            except OverflowError:  # pygeodesic's report of a target left unreached
                continue
            if np.all(np.isfinite(d)):
                return d[where]
        return self.from_source(v)[targets]


def geodesic_error(target: Shape, p2p: np.ndarray, corr_source: np.ndarray, corr_target: np.ndarray,
                   geo: GeodesicDistances | None = None, method: str = "exact") -> np.ndarray:
    """Per-point errors ``d_T(p2p[corr_source[i]], corr_target[i]) / √area(T)`` ``[p]`` (dimensionless).

    Args:
        target: the target mesh; p2p: ``[n_source]`` target vertex of each source vertex;
        corr_source, corr_target: ``[p]`` ground-truth vertex ids (0-based), row i is the same point.
        geo: the target's :class:`GeodesicDistances`, to share between calls; method: else, its method.
    """
    return evaluate_pairs({0: (target, geo)}, [(0, p2p, corr_source, corr_target)], method=method)[0]


def evaluate_pairs(targets: dict, jobs: Sequence[tuple], method: str = "exact") -> list[np.ndarray]:
    """Errors for many maps, sharing each target's geodesic computations (one propagation per
    distinct ground-truth vertex, as far as the farthest prediction needs).

    Args:
        targets: key → ``(Shape, GeodesicDistances | None)``.
        jobs: ``(target_key, p2p [n_s], corr_source [p], corr_target [p])`` tuples.
        method: ``"exact"`` or ``"heat"``, for targets given without distances.

    Returns:
        one ``[p]`` error array per job (normalised by √area of its target).
    """
    geos = {key: geo if geo is not None else GeodesicDistances(shape, method) for key, (shape, geo) in targets.items()}
    results: list[np.ndarray] = []
    by_target: dict = defaultdict(list)
    for j, (key, p2p, cs, ct) in enumerate(jobs):
        p2p, cs, ct = np.asarray(p2p), np.asarray(cs), np.asarray(ct)
        if cs.shape != ct.shape:
            raise ValueError(f"ground truth rows differ in length: {cs.size} on the source, {ct.size} on the target")
        if cs.size and cs.max() >= p2p.shape[0]:
            raise ValueError(f"ground truth indexes vertex {int(cs.max())} but the map has only {p2p.shape[0]} entries")
        by_target[key].append((j, p2p[cs], ct))
        results.append(np.zeros(len(cs)))
    for key, items in by_target.items():
        geo = geos[key]
        pred = np.concatenate([p for _, p, _ in items])
        true = np.concatenate([t for _, _, t in items])
        out = np.empty(pred.size)
        order = np.argsort(true, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(true[order]) != 0])
        for lo, hi in zip(starts, np.r_[starts[1:], order.size]):
            rows = order[lo:hi]
            out[rows] = geo.lookup(int(true[rows[0]]), pred[rows])
        offset = 0
        for j, p, _ in items:
            results[j] = out[offset:offset + p.size] / geo.sqrt_area
            offset += p.size
    return results


def pck_curve(errors: Iterable[np.ndarray], thresholds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of points with error ≤ t for each threshold: ``(thresholds [T], accuracy [T])``."""
    e = np.concatenate([np.ravel(x) for x in errors])
    thresholds = np.linspace(0, 0.25, 101) if thresholds is None else thresholds
    return thresholds, (e[None, :] <= thresholds[:, None]).mean(1)


@dataclass
class Evaluation:
    """Errors of a set of pairs: ``pairs`` ``(source, target)`` names, ``errors`` one ``[p]`` array
    per pair (÷ √area), seconds spent producing the maps and measuring them."""

    pairs: list[tuple[str, str]]
    errors: list[np.ndarray]
    match_seconds: float = 0.0
    eval_seconds: float = 0.0
    method: str = "exact"

    @property
    def per_pair(self) -> np.ndarray:
        """``[pairs]`` mean error of each pair (÷ √area)."""
        return np.array([float(np.mean(e)) for e in self.errors])


def evaluate_dataset(root: str | Path, pairs: Sequence[tuple[str, str]], mapper: Callable, *, shapes_dir: str = "off",
                     method: str = "exact", progress: bool = True) -> Evaluation:
    """Mean geodesic errors of maps on a dataset in the standard layout (``root/shapes_dir``,
    ``root/corres/*.vts``; without ``corres/``, identity ground truth).

    Args:
        root: the dataset folder; pairs: ``(source name, target name)`` list.
        mapper: ``mapper(source, target, source_name, target_name) -> p2p [n_source]`` with
            :class:`~torchfmap.prepared.PreparedShape` arguments (a matcher, or a reader of
            precomputed map files). Each shape is prepared once.
        method: geodesic distances, ``"exact"`` or ``"heat"``.
        progress: show a progress bar (stderr).
    """
    import sys

    from tqdm import tqdm

    from .data.datasets import ShapeDataset
    from .prepared import PreparedShape

    root = Path(root)
    has_corr = (root / "corres").is_dir()
    names = sorted({n for pr in pairs for n in pr})
    # PreparedShape repairs what scanners give (components, degenerate faces): no strict validation here.
    ds = ShapeDataset(root, names=names, shape_dir=shapes_dir, same_connectivity=not has_corr, validate=False,
                      cache=True)
    prepared: dict[str, PreparedShape] = {}

    def get(name: str) -> PreparedShape:
        if name not in prepared:
            prepared[name] = PreparedShape(ds[name]["shape"])
        return prepared[name]

    by_target: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for i, (a, b) in enumerate(pairs):
        by_target[b].append((i, a))
    errors: list[np.ndarray | None] = [None] * len(pairs)
    match_time = eval_time = 0.0
    bar = tqdm(total=len(pairs), unit="pair", desc="eval", file=sys.stderr, dynamic_ncols=True, disable=not progress)
    try:
        # Grouped by target, so each target's geodesics are shared by its pairs and then dropped.
        for tname, items in by_target.items():
            target, jobs = get(tname), []
            for i, sname in items:
                t0 = time.perf_counter()
                p2p = mapper(get(sname), target, sname, tname)
                match_time += time.perf_counter() - t0
                jobs.append((tname, p2p, ds[sname]["corr"], ds[tname]["corr"]))
                bar.set_postfix_str(f"{sname}->{tname}", refresh=False)
                bar.update()
            t0 = time.perf_counter()
            # Errors are measured on the target as loaded: geodesics ÷ √area do not depend on the scale.
            for (i, _), e in zip(items, evaluate_pairs({tname: (ds[tname]["shape"], None)}, jobs, method)):
                errors[i] = e
            eval_time += time.perf_counter() - t0
    finally:
        bar.close()
    return Evaluation(list(pairs), errors, match_time, eval_time, method)  # type: ignore[arg-type]
