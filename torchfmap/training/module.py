"""Unsupervised deep functional maps (ULRSSM-style, Cao et al. 2023) as a ``LightningModule``:
:class:`~torchfmap.nn.FMapNet` (network, functional-map head, loss) with the optimiser, the
training and validation steps.

Validation: the network's point map (:meth:`~torchfmap.nn.FMapNet.pointmap`: the adjoint conversion
of ``C_xy``, beside the elastic map's for a hybrid model; ``p2p_yx``: each vertex of Y to a vertex
of X) and its mean geodesic error on X
(:func:`~torchfmap.eval.evaluate_pairs`, heat-method distances for speed), logged ×100 as ``val/geo_err``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import lightning as L
import numpy as np
import torch

from ..classical import FEATURE_REFINE_WEIGHT
from ..eval import GeodesicDistances, evaluate_pairs
from ..nn.fmapnet import FMapNet
from ..operators import CLOUD_NEIGHBORS
from ..shape import Shape

__all__ = ["FMapModule"]


class FMapModule(FMapNet, L.LightningModule):
    """:class:`~torchfmap.nn.FMapNet` trained by Lightning (its parameter names unchanged, so a
    checkpoint loads as either).

    Args:
        input, n_wks, k_eig, network, width, n_blocks, out_channels, dropout, n_layers, k, lam,
            mask, w_bij, w_orth, w_lap, w_couple, tau, n_soft, soft_chunk, up_axis, lap_mask,
            w_partial_orth, shapes, cloud_neighbors, cloud_contacts, w_refine, n_refine, refine_with,
            refine_weight, k_elastic, w_elastic: the model
            (see :class:`~torchfmap.nn.FMapNet`).
        lr, weight_decay: Adam; scheduler: ``"cosine"`` (to ``lr · lr_min_factor`` at the last
            step), ``"step"`` (× ``gamma`` every ``step_size`` steps) or ``"none"``.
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
        lap_mask: str = "difference",
        w_partial_orth: float = 1.0,
        shapes: str = "mesh",
        cloud_neighbors: int = CLOUD_NEIGHBORS,
        cloud_contacts: bool = False,
        w_refine: float = 0.0,
        n_refine: int = 1000,
        refine_with: str = "own",
        refine_weight: float = FEATURE_REFINE_WEIGHT,
        k_elastic: int = 0,
        w_elastic: float = 1.0,
    ) -> None:
        if scheduler not in ("cosine", "step", "none", None):
            raise ValueError(f"unknown scheduler {scheduler!r} (expected 'cosine', 'step' or 'none')")
        super().__init__(input=input, n_wks=n_wks, k_eig=k_eig, network=network, width=width, n_blocks=n_blocks,
                         out_channels=out_channels, dropout=dropout, n_layers=n_layers, k=k, lam=lam, mask=mask,
                         w_bij=w_bij, w_orth=w_orth, w_lap=w_lap, w_couple=w_couple, tau=tau, n_soft=n_soft,
                         soft_chunk=soft_chunk, up_axis=up_axis, lap_mask=lap_mask,
                         w_partial_orth=w_partial_orth, shapes=shapes, cloud_neighbors=cloud_neighbors,
                         cloud_contacts=cloud_contacts, w_refine=w_refine, n_refine=n_refine,
                         refine_with=refine_with, refine_weight=refine_weight, k_elastic=k_elastic,
                         w_elastic=w_elastic)
        self.save_hyperparameters()
        self._geodesics: dict[str, GeodesicDistances] = {}
        self.n_skipped = 0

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
    def _geodesics_of(self, side: Mapping[str, Any]) -> GeodesicDistances:
        name = side["name"]
        geo = self._geodesics.get(name)
        if geo is None:
            verts = side["verts"][0].detach().cpu().double().numpy()
            # The heat method, rows kept: an untrained network's maps send predictions everywhere,
            # which costs whole exact rows (100 s a pair on a 3k-vertex body, 4 s by heat). It
            # reads about 10 % low: final figures come from `torchfmap eval` (exact).
            faces = None if side["faces"] is None else side["faces"].cpu().numpy()  # None: a point cloud
            geo = GeodesicDistances(Shape(verts, faces, name=name), method="heat", memo=True)
            self._geodesics[name] = geo
        return geo

    def batch_pointmap(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """``p2p_yx`` ``[n_y]`` (each vertex of Y to a vertex of X): the network's point map of a pair
        (:meth:`~torchfmap.nn.FMapNet.pointmap`)."""
        x, y = batch["x"], batch["y"]
        return self.pointmap(self.features(x), self.features(y), x, y)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int):
        x, y = batch["x"], batch["y"]
        p2p_yx = self.batch_pointmap(batch).cpu().numpy()
        geo = self._geodesics_of(x)
        cy, cx = y["corr"].cpu().numpy(), x["corr"].cpu().numpy()
        keep = cy >= 0  # a part's ground truth marks the rows whose vertex was removed with -1
        err = evaluate_pairs({x["name"]: (None, geo)}, [(x["name"], p2p_yx, cy[keep], cx[keep])])[0]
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
