"""Consistent maps in a collection: pairwise matches, then one functional map network for them all.

    import torchfmap as tfm
    from torchfmap.collection import match_collection
    res = match_collection(["a.off", "b.off", "c.off"])          # classical pairwise maps + Consistent ZoomOut
    res = match_collection(paths, model="pretrained")             # learned pairwise maps
    res.maps["a", "b"]          # [n_a] int64: vertex of b for each vertex of a (consistent)
    res.pairwise["a", "b"]      # the same pair's own map, before synchronisation
    res.cycle_error             # {"before": ..., "after": ...}

Each shape is prepared once (:func:`~torchfmap.prepared.prepare`); :func:`~torchfmap.match` runs
on every needed ordered pair (all of them by default, or the given subset, which must connect
the shapes); the pairwise functional maps then go through Consistent ZoomOut
(:func:`~torchfmap.fmap.network.consistent_zoomout`), which returns maps for every ordered pair,
matched or not. Point maps are given on the shapes' vertices as loaded, like :func:`~torchfmap.match`.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .defaults import CZO_DEFAULTS
from .fmap.network import (
    _check_network,
    consistent_zoomout,
    cycle_consistency_error,
    pointmap_cycle_error,
)
from .prepared import PreparedShape, ensure_bases, prepare

__all__ = ["CZO_DEFAULTS", "CollectionResult", "match_collection", "synchronize"]

Pair = tuple[str, str]

@dataclass
class CollectionResult:
    """What :func:`match_collection` (and :func:`synchronize`) return.

    Attributes:
        names: the shapes' names, in the order given (``PreparedShape.name``, unique).
        maps: ``{(source, target): p2p [n_source]}`` int64, for each vertex of the source (as
            loaded) its vertex on the target: the consistent maps for every ordered pair (with
            ``consistent=False``, the pairwise maps of the matched pairs).
        fmaps: ``{(source, target): C [k, k]}`` float64: target coefficients to source
            coefficients, as :attr:`MatchResult.fmap_t2s <torchfmap.MatchResult>` (cycle-consistent).
        pairwise: ``{(source, target): p2p [n_source]}`` of each matched pair before synchronisation.
        pairwise_fmaps: ``{(source, target): C}`` of each matched pair, as ``fmaps``.
        cycle_error: ``{"before", "after"}``: :func:`~torchfmap.fmap.network.cycle_consistency_error`
            (relative, dimensionless) of the pairwise and of the consistent functional maps.
        pointmap_cycle_error: ``{"before", "after"}``: :func:`~torchfmap.fmap.network.pointmap_cycle_error`
            of the point maps, on the unit-area shapes (a fraction of √area).
        timings: seconds per stage (``prepare``: loading and the bases, ``pairwise``, ``synchronize``,
            ``total``).
    """

    names: list[str]
    maps: dict[Pair, np.ndarray]
    fmaps: dict[Pair, torch.Tensor]
    pairwise: dict[Pair, np.ndarray]
    pairwise_fmaps: dict[Pair, torch.Tensor]
    cycle_error: dict[str, float] = field(default_factory=dict)
    pointmap_cycle_error: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def map(self, source: str, target: str) -> np.ndarray:
        """``[n_source]`` int64: the target vertex of each source vertex."""
        try:
            return self.maps[(source, target)]
        except KeyError:
            raise KeyError(f"no map {source} -> {target} (shapes: {', '.join(self.names)})") from None


def _names(shapes: Sequence[PreparedShape]) -> list[str]:
    names = [s.name or f"shape{i}" for i, s in enumerate(shapes)]
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            raise ValueError(f"shapes {seen[n]} and {i} are both named {n!r}; map files and results are keyed by name")
        seen[n] = i
    return names


def _pair_indices(pairs: Sequence[Any] | None, names: list[str]) -> list[tuple[int, int]]:
    """Ordered ``(source, target)`` index pairs from names or indices (default: all ordered pairs)."""
    n = len(names)
    if pairs is None:
        return [(a, b) for a in range(n) for b in range(n) if a != b]
    index = {name: i for i, name in enumerate(names)}
    out = []
    for p in pairs:
        if len(p) != 2:
            raise ValueError(f"pair {p!r} must be (source, target)")
        ab = []
        for v in p:
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                if not 0 <= int(v) < n:
                    raise ValueError(f"pair {tuple(p)}: index {v} is out of range for {n} shapes")
                ab.append(int(v))
            elif str(v) in index:
                ab.append(index[str(v)])
            else:
                raise ValueError(f"pair {tuple(p)}: no shape named {v!r} (shapes: {', '.join(names)})")
        if ab[0] == ab[1]:
            raise ValueError(f"pair {tuple(p)} maps a shape to itself")
        out.append((ab[0], ab[1]))
    return list(dict.fromkeys(out))


def match_collection(shapes: Sequence[Any], pairs: Sequence[Any] | None = None, model: Any = None, *,
                     consistent: bool = True, czo: Mapping[str, Any] | None = None, progress: bool = True,
                     cache: bool = True, **match_options: Any) -> CollectionResult:
    """Consistent maps between every ordered pair of a collection of shapes.

    Args:
        shapes: file paths, :class:`~torchfmap.Shape` or :class:`~torchfmap.prepared.PreparedShape`
            (at least 2, with distinct names: a file's stem).
        pairs: the ordered ``(source, target)`` pairs to match, by name or index (default every
            ordered pair). They must connect all shapes; with ``consistent``, maps come back for
            every ordered pair all the same.
        model: ``None`` (classical pipeline) or a learned model for the pairwise maps, as
            :func:`~torchfmap.match` takes (loaded once).
        consistent: synchronise by Consistent ZoomOut (else return the pairwise maps only).
        czo: Consistent ZoomOut's options over :data:`CZO_DEFAULTS` (``k_init``, ``k_final``,
            ``step``, ``latent_ratio``, ``weighting``, ``isometric``, ``samples``: see
            :func:`synchronize`); the pairwise ZoomOut's own sizes go in ``match_options``.
        progress: a progress bar on stderr; cache: the disk cache for bases and operators.
        **match_options: passed to every :func:`~torchfmap.match` call (``partial`` and
            ``landmarks`` do not apply to a collection).

    Returns:
        :class:`CollectionResult`.
    """
    for bad in ("partial", "landmarks"):
        if match_options.get(bad):
            raise ValueError(f"option {bad} applies to one pair, not to match_collection")
    match_options.pop("partial", None)
    match_options.pop("landmarks", None)
    t0 = time.perf_counter()
    prepared = [prepare(s, cache=cache) for s in shapes]
    if len(prepared) < 2:
        raise ValueError(f"a collection needs at least 2 shapes, got {len(prepared)}")
    names = _names(prepared)
    todo = _pair_indices(pairs, names)
    czo = _czo_options(czo)
    if consistent:
        _check_network({(b, a): None for a, b in todo}, len(names))  # before any matching, not after

    from tqdm import tqdm

    from .learned import load_model
    from .matching import match

    net = None if model is None else load_model(model)
    if consistent:
        # The largest basis first: the pairwise matches then read their sizes off it (a basis only
        # grows), instead of each shape being solved once for the matches and again for the network.
        ensure_bases(prepared, int(czo["k_final"]))
    t_prep = time.perf_counter() - t0
    pw: dict[Pair, np.ndarray] = {}
    pw_f: dict[Pair, torch.Tensor] = {}
    t1 = time.perf_counter()
    with tqdm(todo, unit="pair", desc="match", file=sys.stderr, dynamic_ncols=True, disable=not progress) as bar:
        for a, b in bar:
            bar.set_postfix_str(f"{names[a]}->{names[b]}", refresh=False)
            r = match(prepared[a], prepared[b], net, cache=cache, **match_options)
            pw[(names[a], names[b])], pw_f[(names[a], names[b])] = r.p2p_s2t, torch.as_tensor(r.fmap_t2s, dtype=torch.float64)
    t_pair = time.perf_counter() - t1
    if not consistent:
        res = CollectionResult(names, dict(pw), dict(pw_f), pw, pw_f)
        res.cycle_error["before"] = cycle_consistency_error(_network_maps(pw_f, names), _common_size(pw_f))
        res.timings = {"prepare": t_prep, "pairwise": t_pair, "total": time.perf_counter() - t0}
        return res
    res = synchronize(prepared, pw_f, pairwise=pw, progress=progress, **czo)
    res.timings = {"prepare": t_prep, "pairwise": t_pair, **res.timings, "total": time.perf_counter() - t0}
    return res


def _czo_options(given: Mapping[str, Any] | None) -> dict[str, Any]:
    unknown = sorted(set(given or {}) - set(CZO_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown Consistent ZoomOut option {unknown[0]!r} (expected one of {sorted(CZO_DEFAULTS)})")
    return {**CZO_DEFAULTS, **(given or {})}


def _common_size(fmaps: dict[Pair, torch.Tensor]) -> int:
    return min(min(C.shape) for C in fmaps.values())


def _network_maps(fmaps_t2s: dict[Pair, torch.Tensor], names: list[str]) -> dict[tuple[int, int], torch.Tensor]:
    """``{(i, j): C_ij}`` in the network's convention from ``{(source, target): fmap_t2s}``: the map
    of a match carries target functions to the source, so it is the edge ``(target, source)``."""
    index = {n: i for i, n in enumerate(names)}
    return {(index[t], index[s]): C for (s, t), C in fmaps_t2s.items()}


def synchronize(shapes: Sequence[PreparedShape], pairwise_fmaps: dict[Pair, torch.Tensor], *,
                pairwise: dict[Pair, np.ndarray] | None = None, k_init: int | None = None, k_final: int = 200,
                step: int = 10,
                latent_ratio: float = 0.9, weighting: str = "both", isometric: bool = True,
                samples: int | None = 1500, progress: bool = False,
                callback: Callable[[int], None] | None = None) -> CollectionResult:
    """Consistent maps for every ordered pair from pairwise maps already computed.

    Args:
        shapes: the prepared shapes (their names key the maps).
        pairwise_fmaps: ``{(source, target): fmap_t2s [k, k]}`` as :attr:`MatchResult.fmap_t2s
            <torchfmap.MatchResult>` (target coefficients to source coefficients, in the prepared
            shapes' bases), ``k ≥ k_init``, connecting all shapes.
        pairwise: the matched pairs' point maps ``{(source, target): p2p [n_source]}``, kept in
            the result (and measured for ``pointmap_cycle_error["before"]``) when given.
        k_init, k_final, step, latent_ratio, weighting, isometric: of
            :func:`~torchfmap.fmap.network.consistent_zoomout`; ``k_init=None`` starts from the
            pairwise maps' full size (at most ``k_final``), so that no refinement they had is thrown away.
        samples: farthest-point samples per shape for the intermediate iterations (``None``: all).
        progress: a bar on stderr over the map sizes; callback: called with each size reached.

    Returns:
        :class:`CollectionResult` with maps for every ordered pair.
    """
    names = _names(shapes)
    index = {n: i for i, n in enumerate(names)}
    for s, t in pairwise_fmaps:
        if s not in index or t not in index:
            raise ValueError(f"map {s} -> {t} names a shape not in the collection ({', '.join(names)})")
    n = len(shapes)
    if k_init is None:
        k_init = min(_common_size(pairwise_fmaps), k_final)
    t0 = time.perf_counter()
    ensure_bases(list(shapes), k_final)
    bases = [s.basis(k_final) for s in shapes]
    smp = None if samples is None else [torch.as_tensor(s.samples(int(samples))) for s in shapes]
    t_bases = time.perf_counter() - t0

    from tqdm import tqdm

    sizes = len(range(k_init, k_final, step)) + 1
    bar = tqdm(total=sizes, unit="size", desc="consistent zoomout", file=sys.stderr, dynamic_ncols=True,
               disable=not progress)

    def tick(k: int) -> None:
        bar.update()
        bar.set_postfix_str(f"k={k}", refresh=False)
        if callback is not None:
            callback(k)

    edges = [(i, j) for i in range(n) for j in range(n) if i != j]
    t1 = time.perf_counter()
    try:
        net = _network_maps(pairwise_fmaps, names)
        out = consistent_zoomout(net, [b.evecs for b in bases], [b.mass for b in bases], k_init, k_final, step,
                                 latent_ratio=latent_ratio, samples=smp, weighting=weighting, isometric=isometric,
                                 pairs=edges, callback=tick)
    finally:
        bar.close()
    t_sync = time.perf_counter() - t1
    maps, fmaps = {}, {}
    for i, j in edges:
        # Network edge (i, j) carries functions on i to j; its point map sends each vertex of j to i:
        # it is the match with source j and target i.
        src, tgt = shapes[j], shapes[i]
        core = out.p2p[(i, j)].cpu().numpy()
        maps[(names[j], names[i])] = tgt.from_core[core[src.to_core]]
        fmaps[(names[j], names[i])] = out.fmaps[(i, j)].cpu()
    res = CollectionResult(names, maps, fmaps, dict(pairwise or {}), dict(pairwise_fmaps))
    res.cycle_error = {"before": cycle_consistency_error(net, _common_size(pairwise_fmaps)),
                       "after": cycle_consistency_error(out.fmaps)}
    res.pointmap_cycle_error = {"after": pointmap_cycle_error(
        {e: p.cpu() for e, p in out.p2p.items()}, [torch.as_tensor(s.verts) for s in shapes])}
    if pairwise:
        before = {}
        for (s, t), p in pairwise.items():
            src, tgt = shapes[index[s]], shapes[index[t]]
            before[(index[t], index[s])] = torch.as_tensor(tgt.to_core[np.asarray(p)[src.from_core]])
        res.pointmap_cycle_error["before"] = pointmap_cycle_error(before, [torch.as_tensor(s.verts) for s in shapes])
    res.timings = {"bases": t_bases, "synchronize": t_sync}
    return res
