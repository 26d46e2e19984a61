"""Conversions between functional maps and point maps, and exact nearest neighbours.

``p2p_yx`` ``[n_y]`` sends each vertex of Y to a vertex of X; ``C_xy = Φ_y⁺ Π_yx Φ_x`` ``[k_y, k_x]``.
"""
from __future__ import annotations

import torch

__all__ = ["knn", "fmap_to_pointmap", "adjoint_fmap_to_pointmap", "pointmap_to_fmap", "soft_pointmap"]


def knn(
    query: torch.Tensor, ref: torch.Tensor, k: int = 1, chunk: int = 1024, dtype: torch.dtype | None = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact Euclidean nearest neighbours by blocked matrix products (fast in 20–200 dimensions).

    Args:
        query: ``[q, d]``; ref: ``[r, d]``; k: neighbours per query; chunk: queries per block
            (memory ``chunk × r``).
        dtype: precision of the candidate search (default float32, about twice as fast as
            float64). For ``k = 1`` each minimum is certified against a bound on the rounding, and
            near ties are re-ranked exactly; for ``k > 1`` the best ``k + 4`` candidates are
            re-ranked in the inputs' precision. Either way the results are exact up to ties.
            ``None`` searches in the inputs' precision directly.

    Returns:
        ``dist`` ``[q, k]`` (Euclidean) and ``idx`` ``[q, k]`` (int64 rows of ``ref``). With ``k=1``
        the last dimension is dropped.
    """
    if query.shape[-1] != ref.shape[-1]:
        raise ValueError(f"query has dimension {query.shape[-1]} but reference has {ref.shape[-1]}")
    search_q, search_r = (query, ref) if dtype is None else (query.to(dtype), ref.to(dtype))
    rerank = dtype is not None and dtype != query.dtype
    if rerank and k == 1:
        return _nearest_certified(query, ref, search_q, search_r, chunk)
    n_cand = min(k + 4, ref.shape[0]) if rerank else k
    ref_sq = (search_r * search_r).sum(-1)
    dists, idxs = [], []
    for s in range(0, query.shape[0], chunk):
        q = search_q[s : s + chunk]
        # |q|² is constant per row, not needed to rank. One fused addmm and min() (faster than
        # argmin here) make this 2.5× faster than the unfused version at 5k × 5k × 100; blocks of
        # 1024 rows keep the block in cache better than 2048.
        d2 = torch.addmm(ref_sq[None, :], q, search_r.T, beta=1.0, alpha=-2.0)
        if n_cand == 1:
            idx = d2.min(-1, keepdim=True).indices
        else:
            idx = torch.topk(d2, n_cand, dim=-1, largest=False).indices
        if rerank:
            exact = ((query[s : s + chunk, None, :] - ref[idx]) ** 2).sum(-1)
            val, order = torch.topk(exact, k, dim=-1, largest=False)
            idx = torch.gather(idx, 1, order)
        else:
            val = torch.gather(d2, 1, idx) + (q * q).sum(-1, keepdim=True)
        dists.append(val.clamp_min(0).sqrt())
        idxs.append(idx)
    dist, idx = torch.cat(dists), torch.cat(idxs)
    return (dist[:, 0], idx[:, 0]) if k == 1 else (dist, idx)


def _nearest_certified(
    query: torch.Tensor, ref: torch.Tensor, search_q: torch.Tensor, search_r: torch.Tensor, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The exact nearest neighbour from a low-precision search, without a top-k.

    Each low-precision squared distance ``|r|² − 2 q·r`` is within ``E`` of the exact one, with
    ``E`` a bound on the rounding of the inputs and of the ``d``-term dot product (``(d + 4) u``
    relative, ``u`` the unit roundoff, doubled for safety). So only references whose computed value
    is within ``2E`` of a row's minimum can be nearer than the minimum's reference. Rows where
    that is the minimum alone (the runner-up is farther) are certified; the rare others (near ties)
    are searched again in the inputs' precision. Two ``min`` passes cost less than ranking
    ``k + 4`` candidates with ``topk``.
    """
    u = torch.finfo(search_q.dtype).eps
    d = query.shape[-1]
    r_norm = search_r.norm(dim=-1)
    ref_sq = r_norm * r_norm
    r_max = r_norm.max()
    slack = 4.0 * (d + 4) * u * (search_q.norm(dim=-1) + r_max) * r_max * 2.0  # 2E per row
    dists, idxs = [], []
    for s in range(0, query.shape[0], chunk):
        q = search_q[s : s + chunk]
        d2 = torch.addmm(ref_sq[None, :], q, search_r.T, beta=1.0, alpha=-2.0)
        low, idx = d2.min(-1, keepdim=True)
        d2.scatter_(1, idx, float("inf"))  # the runner-up: a second min() is cheaper than a top-2
        second = d2.min(-1).values
        idx = idx[:, 0]
        bound = low[:, 0] + slack[s : s + chunk]
        ties = torch.nonzero(second <= bound).squeeze(1)
        if len(ties):
            idx[ties] = _rerank(query[s + ties], ref, d2[ties], idx[ties], bound[ties])
        val = ((query[s : s + chunk] - ref[idx]) ** 2).sum(-1)
        dists.append(val.clamp_min(0).sqrt())
        idxs.append(idx)
    return torch.cat(dists), torch.cat(idxs)


def _rerank(query: torch.Tensor, ref: torch.Tensor, d2: torch.Tensor, best: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """Exact nearest neighbours ``[t]`` of the near-tie rows ``query`` ``[t, d]``, from their
    low-precision values ``d2`` ``[t, r]`` (minimum ``best`` already masked out) and the bound
    below which a reference may be the nearest. Distances are taken as differences, which do not
    cancel the way ``|r|² − 2 q·r`` does."""
    n_c = min(8, d2.shape[1])
    vals, cand = torch.topk(d2, n_c, dim=-1, largest=False)
    cand = torch.cat([best[:, None], cand], 1)
    out = cand[torch.arange(len(cand)), ((query[:, None, :] - ref[cand]) ** 2).sum(-1).argmin(-1)]
    for row in torch.nonzero(vals[:, -1] <= bound).squeeze(1).tolist():  # more twins than candidates
        out[row] = ((query[row] - ref) ** 2).sum(-1).argmin()
    return out


def _check(C: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor) -> None:
    if C.shape[-1] > evecs_x.shape[-1] or C.shape[-2] > evecs_y.shape[-1]:
        raise ValueError(
            f"functional map of size {list(C.shape[-2:])} (k_y, k_x) needs at least {C.shape[-1]} basis functions on X "
            f"and {C.shape[-2]} on Y; got {evecs_x.shape[-1]} and {evecs_y.shape[-1]}"
        )


def fmap_to_pointmap(C_xy: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor) -> torch.Tensor:
    """``p2p_yx`` ``[n_y]``: each row of ``Φ_y C_xy`` matched to its nearest row of ``Φ_x``.

    Args:
        C_xy: ``[k_y, k_x]``; evecs_x: ``[n_x, ≥k_x]``; evecs_y: ``[n_y, ≥k_y]``.
    """
    _check(C_xy, evecs_x, evecs_y)
    ky, kx = C_xy.shape
    return knn(evecs_y[:, :ky] @ C_xy, evecs_x[:, :kx])[1]


def adjoint_fmap_to_pointmap(C_xy: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor) -> torch.Tensor:
    """``p2p_yx`` ``[n_y]`` by the adjoint: rows of ``Φ_y`` matched to rows of ``Φ_x C_xyᵀ``.

    Exact for orthogonal ``C`` like :func:`fmap_to_pointmap`, but better behaved for non-orthogonal
    maps because it compares delta functions pushed forward rather than pulled back (Ezuz & Ben-Chen 2017).
    """
    _check(C_xy, evecs_x, evecs_y)
    ky, kx = C_xy.shape
    return knn(evecs_y[:, :ky], evecs_x[:, :kx] @ C_xy.T)[1]


def pointmap_to_fmap(p2p_yx: torch.Tensor, evecs_x: torch.Tensor, evecs_y: torch.Tensor, mass_y: torch.Tensor | None = None) -> torch.Tensor:
    """``C_xy = Φ_y⁺ Π_yx Φ_x`` ``[k_y, k_x]`` with the mass-weighted pseudo-inverse ``Φ_y⁺ = Φ_yᵀ M_y``.

    Args:
        p2p_yx: ``[n_y]`` int64; evecs_x: ``[n_x, k_x]``; evecs_y: ``[n_y, k_y]``; mass_y: ``[n_y]``
            (if ``None``, the least-squares pseudo-inverse of ``Φ_y``).
    """
    if p2p_yx.shape[0] != evecs_y.shape[0]:
        raise ValueError(f"point map has {p2p_yx.shape[0]} entries but Y has {evecs_y.shape[0]} vertices")
    pulled = evecs_x[p2p_yx]
    if mass_y is None:
        # Normal equations: Φᵀ Φ is small (k × k) and well conditioned on a sample of a basis.
        return torch.linalg.solve(evecs_y.T @ evecs_y, evecs_y.T @ pulled)
    return evecs_y.T @ (mass_y[:, None] * pulled)


def soft_pointmap(
    emb_y: torch.Tensor, emb_x: torch.Tensor, tau: float = 0.07, normalize: bool = False
) -> torch.Tensor:
    """Dense soft map ``Π_yx`` ``[n_y, n_x]``: row-softmax of ``−‖e_y − e_x‖² / τ`` (or cosine / τ).

    Args:
        emb_y: ``[n_y, d]``, emb_x: ``[n_x, d]`` embeddings (spectral ``Φ C`` rows or features).
        tau: temperature (units of squared embedding distance).
        normalize: use cosine similarity of L2-normalised embeddings instead of distances.
    """
    if normalize:
        logits = torch.nn.functional.normalize(emb_y, dim=-1) @ torch.nn.functional.normalize(emb_x, dim=-1).T / tau
    else:
        logits = -torch.cdist(emb_y, emb_x).pow(2) / tau
    return torch.softmax(logits, dim=-1)
