"""Rigid alignment on FAUST_r: ICP accuracy and time, and pre-alignment before a coordinate-input model.

    python benchmarks/align.py [--shapes 3] [--pairs 10] [--skip-icp] [--skip-match]

Part 1 (ICP). For ``--shapes`` scans (tr_reg_000, 010, ...: different people), a known rigid motion
(seeded axis, 20° or 150°, translation of 0.3 in the file's units, metres) is applied to the target:
- ``5k``: source = the scan, target = the moved scan (same vertices);
- ``20k``: source = the midpoint-subdivided scan (19 990 vertices, 3/4 of them off the target's
  vertices), target = the moved 5k scan with its faces (pairs with surface points);
- rows: single start (20°), multi-start (24 rotations, 150°), trimmed (30 % of the target cut away
  along x, ``trim=0.3``, 20°), and trimesh's ``trimesh.registration.icp`` (point-to-point, nearest
  target vertices, 100 iterations, from the centroid translation) on the single-start case.
Errors: rotation = angle of R_estᵀ R_true (radians), translation = |t_est − t_true| (m); RMS of
the kept pairs (m); time in seconds (one thread).

Part 2 (pre-alignment). The first ``--pairs`` pairs of ``test_pairs.txt``; each target turned by a
random rotation of SO(3) (seeded per pair); ``torchfmap.match(source, target, model="faust_r_xyz")``
on the unrotated and on the rotated target, each without and with ``prealign=True`` (the best
rigid ICP fits of each shape onto the other turn the network's input; the candidate maps are
compared after ZoomOut). The point map indexes the same vertices in every case. Mean geodesic
error on the target / √area × 100.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import math
import sys
import time

import numpy as np
from _results import FAUST_R, existing_data

import torchfmap as tfm
from torchfmap.align import register_rigid, rotation_angle
from torchfmap.data import read_pairs_file, read_vts
from torchfmap.data.remesh import subdivide
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.features import random_rotation
from torchfmap.prepared import PreparedShape


def _motion(seed: int, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    k = rng.normal(size=3)
    k /= np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(degrees)
    t = rng.normal(size=3)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K, 0.3 * t / np.linalg.norm(t)


def _trimesh_icp(src: np.ndarray, tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int]:
    import trimesh

    init = np.eye(4)
    init[:3, 3] = tgt.mean(0) - src.mean(0)
    T, _, cost = trimesh.registration.icp(src, tgt, initial=init, threshold=1e-9, max_iterations=100)
    return T[:3, :3], T[:3, 3], float(np.sqrt(cost)), -1


def icp_table(data, n_shapes: int) -> None:
    rows = []
    for i in range(n_shapes):
        name = f"tr_reg_{10 * i:03d}"
        s = tfm.load_shape(data / "off" / f"{name}.off")
        sub = subdivide(s)
        for res, src, faces in (("5k", s.verts, None), ("20k", sub.verts, s.faces)):
            for case, deg, kw in (("single", 20.0, {"n_starts": 1}), ("multi-start", 150.0, {"n_starts": 24}),
                                  ("trimmed", 20.0, {"n_starts": 1, "trim": 0.3}), ("trimesh", 20.0, None)):
                R, t = _motion(i, deg)
                tgt_v, tgt_f = s.verts, faces
                if case == "trimmed":
                    keep = s.verts[:, 0] < np.quantile(s.verts[:, 0], 0.7)
                    tgt_v = s.verts[keep]
                    tgt_f = None
                    if res == "20k":
                        continue  # a cut mesh would need re-indexed faces; the 5k row shows trimming
                moved = tgt_v @ R.T + t
                t0 = time.perf_counter()
                if case == "trimesh":
                    if res == "20k":
                        continue
                    R_hat, t_hat, rms, it = _trimesh_icp(src, moved)
                else:
                    init = None
                    if case == "trimmed":  # a part's centroid is not the whole's: start at the true offset
                        init = (np.eye(3), t + tgt_v.mean(0) @ R.T - src.mean(0))
                    r = register_rigid(src, moved, target_faces=tgt_f, init=init, **kw)
                    R_hat, t_hat, rms, it = r.R, r.t, r.rms, r.iterations
                sec = time.perf_counter() - t0
                rows.append((name, res, case, rotation_angle(R_hat, R), float(np.linalg.norm(t_hat - t)), rms, it, sec))
                print(f"  {name} {res:3s} {case:11s} rot {rows[-1][3]:.1e}  t {rows[-1][4]:.1e}  "
                      f"rms {rms:.1e}  it {it:3d}  {sec:5.2f} s", flush=True)
    print("\n| vertices | case | rotation error (rad) | translation error (m) | RMS (m) | iterations | time (s) |")
    print("|---|---|---|---|---|---|---|")
    for res in ("5k", "20k"):
        for case in ("single", "multi-start", "trimmed", "trimesh"):
            sel = [r for r in rows if r[1] == res and r[2] == case]
            if sel:
                a = np.array([r[3:] for r in sel], dtype=float)
                print(f"| {res} | {case} | {a[:, 0].max():.1e} (max) | {a[:, 1].max():.1e} (max) | {a[:, 2].mean():.1e} | "
                      f"{a[:, 3].mean():.0f} | {a[:, 4].mean():.2f} |")
    ours = [r for r in rows if r[1] == "5k" and r[2] == "single"]
    theirs = [r for r in rows if r[1] == "5k" and r[2] == "trimesh"]
    if ours and theirs:
        print(f"\ntrimesh / torchfmap on the 5k single-start case: time x{np.mean([r[7] for r in theirs]) / np.mean([r[7] for r in ours]):.1f}, "
              f"rotation error x{np.mean([r[3] for r in theirs]) / max(np.mean([r[3] for r in ours]), 1e-300):.1e}")


def match_table(data, n_pairs: int) -> None:
    pairs = read_pairs_file(data / "test_pairs.txt")[:n_pairs]
    errs: dict[str, list[float]] = {}
    secs: dict[str, list[float]] = {}
    for p, (a, b) in enumerate(pairs):
        sa, sb = (tfm.load_shape(data / "off" / f"{n}.off") for n in (a, b))
        ca, cb = (read_vts(data / "corres" / f"{n}.vts", s.n_verts) for n, s in ((a, sa), (b, sb)))
        geo = GeodesicDistances(sb)
        R = random_rotation("so3", generator=__import__("torch").Generator().manual_seed(p)).numpy()
        rotated = tfm.Shape(sb.verts @ R.T, sb.faces, name=f"{b}_rot")
        line = []
        for key, tgt in (("unrotated", sb), ("rotated", rotated)):
            PreparedShape(tgt).basis(200)  # solved (and cached) outside the timing
            for pre in (False, True):
                name = key + (" + prealign" if pre else "")
                t0 = time.perf_counter()
                p2p = tfm.match(sa, tgt, model="faust_r_xyz", prealign=pre).p2p_s2t
                secs.setdefault(name, []).append(time.perf_counter() - t0)
                errs.setdefault(name, []).append(100 * float(geodesic_error(sb, p2p, ca, cb, geo=geo).mean()))
                line.append(f"{name} {errs[name][-1]:6.2f}")
        print(f"  {a} -> {b}: " + "  ".join(line), flush=True)
    print("\n| target | mean geodesic error ×100 | max | s / pair | pairs |")
    print("|---|---|---|---|---|")
    for k, v in errs.items():
        print(f"| {k} | {np.mean(v):.2f} | {np.max(v):.2f} | {np.mean(secs[k]):.1f} | {len(v)} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--shapes", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--skip-icp", action="store_true")
    ap.add_argument("--skip-match", action="store_true")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    if not args.skip_icp:
        icp_table(data, args.shapes)
    if not args.skip_match:
        match_table(data, args.pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
