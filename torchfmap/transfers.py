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
pushed forward (:func:`push_forward`): each target vertex takes the area-weighted vote (labels) or
mean (values) of the source vertices sent to it. On FAUST_r the point map is as accurate as the
functional map for labels, or slightly more (``benchmarks/transfer.py``), and keeps values exact:
it is the default.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

__all__ = ["DEFAULT_VIA", "TRANSFER_VIA", "push_forward", "transfer"]

TRANSFER_VIA = ("pointmap", "fmap")
#: The default way, from ``benchmarks/transfer.py`` (see ``benchmarks/RESULTS.md``).
DEFAULT_VIA = "pointmap"


def push_forward(values: Any, p2p_s2t: Any, target_verts: np.ndarray, *, weights: Any = None,
                 labels: bool = False) -> np.ndarray:
    """Values of a source carried forward to a target through a source → target point map.

    A target vertex reached by the map takes the weighted mean of the values of the source vertices
    sent to it (with ``labels``, the label of largest total weight: the push-forward of the
    indicator functions); a vertex nothing reaches takes the value of its nearest reached vertex
    (Euclidean, on the target).

    Args:
        values: ``[n_s]`` or ``[n_s, d]`` (integer labels with ``labels=True``).
        p2p_s2t: ``[n_s]`` int, the target vertex of each source vertex.
        target_verts: ``[n_t, 3]`` the target's vertex positions (any units).
        weights: ``[n_s]`` non-negative weights of the source vertices (their areas; default ones).

    Returns:
        ``[n_t]`` or ``[n_t, d]``: labels (same ids and dtype) or float64 values.
    """
    from scipy.spatial import cKDTree

    vals = np.asarray(values)
    p2p = np.asarray(p2p_s2t, dtype=np.int64).reshape(-1)
    target_verts = np.asarray(target_verts, dtype=np.float64)
    n_t = target_verts.shape[0]
    if p2p.size == 0 or p2p.shape[0] != vals.shape[0]:
        raise ValueError(f"point map has {p2p.size} entries but there are {vals.shape[0]} source values")
    if p2p.min() < 0 or p2p.max() >= n_t:
        raise ValueError(f"point map indices must lie in [0, {n_t}) (the target's vertices), "
                         f"got {int(p2p.min())}..{int(p2p.max())}")
    w = np.ones(p2p.size) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if labels:
        ids, inverse = np.unique(vals, return_inverse=True)
        votes = sp.coo_matrix((w, (p2p, inverse.reshape(-1))), shape=(n_t, len(ids))).toarray()
        mass = votes.sum(1)
        out = ids[votes.argmax(1)]
    else:
        flat = vals.reshape(vals.shape[0], -1).astype(np.float64)
        mass = np.bincount(p2p, weights=w, minlength=n_t)
        sums = np.stack([np.bincount(p2p, weights=w * col, minlength=n_t) for col in flat.T], 1)
        out = (sums / np.where(mass > 0, mass, 1.0)[:, None]).reshape((n_t,) + vals.shape[1:])
    hit = mass > 0
    if not hit.all():
        hit_ids = np.flatnonzero(hit)
        out[~hit] = out[hit_ids[cKDTree(target_verts[hit_ids]).query(target_verts[~hit])[1]]]
    return out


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

    from .fmap.algebra import transfer_function, transfer_labels

    ky, kx = C_st.shape
    bs, bt = source.basis(kx, dtype=torch.float64), target.basis(ky, dtype=torch.float64)
    core = values[source.from_core]
    C_st = C_st.to(torch.float64)
    if labels:  # any integer ids: carried as 0 .. n_ids - 1, then named back
        ids, inverse = np.unique(core, return_inverse=True)
        out = ids[transfer_labels(torch.as_tensor(inverse.reshape(-1)), C_st, bs, bt, n_labels=len(ids)).numpy()]
    else:
        out = transfer_function(torch.as_tensor(core, dtype=torch.float64), C_st, bs, bt).numpy()
        out = out.astype(np.result_type(values.dtype, np.float32))
    return out[target.to_core]


def _source_weights(source) -> np.ndarray:
    """``[n_original]`` vertex areas of the source for the push-forward vote: the lumped mass on its
    core, a negligible weight for vertices off the core (they count only where nothing else lands)."""
    w = np.full(source.n_original, 1e-12)
    w[source.from_core] = source.operators()[1]
    return w


def transfer(values: Any, source: Any, target: Any, *, labels: bool = False, map_s2t: Any = None,
             map_t2s: Any = None, fmap_s2t: Any = None, result: Any = None, via: str = DEFAULT_VIA,
             k: int | None = None, model: Any = None, cache: bool = True, **match_options: Any) -> np.ndarray:
    """Carry per-vertex ``values`` of ``source`` to ``target``.

    Args:
        values: ``[n_s]`` or ``[n_s, d]`` per source vertex (vertices as in the file): integer
            labels with ``labels=True``, else real values (functions, RGB(A) colours, UVs).
        source, target: shapes (path, :class:`~torchfmap.Shape` or
            :class:`~torchfmap.PreparedShape`; prepare them yourself to share bases between calls).
        labels: treat ``values`` as segment labels (any integer ids, kept).
        via: ``"pointmap"`` or ``"fmap"`` (see the module docstring).

    The map, at most one of (none: computed, ``match(target, source, model, **match_options)``):
        map_s2t: ``[n_s]`` a source → target point map (one target vertex per source vertex, as
            ``torchfmap match`` writes it): pushed forward (:func:`push_forward`, area-weighted), or
            with ``via="fmap"`` turned into ``C_t→s`` whose transpose carries the values.
        map_t2s: ``[n_t]`` a target → source point map: pulled back, ``values[map_t2s]``, or with
            ``via="fmap"`` turned into ``C_s→t = Φ_t⁺ Π Φ_s``.
        fmap_s2t: ``[k_t, k_s]`` a functional map of source coefficients to target coefficients in
            the prepared (unit-area) bases, as ``match(target, source).fmap_t2s`` (``via="fmap"`` only).
        result: a :class:`~torchfmap.MatchResult` of ``match(target, source)``: its point map
            (``map_t2s``) and its functional map (``fmap_s2t``).

    Other args:
        k: use the leading ``k × k`` block of the functional map (default: all of it, and 100 for
            one made from a point map).
        model, cache, match_options: passed to :func:`torchfmap.match` when the map is computed
            (``landmarks`` as ``(source vertex, target vertex)`` pairs; ``partial=True`` when the
            TARGET is a part of the source). Refused with a given map.

    Returns:
        ``[n_t]`` or ``[n_t, d]``: labels (same dtype and ids), or float values.
    """
    import torch

    from .fmap.convert import pointmap_to_fmap
    from .prepared import prepare

    if via not in TRANSFER_VIA:
        raise ValueError(f"unknown via {via!r} (expected one of {', '.join(TRANSFER_VIA)})")
    given = [name for name, m in (("map_s2t", map_s2t), ("map_t2s", map_t2s), ("fmap_s2t", fmap_s2t),
                                  ("result", result)) if m is not None]
    if len(given) > 1:
        raise ValueError(f"give one map, not {' and '.join(given)}")
    if given and (model is not None or match_options):
        opts = sorted(match_options) + (["model"] if model is not None else [])
        raise ValueError(f"option {opts[0]} applies to a computed map, not to a given one ({given[0]})")
    if fmap_s2t is not None and via != "fmap":
        raise ValueError("a functional map (fmap_s2t) carries values with via='fmap' only")
    partial = bool(match_options.get("partial"))
    source = prepare(source, cache=cache)
    # A part is prepared at its full shape's scale (as the partial matcher would), so that the map's
    # bases are the ones this function reads.
    target = prepare(target, cache=cache, **({"scale": source.scale} if partial else {}))
    values = _as_values(values, source.n_original, labels)
    if not given:
        lm = match_options.pop("landmarks", None)
        from .matching import match

        result = match(target, source, model, cache=cache, landmarks=None if lm is None else np.asarray(lm)[:, ::-1],
                       **match_options)
    if result is not None:
        if np.shape(result.p2p_s2t) != (target.n_original,):
            raise ValueError(f"result has a point map of {np.size(result.p2p_s2t)} entries but the target has "
                             f"{target.n_original} vertices (expected a result of match(target, source))")
        map_t2s, fmap_s2t = result.p2p_s2t, result.fmap_t2s
    for name, m, n, other in (("map_s2t", map_s2t, source.n_original, target.n_original),
                              ("map_t2s", map_t2s, target.n_original, source.n_original)):
        if m is not None:
            m = np.asarray(m)
            if m.shape != (n,) or not np.issubdtype(m.dtype, np.integer):
                raise ValueError(f"{name} must hold {n} integer vertex indices, got shape {list(m.shape)}")
            if m.min() < 0 or m.max() >= other:
                raise ValueError(f"{name} indices must lie in [0, {other}), got {int(m.min())}..{int(m.max())}")
    if via == "pointmap":
        if map_t2s is not None:
            return values[np.asarray(map_t2s)]
        return push_forward(values, map_s2t, target.original.verts, weights=_source_weights(source), labels=labels)
    if fmap_s2t is not None:
        C_st = torch.as_tensor(fmap_s2t).detach().cpu().to(torch.float64)
    else:
        kk = min(100 if k is None else int(k), source.n_verts - 1, target.n_verts - 1)
        bs, bt = source.basis(kk, dtype=torch.float64), target.basis(kk, dtype=torch.float64)
        if map_t2s is not None:
            core = source.to_core[np.asarray(map_t2s)[target.from_core]]
            C_st = pointmap_to_fmap(torch.as_tensor(core), bs.evecs, bt.evecs, bt.mass)
        else:  # the transpose of the pull-back's map: the push-forward of functions for a near-isometry
            core = target.to_core[np.asarray(map_s2t)[source.from_core]]
            C_st = pointmap_to_fmap(torch.as_tensor(core), bt.evecs, bs.evecs, bs.mass).T
    if k is not None:
        if not 1 <= k <= min(C_st.shape):
            raise ValueError(f"k must lie in [1, {min(C_st.shape)}] for a functional map of size "
                             f"{list(C_st.shape)}, got {k}")
        C_st = C_st[:k, :k]
    return _through_fmap(values, labels, C_st, source, target)
