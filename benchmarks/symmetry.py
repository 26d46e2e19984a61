"""Intrinsic symmetry and flip detection on FAUST_r, with exact geodesics.

    python benchmarks/symmetry.py [--data ../shared/data/FAUST_r] [--shapes 10] [--samples 30]
                                  [--points 100] [--flip-pairs 10]

Table 1, per shape (``--shapes`` spread over tr_reg_000..099): with ``s`` = :func:`symmetry_map`
and exact geodesics on the unit-area shape (×100, i.e. ÷ √area ×100), over ``--samples``
farthest-point samples ``a``:

- ``invol``: mean d(a, s(s(a))) (target ≤ 3);
- ``d(x,sx)``: mean d(a, s(a)), i.e. not the identity (target ≥ 10);
- ``isom``: mean |d(a, b) − d(s(a), s(b))| over all sample pairs (target ≤ 3);
- ``gt``: error of the predicted mirror against the ground-truth symmetry ``.sym.vts`` (every
  ``len(vts) / --points``-th reference point);
- seconds for :func:`symmetry_map` (basis from the cache if there, asymmetry included).

Table 2, flips: the classical :func:`torchfmap.match` on the pairs known to flip (081→093,
088→095, 089→090) and ``--flip-pairs`` more from ``test_pairs.txt``; for each the error
against ``.vts`` and against the symmetric ground truth (a map is *truly flipped* when the
latter is lower), whether :func:`flip_check` flags it, the orientation scores of T and S∘T, and
the error of the map :func:`flip_check` returns; then precision and recall of the detection.
Unless ``--no-flipped``, each pair adds a second row: the classical map composed with the
target's TRUE symmetry (from ``.sym.vts``), a known flip, so the detector is tested on flipped
maps even when the classical maps are not flipped.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import datetime
import time
import warnings
from pathlib import Path

import numpy as np

from torchfmap.data.datasets import read_pairs_file, read_vts
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.matching import match
from torchfmap.prepared import PreparedShape
from torchfmap.symmetry import flip_check, symmetry_map

ROOT = Path(__file__).resolve().parents[1]
KNOWN_FLIPS = [("tr_reg_081", "tr_reg_093"), ("tr_reg_088", "tr_reg_095"), ("tr_reg_089", "tr_reg_090")]


def load(data: Path, name: str, cache: dict) -> PreparedShape:
    if name not in cache:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # duplicate-vertex repairs of some FAUST_r meshes
            cache[name] = PreparedShape.load(data / "off" / f"{name}.off")
    return cache[name]


def corr(data: Path, name: str, sym: bool = False) -> np.ndarray:
    return read_vts(data / "corres" / f"{name}{'.sym' if sym else ''}.vts")


def symmetry_table(data: Path, names: list[str], n_samples: int, points: int, shapes: dict, syms: dict) -> None:
    print(f"\n{'shape':<12s} {'invol':>6s} {'d(x,sx)':>8s} {'isom':>6s} {'gt':>6s} {'k':>3s} {'sec':>6s}")
    rows = []
    for name in names:
        X = load(data, name, shapes)
        t0 = time.perf_counter()
        r = symmetry_map(X)
        sec = time.perf_counter() - t0
        syms[name] = r.p2p
        # Distances on the prepared (unit-area, cleaned) mesh: the map in its indices.
        s = X.to_core[r.p2p[X.from_core]] if hasattr(X, "to_core") else r.p2p
        geo = GeodesicDistances(X.shape, "exact", memo=True)
        a = X.samples(n_samples)
        da = np.stack([geo.from_source(int(i)) for i in a])
        dsa = np.stack([geo.from_source(int(i)) for i in s[a]])
        invol = 100 * da[np.arange(len(a)), s[s[a]]].mean()
        notid = 100 * da[np.arange(len(a)), s[a]].mean()
        isom = 100 * np.abs(da[:, a] - dsa[:, s[a]]).mean()
        vts, svts = corr(data, name), corr(data, name, sym=True)
        every = max(1, len(vts) // points)
        gt = 100 * evaluate_pairs({0: (X.original, None)}, [(0, r.p2p, vts[::every], svts[::every])], "exact")[0].mean()
        rows.append((invol, notid, isom, gt, sec))
        print(f"{name:<12s} {invol:6.2f} {notid:8.2f} {isom:6.2f} {gt:6.2f} {r.k_init:3d} {sec:6.1f}", flush=True)
    m = np.mean(rows, 0)
    print(f"{'mean':<12s} {m[0]:6.2f} {m[1]:8.2f} {m[2]:6.2f} {m[3]:6.2f} {'':3s} {m[4]:6.1f}")
    print("targets: invol <= 3, d(x,sx) >= 10, isom <= 3")


def _gt_symmetry(data: Path, B: PreparedShape, name: str) -> np.ndarray:
    """``[n]`` the ground-truth mirror of every vertex of ``B`` as given: through its nearest reference point."""
    from scipy.spatial import cKDTree

    vb, sb = corr(data, name), corr(data, name, sym=True)
    _, nn = cKDTree(B.original.verts[vb]).query(B.original.verts)
    return sb[nn]


def flip_table(data: Path, pairs: list[tuple[str, str]], points: int, shapes: dict, syms: dict,
               with_flipped: bool) -> None:
    print(f"\n{'map':<28s} {'err':>6s} {'err_sym':>7s} {'truly':>5s} {'flag':>5s} {'score':>6s} {'S∘T':>6s} {'after':>6s} {'sec':>5s}")
    tp = fp = fn = tn = 0
    for a, b in pairs:
        A, B = load(data, a, shapes), load(data, b, shapes)
        t0 = time.perf_counter()
        res = match(A, B)
        if b not in syms:
            syms[b] = symmetry_map(B, compute_asymmetry=False).p2p
        sec = time.perf_counter() - t0
        va, vb, sb = corr(data, a), corr(data, b), corr(data, b, sym=True)
        every = max(1, len(va) // points)
        cs, ct, cst = va[::every], vb[::every], sb[::every]
        geo = GeodesicDistances(B.original, "exact", memo=True)  # whole rows, shared by every error on B
        maps = [(f"{a[-3:]}->{b[-3:]} classical", res.p2p_s2t)]
        if with_flipped:  # the classical map deliberately flipped with the TRUE symmetry of B
            maps.append((f"{a[-3:]}->{b[-3:]} S_gt∘classical", _gt_symmetry(data, B, b)[res.p2p_s2t]))
        for label, p2p in maps:
            t1 = time.perf_counter()
            rep = flip_check(p2p, A, B, target_symmetry=syms[b])
            check_sec = time.perf_counter() - t1
            e, e_sym, e_after = (100 * x.mean() for x in evaluate_pairs(
                {0: (B.original, geo)}, [(0, p2p, cs, ct), (0, p2p, cs, cst), (0, rep.corrected, cs, ct)]))
            truly = e_sym < e
            tp += truly and rep.flipped
            fp += (not truly) and rep.flipped
            fn += truly and not rep.flipped
            tn += (not truly) and not rep.flipped
            print(f"{label:<28s} {e:6.2f} {e_sym:7.2f} {'yes' if truly else 'no':>5s} {'yes' if rep.flipped else 'no':>5s} "
                  f"{rep.score:6.3f} {rep.flipped_score:6.3f} {e_after:6.2f} {sec + check_sec:5.1f}", flush=True)
            sec = 0.0
    prec = tp / (tp + fp) if tp + fp else float("nan")
    rec = tp / (tp + fn) if tp + fn else float("nan")
    print(f"detection: {tp} true positives, {fp} false positives, {fn} missed, {tn} true negatives; "
          f"precision {prec:.2f}, recall {rec:.2f}")
    print("sec: match + target symmetry (first use of the target) + flip_check")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "FAUST_r")
    ap.add_argument("--shapes", type=int, default=10, help="shapes for the symmetry table (0: none)")
    ap.add_argument("--samples", type=int, default=30, help="FPS samples for the geodesic measures")
    ap.add_argument("--points", type=int, default=100, help="ground-truth reference points per error")
    ap.add_argument("--flip-pairs", type=int, default=10, help="test pairs besides the three known flips (-1: no flip table)")
    ap.add_argument("--no-flipped", action="store_true",
                    help="do not add, for each pair, the classical map flipped with the true symmetry of the target")
    args = ap.parse_args()
    print(f"# benchmarks/symmetry.py, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
          f"shapes={args.shapes} samples={args.samples} points={args.points} flip_pairs={args.flip_pairs}")
    shapes: dict = {}
    syms: dict = {}
    if args.shapes > 0:
        stride = max(1, 100 // args.shapes)
        symmetry_table(args.data, [f"tr_reg_{i:03d}" for i in range(0, 100, stride)][: args.shapes],
                       args.samples, args.points, shapes, syms)
    if args.flip_pairs >= 0:
        extra = [p for p in read_pairs_file(args.data / "test_pairs.txt") if p not in KNOWN_FLIPS]
        step = max(1, len(extra) // max(args.flip_pairs, 1))
        flip_table(args.data, KNOWN_FLIPS + extra[::step][: args.flip_pairs], args.points, shapes, syms,
                   not args.no_flipped)


if __name__ == "__main__":
    main()
