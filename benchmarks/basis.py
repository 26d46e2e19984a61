#!/usr/bin/env python
"""Benchmark: torchfmap's eigensolver against SciPy's generalized shift-invert ``eigsh``.

For each mesh, in the same run, times

* ``torchfmap.eigensolver.eigsh_smallest(W, mass, k)``, what ``compute_basis`` runs (two spectrum
  slices at once where two CPUs are free, joined by inertia),
* the same with ``workers=1`` (one slice, one process), and
* ``scipy.sparse.linalg.eigsh(W, k, sp.diags(mass), sigma=-0.01)``

on the same cotangent stiffness ``W`` and lumped mass, and prints a markdown table with the
wall-clock seconds of each (best of ``--repeat``), the speed-ups, the largest relative residual
``‖Wφ − λMφ‖ / ‖Wφ‖`` of each (:func:`torchfmap.eigensolver.relative_residuals`) and the largest
relative difference between the two sets of eigenvalues (which would reveal a missed eigenvalue).
Run it on an otherwise idle machine: the two slices need both cores.

Meshes: generated tori of about ``--sizes`` vertices, deformed by smooth random bumps so that they
have no symmetry (no repeated eigenvalues), and real FAUST_r meshes (about 5k vertices), one of them
also subdivided once with ``trimesh.remesh.subdivide`` (about 20k vertices).

Usage::

    python benchmarks/basis.py                      # 5k, 20k, 50k tori + FAUST_r if present, k = 100
    python benchmarks/basis.py --sizes 5000 --k 50 --faust ""
    python benchmarks/basis.py --all-faust          # all 100 FAUST_r meshes once: mean times, worst residual
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

from torchfmap import Shape, laplacian_and_mass, load_shape, validate_shape
from torchfmap.eigensolver import eigsh_smallest, relative_residuals

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FAUST = REPO_ROOT.parent / "shared" / "data" / "FAUST_r"


def bumpy_torus(n_target: int, seed: int = 0) -> Shape:
    """A torus with about ``n_target`` vertices, scaled anisotropically and pushed by smooth bumps."""
    major = max(8, int(round(np.sqrt(2 * n_target))))
    minor = max(4, int(round(n_target / major)))
    m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=major, minor_sections=minor)
    v = np.asarray(m.vertices, dtype=np.float64)
    rng = np.random.default_rng(seed)
    # outward direction from the core circle, for bumps along the surface normal
    ring = v.copy()
    ring[:, 2] = 0
    ring /= np.linalg.norm(ring, axis=1, keepdims=True)
    normal = v - ring
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centres = v[rng.choice(len(v), 8, replace=False)]
    amps = rng.uniform(-0.12, 0.12, 8)
    widths = rng.uniform(0.2, 0.5, 8)
    bump = sum(a * np.exp(-np.sum((v - c) ** 2, axis=1) / w**2) for a, c, w in zip(amps, centres, widths))
    v = v + 0.35 * bump[:, None] * normal
    v = v * np.array([1.0, 0.85, 1.2])
    return Shape(v, np.asarray(m.faces), name=f"bumpy torus {len(v)}")


def faust_meshes(faust: Path) -> list[Shape]:
    out = []
    for idx in ("000", "085"):
        p = faust / "off" / f"tr_reg_{idx}.off"
        if p.exists():
            s = load_shape(p)
            s.name = f"FAUST_r tr_reg_{idx}"
            out.append(s)
    if out:
        s = out[0]
        v, f = trimesh.remesh.subdivide(s.verts, s.faces)
        out.append(Shape(v, f, name=f"{s.name} subdivided"))
    return out


def bench(shape: Shape, k: int, repeat: int) -> dict:
    W, mass = laplacian_and_mass(shape)
    t_ours, t_one, t_scipy = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        ev, phi = eigsh_smallest(W, mass, k)
        t_ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        eigsh_smallest(W, mass, k, workers=1)
        t_one.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ev_s, phi_s = spla.eigsh(W, k, sp.diags(mass), sigma=-0.01)
        t_scipy.append(time.perf_counter() - t0)
    order = np.argsort(ev_s)
    ev_s, phi_s = ev_s[order], phi_s[:, order]
    nz = slice(1, None)  # the first eigenvalue is ≈ 0: relative differences are meaningless there
    return {
        "name": shape.name,
        "n": shape.n_verts,
        "t_ours": min(t_ours),
        "t_one": min(t_one),
        "t_scipy": min(t_scipy),
        "res_ours": float(relative_residuals(W, mass, ev, phi).max()),
        "res_scipy": float(relative_residuals(W, mass, ev_s, phi_s).max()),
        "dlam": float((np.abs(ev[nz] - ev_s[nz]) / np.abs(ev_s[nz])).max()),
    }


def all_faust(faust: Path, k: int, scipy_every: int) -> None:
    """Every FAUST_r mesh: torchfmap's time on each, scipy's on every ``scipy_every``-th, worst residual."""
    files = sorted((faust / "off").glob("*.off"))
    t_ours, t_scipy, worst_res, worst_dlam = [], [], 0.0, 0.0
    for i, path in enumerate(files):
        W, mass = laplacian_and_mass(load_shape(path))
        t0 = time.perf_counter()
        ev, phi = eigsh_smallest(W, mass, k)
        t_ours.append(time.perf_counter() - t0)
        worst_res = max(worst_res, float(relative_residuals(W, mass, ev, phi).max()))
        if i % scipy_every == 0:
            t0 = time.perf_counter()
            ev_s = np.sort(spla.eigsh(W, k, sp.diags(mass), sigma=-0.01)[0])
            t_scipy.append(time.perf_counter() - t0)
            worst_dlam = max(worst_dlam, float((np.abs(ev[1:] - ev_s[1:]) / ev_s[1:]).max()))
    print(
        f"{len(files)} FAUST_r meshes, k = {k}: torchfmap {np.mean(t_ours):.3f} s a mesh, scipy {np.mean(t_scipy):.3f} s "
        f"(every {scipy_every}th mesh), worst relative residual {worst_res:.1e}, worst relative Δλ {worst_dlam:.1e}"
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[5000, 20000, 50000], help="vertex counts of the generated meshes")
    ap.add_argument("--k", type=int, default=100, help="number of eigenpairs")
    ap.add_argument(
        "--faust",
        default=str(DEFAULT_FAUST) if DEFAULT_FAUST.is_dir() else "",
        help="FAUST_r folder (default ../shared/data/FAUST_r next to the repository, if present; '' to skip)",
    )
    ap.add_argument("--repeat", type=int, default=1, help="runs per mesh; the fastest is reported")
    ap.add_argument("--all-faust", action="store_true", help="instead: every FAUST_r mesh once (scipy on every 5th)")
    args = ap.parse_args(argv)
    if args.all_faust:
        if not args.faust:
            ap.error("--all-faust needs the FAUST_r folder (--faust)")
        all_faust(Path(args.faust), args.k, 5)
        return

    meshes = [bumpy_torus(n, seed=i) for i, n in enumerate(args.sizes)]
    if args.faust:
        faust = Path(args.faust)
        if not (faust / "off").is_dir():
            ap.error(f"--faust {faust}: no off/ folder there")
        meshes += faust_meshes(faust)
    for s in meshes:
        validate_shape(s)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# eigsh_smallest vs scipy eigsh(W, k, diags(mass), sigma=-0.01), k = {args.k}, best of {args.repeat}\n"
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at start; "
        f"numpy {np.__version__}, scipy {scipy.__version__}\n",
        flush=True,
    )
    header = (
        "| mesh | vertices | torchfmap (s) | scipy (s) | speed-up | one slice (s) | one slice speed-up | "
        "max rel. residual torchfmap | max rel. residual scipy | max rel. Δλ |"
    )
    rows = []
    for s in meshes:
        r = bench(s, args.k, args.repeat)
        rows.append(
            f"| {r['name']} | {r['n']} | {r['t_ours']:.2f} | {r['t_scipy']:.2f} | {r['t_scipy'] / r['t_ours']:.2f}× | {r['t_one']:.2f} | "
            f"{r['t_scipy'] / r['t_one']:.2f}× | {r['res_ours']:.1e} | {r['res_scipy']:.1e} | {r['dlam']:.1e} |"
        )
        print(f"  done: {rows[-1]}", flush=True)
    print()
    print(header)
    print("|" + "---|" * 10)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
