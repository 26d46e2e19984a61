"""Matching with a trained network (see ``train.py`` and :mod:`torchfmap.training`).

    model = load_model("runs/faust_r/last.ckpt")        # or "pretrained" when the build ships one
    res = match_with_model(source, target, model, zoomout_to=100)
    res.p2p                                              # [n_source]: target vertex of each source vertex

As in :func:`torchfmap.pipeline.match_shapes`, X = target and Y = source, so ``res.p2p`` is
``p2p_yx`` and ``res.fmap`` is ``C_xy`` (target functions to source functions). Both shapes are
centred and scaled to unit area first, exactly as in training.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import torch

from .fmap.convert import adjoint_fmap_to_pointmap
from .fmap.quality import orthogonality_error, select_pointmap
from .fmap.refine import zoomout
from .gradients import diffusion_operators
from .pipeline import MatchResult, match_shapes, step_timer, zoomout_sample_sets
from .shape import Shape
from .spectral import compute_bases

__all__ = ["load_model", "match_with_model", "zoomout_size", "PRETRAINED_DIR"]

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
# "pretrained" is the recommended model; "faust_r_xyz" is the earlier xyz-input model, kept because
# it is not rotation invariant (what the test-time orientation search is for).
_PRETRAINED = {"pretrained": "faust_r.ckpt", "faust_r": "faust_r.ckpt", "faust_r_xyz": "faust_r_xyz.ckpt"}
_LOADED: dict[tuple[str, float], Any] = {}


def load_model(name_or_path: Any, map_location: str | torch.device = "cpu"):
    """A trained :class:`~torchfmap.training.FMapModule` in eval mode.

    Args:
        name_or_path: ``"pretrained"`` (= ``"faust_r"``: the model shipped in
            ``torchfmap/pretrained/faust_r.ckpt``, WKS input), ``"faust_r_xyz"`` (the shipped
            xyz-input model), a checkpoint path written by ``train.py`` (or its folder, for its
            ``last.ckpt``), or a module (returned as is).
        map_location: device to load the weights on.

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model in this build.
    """
    from .training.module import FMapModule

    if isinstance(name_or_path, torch.nn.Module):
        return name_or_path
    name = os.fspath(name_or_path)
    if name in _PRETRAINED:
        path = PRETRAINED_DIR / _PRETRAINED[name]
        if not path.exists():
            raise FileNotFoundError(
                f"no pretrained model is shipped in this build ({path} is absent); train one with "
                "'python train.py --config configs/faust_r.yaml' and pass its checkpoint path (e.g. runs/faust_r/last.ckpt)"
            )
    else:
        path = Path(name)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such model checkpoint (expected 'pretrained' or a .ckpt path from train.py)")
        if path.is_dir():
            for cand in ("last.ckpt",):
                if (path / cand).exists():
                    path = path / cand
                    break
            else:
                raise FileNotFoundError(f"{path}: is a directory without last.ckpt")
    key = (str(path.resolve()), path.stat().st_mtime)
    model = _LOADED.get(key)
    if model is None:
        model = FMapModule.load_from_checkpoint(str(path), map_location=map_location, weights_only=False)
        model.eval()
        _LOADED.clear()  # keep one model in memory
        _LOADED[key] = model
    return model


def _features(net_module, side: dict) -> torch.Tensor:
    with torch.no_grad():
        return net_module.features(side)


def _rotated_side(side: dict, angle: float, axis: int) -> dict:
    """``side`` with its xyz input turned by ``angle`` about ``axis``; the operators are intrinsic
    and stay as they are, exactly as in the training augmentation."""
    from .training.datamodule import axis_rotation

    feat = side["feat"]
    R = axis_rotation(angle, axis, dtype=feat.dtype, device=feat.device)
    return {**side, "feat": torch.cat([feat[..., :3] @ R.T, feat[..., 3:]], -1)}


def _rotation_candidates(net, x, y, fx, fy, C, k, rotations, axis, phi_x, phi_y, mass_y, keep: int = 2) -> list[torch.Tensor]:
    """The unrotated ``C`` and the ``keep`` best-scoring maps with one shape rotated (see ``rotations``)."""
    scored = []
    for which in ("x", "y"):
        for step in range(1, rotations):
            angle = 2 * math.pi * step / rotations
            cx = _features(net, _rotated_side(x, angle, axis)) if which == "x" else fx
            cy = _features(net, _rotated_side(y, angle, axis)) if which == "y" else fy
            Cr = net.fmaps(cx, cy, x, y, k=k, both=False)[0]
            scored.append((orthogonality_error(adjoint_fmap_to_pointmap(Cr, phi_x, phi_y), phi_x, phi_y, mass_y), Cr))
    scored.sort(key=lambda sc: sc[0])
    return [C] + [Cr for _, Cr in scored[:keep]]


def zoomout_size(k: int) -> int:
    """The ZoomOut size that refines a network's ``k × k`` map: ``min(200, max(100, 2k))``.

    Measured on FAUST_r test pairs: for a k = 50 model, 100 (1.67) did as well as 150 (1.67) and
    better than 200 (1.72) on 32 pairs; for a k = 128 model (an early checkpoint, 10 pairs), ZoomOut 128 → 200 gave
    1.41, while restarting from the map's top-left 50 × 50 block lost what the network had learned
    (1.70 to 128, 1.75 to 200).
    """
    return int(min(200, max(100, 2 * int(k))))


def match_with_model(
    source: Shape,
    target: Shape,
    model: Any,
    k: int | None = None,
    zoomout_to: int | str | None = None,
    finetune_steps: int = 0,
    *,
    finetune_lr: float | None = None,
    zoomout_step: int = 1,
    zoomout_samples: int | None = 1500,
    with_classical: bool = False,
    rotations: int = 1,
    up_axis: int | str = "y",
    cache: bool = True,
    verbose: bool = False,
) -> MatchResult:
    """Point map from ``source`` to ``target`` with a trained network.

    Args:
        source, target: meshes (point clouds work too if the model was trained on them).
        model: a :class:`~torchfmap.training.FMapModule` or anything :func:`load_model` accepts.
        k: functional-map size (default: the model's ``k``; at most its ``k_eig``).
        zoomout_to: refine with ZoomOut from the network's map up to this size (``None``: no
            refinement; ``"auto"``: :func:`zoomout_size` of the model's ``k``).
        finetune_steps: per-pair test-time fine-tuning: this many Adam steps of the unsupervised
            training loss on this pair, on a copy of the network (the model is left untouched).
        finetune_lr: learning rate of the fine-tuning (default: the model's ``lr``).
        zoomout_step: ZoomOut step.
        zoomout_samples: run the intermediate ZoomOut iterations on this many farthest-point
            samples per shape, as :func:`~torchfmap.pipeline.match_shapes` does (``None``: all
            vertices; the final map is always extracted at full resolution).
        with_classical: also run the classical pipeline
            (:func:`~torchfmap.pipeline.match_shapes`, defaults) and keep whichever of the two
            point maps has the smaller :func:`~torchfmap.fmap.quality.orthogonality_error` in a
            100-function basis. The two fail on different pairs (the network on poses far from
            its training data, the classical solve on near-symmetric flips), and the score tells
            which failed: on 43 FAUST_r test pairs the mean error went from 8.8 to 3.6. Costs the
            classical pipeline's time (the bases come from the cache the model already filled).
        rotations: test-time search over the input's orientation (networks on xyz input; needs
            ``zoomout_to``). The network also runs with each shape in turn rotated by multiples of
            ``360°/rotations`` about ``up_axis``. The two candidates with the smallest
            :func:`~torchfmap.fmap.quality.orthogonality_error` of their point maps, and the
            unrotated map, are refined by ZoomOut. The refined map with the smallest error is kept.
            The shipped xyz model (``"faust_r_xyz"``) is not rotation invariant, despite its
            training augmentation, and fails on the test scans in pose 8 as given: with
            ``rotations=8``, its mean error over 43 FAUST_r test pairs went from 8.10 to 2.68, at
            about 3 s a pair. WKS-input models (``"pretrained"``) ignore it. ``1``: no search.
        up_axis: ``"x"``, ``"y"`` (FAUST) or ``"z"``, or 0–2.
        cache: use the disk cache for the operators and bases.
        verbose: print each step and its time.

    Returns:
        :class:`~torchfmap.pipeline.MatchResult`: ``p2p`` ``[n_source]`` target vertex of each
        source vertex, ``fmap`` ``C_xy`` (X = target, Y = source), ``timings``.
    """
    from .training.datamodule import _axis, make_side

    timings: dict[str, float] = {}
    tick = step_timer(timings, verbose)

    t = time.perf_counter()
    module = load_model(model)
    hp = module.hparams
    k = int(hp.k if k is None else k)
    k_eig = int(hp.k_eig)
    if k > k_eig:
        raise ValueError(f"k={k} exceeds the model's k_eig={k_eig}")
    if zoomout_to == "auto":
        zoomout_to = zoomout_size(k)
    if zoomout_to is not None and int(zoomout_to) <= k:
        raise ValueError(f"ZoomOut to {zoomout_to} would not grow the network's map of size k={k}")
    for s in (source, target):
        if max(k_eig, zoomout_to or 0) >= s.n_verts:
            raise ValueError(f"{s._label()} has {s.n_verts} vertices: too few for {max(k_eig, zoomout_to or 0)} eigenpairs")
    t = tick("load model", t)
    # X = target, Y = source: p2p_yx is then "for each source vertex, its target vertex".
    X, Y = target.normalized(area=True, center=True), source.normalized(area=True, center=True)
    param = next(module.parameters())
    dtype, device = param.dtype, param.device
    sides = []
    for s in (X, Y):
        ops = diffusion_operators(s, k_eig, cache=cache, dtype=dtype, device=device)
        sides.append(make_side(s, ops, hp.input, int(hp.n_wks)))
    x, y = sides
    t = tick("operators", t)
    net = module
    if finetune_steps > 0:
        import copy

        net = copy.deepcopy(module)
        net.train()
        opt = torch.optim.Adam(net.parameters(), lr=float(finetune_lr if finetune_lr is not None else hp.lr))
        batch = {"x": x, "y": y}
        for _ in range(int(finetune_steps)):
            loss, _ = net.compute_loss(batch)
            if not torch.isfinite(loss):
                break
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        t = tick("finetune", t)
    if rotations > 1 and not zoomout_to:
        raise ValueError("rotations > 1 needs zoomout_to: the candidate orientations are compared after ZoomOut")
    fx, fy = _features(net, x), _features(net, y)
    t = tick("features", t)
    ev_x, ev_y, mass_y = x["evecs"][0], y["evecs"][0], y["mass"][0]
    with torch.no_grad():
        C = net.fmaps(fx, fy, x, y, k=k, both=False)[0]
        candidates = [C]
        if rotations > 1 and hp.input != "wks":
            candidates = _rotation_candidates(net, x, y, fx, fy, C, k, int(rotations), _axis(up_axis),
                                              ev_x[:, :k], ev_y[:, :k], mass_y)
    t = tick("fmap" if len(candidates) == 1 else "rotations", t)
    if zoomout_to:
        if zoomout_to > k_eig:
            bx, by = compute_bases([X, Y], zoomout_to, cache=cache, dtype=dtype, device=device)
            ev_x, ev_y, mass_y = bx.evecs, by.evecs, by.mass
        samples = zoomout_sample_sets(X, Y, zoomout_samples, device=device)
        refined = [zoomout(c, ev_x, ev_y, mass_y, k_final=int(zoomout_to), step=zoomout_step, samples=samples, return_p2p=True)
                   for c in candidates]
        best = 0
        if len(refined) > 1:
            kz = int(zoomout_to)
            best, _ = select_pointmap([pz for _, pz in refined], ev_x[:, :kz], ev_y[:, :kz], mass_y)
        C, p2p = refined[best]
    else:
        p2p = adjoint_fmap_to_pointmap(C, ev_x[:, :k], ev_y[:, :k])
    t = tick("refine" if zoomout_to else "pointmap", t)
    p2p, C, method, scores = p2p.cpu(), C.detach(), "model", {}
    if with_classical:
        classical = match_shapes(source, target, cache=cache)
        k_s = min(100, X.n_verts - 1, Y.n_verts - 1)
        bx, by = compute_bases([X, Y], k_s, cache=cache)
        best, vals = select_pointmap([p2p, torch.as_tensor(classical.p2p)], bx.evecs, by.evecs, by.mass)
        scores = {"model": vals[0], "classical": vals[1]}
        if best == 1:
            p2p, C, method = torch.as_tensor(classical.p2p), classical.fmap, "classical"
        tick("classical", t)
    return MatchResult(p2p=p2p.numpy(), fmap=C, timings=timings, method=method, scores=scores)
