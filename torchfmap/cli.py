"""The ``torchfmap`` command line: precompute bases, manage the cache, match (one pair, a list, a
collection), evaluate, transfer data, align, render and view maps, find symmetries.

A thin adapter over the library: it reads arguments and files, calls :func:`torchfmap.match`,
:func:`torchfmap.eval.evaluate_dataset` and :mod:`torchfmap.prepared`, and writes files. Every
check on options lives in the library. Nothing here imports torch before a command needs it, so
``--help`` and argument errors answer at once, and a classical ``match`` never imports it (the
classical pipeline runs on :mod:`torchfmap.classical`); ``match`` solves the bases in forked
processes, with a model while torch loads.

Maps on the command line speak the user's language: a map file has one line per SOURCE vertex,
line ``i`` holding the 0-based index of the TARGET vertex that source vertex ``i`` maps to.

Every user error (missing or unreadable file, bad map file, ``k`` too large, an option that does
not apply, …) ends with one line on stderr starting with ``torchfmap: error:`` and exit status 2.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .defaults import (CLASSICAL_DEFAULTS, CZO_DEFAULTS, MATCH_BASES, MODEL_BASIS_GUESS, MODEL_DEFAULTS,
                       MODEL_EIG_GUESS, PARTIAL_BASIS, REFINE_DEFAULTS, REFINEMENTS, SYMMETRY_K_FINAL,
                       check_partial_options, classical_basis_size, init_sizes, resolve_options)

__all__ = ["main", "read_map_file", "read_landmarks_file", "read_values_file", "CLIError"]

PROG = "torchfmap"
MESH_SUFFIXES = (".off", ".ply", ".obj")
# argparse destinations passed to torchfmap.match under the same names
_MATCH_OPTIONS = ("k_init", "k_final", "step", "descriptors", "refine", "w_desc", "w_lap", "w_dcomm", "w_orient",
                  "mask", "basis", "finetune_steps", "rotations", "prealign", "with_classical")


class CLIError(ValueError):
    """A user error reported as one ``torchfmap: error:`` line (exit status 2)."""


# --------------------------------------------------------------------------------------------- helpers


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        msg = f"{exc.filename}: {exc.strerror}"
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.split())


def _as_flags(msg: str) -> str:
    """A matcher message with its option names written as this command's flags."""
    msg = re.sub(r"\boption (\w+)", r"\1", msg)
    return re.sub(r"\b(" + "|".join(_MATCH_OPTIONS) + r")\b", lambda m: "--" + m.group(1).replace("_", "-"), msg)


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.2f} s" if seconds < 100 else f"{seconds / 60:.1f} min"


def _read_frozen(model: str | None) -> Any:
    """``--model`` read without torch (:func:`torchfmap.frozen.load_frozen`), once for the command:
    point clouds are prepared with its Laplacian's neighbour count before their bases are solved in
    the background, and :func:`_matcher` runs it. ``None``: no model, or a checkpoint only torch
    reads, or none at all (the matcher then reads it and says what is wrong)."""
    if model is None:
        return None
    from .frozen import load_frozen

    try:
        return load_frozen(model)
    except FileNotFoundError:
        return None


def _cloud_laplacian(frozen: Any) -> dict[str, Any]:
    """How point clouds are prepared for the model read by :func:`_read_frozen` (the
    ``cloud_neighbors`` and ``cloud_contacts`` options of :class:`~torchfmap.PreparedShape`)."""
    if frozen is None:
        return {}
    return {"cloud_neighbors": frozen.config["cloud_neighbors"], "cloud_contacts": frozen.config["cloud_contacts"]}


def _prepared_pair(source: str, target: str, cache: bool = True, partial: bool = False,
                   cloud: dict[str, Any] | None = None):
    """Load and prepare two shapes that must share a file format (the suffix decides); with
    ``partial``, the source at the target's scale (a part keeps its area fraction); ``cloud``:
    point-cloud options (:func:`_cloud_laplacian`)."""
    from .prepared import PreparedShape

    s_suf, t_suf = Path(source).suffix.lower(), Path(target).suffix.lower()
    for p in (source, target):
        if not Path(p).exists():
            raise CLIError(f"{p}: no such file")
    if s_suf != t_suf:
        raise CLIError(
            f"source and target have different file formats ({source}: '{s_suf or 'none'}', "
            f"{target}: '{t_suf or 'none'}'); convert one so both use the same format"
        )
    full = PreparedShape.load(target, cache=cache, **(cloud or {}))
    return PreparedShape.load(source, cache=cache, scale=full.scale if partial else None, **(cloud or {})), full


def read_map_file(path: str | os.PathLike, n_source: int, n_target: int) -> np.ndarray:
    """Read a map file written by ``torchfmap match`` and check it against the two shapes.

    Args:
        path: text file, one integer per line (blank lines ignored).
        n_source: vertices of the source (the file must have exactly this many lines).
        n_target: vertices of the target (every index must lie in ``[0, n_target)``).

    Returns:
        ``[n_source]`` int64 array: for each source vertex, its target vertex.

    Raises:
        CLIError: naming the file and the first problem (non-integer line, wrong length, out of range).
    """
    p = Path(path)
    if not p.exists():
        raise CLIError(f"{p}: no such map file")
    if p.is_dir():
        raise CLIError(f"{p}: is a directory, not a map file")
    values: list[int] = []
    with open(p, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            tok = line.strip()
            if not tok:
                continue
            try:
                values.append(int(tok))
            except ValueError:
                shown = tok if len(tok) <= 40 else tok[:37] + "..."
                raise CLIError(f"{p}:{lineno}: not a vertex index: {shown!r} (expected one integer per line)") from None
    arr = np.asarray(values, dtype=np.int64)
    if arr.size != n_source:
        raise CLIError(f"{p}: has {arr.size} entries but the source has {n_source} vertices (one line per source vertex)")
    bad = (arr < 0) | (arr >= n_target)
    if bad.any():
        i = int(np.argmax(bad))
        raise CLIError(
            f"{p}: {int(bad.sum())} indices are out of range for a target of {n_target} vertices "
            f"(first: line {i + 1} holds {int(arr[i])}; indices are 0-based)"
        )
    return arr


def _fields(path: Path, what: str):
    """``(line number, line, fields)`` of each line of a text file holding something, without
    ``#`` comments and blank lines."""
    if not path.is_file():
        raise CLIError(f"{path}: no such {what} file")
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        tok = line.split("#", 1)[0].split()
        if tok:
            yield lineno, line, tok


def read_landmarks_file(path: str | os.PathLike) -> np.ndarray:
    """``[L, 2]`` int64 ``(source vertex, target vertex)`` pairs from a file of ``i j`` lines
    (0-based; ``#`` comments and blank lines ignored). Ranges and repeats are checked against the
    shapes by :func:`torchfmap.prepared.landmark_vertices`."""
    p = Path(path)
    rows = []
    for lineno, line, tok in _fields(p, "landmarks"):
        try:
            if len(tok) != 2:
                raise ValueError
            rows.append((int(tok[0]), int(tok[1])))
        except ValueError:
            shown = line.strip() if len(line.strip()) <= 40 else line.strip()[:37] + "..."
            raise CLIError(f"{p}:{lineno}: expected 'i j' (a source and a target vertex index), got {shown!r}") from None
    if not rows:
        raise CLIError(f"{p}: no landmarks")
    return np.asarray(rows, dtype=np.int64)


def read_values_file(path: str | os.PathLike, n_rows: int, *, labels: bool = False, what: str = "values",
                     columns: tuple[int, ...] | None = None) -> np.ndarray:
    """Per-vertex values from a text file: one row per vertex, ``#`` comments and blank lines ignored.

    Args:
        path: the file; n_rows: vertices of the shape it belongs to (the file must have as many rows).
        labels: one integer per row (``[n_rows]`` int64); otherwise real numbers, the same count on
            every row (``[n_rows]`` for one column, else ``[n_rows, d]`` float64).
        what: the kind of file, for messages; columns: the column counts allowed (e.g. ``(3, 4)`` for colours).

    Raises:
        CLIError: naming the file, the line and the problem (not a number, a ragged row, NaN, the
            wrong number of rows).
    """
    p = Path(path)
    rows: list[list[float]] = []
    for lineno, line, tok in _fields(p, what):
        try:
            row = [int(t) for t in tok] if labels else [float(t) for t in tok]
        except ValueError:
            shown = line.strip() if len(line.strip()) <= 40 else line.strip()[:37] + "..."
            kind = "an integer label" if labels else "numbers"
            raise CLIError(f"{p}:{lineno}: expected {kind}, got {shown!r}") from None
        if labels and len(row) != 1:
            raise CLIError(f"{p}:{lineno}: expected one integer label per line, got {len(row)} fields")
        if rows and len(row) != len(rows[0]):
            raise CLIError(f"{p}:{lineno}: has {len(row)} columns but line 1 of the values has {len(rows[0])}")
        if not labels and not all(np.isfinite(row)):
            raise CLIError(f"{p}:{lineno}: not a finite number (NaN or infinity)")
        rows.append(row)
    if len(rows) != n_rows:
        raise CLIError(f"{p}: has {len(rows)} rows but the source has {n_rows} vertices (one row per vertex)")
    if columns is not None and len(rows[0]) not in columns:
        raise CLIError(f"{p}: has {len(rows[0])} columns; {what} need {' or '.join(map(str, columns))}")
    arr = np.asarray(rows, dtype=np.int64 if labels else np.float64)
    return arr[:, 0] if arr.shape[1] == 1 and (labels or columns is None) else arr


def _write_atomically(path: str | os.PathLike, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it to ``path``: an
    interrupted run leaves the old file or none, never half a file."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_map(path: str | os.PathLike, p2p: np.ndarray) -> None:
    _write_atomically(path, lambda fh: np.savetxt(fh, np.asarray(p2p, dtype=np.int64), fmt="%d"))


def _save_fmap(path: str, C) -> None:
    _write_atomically(path, lambda fh: np.save(fh, np.asarray(C, dtype=np.float64)))


# --------------------------------------------------------------------------------------------- parser


def _add_picture_arguments(p: argparse.ArgumentParser, output: str, up_help: str) -> None:
    """SOURCE TARGET MAP.txt -o OUTPUT [--title] [--up]: what ``render`` and ``view`` both read
    (through :func:`_shapes_and_map`)."""
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("target", metavar="TARGET")
    p.add_argument("map", metavar="MAP.txt")
    p.add_argument("-o", "--output", required=True, metavar=output)
    p.add_argument("--title", default=None)
    p.add_argument("--up", default="y", choices=["x", "y", "z"], help=up_help)


def _sizes(text: str) -> tuple[int, ...]:
    """``--k-init``: one size or comma-separated sizes."""
    try:
        return init_sizes(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_match_options(p: argparse.ArgumentParser) -> None:
    c, r = CLASSICAL_DEFAULTS, REFINE_DEFAULTS
    g = p.add_argument_group("classical pipeline (refused with --model)")
    g.add_argument("--k-init", type=_sizes, metavar="K[,K...]",
                   help="size of the solved map; several sizes, comma-separated, are each solved and refined and the "
                        f"map closest to an isometry is kept (default {','.join(map(str, c['k_init']))}; with --partial "
                        "one size, default 30)")
    g.add_argument("--descriptors", choices=["wks", "hks", "wks+hks"], help=f"spectral descriptors (default {c['descriptors']})")
    g.add_argument("--w-desc", type=float, metavar="W", help=f"descriptor preservation weight (default {c['w_desc']:g})")
    g.add_argument("--w-lap", type=float, metavar="W", help=f"Laplacian commutativity weight (default {c['w_lap']:g})")
    g.add_argument("--w-dcomm", type=float, metavar="W", help=f"descriptor commutativity weight (default {c['w_dcomm']:g})")
    g.add_argument("--w-orient", type=float, metavar="W", help=f"orientation preservation weight (default {c['w_orient']:g})")
    g.add_argument("--mask", choices=["difference", "resolvent"], help=f"Laplacian commutativity mask (default {c['mask']})")
    g.add_argument("--basis", choices=list(MATCH_BASES),
                   help="basis the map is solved and refined in: laplacian (default), cmh (coordinate manifold "
                        "harmonics: the eigenbasis plus the coordinates), cmm (compressed manifold modes; slow)")
    g = p.add_argument_group("learned model")
    g.add_argument("--model", default=None, metavar="NAME_OR_PATH",
                   help="use a learned model instead of the classical pipeline: 'pretrained' (shipped, WKS input), "
                        "'faust_r_xyz' (shipped, xyz input), 'pretrained_partial' (shipped, fine-tuned on parts, "
                        "for --partial), 'pretrained_pointcloud' (shipped, trained on point clouds, for two face-less "
                        "point clouds) or a checkpoint from train.py")
    g.add_argument("--finetune-steps", type=int, metavar="N",
                   help="test-time adaptation: at most N fine-tuning steps of the unsupervised loss on this pair, "
                        "keeping the weights whose maps are closest to area-preserving bijections and stopping after 5 "
                        "steps without progress; the original map is kept when it scores better after ZoomOut "
                        f"(default {MODEL_DEFAULTS['finetune_steps']}: none; 30 is a good value)")
    g.add_argument("--rotations", type=int, metavar="N",
                   help="test-time search over N orientations of each shape about the model's up axis, the candidates "
                        "compared by ||C^T C - I|| after ZoomOut (default 1: none; for xyz-input models such as "
                        "faust_r_xyz; refused for WKS input, which does not depend on orientation)")
    g.add_argument("--prealign", action="store_true", default=None,
                   help="for xyz-input models (faust_r_xyz) and shapes in any orientation: also try the best rigid "
                        "ICP fits of each shape onto the other, and keep the map that is closest to an isometry after "
                        "ZoomOut (refused for WKS input)")
    g.add_argument("--with-classical", action="store_true", default=None,
                   help="also run the classical pipeline and keep the map closer to an isometry (smaller ||C^T C - I||)")
    g = p.add_argument_group("refinement (both paths)")
    g.add_argument("--refine", choices=list(REFINEMENTS),
                   help="refinement (default zoomout; with --model, features: the network's map refined with its "
                        "features, unless --k-final, --step, --rotations, --prealign or --landmarks ask for zoomout "
                        "or a mesh-trained model meets a point cloud)")
    g.add_argument("--k-final", type=int, metavar="K",
                   help=f"size after ZoomOut (default {r['classical']['k_final']}; with --model min(200, max(100, 2k)) "
                        "for the model's k)")
    g.add_argument("--step", type=int, metavar="N",
                   help=f"ZoomOut step (default {r['classical']['step']}; with --model {r['model']['step']})")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the cache")


def _match_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The matcher's options the user gave (the library supplies the defaults), refused at once
    where they do not apply (:func:`torchfmap.defaults.resolve_options`, no torch needed)."""
    given = {name: getattr(args, name) for name in _MATCH_OPTIONS if getattr(args, name, None) is not None}
    try:
        if getattr(args, "partial", None):
            check_partial_options(given, getattr(args, "landmarks", None) is not None)
            given["partial"] = True
            return given
        resolve_options(args.model is not None, given)
    except ValueError as exc:
        raise CLIError(_as_flags(_one_line(exc))) from None
    return given


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``torchfmap`` command."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Functional maps for non-rigid shape correspondence.",
        epilog="Map files: line i holds the 0-based index of the TARGET vertex that SOURCE vertex i maps to.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("precompute", help="compute and cache the spectral bases of every mesh in a folder",
                       description="Compute the Laplace-Beltrami basis of every mesh (off/ply/obj, searched "
                                   "recursively) in FOLDER, as match and eval use it (unit area, centred), "
                                   "and store it in the cache. Already cached bases are skipped.")
    p.add_argument("folder", metavar="FOLDER")
    p.add_argument("--k", type=int, default=128, help="number of eigenpairs (default 128; match uses up to k-final, "
                                                      "200 with the pretrained model)")
    p.add_argument("--cache-dir", default=None, metavar="DIR", help="cache directory (default $TORCHFMAP_CACHE or ~/.cache/torchfmap)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="parallel processes (default 1)")

    p = sub.add_parser("cache", help="show or clear the cache")
    p.add_argument("action", choices=["path", "clear"])
    p.add_argument("--cache-dir", default=None, metavar="DIR")

    p = sub.add_parser("match", help="compute a point map from SOURCE to TARGET (or for every pair of a list)",
                       description="Match SOURCE to TARGET; writes one line per source vertex, the 0-based "
                                   "index of its target vertex. With --pairs FILE (one 'SOURCE TARGET' per "
                                   "line), match every pair in one process, each shape prepared once, and "
                                   "write OUT_DIR/<source stem>__<target stem>.txt.")
    p.add_argument("source", metavar="SOURCE", nargs="?")
    p.add_argument("target", metavar="TARGET", nargs="?")
    p.add_argument("-o", "--output", required=True, metavar="MAP.txt|OUT_DIR", help="map file to write (a folder with --pairs)")
    p.add_argument("--pairs", default=None, metavar="FILE",
                   help="match every 'SOURCE TARGET' line of FILE (paths relative to the current folder, else to FILE's)")
    p.add_argument("--partial", action="store_true", default=None,
                   help="SOURCE is a part of TARGET (a cut, a scan with holes): partial functional map "
                        "(Rodola et al. 2017), SOURCE kept at TARGET's scale; line i is the TARGET vertex of "
                        "SOURCE vertex i")
    p.add_argument("--landmarks", default=None, metavar="LM.txt",
                   help="known correspondences, one 'i j' per line: SOURCE vertex i corresponds to TARGET vertex j "
                        "(0-based); used as descriptors and constraints of the solve and kept through ZoomOut")
    p.add_argument("--save-fmap", default=None, metavar="C.npy",
                   help="also write the functional map: a [k, k] float64 matrix taking spectral coefficients of a "
                        "function on TARGET to those of its pull-back on SOURCE (a_source = C a_target), in the "
                        "eigenbases of the unit-area, centred shapes")
    _add_match_options(p)

    p = sub.add_parser("transfer", help="carry labels, functions, colours or texture coordinates from SOURCE to TARGET",
                       description="Carry per-vertex data of SOURCE to TARGET through a map: computed (the same "
                                   "options as match) or given by --map. Writes one row per TARGET vertex, or, for "
                                   "--colors and --uv with a mesh file as output, TARGET coloured or textured.")
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("target", metavar="TARGET")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="file to write: text (one row per TARGET vertex); with --colors a .ply/.obj/.off mesh "
                        "is TARGET with vertex colours, with --uv an .obj is TARGET with texture coordinates")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--labels", metavar="L.txt", help="one integer label per SOURCE vertex (a segmentation)")
    g.add_argument("--function", metavar="F.txt", help="real values per SOURCE vertex, one or several columns")
    g.add_argument("--colors", nargs="?", const="", metavar="C.txt",
                   help="RGB or RGBA per SOURCE vertex (0-1 floats or 0-255 integers); without a file, the "
                        "vertex colours of the SOURCE mesh")
    g.add_argument("--uv", metavar="UV.txt", help="texture coordinates (u v) per SOURCE vertex")
    p.add_argument("--map", default=None, metavar="MAP.txt",
                   help="a SOURCE -> TARGET map (as match writes it) instead of computing one")
    p.add_argument("--via", default=None, choices=["pointmap", "fmap"],
                   help="pointmap: each TARGET vertex takes the value of its SOURCE vertex (exact values; default, "
                        "the more accurate on FAUST_r, benchmarks/transfer.py); fmap: through the functional "
                        "map (labels as indicator functions, then arg-max; smooth)")
    p.add_argument("--k", type=int, default=None, metavar="K",
                   help="size of the functional map built from --map for --via fmap (default 100)")
    p.add_argument("--partial", action="store_true", default=None,
                   help="TARGET is a part of SOURCE (a cut, a scan with holes): the map is computed by the "
                        "partial matcher, TARGET -> SOURCE")
    p.add_argument("--landmarks", default=None, metavar="LM.txt",
                   help="known correspondences, one 'i j' per line: SOURCE vertex i corresponds to TARGET vertex j")
    _add_match_options(p)

    p = sub.add_parser("view", help="write an interactive HTML viewer of a correspondence",
                       description="Write one self-contained HTML file (no network needed to open it): SOURCE and "
                                   "TARGET side by side, TARGET coloured through the map, both rotatable and "
                                   "zoomable; clicking a SOURCE vertex marks its image on TARGET.")
    _add_picture_arguments(p, "VIEW.html", "axis drawn upwards at first (default y)")

    p = sub.add_parser("align", help="move SOURCE rigidly onto TARGET (ICP, no correspondences needed)",
                       description="Rigid alignment of SOURCE onto TARGET by ICP (point-to-plane, nearest points on "
                                   "TARGET's surface), started from 24 rotations and keeping the best, optionally "
                                   "trimmed for partial overlap and with a uniform scale. Writes SOURCE moved "
                                   "(same vertices and faces, in TARGET's frame).")
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("target", metavar="TARGET")
    p.add_argument("-o", "--output", required=True, metavar="ALIGNED.off")
    p.add_argument("--starts", type=int, default=24, metavar="N",
                   help="initial rotations tried (default 24, the rotations of a cube; 1: local ICP from the pose given)")
    p.add_argument("--trim", type=float, default=None, metavar="FRACTION",
                   help="drop this fraction of the worst pairs at each iteration (for partial overlap, e.g. 0.3)")
    p.add_argument("--scale", action="store_true", help="also fit a uniform scale")
    p.add_argument("--max-iter", type=int, default=100, metavar="N", help="ICP iterations (default 100)")

    p = sub.add_parser("match-collection", help="maps between every ordered pair of a folder of shapes, made consistent",
                       description="Match every ordered pair of the meshes in DIR (off/ply/obj, not recursive), each "
                                   "shape prepared once, then make the maps cycle-consistent by Consistent ZoomOut "
                                   "(Huang et al. 2020) on their functional map network. Writes "
                                   "OUT_DIR/<a>__<b>.txt for every ordered pair: line i is the vertex of b that "
                                   "vertex i of a maps to.")
    p.add_argument("folder", metavar="DIR")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR")
    p.add_argument("--pairwise-only", action="store_true",
                   help="write the pairwise maps, without the synchronisation")
    p.add_argument("--png", default=None, metavar="PICTURE.png",
                   help="also draw every shape coloured by the first one's coordinates through the maps "
                        "(at most 8 shapes drawn)")
    _add_match_options(p)

    p = sub.add_parser("symmetry", help="find the intrinsic mirror image of every vertex of a mesh",
                       description="Compute the intrinsic (left-right) symmetry of SHAPE through an "
                                   "orientation-reversing functional map of the shape to itself, refined by "
                                   "ZoomOut. Writes one line per vertex: the 0-based index of its mirror vertex.")
    p.add_argument("shape", metavar="SHAPE")
    p.add_argument("-o", "--output", required=True, metavar="SYM.txt")
    p.add_argument("--asymmetry", default=None, metavar="ASYM.txt",
                   help="also write each vertex's asymmetry: mean |d(x, y) - d(s(x), s(y))| over sample points y, "
                        "geodesic distances / sqrt(area) (0 where the shape is its own mirror image)")
    p.add_argument("--no-cache", action="store_true", help="do not read or write the cache")

    p = sub.add_parser("eval", help="evaluate maps on a dataset with ground truth",
                       description="Evaluate on a dataset in the standard layout (DATASET_DIR/off/*.off, "
                                   "DATASET_DIR/corres/*.vts; without corres/ and with equal vertex counts, "
                                   "identity ground truth). Errors are geodesic distances on the target "
                                   "divided by sqrt(area), reported x100.")
    p.add_argument("dataset", metavar="DATASET_DIR")
    p.add_argument("--pairs", default=None, metavar="FILE", help="pairs file, two names per line (default: "
                   "DATASET_DIR/test_pairs.txt if present, else all ordered pairs)")
    p.add_argument("--split", default=None, choices=["test", "all"],
                   help="instead, all ordered pairs of the FAUST split (test: 080-099, all: 000-099)")
    p.add_argument("--shapes-dir", default="off", metavar="NAME", help="sub-folder holding the shapes (default off)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate only the first N pairs")
    p.add_argument("--plot", default="pck.png", metavar="PCK.png", help="accuracy curve to write (default ./pck.png)")
    p.add_argument("--maps-dir", default=None, metavar="DIR",
                   help="evaluate precomputed maps DIR/SOURCE__TARGET.txt instead of matching")
    p.add_argument("--geodesics", default="exact", choices=["exact", "heat"],
                   help="geodesic distances: exact (MMP, as published tables; default) or the heat method "
                        "(faster on large meshes, reads about 9%% low on FAUST_r)")
    _add_match_options(p)

    p = sub.add_parser("render", help="draw a correspondence as a PNG",
                       description="Source coloured by its xyz coordinates, target by those colours pulled "
                                   "through the map, side by side, same camera.")
    _add_picture_arguments(p, "PICTURE.png", "axis drawn upwards (default y)")
    p.add_argument("--azimuth", type=float, default=0.0, help="turn about the up axis, degrees (default 0: front)")
    return parser


# --------------------------------------------------------------------------------------------- commands


def _basis_size(args: argparse.Namespace) -> int:
    """The basis the match will need, as far as it is known before torch loads (for a model, the
    size the shipped models need; a larger need is solved when the model is read)."""
    if getattr(args, "partial", None):
        return max(PARTIAL_BASIS, args.k_final or 0)
    if args.model is not None:
        zoomout = (resolve_options(True, _match_kwargs(args))["refine"] == "zoomout"
                   or getattr(args, "landmarks", None) is not None)
        return max(MODEL_BASIS_GUESS if zoomout else MODEL_EIG_GUESS, args.k_final or 0)
    return classical_basis_size(resolve_options(False, _match_kwargs(args)))


def _zoomout_samples(args: argparse.Namespace) -> int | None:
    """The farthest-point samples the match's ZoomOut will draw on each shape (``None``: none)."""
    if getattr(args, "partial", None):
        return None
    opts = resolve_options(args.model is not None, _match_kwargs(args))
    return opts["zoomout_samples"] if opts["refine"] == "zoomout" else None


def _matcher(args: argparse.Namespace, shapes: Sequence, frozen: Any = None) -> Any:
    """``torchfmap.match`` with this command's options, imported while the bases (and ZoomOut's
    samples, a model's gradient operators, a hybrid model's elastic bases) of ``shapes`` are
    computed in forked processes. The classical path never imports torch, nor a model frozen into
    numpy (:mod:`torchfmap.frozen`; ``frozen``: the one the caller read by :func:`_read_frozen`,
    else it is read here); a model whose options need torch imports it there (torch takes about as
    long to load as two bases to solve)."""
    from .prepared import bases_in_background

    k = _basis_size(args)
    kwargs = _match_kwargs(args)
    # a hybrid model's elastic bases: read only between two meshes, and not by partial matching
    meshes = all(s.faces is not None for s in shapes)
    hybrid = frozen is not None and meshes and not kwargs.get("partial")
    elastic = int(frozen.config.get("k_elastic") or 0) if hybrid else 0
    with bases_in_background(shapes, k, _zoomout_samples(args), gradients=args.model is not None, elastic=elastic):
        from .matching import match, model_needs_torch

        model = None
        if args.model is not None:
            if not kwargs.get("partial") and not model_needs_torch(resolve_options(True, kwargs)):
                model = frozen if frozen is not None else _read_frozen(args.model)
            if model is None:
                from .learned import load_model

                model = load_model(args.model)

    def run(source, target, **extra):
        try:
            return match(source, target, model, cache=not args.no_cache, **kwargs, **extra)
        except ValueError as exc:
            raise CLIError(_as_flags(_one_line(exc))) from None

    return run


def cmd_match(args: argparse.Namespace) -> int:
    _match_kwargs(args)  # an option that does not apply fails here, before any work
    if args.pairs is not None:
        return _match_pairs(args)
    if args.source is None or args.target is None:
        raise CLIError("match needs SOURCE and TARGET, or --pairs FILE")
    t_all = time.perf_counter()
    frozen = _read_frozen(args.model)
    source, target = _prepared_pair(args.source, args.target, cache=not args.no_cache, partial=bool(args.partial),
                                    cloud=_cloud_laplacian(frozen))
    landmarks = None
    if args.landmarks is not None:
        from .prepared import landmark_vertices

        landmarks = read_landmarks_file(args.landmarks)
        try:
            landmark_vertices(landmarks, source, target)
        except ValueError as exc:
            raise CLIError(f"{args.landmarks}: {_one_line(exc)}") from None
    t_load = time.perf_counter() - t_all
    for what, path, s in (("source", args.source, source), ("target", args.target, target)):
        kept = "" if s.n_verts == s.n_original else f" (solved on {s.n_verts} of them)"
        print(f"{what} {path}: {s.n_original} vertices{kept}, {s.shape.n_faces} faces")
    if landmarks is not None:
        print(f"landmarks {args.landmarks}: {landmarks.shape[0]} pairs")
    t0 = time.perf_counter()
    run = _matcher(args, (source, target), frozen)
    t_import = time.perf_counter() - t0
    res = run(source, target, **({} if landmarks is None else {"landmarks": landmarks}))
    if res.membership is not None:
        print(f"  partial: the source covers about {100 * float(np.mean(res.membership > 0.5)):.0f} % of the target's "
              "vertices (estimated region)")
    if res.scores:
        what = "metric distortion + orientation" if res.membership is not None else "||C^T C - I||"
        print(f"  candidates ({what}, smaller is kept): "
              + ", ".join(f"{k} {v:.3f}" for k, v in res.scores.items()) + f" -> kept {min(res.scores, key=res.scores.get)}")
    t0 = time.perf_counter()
    _write_map(args.output, res.p2p_s2t)
    if args.save_fmap:
        _save_fmap(args.save_fmap, res.fmap_t2s)
    t_write = time.perf_counter() - t0
    timings = {"load": t_load, "start-up": t_import, **res.timings, "write": t_write}
    for name, sec in timings.items():
        print(f"  {name:<12s} {_fmt_s(sec):>10s}")
    print(f"  {'total':<12s} {_fmt_s(time.perf_counter() - t_all):>10s}")
    hit = np.unique(res.p2p_s2t).size
    print(f"wrote {args.output}: {res.p2p_s2t.shape[0]} lines (target vertex of each source vertex; "
          f"{hit} of {target.n_original} target vertices hit; {res.method})")
    if args.save_fmap:
        print(f"wrote {args.save_fmap}: {tuple(res.fmap_t2s.shape)} functional map, target coefficients -> source coefficients")
    return 0


def _read_pair_list(path: str) -> list[tuple[str, str]]:
    """``(source, target)`` paths from a pairs file (``#`` comments and blank lines ignored)."""
    p = Path(path)
    out = []
    for lineno, _, tok in _fields(p, "pairs"):
        if len(tok) != 2:
            raise CLIError(f"{p}:{lineno}: expected 'SOURCE TARGET', got {len(tok)} fields")
        resolved = []
        for t in tok:
            cand = Path(t) if Path(t).is_absolute() or Path(t).exists() else p.parent / t
            if not cand.exists():
                raise CLIError(f"{p}:{lineno}: {t}: no such file")
            resolved.append(str(cand))
        out.append((resolved[0], resolved[1]))
    if not out:
        raise CLIError(f"{p}: no pairs")
    return out


def _match_pairs(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .prepared import PreparedShape

    if args.source is not None or args.target is not None:
        raise CLIError("give SOURCE TARGET or --pairs FILE, not both")
    if args.save_fmap:
        raise CLIError("--save-fmap writes one matrix; it does not apply to --pairs")
    if args.landmarks:
        raise CLIError("--landmarks holds vertices of one pair; it does not apply to --pairs")
    if args.partial:
        raise CLIError("--partial matches one part to one full shape; it does not apply to --pairs")
    pair_list = _read_pair_list(args.pairs)
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise CLIError(f"{out_dir}: exists and is not a folder (with --pairs, -o names the output folder)")
    names: dict[str, str] = {}
    for a, b in pair_list:
        name = f"{Path(a).stem}__{Path(b).stem}.txt"
        if names.setdefault(name, f"{a} {b}") != f"{a} {b}":
            raise CLIError(f"pairs '{names[name]}' and '{a} {b}' would both write {out_dir / name}")
    t_all = time.perf_counter()
    prepared: dict[str, PreparedShape] = {}
    frozen = _read_frozen(args.model)
    cloud = _cloud_laplacian(frozen)
    for path in dict.fromkeys(p for pr in pair_list for p in pr):
        prepared[path] = PreparedShape.load(path, cache=not args.no_cache, **cloud)
    print(f"{len(pair_list)} pairs of {len(prepared)} shapes from {args.pairs} -> {out_dir}/")
    # The first four shapes the pairs name: what the background children solve while torch loads
    # (the others are solved as the batch reaches them, under its progress bar).
    run = _matcher(args, list(prepared.values())[:4], frozen)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods: dict[str, int] = defaultdict(int)
    with tqdm(pair_list, unit="pair", desc="match", file=sys.stderr, dynamic_ncols=True) as bar:
        for a, b in bar:
            bar.set_postfix_str(f"{Path(a).stem}->{Path(b).stem}", refresh=False)
            res = run(prepared[a], prepared[b])
            _write_map(out_dir / f"{Path(a).stem}__{Path(b).stem}.txt", res.p2p_s2t)
            methods[res.method] += 1
    wall = time.perf_counter() - t_all
    print(f"wrote {len(pair_list)} maps to {out_dir}/ in {_fmt_s(wall)} ({_fmt_s(wall / len(pair_list))} a pair; "
          + ", ".join(f"{n} {m}" for m, n in methods.items()) + ")")
    return 0


def _shapes_and_map(args: argparse.Namespace):
    """``(source, target, p2p, title)`` of the commands that draw a map file: the shapes as the
    files have them (the map file's vertices), the map checked against them."""
    from .shape import load_shape

    for p in (args.source, args.target):
        if not Path(p).exists():
            raise CLIError(f"{p}: no such file")
    source, target = load_shape(args.source, validate=False), load_shape(args.target, validate=False)
    p2p = read_map_file(args.map, source.n_verts, target.n_verts)
    return source, target, p2p, args.title if args.title is not None else f"{source.name} -> {target.name}"


def cmd_render(args: argparse.Namespace) -> int:
    from .viz import render_correspondence

    t0 = time.perf_counter()
    source, target, p2p, title = _shapes_and_map(args)
    render_correspondence(source, target, p2p, args.output, title=title, up=args.up, azimuth=args.azimuth)
    print(f"wrote {args.output} ({_fmt_s(time.perf_counter() - t0)})")
    return 0


def cmd_cache(args: argparse.Namespace) -> int:
    from .cache import cache_dir, clear_cache

    if args.action == "path":
        print(cache_dir(args.cache_dir))
    else:
        d = cache_dir(args.cache_dir)
        n = clear_cache(args.cache_dir)
        print(f"removed {n} cache entr{'y' if n == 1 else 'ies'} from {d}")
    return 0


def _precompute_one(path: str, k: int, cache_dir: str | None) -> tuple[str, str, int, float, str]:
    """Worker: ``(path, status, n_verts, seconds, message)``, status ``computed``/``cached``/``failed``."""
    t0 = time.perf_counter()
    try:
        from .prepared import PreparedShape

        shape = PreparedShape.load(path, cache_dir=cache_dir)  # match and eval prepare shapes the same way
        shape.check_k(k, "--k")
        if shape.cached_basis(k) is not None:
            return path, "cached", shape.n_verts, time.perf_counter() - t0, ""
        shape.basis_arrays(k)
        return path, "computed", shape.n_verts, time.perf_counter() - t0, ""
    except (ValueError, OSError) as exc:  # ShapeError is a ValueError
        return path, "failed", 0, time.perf_counter() - t0, f"{path}: {_one_line(exc)}"


def cmd_precompute(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .cache import cache_dir

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CLIError(f"{folder}: no such folder")
    if args.k < 1:
        raise CLIError(f"--k must be at least 1, got {args.k}")
    if args.workers < 1:
        raise CLIError(f"--workers must be at least 1, got {args.workers}")
    files = sorted(str(p) for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise CLIError(f"{folder}: no mesh files (.off, .ply, .obj) found")
    cdir = str(cache_dir(args.cache_dir))
    print(f"{len(files)} meshes in {folder}; k = {args.k}; cache {cdir}")
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(files), unit="mesh", desc="bases", file=sys.stderr, dynamic_ncols=True)
    try:
        if args.workers == 1:
            for f in files:
                results.append(_precompute_one(f, args.k, cdir))
                bar.set_postfix_str(f"{Path(f).name} {results[-1][1]}", refresh=False)
                bar.update()
        else:
            results = _precompute_pool(files, args.k, cdir, args.workers, bar)
    finally:
        bar.close()
    counts: dict[str, int] = defaultdict(int)
    for r in results:
        counts[r[1]] += 1
    wall = time.perf_counter() - t0
    computed = [r for r in results if r[1] == "computed"]
    print(f"done in {_fmt_s(wall)}: {counts['computed']} computed"
          + (f" ({_fmt_s(sum(r[3] for r in computed) / len(computed))} each)" if computed else "")
          + f", {counts['cached']} already cached, {counts['failed']} failed")
    failed = [r for r in results if r[1] == "failed"]
    for r in failed:
        print(f"  failed: {r[4]}")
    if args.cache_dir is not None:
        default = os.environ.get("TORCHFMAP_CACHE")
        if default is None or Path(default).resolve() != Path(cdir).resolve():
            print(f"note: set TORCHFMAP_CACHE={cdir} so that match and eval read this cache")
    if failed:
        raise CLIError(f"{len(failed)} of {len(files)} meshes failed; first: {failed[0][4]}")
    return 0


def _precompute_pool(files: list[str], k: int, cdir: str, workers: int, bar) -> list:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Split the cores between the workers (children read these when numpy/torch load).
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {n: os.environ.get(n) for n in names}
    os.environ.update({n: threads for n in names})
    results = []
    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(files)), mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_precompute_one, f, k, cdir) for f in files]
            try:
                for fut in as_completed(futures):
                    r = fut.result()
                    results.append(r)
                    bar.set_postfix_str(f"{Path(r[0]).name} {r[1]}", refresh=False)
                    bar.update()
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v
    order = {f: i for i, f in enumerate(files)}
    return sorted(results, key=lambda r: order[r[0]])


def _eval_pairs(args: argparse.Namespace, all_names) -> list[tuple[str, str]]:
    """The pairs to evaluate; ``all_names()`` lists the dataset's shapes (only called when needed)."""
    from .data.datasets import faust_split, pairs, read_pairs_file

    if args.pairs is not None and args.split is not None:
        raise CLIError("give --pairs or --split, not both")
    if args.pairs is not None:
        if not Path(args.pairs).is_file():
            raise CLIError(f"{args.pairs}: no such pairs file")
        out = read_pairs_file(args.pairs)
    elif args.split is not None:
        out = pairs(faust_split(args.split))
    elif (Path(args.dataset) / "test_pairs.txt").is_file():
        out = read_pairs_file(Path(args.dataset) / "test_pairs.txt")
    else:
        out = pairs(all_names())
    if args.limit is not None:
        if args.limit < 1:
            raise CLIError(f"--limit must be at least 1, got {args.limit}")
        out = out[: args.limit]
    if not out:
        raise CLIError("no pairs to evaluate")
    return out


def cmd_eval(args: argparse.Namespace) -> int:
    from .data.datasets import ShapeDataset
    from .eval import evaluate_dataset, pck_curve
    from .viz import plot_pck

    if args.maps_dir is None:
        _match_kwargs(args)  # an option that does not apply fails here, before any work
    root = Path(args.dataset)
    if not root.is_dir():
        raise CLIError(f"{root}: no such dataset folder")
    if not (root / args.shapes_dir).is_dir():
        raise CLIError(f"{root}: has no {args.shapes_dir}/ folder of shapes (expected {root / args.shapes_dir})")
    has_corr = (root / "corres").is_dir()
    pair_list = _eval_pairs(args, lambda: ShapeDataset(
        root, shape_dir=args.shapes_dir, same_connectivity=not has_corr, cache=False).names)
    if args.maps_dir is not None:
        maps = Path(args.maps_dir)
        if not maps.is_dir():
            raise CLIError(f"{maps}: no such maps folder")
        given = {k for k, v in vars(args).items() if k in _MATCH_OPTIONS and v is not None} | ({"model"} if args.model else set())
        if given:
            raise CLIError(f"--{sorted(given)[0].replace('_', '-')} applies to matching, not to --maps-dir (maps are read)")
        for a, b in pair_list:  # fail before any work when a map is missing
            if not (maps / f"{a}__{b}.txt").is_file():
                raise CLIError(f"{maps / f'{a}__{b}.txt'}: no such map file (maps are named SOURCE__TARGET.txt)")

        def mapper(source, target, sname, tname):
            return read_map_file(maps / f"{sname}__{tname}.txt", source.n_original, target.n_original)
    else:
        run = None

        def mapper(source, target, sname, tname):
            nonlocal run
            if run is None:
                run = _matcher(args, (source, target), _read_frozen(args.model))
            return run(source, target).p2p_s2t
    print(f"{len(pair_list)} pairs of {len({n for pr in pair_list for n in pr})} shapes from {root}"
          + ("" if has_corr else " (no corres/: identity ground truth)")
          + (f"; maps from {args.maps_dir}" if args.maps_dir else "") + f"; {args.geodesics} geodesics")
    t_start = time.perf_counter()
    ev = evaluate_dataset(root, pair_list, mapper, shapes_dir=args.shapes_dir, method=args.geodesics)
    per_pair, n = ev.per_pair, len(pair_list)
    what = "maps read" if args.maps_dir else "matching"
    print()
    print(f"{'pairs':>6s}  {'mean x100':>10s}  {'median x100':>11s}  {'s/pair':>8s}")
    print(f"{n:>6d}  {100 * per_pair.mean():>10.2f}  {100 * np.median(per_pair):>11.2f}  "
          f"{(ev.match_seconds + ev.eval_seconds) / n:>8.2f}")
    print(f"(per-pair mean {args.geodesics} geodesic error / sqrt(area); {what} {ev.match_seconds / n:.2f} s/pair, "
          f"geodesic evaluation {ev.eval_seconds / n:.2f} s/pair, total {_fmt_s(time.perf_counter() - t_start)})")
    worst = int(np.argmax(per_pair))
    print(f"worst pair: {pair_list[worst][0]} -> {pair_list[worst][1]} ({100 * per_pair[worst]:.2f})")
    label = f"model {args.model}" if args.model and not args.maps_dir else (
        f"maps {Path(args.maps_dir).name}" if args.maps_dir else f"{args.descriptors or 'wks'} + {args.refine or 'zoomout'}")
    plot_pck({f"{label}, {n} pairs, mean {100 * per_pair.mean():.2f}": pck_curve(ev.errors)}, args.plot,
             title=f"{root.name}: accuracy")
    print(f"wrote {args.plot}")
    return 0


def _source_colors(path: str, n: int) -> np.ndarray:
    """The per-vertex colours of a mesh file, ``[n, 4]`` uint8."""
    import trimesh

    geom = trimesh.load(path, process=False, maintain_order=True)
    visual = getattr(geom, "visual", None)
    if getattr(visual, "kind", None) != "vertex":
        raise CLIError(f"{path}: has no vertex colours; give them with --colors C.txt")
    colors = np.asarray(visual.vertex_colors)
    if colors.shape[0] != n:
        raise CLIError(f"{path}: has {colors.shape[0]} vertex colours for {n} vertices")
    return colors


def _write_obj_uv(fh, verts: np.ndarray, faces: np.ndarray | None, uv: np.ndarray) -> None:
    fh.write(b"# written by torchfmap transfer: vertex i has texture coordinate i\n")
    np.savetxt(fh, verts, fmt="v %.9g %.9g %.9g")
    np.savetxt(fh, uv[:, :2], fmt="vt %.9g %.9g")
    if faces is not None:
        f = faces + 1
        np.savetxt(fh, np.repeat(f, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")


def cmd_transfer(args: argparse.Namespace) -> int:
    from .shape import load_shape

    t0 = time.perf_counter()
    if args.map is not None:
        given = sorted({k for k, v in vars(args).items() if k in _MATCH_OPTIONS and v is not None}
                       | ({"model"} if args.model else set()) | ({"landmarks"} if args.landmarks else set())
                       | ({"partial"} if args.partial else set()))
        if given:
            raise CLIError(f"--{given[0].replace('_', '-')} applies to a computed map, not to --map (the map is read)")
    else:
        _match_kwargs(args)  # an option that does not apply fails here, before any work
    if args.k is not None and (args.via != "fmap" or args.map is None):
        raise CLIError("--k applies to --via fmap with --map (a computed map has its own size, --k-final)")
    out = Path(args.output)
    mesh_out = out.suffix.lower() in MESH_SUFFIXES
    if mesh_out and args.colors is None and args.uv is None:
        raise CLIError(f"{out}: a mesh file is written for --colors or --uv only; write labels and functions to a "
                       "text file")
    if args.uv is not None and mesh_out and out.suffix.lower() != ".obj":
        raise CLIError(f"{out}: texture coordinates are written to an .obj mesh (or a text file)")
    frozen = _read_frozen(args.model)
    T, S = _prepared_pair(args.target, args.source, cache=not args.no_cache, partial=bool(args.partial),
                          cloud=_cloud_laplacian(frozen))
    n_s = S.n_original
    kind = "labels" if args.labels else "function" if args.function else "colors" if args.colors is not None else "uv"
    if args.labels:
        values = read_values_file(args.labels, n_s, labels=True, what="labels")
    elif args.function:
        values = read_values_file(args.function, n_s, what="function")
    elif args.colors is not None:
        values = (_source_colors(args.source, n_s) if args.colors == ""
                  else read_values_file(args.colors, n_s, what="colour", columns=(3, 4)))
    else:
        values = read_values_file(args.uv, n_s, what="texture coordinate", columns=(2,))
    integer_colors = kind == "colors" and (values.dtype == np.uint8 or values.max() > 1.0)
    print(f"{kind} of {args.source} ({n_s} vertices) -> {args.target} ({T.n_original} vertices)")
    from .transfers import DEFAULT_VIA, transfer

    via = args.via or DEFAULT_VIA
    if args.map is not None:
        p2p = read_map_file(args.map, n_s, T.n_original)
        result, how = None, f"map {args.map}"
    else:
        # The match runs TARGET -> SOURCE: its point map and functional map are the ones a transfer reads.
        extra = {} if args.landmarks is None else {"landmarks": read_landmarks_file(args.landmarks)[:, ::-1]}
        run = _matcher(args, [T, S], frozen)
        t_match = time.perf_counter()
        result = run(T, S, **extra)
        p2p, how = None, f"map computed ({result.method}, {_fmt_s(time.perf_counter() - t_match)})"
    try:
        moved = transfer(values, S, T, labels=kind == "labels", map_s2t=p2p, result=result, via=via, k=args.k,
                         cache=not args.no_cache)
    except ValueError as exc:
        raise CLIError(_one_line(exc)) from None
    if kind == "colors":
        hi = 255.0 if integer_colors else 1.0
        moved = np.clip(moved, 0.0, hi)
        if integer_colors:
            moved = np.rint(moved).astype(np.int64)
    if mesh_out and kind == "colors":
        import trimesh

        shape = load_shape(args.target, validate=False)
        rgba = moved if integer_colors else np.rint(255 * moved)
        if rgba.shape[1] == 3:
            rgba = np.concatenate([rgba, np.full((len(rgba), 1), 255)], axis=1)
        mesh = trimesh.Trimesh(shape.verts, shape.faces, vertex_colors=rgba.astype(np.uint8), process=False)
        _write_atomically(out, lambda fh: mesh.export(fh, file_type=out.suffix.lower()[1:]))
    elif mesh_out:
        shape = load_shape(args.target, validate=False)
        _write_atomically(out, lambda fh: _write_obj_uv(fh, shape.verts, shape.faces, moved))
    else:
        fmt = "%d" if kind == "labels" or integer_colors else "%.8g"
        _write_atomically(out, lambda fh: np.savetxt(fh, moved, fmt=fmt))
    summary = (f"{len(np.unique(moved))} distinct labels" if kind == "labels"
               else f"{moved.reshape(len(moved), -1).shape[1]} columns")
    print(f"wrote {out}: {T.n_original} rows ({summary}) via {via}; {how}; {_fmt_s(time.perf_counter() - t0)}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from .viewer import write_viewer

    t0 = time.perf_counter()
    source, target, p2p, title = _shapes_and_map(args)
    write_viewer(source, target, p2p, args.output, title=title, up=args.up)
    size = Path(args.output).stat().st_size / 2**20
    print(f"wrote {args.output} ({size:.1f} MiB, self-contained; {_fmt_s(time.perf_counter() - t0)})")
    return 0


def cmd_align(args: argparse.Namespace) -> int:
    from .align import align_shape, rotation_angle
    from .shape import load_shape, save_shape

    t0 = time.perf_counter()
    for p in (args.source, args.target):
        if not Path(p).exists():
            raise CLIError(f"{p}: no such file")
    if args.starts < 1 or args.max_iter < 1:
        raise CLIError(f"--starts and --max-iter must be at least 1, got {args.starts} and {args.max_iter}")
    if args.trim is not None and not 0 <= args.trim < 1:
        raise CLIError(f"--trim must lie in [0, 1), got {args.trim}")
    if Path(args.output).suffix.lower() not in MESH_SUFFIXES + (".xyz",):
        raise CLIError(f"{args.output}: write the aligned shape as .off, .ply, .obj or .xyz")
    source, target = load_shape(args.source, validate=False), load_shape(args.target, validate=False)
    moved, res = align_shape(source, target, n_starts=args.starts, trim=args.trim, scale=args.scale,
                             max_iter=args.max_iter)
    save_shape(moved, args.output)
    size = float(np.sqrt(np.ptp(target.verts, 0) @ np.ptp(target.verts, 0)))
    print(f"rotation {np.degrees(rotation_angle(res.R)):.2f} deg, translation {np.linalg.norm(res.t):.4g}, "
          f"scale {res.s:.4g}; RMS to target {res.rms:.4g} ({100 * res.rms / size:.3f} % of its diagonal), "
          f"{res.iterations} iterations{'' if res.converged else ' (not converged)'}")
    print(f"wrote {args.output} ({source.n_verts} vertices, {_fmt_s(time.perf_counter() - t0)})")
    return 0


def cmd_match_collection(args: argparse.Namespace) -> int:
    from .prepared import PreparedShape

    folder, out_dir = Path(args.folder), Path(args.output)
    if not folder.is_dir():
        raise CLIError(f"{folder}: no such folder")
    if out_dir.exists() and not out_dir.is_dir():
        raise CLIError(f"{out_dir}: exists and is not a folder (-o names the output folder)")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if len(files) < 2:
        raise CLIError(f"{folder}: needs at least 2 meshes (.off, .ply, .obj), found {len(files)}")
    stems = [p.stem for p in files]
    if len(set(stems)) != len(stems):
        dup = next(s for s in stems if stems.count(s) > 1)
        raise CLIError(f"{folder}: two meshes are named {dup!r} (maps are named <a>__<b>.txt by file stem)")
    _match_kwargs(args)  # an option that does not apply fails here, before any work
    t0 = time.perf_counter()
    prepared = [PreparedShape.load(p, cache=not args.no_cache) for p in files]
    n = len(prepared)
    print(f"{n} shapes in {folder}: {n * (n - 1)} ordered pairs -> {out_dir}/"
          + (" (pairwise maps only)" if args.pairwise_only else " (made consistent by Consistent ZoomOut)"))
    from .prepared import bases_in_background

    k = _basis_size(args) if args.pairwise_only else max(_basis_size(args), int(CZO_DEFAULTS["k_final"]))
    with bases_in_background(prepared, k):
        from .collection import match_collection
        from .learned import load_model

        model = None if args.model is None else load_model(args.model)
    try:
        res = match_collection(prepared, model=model, consistent=not args.pairwise_only, cache=not args.no_cache,
                               **_match_kwargs(args))
    except ValueError as exc:
        raise CLIError(_as_flags(_one_line(exc))) from None
    out_dir.mkdir(parents=True, exist_ok=True)
    for (a, b), p2p in res.maps.items():
        _write_map(out_dir / f"{a}__{b}.txt", p2p)
    if args.png is not None:
        from .viz import coordinate_colors, render_shapes, transfer_colors

        shown = [s.original for s in prepared[:8]]
        first = coordinate_colors(shown[0].verts)
        colors = [first] + [transfer_colors(first, s, res.maps[res.names[0], res.names[i + 1]])
                            for i, s in enumerate(shown[1:])]
        render_shapes(shown, colors, args.png, f"{folder.name}: colours of {res.names[0]} through the "
                      + ("pairwise" if args.pairwise_only else "consistent") + " maps")
    for name, sec in res.timings.items():
        print(f"  {name:<12s} {_fmt_s(sec):>10s}")
    cyc = res.cycle_error
    print(f"cycle-consistency error of the functional maps: {cyc['before']:.3g} pairwise"
          + (f" -> {cyc['after']:.2g} consistent" if "after" in cyc else ""))
    print(f"wrote {len(res.maps)} maps to {out_dir}/" + (f" and {args.png}" if args.png else "")
          + f" in {_fmt_s(time.perf_counter() - t0)}")
    return 0


def cmd_symmetry(args: argparse.Namespace) -> int:
    from .prepared import PreparedShape, bases_in_background

    t0 = time.perf_counter()
    if not Path(args.shape).exists():
        raise CLIError(f"{args.shape}: no such file")
    shape = PreparedShape.load(args.shape, cache=not args.no_cache)
    if shape.faces is None:
        raise CLIError(f"{args.shape}: is a point cloud; intrinsic symmetry needs a triangle mesh (it reads "
                       "the orientation of the faces)")
    print(f"shape {args.shape}: {shape.n_original} vertices, {shape.shape.n_faces} faces")
    with bases_in_background([shape], SYMMETRY_K_FINAL):
        from .symmetry import symmetry_map
    res = symmetry_map(shape, compute_asymmetry=args.asymmetry is not None)  # indexed by the vertices as given
    _write_map(args.output, res.p2p)
    if args.asymmetry is not None:
        _write_atomically(args.asymmetry, lambda fh: np.savetxt(fh, res.asymmetry, fmt="%.6g"))
    for name, sec in res.timings.items():
        print(f"  {name:<12s} {_fmt_s(sec):>10s}")
    v = shape.original.verts
    moved = np.linalg.norm(v - v[res.p2p], axis=1).mean() / shape.scale
    print(f"wrote {args.output}: {res.p2p.shape[0]} lines (mirror vertex of each vertex; {100 * res.involution_fraction:.0f} % "
          f"map back to themselves under s(s(x)); mean Euclidean |x - s(x)| {100 * moved:.1f} x100 of sqrt(area)) in "
          f"{_fmt_s(time.perf_counter() - t0)}")
    if args.asymmetry is not None:
        print(f"wrote {args.asymmetry}: asymmetry of each vertex (mean {100 * float(np.mean(res.asymmetry)):.2f} x100)")
    return 0


_COMMANDS = {"precompute": cmd_precompute, "cache": cmd_cache, "match": cmd_match, "eval": cmd_eval,
             "render": cmd_render, "symmetry": cmd_symmetry, "transfer": cmd_transfer,
             "view": cmd_view, "align": cmd_align,
             "match-collection": cmd_match_collection}


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one ``torchfmap: warning:`` line on stderr (a repaired mesh says what was done)."""
    sys.stdout.flush()
    print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``torchfmap`` command line; returns the exit status (0 ok, 2 user error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version and usage errors (argparse already printed)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return _COMMANDS[args.command](args)
    except (ValueError, OSError) as exc:  # CLIError and ShapeError are ValueErrors; FileNotFoundError an OSError
        sys.stdout.flush()
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def run() -> None:
    """The console script: :func:`main`, then exit at once. Everything has been written and
    closed by then; skipping the interpreter's teardown saves 0.3 s once torch is loaded."""
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":  # pragma: no cover
    run()
