"""Carry per-vertex data of one shape to another: labels, real functions, colours, texture coordinates.

    import torchfmap as tfm
    labels_t = tfm.transfer(labels_s, "source.off", "target.off", labels=True)         # map computed
    f_t = tfm.transfer(f_s, "source.off", "target.off", map_s2t=p2p)                   # a map file's map
    rgb_t = tfm.transfer(rgb_s, src, tgt, map_s2t=p2p, via="fmap")                     # smooth colours

Two ways (``via``):

- ``"pointmap"``: each target vertex takes the value of a source vertex (the pull-back
  ``f_t = f_s[p2p_t2s]``). Exact values: labels stay labels, colours stay colours.
- ``"fmap"``: the values (for labels, each label's indicator function) are projected on the
  source's eigenbasis, carried by the functional map ``C_s→t`` and reconstructed on the target; a
  label is the arg-max of the carried indicators. Smooth: it removes the speckle of a noisy point
  map at the price of rounding the boundaries and blurring detail beyond the basis size.

The maps: a computed one is ``match(target, source)``, whose point map gives each target vertex
its source vertex and whose functional map carries source coefficients to the target, the two
things a transfer needs. A given source → target point map (what ``torchfmap match`` writes) is
turned around by :func:`invert_pointmap`: each target vertex takes the source vertex whose image
lies nearest to it.
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["transfer", "invert_pointmap", "TRANSFER_VIA", "DEFAULT_VIA"]

TRANSFER_VIA = ("pointmap", "fmap")
#: The default way, from ``benchmarks/transfer.py`` (see ``benchmarks/RESULTS.md``).
DEFAULT_VIA = "pointmap"


def invert_pointmap(p2p_s2t: np.ndarray, target_verts: np.ndarray) -> np.ndarray:
    """A target → source point map from a source → target one.

    Args:
        p2p_s2t: ``[n_s]`` int, the target vertex of each source vertex.
        target_verts: ``[n_t, 3]`` the target's vertex positions (any units).

    Returns:
        ``[n_t]`` int64: for each target vertex, a source vertex mapped onto it, or, where none is,
        the source vertex whose image is nearest (Euclidean, on the target).
    """
    from scipy.spatial import cKDTree

    p2p_s2t = np.asarray(p2p_s2t, dtype=np.int64)
    target_verts = np.asarray(target_verts, dtype=np.float64)
    if p2p_s2t.ndim != 1 or p2p_s2t.size == 0:
        raise ValueError(f"point map must be a non-empty 1-D index array, got shape {list(p2p_s2t.shape)}")
    if p2p_s2t.min() < 0 or p2p_s2t.max() >= target_verts.shape[0]:
        raise ValueError(f"point map indices must lie in [0, {target_verts.shape[0]}) (the target's vertices), "
                         f"got {int(p2p_s2t.min())}..{int(p2p_s2t.max())}")
    return cKDTree(target_verts[p2p_s2t]).query(target_verts)[1].astype(np.int64)


def _as_values(values: Any, n: int, labels: bool) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim not in (1, 2) or arr.shape[0] != n:
        raise ValueError(f"values have shape {list(arr.shape)}; expected [{n}] or [{n}, d], one row per source vertex")
    if labels:
        if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError("labels must be one integer per source vertex")
    elif not np.all(np.isfinite(arr.astype(np.float64))):
        bad = int(np.argmax(~np.isfinite(arr.astype(np.float64)).reshape(n, -1).all(1)))
        raise ValueError(f"values are not finite (first at source vertex {bad})")
    return arr


def _through_fmap(values: np.ndarray, labels: bool, C_st, source, target) -> np.ndarray:
    """Values on the source's original vertices → the target's, by ``Φ_t C_st Φ_s⁺`` on the
    shapes' cores (the vertices the bases live on)."""
    import torch

    ky, kx = C_st.shape
    bs, bt = source.basis(kx, dtype=torch.float64), target.basis(ky, dtype=torch.float64)
    core = values[source.from_core]
    if labels:
        ids, inverse = np.unique(core, return_inverse=True)
        f = torch.nn.functional.one_hot(torch.as_tensor(inverse.reshape(-1)), len(ids)).double()
    else:
        f = torch.as_tensor(core, dtype=torch.float64)
    out = bt.reconstruct(C_st.to(torch.float64) @ bs.project(f)).numpy()
    out = ids[out.argmax(-1)] if labels else out.astype(np.result_type(values.dtype, np.float32))
    return out[target.to_core]


def transfer(values: Any, source: Any, target: Any, *, labels: bool = False, map_s2t: Any = None,
             result: Any = None, via: str = DEFAULT_VIA, k: int | None = None, model: Any = None, cache: bool = True,
             **match_options: Any) -> np.ndarray:
    """Carry per-vertex ``values`` of ``source`` to ``target``.

    Args:
        values: ``[n_s]`` or ``[n_s, d]`` per source vertex (vertices as in the file): integer
            labels with ``labels=True``, else real values (functions, RGB(A) colours, UVs).
        source, target: shapes (path, :class:`~torchfmap.Shape` or
            :class:`~torchfmap.PreparedShape`; prepare them yourself to share bases between calls).
        labels: treat ``values`` as segment labels (through the functional map: indicators and
            arg-max; any integer ids, kept).
        map_s2t: ``[n_s]`` a source → target point map (one target vertex per source vertex, as
            ``torchfmap match`` writes); ``None`` computes ``match(target, source, model, ...)``.
        result: instead, a :class:`~torchfmap.MatchResult` of ``match(target, source)`` already
            computed (its point map gives each target vertex a source vertex, its functional map
            carries source coefficients to the target).
        via: ``"pointmap"`` or ``"fmap"`` (see the module docstring).
        k: size of the functional map with ``via="fmap"`` and a given ``map_s2t`` (default 100,
            as ZoomOut's); with a computed map, the map's own size.
        model, cache, match_options: passed to :func:`torchfmap.match` when the map is computed
            (``landmarks`` as ``(source vertex, target vertex)`` pairs; ``partial=True`` when the
            TARGET is a part of the source). Refused with ``map_s2t``.

    Returns:
        ``[n_t]`` or ``[n_t, d]``: labels (same dtype and ids), or float values.
    """
    import torch

    from .fmap.convert import pointmap_to_fmap
    from .prepared import prepare

    if via not in TRANSFER_VIA:
        raise ValueError(f"unknown via {via!r} (expected one of {', '.join(TRANSFER_VIA)})")
    if map_s2t is not None and result is not None:
        raise ValueError("give map_s2t or result, not both")
    if (map_s2t is not None or result is not None) and (model is not None or match_options):
        given = sorted(match_options) + (["model"] if model is not None else [])
        raise ValueError(f"option {given[0]} applies to a computed map, not to a given one")
    if k is not None and (via != "fmap" or map_s2t is None):
        raise ValueError("option k applies to via='fmap' with a given point map (a computed map has its own size)")
    partial = bool(match_options.get("partial"))
    source = prepare(source, cache=cache)
    # A part is prepared at its full shape's scale (as the partial matcher would), so that the map's
    # bases are the ones this function reads.
    target = prepare(target, cache=cache, **({"scale": source.scale} if partial else {}))
    values = _as_values(values, source.n_original, labels)
    if result is not None:
        if np.shape(result.p2p_s2t) != (target.n_original,):
            raise ValueError(f"result has a point map of {np.size(result.p2p_s2t)} entries but the target has "
                             f"{target.n_original} vertices (expected a result of match(target, source))")
        p2p_t2s, C_st = np.asarray(result.p2p_s2t), result.fmap_t2s
    elif map_s2t is None:
        lm = match_options.pop("landmarks", None)
        if lm is not None:
            lm = np.asarray(lm)[:, ::-1]  # the match runs target → source
        from .matching import match

        res = match(target, source, model, cache=cache, landmarks=lm, **match_options)
        p2p_t2s, C_st = res.p2p_s2t, res.fmap_t2s
    else:
        p2p = np.asarray(map_s2t, dtype=np.int64)
        if p2p.shape != (source.n_original,):
            raise ValueError(f"point map has {p2p.size} entries but the source has {source.n_original} vertices")
        p2p_t2s = invert_pointmap(p2p, target.original.verts)
        C_st = None
    if via == "pointmap":
        return values[p2p_t2s]
    if C_st is None:
        kk = min(100 if k is None else int(k), source.n_verts - 1, target.n_verts - 1)
        if kk < 1:
            raise ValueError(f"k={k} must be at least 1")
        bs, bt = source.basis(kk, dtype=torch.float64), target.basis(kk, dtype=torch.float64)
        core_p2p = source.to_core[p2p_t2s[target.from_core]]
        C_st = pointmap_to_fmap(torch.as_tensor(core_p2p), bs.evecs, bt.evecs, bt.mass)
    return _through_fmap(values, labels, C_st, source, target)
