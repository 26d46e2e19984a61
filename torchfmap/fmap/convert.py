"""Conversions between functional maps and point maps, and exact nearest neighbours.

``p2p_yx`` ``[n_y]`` sends each vertex of Y to a vertex of X; ``C_xy = Φ_y⁺ Π_yx Φ_x`` ``[k_y, k_x]``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["knn", "fmap_to_pointmap", "adjoint_fmap_to_pointmap", "adjoint_blocks_to_pointmap", "pointmap_to_fmap"]


def knn(
    query: torch.Tensor, ref: torch.Tensor, k: int = 1, chunk: int = 1024, dtype: torch.dtype | None = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact Euclidean nearest neighbours by blocked matrix products (fast in 20–200 dimensions).

    Args:
        query: ``[q, d]``; ref: ``[r, d]``; k: neighbours per query; chunk: queries per block
            (memory ``chunk × r``).
        dtype: precision of the candidate search (default float32, twice as fast as float64);
            the best ``k + 4`` candidates are then re-ranked in the inputs' precision (with
            ``k = 1``, only in the rows where a runner-up lies within the search's rounding bound
            of the best), so results are exact up to ties of more than five. ``None`` searches in
            the inputs' precision directly.

    Returns:
        ``dist`` ``[q, k]`` (Euclidean) and ``idx`` ``[q, k]`` (int64 rows of ``ref``). With ``k=1``
        the last dimension is dropped.
    """
    if query.shape[-1] != ref.shape[-1]:
        raise ValueError(f"query has dimension {query.shape[-1]} but reference has {ref.shape[-1]}")
    search_q, search_r = (query, ref) if dtype is None else (query.to(dtype), ref.to(dtype))
    rerank = dtype is not None and dtype != query.dtype
    n_cand = min(k + 4, ref.shape[0]) if rerank else k
    ref_sq = (search_r * search_r).sum(-1)
    if rerank and k == 1:
        # Bound on the search precision's rounding of |r|² − 2 q·r, a sum of d + 1 products, for
        # any r within reach of the best: |r| ≤ |q| + |q − r_best| (Higham's γ_n).
        gamma = (query.shape[-1] + 2) * torch.finfo(dtype).eps / 2
        q_norm = query.norm(dim=-1)
    dists, idxs = [], []
    for s in range(0, query.shape[0], chunk):
        q, exact_q = search_q[s : s + chunk], query[s : s + chunk]
        # |q|² is constant per row, not needed to rank. One fused addmm and min() (faster than
        # argmin here) make this 2.5× faster than the unfused version at 5k × 5k × 100; blocks of
        # 1024 rows keep the block in cache better than 2048.
        d2 = torch.addmm(ref_sq[None, :], q, search_r.T, beta=1.0, alpha=-2.0)
        if rerank and k == 1:
            # The runner-up by amin() once the best is masked (values only: 6× cheaper than min()
            # with indices on a 1024 × 1500 block, and together half the cost of topk(5) at
            # 5k × 5k × 100); only rows where it may lie within rounding of the best are re-ranked.
            best, idx = d2.min(-1, keepdim=True)
            val = ((exact_q - ref[idx[:, 0]]) ** 2).sum(-1, keepdim=True)
            reach = q_norm[s : s + chunk, None] + val.sqrt()
            margin = 2 * gamma * (reach * reach + 2 * q_norm[s : s + chunk, None] * reach)
            second = d2.scatter_(1, idx, float("inf")).amin(-1, keepdim=True)
            unsure = ((second - best).double() <= margin).nonzero()[:, 0]
            if unsure.numel() and n_cand > 1:
                cand = torch.cat([idx[unsure], torch.topk(d2[unsure], n_cand - 1, dim=-1, largest=False).indices], 1)
                exact = ((exact_q[unsure, None, :] - ref[cand]) ** 2).sum(-1)
                closest, order = exact.min(-1, keepdim=True)
                val[unsure], idx[unsure] = closest, torch.gather(cand, 1, order)
        else:
            if n_cand == 1:
                idx = d2.min(-1, keepdim=True).indices
            else:
                idx = torch.topk(d2, n_cand, dim=-1, largest=False).indices
            if rerank:
                exact = ((exact_q[:, None, :] - ref[idx]) ** 2).sum(-1)
                val, order = torch.topk(exact, k, dim=-1, largest=False)
                idx = torch.gather(idx, 1, order)
            else:
                val = torch.gather(d2, 1, idx) + (q * q).sum(-1, keepdim=True)
        dists.append(val.clamp_min(0).sqrt())
        idxs.append(idx)
    dist, idx = torch.cat(dists), torch.cat(idxs)
    return (dist[:, 0], idx[:, 0]) if k == 1 else (dist, idx)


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


def adjoint_blocks_to_pointmap(blocks: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """``p2p_yx`` ``[n_y]`` from a map given in several bases at once (a hybrid basis, Bastian et
    al. 2024): rows of ``[Φ_y¹ | Φ_y² | …]`` matched to rows of ``[Φ_x¹ C¹ᵀ | Φ_x² C²ᵀ | …]``, the
    adjoint conversion of :func:`adjoint_fmap_to_pointmap` on the concatenated embeddings.

    Args:
        blocks: ``(C_xy [k_y, k_x], evecs_x [n_x, ≥k_x], evecs_y [n_y, ≥k_y])`` per basis, each
            M-orthonormal so that the blocks weigh alike.
    """
    if not blocks:
        raise ValueError("adjoint_blocks_to_pointmap needs at least one (C, evecs_x, evecs_y) block")
    for C, ex, ey in blocks:
        _check(C, ex, ey)
    qy = torch.cat([ey[:, :C.shape[0]] for C, _, ey in blocks], 1)
    qx = torch.cat([ex[:, :C.shape[1]] @ C.T for C, ex, _ in blocks], 1)
    return knn(qy, qx)[1]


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
