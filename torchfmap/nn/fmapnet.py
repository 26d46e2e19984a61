"""The learned method as one ``nn.Module``: a feature network, the regularised functional-map head
and the unsupervised loss (ULRSSM-style, Cao et al. 2023), without any training machinery.

Per pair (X, Y): the network gives features ``F_x``, ``F_y``; their spectral coefficients on the
first ``k`` eigenfunctions give the regularised maps ``C_xy`` ``[k, k]`` and ``C_yx`` in closed form
(:func:`~torchfmap.nn.functional.regularized_fmap_pair`); the loss is

    w_bij ‖C_yx C_xy − I‖² (both ways) + w_orth (‖C_xyᵀ C_xy − I‖² + ‖C_yxᵀ C_yx − I‖²)
    + w_lap ‖C Λ − Λ C‖² (both) + w_couple (‖C_xy − Φ_y⁺ Π_yx Φ_x‖² + ‖C_yx − Φ_x⁺ Π_xy Φ_y‖²)

with ``Π`` the soft point maps of the (cosine-similarity, temperature ``tau``) features, optionally
estimated on ``n_soft`` random vertices of each shape (mass rescaled to the total area), which
makes the coupling term ``O(n_soft²)`` instead of ``O(n²)``.

Inference loads it from a checkpoint with :meth:`FMapNet.from_checkpoint` (no Lightning import);
training wraps it in :class:`torchfmap.training.FMapModule`, which adds the optimiser and the
Lightning hooks and keeps the same parameter names, so the checkpoints are the same files.
"""
from __future__ import annotations

import inspect
import os
from typing import Any, Mapping

import torch

from ..classical import FEATURE_REFINE_WEIGHT
from ..features import input_channels
from ..operators import CLOUD_NEIGHBORS
from .functional import regularized_fmap, regularized_fmap_pair, soft_fmap, spectral_projection
from .losses import FMapLoss
from .networks import DiffusionNet, PointMLP

__all__ = ["FMapNet", "build_network"]


def build_network(network: str, in_channels: int, out_channels: int, width: int, n_blocks: int, dropout: bool,
                  n_layers: int) -> torch.nn.Module:
    """``"diffusionnet"`` (:class:`DiffusionNet`) or ``"mlp"`` (:class:`PointMLP`)."""
    if network == "diffusionnet":
        return DiffusionNet(in_channels, out_channels, width=width, n_blocks=n_blocks, dropout=dropout)
    if network in ("mlp", "pointmlp"):
        return PointMLP(in_channels, out_channels, width=width, n_layers=n_layers)
    raise ValueError(f"unknown network {network!r} (expected 'diffusionnet' or 'mlp')")


def elastic_view(side: Mapping[str, Any]) -> dict[str, Any]:
    """A side's elastic basis in the keys a basis is read from (``evecs``, ``evals``, ``mass``), so
    that the solves and soft maps of :class:`FMapNet` run in it unchanged."""
    return {"evecs": side["elastic_evecs"], "evals": side["elastic_evals"], "mass": side["mass"]}


def _full_precision(t: torch.Tensor):
    """Autocast off for the spectral heads. Mixed precision (``trainer.precision: bf16-mixed``)
    is meant for the network's matmuls; bf16 spectral coefficients (8 mantissa bits) would make the
    k × k regularised systems and the soft maps' n² logits inaccurate."""
    return torch.autocast(t.device.type, enabled=False)


class FMapNet(torch.nn.Module):
    """Feature network + regularised functional maps + unsupervised loss.

    Args:
        input: network input, ``"xyz"``, ``"wks"`` or ``"xyz+wks"`` (see
            :func:`torchfmap.features.network_side`). n_wks: WKS energies.
        k_eig: eigenpairs the network diffuses with (and the data must provide).
        network: ``"diffusionnet"`` or ``"mlp"``; width, n_blocks, dropout (DiffusionNet),
            n_layers (MLP), out_channels: feature size.
        k: size of the functional maps (first ``k`` eigenfunctions, ``k ≤ k_eig``).
        lam, mask: regularisation weight and mask of the closed-form map.
        w_bij, w_orth, w_lap, w_couple: loss weights (0 skips a term); lap_mask: the form of the
            Laplacian term, ``"difference"`` (``‖CΛ − ΛC‖²``) or ``"resolvent"`` (dimensionless).
        tau: temperature of the soft maps; n_soft: vertices sampled per shape for the coupling
            term (``None``/0: all); soft_chunk: rows per chunk of the soft map.
        w_partial_orth: weight of :func:`~torchfmap.nn.losses.partial_orthogonality_loss` on pairs
            whose ``y`` is a part of ``x`` (``y["partial"]``, learned partial matching), whose loss
            is that term and the coupling alone.
        up_axis: the data's up axis (``"x"``, ``"y"``, ``"z"``): the axis about which test-time
            orientation search turns xyz input (:func:`torchfmap.match`, ``rotations``).
        shapes: what the model was trained on, ``"mesh"`` or ``"pointcloud"`` (``data.shapes_as``):
            :func:`torchfmap.match` repairs a mesh model's maps between point clouds by geodesic
            trilateration, which spoils a point-cloud model's.
        cloud_neighbors: the neighbours per point of the point-cloud Laplacian in training
            (``data.cloud_neighbors``); :func:`torchfmap.match` prepares point clouds the same way
            for this model.
        cloud_contacts: whether those Laplacians had their contacts cut (``data.cloud_contacts``,
            :func:`torchfmap.contacts.cut_contacts`); :func:`torchfmap.match` does the same.
        w_refine, n_refine: weight of the refinement term (0: off), which pulls ``C_xy`` and
            ``C_yx`` towards the maps the matcher's default refinement makes of them with features
            (:meth:`refined_fmaps`, on ``n_refine`` random vertices per shape).
        refine_with: whose features those are: ``"own"`` (the network's: self-refinement) or
            ``"teacher"`` (the sides' ``teacher`` features, another model's of the same points,
            ``data.teacher``: distillation; pairs without them skip the term).
        refine_weight: the features' weight in that refinement, relative to the spectral
            coordinates' (:func:`~torchfmap.fmap.feature_refine`).
        k_elastic, w_elastic: a hybrid model (Bastian et al. 2024) when ``k_elastic > 0``: a second
            map ``[k_elastic, k_elastic]`` of the same features in the elastic basis
            (:func:`~torchfmap.bases.elastic_basis`, the sides' ``elastic_evecs``/``elastic_evals``),
            trained by the same loss at weight ``w_elastic``, and the point map read from both
            maps' embeddings (:meth:`pointmap`); pairs whose sides lack the elastic basis (point
            clouds) use the Laplacian map alone (:meth:`hybrid`).
    """

    def __init__(self, input: str = "xyz", n_wks: int = 128, k_eig: int = 128, network: str = "diffusionnet",
                 width: int = 128, n_blocks: int = 4, out_channels: int = 256, dropout: bool = False, n_layers: int = 3,
                 k: int = 50, lam: float = 1e-3, mask: str = "resolvent", w_bij: float = 1.0, w_orth: float = 1.0,
                 w_lap: float = 0.0, w_couple: float = 1.0, tau: float = 0.07, n_soft: int | None = None,
                 soft_chunk: int = 2048, up_axis: str = "z", lap_mask: str = "difference",
                 w_partial_orth: float = 1.0, shapes: str = "mesh", cloud_neighbors: int = CLOUD_NEIGHBORS,
                 cloud_contacts: bool = False, w_refine: float = 0.0, n_refine: int = 1000, refine_with: str = "own",
                 refine_weight: float = FEATURE_REFINE_WEIGHT, k_elastic: int = 0, w_elastic: float = 1.0) -> None:
        super().__init__()
        if refine_with not in ("own", "teacher"):
            raise ValueError(f"unknown refine_with {refine_with!r} (expected 'own' or 'teacher')")
        if k > k_eig:
            raise ValueError(f"k={k} functional-map size exceeds k_eig={k_eig} eigenpairs")
        if shapes not in ("mesh", "pointcloud"):
            raise ValueError(f"unknown shapes {shapes!r} (expected 'mesh' or 'pointcloud')")
        self.config = dict(input=input, n_wks=int(n_wks), k_eig=int(k_eig), k=int(k), lam=float(lam), mask=mask,
                           tau=float(tau), n_soft=n_soft, soft_chunk=int(soft_chunk), up_axis=up_axis, shapes=shapes,
                           cloud_neighbors=int(cloud_neighbors), cloud_contacts=bool(cloud_contacts),
                           n_refine=int(n_refine), refine_with=refine_with, refine_weight=float(refine_weight),
                           k_elastic=int(k_elastic), w_elastic=float(w_elastic))
        self.net = build_network(network, input_channels(input, n_wks), out_channels, width, n_blocks, dropout, n_layers)
        if lap_mask not in ("difference", "resolvent"):
            raise ValueError(f"unknown lap_mask {lap_mask!r} (expected 'difference' or 'resolvent')")
        self.loss_fn = FMapLoss(w_bij=w_bij, w_orth=w_orth, w_lap=w_lap, w_couple=w_couple, lap_mask=lap_mask,
                                w_partial_orth=w_partial_orth, w_refine=w_refine)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> "FMapNet":
        """The model of a checkpoint written by ``train.py`` (Lightning's format), in eval mode.
        Only tensors and plain values are read (``weights_only``): no code from the file runs."""
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
        known = set(inspect.signature(cls.__init__).parameters) - {"self"}
        model = cls(**{k: v for k, v in dict(ckpt["hyper_parameters"]).items() if k in known})
        model.load_state_dict(ckpt["state_dict"])
        return model.eval()

    # ----------------------------------------------------------------------------- forward parts
    def features(self, side: Mapping[str, Any]) -> torch.Tensor:
        """Per-vertex features ``[1, n, out_channels]`` of one batched side."""
        return self.net(side["feat"], side["mass"], side["evals"], side["evecs"], side["gradX"], side["gradY"])

    def forward(self, side: Mapping[str, Any]) -> torch.Tensor:
        return self.features(side)

    def fmaps(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping, k: int | None = None,
              both: bool = True):
        """``(C_xy, C_yx)`` ``[1, k, k]`` (or ``C_xy`` alone with ``both=False``) from features."""
        cfg = self.config
        k = cfg["k"] if k is None else k
        with _full_precision(feat_x):
            feat_x, feat_y = feat_x.to(x["evecs"].dtype), feat_y.to(y["evecs"].dtype)
            cx = spectral_projection(feat_x, x["evecs"][..., :k], x["mass"])
            cy = spectral_projection(feat_y, y["evecs"][..., :k], y["mass"])
            ex, ey = x["evals"][..., :k], y["evals"][..., :k]
            if both:
                return regularized_fmap_pair(cx, cy, ex, ey, cfg["lam"], cfg["mask"])
            return regularized_fmap(cx, cy, ex, ey, cfg["lam"], cfg["mask"])

    def _subsample(self, n: int, device: torch.device, m: int | None = None) -> torch.Tensor | None:
        m = self.config["n_soft"] if m is None else m
        if not m or m >= n:
            return None
        return torch.randperm(n, device=device)[: int(m)]

    def soft_fmaps(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping, k: int | None = None,
                   both: bool = True):
        """``(Φ_y⁺ Π_yx Φ_x, Φ_x⁺ Π_xy Φ_y)`` ``[1, k, k]`` (the first alone with ``both=False``), on
        ``n_soft`` sampled vertices per shape if set."""
        cfg = self.config
        k = cfg["k"] if k is None else k
        sides = []
        for feat, s in ((feat_x, x), (feat_y, y)):
            idx = self._subsample(feat.shape[-2], feat.device)
            ev, m = s["evecs"][..., :k], s["mass"]
            if idx is not None:
                total = m.sum(-1, keepdim=True)
                feat, ev, m = feat[:, idx], ev[:, idx], m[:, idx]
                m = m * (total / m.sum(-1, keepdim=True))  # the sample stands for the whole surface
            sides.append((feat, ev, m))
        (fx, ex, mx), (fy, ey, my) = sides
        with _full_precision(fx):
            fx, fy = fx.to(ex.dtype), fy.to(ey.dtype)
            C_soft_xy = soft_fmap(fy, fx, ex, ey, my, cfg["tau"], chunk=cfg["soft_chunk"])
            if not both:
                return C_soft_xy
            C_soft_yx = soft_fmap(fx, fy, ey, ex, mx, cfg["tau"], chunk=cfg["soft_chunk"])
        return C_soft_xy, C_soft_yx

    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The unsupervised loss of one pair ``{"x": side, "y": side}`` and its terms."""
        x, y = batch["x"], batch["y"]
        fx, fy = self.features(x), self.features(y)
        if y.get("partial"):
            return self._partial_loss(fx, fy, x, y)
        C_xy, C_yx = self.fmaps(fx, fy, x, y)
        soft = (None, None)
        if self.loss_fn.weights["couple"]:
            soft = self.soft_fmaps(fx, fy, x, y)
        refined = (None, None)
        guide = (fx, fy) if self.config["refine_with"] == "own" else (x.get("teacher"), y.get("teacher"))
        if self.loss_fn.weights["refine"] and guide[0] is not None and guide[1] is not None:
            refined = self.refined_fmaps(*guide, x, y, C_xy, C_yx)
        k = self.config["k"]
        total, terms = self.loss_fn(C_xy, C_yx, x["evals"][..., :k], y["evals"][..., :k], *soft, *refined)
        if self.hybrid(x, y):
            ex, ey = elastic_view(x), elastic_view(y)
            ke = self.config["k_elastic"]
            E_xy, E_yx = self.fmaps(fx, fy, ex, ey, k=ke)
            soft = self.soft_fmaps(fx, fy, ex, ey, k=ke) if self.loss_fn.weights["couple"] else soft
            total_e, terms_e = self.loss_fn(E_xy, E_yx, ex["evals"], ey["evals"], *soft)
            total = total + self.config["w_elastic"] * total_e
            terms.update({f"elastic_{name}": v for name, v in terms_e.items()})
        return total, terms

    def hybrid(self, x: Mapping, y: Mapping) -> bool:
        """Whether the pair is read as a hybrid model reads it: ``k_elastic > 0`` and both sides
        carry the elastic basis (a point cloud, which has no shell, does not: there the model is its
        Laplacian map alone, in the loss and in the point map)."""
        return bool(self.config["k_elastic"]) and "elastic_evecs" in x and "elastic_evecs" in y

    def pointmap(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping,
                 C_xy: torch.Tensor | None = None) -> torch.Tensor:
        """The network's point map ``p2p_yx`` ``[n_y]`` (each vertex of Y to one of X) from features
        ``[1, n, d]``: the adjoint conversion of ``C_xy`` (solved here unless given, ``[k, k]``), and
        for a hybrid model of its elastic map beside it
        (:func:`~torchfmap.fmap.convert.adjoint_blocks_to_pointmap`) where both sides carry the
        elastic basis (:meth:`hybrid`)."""
        from ..fmap.convert import adjoint_blocks_to_pointmap

        if C_xy is None:
            C_xy = self.fmaps(feat_x, feat_y, x, y, both=False)[0]
        k = C_xy.shape[-1]
        blocks = [(C_xy, x["evecs"][0, :, :k], y["evecs"][0, :, :k])]
        if self.hybrid(x, y):
            ex, ey = elastic_view(x), elastic_view(y)
            E_xy = self.fmaps(feat_x, feat_y, ex, ey, k=self.config["k_elastic"], both=False)[0]
            blocks.append((E_xy.to(C_xy.dtype), ex["evecs"][0].to(C_xy.dtype), ey["evecs"][0].to(C_xy.dtype)))
        return adjoint_blocks_to_pointmap(blocks)

    @torch.no_grad()
    def refined_fmaps(self, feat_x: torch.Tensor, feat_y: torch.Tensor, x: Mapping, y: Mapping, C_xy: torch.Tensor,
                      C_yx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(C_xy, C_yx)`` ``[B, k, k]`` refined with the features ``feat_x`` ``[B, n_x, d]``, ``feat_y``
        ``[B, n_y, d]`` (:func:`~torchfmap.fmap.feature_refine`, the matcher's default for a model, at
        weight ``refine_weight``), on ``n_refine`` random vertices per shape (least-squares
        projection there): the targets of the refinement term, without gradient."""
        from ..fmap.refine import feature_refine

        k = C_xy.shape[-1]
        out = []
        for b in range(C_xy.shape[0]):
            sides = []
            for feat, s in ((feat_x, x), (feat_y, y)):
                idx = self._subsample(feat.shape[-2], feat.device, self.config["n_refine"])
                ev, f = s["evecs"][b, :, :k], feat[b].to(s["evecs"].dtype)
                sides.append((ev, f) if idx is None else (ev[idx], f[idx]))
            (ex, fx), (ey, fy) = sides
            w = self.config["refine_weight"]
            out.append((feature_refine(C_xy[b].detach(), ex, ey, None, fx, fy, weight=w)[0],
                        feature_refine(C_yx[b].detach(), ey, ex, None, fy, fx, weight=w)[0]))
        return torch.stack([c for c, _ in out]), torch.stack([c for _, c in out])

    def _partial_loss(self, fx: torch.Tensor, fy: torch.Tensor, x: Mapping, y: Mapping):
        """The loss of a part ``y`` of a full ``x``: ``C_xy`` (full → part functions), its rank from
        the area ratio (the part is prepared at its full shape's scale), and the part → full soft map."""
        from ..fmap.partial import estimate_rank

        if self.config["k_elastic"]:
            raise ValueError("a hybrid model (k_elastic > 0) has no partial loss: the elastic basis of a part is "
                             "not a restriction of its full shape's")
        if x.get("partial"):
            raise ValueError(f"partial pairs put the part second: {x.get('name')!r} is a part")
        k = self.config["k"]
        C_xy = self.fmaps(fx, fy, x, y, both=False)
        ratio = float(y["mass"].sum() / x["mass"].sum())
        rank = estimate_rank(y["evals"][0, :k], x["evals"][0, :k], ratio)
        soft = self.soft_fmaps(fx, fy, x, y, both=False) if self.loss_fn.weights["couple"] else None
        return self.loss_fn.partial(C_xy, rank, soft)
