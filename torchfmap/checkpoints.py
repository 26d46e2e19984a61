"""Model checkpoints: where the shipped ones lie, and their contents read without torch.

    path = checkpoint_path("pretrained")        # or "runs/faust_r/last.ckpt", or its folder
    ckpt = read_checkpoint(path)                # {"state_dict": {name: np.ndarray}, "hyper_parameters": {...}, ...}

Checkpoints are PyTorch's zip files (``torch.save``, written by ``train.py`` through Lightning).
:func:`read_checkpoint` unpickles what ``torch.load(..., weights_only=True)`` accepts of them,
tensors as numpy arrays, and refuses anything else (:class:`UnreadableCheckpoint`) instead of
running code from the file. The torch-free matcher (:mod:`torchfmap.frozen`) reads models this
way, because importing torch costs 1–2.5 s of a fresh command on a 2-core machine.
"""
from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PRETRAINED", "PRETRAINED_DIR", "UnreadableCheckpoint", "checkpoint_path", "read_checkpoint"]

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
#: Shipped models. "pretrained" is the recommended one: "faust_r_hybrid", the WKS model "faust_r"
#: (configs/faust_r_wks.yaml, Laplacian maps only) fine-tuned with a second map in each mesh's
#: elastic basis (configs/faust_r_hybrid.yaml); "faust_r_xyz" is the earlier xyz-input model, kept
#: because it is not rotation invariant (what the orientation search is for); "pretrained_partial"
#: is "faust_r" fine-tuned on parts (configs/faust_r_partial.yaml), for ``match(..., partial=True)``;
#: "pretrained_pointcloud" is the WKS recipe trained from scratch on the face-less point clouds of
#: the FAUST_r vertices (configs/faust_r_points.yaml), then on a 15- and a 10-neighbour point-cloud
#: Laplacian (configs/faust_r_points_n15.yaml, then configs/faust_r_points_n10.yaml), then on those
#: clouds and the vertices of the decimated meshes as clouds (configs/faust_r_points_dec.yaml), then
#: distilled from "faust_r" reading the same shapes' meshes (configs/faust_r_points_teacher.yaml),
#: then from the hybrid "pretrained" (configs/faust_r_points_hybrid_teacher.yaml), for point clouds.
PRETRAINED = {"pretrained": "faust_r_hybrid.ckpt", "faust_r_hybrid": "faust_r_hybrid.ckpt", "faust_r": "faust_r.ckpt",
              "faust_r_xyz": "faust_r_xyz.ckpt", "pretrained_partial": "faust_r_partial.ckpt",
              "pretrained_pointcloud": "faust_r_pointcloud.ckpt"}

# torch's typed storages as they are named in the pickle, and their element types
_STORAGES = {"DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
             "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
             "ByteStorage": np.uint8, "BoolStorage": np.bool_}


class UnreadableCheckpoint(ValueError):
    """A checkpoint holds something other than tensors and plain values (or is not a zip checkpoint)."""


def checkpoint_path(name_or_path: str | os.PathLike) -> Path:
    """The checkpoint file of a shipped model's name (:data:`PRETRAINED`), of a ``.ckpt`` path, or
    of a training run's folder (its ``last.ckpt``).

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model in this build.
    """
    name = os.fspath(name_or_path)
    if name in PRETRAINED:
        path = PRETRAINED_DIR / PRETRAINED[name]
        if not path.exists():
            raise FileNotFoundError(f"no pretrained model is shipped in this build ({path} is absent); train one with "
                                    "'python train.py --config configs/faust_r_wks.yaml' and pass its checkpoint path")
        return path
    path = Path(name)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such model checkpoint (expected one of {sorted(PRETRAINED)} "
                                "or a .ckpt path from train.py)")
    if path.is_dir():
        if not (path / "last.ckpt").exists():
            raise FileNotFoundError(f"{path}: is a directory without last.ckpt")
        path = path / "last.ckpt"
    return path


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_: Any) -> np.ndarray:
    item = storage.itemsize
    # as_strided reads whatever memory the strides point at: check that they stay in the storage
    if len(size) != len(stride) or offset < 0 or any(n < 0 for n in size) or any(s < 0 for s in stride) or (
            all(n > 0 for n in size) and offset + sum((n - 1) * s for n, s in zip(size, stride)) >= storage.size):
        raise UnreadableCheckpoint(f"a tensor of size {tuple(size)} and strides {tuple(stride)} at offset {offset} "
                                   f"does not fit its storage of {storage.size} elements")
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size), strides=tuple(s * item for s in stride))
    return np.array(view)  # owns its memory: the storage buffer belongs to the zip read


def _rebuild_parameter(data: np.ndarray, *_: Any) -> np.ndarray:
    return data


class _Unpickler(pickle.Unpickler):
    _GLOBALS = {("collections", "OrderedDict"): collections.OrderedDict,
                ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
                ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
                ("torch", "Size"): tuple}

    def __init__(self, fh: Any, archive: zipfile.ZipFile, prefix: str, path: Path) -> None:
        super().__init__(fh)
        self.archive, self.prefix, self.path = archive, prefix, path
        self.storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch" and name in _STORAGES:
            return _STORAGES[name]
        found = self._GLOBALS.get((module, name))
        if found is None:
            raise UnreadableCheckpoint(f"{self.path}: holds {module}.{name}, which only torch.load can read")
        return found

    def persistent_load(self, pid: Any) -> np.ndarray:
        # ("storage", element type, key, location, numel): the bytes lie in <prefix>/data/<key>
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise UnreadableCheckpoint(f"{self.path}: unknown storage record {pid!r}")
        _, dtype, key, _, numel = pid
        if key not in self.storages:
            raw = self.archive.read(f"{self.prefix}/data/{key}")
            self.storages[key] = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"), count=int(numel))
        return self.storages[key]


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The contents of a ``torch.save`` zip checkpoint with every tensor as a numpy array.

    Raises:
        UnreadableCheckpoint: the file is not a zip checkpoint, is big-endian, or holds objects
            other than tensors, containers and plain values.
    """
    path = Path(path)
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise UnreadableCheckpoint(f"{path}: not a zip checkpoint (saved by an old torch.save?)") from None
    with archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise UnreadableCheckpoint(f"{path}: expected one data.pkl in the archive, found {len(pickles)}")
        prefix = pickles[0][: -len("/data.pkl")]
        order = f"{prefix}/byteorder"
        if order in archive.namelist() and archive.read(order).strip() != b"little":
            raise UnreadableCheckpoint(f"{path}: big-endian tensors")
        with archive.open(pickles[0]) as fh:
            out = _Unpickler(fh, archive, prefix, path).load()
    if not isinstance(out, dict):
        raise UnreadableCheckpoint(f"{path}: holds a {type(out).__name__}, not a checkpoint dict")
    return out
