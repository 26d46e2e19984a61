"""A per-vertex MLP baseline with DiffusionNet's forward signature (it ignores the operators)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["PointMLP"]


class PointMLP(nn.Module):
    """``n_layers`` linear layers ``in_channels → width → … → out_channels`` with ReLU between,
    applied to each vertex independently (no spatial context).

    Args:
        in_channels, out_channels: features per vertex in and out.
        width: hidden channels.
        n_layers: number of linear layers (≥ 1).
    """

    def __init__(self, in_channels: int, out_channels: int, width: int = 128, n_layers: int = 3) -> None:
        super().__init__()
        if n_layers < 1:
            raise ValueError(f"n_layers must be ≥ 1, got {n_layers}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        sizes = [in_channels] + [width] * (n_layers - 1) + [out_channels]
        layers: list[nn.Module] = []
        for i in range(n_layers):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i + 1 < n_layers:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, mass=None, evals=None, evecs=None, gradX=None, gradY=None) -> torch.Tensor:
        """``x`` ``[B, n, in_channels]`` or ``[n, in_channels]`` → same leading shape, ``out_channels``."""
        if x.shape[-1] != self.in_channels:
            raise ValueError(f"PointMLP expects {self.in_channels} input channels, got {x.shape[-1]}")
        return self.net(x)
