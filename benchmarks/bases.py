"""Bases compared: FAUST_r map accuracy with each basis in the classical pipeline, coordinate
reconstruction against k, and the time to build each basis.

    python benchmarks/bases.py [--every 20] [--limit 15] [--bases laplacian,cmh,lmh,hamiltonian,cmm]
                               [--k 100] [--cmm-iter 300] [--recon-shape tr_reg_000] [--no-recon]

Pipeline (as :func:`torchfmap.match`'s classical path, ``torchfmap/matching.py`` ``_classical``,
with the basis swapped): WKS descriptors (100 energies, every 5th) of the Laplacian eigenbasis
(the descriptors are features, the same for every row), projected on the first 20 functions of
the basis, :func:`~torchfmap.fmap.solve_fmap` with the default weights (descriptors 1,
Laplacian commutativity 1e-2 with the resolvent mask of the basis's ``evals``, descriptor
commutativity 1e-1, orientation 1), then :func:`~torchfmap.fmap.zoomout` 20 → ``k`` by 5 through
the basis's columns (1500 farthest-point samples). Every basis has ``k`` functions:

- ``laplacian``: the first ``k`` eigenfunctions;
- ``cmh``: ``k − 3`` eigenfunctions and the 3 coordinate functions (ZoomOut meets them last);
- ``lmh``: ``k − k/5`` eigenfunctions and ``k/5`` localized harmonics of the extremities region R;
- ``hamiltonian``: eigenfunctions of ``L + V`` with a soft step ``V = 4π (k/5)`` outside R (Weyl's
  ``λ_{k/5}`` of the unit-area shape): the basis spends more of its functions on the extremities
  and still covers the body (a step of ``4π (k/5) / area(R)``, five times higher, gave 50.6 on
  002 → 007: most functions then live on R);
- ``cmm``: ``k`` compressed manifold modes (``mu`` = 300, ``--cmm-iter`` ADMM iterations).

R, the same on every shape without ground truth: the 20 % of vertices with the largest heat kernel
signature at its 8th of 16 times (hands, feet, head). Errors: mean exact geodesic error on the
target / √area ×100, the pairs every ``--every``-th of ``test_pairs.txt``. Per-pair results go to
``--out`` (JSON lines, resumed). One BLAS thread.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.bases import basis
from torchfmap.data import read_pairs_file
from torchfmap.descriptors import hks
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.fmap import solve_fmap, zoomout
from torchfmap.fmap.solve import (
    descriptor_commutativity_operators,
    orientation_operators,
)
from torchfmap.spectral import SpectralBasis

K_INIT, STEP, SAMPLES, REGION_FRACTION = 20, 5, 1500, 0.2


def extremities(p: tfm.PreparedShape) -> np.ndarray:
    """``[n]`` bool: the vertices with the top :data:`REGION_FRACTION` of HKS at its middle time."""
    b = p.basis(100)
    h = hks(b.evals, b.evecs, n_times=16)[:, 8].numpy()
    return h >= np.quantile(h, 1.0 - REGION_FRACTION)


def build(p: tfm.PreparedShape, name: str, k: int, cmm_iter: int) -> SpectralBasis:
    if name == "laplacian":
        return basis(p, "laplacian", k)
    if name == "cmh":
        return basis(p, "cmh", k)
    if name == "cmm":
        return basis(p, "cmm", k, mu=300.0, max_iter=cmm_iter)
    region = extremities(p)
    k_loc = k // 5
    if name == "lmh":
        return basis(p, "lmh", k, region=region, global_basis=k - k_loc, include_global=True)
    if name == "hamiltonian":
        return basis(p, "hamiltonian", k, region=region, strength=4 * np.pi * k_loc)
    raise ValueError(f"unknown basis {name!r}")


def classical_map(X: tfm.PreparedShape, Y: tfm.PreparedShape, bx: SpectralBasis, by: SpectralBasis, k: int) -> np.ndarray:
    """``p2p_yx`` ``[n_y]``: the classical pipeline with the bases ``bx``, ``by`` (X target, Y source)."""
    dx, dy = (s.descriptors("wks", 100, 5, 100) for s in (X, Y))
    bx0, by0 = bx.truncate(K_INIT), by.truncate(K_INIT)
    dcomm = tuple(descriptor_commutativity_operators(d, b.evecs, b.mass) for d, b in ((dx, bx0), (dy, by0)))
    orient = tuple(orientation_operators(s.verts, s.faces, d, b.evecs) for s, d, b in ((X, dx, bx0), (Y, dy, by0)))
    C = solve_fmap(bx0.project(dx), by0.project(dy), bx0.evals, by0.evals, w_desc=1.0, w_lap=1e-2, mask="resolvent",
                   w_dcomm=1e-1, dcomm_ops=dcomm, w_orient=1.0, orient_ops=orient)
    samples = tuple(torch.as_tensor(s.samples(SAMPLES)) for s in (X, Y))
    _, p2p = zoomout(C, bx.evecs, by.evecs, by.mass, k, STEP, samples=samples, return_p2p=True)
    return p2p.numpy()


def recon_error(p: tfm.PreparedShape, b: SpectralBasis) -> float:
    """Relative M-norm error of the xyz coordinates reconstructed from their projection."""
    X = torch.as_tensor(p.verts, dtype=b.evecs.dtype)
    r = b.reconstruct(b.project(X)) - X
    return float(torch.sqrt((b.mass[:, None] * r**2).sum() / (b.mass[:, None] * X**2).sum()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--limit", type=int, default=15)
    ap.add_argument("--bases", default="laplacian,cmh,lmh,hamiltonian,cmm")
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--cmm-iter", type=int, default=300)
    ap.add_argument("--recon-shape", default="tr_reg_000")
    ap.add_argument("--no-recon", action="store_true")
    ap.add_argument("--no-match", action="store_true")
    ap.add_argument("--out", default="runs/bench/bases.jsonl")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    names = args.bases.split(",")
    torch.set_num_threads(1)
    prepared, corr = {}, {}

    def get(name: str) -> tfm.PreparedShape:
        if name not in prepared:
            prepared[name] = tfm.prepare(data / "off" / f"{name}.off")
            corr[name] = np.loadtxt(data / "corres" / f"{name}.vts", dtype=np.int64) - 1
        return prepared[name]

    if not args.no_recon:
        get(args.recon_shape)
        print(f"\ncoordinate reconstruction on {args.recon_shape} (relative M-norm error of xyz) and build time")
        print("\n| basis | " + " | ".join(f"k = {k}" for k in (20, 50, 100)) + " | s (k = 100) |")
        print("|---|---|---|---|---|")
        for name in names:
            cells, sec = [], 0.0
            for k in (20, 50, 100):
                fresh = tfm.prepare(data / "off" / f"{args.recon_shape}.off", cache=False)  # timed from scratch
                t = time.perf_counter()
                b = build(fresh, name, k, args.cmm_iter)
                sec = time.perf_counter() - t
                cells.append(f"{recon_error(fresh, b):.2e}")
            print(f"| {name} | " + " | ".join(cells) + f" | {sec:.1f} |", flush=True)

    if args.no_match:
        return 0
    pairs = read_pairs_file(data / "test_pairs.txt")[:: args.every][: args.limit]
    out = Path(args.out)
    done = load_results(out, lambda r: (r["basis"], r["k"], r["source"], r["target"]))
    bases: dict[tuple[str, str], SpectralBasis] = {}
    with open(out, "a") as log:
        for a, b in sorted(pairs, key=lambda ab: ab[1]):
            todo = [n for n in names if (n, args.k, a, b) not in done]
            if not todo:
                continue
            X, Y = get(b), get(a)
            geo = GeodesicDistances(X.shape)
            for name in todo:
                for s in (a, b):
                    if (s, name) not in bases:
                        bases[(s, name)] = build(get(s), name, args.k, args.cmm_iter)
                t = time.perf_counter()
                p2p = classical_map(X, Y, bases[(b, name)], bases[(a, name)], args.k)
                sec = time.perf_counter() - t
                err = 100 * float(evaluate_pairs({b: (X.shape, geo)}, [(b, p2p, corr[a], corr[b])])[0].mean())
                done[(name, args.k, a, b)] = r = {"basis": name, "k": args.k, "source": a, "target": b,
                                                   "error": err, "seconds": sec}
                log.write(json.dumps(r) + "\n")
                log.flush()
                print(f"  {name:11s} {a} -> {b}: {err:6.2f}  {sec:5.2f} s", flush=True)
    print(f"\nFAUST_r, {len(pairs)} pairs (every {args.every}th of test_pairs.txt), k_init {K_INIT} -> ZoomOut {args.k}")
    print("\n| basis | mean error x100 | median | pairs above 10 | mean without the pairs any basis flips | s / pair |")
    print("|---|---|---|---|---|---|")
    got = {n: [done.get((n, args.k, a, b)) for a, b in pairs] for n in names}
    flipped = {j for n in names for j, r in enumerate(got[n]) if r is not None and r["error"] > 10}
    for n in names:
        rs = [r for r in got[n] if r is not None]
        if not rs:
            continue
        e = np.array([r["error"] for r in rs])
        clean = [r["error"] for j, r in enumerate(got[n]) if r is not None and j not in flipped]
        print(f"| {n} | {e.mean():.2f} | {np.median(e):.2f} | {int((e > 10).sum())} / {len(e)} | "
              f"{np.mean(clean) if clean else float('nan'):.2f} ({len(clean)}) | "
              f"{np.mean([r['seconds'] for r in rs]):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
