"""Trained models: the shipped ones and checkpoints written by ``train.py``.

    net = load_model("pretrained")                       # or "runs/faust_r/last.ckpt"
    res = torchfmap.match(source, target, model=net)

A model is a :class:`~torchfmap.nn.FMapNet`, read from the checkpoint's tensors and plain values
(no Lightning, no code from the file). :func:`torchfmap.frozen.load_frozen` reads the same
checkpoints without torch, for inference alone.
"""
from __future__ import annotations

from typing import Any

import torch

from .checkpoints import PRETRAINED, PRETRAINED_DIR, checkpoint_path
from .defaults import zoomout_size
from .frozen import FrozenModel
from .nn.fmapnet import FMapNet

__all__ = ["load_model", "zoomout_size", "PRETRAINED", "PRETRAINED_DIR"]


def load_model(name_or_path: Any, map_location: str | torch.device = "cpu") -> FMapNet:
    """A trained :class:`~torchfmap.nn.FMapNet` in eval mode.

    Args:
        name_or_path: a name of :data:`PRETRAINED` (``"pretrained"`` = ``"faust_r"``, WKS input;
            ``"faust_r_xyz"``, xyz input; ``"pretrained_partial"``, for parts; ``"pretrained_pointcloud"``,
            for face-less point clouds), a checkpoint path written by ``train.py`` (or its
            folder, for its ``last.ckpt``), a :class:`~torchfmap.frozen.FrozenModel` (its
            checkpoint is read again), or a module (returned as is).
        map_location: device to load the weights on.

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model in this build.
    """
    if isinstance(name_or_path, torch.nn.Module):
        return name_or_path  # type: ignore[return-value]
    if isinstance(name_or_path, FrozenModel):
        name_or_path = name_or_path.path
    return FMapNet.from_checkpoint(checkpoint_path(name_or_path), map_location=map_location)
