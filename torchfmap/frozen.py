"""Trained models frozen into numpy arrays: a checkpoint's feature network and map head, run
without torch.

    model = load_frozen("pretrained")                     # None if the checkpoint needs torch
    side_x, side_y = (network_arrays(s, model.config) for s in (X, Y))
    C_xy = model.fmap(model.features(side_x), model.features(side_y), side_x, side_y)   # [k, k]

Why: a fresh ``torchfmap match --model pretrained`` on a 2-core machine spent 1–2.5 s importing
torch, more than the whole classical command. Inference alone is a few dense products per block,
so the matcher (:func:`torchfmap.match`) runs checkpoints this way when nothing it was asked for
needs torch (fine-tuning, orientation searches, partial shapes, GPUs stay on the torch path).
Computed in float32 like :class:`~torchfmap.nn.FMapNet` on the CPU; ``tests/test_frozen.py``
holds the two to each other.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from .checkpoints import UnreadableCheckpoint, checkpoint_path, read_checkpoint
from .classical import nearest, regularized_fmap
from .defaults import INPUTS
from .operators import CLOUD_NEIGHBORS

__all__ = ["FrozenModel", "load_frozen", "network_arrays"]

#: ``LearnedTimeDiffusion``'s floor on the diffusion times (applied at each torch forward).
_MIN_TIME = 1e-8
#: What a frozen model reads from its checkpoint's hyper-parameters, with ``FMapNet``'s defaults for
#: what older checkpoints leave out (a test holds the two to each other).
CONFIG_DEFAULTS: dict[str, Any] = dict(input="xyz", n_wks=128, k_eig=128, k=50, lam=1e-3, mask="resolvent", tau=0.07,
                                       up_axis="z", shapes="mesh", cloud_neighbors=CLOUD_NEIGHBORS,
                                       cloud_contacts=False, k_elastic=0)


@dataclass
class FrozenModel:
    """A trained :class:`~torchfmap.nn.FMapNet` as arrays, for inference only.

    Attributes:
        path: the checkpoint it was read from (:func:`~torchfmap.load_model` reads it for torch).
        config: as ``FMapNet.config`` (``input``, ``n_wks``, ``k_eig``, ``k``, ``lam``, ``mask``,
            ``up_axis``, ``shapes``, ``cloud_neighbors``, ...).
        network: ``"diffusionnet"`` or ``"mlp"``.
        params: the feature network's weights (float32 as trained), named as in the checkpoint
            less ``net.``.
    """

    path: Path
    config: dict[str, Any]
    network: str
    params: dict[str, np.ndarray]
    _plan: dict[str, Any] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> "FrozenModel":
        """The model of a ``train.py`` checkpoint.

        Raises:
            UnreadableCheckpoint: the file holds more than tensors and plain values, or a network
                or input this module does not run (the torch path does).
        """
        path = Path(path)
        ckpt = read_checkpoint(path)
        hp = dict(ckpt.get("hyper_parameters") or {})
        network = hp.get("network", "diffusionnet")
        network = "mlp" if network == "pointmlp" else network
        if network not in ("diffusionnet", "mlp") or hp.get("input", CONFIG_DEFAULTS["input"]) not in INPUTS:
            raise UnreadableCheckpoint(f"{path}: network {network!r} with input {hp.get('input')!r} runs on torch only")
        params = {k[len("net."):]: np.asarray(v) for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
        config = {name: type(default)(hp.get(name, default)) for name, default in CONFIG_DEFAULTS.items()}
        return cls(path, config, network, params)

    def _linears(self, prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(weightᵀ, bias)`` of the linear layers of the ``nn.Sequential`` at ``prefix``, in order
        (their indices skip the activations and dropouts between them)."""
        pattern = re.compile(rf"{re.escape(prefix)}\.(\d+)\.weight$")
        idx = sorted(int(m.group(1)) for m in map(pattern.match, self.params) if m)
        return [(np.ascontiguousarray(self.params[f"{prefix}.{i}.weight"].T), self.params[f"{prefix}.{i}.bias"])
                for i in idx]

    def _layers(self) -> dict[str, Any]:
        """The weights arranged for the forward once: transposed linear layers, clamped diffusion
        times, and each block's gradient-feature map as one ``[2C, 2C]`` real matrix."""
        if self._plan is None:
            p = self._plan = {}
            if self.network == "mlp":
                p["mlp"] = self._linears("net")
            else:
                w = self.params
                p["first"] = (np.ascontiguousarray(w["first_lin.weight"].T), w["first_lin.bias"])
                p["last"] = (np.ascontiguousarray(w["last_lin.weight"].T), w["last_lin.bias"])
                p["blocks"] = []
                for b in range(len({k.split(".")[1] for k in w if k.startswith("blocks.")})):
                    pre = f"blocks.{b}"
                    grad = None
                    if f"{pre}.gradient_features.A_re.weight" in w:
                        # [gx, gy] @ [[A_reᵀ, A_imᵀ], [−A_imᵀ, A_reᵀ]] = [Re(A g), Im(A g)] for g = gx + i gy
                        re_ = w[f"{pre}.gradient_features.A_re.weight"].T
                        im_ = w[f"{pre}.gradient_features.A_im.weight"].T
                        grad = np.block([[re_, im_], [-im_, re_]])
                    p["blocks"].append((np.maximum(w[f"{pre}.diffusion.diffusion_time"], _MIN_TIME), grad,
                                        self._linears(f"{pre}.mlp")))
        return self._plan

    def features(self, side: dict[str, Any]) -> np.ndarray:
        """Per-vertex features ``[n, out_channels]`` of one side (:func:`network_arrays`), in its dtype."""
        plan = self._layers()
        if self.network == "mlp":
            return _mlp(side["feat"], plan["mlp"])
        evals, evecs, mass = side["evals"], side["evecs"], side["mass"]
        n = evecs.shape[0]
        evecs_t_mass = np.ascontiguousarray((evecs * mass[:, None]).T)  # Φᵀ M, once for all blocks
        W, b = plan["first"]
        h = side["feat"] @ W + b
        for t, grad, mlp in plan["blocks"]:
            diffused = evecs @ (np.exp(-evals[:, None] * t[None, :]) * (evecs_t_mass @ h))
            parts = [h, diffused]
            if grad is not None:
                g = side["grad"] @ diffused  # [2n, C]: the x components, then the y components
                gx, gy = g[:n], g[n:]
                ab = np.concatenate([gx, gy], 1) @ grad
                C = h.shape[1]
                re_, im_ = ab[:, :C], ab[:, C:]
                re_ *= gx
                im_ *= gy
                re_ += im_
                parts.append(np.tanh(re_, out=re_))
            h = _mlp(np.concatenate(parts, 1), mlp) + h
        W, b = plan["last"]
        return h @ W + b

    def fmap(self, feat_x: np.ndarray, feat_y: np.ndarray, side_x: dict[str, Any], side_y: dict[str, Any],
             k: int | None = None) -> np.ndarray:
        """The regularised map ``C_xy`` ``[k, k]`` of the features (as ``FMapNet.fmaps`` with ``both=False``)."""
        k = self.config["k"] if k is None else int(k)
        cx, cy = ((s["evecs"][:, :k].T @ (s["mass"][:, None] * f)) for f, s in ((feat_x, side_x), (feat_y, side_y)))
        return regularized_fmap(cx, cy, side_x["evals"][:k], side_y["evals"][:k], self.config["lam"],
                                self.config["mask"])

    def pointmap(self, feat_x: np.ndarray, feat_y: np.ndarray, side_x: dict[str, Any], side_y: dict[str, Any],
                 C_xy: np.ndarray) -> np.ndarray:
        """The network's point map ``p2p_yx`` ``[n_y]`` (as ``FMapNet.pointmap``): the adjoint
        conversion of ``C_xy`` ``[k, k]``, beside the elastic map's for a hybrid model between
        two meshes."""
        k = C_xy.shape[0]
        qy, qx = [side_y["evecs"][:, :k]], [side_x["evecs"][:, :k] @ C_xy.T]
        if self.config["k_elastic"] and "elastic_evecs" in side_x and "elastic_evecs" in side_y:
            ex, ey = ({"evecs": s["elastic_evecs"], "evals": s["elastic_evals"], "mass": s["mass"]}
                      for s in (side_x, side_y))
            E_xy = self.fmap(feat_x, feat_y, ex, ey, self.config["k_elastic"])
            qy.append(ey["evecs"])
            qx.append(ex["evecs"] @ E_xy.T)
        return nearest(np.concatenate(qy, 1), np.concatenate(qx, 1))


def load_frozen(name_or_path: Any) -> FrozenModel | None:
    """The :class:`FrozenModel` of a shipped model's name or a checkpoint path (as
    :func:`~torchfmap.load_model` takes them), or ``None`` when the checkpoint needs torch.

    Raises:
        FileNotFoundError: no such checkpoint.
    """
    if isinstance(name_or_path, FrozenModel):
        return name_or_path
    if not isinstance(name_or_path, (str, os.PathLike)):
        return None
    try:
        return FrozenModel.from_checkpoint(checkpoint_path(name_or_path))
    except UnreadableCheckpoint:
        return None


def network_arrays(shape: Any, config: dict[str, Any], dtype: Any = np.float32) -> dict[str, Any]:
    """What a frozen network reads of one :class:`~torchfmap.PreparedShape`, in ``dtype``:
    ``feat`` ``[n, C]`` (its input), ``mass`` ``[n]``, ``evals`` ``[k_eig]``, ``evecs``
    ``[n, k_eig]``, ``grad`` sparse CSR ``[2n, n]``: the operators ``gradX`` then ``gradY`` of
    :func:`torchfmap.features.network_side`, stacked; for a hybrid model (``k_elastic``) on a
    mesh, its ``elastic_evals`` ``[k_elastic]`` and ``elastic_evecs`` ``[n, k_elastic]``."""
    k_eig, kind = int(config["k_eig"]), config["input"]
    evals, evecs, mass = (a.astype(dtype) for a in shape.basis_arrays(k_eig))
    g = shape.gradient_arrays()
    n = shape.n_verts
    # the x and y gradient operators stacked, [2n, n]: one sparse product a block
    grad = sp.csr_matrix((np.concatenate([g["vals_x"], g["vals_y"]]).astype(dtype),
                          (np.concatenate([g["rows"], g["rows"] + n]), np.concatenate([g["cols"], g["cols"]]))),
                         shape=(2 * n, n))
    xyz = shape.verts.astype(dtype)
    wks = shape.wks_input_arrays(int(config["n_wks"]), k_eig).astype(dtype) if "wks" in kind else None
    feat = {"xyz": xyz, "wks": wks, "xyz+wks": None if wks is None else np.concatenate([xyz, wks], 1)}[kind]
    side = {"feat": np.ascontiguousarray(feat), "mass": mass, "evals": evals, "evecs": np.ascontiguousarray(evecs),
            "grad": grad}
    if config.get("k_elastic") and shape.faces is not None:  # a point cloud has no shell
        ev, E = shape.elastic_arrays(int(config["k_elastic"]))
        side.update(elastic_evals=ev.astype(dtype), elastic_evecs=np.ascontiguousarray(E.astype(dtype)))
    return side


def _mlp(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Linear layers ``(weightᵀ, bias)`` with a ReLU between each two."""
    for i, (W, b) in enumerate(layers):
        x = x @ W
        x += b
        if i + 1 < len(layers):
            np.maximum(x, 0, out=x)
    return x
