"""Test-time adaptation of a learned model to one pair, with a stopping rule that needs no ground truth.

Fine-tuning the unsupervised loss on the pair alone (as in ULRSSM's test-time adaptation, Cao et
al. 2023) lowers that loss, but not always the error: on FAUST_r, ten Adam steps at lr 1e-3 took a
k = 50 model from 1.46 to 2.28 and flipped one pair. So every step is scored by how far the
network's two point maps are from area-preserving bijections (the :func:`orthogonality_error` of
the map from X to Y plus that of the map back, in the model's k functions), the best-scoring
weights are kept (the original ones if no step beats them), and the run stops once the score has
not improved for ``patience`` steps. The matcher then compares the adapted map with the original
one once more after ZoomOut and keeps the better (:func:`torchfmap.match`, ``finetune_steps``).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import torch

from .fmap.convert import adjoint_fmap_to_pointmap
from .fmap.quality import orthogonality_error

__all__ = ["AdaptResult", "adapt", "map_score"]


@dataclass
class AdaptResult:
    """The outcome of :func:`adapt`.

    Attributes:
        net: the model with the best-scoring weights (a copy; the original model itself when no
            step improved the score).
        improved: whether any step beat the original weights.
        score_before, score_after: :func:`map_score` of the original and of the returned weights.
        steps: Adam steps taken (fewer than asked when the stopping rule ended the run).
        best_step: the step whose weights are returned (0: the original).
        history: ``[steps + 1]`` score after each step, the original first.
    """

    net: torch.nn.Module
    improved: bool
    score_before: float
    score_after: float
    steps: int
    best_step: int
    history: list[float] = field(default_factory=list)


def map_score(net: torch.nn.Module, x: dict[str, Any], y: dict[str, Any], k: int | None = None) -> float:
    """``orthogonality_error(p2p_yx) + orthogonality_error(p2p_xy)`` of the model's maps of one pair
    (dimensionless; 0 for area-preserving bijections of isometric shapes). No gradient.

    Args:
        net: an :class:`~torchfmap.nn.FMapNet`; x, y: its batched sides (:func:`~torchfmap.features.network_side`).
        k: map size (default the model's).
    """
    k = int(net.config["k"] if k is None else k)
    with torch.no_grad():
        fx, fy = net.features(x), net.features(y)
        C_xy, C_yx = net.fmaps(fx, fy, x, y, k=k)
    phi_x, phi_y = x["evecs"][0, :, :k], y["evecs"][0, :, :k]
    p2p_yx = adjoint_fmap_to_pointmap(C_xy[0], phi_x, phi_y)
    p2p_xy = adjoint_fmap_to_pointmap(C_yx[0], phi_y, phi_x)
    return orthogonality_error(p2p_yx, phi_x, phi_y, y["mass"][0]) + orthogonality_error(p2p_xy, phi_y, phi_x, x["mass"][0])


def adapt(net: torch.nn.Module, x: dict[str, Any], y: dict[str, Any], steps: int, *, lr: float | None = None,
          patience: int = 5, k: int | None = None) -> AdaptResult:
    """Fine-tune a copy of ``net`` on the pair ``(x, y)`` by Adam steps of its unsupervised loss and
    keep the weights with the lowest :func:`map_score`.

    Args:
        net: an :class:`~torchfmap.nn.FMapNet` (left unchanged).
        x, y: its batched sides of the pair.
        steps: at most this many steps (>= 1).
        lr: Adam's learning rate (default 1e-3).
        patience: stop after this many steps without a lower score.
        k: map size scored (default the model's).

    Returns:
        :class:`AdaptResult`.
    """
    if steps < 1 or patience < 1:
        raise ValueError(f"adaptation needs steps >= 1 and patience >= 1, got {steps} and {patience}")
    was_training = net.training
    net.eval()
    before = map_score(net, x, y, k)
    tuned = copy.deepcopy(net)
    opt = torch.optim.Adam(tuned.parameters(), lr=float(1e-3 if lr is None else lr))
    best, best_step, best_state, history = before, 0, None, [before]
    for step in range(1, steps + 1):
        tuned.train()
        loss, _ = tuned.compute_loss({"x": x, "y": y})
        if not torch.isfinite(loss):
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
        tuned.eval()
        history.append(map_score(tuned, x, y, k))
        if history[-1] < best:
            best, best_step = history[-1], step
            best_state = copy.deepcopy(tuned.state_dict())
        elif step - best_step >= patience:
            break
    net.train(was_training)
    if best_state is None:
        return AdaptResult(net, False, before, before, len(history) - 1, 0, history)
    tuned.load_state_dict(best_state)
    return AdaptResult(tuned.eval(), True, before, best, len(history) - 1, best_step, history)
