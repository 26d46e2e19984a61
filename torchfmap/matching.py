"""One matcher for every path: features, then the solve, then refinement, then selection.

    import torchfmap as tfm
    res = tfm.match("a.off", "b.off")                          # classical: WKS → solve (k=20, 30) → ZoomOut →100
    res = tfm.match("a.off", "b.off", model="pretrained")      # learned (numpy): network → regularised solve → ZoomOut
    res.p2p_s2t                                                # [n_source] target vertex of each source vertex
    res.fmap_t2s                                               # C: target coefficients → source coefficients

Stages:

1. **features**: spectral descriptors of each prepared shape (classical), or the per-vertex
   features of a network (a model);
2. **solve**: the descriptor + Laplacian + operator energies (:func:`~torchfmap.fmap.solve_fmap`),
   or the model's regularised closed-form map; test-time orientations add candidates;
3. **refine**: ZoomOut, ICP or nothing, for each candidate;
4. **select**: among several candidates, the point map closest to an isometry (smallest
   ``‖CᵀC − I‖``, :func:`~torchfmap.fmap.select_pointmap`).

Inside, X = target and Y = source, so the package convention (``C_xy = Φ_y⁺ Π_yx Φ_x``) gives the
point map of each source vertex and the map of target coefficients to source coefficients.
Options that do not apply to the chosen path are refused, never dropped.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from . import classical as cl
from .defaults import (CLASSICAL_DEFAULTS, LANDMARK_K_INIT, MODEL_DEFAULTS, PARTIAL_BASIS, PARTIAL_GEODESIC_ITERS,
                       CUT_CLOUD_REZOOM_FROM, FEATURE_REFINE_FULL, PARTIAL_K_FINAL, PARTIAL_K_INIT,
                       POINT_CLOUD_REZOOM_FROM, REFINE_DEFAULTS, check_partial_options, classical_basis_size,
                       init_sizes, resolve_options, zoomout_size)
from .frozen import FrozenModel, load_frozen, network_arrays
from .prepared import PreparedShape, ensure_bases, landmark_vertices, prepare
from .shape import Shape
from .timing import StageTimer

if TYPE_CHECKING:
    import torch

__all__ = ["MatchResult", "match", "match_shapes", "match_with_model", "model_needs_torch", "CLASSICAL_DEFAULTS",
           "MODEL_DEFAULTS"]

#: A part with several boundary loops that covers at least this fraction of the full shape's area
#: counts as holed: filled, it is nearly the whole shape, and its candidates are scored as
#: whole-shape maps (:func:`_filled_score`). Smaller parts (plane cuts, which can leave several
#: loops: both legs, a leg and a hand) keep the metric distortion. On the FAUST_r partial benchmark
#: holes (10–25 % removed) cover 0.79–0.88 and cuts (25–40 %) 0.60–0.74; a cut with two loops
#: scored as filled kept a wrong map (092 → 093: 26.9).
FILLED_SCORE_COVERAGE = 0.75



@dataclass
class MatchResult:
    """What :func:`match` returns.

    Attributes:
        p2p_s2t: ``[n_source]`` int64, for each source vertex its target vertex (0-based).
        fmap_t2s: ``C`` ``[k, k]`` (a float numpy array): spectral coefficients of a function on the
            target (in the target's unit-area eigenbasis) to those of its pull-back on the source,
            ``a_source = C a_target``; it is ``Φ_s⁺ Π Φ_t`` of the point map after refinement.
        method: ``"classical"`` or ``"model"`` (with ``with_classical``, whichever was kept;
            ``"adapted"`` when test-time fine-tuning gave the kept map); with ``partial=True``,
            ``"partial"`` (a WKS solve was kept), ``"partial-model"`` (the network's features'
            solve) or ``"partial-filled"`` / ``"partial-model-filled"`` (the part with its holes
            filled, matched as a whole shape by the classical pipeline / the model).
        timings: seconds per stage.
        scores: ``‖CᵀC − I‖`` of each candidate, when candidates were compared (the classical
            solve sizes keyed ``"k<size>"``; a model's candidates keyed as in :func:`match`; with
            ``partial=True``: each candidate's metric distortion + orientation score,
            :func:`~torchfmap.fmap.partial.candidate_score`, or for a part with holes covering at
            least :data:`FILLED_SCORE_COVERAGE` of the target the ``‖CᵀC − I‖`` of its map of the
            part with the holes filled, with a model multiplied by the map's disagreement with the
            network's features, :func:`~torchfmap.fmap.partial.feature_disagreement`; keyed
            ``"wks"``/``"model"``, ``"wks<energy>/k<k_init>"``, ``"filled"``, ``"filled-model"``);
            the lowest is kept.
        membership: with ``partial=True``, ``[n_target]`` in ``[0, 1]``: the region of the target
            the source covers (``fmap_t2s`` is then ``[k_source, k_target]``, rectangular).
    """

    p2p_s2t: np.ndarray
    fmap_t2s: np.ndarray
    method: str = "classical"
    timings: dict[str, float] = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    membership: np.ndarray | None = None


def match(source: Any, target: Any, model: Any = None, *, descriptors: str | None = None, n_descr: int | None = None,
          descr_step: int | None = None, k_init: int | None = None, w_desc: float | None = None,
          w_lap: float | None = None, w_dcomm: float | None = None, w_orient: float | None = None,
          mask: str | None = None, basis: str | None = None, k: int | None = None, finetune_steps: int | None = None,
          finetune_lr: float | None = None, rotations: int | None = None, up_axis: int | str | None = None,
          prealign: bool | None = None, with_classical: bool | None = None, refine: str | None = None,
          k_final: int | str | None = None, step: int | None = None, zoomout_samples: int | None = 1500, icp_iters: int | None = None,
          landmarks: Any = None, partial: bool = False, cache: bool = True, verbose: bool = False) -> MatchResult:
    """Match ``source`` to ``target``: for each source vertex, its target vertex.

    Args:
        source, target: :class:`~torchfmap.Shape`, :class:`~torchfmap.prepared.PreparedShape` or
            a file path. Shapes are prepared (centred, unit area) once; pass prepared shapes to
            share their bases, descriptors and operators between calls.
        model: ``None`` for the classical pipeline, or a learned model: ``"pretrained"``, a
            checkpoint path, or a :class:`~torchfmap.nn.FMapNet` (see :func:`~torchfmap.load_model`).
            A name or path runs frozen, on numpy without importing torch
            (:mod:`torchfmap.frozen`, the same maps up to float32 rounding), unless an option
            needs the torch model (:func:`model_needs_torch`; partial shapes; the geodesic repair
            of a mesh-trained model's maps on point clouds); an ``FMapNet`` always runs on torch.

    Classical options (refused with a model): descriptors (``"wks"``, ``"hks"``, ``"wks+hks"``),
    n_descr, descr_step (energies and the stride kept), k_init (size of the solved map, or several
    sizes: each is solved and refined, and the point map closest to an isometry, by the smallest
    ``‖CᵀC − I‖`` in the final basis, is kept; ``MatchResult.scores`` keys them ``"k<size>"``), w_desc,
    w_lap, w_dcomm, w_orient (weights of descriptor preservation, Laplacian commutativity with
    ``mask`` ``"resolvent"``/``"difference"``, descriptor commutativity, orientation preservation,
    Ren et al. 2018), basis (the basis the map is solved and refined in: ``"laplacian"``, or
    ``"cmh"`` / ``"cmm"`` of :mod:`torchfmap.bases`; descriptors stay Laplacian WKS/HKS),
    defaults in :data:`CLASSICAL_DEFAULTS`.

    Model options (refused without one): k (map size, default the model's), finetune_steps,
    finetune_lr (test-time adaptation, :func:`~torchfmap.adaptation.adapt`: at most this many
    Adam steps of the unsupervised loss on a copy, lr default 1e-3, keeping the weights whose maps
    score best without ground truth; the adapted map then competes with the original one after
    refinement, so adaptation never replaces a map it scores worse),
    rotations (test-time search over ``rotations`` orientations of each shape about ``up_axis``,
    for models that read coordinates; default axis: the one the model was trained with),
    prealign (for models that read coordinates, shapes in any orientation: the six best rigid ICP
    fits of the target onto the source (:func:`~torchfmap.align.prealign_rotations`), and their
    inverses for the source, turn the network's xyz input; the two maps that score best, and the
    unturned one, are compared after ZoomOut),
    with_classical (also run the classical pipeline and keep the map closer to an isometry).
    With a point cloud on either side and a model trained on meshes, each map after ZoomOut also
    competes after geodesic trilateration and ZoomOut again (what repairs a mesh-trained model's
    maps there; a model trained on point clouds, ``config["shapes"] == "pointcloud"``, does better
    without and is not trilaterated); the smallest ``‖CᵀC − I‖`` is kept (``MatchResult.scores``:
    ``"model"``, ``"adapted"``, ``"rotated<i>"``/``"prealigned<i>"``, each also ``"…+geodesic"``).

    Refinement: refine (``"zoomout"``, ``"icp"``, ``"none"``, or with a model ``"features"``: the
    network's map at its own size, point maps read from its features beside the spectral
    coordinates, :func:`~torchfmap.classical.feature_refine`; the default with a model, unless
    k_final, step, rotations or prealign ask for ZoomOut (:func:`~torchfmap.defaults.default_refinement`)
    or landmarks are given or the model is trained on meshes or reads cut contacts and meets a
    point cloud), k_final (ZoomOut's final size; 100 classical, ``"auto"`` =
    :func:`~torchfmap.learned.zoomout_size` for a model), step (5 on both paths), zoomout_samples
    (farthest-point samples per shape for the intermediate ZoomOut iterations and, on shapes of
    more than :data:`~torchfmap.defaults.FEATURE_REFINE_FULL` vertices, the features' ones;
    ``None``: all vertices), icp_iters.

    landmarks: ``[L, 2]`` integer pairs ``(i, j)``: source vertex ``i`` corresponds to target
        vertex ``j`` (0-based, vertices as given). On the classical path they add landmark wave
        kernels to the descriptors and pointwise constraints to the solve, which then has one size
        (``k_init`` default :data:`~torchfmap.defaults.LANDMARK_K_INIT`); on both paths ZoomOut
        keeps them (``p2p_s2t[i] = j``). Out-of-range or repeated vertices raise ``ValueError``.

    partial: the source is a part of the target (a cut, a scan with holes): the partial functional
        map of Rodolà et al. 2017 (:func:`~torchfmap.fmap.partial.match_partial`: a slanted
        rectangular map of rank set by the area ratio, a membership function on the target solved
        with it, ZoomOut restricted to the estimated region, then geodesic trilateration and
        ZoomOut again). Several solves compete (WKS energy ranges, the model's features), and a
        source with holes also as a whole shape with its holes filled; the least distorted map is
        kept (``MatchResult.scores``; for a holed source covering at least
        :data:`FILLED_SCORE_COVERAGE` of the target, the one closest to an isometry as a map of
        the filled source). The source is prepared at the target's scale, so the files
        must share units. Features: WKS on the target's energy grid, or the model's. Options:
        k_init (the target side of the solved map, default 30), k_final, step, refine
        (``"zoomout"``/``"none"``: ``"none"`` also skips trilateration and the filled candidate);
        the classical weights and landmarks do not apply.
        ``MatchResult.membership`` holds the estimated region.

    Shapes as scanners and remeshers give them are repaired when prepared (duplicate vertices
    merged, degenerate faces dropped, several components solved on the largest, the robust
    Laplacian for non-manifold edges; one :class:`~torchfmap.shape.ShapeWarning` says what was
    done); the point map still has one entry per source vertex as given, a vertex of a dropped
    piece following its nearest kept vertex.

    cache: use the disk cache for bases and operators; verbose: print each stage and its time.

    Returns:
        :class:`MatchResult`.
    """
    given = dict(descriptors=descriptors, n_descr=n_descr, descr_step=descr_step, k_init=k_init, w_desc=w_desc,
                 w_lap=w_lap, w_dcomm=w_dcomm, w_orient=w_orient, mask=mask, basis=basis, k=k, finetune_steps=finetune_steps,
                 finetune_lr=finetune_lr, rotations=rotations, up_axis=up_axis, prealign=prealign,
                 with_classical=with_classical, refine=refine, k_final=k_final, step=step, zoomout_samples=zoomout_samples, icp_iters=icp_iters)
    if partial:
        check_partial_options(given, landmarks is not None)
        given["k_init"] = None  # the partial solve reads it below, not as a classical option
        given["refine"] = given["refine"] or "zoomout"  # its own ZoomOut, restricted to the region
    if landmarks is not None and model is None and given["k_init"] is None:
        given["k_init"] = LANDMARK_K_INIT
    if landmarks is not None and model is not None and refine is None:
        given["refine"] = "zoomout"  # which holds them through its iterations (measured with them: README)
    o = resolve_options(model is not None, given)
    tick = StageTimer(verbose)
    if partial:
        X = prepare(target, cache=cache)
        Y = _at_scale(source, X, cache)
        tick("prepare")
        sizes = (PARTIAL_K_INIT,) if k_init is None else init_sizes(k_init)
        if len(sizes) > 1:
            raise ValueError(f"partial matching solves one map: give one k_init, not {len(sizes)} "
                             f"({', '.join(map(str, sizes))})")
        from .learned import load_model

        res = _partial(X, Y, None if model is None else load_model(model), o, tick, sizes[0])
        res.p2p_s2t = X.from_core[res.p2p_s2t[Y.to_core]]
        res.membership = res.membership[X.to_core]
        return res
    # X = target, Y = source: p2p_yx is then "for each source vertex, its target vertex".
    X, Y = prepare(target, cache=cache), prepare(source, cache=cache)
    tick("prepare")
    frozen = net = None
    if model is not None:
        frozen = None if model_needs_torch(o) else load_frozen(model)
        net = frozen if frozen is not None else _torch_model(model)
        if refine is None and _zoomout_by_default(net.config, X, Y):
            o["refine"] = "zoomout"
        if frozen is not None and _repairs_point_clouds(frozen.config, o["refine"] == "zoomout", X, Y):
            frozen, net = None, _torch_model(model)  # that repair runs on torch
        # point clouds read through the Laplacian the model was trained on
        n_cloud = int(net.config.get("cloud_neighbors", X.cloud_neighbors))
        contacts = bool(net.config.get("cloud_contacts", False))
        X, Y = X.with_cloud_laplacian(n_cloud, contacts), Y.with_cloud_laplacian(n_cloud, contacts)
        tick("model")
    lm = None if landmarks is None else landmark_vertices(landmarks, Y, X)
    if model is None:
        C, p2p, scores = _classical(X, Y, o, tick, lm)
        res = MatchResult(p2p, C, "classical", tick.timings, scores)
    else:
        if net.config.get("shapes", "mesh") == "mesh" and X.faces is None and Y.faces is None:
            name = f" {model!r}" if isinstance(model, str) else ""
            warnings.warn(f"two point clouds with the mesh-trained model{name}: 'pretrained_pointcloud' was "
                          "trained on point clouds and is more accurate on them", UserWarning, stacklevel=2)
        res = _learned(X, Y, net, o, tick, lm) if frozen is None else _frozen(X, Y, frozen, o, tick, lm)
    res.p2p_s2t = X.from_core[res.p2p_s2t[Y.to_core]]  # every vertex as given (identity for clean shapes)
    if landmarks is not None:
        pairs = np.asarray(landmarks, dtype=np.int64)
        res.p2p_s2t[pairs[:, 0]] = pairs[:, 1]
    return res


def _torch_model(model: Any) -> torch.nn.Module:
    """The torch model of ``model`` (a name, a path or an ``FMapNet``), torch imported only here."""
    from .learned import load_model

    return load_model(model)


def _at_scale(source: Any, full: PreparedShape, cache: bool) -> PreparedShape:
    """The part prepared at the full shape's scale, so that its area fraction is kept."""
    if isinstance(source, PreparedShape):
        if math.isclose(source.scale, full.scale, rel_tol=1e-12):
            return source
        source = source.original
    if not isinstance(source, Shape):
        return PreparedShape.load(source, scale=full.scale, cache=cache)
    return PreparedShape(source, scale=full.scale, cache=cache)


def _partial(X: PreparedShape, Y: PreparedShape, net: torch.nn.Module | None, o: dict[str, Any], tick: StageTimer,
             k_init: int) -> MatchResult:
    """Part Y → full X by :func:`~torchfmap.fmap.partial.match_partial` (results on the prepared shapes)."""
    import torch

    from .data.partial import boundary_loops, fill_holes
    from .features import network_side
    from .fmap.partial import match_partial, partial_wks
    from .parallel import torch_threads

    zoom = o["refine"] == "zoomout"
    k_final = (PARTIAL_K_FINAL if o["k_final"] == "auto" else int(o["k_final"])) if zoom else k_init
    if k_init < 1 or k_final < k_init:
        raise ValueError(f"partial matching needs 1 <= k_init <= k_final, got k_init={k_init}, k_final={k_final}")
    k_x = max(min(PARTIAL_BASIS, X.n_verts - 1), k_final)  # small meshes: the basis they allow
    X.check_k(k_x, "k_final")
    k_y = min(k_x, Y.n_verts - 1)
    ensure_bases([X], k_x)
    ensure_bases([Y], k_y)
    tick("bases")
    bx, by = X.basis(k_x), Y.basis(k_y)
    if net is None:
        dy, dx = partial_wks(by, bx)
    else:
        cfg = net.config
        param = next(net.parameters())
        with torch.no_grad():
            # The part reads WKS on the full shape's energy grid, as in partial training.
            fy, fx = (net.features(network_side(s, cfg["input"], cfg["n_wks"], int(cfg["k_eig"]), dtype=param.dtype,
                                                device=param.device, reference=ref))[0].double().cpu()
                      for s, ref in ((Y, X), (X, None)))
        dy, dx = fy, fx
    tick("features")
    extra, score = {}, None
    try:
        loops = boundary_loops(Y.faces) if Y.faces is not None else []
    except ValueError:  # a boundary that pinches at a vertex: no fan closes it, so no filled candidate
        loops = []
    if zoom and len(loops) > 1:
        # A part with holes is nearly a whole shape once they are filled: the whole-shape matcher
        # competes with the partial solves, classical and, with a model, learned too (so that a
        # model adds candidates to the classical ones and takes none away).
        filled = PreparedShape(fill_holes(Shape(Y.verts, Y.faces)), cache=False)
        for name, m in [("filled", None)] + ([("filled-model", net)] if net is not None else []):
            extra[name] = X.to_core[match(filled, X, model=m, cache=False).p2p_s2t[:Y.n_verts]]
        if Y.shape.area() >= FILLED_SCORE_COVERAGE * X.shape.area():
            score = _filled_score(filled, X, [lp[0] for lp in loops])
        tick("filled")
    with torch_threads(1):
        res = match_partial(by, bx, dy, dx, stiffness_full=X.operators()[0], verts_part=Y.verts, faces_part=Y.faces,
                            verts_full=X.verts, faces_full=X.faces, k_init=k_init, k_final=k_final,
                            step=int(o["step"]), refine=zoom, wks_candidates=net is not None,
                            geodesic_iters=PARTIAL_GEODESIC_ITERS if zoom else 0, extra_maps=extra, score=score,
                            agreement=None if net is None else (dy, dx))
    tick("partial")
    # Several candidates compete (WKS solves, a model's, the filled part's): say which one won.
    cands = res.candidates
    kept = next((c["name"] for c in cands if c["kept"]), "features")
    label = {"features": "model" if net is not None else "wks"}
    method = {"filled": "partial-filled", "filled-model": "partial-model-filled"}.get(
        kept, "partial-model" if net is not None and kept == "features" else "partial")
    out = MatchResult(res.p2p_part2full.cpu().numpy(), res.fmap.detach().cpu().numpy(), method, tick.timings)
    if len(cands) > 1:
        out.scores = {label.get(c["name"], c["name"]): c["score"] for c in cands}
    out.membership = res.membership.detach().cpu().numpy()
    return out


def _filled_score(filled: PreparedShape, X: PreparedShape, on_loops: list[int]):
    """A holed part's candidates scored as whole-shape maps: ``p2p [n_part] ↦ ‖CᵀC − I‖`` of the
    map of the part with its holes filled (each fan's centre following vertex ``on_loops[i]`` of
    its loop) in the classical pipeline's final bases. Metric distortion on the holed part, whose
    geodesics detour round the holes, ranked a wrong map first on FAUST_r (082 → 083 holes:
    43.4 kept against 11.8)."""
    from .classical import orthogonality_error

    k = min(REFINE_DEFAULTS["classical"]["k_final"], filled.n_verts - 1, X.n_verts - 1)
    (_, phi_x, _), (_, phi_f, mass_f) = X.basis_arrays(k), filled.basis_arrays(k)
    centres = np.asarray(on_loops, dtype=np.int64)

    def score(p2p: np.ndarray) -> float:
        return orthogonality_error(np.concatenate([p2p, p2p[centres]]), phi_x, phi_f, mass_f)

    return score


def _classical_sizes(o: dict[str, Any]) -> tuple[tuple[int, ...], int]:
    """``(k_inits, k_basis)``: the solved maps' sizes (one solve per size) and the basis the
    classical path needs."""
    k_inits = init_sizes(o["k_init"])
    k_top = max(k_inits)
    if o["refine"] == "zoomout":
        if int(o["k_final"]) < k_top:
            raise ValueError(f"k_final ({o['k_final']}) must be at least k_init ({k_top})")
    if o["w_dcomm"] > 0 or o["w_orient"] > 0:
        # The operator terms make solve_fmap build dense k_init² × k_init² systems (a few at once):
        # refuse sizes that cannot fit in memory instead of being killed by the OS.
        need, phys = 4 * 8 * k_top**4, _physical_memory()
        if phys is not None and need > 0.8 * phys:
            raise ValueError(f"k_init {k_top} needs about {need / 2**30:.0f} GiB for the dense solve of the "
                             f"commutativity/orientation terms but this machine has {phys / 2**30:.0f} GiB; use a "
                             "smaller k_init (typically 20-60, ZoomOut grows the map) or w_dcomm = w_orient = 0")
    return k_inits, classical_basis_size(o)


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _check_sizes(k: int, what: str, *shapes: PreparedShape) -> None:
    for s in shapes:
        s.check_k(k, what)


def _sample_sets(X: PreparedShape, Y: PreparedShape, n: int | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(idx_x, idx_y)`` farthest-point samples of ``n`` vertices for sampled ZoomOut, or ``None``
    (no count, or not fewer than the smaller shape's vertices)."""
    if n is None or n >= min(X.n_verts, Y.n_verts):
        return None
    return X.samples(n), Y.samples(n)


def _feature_samples(X: PreparedShape, Y: PreparedShape, n: int | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The samples :func:`~torchfmap.classical.feature_refine` runs its first iterations on: none
    up to :data:`~torchfmap.defaults.FEATURE_REFINE_FULL` vertices a shape (on 20 FAUST_r test
    pairs, 1500 samples cost 0.02 in the mean), else ZoomOut's."""
    return None if max(X.n_verts, Y.n_verts) <= FEATURE_REFINE_FULL else _sample_sets(X, Y, n)


def _classical_bases(X: PreparedShape, Y: PreparedShape, name: str, k: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``[(evals, evecs, mass)]`` of X and Y with ``k`` functions, in the basis ``name``."""
    if name == "laplacian":
        return [s.basis_arrays(k) for s in (X, Y)]
    from .bases import basis as other_basis  # the other bases are built with torch

    return [tuple(t.detach().cpu().double().numpy() for t in (b.evals, b.evecs, b.mass))
            for b in (other_basis(X, name, k), other_basis(Y, name, k))]


def _classical(X: PreparedShape, Y: PreparedShape, o: dict[str, Any], tick: StageTimer,
               lm: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """``(C [k, k], p2p [n_y], scores)`` of the classical pipeline, in numpy float64 on the kernels of
    :mod:`torchfmap.classical` (no torch): descriptors, one solve per size in ``o["k_init"]``,
    refinement, and with several sizes the point map closest to an isometry (smallest
    ``‖CᵀC − I‖`` in the final basis; ``scores`` keyed ``"k<size>"``). ``lm``: landmark vertices
    ``(on Y, on X)`` of the prepared shapes. Point clouds get no orientation term."""
    k_inits, k_basis = _classical_sizes(o)
    _check_sizes(k_basis, "k_final" if k_basis > max(k_inits) else "k_init", X, Y)
    ensure_bases([X, Y], k_basis)
    (ex, vx, mx), (ey, vy, my) = _classical_bases(X, Y, o["basis"], k_basis)
    tick("bases")
    spec = (o["descriptors"], int(o["n_descr"]), int(o["descr_step"]), k_basis)
    dx, dy = X.descriptor_arrays(*spec), Y.descriptor_arrays(*spec)
    if lm is not None:  # landmark wave kernels (of the Laplacian basis, as the descriptors), shared by every solve size
        dx = np.concatenate([dx, cl.landmark_wks_arrays(*X.basis_arrays(k_basis), lm[1])], 1)
        dy = np.concatenate([dy, cl.landmark_wks_arrays(*Y.basis_arrays(k_basis), lm[0])], 1)
    tick("descriptors")
    samples = _sample_sets(X, Y, o["zoomout_samples"]) if o["refine"] == "zoomout" else None
    with_orient = o["w_orient"] > 0 and X.faces is not None and Y.faces is not None
    maps = []
    for k in k_inits:
        dcomm = orient = None
        if o["basis"] == "laplacian":  # the prepared shapes keep these operators between matches
            if o["w_dcomm"] > 0:
                dcomm = (X.commutativity_arrays(*spec, k), Y.commutativity_arrays(*spec, k))
            if with_orient:
                orient = (X.orientation_arrays(*spec, k), Y.orientation_arrays(*spec, k))
        else:
            if o["w_dcomm"] > 0:
                dcomm = (cl.commutativity_operators(dx, vx[:, :k], mx), cl.commutativity_operators(dy, vy[:, :k], my))
            if with_orient:
                orient = (cl.orientation_operators(X.verts, X.faces, dx, vx[:, :k]),
                          cl.orientation_operators(Y.verts, Y.faces, dy, vy[:, :k]))
        points = None if lm is None else (vx[lm[1], :k], vy[lm[0], :k])
        ax, ay = vx[:, :k].T @ (mx[:, None] * dx), vy[:, :k].T @ (my[:, None] * dy)
        C = cl.solve_fmap(ax, ay, ex[:k], ey[:k], w_desc=o["w_desc"], w_lap=o["w_lap"], mask=o["mask"], w_dcomm=o["w_dcomm"],
                          dcomm_ops=dcomm, w_orient=o["w_orient"], orient_ops=orient, w_points=cl.LANDMARK_WEIGHT,
                          points=points)
        tick("solve")
        if o["refine"] == "zoomout":
            C, p2p = cl.zoomout(C, vx, vy, my, k_basis, int(o["step"]), samples=samples,
                                landmarks=None if lm is None else (lm[1], lm[0]))
        else:
            if o["refine"] == "icp":
                C = cl.icp_refine(C, vx[:, :k], vy[:, :k], int(o["icp_iters"]))
            # The adjoint conversion is far more accurate for the non-orthogonal maps of a descriptor
            # solve (3.5 vs 13 on FAUST_r 000 → 004).
            p2p = cl.adjoint_pointmap(C, vx[:, :k], vy[:, :k])
        tick("refine")
        maps.append((C, p2p))
    if len(maps) == 1:
        return maps[0][0], maps[0][1], {}
    scores = cl.select(vx, vy, my, [p for _, p in maps])
    best = int(np.argmin(scores))
    tick("select")
    return maps[best][0], maps[best][1], {f"k{k}": v for k, v in zip(k_inits, scores)}


def model_needs_torch(o: dict[str, Any]) -> bool:
    """Whether the learned path's options ``o`` (:func:`~torchfmap.defaults.resolve_options`) ask
    for what only the torch model does: test-time fine-tuning, orientation searches, the classical
    competitor (partial matching, too, runs on torch). Without them a checkpoint runs frozen
    (:mod:`torchfmap.frozen`), without torch."""
    return bool(o["finetune_steps"] > 0 or int(o["rotations"]) > 1 or o["prealign"] or o["with_classical"])


def _zoomout_by_default(cfg: dict[str, Any], X: PreparedShape, Y: PreparedShape) -> bool:
    """Whether a model's map is refined by ZoomOut when no refinement is given, rather than with
    its features: for a mesh-trained model between point clouds (the geodesic repair of its maps
    follows ZoomOut) and for a model reading cut contacts on a point cloud (ZoomOut restarts in the
    uncut bases, :func:`_refinement_shapes`, as measured; the features' refinement in the cut bases
    is not measured)."""
    cut = bool(cfg.get("cloud_contacts", False)) and (X.faces is None or Y.faces is None)
    return cut or _repairs_point_clouds(cfg, True, X, Y)


def _repairs_point_clouds(cfg: dict[str, Any], zoomout: bool, X: PreparedShape, Y: PreparedShape) -> bool:
    """Whether a model's maps after ZoomOut also compete geodesically trilaterated: a mesh-trained
    model (``cfg["shapes"]``) with a point cloud on either side."""
    return zoomout and (X.faces is None or Y.faces is None) and cfg.get("shapes", "mesh") == "mesh"


def _model_sizes(cfg: dict[str, Any], o: dict[str, Any]) -> tuple[int, int, int | None]:
    """``(k, k_eig, zoom)``: the network's map size, its eigenpairs, and ZoomOut's size (``None``: no ZoomOut)."""
    k, k_eig = int(cfg["k"] if o["k"] is None else o["k"]), int(cfg["k_eig"])
    if not 1 <= k <= k_eig:
        raise ValueError(f"k={k} must lie in [1, the model's k_eig={k_eig}]")
    zoom = None
    if o["refine"] == "zoomout":
        zoom = zoomout_size(k) if o["k_final"] == "auto" else int(o["k_final"])
        if zoom <= k:
            raise ValueError(f"ZoomOut to {zoom} would not grow the network's map of size k={k}")
    return k, k_eig, zoom


def _frozen(X: PreparedShape, Y: PreparedShape, model: FrozenModel, o: dict[str, Any], tick: StageTimer,
            lm: tuple[np.ndarray, np.ndarray] | None = None) -> MatchResult:
    """The learned path without torch: the frozen network's features, its regularised map, then
    ZoomOut (or the adjoint point map) on :mod:`torchfmap.classical`, all in float32 as the torch
    model runs on the CPU."""
    cfg = model.config
    k, k_eig, zoom = _model_sizes(cfg, o)
    k_all = max(k_eig, zoom or 0)
    _check_sizes(k_all, "k_final" if k_all == zoom else "k_eig", X, Y)
    ensure_bases([X, Y], k_all)
    tick("bases")
    x, y = network_arrays(X, cfg), network_arrays(Y, cfg)
    tick("operators")
    fx, fy = _frozen_features(model, X, x), _frozen_features(model, Y, y)
    tick("features")
    C = model.fmap(fx, fy, x, y, k)
    hybrid = None
    if "elastic_evecs" in x and "elastic_evecs" in y:
        # A hybrid model's map is the point map read from its Laplacian and elastic maps together;
        # what refines it starts from that point map's functional map in the Laplacian basis.
        hybrid = model.pointmap(fx, fy, x, y, C)
        C = cl.pointmap_to_fmap(hybrid, x["evecs"][:, :k], y["evecs"][:, :k], y["mass"])
    tick("fmap")
    if o["refine"] == "features":
        C, p2p = cl.feature_refine(C, x["evecs"][:, :k], y["evecs"][:, :k], y["mass"], fx, fy,
                                   samples=_feature_samples(X, Y, o["zoomout_samples"]))
        tick("refine")
    elif zoom is None:
        p2p = hybrid if hybrid is not None else cl.adjoint_pointmap(C, x["evecs"][:, :k], y["evecs"][:, :k])
        tick("pointmap")
    else:
        X_z, Y_z = _refinement_shapes(X, Y)
        ensure_bases([X_z, Y_z], zoom)
        (_, vx, _), (_, vy, my) = ((a.astype(np.float32) for a in s.basis_arrays(zoom)) for s in (X_z, Y_z))
        if X_z is not X or Y_z is not Y:
            k0 = min(CUT_CLOUD_REZOOM_FROM, zoom)
            p2p = cl.adjoint_pointmap(C, x["evecs"][:, :k], y["evecs"][:, :k])
            C = cl.pointmap_to_fmap(p2p, vx[:, :k0], vy[:, :k0], my)
        C, p2p = cl.zoomout(C, vx, vy, my, zoom, int(o["step"]), samples=_sample_sets(X, Y, o["zoomout_samples"]),
                            landmarks=None if lm is None else (lm[1], lm[0]))
        tick("refine")
    return MatchResult(p2p, C, "model", tick.timings)


def _refinement_shapes(X: PreparedShape, Y: PreparedShape) -> tuple[PreparedShape, PreparedShape]:
    """The shapes ZoomOut refines a model's map on: a point cloud whose Laplacian had its contacts
    cut (what the model reads) is refined on its uncut Laplacian (:data:`CUT_CLOUD_REZOOM_FROM`);
    anything else on itself."""
    return tuple(s.with_cloud_laplacian(s.cloud_neighbors, False) if s.faces is None and s.cloud_contacts else s
                 for s in (X, Y))


def _frozen_features(model: FrozenModel, shape: PreparedShape, side: dict[str, Any]) -> np.ndarray:
    """The frozen network's features of ``shape``, kept with the prepared shape: they do not depend
    on the pair, so a batch (``match --pairs``) computes them once a shape."""
    stat = os.stat(model.path)  # the weights are the file's: a rewritten checkpoint is read anew
    key = ("frozen features", str(model.path), stat.st_mtime_ns, stat.st_size)
    if key not in shape._memo:
        shape._memo[key] = model.features(side)
    return shape._memo[key]


def _learned(X: PreparedShape, Y: PreparedShape, net: torch.nn.Module, o: dict[str, Any], tick: StageTimer,
             lm: tuple[np.ndarray, np.ndarray] | None = None) -> MatchResult:
    import torch

    from .features import axis_index, network_side
    from .fmap.convert import adjoint_fmap_to_pointmap
    from .fmap.distances import heat_solver
    from .fmap.quality import select_pointmap
    from .fmap.refine import feature_refine, zoomout

    cfg = net.config
    k, k_eig, zoom = _model_sizes(cfg, o)
    rotations = int(o["rotations"])
    if rotations > 1 and cfg["input"] == "wks":
        raise ValueError(f"option rotations applies to models that read coordinates; this one reads WKS "
                         f"(input {cfg['input']!r}), whose maps do not depend on orientation")
    if rotations < 1 or (rotations > 1 and zoom is None):
        raise ValueError(f"rotations={rotations}: needs rotations >= 1, and rotations > 1 needs ZoomOut refinement "
                         "(the candidate orientations are compared after ZoomOut)")
    prealign = bool(o["prealign"])
    if prealign and cfg["input"] == "wks":
        raise ValueError(f"option prealign applies to models that read coordinates; this one reads WKS "
                         f"(input {cfg['input']!r}), whose maps do not depend on orientation")
    if prealign and (zoom is None or rotations > 1):
        raise ValueError("option prealign needs ZoomOut refinement (the candidate orientations are compared after "
                         "ZoomOut) and replaces rotations")
    classical = resolve_options(False, {"zoomout_samples": o["zoomout_samples"]}) if o["with_classical"] else None
    k_all = max(k_eig, zoom or 0, classical_basis_size(classical) if classical else 0)
    _check_sizes(k_all, "k_final" if k_all == zoom else "k_eig", X, Y)
    ensure_bases([X, Y], k_all)  # every size this match needs, solved once
    tick("bases")
    param = next(net.parameters())
    dtype, device = param.dtype, param.device

    def on_device(sets: tuple[np.ndarray, np.ndarray] | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        return None if sets is None else tuple(torch.as_tensor(i, device=device) for i in sets)

    hybrid = bool(cfg.get("k_elastic")) and X.faces is not None and Y.faces is not None  # clouds have no shell
    if hybrid and (rotations > 1 or prealign):
        raise ValueError("options rotations and prealign do not apply to a hybrid model (k_elastic > 0)")
    x, y = (network_side(s, cfg["input"], cfg["n_wks"], k_eig, dtype=dtype, device=device,
                         k_elastic=int(cfg["k_elastic"]) if hybrid else 0) for s in (X, Y))
    tick("operators")
    adapted = None
    if o["finetune_steps"] > 0:
        from .adaptation import adapt

        adapted = adapt(net, x, y, int(o["finetune_steps"]), lr=o["finetune_lr"], k=k)
        tick("finetune")
    with torch.no_grad():
        fx, fy = net.features(x), net.features(y)
        tick("features")
        C = net.fmaps(fx, fy, x, y, k=k, both=False)[0]
        candidates, names, features = [C], ["model"], [(fx, fy)]
        if adapted is not None and adapted.improved:
            # The adapted map is one more candidate: the selection below keeps the original map
            # when adaptation made it worse by the same ground-truth-free score.
            features.append((adapted.net.features(x), adapted.net.features(y)))
            candidates.append(adapted.net.fmaps(*features[-1], x, y, k=k, both=False)[0])
            names.append("adapted")
        turned = []
        if rotations > 1:
            axis = axis_index(cfg["up_axis"] if o["up_axis"] is None else o["up_axis"])
            turned = _rotation_candidates(net, x, y, fx, fy, k, rotations, axis)
        if prealign:
            turned = _prealigned_candidates(net, X, Y, x, y, fx, fy, k)
        candidates += turned
        names += [f"{'prealigned' if prealign else 'rotated'}{i + 1}" for i in range(len(turned))]
        hybrid_maps = None
        if hybrid:  # the point map of both maps, as in _frozen
            from .fmap.convert import pointmap_to_fmap

            owners = [net] + ([adapted.net] if len(candidates) > 1 else [])
            hybrid_maps = [m.pointmap(f, g, x, y, c) for m, c, (f, g) in zip(owners, candidates, features)]
            phi_x, phi_y = x["evecs"][0, :, :k], y["evecs"][0, :, :k]
            candidates = [pointmap_to_fmap(p, phi_x, phi_y, y["mass"][0]) for p in hybrid_maps]
    tick("prealign" if prealign else "rotations" if rotations > 1 else "fmap")
    if zoom is not None:
        X_z, Y_z = _refinement_shapes(X, Y)
        bx, by = X_z.basis(zoom, dtype=dtype, device=device), Y_z.basis(zoom, dtype=dtype, device=device)
        if X_z is not X or Y_z is not Y:
            from .fmap.convert import pointmap_to_fmap

            k0 = min(CUT_CLOUD_REZOOM_FROM, zoom)
            phi_x, phi_y = x["evecs"][0, :, :k], y["evecs"][0, :, :k]
            p2ps = [adjoint_fmap_to_pointmap(c, phi_x, phi_y) for c in candidates]
            candidates = [pointmap_to_fmap(p, bx.evecs[:, :k0], by.evecs[:, :k0], by.mass) for p in p2ps]
        samples = on_device(_sample_sets(X, Y, o["zoomout_samples"]))
        held = None if lm is None else (torch.as_tensor(lm[1], device=device), torch.as_tensor(lm[0], device=device))
        refined = [zoomout(c, bx.evecs, by.evecs, by.mass, k_final=zoom, step=int(o["step"]), samples=samples,
                           landmarks=held, return_p2p=True) for c in candidates]
        p2ps, phi_x, phi_y, mass_y = [p for _, p in refined], bx.evecs, by.evecs, by.mass
    else:
        phi_x, phi_y, mass_y = x["evecs"][0, :, :k], y["evecs"][0, :, :k], y["mass"][0]
        if o["refine"] == "features":  # rotations and prealignment, refused without ZoomOut, add no candidates
            samples = on_device(_feature_samples(X, Y, o["zoomout_samples"]))
            refined = [feature_refine(c, phi_x, phi_y, mass_y, f[0], g[0], samples=samples)
                       for c, (f, g) in zip(candidates, features)]
        elif hybrid_maps is not None:
            refined = list(zip(candidates, hybrid_maps))
        else:
            refined = [(c, adjoint_fmap_to_pointmap(c, phi_x, phi_y)) for c in candidates]
        p2ps = [p for _, p in refined]
    if _repairs_point_clouds(cfg, zoom is not None, X, Y):
        # On a point cloud the mesh-trained features misplace whole regions (the point-cloud
        # Laplacian is not the one they were trained on); geodesic trilateration moves them back
        # and ZoomOut smooths what it leaves coarse (FAUST_r point clouds: benchmarks/RESULTS.md).
        # Every candidate competes repaired and as it is: an adapted map must meet the repaired
        # network map. A model trained on point clouds loses by the repair (6.08 against 3.03),
        # and ‖CᵀC − I‖ still picked a repaired map on one pair of eight (087 → 089: 5.64 against 4.55).
        k0 = min(POINT_CLOUD_REZOOM_FROM, zoom)
        solvers = (heat_solver(Y.verts, Y.faces), heat_solver(X.verts, X.faces))  # shared by the candidates
        repaired = [_trilaterated(p, X, Y, bx, by, k0, zoom, int(o["step"]), samples, held, solvers) for p in p2ps]
        refined += repaired
        p2ps += [p for _, p in repaired]
        names += [f"{n}+geodesic" for n in names]
        tick("geodesic")
    best, scores = (0, []) if len(refined) == 1 else select_pointmap(p2ps, phi_x, phi_y, mass_y)
    C, p2p = refined[best]
    tick("refine" if zoom is not None else "pointmap")
    result = MatchResult(p2p.cpu().numpy(), C.detach().cpu().numpy(),
                         "adapted" if names[best].startswith("adapted") else "model", tick.timings)
    if len(names) > 1:
        result.scores = dict(zip(names, scores))
    if classical is not None:
        C_c, p2p_c, _ = _classical(X, Y, classical, tick, lm)
        k_s = min(100, X.n_verts - 1, Y.n_verts - 1)
        bx, by = X.basis(k_s), Y.basis(k_s)
        best, vals = select_pointmap([torch.as_tensor(p) for p in (result.p2p_s2t, p2p_c)], bx.evecs, by.evecs, by.mass)
        result.scores = {"model": vals[0], "classical": vals[1]}
        if best == 1:
            result.p2p_s2t, result.fmap_t2s, result.method = p2p_c, C_c, "classical"
        tick("classical")
    return result


def _trilaterated(p2p: torch.Tensor, X: PreparedShape, Y: PreparedShape, bx, by, k0: int, k_final: int, step: int,
                  samples, held, solvers: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """``(C, p2p)``: the point map ``Y → X`` after :func:`~torchfmap.fmap.distances.geodesic_refine`
    (with the heat ``solvers`` of Y and X) and ZoomOut from ``k0`` to ``k_final`` in the bases
    ``bx``, ``by``."""
    import torch

    from .fmap.convert import pointmap_to_fmap
    from .fmap.distances import geodesic_refine
    from .fmap.refine import zoomout

    p2p = torch.as_tensor(geodesic_refine(p2p.cpu().numpy(), Y.verts, Y.faces, X.verts, X.faces, solvers=solvers),
                          device=p2p.device)
    C0 = pointmap_to_fmap(p2p, bx.evecs[:, :k0], by.evecs[:, :k0], by.mass)
    return zoomout(C0, bx.evecs, by.evecs, by.mass, k_final=k_final, step=step, samples=samples, landmarks=held,
                   return_p2p=True)


def _best_maps(net, x, y, feature_pairs, k: int, keep: int) -> list[torch.Tensor]:
    """The ``keep`` maps ``C`` ``[k, k]`` with the smallest ``||C^T C - I||`` of their point maps among
    those of the ``(features of x, features of y)`` pairs, best first."""
    from .fmap.convert import adjoint_fmap_to_pointmap
    from .fmap.quality import orthogonality_error

    phi_x, phi_y, mass_y = x["evecs"][0, :, :k], y["evecs"][0, :, :k], y["mass"][0]
    maps = [net.fmaps(cx, cy, x, y, k=k, both=False)[0] for cx, cy in feature_pairs]
    scores = [orthogonality_error(adjoint_fmap_to_pointmap(C, phi_x, phi_y), phi_x, phi_y, mass_y) for C in maps]
    return [maps[i] for i in sorted(range(len(maps)), key=scores.__getitem__)[:keep]]


def _rotation_candidates(net, x, y, fx, fy, k: int, rotations: int, axis: int, keep: int = 2) -> list[torch.Tensor]:
    """The ``keep`` best-scoring maps with one shape rotated (the unrotated ``C`` is the caller's)."""
    from .features import rotate_input

    angles = [2 * math.pi * i / rotations for i in range(1, rotations)]
    pairs = [(net.features(rotate_input(x, a, axis)), fy) for a in angles]
    pairs += [(fx, net.features(rotate_input(y, a, axis))) for a in angles]
    return _best_maps(net, x, y, pairs, k, keep)


def _prealigned_candidates(net, X: PreparedShape, Y: PreparedShape, x, y, fx, fy, k: int, n_fits: int = 6,
                           keep: int = 2) -> list[torch.Tensor]:
    """The ``keep`` best maps (by ``||C^T C - I||`` of their point maps) among those with the target's
    xyz input turned onto the source by each of its ``n_fits`` distinct ICP fits, or the source's
    onto the target: whichever shape the model's training orientation holds, one of them puts both
    shapes in it. Between different poses the best fit by RMS can be upside down; a few local fits
    hold the right one, and the map tells it."""
    from .align import prealign_rotations
    from .features import turn_input

    pairs = []
    for R in prealign_rotations(Y, X, n=n_fits):
        pairs += [(fx, net.features(turn_input(y, R))), (net.features(turn_input(x, R.T)), fy)]
    return _best_maps(net, x, y, pairs, k, keep)


def match_shapes(source: Any, target: Any, **options: Any) -> MatchResult:
    """The classical preset of :func:`match` (no model)."""
    return match(source, target, None, **options)


def match_with_model(source: Any, target: Any, model: Any, **options: Any) -> MatchResult:
    """The learned preset of :func:`match`: ``model`` is required."""
    if model is None:
        raise ValueError("match_with_model needs a model ('pretrained', a checkpoint path or an FMapNet)")
    return match(source, target, model, **options)
