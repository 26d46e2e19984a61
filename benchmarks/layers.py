#!/usr/bin/env python
"""Benchmark the differentiable layers on CPU: forward + backward, printed as markdown tables.

(a) :class:`torchfmap.nn.RegularizedFMap` in both directions (all rows of ``C`` in one batched
    solve, :func:`torchfmap.fmap.solve.solve_rowwise`) against, in the same run, a baseline written
    here: one ``torch.linalg.solve`` per row of ``C`` in a Python loop. Also shown: the batched
    ``torch.linalg.solve`` (LU, with autograd's generic backward) that ``solve_rowwise`` used before
    its Cholesky rewrite. Target: ≤ 0.1 s at k = 200 (n = 5000 vertices, d = 256 features).
(b) :class:`torchfmap.nn.SoftPointMap` dense (materialising the 5k × 5k ``Π_yx``) followed by
    ``Φ_yᵀ M_y Π Φ_x`` (target ≤ 0.5 s), and the chunked, checkpointed
    :func:`torchfmap.nn.functional.soft_fmap` computing the same map without ``Π``.
(c) Peak memory of the chunked path at 50k × 50k (B = 1), forward + backward, measured in a fresh
    subprocess as the growth of the peak resident set (``VmHWM``, reset just before the call;
    ``ru_maxrss`` where that is unavailable) across the call, against the 10 GB (n² × 4 bytes) that
    the dense float32 ``Π`` alone would take.

The default is one thread: with two threads, torch 2.13 (CPU, MKL) on the 2-core development machine
made the batched factorisations of (a) pathologically slow at k = 200 (Cholesky ≈ 25× slower; the
batched LU baseline printed "oneMKL ERROR: Parameter 6 was incorrect on entry to SLASWP" and
stalled), so do not run (a) with ``--threads 2`` there. Timings are the fastest of ``--repeat`` runs after a warm-up; on a shared machine they depend on
its load, printed with the tables. Each loss is a fixed random linear functional of the output
(so the backward gets a dense, non-trivial gradient).

Usage::

    python benchmarks/layers.py                      # everything (part (c) takes a minute or two)
    python benchmarks/layers.py --big-n 0            # skip (c)
    python benchmarks/layers.py --parts b --threads 2    # only (b), two threads
"""
from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import time

import torch

from torchfmap.fmap.solve import laplacian_mask
from torchfmap.nn import RegularizedFMap, SoftPointMap
from torchfmap.nn import functional as F

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def best_time(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def orthonormal_basis(n: int, k: int, dtype, gen) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random ``[1, n, k]`` basis, M-orthonormal for a random lumped mass ``[1, n]`` of total area 1; evals ``[1, k]``."""
    mass = torch.rand(n, generator=gen, dtype=torch.float64) + 0.5
    mass = mass / mass.sum()
    q, _ = torch.linalg.qr(torch.randn(n, k, generator=gen, dtype=torch.float64))
    evecs = q / mass.sqrt()[:, None]  # Φᵀ M Φ = I
    evals = torch.linspace(0, 4 * k, k, dtype=torch.float64)  # Weyl-like growth for unit area
    return evecs[None].to(dtype), mass[None].to(dtype), evals[None].to(dtype)


# ---------------------------------------------------------------------------------------------
# (a) regularised functional maps


def loop_regularized_fmap(coef_x, coef_y, evals_x, evals_y, lam, mask):
    """Baseline: one ``k_x × k_x`` solve per row of ``C_xy``, in a Python loop."""
    D = laplacian_mask(evals_x, evals_y, mask)
    out = []
    for b in range(coef_x.shape[0]):
        A, Bc = coef_x[b], coef_y[b]
        AAt = A @ A.T
        rows = [torch.linalg.solve(AAt + torch.diag(lam * D[b, i]), A @ Bc[i]) for i in range(Bc.shape[0])]
        out.append(torch.stack(rows))
    return torch.stack(out)


def lu_regularized_fmap(coef_x, coef_y, evals_x, evals_y, lam, mask):
    """The previous batched implementation: one ``torch.linalg.solve`` (LU) on ``[B, k_y, k_x, k_x]``."""
    D = laplacian_mask(evals_x, evals_y, mask)
    AAt = coef_x @ coef_x.transpose(-1, -2)
    rhs = coef_y @ coef_x.transpose(-1, -2)
    lhs = AAt[:, None, :, :] + torch.diag_embed(lam * D)
    return torch.linalg.solve(lhs, rhs.unsqueeze(-1)).squeeze(-1)


def bench_regularized(n: int, d: int, ks, dtype, repeat: int, lam: float = 1e-3) -> list[str]:
    rows = []
    gen = torch.Generator().manual_seed(0)
    for k in ks:
        evx, mx, lx = orthonormal_basis(n, k, dtype, gen)
        evy, my, ly = orthonormal_basis(n, k, dtype, gen)
        fx = torch.randn(1, n, d, generator=gen, dtype=dtype)
        fy = torch.randn(1, n, d, generator=gen, dtype=dtype)
        wxy = torch.randn(1, k, k, generator=gen, dtype=dtype)
        wyx = torch.randn(1, k, k, generator=gen, dtype=dtype)
        layer = RegularizedFMap(lam=lam, mask="resolvent", bidirectional=True)

        def run(pair_fn):
            # the projection is part of the step, so the backward reaches the features
            fxg, fyg = fx.clone().requires_grad_(), fy.clone().requires_grad_()
            a = F.spectral_projection(fxg, evx, mx)
            b = F.spectral_projection(fyg, evy, my)
            C_xy, C_yx = pair_fn(a, b)
            ((C_xy * wxy).sum() + (C_yx * wyx).sum()).backward()
            return C_xy.detach(), C_yx.detach(), fxg.grad

        ours = lambda a, b: layer(a, b, lx, ly)  # noqa: E731
        lu = lambda a, b: (lu_regularized_fmap(a, b, lx, ly, lam, "resolvent"), lu_regularized_fmap(b, a, ly, lx, lam, "resolvent"))  # noqa: E731
        loop = lambda a, b: (loop_regularized_fmap(a, b, lx, ly, lam, "resolvent"), loop_regularized_fmap(b, a, ly, lx, lam, "resolvent"))  # noqa: E731

        r_ours, r_loop = run(ours), run(loop)
        scale_c = float(r_loop[0].abs().max())
        scale_g = float(r_loop[2].abs().max())
        dc = max(float((r_ours[i] - r_loop[i]).abs().max()) for i in range(2)) / scale_c
        dg = float((r_ours[2] - r_loop[2]).abs().max()) / scale_g
        t_ours = best_time(lambda: run(ours), repeat)
        # torch's batched CPU LU returns bad pivots or hangs with several threads at k >~ 150
        # (pytorch#142815), so the previous implementation is only timed where it works.
        t_lu = best_time(lambda: run(lu), repeat) if torch.get_num_threads() == 1 or k < 150 else float("nan")
        t_loop = best_time(lambda: run(loop), max(1, repeat // 2))
        rows.append(
            f"| {k} | {t_ours:.4f} | {t_lu:.4f} | {t_loop:.4f} | {t_loop / t_ours:.1f}× | {t_lu / t_ours:.1f}× | {dc:.1e} | {dg:.1e} |"
        )
        print(f"  done: k={k}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# (b) soft point maps


def bench_soft(n: int, d: int, ks, dtype, repeat: int, chunk: int) -> list[str]:
    rows = []
    gen = torch.Generator().manual_seed(1)
    fx = torch.randn(1, n, d, generator=gen, dtype=dtype)
    fy = torch.randn(1, n, d, generator=gen, dtype=dtype)
    for k in ks:
        evx, _, _ = orthonormal_basis(n, k, dtype, gen)
        evy, my, _ = orthonormal_basis(n, k, dtype, gen)
        w = torch.randn(1, k, k, generator=gen, dtype=dtype)
        module = SoftPointMap(tau=0.07, learn_tau=True, chunk=chunk).to(dtype)

        def dense():
            module.zero_grad()
            fxg, fyg = fx.clone().requires_grad_(), fy.clone().requires_grad_()
            P = module(fyg, fxg)
            C = F.pointmap_to_fmap_soft(P, evx, evy, my)
            (C * w).sum().backward()
            return C.detach(), fxg.grad, module.log_tau.grad.clone()

        def chunked():
            module.zero_grad()
            fxg, fyg = fx.clone().requires_grad_(), fy.clone().requires_grad_()
            C = module.fmap(fyg, fxg, evx, evy, my)
            (C * w).sum().backward()
            return C.detach(), fxg.grad, module.log_tau.grad.clone()

        rd, rc = dense(), chunked()
        diff = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(rd, rc))
        t_dense = best_time(dense, repeat)
        t_chunk = best_time(chunked, repeat)
        rows.append(f"| {n}×{n} | {k} | {t_dense:.3f} | {t_chunk:.3f} | {chunk} | {diff:.1e} |")
        print(f"  done: soft k={k}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# (c) peak memory of the chunked path, in a subprocess


def _proc_status_bytes(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's high-water mark VmHWM to the current RSS (Linux ≥ 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def big_child(n: int, d: int, k: int, chunk: int, dtype) -> None:
    """Run in the subprocess: one forward+backward of soft_fmap at n × n; print 'seconds growth base method'.

    Peak RSS is the kernel's VmHWM, reset just before the call (``ru_maxrss`` is the fallback; it is
    inherited across ``exec`` from the parent's RSS at fork time, so it can under-report growth).
    """
    gen = torch.Generator().manual_seed(2)
    fx = torch.randn(1, n, d, generator=gen, dtype=dtype).requires_grad_()
    fy = torch.randn(1, n, d, generator=gen, dtype=dtype).requires_grad_()
    evx = torch.randn(1, n, k, generator=gen, dtype=dtype)
    evy = torch.randn(1, n, k, generator=gen, dtype=dtype)
    my = torch.full((1, n), 1.0 / n, dtype=dtype)
    tau = torch.tensor(0.07, dtype=dtype, requires_grad=True)
    w = torch.randn(1, k, k, generator=gen, dtype=dtype)
    # a small warm-up so one-off allocations (thread pools, kernels) are not counted
    F.soft_fmap(fy[:, :256], fx[:, :256], evx[:, :256], evy[:, :256], my[:, :256], tau, chunk=128).sum().backward()
    fx.grad = fy.grad = tau.grad = None
    use_hwm = _reset_peak_rss() and _proc_status_bytes("VmHWM") is not None
    base = _proc_status_bytes("VmRSS") if use_hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    C = F.soft_fmap(fy, fx, evx, evy, my, tau, chunk=chunk)
    (C * w).sum().backward()
    dt = time.perf_counter() - t0
    peak = _proc_status_bytes("VmHWM") if use_hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    assert torch.isfinite(fx.grad).all() and torch.isfinite(tau.grad)
    print(f"{dt:.3f} {peak - base} {base} {'VmHWM' if use_hwm else 'ru_maxrss'}")


def bench_big(n: int, d: int, k: int, chunk: int, dtype_name: str, threads: int) -> list[str]:
    cmd = [sys.executable, __file__, "--_big-child", str(n), str(d), str(k), str(chunk), dtype_name, "--threads", str(threads)]
    # glibc keeps freed blocks below its (dynamic) mmap threshold in the heap, so RSS would also count
    # allocator fragmentation; a fixed 1 MiB threshold returns every large tensor to the OS when freed.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(1 << 20)}
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout.split()
    dt, delta, base, method = float(out[0]), int(out[1]), int(out[2]), out[3]
    dense = n * n * torch.empty((), dtype=DTYPES[dtype_name]).element_size()
    return [
        f"| {n}×{n} | {d} | {k} | {chunk} | {dt:.1f} | {delta / 2**30:.2f} GiB ({method}) | {base / 2**30:.2f} GiB | "
        f"{dense / 1e9:.1f} GB | {dense / max(delta, 1):.0f}× |"
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5000, help="vertices per shape for (a) and (b)")
    ap.add_argument("--d", type=int, default=256, help="feature channels for (a) and (b)")
    ap.add_argument("--ks", type=int, nargs="*", default=[50, 200], help="spectral sizes")
    ap.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per entry; the fastest is reported")
    ap.add_argument("--chunk", type=int, default=1024, help="rows per chunk of the chunked soft map in (b)")
    ap.add_argument("--parts", default="abc", help="which tables to run, e.g. 'ab' or 'b'")
    ap.add_argument("--big-n", type=int, default=50000, help="vertices for (c); 0 skips it")
    ap.add_argument("--big-d", type=int, default=64)
    ap.add_argument("--big-k", type=int, default=50)
    ap.add_argument("--big-chunk", type=int, default=1024)
    ap.add_argument("--_big-child", nargs=5, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    if args._big_child is not None:
        n, d, k, chunk, dt = args._big_child
        big_child(int(n), int(d), int(k), int(chunk), DTYPES[dt])
        return

    dtype = DTYPES[args.dtype]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# torchfmap layers, forward + backward, CPU, {args.dtype}, {args.threads} thread(s), best of {args.repeat}\n"
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at start; "
        f"torch {torch.__version__}\n",
        flush=True,
    )

    if "a" in args.parts:
        print(f"## (a) RegularizedFMap, both directions: n = {args.n}, d = {args.d}, lam = 1e-3, resolvent mask (s)\n")
        print(
            "| k | batched Cholesky (torchfmap) | batched LU (previous) | per-row loop | loop / torchfmap | LU / torchfmap | "
            "max rel. ΔC vs loop | max rel. Δ∂F vs loop |"
        )
        print("|" + "---|" * 8)
        print("\n".join(bench_regularized(args.n, args.d, args.ks, dtype, args.repeat)) + "\n", flush=True)

    if "b" in args.parts:
        print(f"## (b) Soft point map → functional map, d = {args.d} (s)\n")
        print("| Π size | k | dense SoftPointMap + Φ_yᵀMΠΦ_x | chunked soft_fmap | chunk | max rel. difference (C, ∂F_x, ∂log τ) |")
        print("|" + "---|" * 6)
        print("\n".join(bench_soft(args.n, args.d, args.ks, dtype, args.repeat, args.chunk)) + "\n", flush=True)

    if "c" in args.parts and args.big_n > 0:
        print(f"## (c) Chunked soft_fmap peak memory, forward + backward, B = 1, {args.dtype}\n")
        print("| Π size | d | k | chunk | seconds | peak RSS growth | RSS before | dense Π would be | saving |")
        print("|" + "---|" * 9)
        print("\n".join(bench_big(args.big_n, args.big_d, args.big_k, args.big_chunk, args.dtype, args.threads)), flush=True)


if __name__ == "__main__":
    main()
