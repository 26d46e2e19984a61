"""Vector fields as operators (Azencot et al. 2013): the closed-form targets and a picture of advection.

    python benchmarks/vectorfield.py [--k 100] [--png runs/bench/vectorfield.png] [--data ../shared/data/FAUST_r]

Table, one row per (shape, field), all in ``k`` Laplace–Beltrami eigenfunctions (M-orthonormal):

- ``comm``: ``‖DΛ − ΛD‖ / (‖D‖ ‖Λ‖)`` (target ≤ 1e-2 for the rotation of a surface of revolution);
- ``asym``: ``‖D + Dᵀ‖ / ‖D‖`` (target ≤ 5e-2 for divergence-free fields);
- ``Dz``: ``‖D a_z‖ / (‖D‖ ‖a_z‖)``, the operator on the axis coordinate (0 for the rotation about z;
  meaningless for the other fields);
- ``back``: relative error of :func:`operator_to_field` against the field (its result is the field
  band-limited to the basis: on the human the per-face ``N × ∇y`` of a 5k-vertex scan is far from
  band-limited, so ``back`` is large there);
- ``flow``: for the rotation, ``exp(D) a`` against the coefficients of ``f ∘ R_1`` (a Gaussian bump,
  rotation by 1 rad);
- seconds to build ``D``.

Rows: a torus and a prolate spheroid about z (generated, several thousand vertices) with ``ẑ × p``;
the spheroid with ``∇z`` (neither divergence-free nor Killing: the contrast); a FAUST_r human
(tr_reg_000, unit area) with ``N × ∇y``, which circles the body along the level sets of the height.

The PNG shows a Gaussian bump advected (:func:`advect`, ``∂_t f + ⟨V, ∇f⟩ = 0``) at several times:
on the torus by the rotation, on the human by ``N × ∇y``.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from _results import FAUST_R, existing_data
from matplotlib import colormaps
from matplotlib.figure import Figure

from torchfmap.data.surfaces import spheroid, torus
from torchfmap.prepared import PreparedShape
from torchfmap.vectorfield import (
    advect,
    derivation_operator,
    face_field,
    flow,
    gradient_field,
    operator_to_field,
)
from torchfmap.viz import _draw_mesh, _save, _view_rotation


def rotation(points: np.ndarray) -> np.ndarray:
    return np.stack([-points[:, 1], points[:, 0], np.zeros(len(points))], -1)


def rotate_z(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def bump(points: np.ndarray, centre: np.ndarray, sigma: float) -> np.ndarray:
    return np.exp(-np.sum((points - centre) ** 2, axis=1) / (2 * sigma**2))


def measure(shape, basis, field, label: str, what: str, flow_bump: tuple | None = None) -> dict:
    t0 = time.perf_counter()
    D = derivation_operator(shape, basis, field)
    seconds = time.perf_counter() - t0
    L = torch.diag(basis.evals)
    az = basis.project(torch.as_tensor(shape.verts[:, 2]))
    V = face_field(shape, field)
    row = {"shape": label, "field": what, "n": shape.verts.shape[0], "k": basis.k,
               "comm": float((D @ L - L @ D).norm() / (D.norm() * L.norm())),
               "asym": float((D + D.T).norm() / D.norm()),
               "Dz": float((D @ az).norm() / (D.norm() * az.norm())),
               "back": float((operator_to_field(shape, basis, D) - V).norm() / V.norm()),
               "flow": float("nan"), "seconds": seconds}
    if flow_bump is not None:
        centre, sigma = flow_bump
        a = basis.project(torch.as_tensor(bump(shape.verts, centre, sigma)))
        ref = basis.project(torch.as_tensor(bump(rotate_z(shape.verts, 1.0), centre, sigma)))
        row["flow"] = float((flow(D, a, 1.0) - ref).norm() / ref.norm())
    return row


def panel_row(axes, shape, basis, field, f0: np.ndarray, times: list[float], R: np.ndarray, label: str,
              time_label) -> None:
    """One row of panels: ``f0`` advected to each time, drawn with the view rotation ``R``, coloured
    on the range of ``f0``."""
    cam = shape.verts @ R.T
    cam = cam - 0.5 * (cam.min(0) + cam.max(0))
    half = 0.55 * float(np.ptp(cam[:, :2], 0).max())
    values = advect(shape, basis, field, f0, torch.tensor(times, dtype=torch.float64)).numpy()  # [T, n]
    lo, hi = float(values[0].min()), float(values[0].max())
    cmap = colormaps["magma"]
    for ax, t, v in zip(axes, times, values):
        _draw_mesh(ax, cam, shape.faces, np.asarray(cmap(np.clip((v - lo) / (hi - lo), 0, 1)))[:, :3])
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"{label}, {time_label(t)}", fontsize=8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", type=int, default=100, help="eigenfunctions")
    ap.add_argument("--png", default="runs/bench/vectorfield.png")
    ap.add_argument("--data", default=str(FAUST_R))
    args = ap.parse_args()

    tor, sph = torus(), spheroid()
    tor_basis = PreparedShape(tor, normalize=False, clean=False).basis(args.k)
    sph_basis = PreparedShape(sph, normalize=False, clean=False).basis(args.k)
    tor_rotation, sph_rotation = (rotation(s.verts[s.faces].mean(1)) for s in (tor, sph))
    rows = [
        measure(tor, tor_basis, tor_rotation, "torus", "z x p", (np.array([1.0, 0, 0.3]), 0.5)),
        measure(sph, sph_basis, sph_rotation, "spheroid", "z x p", (np.array([1.0, 0, 0]), 0.5)),
        measure(sph, sph_basis, np.tile([0.0, 0.0, 1.0], (sph.faces.shape[0], 1)), "spheroid", "grad z"),
    ]
    human = None
    data = existing_data(args.data)
    if data is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # FAUST_r repairs
            human = PreparedShape.load(Path(data) / "off" / "tr_reg_000.off")
        human_basis = human.basis(args.k)
        human_field = gradient_field(human, human.verts[:, 1], rotated=True)
        rows.append(measure(human, human_basis, human_field, "tr_reg_000", "N x grad y"))

    print("| shape | field | n | k | comm | asym | Dz | back | flow(t=1) | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['shape']} | {r['field']} | {r['n']} | {r['k']} | {r['comm']:.2e} | {r['asym']:.2e} "
              f"| {r['Dz']:.2e} | {r['back']:.2e} | {r['flow']:.2e} | {r['seconds']:.3f} |")

    if args.png:
        times = [0.0, np.pi / 3, 2 * np.pi / 3, np.pi]
        n_rows = 2 if human is not None else 1
        fig = Figure(figsize=(3.0 * len(times), 3.1 * n_rows), dpi=110)
        axes = np.asarray(fig.subplots(n_rows, len(times))).reshape(n_rows, -1)
        # z up, seen from 57° above the equatorial plane
        tilt = np.array([[1.0, 0, 0], [0, np.cos(1.0), -np.sin(1.0)], [0, np.sin(1.0), np.cos(1.0)]])
        panel_row(axes[0], tor, tor_basis, tor_rotation,
                  bump(tor.verts, np.array([1.0, 0, 0.3]), 0.3), times, _view_rotation("y", 0.0) @ tilt, "torus, z x p",
                  lambda t: f"t = {t / np.pi:.2f}π")
        if human is not None:
            centre = human.verts[int(np.argmax(human.verts[:, 2] - 2 * np.abs(human.verts[:, 1] - 0.25)))]
            h_times = [0.0, 0.08, 0.16, 0.24]
            panel_row(axes[1], human, human_basis, human_field, bump(human.verts, centre, 0.06), h_times,
                      _view_rotation("y", 40.0), "tr_reg_000, N x grad y", lambda t: f"t = {t:.2f}")
        fig.suptitle(f"A Gaussian bump advected by exp(-t D_V) in {args.k} eigenfunctions", fontsize=10)
        fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.9, wspace=0.02, hspace=0.12)
        _save(fig, args.png, 110)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
