"""Exact nearest neighbours, as ZoomOut calls them: ``torchfmap.fmap.knn`` against float64 baselines.

    python benchmarks/knn.py [--data ../shared/data/FAUST_r] [--runs 5]

Queries and references are the rows of two FAUST_r eigenbases (tr_reg_000 and tr_reg_001, the
target's turned by a near-identity orthogonal map, as in a ZoomOut step), or random rows where the
data is absent. Sizes: ZoomOut's sampled iterations (1500 × 1500 in 20, 60 and 100 dimensions) and
its full-resolution extraction (5k × 5k × 100). Columns (median of ``--runs``, one process):

- ``knn``: ``torchfmap.fmap.knn`` (float32 search, float64 re-ranking where a runner-up lies
  within rounding of the best);
- ``float64``: the same blocked search in float64 (``dtype=None``);
- ``cdist``: ``torch.cdist(...).argmin(1)`` in float64 (a baseline written as a user would);
- ``same``: whether ``knn`` picks a nearest row by exact float64 distances in every row.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from _results import FAUST_R, median_time

from torchfmap.fmap.convert import knn


def rows(data: Path, n: int, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(query [n, d], ref [n, d])`` float64."""
    off = data / "off"
    g = torch.Generator().manual_seed(0)
    if (off / "tr_reg_000.off").exists():
        from torchfmap.prepared import PreparedShape

        a, b = (PreparedShape.load(off / f"tr_reg_{i:03d}.off") for i in (0, 1))
        qa, rb = a.basis(d).evecs, b.basis(d).evecs
        turn = torch.linalg.qr(torch.eye(d, dtype=torch.float64) + 0.05 * torch.randn(d, d, generator=g, dtype=torch.float64))[0]
        q, r = qa, rb @ turn.T
        if n < q.shape[0]:
            q, r = q[:: q.shape[0] // n][:n], r[:: r.shape[0] // n][:n]
        return q.contiguous(), r.contiguous()
    return torch.randn(n, d, generator=g, dtype=torch.float64), torch.randn(n, d, generator=g, dtype=torch.float64)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("| queries × refs × dims | knn ms | float64 ms | cdist ms | float64 / knn | cdist / knn | same |")
    print("|---|---|---|---|---|---|---|")
    for n, d in ((1500, 20), (1500, 60), (1500, 100), (5000, 100)):
        q, r = rows(Path(args.data), n, d)
        t_knn = median_time(lambda: knn(q, r), args.runs)
        t_64 = median_time(lambda: knn(q, r, dtype=None), args.runs)
        t_cd = median_time(lambda: torch.cdist(q, r).argmin(1), args.runs)
        idx = knn(q, r)[1]
        exact = torch.cat([((b[:, None, :] - r[None]) ** 2).sum(-1) for b in q.split(256)])  # no cancellation
        same = bool(torch.equal(exact[torch.arange(q.shape[0]), idx], exact.min(1).values))
        print(f"| {q.shape[0]} × {r.shape[0]} × {d} | {1e3 * t_knn:.1f} | {1e3 * t_64:.1f} | {1e3 * t_cd:.1f} | "
              f"{t_64 / t_knn:.2f} | {t_cd / t_knn:.2f} | {'yes' if same else 'NO'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
