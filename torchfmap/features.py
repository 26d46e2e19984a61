"""Network inputs and orientations: what a descriptor network reads, and the rotations used to
augment it in training and to search over orientations at test time.

Shared by inference (:mod:`torchfmap.matching`) and training (:mod:`torchfmap.training`), which
therefore build the same input from the same prepared shape.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from .defaults import INPUTS
from .prepared import PreparedShape

__all__ = ["INPUTS", "input_channels", "input_features", "network_side", "batch_side", "axis_index",
           "axis_rotation", "random_rotation", "rotate_input", "turn_input"]

#: Dense per-shape tensors that get a batch dim of 1.
BATCHED = ("feat", "verts", "mass", "evals", "evecs", "teacher", "elastic_evals", "elastic_evecs")
_AXES = {"x": 0, "y": 1, "z": 2}


def input_channels(kind: str, n_wks: int = 128) -> int:
    """Number of input channels of ``kind`` (``"xyz"``, ``"wks"``, ``"xyz+wks"``)."""
    if kind not in INPUTS:
        raise ValueError(f"unknown input {kind!r} (expected one of {INPUTS})")
    return {"xyz": 3, "wks": n_wks, "xyz+wks": 3 + n_wks}[kind]


def input_features(kind: str, xyz: torch.Tensor, wks_feat: torch.Tensor | None = None) -> torch.Tensor:
    """Network input ``[n, C]`` from (possibly augmented) coordinates ``[n, 3]`` and WKS ``[n, E]``."""
    if kind == "xyz":
        return xyz
    if wks_feat is None:
        raise ValueError(f"input {kind!r} needs WKS features")
    if kind == "wks":
        return wks_feat.to(xyz.dtype)
    if kind == "xyz+wks":
        return torch.cat([xyz, wks_feat.to(xyz.dtype)], -1)
    raise ValueError(f"unknown input {kind!r} (expected one of {INPUTS})")


def batch_side(side: dict[str, Any]) -> dict[str, Any]:
    """``side`` with a leading batch dimension of 1 on its dense per-vertex tensors."""
    return {k: (v.unsqueeze(0) if k in BATCHED else v) for k, v in side.items()}


def network_side(shape: PreparedShape, input: str, n_wks: int, k_eig: int, *, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None, batched: bool = True,
                 reference: PreparedShape | None = None, k_elastic: int = 0) -> dict[str, Any]:
    """Everything a network reads for one prepared shape, as a dict of tensors (a "side"):
    ``feat`` ``[n, C]`` (input), ``verts`` ``[n, 3]``, ``mass`` ``[n]``, ``evals`` ``[k_eig]``,
    ``evecs`` ``[n, k_eig]``, ``gradX``/``gradY`` sparse ``[n, n]``, ``name``; batched (``[1, …]``) by default.
    ``k_elastic > 0`` adds the elastic basis of a hybrid model, ``elastic_evals`` ``[k_elastic]``
    and ``elastic_evecs`` ``[n, k_elastic]`` (:meth:`PreparedShape.elastic_arrays`).

    The WKS input is computed in float64 from the float64 basis, then cast; ``reference``: for a
    part, the full shape whose WKS energy grid it takes (:meth:`PreparedShape.wks_input`).
    """
    input_channels(input, n_wks)
    ops = shape.diffusion_operators(k_eig, dtype=dtype, device=device)
    xyz = torch.as_tensor(shape.verts, dtype=dtype, device=device)
    w = shape.wks_input(n_wks, k_eig, reference).to(device) if "wks" in input else None
    side = {"name": shape.name, "feat": input_features(input, xyz, w), "verts": xyz, "mass": ops.mass,
            "evals": ops.evals, "evecs": ops.evecs, "gradX": ops.gradX, "gradY": ops.gradY}
    if k_elastic:
        side.update(elastic_side(shape, k_elastic, dtype=dtype, device=device))
    return batch_side(side) if batched else side


def elastic_side(shape: PreparedShape, k_elastic: int, *, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """``{"elastic_evals": [k_elastic], "elastic_evecs": [n, k_elastic]}``: the elastic basis a
    hybrid model's second block is solved in (unbatched)."""
    evals, evecs = shape.elastic_arrays(int(k_elastic))
    return {"elastic_evals": torch.as_tensor(evals, dtype=dtype, device=device),
            "elastic_evecs": torch.as_tensor(evecs, dtype=dtype, device=device)}


def axis_index(axis: int | str) -> int:
    """``"x"``/``"y"``/``"z"`` or 0–2 → 0–2."""
    if isinstance(axis, str):
        if axis not in _AXES:
            raise ValueError(f"unknown axis {axis!r} (expected 'x', 'y' or 'z')")
        return _AXES[axis]
    if int(axis) not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis}")
    return int(axis)


def axis_rotation(angle: float, axis: int | str, dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> torch.Tensor:
    """The ``[3, 3]`` rotation by ``angle`` (radians) about coordinate axis ``axis``."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [ax for ax in range(3) if ax != axis_index(axis)]
    R = torch.eye(3, dtype=dtype, device=device)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def random_rotation(mode: str, up_axis: int | str = 2, generator: torch.Generator | None = None) -> torch.Tensor:
    """A random ``[3, 3]`` rotation: ``"up"`` about the up axis (uniform angle), ``"so3"`` uniform
    over SO(3), ``"none"`` the identity."""
    if mode in (None, "none", False):
        return torch.eye(3, dtype=torch.float64)
    if mode == "up":
        return axis_rotation(float(torch.rand((), generator=generator, dtype=torch.float64)) * 2 * math.pi, up_axis)
    if mode == "so3":
        q = torch.randn(4, generator=generator, dtype=torch.float64)
        q = q / q.norm()
        w, x, y, z = q.tolist()
        return torch.tensor([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ], dtype=torch.float64)
    raise ValueError(f"unknown rotation augmentation {mode!r} (expected 'none', 'up' or 'so3')")


def rotate_input(side: dict[str, Any], angle: float, axis: int | str) -> dict[str, Any]:
    """``side`` with its xyz input channels turned by ``angle`` about ``axis``; the operators are
    intrinsic and stay as they are, exactly as in the training augmentation."""
    return turn_input(side, axis_rotation(angle, axis, dtype=torch.float64))


def turn_input(side: dict[str, Any], R: Any) -> dict[str, Any]:
    """``side`` with its xyz input channels ``feat[..., :3]`` turned by the ``[3, 3]`` rotation ``R``
    (``xyz @ R.T``; torch or numpy); the intrinsic operators stay as they are."""
    feat = side["feat"]
    R = torch.as_tensor(R, dtype=feat.dtype, device=feat.device)
    return {**side, "feat": torch.cat([feat[..., :3] @ R.T, feat[..., 3:]], -1)}
