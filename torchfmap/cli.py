"""The ``torchfmap`` command line: precompute bases, manage the cache, match, evaluate, render.

Maps on the command line speak the user's language: a map file has one line per SOURCE vertex,
line ``i`` holding the 0-based index of the TARGET vertex that source vertex ``i`` maps to.

Every user error (missing or unreadable file, bad map file, ``k`` too large, …) ends with one line
on stderr starting with ``torchfmap: error:`` and exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import os
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["main", "read_map_file", "CLIError"]

PROG = "torchfmap"
MESH_SUFFIXES = (".off", ".ply", ".obj")


class CLIError(ValueError):
    """A user error reported as one ``torchfmap: error:`` line (exit status 2)."""


# --------------------------------------------------------------------------------------------- helpers


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        msg = f"{exc.filename}: {exc.strerror}"
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.split())


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.2f} s" if seconds < 100 else f"{seconds / 60:.1f} min"


def _match_defaults() -> dict[str, Any]:
    from .pipeline import match_shapes

    return {n: p.default for n, p in inspect.signature(match_shapes).parameters.items()
            if p.default is not inspect.Parameter.empty}


def _load(path: str) -> Any:
    from .shape import load_shape

    return load_shape(path)


def _load_pair(source: str, target: str):
    """Load two shapes that must share a file format (the suffix decides, case-insensitively)."""
    s_suf, t_suf = Path(source).suffix.lower(), Path(target).suffix.lower()
    for p in (source, target):
        if not Path(p).exists():
            raise CLIError(f"{p}: no such file")
    if s_suf != t_suf:
        raise CLIError(
            f"source and target have different file formats ({source}: '{s_suf or 'none'}', "
            f"{target}: '{t_suf or 'none'}'); convert one so both use the same format"
        )
    return _load(source), _load(target)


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


def _write_map(path: str, p2p: np.ndarray) -> None:
    out = Path(path)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(out, np.asarray(p2p, dtype=np.int64), fmt="%d")


# --------------------------------------------------------------------------------------------- parser


def _add_match_options(p: argparse.ArgumentParser) -> None:
    d = _match_defaults()
    g = p.add_argument_group("matching options (classical pipeline, see torchfmap.pipeline.match_shapes)")
    g.add_argument("--k-init", type=int, metavar="K", default=d["k_init"], help=f"size of the initial map (default {d['k_init']})")
    g.add_argument("--k-final", type=int, metavar="K", default=None,
                   help=f"size after ZoomOut (default {d['k_final']}; with --model: from the model's k, min(200, max(100, 2k)))")
    g.add_argument("--step", type=int, metavar="N", default=d["step"], help=f"ZoomOut step (default {d['step']})")
    g.add_argument("--descriptors", default=d["descriptors"], choices=["wks", "hks", "wks+hks"],
                   help=f"spectral descriptors (default {d['descriptors']})")
    g.add_argument("--refine", default=d["refine"], choices=["zoomout", "icp", "none"],
                   help=f"refinement (default {d['refine']})")
    g.add_argument("--w-desc", type=float, metavar="W", default=d["w_desc"], help=f"descriptor preservation weight (default {d['w_desc']:g})")
    g.add_argument("--w-lap", type=float, metavar="W", default=d["w_lap"], help=f"Laplacian commutativity weight (default {d['w_lap']:g})")
    g.add_argument("--w-dcomm", type=float, metavar="W", default=d["w_dcomm"], help=f"descriptor commutativity weight (default {d['w_dcomm']:g})")
    g.add_argument("--w-orient", type=float, metavar="W", default=d["w_orient"], help=f"orientation preservation weight (default {d['w_orient']:g})")
    g.add_argument("--mask", default=d["mask"], choices=["difference", "resolvent"],
                   help=f"Laplacian commutativity mask (default {d['mask']})")
    g.add_argument("--model", default=None, metavar="NAME_OR_PATH",
                   help="use a learned model instead of the classical pipeline: 'pretrained' (shipped, WKS input), "
                        "'faust_r_xyz' (shipped, xyz input) or a checkpoint from train.py")
    g.add_argument("--finetune-steps", type=int, metavar="N", default=0,
                   help="with --model: steps of per-pair test-time fine-tuning of the unsupervised loss (default 0)")
    g.add_argument("--rotations", type=int, metavar="N", default=1,
                   help="with --model: test-time search over N orientations of each shape about the up (y) axis, "
                        "the candidates compared by ||C^T C - I|| after ZoomOut (default 1: none; for xyz-input models "
                        "such as faust_r_xyz, whose maps depend on the input's orientation; ignored for WKS input)")
    g.add_argument("--with-classical", action="store_true",
                   help="with --model: also run the classical pipeline and keep the map closer to an isometry "
                        "(smaller ||C^T C - I||); slower, far fewer failed pairs")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the basis cache")


def _match_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return dict(k_init=args.k_init, k_final=args.k_final, step=args.step, descriptors=args.descriptors,
                refine=args.refine, w_desc=args.w_desc, w_lap=args.w_lap, w_dcomm=args.w_dcomm,
                w_orient=args.w_orient, mask=args.mask, cache=not args.no_cache)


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
    p.add_argument("--k", type=int, default=128, help="number of eigenpairs (default 128; match uses up to max(k-init, k-final))")
    p.add_argument("--cache-dir", default=None, metavar="DIR", help="cache directory (default $TORCHFMAP_CACHE or ~/.cache/torchfmap)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="parallel processes (default 1)")

    p = sub.add_parser("cache", help="show or clear the cache")
    p.add_argument("action", choices=["path", "clear"])
    p.add_argument("--cache-dir", default=None, metavar="DIR")

    p = sub.add_parser("match", help="compute a point map from SOURCE to TARGET",
                       description="Match SOURCE to TARGET; writes one line per source vertex, the 0-based "
                                   "index of its target vertex.")
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("target", metavar="TARGET")
    p.add_argument("-o", "--output", required=True, metavar="MAP.txt", help="map file to write")
    _add_match_options(p)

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
    _add_match_options(p)

    p = sub.add_parser("render", help="draw a correspondence as a PNG",
                       description="Source coloured by its xyz coordinates, target by those colours pulled "
                                   "through the map, side by side, same camera.")
    p.add_argument("source", metavar="SOURCE")
    p.add_argument("target", metavar="TARGET")
    p.add_argument("map", metavar="MAP.txt")
    p.add_argument("-o", "--output", required=True, metavar="PICTURE.png")
    p.add_argument("--title", default=None)
    p.add_argument("--up", default="y", choices=["x", "y", "z"], help="axis drawn upwards (default y)")
    p.add_argument("--azimuth", type=float, default=0.0, help="turn about the up axis, degrees (default 0: front)")
    return parser


# --------------------------------------------------------------------------------------------- commands


def _check_k(args: argparse.Namespace, *shapes) -> None:
    """Raise CLIError unless the k options suit every shape (``Shape`` or ``(label, n_verts)``).

    Fills in the classical default of ``--k-final``; with ``--model`` an unset ``--k-final`` stays
    ``None`` (the model's size decides, see :func:`torchfmap.learned.zoomout_size`)."""
    if args.k_final is None and getattr(args, "model", None) is None:
        args.k_final = _match_defaults()["k_final"]
    k_final = args.k_final if args.k_final is not None else args.k_init
    k_basis = max(args.k_init, k_final if args.refine == "zoomout" else args.k_init)
    for name, val in (("--k-init", args.k_init), ("--k-final", k_final), ("--step", args.step)):
        if val < 1:
            raise CLIError(f"{name} must be at least 1, got {val}")
    if args.refine == "zoomout" and getattr(args, "model", None) is None and args.k_final < args.k_init:
        raise CLIError(f"--k-final ({args.k_final}) must be at least --k-init ({args.k_init})")
    if getattr(args, "model", None) is None and (args.w_dcomm > 0 or args.w_orient > 0):
        # With operator terms, solve_fmap builds dense k_init² × k_init² systems (a few at once):
        # refuse sizes that cannot fit in memory instead of being killed by the OS.
        need = 4 * 8 * args.k_init**4
        phys = _physical_memory()
        if phys is not None and need > 0.8 * phys:
            raise CLIError(f"--k-init {args.k_init} needs about {need / 2**30:.0f} GiB for the dense solve of the "
                           f"commutativity/orientation terms but this machine has {phys / 2**30:.0f} GiB; use a "
                           "smaller --k-init (typically 20-60, ZoomOut grows the map) or --w-dcomm 0 --w-orient 0")
    for s in shapes:
        label, n = s if isinstance(s, tuple) else (s._label(), s.n_verts)
        if k_basis > n - 1:
            flag = "--k-final" if k_basis == k_final and args.refine == "zoomout" else "--k-init"
            raise CLIError(f"{flag} {k_basis} is above n - 1 = {n - 1} for {label} ({n} vertices)")


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _learned_matcher():
    """``torchfmap.learned.match_with_model`` or a CLIError when this build has none."""
    msg = "learned models are not available in this build"
    try:
        mod = importlib.import_module("torchfmap.learned")
    except ModuleNotFoundError as exc:
        if exc.name in ("torchfmap.learned", "torchfmap"):
            raise CLIError(msg) from None
        raise CLIError(f"{msg} ({_one_line(exc)})") from None
    except ImportError as exc:
        raise CLIError(f"{msg} ({_one_line(exc)})") from None
    fn = getattr(mod, "match_with_model", None)
    if fn is None:
        raise CLIError(f"{msg} (torchfmap.learned has no match_with_model)")
    return fn


def _run_match(source, target, args: argparse.Namespace, matcher=None):
    """(p2p [n_source], timings, info) with the classical pipeline or, with --model, a learned one;
    ``info``: what produced the map and the candidates' scores, when the matcher says."""
    kwargs = _match_kwargs(args)
    rotations = getattr(args, "rotations", 1)
    if rotations < 1 or (rotations > 1 and (args.model is None or args.refine != "zoomout")):
        raise CLIError(f"--rotations {rotations}: needs N >= 1, and N > 1 needs --model with ZoomOut refinement")
    if args.model is not None:
        # The learned path refines with ZoomOut to --k-final when --refine zoomout (the default).
        zoom = (args.k_final if args.k_final is not None else "auto") if args.refine == "zoomout" else None
        kwargs.update(zoomout_to=zoom, zoomout_step=args.step,
                      finetune_steps=getattr(args, "finetune_steps", 0), with_classical=getattr(args, "with_classical", False),
                      rotations=rotations)
        fn = matcher or _learned_matcher()
        params = inspect.signature(fn).parameters
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            kwargs = {k: v for k, v in kwargs.items() if k in params}
        t0 = time.perf_counter()
        res = fn(source, target, args.model, **kwargs)
        p2p = getattr(res, "p2p", res)
        timings = dict(getattr(res, "timings", None) or {"model": time.perf_counter() - t0})
    else:
        from .pipeline import match_shapes

        res = match_shapes(source, target, **kwargs)
        p2p, timings = res.p2p, dict(res.timings)
    p2p = np.asarray(p2p.detach().cpu().numpy() if hasattr(p2p, "detach") else p2p, dtype=np.int64).reshape(-1)
    if p2p.shape[0] != source.n_verts:
        raise CLIError(f"the matcher returned {p2p.shape[0]} entries for a source of {source.n_verts} vertices")
    info = {"method": getattr(res, "method", None), "scores": dict(getattr(res, "scores", None) or {})}
    return p2p, timings, info


def cmd_match(args: argparse.Namespace) -> int:
    matcher = _learned_matcher() if args.model is not None else None  # fail before the slow part
    t_all = time.perf_counter()
    source, target = _load_pair(args.source, args.target)
    t_load = time.perf_counter() - t_all
    _check_k(args, source, target)
    print(f"source {args.source}: {source.n_verts} vertices, {source.n_faces} faces")
    print(f"target {args.target}: {target.n_verts} vertices, {target.n_faces} faces")
    if args.model is not None:
        print(f"matching with model {args.model}"
              + (f", ZoomOut to {args.k_final if args.k_final is not None else 'the model default'} (step {args.step})"
                 if args.refine == "zoomout" else ""))
    else:
        print(f"matching: {args.descriptors} descriptors, k {args.k_init}"
              + (f" -> {args.k_final} (ZoomOut, step {args.step})" if args.refine == "zoomout" else f", refine {args.refine}"))
    p2p, timings, info = _run_match(source, target, args, matcher)
    if info["scores"]:
        print("  candidates (||C^T C - I||, smaller is kept): "
              + ", ".join(f"{k} {v:.3f}" for k, v in info["scores"].items()) + f" -> kept {info['method']}")
    t0 = time.perf_counter()
    _write_map(args.output, p2p)
    t_write = time.perf_counter() - t0
    steps = {"load": t_load, **timings, "write": t_write}
    for name, sec in steps.items():
        print(f"  {name:<12s} {_fmt_s(sec):>10s}")
    total = time.perf_counter() - t_all
    print(f"  {'total':<12s} {_fmt_s(total):>10s}")
    hit = np.unique(p2p).size
    print(f"wrote {args.output}: {p2p.shape[0]} lines (target vertex of each source vertex; "
          f"{hit} of {target.n_verts} target vertices hit)")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from .viz import render_correspondence

    t0 = time.perf_counter()
    source, target = _load_pair(args.source, args.target)
    p2p = read_map_file(args.map, source.n_verts, target.n_verts)
    title = args.title if args.title is not None else f"{source.name} -> {target.name}"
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


def _basis_is_cached(shape, k: int, cache_dir: str | None) -> bool:
    """Whether :func:`compute_basis` would read ``k`` pairs for ``shape`` from the cache (default settings)."""
    from .cache import cache_key, load_entry

    key = cache_key("basis", shape.verts, shape.faces, {"laplacian": "cotan", "mass": "lumped"})
    entry = load_entry(key, cache_dir)
    return entry is not None and entry["evals"].shape[0] >= k


def _precompute_one(path: str, k: int, cache_dir: str | None) -> tuple[str, str, int, float, str]:
    """Worker: ``(path, status, n_verts, seconds, message)``, status ``computed``/``cached``/``failed``."""
    t0 = time.perf_counter()
    try:
        from .shape import load_shape
        from .spectral import compute_basis

        shape = load_shape(path)
        if k > shape.n_verts - 1:
            raise CLIError(f"{path}: --k {k} is above n - 1 = {shape.n_verts - 1}")
        # match/eval compute bases on unit-area, centred copies: cache exactly those.
        shape = shape.normalized(area=True, center=True)
        if _basis_is_cached(shape, k, cache_dir):
            return path, "cached", shape.n_verts, time.perf_counter() - t0, ""
        compute_basis(shape, k, cache=True, cache_dir=cache_dir)
        return path, "computed", shape.n_verts, time.perf_counter() - t0, ""
    except (ValueError, OSError) as exc:  # ShapeError is a ValueError
        return path, "failed", 0, time.perf_counter() - t0, _one_line(exc)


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
    from tqdm import tqdm

    from .data.datasets import ShapeDataset
    from .eval import evaluate_pairs, pck_curve
    from .viz import plot_pck

    matcher = _learned_matcher() if args.model is not None and args.maps_dir is None else None
    root = Path(args.dataset)
    if not root.is_dir():
        raise CLIError(f"{root}: no such dataset folder")
    if not (root / args.shapes_dir).is_dir():
        raise CLIError(f"{root}: has no {args.shapes_dir}/ folder of shapes (expected {root / args.shapes_dir})")
    if args.maps_dir is not None and not Path(args.maps_dir).is_dir():
        raise CLIError(f"{args.maps_dir}: no such maps folder")
    has_corr = (root / "corres").is_dir()
    pair_list = _eval_pairs(args, lambda: ShapeDataset(
        root, shape_dir=args.shapes_dir, same_connectivity=not has_corr, cache=False).names)
    names = sorted({n for pr in pair_list for n in pr})
    ds = ShapeDataset(root, names=names, shape_dir=args.shapes_dir, same_connectivity=not has_corr, cache=True)
    print(f"{len(pair_list)} pairs of {len(names)} shapes from {root}"
          + ("" if has_corr else " (no corres/: identity ground truth)")
          + (f"; maps from {args.maps_dir}" if args.maps_dir else ""))
    # Group by target so each target's geodesic solver is built once and then dropped.
    by_target: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for i, (a, b) in enumerate(pair_list):
        by_target[b].append((i, a))
    if args.maps_dir is not None:  # fail before any work when a map is missing
        for a, b in pair_list:
            if not (Path(args.maps_dir) / f"{a}__{b}.txt").is_file():
                raise CLIError(f"{Path(args.maps_dir) / f'{a}__{b}.txt'}: no such map file (maps are named SOURCE__TARGET.txt)")
    elif args.model is None:
        _check_k(args, *[(str(ds.files[n]), ds.vertex_count(n)) for n in names])
    errors: list[np.ndarray | None] = [None] * len(pair_list)
    match_time = eval_time = 0.0
    t_start = time.perf_counter()
    bar = tqdm(total=len(pair_list), unit="pair", desc="eval", file=sys.stderr, dynamic_ncols=True)
    try:
        for tname, items in by_target.items():
            target = ds[tname]
            jobs, idx = [], []
            for i, sname in items:
                source = ds[sname]
                t0 = time.perf_counter()
                if args.maps_dir is not None:
                    p2p = read_map_file(Path(args.maps_dir) / f"{sname}__{tname}.txt",
                                        source["shape"].n_verts, target["shape"].n_verts)
                else:
                    _check_k(args, source["shape"], target["shape"])
                    p2p, _, _ = _run_match(source["shape"], target["shape"], args, matcher)
                match_time += time.perf_counter() - t0
                if source["corr"].shape != target["corr"].shape:
                    raise CLIError(f"{sname} and {tname} have ground truth of different lengths "
                                   f"({source['corr'].size} vs {target['corr'].size} rows)")
                jobs.append((tname, p2p, source["corr"], target["corr"]))
                idx.append(i)
                bar.set_postfix_str(f"{sname}->{tname}", refresh=False)
                bar.update()
            t0 = time.perf_counter()
            for i, e in zip(idx, evaluate_pairs({tname: (target["shape"], None)}, jobs)):
                errors[i] = e
            eval_time += time.perf_counter() - t0
    finally:
        bar.close()
    per_pair = np.array([float(np.mean(e)) for e in errors])  # type: ignore[arg-type]
    n = len(pair_list)
    what = "maps read" if args.maps_dir else "matching"
    print()
    print(f"{'pairs':>6s}  {'mean x100':>10s}  {'median x100':>11s}  {'s/pair':>8s}")
    print(f"{n:>6d}  {100 * per_pair.mean():>10.2f}  {100 * np.median(per_pair):>11.2f}  "
          f"{(match_time + eval_time) / n:>8.2f}")
    print(f"(per-pair mean geodesic error / sqrt(area); {what} {match_time / n:.2f} s/pair, "
          f"geodesic evaluation {eval_time / n:.2f} s/pair, total {_fmt_s(time.perf_counter() - t_start)})")
    worst = int(np.argmax(per_pair))
    print(f"worst pair: {pair_list[worst][0]} -> {pair_list[worst][1]} ({100 * per_pair[worst]:.2f})")
    label = f"model {args.model}" if args.model and not args.maps_dir else (
        f"maps {Path(args.maps_dir).name}" if args.maps_dir else f"{args.descriptors} + {args.refine}")
    curve = pck_curve(errors)  # type: ignore[arg-type]
    plot_pck({f"{label}, {n} pairs, mean {100 * per_pair.mean():.2f}": curve}, args.plot,
             title=f"{root.name}: accuracy")
    print(f"wrote {args.plot}")
    return 0


_COMMANDS = {"precompute": cmd_precompute, "cache": cmd_cache, "match": cmd_match, "eval": cmd_eval,
             "render": cmd_render}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``torchfmap`` command line; returns the exit status (0 ok, 2 user error)."""
    from .shape import ShapeError

    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version and usage errors (argparse already printed)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return _COMMANDS[args.command](args)
    except (CLIError, ShapeError, ValueError, FileNotFoundError, OSError) as exc:
        sys.stdout.flush()
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
