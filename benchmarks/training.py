"""Time one unsupervised training step (forward + backward + Adam) on a pair of ~5k-vertex shapes.

Default: DiffusionNet width 128, 4 blocks, 256 output channels, k_eig 128, k 50, xyz input, on
FAUST_r tr_reg_000 / tr_reg_001 if present, else a synthetic pair of resolution 3 (11 650
vertices, so slower than FAUST_r). Prints the median of ``--runs`` timed
runs after one warm-up for the full step and for its parts, each forward + backward:

- network: DiffusionNet on both shapes;
- fmap solve: spectral projection + both regularised maps + bijectivity/orthogonality losses;
- soft coupling: both soft functional maps + coupling loss, on all vertices and on ``--n-soft``
  sampled vertices per shape.

    python benchmarks/training.py [--runs 5] [--threads 2,1] [--precision 32,bf16] [--k 50] [--n-soft 2000] [--synthetic]

``--precision bf16`` runs the network under ``torch.autocast(bfloat16)``, as Lightning's
``trainer.precision: bf16-mixed`` does (the spectral heads stay float32 inside the module).

Timings on a shared machine depend on its load, which is printed with the table.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import warnings
from pathlib import Path

import torch

from _results import median_time

warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")
warnings.filterwarnings("ignore", category=UserWarning)

FAUST = Path(__file__).resolve().parents[2] / "shared" / "data" / "FAUST_r" / "off"


def load_pair(synthetic: bool):
    from torchfmap.shape import load_shape

    if not synthetic and (FAUST / "tr_reg_000.off").exists():
        return [load_shape(FAUST / f"tr_reg_00{i}.off") for i in (0, 1)], "FAUST_r tr_reg_000/001"
    from torchfmap.data.synthetic import articulated_body

    return [articulated_body(resolution=3, seed=s, name=f"body{s}") for s in (1, 2)], "synthetic resolution 3"


def side(shape, k_eig: int, input_kind: str, n_wks: int):
    """A batched side dict as the data module makes it (unit area, centred)."""
    from torchfmap.features import network_side
    from torchfmap.prepared import PreparedShape

    return network_side(PreparedShape(shape), input_kind, n_wks, k_eig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", default="2,1", help="comma-separated torch thread counts")
    ap.add_argument("--precision", default="32", help="comma-separated: 32 and/or bf16 (autocast)")
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--k-eig", type=int, default=128)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--out-channels", type=int, default=256)
    ap.add_argument("--input", default="xyz", choices=["xyz", "wks", "xyz+wks"])
    ap.add_argument("--n-soft", type=int, default=2000)
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic pair even if FAUST_r is present")
    args = ap.parse_args()

    os.environ.setdefault("TORCHFMAP_CACHE", str(Path(tempfile.gettempdir()) / "torchfmap-bench-cache"))
    from torchfmap.nn.losses import bijectivity_loss, coupling_loss, orthogonality_loss
    from torchfmap.training.module import FMapModule

    shapes, label = load_pair(args.synthetic)
    x, y = (side(s, args.k_eig, args.input, 128) for s in shapes)
    batch = {"x": x, "y": y}
    print(f"pair: {label}, {shapes[0].n_verts} / {shapes[1].n_verts} vertices; DiffusionNet width {args.width}, "
          f"{args.blocks} blocks, {args.out_channels} out, input {args.input}, k_eig {args.k_eig}, k {args.k}")
    rows = []
    configs = [(int(t), p) for t in args.threads.split(",") for p in args.precision.split(",")]
    for threads, precision in configs:
        if precision not in ("32", "bf16"):
            raise SystemExit(f"--precision: expected 32 or bf16, got {precision!r}")
        torch.set_num_threads(threads)
        cast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
        torch.manual_seed(0)
        res = {}
        for n_soft in (None, args.n_soft):
            m = FMapModule(input=args.input, k_eig=args.k_eig, width=args.width, n_blocks=args.blocks, out_channels=args.out_channels,
                           k=args.k, n_soft=n_soft)
            opt = torch.optim.Adam(m.parameters(), 1e-3)

            def step():
                with cast:
                    loss, _ = m.compute_loss(batch)
                opt.zero_grad()
                loss.backward()
                opt.step()

            res[f"full step (n_soft={n_soft or 'all'})"] = median_time(step, args.runs)
        with torch.no_grad(), cast:
            fx0, fy0 = m.features(x).float(), m.features(y).float()

        def network():
            with cast:
                fx, fy = m.features(x), m.features(y)
            (fx.sum() + fy.sum()).backward()

        def fmap_solve():
            fx, fy = fx0.clone().requires_grad_(), fy0.clone().requires_grad_()
            C_xy, C_yx = m.fmaps(fx, fy, x, y)
            (bijectivity_loss(C_xy, C_yx) + orthogonality_loss(C_xy) + orthogonality_loss(C_yx)).backward()

        def soft(n_soft):
            def run():
                m.config["n_soft"] = n_soft
                fx, fy = fx0.clone().requires_grad_(), fy0.clone().requires_grad_()
                C_xy, C_yx = m.fmaps(fx.detach(), fy.detach(), x, y)
                s_xy, s_yx = m.soft_fmaps(fx, fy, x, y)
                (coupling_loss(C_xy, s_xy) + coupling_loss(C_yx, s_yx)).backward()
            return run

        res["network fwd+bwd (2 shapes)"] = median_time(network, args.runs)
        res["fmap solve fwd+bwd"] = median_time(fmap_solve, args.runs)
        res["soft coupling (all vertices)"] = median_time(soft(None), args.runs)
        res[f"soft coupling (n_soft={args.n_soft})"] = median_time(soft(args.n_soft), args.runs)
        rows.append((f"{threads} thr {precision}", res))
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    names = list(rows[0][1])
    w = max(len(n) for n in names)
    print(f"\nmedian of {args.runs} runs (s); load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'':<{w}s} " + " ".join(f"{t:>12s}" for t, _ in rows))
    for n in names:
        print(f"{n:<{w}s} " + " ".join(f"{r[n]:12.3f}" for _, r in rows))


if __name__ == "__main__":
    main()
