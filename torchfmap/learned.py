"""Trained models: the shipped ones and checkpoints written by ``train.py``.

    net = load_model("pretrained")                       # or "runs/faust_r/last.ckpt"
    res = torchfmap.match(source, target, model=net)

A model is a :class:`~torchfmap.nn.FMapNet`, read from the checkpoint's tensors and plain values
(no Lightning, no code from the file).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from .nn.fmapnet import FMapNet

__all__ = ["load_model", "zoomout_size", "PRETRAINED", "PRETRAINED_DIR"]

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
#: Shipped models. "pretrained" is the recommended one (WKS input); "faust_r_xyz" is the earlier
#: xyz-input model, kept because it is not rotation invariant (what the orientation search is for);
#: "pretrained_partial" is "pretrained" fine-tuned on parts (configs/faust_r_partial.yaml), for
#: ``match(..., partial=True)``; "pretrained_pointcloud" is the WKS recipe trained from scratch on
#: the face-less point clouds of the FAUST_r vertices (configs/faust_r_points.yaml), for point clouds.
PRETRAINED = {"pretrained": "faust_r.ckpt", "faust_r": "faust_r.ckpt", "faust_r_xyz": "faust_r_xyz.ckpt",
              "pretrained_partial": "faust_r_partial.ckpt", "pretrained_pointcloud": "faust_r_pointcloud.ckpt"}


def load_model(name_or_path: Any, map_location: str | torch.device = "cpu") -> FMapNet:
    """A trained :class:`~torchfmap.nn.FMapNet` in eval mode.

    Args:
        name_or_path: a name of :data:`PRETRAINED` (``"pretrained"`` = ``"faust_r"``, WKS input;
            ``"faust_r_xyz"``, xyz input; ``"pretrained_partial"``, for parts; ``"pretrained_pointcloud"``,
            for face-less point clouds), a checkpoint path written by ``train.py`` (or its
            folder, for its ``last.ckpt``), or a module (returned as is).
        map_location: device to load the weights on.

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model in this build.
    """
    if isinstance(name_or_path, torch.nn.Module):
        return name_or_path  # type: ignore[return-value]
    name = os.fspath(name_or_path)
    if name in PRETRAINED:
        path = PRETRAINED_DIR / PRETRAINED[name]
        if not path.exists():
            raise FileNotFoundError(f"no pretrained model is shipped in this build ({path} is absent); train one with "
                                    "'python train.py --config configs/faust_r_wks.yaml' and pass its checkpoint path")
    else:
        path = Path(name)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such model checkpoint (expected one of {sorted(PRETRAINED)} "
                                    "or a .ckpt path from train.py)")
        if path.is_dir():
            if not (path / "last.ckpt").exists():
                raise FileNotFoundError(f"{path}: is a directory without last.ckpt")
            path = path / "last.ckpt"
    return FMapNet.from_checkpoint(path, map_location=map_location)


def zoomout_size(k: int) -> int:
    """The ZoomOut size that refines a network's ``k × k`` map: ``min(200, max(100, 2k))``.

    Measured on FAUST_r test pairs: for a k = 50 model, 100 (1.67) did as well as 150 (1.67) and
    better than 200 (1.72) on 32 pairs; for a k = 128 model (an early checkpoint, 10 pairs),
    ZoomOut 128 → 200 gave 1.41, while restarting from the map's top-left 50 × 50 block lost what
    the network had learned (1.70 to 128, 1.75 to 200).
    """
    return int(min(200, max(100, 2 * int(k))))
