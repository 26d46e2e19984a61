"""Partial matching on FAUST_r: a part of one pose matched to another pose of the same person.

    python benchmarks/partial.py [--pairs N] [--data DIR] [--kinds cut,holes] [--model pretrained,pretrained_partial]
                                 [--no-baseline] [--no-reference] [--as-stored] [--verbose]

For ``N`` pairs ``(a, b)`` of 080–099 with ``a // 10 == b // 10`` and ``a ≠ b`` (chosen
deterministically), shape ``a`` is cut (``cut``: a plane removing 25–40 % of its area; ``holes``:
3–6 geodesic discs removing 10–25 %, :mod:`torchfmap.data.partial`), and the part is matched to
the whole of ``b``. FAUST_r scales its meshes one by one (the areas of one person's poses run from
0.40 to 0.69), while a part is matched in its full shape's units, so ``a`` is first scaled to
``b``'s area (``--as-stored``: not, as the figures before 2026-12-22 were measured):

- ``full pipeline``: ``torchfmap.match(part, b)``, the classical full-shape pipeline (baseline);
- ``partial``: ``torchfmap.match(part, b, partial=True)``, as ``torchfmap match PART FULL --partial``
  runs it: :func:`torchfmap.fmap.partial.match_partial` with the upper-energy WKS of
  :func:`~torchfmap.fmap.partial.partial_wks` on ``b``'s grid (the part prepared at ``b``'s scale),
  boundary-weighted descriptor, commutativity and orientation terms, partial ZoomOut 30 → 100 and
  geodesic trilateration; three solves (``k_init``, WKS energy range) and, for a part with holes,
  the part with its holes filled matched as a whole shape, selected by metric distortion +
  orientation;
- with ``--model``: ``partial (<model>)``, ``torchfmap.match(part, b, partial=True, model=...)``:
  the same driven by each network's per-vertex features (the part's WKS input on ``b``'s energy
  grid), against the classical candidates (and the filled part through the network);
- ``whole a (ref.)``: the uncut ``a`` matched to ``b`` by the full pipeline, read on the part's
  vertices: what the pair allows without partiality (a pair the full pipeline gets wrong whole is
  hard for the partial path too).

Error: for part vertex ``i`` (original vertex ``kept[i]`` of ``a``) that appears in ``a``'s
``.vts`` at row ``r``, the exact geodesic distance on ``b`` between its predicted vertex and
``b.vts[r]``, ÷ √area(b), averaged over such vertices, ×100 (by default over 300 of them, evenly
spread: exact geodesics from far-off predictions are slow). Seconds are per pair, excluding the
cut and the evaluation (bases are cached on disk after the first run).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import torchfmap as tfm
from torchfmap.data.datasets import read_vts
from torchfmap.data.partial import part_ground_truth, random_part
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.prepared import PreparedShape
from torchfmap.shape import load_shape

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "FAUST_r"


def choose_pairs(n: int) -> list[tuple[int, int]]:
    """``n`` pairs ``(a, b)`` of 80–99, same person, ``a ≠ b``, spread over the people and poses."""
    out = []
    for j in range(10 * 9):  # person cycles fastest so a short list covers both people
        person = 8 + j % 2
        k = j // 2
        a = 10 * person + k % 10
        b = 10 * person + (k % 10 + 1 + (k // 10) * 3) % 10
        if a != b and (a, b) not in out:
            out.append((a, b))
        if len(out) == n:
            break
    return out


def ground_truth(kept: np.ndarray, vts_a: np.ndarray, vts_b: np.ndarray, n_a: int) -> tuple[np.ndarray, np.ndarray]:
    """``(part vertices, b vertices)``: the rows of the .vts files whose a-vertex the part kept."""
    part = part_ground_truth(vts_a, kept, n_a)
    rows = part >= 0
    return part[rows], vts_b[rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=6, help="number of (a, b) pairs (default 6)")
    ap.add_argument("--data", default=str(DATA), help="the FAUST_r folder")
    ap.add_argument("--kinds", default="cut,holes", help="comma-separated: cut, holes")
    ap.add_argument("--model", default=None,
                    help="also run the partial path on models' features (comma-separated, e.g. "
                         "pretrained,pretrained_partial)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the full-shape pipeline")
    ap.add_argument("--no-reference", action="store_true",
                    help="skip the reference row: the uncut shape a matched to b by the full pipeline")
    ap.add_argument("--k-init", type=int, default=30)
    ap.add_argument("--k-final", type=int, default=100)
    ap.add_argument("--eval-points", type=int, default=300,
                    help="ground-truth rows evaluated per pair, evenly spread (0: all; exact geodesics of a bad "
                         "map cost ~70 ms a row on 5k vertices)")
    ap.add_argument("--verbose", action="store_true", help="print every pair")
    ap.add_argument("--as-stored", action="store_true",
                    help="cut shape a at its stored scale, not at b's area (the figures before 2026-12-22)")
    args = ap.parse_args()
    root = Path(args.data)
    if not (root / "off").is_dir():
        raise SystemExit(f"no FAUST_r data at {root}")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    nets = {f"partial ({m})": tfm.load_model(m) for m in (args.model.split(",") if args.model else [])}
    pairs = choose_pairs(args.pairs)
    methods = ([] if args.no_baseline else ["full pipeline"]) + ["partial"] + list(nets)
    methods += [] if args.no_reference else ["whole a (ref.)"]
    whole_maps: dict[tuple[int, int], np.ndarray] = {}
    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    shapes, geos = {}, {}

    def get(i):
        if i not in shapes:
            name = f"tr_reg_{i:03d}"
            shapes[i] = (load_shape(root / "off" / f"{name}.off"), read_vts(root / "corres" / f"{name}.vts"))
        return shapes[i]

    for kind in args.kinds.split(","):
        for p, (a, b) in enumerate(pairs):
            (sa, vts_a), (sb, vts_b) = get(a), get(b)
            if not args.as_stored:
                # FAUST_r's meshes are scaled one by one (one person's poses: areas 0.40 to 0.69),
                # and a part is matched in its full shape's units (its area fraction is read):
                # shape a is brought to b's area first, as a scan of the same person would come.
                sa = sa.scaled_to_area(sb.area())
            part = random_part(sa, kind, seed=1000 * p + a * 10 + b % 10)
            src, tgt = ground_truth(part.kept, vts_a, vts_b, sa.n_verts)
            if args.eval_points and src.size > args.eval_points:
                sel = np.linspace(0, src.size - 1, args.eval_points).round().astype(np.int64)
                src, tgt = src[sel], tgt[sel]
            if b not in geos:
                geos[b] = GeodesicDistances(sb)
            X = PreparedShape(sb)
            for m in methods:
                t = time.perf_counter()
                if m == "full pipeline":
                    p2p = tfm.match(part.shape, X).p2p_s2t
                elif m == "whole a (ref.)":
                    # The uncut shape a matched by the full pipeline, read on the part's vertices:
                    # what the pair allows without partiality.
                    if (a, b) not in whole_maps:
                        whole_maps[(a, b)] = tfm.match(sa, X).p2p_s2t
                    p2p = whole_maps[(a, b)][part.kept]
                else:  # the matcher as `torchfmap match PART FULL --partial [--model NAME]` runs it
                    res = tfm.match(part.shape, X, partial=True, model=nets.get(m), k_init=args.k_init,
                                    k_final=args.k_final)
                    p2p = res.p2p_s2t
                    kept = min(res.scores, key=res.scores.get) if res.scores else "-"
                sec = time.perf_counter() - t
                err = 100 * float(np.mean(geodesic_error(sb, p2p, src, tgt, geo=geos[b])))
                results.setdefault((kind, m), []).append((err, sec))
                if args.verbose:
                    print(f"  {kind:5s} {a:03d}->{b:03d} removed {100 * part.removed_fraction:4.1f}%  {m:30s} "
                          f"err {err:6.2f}  {sec:5.1f} s" + (f"  kept {kept}" if m.startswith("partial") else ""),
                          flush=True)
    print(f"\nFAUST_r partial benchmark: {len(pairs)} pairs, mean geodesic error x100 on the target (exact, "
          f"{args.eval_points or 'all'} ground-truth points a pair)")
    print(f"| {'parts':5s} | {'method':30s} | {'mean':>6s} | {'median':>6s} | {'max':>6s} | {'s/pair':>6s} |")
    print(f"|{'-' * 7}|{'-' * 32}|{'-' * 8}|{'-' * 8}|{'-' * 8}|{'-' * 8}|")
    for (kind, m), vals in results.items():
        e = np.array([v[0] for v in vals])
        s = np.array([v[1] for v in vals])
        print(f"| {kind:5s} | {m:30s} | {e.mean():6.2f} | {np.median(e):6.2f} | {e.max():6.2f} | {s.mean():6.1f} |")


if __name__ == "__main__":
    main()
