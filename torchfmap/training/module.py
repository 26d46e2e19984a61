"""Unsupervised deep functional maps (ULRSSM-style, Cao et al. 2023) as a ``LightningModule``.

Per step, for a pair (X, Y): a feature network (DiffusionNet or a per-vertex MLP) gives features
``F_x``, ``F_y``; their spectral coefficients on the first ``k`` eigenfunctions give the
regularised functional maps ``C_xy`` ``[k, k]`` and ``C_yx`` in closed form
(:func:`~torchfmap.nn.functional.regularized_fmap_pair`); the loss is

    w_bij ‖C_yx C_xy − I‖² (both ways) + w_orth (‖C_xyᵀ C_xy − I‖² + ‖C_yxᵀ C_yx − I‖²)
    + w_lap ‖C Λ − Λ C‖² (both) + w_couple (‖C_xy − Φ_y⁺ Π_yx Φ_x‖² + ‖C_yx − Φ_x⁺ Π_xy Φ_y‖²)

with ``Π`` the soft point maps of the (cosine-similarity, temperature ``tau``) features, optionally
estimated on ``n_soft`` random vertices of each shape (mass rescaled to the total area), which
makes the coupling term ``O(n_soft²)`` instead of ``O(n²)``.

Validation: the point map of ``C_xy`` (:func:`~torchfmap.fmap.convert.adjoint_fmap_to_pointmap`,
``p2p_yx``: each vertex of Y to a vertex of X) and its mean geodesic error on X
(:func:`~torchfmap.eval.evaluate_pairs`), logged ×100 as ``val/geo_err``.
"""
from __future__ import annotations

import copy
import math
from typing import Any, Mapping

import lightning as L
import numpy as np
import torch

from ..eval import GeodesicDistances, evaluate_pairs
from ..fmap.convert import adjoint_fmap_to_pointmap
from ..nn.functional import regularized_fmap, regularized_fmap_pair, soft_fmap, spectral_projection
from ..nn.losses import FMapLoss
from ..nn.networks import DiffusionNet, PointMLP
from ..shape import Shape
from .datamodule import input_channels

__all__ = ["FMapModule", "build_network", "CachedGeodesics"]


def build_network(network: str, in_channels: int, out_channels: int, width: int, n_blocks: int, dropout: bool, n_layers: int) -> torch.nn.Module:
    """``"diffusionnet"`` (:class:`DiffusionNet`) or ``"mlp"`` (:class:`PointMLP`)."""
    if network == "diffusionnet":
        return DiffusionNet(in_channels, out_channels, width=width, n_blocks=n_blocks, dropout=dropout)
    if network in ("mlp", "pointmlp"):
        return PointMLP(in_channels, out_channels, width=width, n_layers=n_layers)
    raise ValueError(f"unknown network {network!r} (expected 'diffusionnet' or 'mlp')")


class CachedGeodesics:
    """:class:`~torchfmap.eval.GeodesicDistances` that keeps every distance row it computed
    (float32), so repeated validations on the same target cost one heat solve per vertex once."""

    def __init__(self, shape: Shape) -> None:
        self._geo = GeodesicDistances(shape)
        self.sqrt_area = self._geo.sqrt_area
        self._rows: dict[int, np.ndarray] = {}

    def from_source(self, v: int) -> np.ndarray:
        row = self._rows.get(int(v))
        if row is None:
            row = self._geo.from_source(int(v)).astype(np.float32)
            self._rows[int(v)] = row
        return row


def _full_precision(t: torch.Tensor):
    """Autocast off for the spectral heads. Mixed precision (``trainer.precision: bf16-mixed``)
    is meant for the network's matmuls; bf16 spectral coefficients (8 mantissa bits) would make the
    k × k regularised systems and the soft maps' n² logits inaccurate."""
    return torch.autocast(t.device.type, enabled=False)


class FMapModule(L.LightningModule):
    """Feature network + regularised functional maps + unsupervised losses.

    Args:
        input: network input, ``"xyz"``, ``"wks"`` or ``"xyz+wks"`` (features are built by the
            data module; stored here so a checkpoint knows what to feed it). n_wks: WKS energies.
        k_eig: eigenpairs the network diffuses with (and the data must provide).
        network: ``"diffusionnet"`` or ``"mlp"``; width, n_blocks, dropout (DiffusionNet),
            n_layers (MLP), out_channels: feature size.
        k: size of the functional maps (first ``k`` eigenfunctions, ``k ≤ k_eig``).
        lam, mask: regularisation weight and mask of the closed-form map.
        w_bij, w_orth, w_lap, w_couple: loss weights (0 skips a term).
        tau: temperature of the soft maps; n_soft: vertices sampled per shape for the coupling
            term (``None``/0: all); soft_chunk: rows per chunk of the soft map.
        lr, weight_decay: Adam; scheduler: ``"cosine"`` (to ``lr · lr_min_factor`` at the last
            step), ``"step"`` (× ``gamma`` every ``step_size`` steps) or ``"none"``.
        up_axis: the data's up axis (``"x"``, ``"y"``, ``"z"``), recorded for inference.
    """

    def __init__(
        self,
        input: str = "xyz",
        n_wks: int = 128,
        k_eig: int = 128,
        network: str = "diffusionnet",
        width: int = 128,
        n_blocks: int = 4,
        out_channels: int = 256,
        dropout: bool = False,
        n_layers: int = 3,
        k: int = 50,
        lam: float = 1e-3,
        mask: str = "resolvent",
        w_bij: float = 1.0,
        w_orth: float = 1.0,
        w_lap: float = 0.0,
        w_couple: float = 1.0,
        tau: float = 0.07,
        n_soft: int | None = None,
        soft_chunk: int = 2048,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        scheduler: str = "cosine",
        lr_min_factor: float = 0.01,
        step_size: int = 1000,
        gamma: float = 0.5,
        up_axis: str = "z",
    ) -> None:
        super().__init__()
        if k > k_eig:
            raise ValueError(f"k={k} functional-map size exceeds k_eig={k_eig} eigenpairs")
        if scheduler not in ("cosine", "step", "none", None):
            raise ValueError(f"unknown scheduler {scheduler!r} (expected 'cosine', 'step' or 'none')")
        self.save_hyperparameters()
        self.net = build_network(network, input_channels(input, n_wks), out_channels, width, n_blocks, dropout, n_layers)
        self.loss_fn = FMapLoss(w_bij=w_bij, w_orth=w_orth, w_lap=w_lap, w_couple=w_couple)
        self._geodesics: dict[str, CachedGeodesics] = {}
        self.n_skipped = 0

    # ------------------------------------------------------------------------- forward parts
    def features(self, side: Mapping[str, Any]) -> torch.Tensor:
        """Per-vertex features ``[1, n, out_channels]`` of one batched side (see the data module)."""
        return self.net(side["feat"], side["mass"], side["evals"], side["evecs"], side["gradX"], side["gradY"])

    def forward(self, side: Mapping[str, Any]) -> torch.Tensor:
        return self.features(side)

    def fmaps(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping, k: int | None = None, both: bool = True):
        """``(C_xy, C_yx)`` ``[1, k, k]`` (or ``C_xy`` alone with ``both=False``) from features."""
        k = self.hparams.k if k is None else k
        with _full_precision(feat_x):
            feat_x, feat_y = feat_x.to(x["evecs"].dtype), feat_y.to(y["evecs"].dtype)
            cx = spectral_projection(feat_x, x["evecs"][..., :k], x["mass"])
            cy = spectral_projection(feat_y, y["evecs"][..., :k], y["mass"])
            ex, ey = x["evals"][..., :k], y["evals"][..., :k]
            if both:
                return regularized_fmap_pair(cx, cy, ex, ey, self.hparams.lam, self.hparams.mask)
            return regularized_fmap(cx, cy, ex, ey, self.hparams.lam, self.hparams.mask)

    def _subsample(self, n: int) -> torch.Tensor | None:
        m = self.hparams.n_soft
        if not m or m >= n:
            return None
        return torch.randperm(n, device=self.device)[: int(m)]

    def soft_fmaps(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping, k: int | None = None):
        """``(Φ_y⁺ Π_yx Φ_x, Φ_x⁺ Π_xy Φ_y)`` ``[1, k, k]``, on ``n_soft`` sampled vertices per shape if set."""
        k = self.hparams.k if k is None else k
        tau, chunk = self.hparams.tau, self.hparams.soft_chunk
        sides = []
        for feat, s in ((feat_x, x), (feat_y, y)):
            idx = self._subsample(feat.shape[-2])
            ev, m = s["evecs"][..., :k], s["mass"]
            if idx is not None:
                total = m.sum(-1, keepdim=True)
                feat, ev, m = feat[:, idx], ev[:, idx], m[:, idx]
                m = m * (total / m.sum(-1, keepdim=True))  # the sample stands for the whole surface
            sides.append((feat, ev, m))
        (fx, ex, mx), (fy, ey, my) = sides
        with _full_precision(fx):
            fx, fy = fx.to(ex.dtype), fy.to(ey.dtype)
            C_soft_xy = soft_fmap(fy, fx, ex, ey, my, tau, chunk=chunk)
            C_soft_yx = soft_fmap(fx, fy, ey, ex, mx, tau, chunk=chunk)
        return C_soft_xy, C_soft_yx

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The unsupervised loss of one pair and its terms."""
        x, y = batch["x"], batch["y"]
        fx, fy = self.features(x), self.features(y)
        C_xy, C_yx = self.fmaps(fx, fy, x, y)
        soft = (None, None)
        if self.hparams.w_couple:
            soft = self.soft_fmaps(fx, fy, x, y)
        k = self.hparams.k
        return self.loss_fn(C_xy, C_yx, x["evals"][..., :k], y["evals"][..., :k], *soft)

    # ------------------------------------------------------------------------------ training
    def training_step(self, batch: Mapping[str, Any], batch_idx: int):
        try:
            loss, terms = self.compute_loss(batch)
        except torch.linalg.LinAlgError:
            loss, terms = torch.tensor(float("nan"), device=self.device), {}
        if not torch.isfinite(loss):
            self.n_skipped += 1
            if self._trainer is not None:
                self.log("train/skipped", float(self.n_skipped), on_step=True, batch_size=1)
            print(f"[step {self.global_step}] non-finite loss on pair {batch['x']['name']} / {batch['y']['name']}: step skipped")
            if self._trainer is not None and self._trainer.world_size > 1:
                # Every rank must run backward for the gradient all-reduce: a zero loss on the parameters.
                return sum(p.sum() * 0.0 for p in self.parameters())
            return None
        self.log("train/loss", loss, on_step=True, prog_bar=True, batch_size=1)
        for name, val in terms.items():
            self.log(f"train/{name}", val, on_step=True, batch_size=1)
        return loss

    # ---------------------------------------------------------------------------- validation
    def _geodesics_of(self, side: Mapping[str, Any]) -> CachedGeodesics:
        name = side["name"]
        geo = self._geodesics.get(name)
        if geo is None:
            verts = side["verts"][0].detach().cpu().double().numpy()
            geo = CachedGeodesics(Shape(verts, side["faces"].cpu().numpy(), name=name))
            self._geodesics[name] = geo
        return geo

    def pointmap(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """``p2p_yx`` ``[n_y]`` (each vertex of Y to a vertex of X) from the network's ``C_xy``."""
        x, y = batch["x"], batch["y"]
        fx, fy = self.features(x), self.features(y)
        C_xy = self.fmaps(fx, fy, x, y, both=False)[0]
        k = C_xy.shape[-1]
        return adjoint_fmap_to_pointmap(C_xy, x["evecs"][0, :, :k], y["evecs"][0, :, :k])

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int):
        x, y = batch["x"], batch["y"]
        p2p_yx = self.pointmap(batch).cpu().numpy()
        geo = self._geodesics_of(x)
        err = evaluate_pairs({x["name"]: (None, geo)}, [(x["name"], p2p_yx, y["corr"].cpu().numpy(), x["corr"].cpu().numpy())])[0]
        value = 100.0 * float(np.mean(err))
        self.log("val/geo_err", value, on_step=False, on_epoch=True, prog_bar=True, batch_size=1, sync_dist=True)
        return value

    # ----------------------------------------------------------------------------- optimiser
    def configure_optimizers(self):
        hp = self.hparams
        opt = torch.optim.Adam(self.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)
        if hp.scheduler in (None, "none"):
            return opt
        if hp.scheduler == "step":
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=hp.step_size, gamma=hp.gamma)
        else:
            trainer = self._trainer
            total = trainer.max_steps if trainer is not None and trainer.max_steps and trainer.max_steps > 0 else 10_000
            floor = float(hp.lr_min_factor)

            def cosine(step: int) -> float:
                t = min(step, total) / max(total, 1)
                return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))

            sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ------------------------------------------------------------------------------ utilities
    def copy_network(self) -> torch.nn.Module:
        """A deep copy of the feature network (for per-pair fine-tuning)."""
        return copy.deepcopy(self.net)
