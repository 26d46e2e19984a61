"""Content-addressed disk cache for per-shape precomputations (bases, operators).

Keys hash the vertex and face bytes together with the parameters and the format version, so a
changed mesh or parameter never returns a stale entry. Entries are ``.npz`` files written to a
temporary name in the same directory and moved into place with ``os.replace`` (atomic on POSIX and
Windows): a crash leaves either the old entry or none, never half a file, and concurrent writers of
the same key simply race to write identical content.

The directory is, in order: the ``cache_dir`` argument, ``$TORCHFMAP_CACHE``, then
``$XDG_CACHE_HOME/torchfmap`` or ``~/.cache/torchfmap``.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["cache_dir", "cache_key", "load_entry", "save_entry", "clear_cache"]

FORMAT_VERSION = 1


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """The cache directory in use (created on demand)."""
    if path is None:
        path = os.environ.get("TORCHFMAP_CACHE")
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "torchfmap")
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def cache_key(kind: str, verts: np.ndarray, faces: np.ndarray | None, params: dict[str, Any]) -> str:
    """A hex digest identifying ``kind`` computed on this geometry with these parameters."""
    h = hashlib.sha256()
    h.update(f"{kind}:v{FORMAT_VERSION}:".encode())
    h.update(json.dumps(params, sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(verts, dtype=np.float64).tobytes())
    if faces is not None:
        h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return f"{kind}-{h.hexdigest()[:32]}"


def _entry_path(key: str, directory: str | os.PathLike | None) -> Path:
    return cache_dir(directory) / f"{key}.npz"


def load_entry(key: str, directory: str | os.PathLike | None = None) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key``, or ``None`` if absent or unreadable (then recomputed)."""
    p = _entry_path(key, directory)
    if not p.exists():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except Exception:  # noqa: BLE001 - a damaged entry is treated as a miss and rewritten
        return None


def save_entry(key: str, arrays: dict[str, np.ndarray], directory: str | os.PathLike | None = None) -> Path:
    """Store ``arrays`` under ``key`` atomically; returns the entry's path."""
    p = _entry_path(key, directory)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def clear_cache(directory: str | os.PathLike | None = None) -> int:
    """Delete every entry in the cache directory; returns how many files were removed."""
    d = cache_dir(directory)
    count = 0
    for p in d.iterdir():
        if p.suffix in (".npz", ".tmp"):
            p.unlink(missing_ok=True)
            count += 1
        elif p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
    return count
