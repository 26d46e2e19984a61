"""Defaults of the matcher's options and their resolution (no imports, so that the command line
can show them in ``--help`` and refuse options that do not apply without loading torch)."""
from __future__ import annotations

from typing import Any

#: Options of the classical path and their defaults (WKS, maps of size 20 and 30 with orientation,
#: each refined by ZoomOut to 100, the one closer to an isometry kept).
CLASSICAL_DEFAULTS = dict(descriptors="wks", n_descr=100, descr_step=5, k_init=(20, 30), w_desc=1.0, w_lap=1e-2,
                          w_dcomm=1e-1, w_orient=1.0, mask="resolvent", basis="laplacian")
#: With landmarks the classical path solves one size: the landmarks settle the left–right and
#: front–back swaps that the second size is there to escape, and on the 13 flipped FAUST_r pairs of
#: ``benchmarks/landmarks.py`` both sizes gave a mean of 2.20 (055 → 057: 4.06) against 2.08 for this one.
LANDMARK_K_INIT = 20
#: Bases the classical path can solve and refine in (:mod:`torchfmap.bases`; the Hamiltonian and the
#: localized harmonics need a region on each shape, so they are reached from Python only).
MATCH_BASES = ("laplacian", "cmh", "cmm")
#: What a descriptor network can read (:func:`torchfmap.features.network_side`).
INPUTS = ("xyz", "wks", "xyz+wks")
#: Options of the learned path and their defaults (``k``: the model's; ``up_axis``: the model's).
MODEL_DEFAULTS = dict(k=None, finetune_steps=0, finetune_lr=None, rotations=1, up_axis=None, prealign=False,
                      with_classical=False)
#: ZoomOut's defaults on each path (``"auto"``: from the model's size, :func:`zoomout_size`); a
#: model's maps are refined by ZoomOut when it is asked for (:func:`default_refinement`).
REFINE_DEFAULTS = {"classical": dict(k_final=100, step=5), "model": dict(k_final="auto", step=5)}
#: Refinements of a map: ZoomOut, spectral ICP, none, or (with a model) the network's features
#: beside the spectral coordinates at the map's own size (:func:`torchfmap.classical.feature_refine`).
REFINEMENTS = ("zoomout", "icp", "none", "features")
#: Shapes of up to this many vertices have a model's map refined with its features at full
#: resolution throughout; larger ones run all iterations but the last on ZoomOut's samples (the
#: cost grows as n_x n_y: about 1 s for five iterations at 5k vertices on 2 cores).
FEATURE_REFINE_FULL = 10000
#: The basis a shipped-size model needs at most with ZoomOut's default sizes, and without ZoomOut
#: (its eigenpairs, ``k_eig``): the command line starts solving it while the model loads.
MODEL_BASIS_GUESS = 200
MODEL_EIG_GUESS = 128


def default_refinement(with_model: bool, given: dict[str, Any]) -> str:
    """The refinement when none is given: for a model, its network's features
    (:func:`~torchfmap.classical.feature_refine`; FAUST_r, all 380 test pairs: 1.56 against 1.68
    by ZoomOut to 200 and 1.66 for the network alone, benchmarks/RESULTS.md), unless an option
    given belongs to ZoomOut (k_final, step) or compares orientations after it (rotations,
    prealign); for the classical pipeline, ZoomOut. (A model is refined by ZoomOut too with
    landmarks, which ZoomOut holds, and where a mesh-trained model meets a point cloud or a model
    reading cut contacts meets one: :func:`torchfmap.match` decides that once it has the landmarks
    and the model.)"""
    if not with_model or any(given.get(n) is not None for n in ("k_final", "step")):
        return "zoomout"
    if int(given.get("rotations") or 1) > 1 or given.get("prealign"):
        return "zoomout"
    return "features"


def resolve_options(with_model: bool, given: dict[str, Any]) -> dict[str, Any]:
    """The matcher's options in force: ``given`` (``None`` for left out) over the defaults of the
    path, after refusing, with a ``ValueError`` naming it, any option that does not apply to the
    path (classical or ``with_model``) or to the refinement chosen."""
    path = "model" if with_model else "classical"
    wrong = CLASSICAL_DEFAULTS if with_model else MODEL_DEFAULTS
    for name, value in given.items():
        if name in wrong and value is not None:
            raise ValueError(f"option {name} applies to the {'classical pipeline' if with_model else 'learned path'}"
                             f" only, not to {'a model' if with_model else 'the classical pipeline (no model given)'}")
    opts = {**(MODEL_DEFAULTS if with_model else CLASSICAL_DEFAULTS), **REFINE_DEFAULTS[path],
            "refine": default_refinement(with_model, given), "zoomout_samples": 1500, "icp_iters": None}
    opts.update({k: v for k, v in given.items() if v is not None and k not in wrong})
    if not with_model and opts["basis"] not in MATCH_BASES:
        raise ValueError(f"unknown basis {opts['basis']!r} for matching (expected one of {', '.join(MATCH_BASES)})")
    if opts["refine"] not in REFINEMENTS:
        raise ValueError(f"unknown refinement {opts['refine']!r} (expected one of {', '.join(map(repr, REFINEMENTS))})")
    if opts["refine"] == "features" and not with_model:
        raise ValueError("refine='features' refines a learned map with the network's features; it needs a model")
    if opts["refine"] != "icp" and given.get("icp_iters") is not None:
        raise ValueError("option icp_iters applies to refine='icp' only")
    if opts["refine"] != "zoomout":
        for name in ("k_final", "step"):
            if given.get(name) is not None:
                raise ValueError(f"option {name} applies to refine='zoomout' only")
    opts["icp_iters"] = 10 if opts["icp_iters"] is None else opts["icp_iters"]
    if int(opts["step"]) < 1:
        raise ValueError(f"step must be at least 1, got {opts['step']}")
    return opts


def init_sizes(k_init: Any) -> tuple[int, ...]:
    """The classical solve's sizes as a tuple: ``k_init`` is one size (an int) or several (a
    sequence, or a string such as ``"20,30"``); each must be at least 1."""
    if isinstance(k_init, str):
        try:
            k_init = [int(p) for p in k_init.replace(",", " ").split()]
        except ValueError:
            raise ValueError(f"k_init must be sizes such as 20 or 20,30, got {k_init!r}") from None
    sizes = tuple(int(k) for k in (k_init if isinstance(k_init, (list, tuple)) else [k_init]))
    if not sizes or min(sizes) < 1:
        raise ValueError(f"k_init must be at least 1, got {k_init}")
    if len(set(sizes)) < len(sizes):
        raise ValueError(f"k_init lists a size twice: {k_init}")
    return sizes


def classical_basis_size(opts: dict[str, Any]) -> int:
    """The eigenpairs the classical path needs with resolved options ``opts``: ZoomOut's final
    size, or the largest solved map's size without ZoomOut."""
    return int(opts["k_final"]) if opts["refine"] == "zoomout" else max(init_sizes(opts["k_init"]))


#: The partial path (:func:`torchfmap.fmap.partial.match_partial`): the target side of the solved
#: map, ZoomOut's final size, and the basis both shapes get (its WKS on the target's energy grid
#: reads 200 eigenpairs).
PARTIAL_K_INIT = 30
PARTIAL_K_FINAL = 100
PARTIAL_BASIS = 200
#: Rounds of geodesic trilateration after the partial ZoomOut
#: (:func:`torchfmap.fmap.distances.geodesic_refine`; 0 turns it off).
PARTIAL_GEODESIC_ITERS = 4
#: With a model on a point cloud, the learned map is corrected by geodesic trilateration and then
#: refined by ZoomOut again from this size.
POINT_CLOUD_REZOOM_FROM = 30
#: A model that reads point-cloud Laplacians with their contacts cut (``cloud_contacts``) gives its
#: map in the cut bases; ZoomOut then starts again from this size in the uncut ones, whose high
#: frequencies the false cuts do not disturb (FAUST_r, 38 point-cloud test pairs: 2.30 against 2.79
#: refined in the cut bases, benchmarks/RESULTS.md).
CUT_CLOUD_REZOOM_FROM = 30
#: The matcher's options that apply to partial matching (it has its own energy and weights).
PARTIAL_OPTIONS = ("k_init", "k_final", "step", "refine", "zoomout_samples")


def check_partial_options(given: dict[str, Any], landmarks: bool = False) -> None:
    """Refuse, with a ``ValueError`` naming it, an option given (not ``None``) that does not apply
    to partial matching."""
    for name, value in given.items():
        if value is not None and name not in PARTIAL_OPTIONS:
            raise ValueError(f"option {name} does not apply to partial matching (it has its own energy; "
                             f"options there: k_init, k_final, step, refine)")
    wrong = {"icp": "by ICP", "features": "with a network's features"}.get(given.get("refine"))
    if wrong:
        raise ValueError("partial matching refines by ZoomOut restricted to the estimated region, or not at all "
                         f"(refine='zoomout' or 'none'), not {wrong}")
    if landmarks:
        raise ValueError("option landmarks does not apply to partial matching yet")


#: ZoomOut's final size for the intrinsic symmetry (:func:`torchfmap.symmetry.symmetry_map`); the
#: command line starts solving this basis while torch loads.
SYMMETRY_K_FINAL = 80

#: Consistent ZoomOut's defaults (:func:`torchfmap.fmap.network.consistent_zoomout`): from the
#: pairwise maps' full size (``k_init=None``: 100 for the classical maps, 200 for the learned ones)
#: to 200 by 10, latent dimension 0.9 k, edges weighted by their triangles and their distance from
#: orthogonal, pairwise transposes, 1500 samples per shape. Measured on FAUST_r 000–005 (30 pairs,
#: 500 ground-truth points): the learned maps (pairwise 1.18, heat geodesics) come to 1.14 from 200,
#: 1.16 from 150, and lost 0.04 from 100; the classical maps of person 8, a third with swapped limbs
#: (pairwise 8.31, exact), come to 1.86 from 100.
CZO_DEFAULTS = {"k_init": None, "k_final": 200, "step": 10, "latent_ratio": 0.9, "weighting": "both",
                "isometric": True, "samples": 1500}


def zoomout_size(k: int) -> int:
    """The ZoomOut size that refines a network's ``k × k`` map: ``min(200, max(100, 2k))``.

    Measured on FAUST_r test pairs: for a k = 50 model, 100 (1.67) did as well as 150 (1.67) and
    better than 200 (1.72) on 32 pairs; for a k = 128 model (an early checkpoint, 10 pairs),
    ZoomOut 128 → 200 gave 1.41, while restarting from the map's top-left 50 × 50 block lost what
    the network had learned (1.70 to 128, 1.75 to 200).
    """
    return int(min(200, max(100, 2 * int(k))))
