"""Checks and conversions of point-set arguments, shared by :mod:`torchfmap.align` and
:mod:`torchfmap.analysis.statistics`: torch or numpy in, the same kind (and float dtype) out."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["as_tensor", "back", "check_points", "normalised_weights"]


def as_tensor(x: Any, name: str) -> tuple[torch.Tensor, Any]:
    """``(tensor, numpy dtype or None)``: a tensor passes as it is (``None``); anything else becomes a
    float64 tensor, and the dtype returned (the input's if floating, else float64) is the one
    :func:`back` casts results to."""
    if isinstance(x, torch.Tensor):
        return x, None
    try:
        arr = np.asarray(x)
        dt = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.dtype(np.float64)
        return torch.from_numpy(np.asarray(arr, dtype=np.float64)), dt
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a tensor or an array of numbers") from None


def back(t: torch.Tensor, np_dtype: Any) -> Any:
    """``t`` as the caller gave its input: the tensor for a tensor input, else a numpy array of ``np_dtype``."""
    return t if np_dtype is None else t.detach().cpu().numpy().astype(np_dtype, copy=False)


def check_points(x: torch.Tensor, name: str, batched: bool | None = None) -> None:
    """Refuse, naming ``name``, anything but finite float coordinates of shape ``[n, 3]``
    (``batched=False``), ``[B, n, 3]`` (``True``) or either (``None``), with ``n >= 1``."""
    dims = {None: (2, 3), False: (2,), True: (3,)}[batched]
    if x.dim() not in dims or x.shape[-1] != 3:
        want = " or ".join({2: "[n, 3]", 3: "[B, n, 3]"}[d] for d in dims)
        raise ValueError(f"{name} must have shape {want}, got {list(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must hold floating-point coordinates, got {x.dtype}")
    if x.shape[-2] == 0:
        raise ValueError(f"{name} has no points")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} has non-finite coordinates")


def normalised_weights(weights: Any, n: int, like: torch.Tensor) -> torch.Tensor:
    """``[n]`` (or ``[B, n]`` for batched ``like``) non-negative weights summing to 1 along the last
    axis, in ``like``'s dtype and device; uniform when ``None``."""
    if weights is None:
        return torch.full((n,), 1.0 / n, dtype=like.dtype, device=like.device)
    w = weights if isinstance(weights, torch.Tensor) else torch.as_tensor(np.asarray(weights, dtype=np.float64))
    w = w.to(dtype=like.dtype, device=like.device)
    if w.dim() == 0 or w.shape[-1] != n or w.dim() > max(like.dim() - 1, 1):
        raise ValueError(f"weights of shape {list(w.shape)} do not fit {n} points")
    if not torch.isfinite(w).all() or (w < 0).any() or (w.sum(-1) <= 0).any():
        raise ValueError("weights must be finite, non-negative and not all zero")
    return w / w.sum(-1, keepdim=True)
