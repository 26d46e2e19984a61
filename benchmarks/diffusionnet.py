"""Time DiffusionNet forward+backward on one shape (CPU).

Default: width 128, 4 blocks, k_eig 128, xyz input (3 channels) → 256 outputs, on the first
FAUST_r mesh (~5k vertices) if present, else an icosphere of subdivision 5 (10 242 vertices).
Reports the median of ``--runs`` timed runs after one warm-up, for each thread count asked.

    python benchmarks/diffusionnet.py [--mesh PATH | --synthetic] [--runs 5] [--threads 2,1]

The target on the 2-core development CPU is ≤ 0.25 s per shape forward+backward (≤ 0.5 s per pair
step). Timings on a shared machine depend on its load, which is printed with the table.
"""
from __future__ import annotations

import argparse
import glob
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from torchfmap import PreparedShape, diffusion_operators
from torchfmap.nn.networks import DiffusionNet, PointMLP
from torchfmap.shape import Shape, load_shape

warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")

FAUST_GLOB = str(Path(__file__).resolve().parents[2] / "shared" / "data" / "FAUST_r" / "off" / "*.off")


def default_shape(path: str | None, synthetic: bool = False) -> Shape:
    if path is None and not synthetic:
        files = sorted(glob.glob(FAUST_GLOB))
        path = files[0] if files else None
    if path is not None:
        return PreparedShape(load_shape(path)).shape  # unit area, centred
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5)
    return PreparedShape(Shape(np.asarray(m.vertices), np.asarray(m.faces), name="icosphere5")).shape


def median_time(fn, runs: int) -> tuple[float, float]:
    fn()  # warm-up
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def dense_flops(n: int, k: int, c: int, c_in: int, c_out: int, n_blocks: int) -> float:
    """Dense-GEMM FLOPs of one DiffusionNet forward+backward (sparse products and elementwise ops
    excluded): per block, the spectral projection and reconstruction (2·n·k·C MACs forward, the
    same backward: evecs are constants), the gradient features' complex map (n·(2C)²) and the MLP
    (3C→C→C→C, 5·n·C²); backward doubles the linear layers (input and weight gradients)."""
    fwd_block = 2 * n * k * c + n * (2 * c) ** 2 + 5 * n * c * c
    bwd_block = 2 * n * k * c + 2 * (n * (2 * c) ** 2 + 5 * n * c * c)
    macs = n_blocks * (fwd_block + bwd_block) + n * c_in * c * 2 + n * c * c_out * 3
    return 2.0 * macs


def sgemm_rate(n: int, c: int, runs: int = 20) -> float:
    """Measured float32 GEMM rate (FLOP/s) on an [n, 2C] × [2C, 2C] product, the network's largest."""
    a, b = torch.randn(n, 2 * c), torch.randn(2 * c, 2 * c)
    med, _ = median_time(lambda: a @ b, runs)
    return 2.0 * n * (2 * c) ** 2 / med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default=None, help="shape file (default: first FAUST_r mesh, else icosphere 5)")
    ap.add_argument("--synthetic", action="store_true", help="use the icosphere even if FAUST_r is present")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--k", type=int, default=128, help="eigenpairs")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--out", type=int, default=256, help="output channels")
    ap.add_argument("--threads", default=None, help="comma-separated torch thread counts (default: current, then 1)")
    ap.add_argument("--cache-dir", default=None, help="operator cache (default: a temporary directory)")
    args = ap.parse_args()

    shape = default_shape(args.mesh, args.synthetic)
    cache_dir = args.cache_dir or tempfile.mkdtemp(prefix="tfm-bench-")
    t0 = time.perf_counter()
    ops = diffusion_operators(shape, k_eig=args.k, cache_dir=cache_dir)
    t_ops = time.perf_counter() - t0
    t0 = time.perf_counter()
    ops = diffusion_operators(shape, k_eig=args.k, cache_dir=cache_dir)
    t_hit = time.perf_counter() - t0
    x = torch.as_tensor(shape.verts, dtype=torch.float32)
    op_args = ops.as_args()

    torch.manual_seed(0)
    net = DiffusionNet(3, args.out, width=args.width, n_blocks=args.blocks)
    mlp = PointMLP(3, args.out, width=args.width)

    def train_step(model):
        def fn():
            model.train()
            model.zero_grad(set_to_none=True)
            model(x, *op_args).square().mean().backward()
        return fn

    def eval_fwd():
        net.eval()
        with torch.no_grad():
            net(x, *op_args)

    default_threads = torch.get_num_threads()
    threads = [int(t) for t in args.threads.split(",")] if args.threads else sorted({default_threads, 1}, reverse=True)
    print(f"shape {shape.name}: {shape.n_verts} vertices, {shape.n_faces} faces; k_eig={args.k}; "
          f"DiffusionNet width {args.width}, {args.blocks} blocks, 3 → {args.out}; "
          f"{sum(p.numel() for p in net.parameters())} parameters")
    print(f"operators: {t_ops:.2f} s computed (basis + gradients), {t_hit * 1e3:.0f} ms from cache")
    print(f"CPU: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (other processes slow the timings)")
    print()
    print(f"{'threads':>7}  {'case':<40} {'median ms':>10} {'min ms':>8}")
    rows = [
        ("DiffusionNet fwd+bwd (train)", train_step(net)),
        ("DiffusionNet forward (eval, no grad)", eval_fwd),
        ("PointMLP fwd+bwd (baseline)", train_step(mlp)),
    ]
    flops = dense_flops(shape.n_verts, ops.k, args.width, 3, args.out, args.blocks)
    results = {}
    for nt in threads:
        torch.set_num_threads(nt)
        rate = sgemm_rate(shape.n_verts, args.width)
        print(f"{nt:>7}  {f'GEMM floor: {flops / 1e9:.1f} GFLOP @ {rate / 1e9:.0f} GFLOP/s':<40} {flops / rate * 1e3:>10.1f}")
        for name, fn in rows:
            med, mn = median_time(fn, args.runs)
            results[(nt, name)] = med
            print(f"{nt:>7}  {name:<40} {med * 1e3:>10.1f} {mn * 1e3:>8.1f}")
    torch.set_num_threads(default_threads)
    best = min(v for (nt, name), v in results.items() if name.startswith("DiffusionNet fwd+bwd"))
    verdict = "meets" if best <= 0.25 else "misses"
    print(f"\nbest DiffusionNet fwd+bwd: {best * 1e3:.0f} ms per shape, {2 * best * 1e3:.0f} ms per pair step "
          f"({verdict} the 0.25 s / shape target)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
