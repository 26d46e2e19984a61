"""Shape collections in the standard correspondence layout (FAUST_r, SCAPE_r, generated bodies).

Layout of a dataset folder ``root``::

    root/off/NAME.off        (or .ply / .obj) one mesh per shape
    root/corres/NAME.vts     1-based vertex ids, one per line; row i is the same body point in
                             every shape (FAUST_r: 5000 rows)
    root/test_pairs.txt      optional, two names per line

Ground truth is returned 0-based as ``np.int64`` arrays. For a pair (X, Y), vertex ``corr_x[i]``
of X corresponds to vertex ``corr_y[i]`` of Y, for every row ``i``.
"""
from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from ..shape import Shape, ShapeError, load_shape

__all__ = [
    "ShapeDataset",
    "GroundTruth",
    "faust_split",
    "names_in_range",
    "pairs",
    "read_pairs_file",
    "read_vts",
    "ground_truth_map",
]

_SHAPE_SUFFIXES = (".off", ".ply", ".obj")  # preference order when a name has several files


def names_in_range(name_format: str, lo: int, hi: int) -> list[str]:
    """``[name_format.format(i) for i in range(lo, hi)]`` (``hi`` excluded), e.g.
    ``names_in_range("tr_reg_{:03d}", 80, 100)`` → ``["tr_reg_080", …, "tr_reg_099"]``."""
    return [name_format.format(i) for i in range(lo, hi)]


def faust_split(split: str, name_format: str = "tr_reg_{:03d}") -> list[str]:
    """Names of the standard FAUST(_r) learning split.

    Args:
        split: ``"train"`` (000–079, 80 names), ``"test"`` (080–099, 20 names) or ``"all"`` (100).
        name_format: how an index becomes a name.
    """
    ranges = {"train": (0, 80), "test": (80, 100), "all": (0, 100)}
    if split not in ranges:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(ranges)}")
    return names_in_range(name_format, *ranges[split])


def pairs(names: Sequence[str], ordered: bool = True, include_self: bool = False) -> list[tuple[str, str]]:
    """All pairs of ``names``.

    ``ordered=True``: both ``(a, b)`` and ``(b, a)`` (20 names → 380 pairs); ``False``: each unordered
    pair once, ``a`` before ``b`` in ``names`` order (20 → 190). ``include_self`` adds ``(a, a)``.
    """
    names = list(names)
    if ordered:
        out = list(itertools.permutations(names, 2))
    else:
        out = list(itertools.combinations(names, 2))
    if include_self:
        out = [(a, a) for a in names] + out
    return out


def _strip_suffix(name: str) -> str:
    p = Path(name)
    return p.stem if p.suffix.lower() in _SHAPE_SUFFIXES else name


def read_pairs_file(path: str | os.PathLike) -> list[tuple[str, str]]:
    """Pairs from a text file of two names per line (tabs, spaces or commas between them).

    Blank lines and lines starting with ``#`` are skipped; a mesh suffix (``.off``…) on a name is
    dropped. Raises :class:`ValueError` naming the line that does not hold exactly two names.
    """
    out = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                raise ValueError(f"{path}:{lineno}: expected two names, got {line!r}")
            out.append((_strip_suffix(parts[0]), _strip_suffix(parts[1])))
    return out


def read_vts(path: str | os.PathLike, n_verts: int | None = None) -> np.ndarray:
    """``[p]`` int64 0-based vertex ids from a 1-based ``.vts`` file (one id per line, first column).

    With ``n_verts`` the ids are checked to lie in ``[0, n_verts)``.
    """
    try:
        arr = np.loadtxt(path, dtype=np.int64, ndmin=2)
    except Exception as exc:  # noqa: BLE001 - any parse failure is the same user error
        raise ValueError(f"{path}: unreadable correspondence file ({exc})") from None
    corr = arr[:, 0] - 1 if arr.size else np.zeros(0, dtype=np.int64)
    if corr.size and corr.min() < 0:
        raise ValueError(f"{path}: vertex id {int(corr.min()) + 1} < 1; .vts files are 1-based")
    if n_verts is not None and corr.size and corr.max() >= n_verts:
        raise ValueError(f"{path}: vertex id {int(corr.max()) + 1} out of range for {n_verts} vertices")
    return corr


class GroundTruth(NamedTuple):
    """The ground truth of a pair (X, Y).

    Attributes:
        idx_x: ``[p]`` int64 vertices of X.
        idx_y: ``[p]`` int64 vertices of Y; ``idx_x[i]`` on X corresponds to ``idx_y[i]`` on Y.
        p2p_yx: ``[n_y]`` int64 partial pointwise map in the library's convention (for each vertex of
            Y, its vertex on X), ``-1`` where Y's vertex carries no ground truth. Where several rows
            share a Y vertex (FAUST_r's ``.vts`` repeat ids), the first row wins.
    """

    idx_x: np.ndarray
    idx_y: np.ndarray
    p2p_yx: np.ndarray


def ground_truth_map(corr_x: np.ndarray, corr_y: np.ndarray, n_y: int) -> GroundTruth:
    """The (partial) ground-truth map of a pair from the two shapes' correspondence rows.

    Args:
        corr_x: ``[p]`` 0-based ids into X (row ``i`` is body point ``i``).
        corr_y: ``[p]`` 0-based ids into Y, same rows.
        n_y: number of vertices of Y.

    Returns:
        :class:`GroundTruth` ``(idx_x [p], idx_y [p], p2p_yx [n_y])``.
    """
    cx = np.asarray(corr_x, dtype=np.int64).reshape(-1)
    cy = np.asarray(corr_y, dtype=np.int64).reshape(-1)
    if cx.shape != cy.shape:
        raise ValueError(f"correspondence rows differ in length: {cx.size} vs {cy.size}")
    if cy.size and (cy.min() < 0 or cy.max() >= n_y):
        raise ValueError(f"corr_y has ids out of range for {n_y} vertices")
    p2p = np.full(int(n_y), -1, dtype=np.int64)
    uy, first = np.unique(cy, return_index=True)  # first row of each Y vertex
    p2p[uy] = cx[first]
    return GroundTruth(cx, cy, p2p)


class ShapeDataset:
    """Shapes and their ground-truth correspondence rows from a folder in the standard layout.

    Args:
        root: the dataset folder.
        names: the shapes to use, in this order (default: every shape file in ``root/shape_dir``,
            sorted by name).
        split: instead of ``names``, a FAUST split (``"train"``, ``"test"``, ``"all"``;
            see :func:`faust_split`).
        same_connectivity: without a ``corr_dir`` folder, give every shape the identity
            correspondence ``arange(n)`` (all shapes must then have the same vertex count).
        require_corr: if ``False``, shapes without ground truth get ``corr=None`` instead of an error.
        validate: run :func:`~torchfmap.shape.validate_shape` on every loaded mesh.
        cache: keep loaded items in memory.
        shape_dir, corr_dir: sub-folder names (``"off"``, ``"corres"``).

    Items (``ds[i]`` or ``ds["tr_reg_000"]``) are dicts ``{"name": str, "shape": Shape,
    "corr": np.ndarray int64 [p] 0-based}``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        names: Sequence[str] | None = None,
        split: str | None = None,
        *,
        same_connectivity: bool = False,
        require_corr: bool = True,
        validate: bool = True,
        cache: bool = True,
        shape_dir: str = "off",
        corr_dir: str = "corres",
    ) -> None:
        self.root = Path(root)
        self.shape_root = self.root / shape_dir
        self.corr_root = self.root / corr_dir
        if not self.shape_root.is_dir():
            raise FileNotFoundError(f"{self.shape_root}: no shape folder (expected {shape_dir}/ under {self.root})")
        files: dict[str, Path] = {}
        for suffix in reversed(_SHAPE_SUFFIXES):  # preferred suffix written last
            for p in self.shape_root.glob(f"*{suffix}"):
                files[p.stem] = p
        if names is not None and split is not None:
            raise ValueError("give names or split, not both")
        if split is not None:
            names = faust_split(split)
        if names is None:
            names = sorted(files)
        names = [_strip_suffix(str(n)) for n in names]
        missing = [n for n in names if n not in files]
        if missing:
            raise FileNotFoundError(
                f"{self.shape_root}: no shape file for {len(missing)} names, first {missing[0]!r}"
            )
        if len(set(names)) != len(names):
            raise ValueError("names must be distinct")
        self.names: list[str] = list(names)
        self.files = {n: files[n] for n in self.names}
        self.same_connectivity = same_connectivity
        self.require_corr = require_corr
        self.validate = validate
        self.has_corr_dir = self.corr_root.is_dir()
        if self.has_corr_dir:
            lacking = [n for n in self.names if not (self.corr_root / f"{n}.vts").exists()]
            if lacking and require_corr and not same_connectivity:
                raise FileNotFoundError(
                    f"{self.corr_root}: no .vts for {len(lacking)} shapes, first {lacking[0]!r}"
                )
        elif require_corr and not same_connectivity:
            raise FileNotFoundError(
                f"{self.corr_root}: no correspondence folder; pass same_connectivity=True for identity "
                "ground truth or require_corr=False for none"
            )
        self._cache: dict[str, dict[str, Any]] | None = {} if cache else None
        self._n_ref: int | None = None

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __contains__(self, name: object) -> bool:
        return name in self.files

    def index(self, name: str) -> int:
        """Position of ``name`` in :attr:`names`."""
        return self.names.index(name)

    def vertex_count(self, name: str) -> int:
        """Number of vertices of ``name``, from the OFF header when possible (without loading the mesh)."""
        path = self.files[name]
        if path.suffix.lower() == ".off":
            try:
                with open(path) as fh:
                    tokens: list[str] = []
                    for line in fh:
                        tokens.extend(line.split("#", 1)[0].split())
                        if len(tokens) >= 2:
                            break
                if tokens and tokens[0].upper().endswith("OFF"):
                    return int(tokens[1])
            except (OSError, ValueError, UnicodeDecodeError):
                pass
        return self[name]["shape"].n_verts

    def corr(self, name: str) -> np.ndarray | None:
        """``[p]`` int64 0-based ground-truth rows of ``name``, without loading the mesh when it is OFF."""
        if self._cache is not None and name in self._cache:
            return self._cache[name]["corr"]
        return self.load_corr(name, self.vertex_count(name))

    def load_corr(self, name: str, n_verts: int) -> np.ndarray | None:
        """``[p]`` int64 0-based ground-truth rows of ``name`` (checked against ``n_verts``)."""
        path = self.corr_root / f"{name}.vts"
        if self.has_corr_dir and path.exists():
            return read_vts(path, n_verts)
        if self.same_connectivity:
            if self._n_ref is None:
                self._n_ref = n_verts
            elif n_verts != self._n_ref:
                raise ShapeError(
                    f"{self.files[name]}: has {n_verts} vertices, others {self._n_ref}; identity ground "
                    "truth (same_connectivity=True) needs equal vertex counts"
                )
            return np.arange(n_verts, dtype=np.int64)
        if self.require_corr:
            raise FileNotFoundError(f"{path}: no correspondence file")
        return None

    def __getitem__(self, key: int | str) -> dict[str, Any]:
        if isinstance(key, (int, np.integer)):
            name = self.names[int(key)]
        elif isinstance(key, str):
            if key not in self.files:
                raise KeyError(f"{key!r} is not in this dataset")
            name = key
        else:
            raise TypeError(f"index by int or name, got {type(key).__name__}")
        if self._cache is not None and name in self._cache:
            return self._cache[name]
        shape: Shape = load_shape(
            self.files[name], validate=self.validate
        )
        item = {"name": name, "shape": shape, "corr": self.load_corr(name, shape.n_verts)}
        if self._cache is not None:
            self._cache[name] = item
        return item

    def pair(self, a: int | str, b: int | str) -> dict[str, Any]:
        """Items of ``a`` (X) and ``b`` (Y) and their :class:`GroundTruth`: ``{"x", "y", "gt"}``."""
        x, y = self[a], self[b]
        gt = None
        if x["corr"] is not None and y["corr"] is not None:
            gt = ground_truth_map(x["corr"], y["corr"], y["shape"].n_verts)
        return {"x": x, "y": y, "gt": gt}

    def pairs(self, ordered: bool = True, include_self: bool = False) -> list[tuple[str, str]]:
        """:func:`pairs` of this dataset's names."""
        return pairs(self.names, ordered=ordered, include_self=include_self)

    def __repr__(self) -> str:
        return f"ShapeDataset({str(self.root)!r}, {len(self)} shapes)"
