"""The classical functional-map pipeline in one call: bases → descriptors → solve → ZoomOut → point map."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .descriptors import hks, wks
from .fmap.convert import adjoint_fmap_to_pointmap
from .fmap.refine import icp_refine, zoomout
from .fmap.solve import descriptor_commutativity_operators, orientation_operators, solve_fmap
from .sampling import farthest_point_sampling
from .shape import Shape
from .spectral import SpectralBasis, compute_bases

__all__ = ["MatchResult", "match_shapes", "spectral_descriptors"]


@dataclass
class MatchResult:
    """Result of :func:`match_shapes`.

    Attributes:
        p2p: ``[n_source]`` int64, for each source vertex its target vertex (0-based).
        fmap: ``C`` ``[k, k]`` from target functions to source functions (``C_xy`` with X = target,
            Y = source, as in the package convention, since ``p2p`` is ``p2p_yx``).
        timings: seconds per step.
        method: what produced the map: ``"classical"`` or ``"model"`` (with a classical check,
            whichever of the two was kept).
        scores: the :func:`~torchfmap.fmap.quality.orthogonality_error` of each candidate, when
            candidates were compared.
    """

    p2p: np.ndarray
    fmap: torch.Tensor
    timings: dict[str, float] = field(default_factory=dict)
    method: str = "classical"
    scores: dict[str, float] = field(default_factory=dict)


def step_timer(timings: dict[str, float], verbose: bool = False):
    """``tick(name, t0) -> now``: records ``timings[name]`` (seconds since ``t0``), prints it if verbose."""

    def tick(name: str, t0: float) -> float:
        timings[name] = time.perf_counter() - t0
        if verbose:
            print(f"  {name:<12s} {timings[name]:7.3f} s")
        return time.perf_counter()

    return tick


def zoomout_sample_sets(X: Shape, Y: Shape, n: int | None, device: torch.device | str | None = None):
    """``(idx_x, idx_y)`` farthest-point samples of ``n`` vertices for sampled ZoomOut, or ``None``
    when ``n`` is ``None`` or not smaller than both shapes."""
    if n is None or n >= min(X.n_verts, Y.n_verts):
        return None
    return (torch.as_tensor(farthest_point_sampling(X.verts, n), device=device),
            torch.as_tensor(farthest_point_sampling(Y.verts, n), device=device))


def spectral_descriptors(basis: SpectralBasis, kind: str = "wks", n_descr: int = 100, step: int = 5) -> torch.Tensor:
    """Descriptors ``[n, ⌈n_descr/step⌉]`` (``"wks"``, ``"hks"`` or ``"wks+hks"``), each column scaled to unit M-norm."""
    parts = []
    for name in kind.split("+"):
        if name == "wks":
            parts.append(wks(basis.evals, basis.evecs, n_descr)[:, ::step])
        elif name == "hks":
            parts.append(hks(basis.evals, basis.evecs, n_descr)[:, ::step])
        else:
            raise ValueError(f"unknown descriptor {name!r} (expected 'wks', 'hks' or 'wks+hks')")
    d = torch.cat(parts, 1)
    norm = torch.sqrt((basis.mass[:, None] * d**2).sum(0))
    return d / norm.clamp_min(torch.finfo(d.dtype).tiny)


def match_shapes(
    source: Shape,
    target: Shape,
    *,
    k_init: int = 20,
    k_final: int = 100,
    step: int = 5,
    descriptors: str = "wks",
    n_descr: int = 100,
    descr_step: int = 5,
    w_desc: float = 1.0,
    w_lap: float = 1e-2,
    w_dcomm: float = 1e-1,
    w_orient: float = 1.0,
    mask: str = "resolvent",
    refine: str = "zoomout",
    zoomout_samples: int | None = 1500,
    icp_iters: int = 10,
    cache: bool = True,
    verbose: bool = False,
) -> MatchResult:
    """Match ``source`` to ``target`` with the classical pipeline.

    Both shapes are scaled to unit area internally (the inputs are not modified), so the weights
    mean the same thing whatever the units.

    Args:
        k_init: size of the initial functional map; k_final: size after ZoomOut (``refine="zoomout"``).
        step: ZoomOut step; descriptors: ``"wks"``, ``"hks"`` or ``"wks+hks"``; n_descr, descr_step:
            number of energies/times and the stride used to keep a subset of them.
        w_desc, w_lap, w_dcomm, w_orient: weights of descriptor preservation, Laplacian
            commutativity (``mask``: ``"difference"`` or ``"resolvent"``), descriptor commutativity,
            orientation preservation (Ren et al. 2018; it removes most left–right flips: on the
            first 10 FAUST_r test pairs the mean error drops from 7.0 to 5.2 with weight 1).
        refine: ``"zoomout"``, ``"icp"`` or ``"none"``.
        zoomout_samples: run the intermediate ZoomOut iterations on this many farthest-point
            samples per shape (``None``: all vertices; the last step is always full resolution).
        verbose: print each step and its time.

    Returns:
        :class:`MatchResult` with ``p2p`` ``[n_source]`` into the target's vertices.
    """
    timings: dict[str, float] = {}
    tick = step_timer(timings, verbose)

    k_basis = max(k_init, k_final if refine == "zoomout" else k_init)
    for s in (source, target):
        if k_basis >= s.n_verts:
            raise ValueError(f"k={k_basis} needs more vertices than {s._label()} has ({s.n_verts}); use k ≤ n − 1")
    t = time.perf_counter()
    # X = target, Y = source: p2p_yx is then "for each source vertex, its target vertex".
    X, Y = target.normalized(area=True, center=True), source.normalized(area=True, center=True)
    bx, by = compute_bases([X, Y], k_basis, cache=cache)
    t = tick("bases", t)
    bx0, by0 = bx.truncate(k_init), by.truncate(k_init)
    dx = spectral_descriptors(bx, descriptors, n_descr, descr_step)
    dy = spectral_descriptors(by, descriptors, n_descr, descr_step)
    ax, ay = bx0.project(dx), by0.project(dy)
    dcomm = orient = None
    if w_dcomm > 0:
        dcomm = (descriptor_commutativity_operators(dx, bx0.evecs, bx0.mass), descriptor_commutativity_operators(dy, by0.evecs, by0.mass))
    if w_orient > 0 and X.faces is not None and Y.faces is not None:  # point clouds: no orientation term
        orient = (orientation_operators(X.verts, X.faces, dx, bx0.evecs), orientation_operators(Y.verts, Y.faces, dy, by0.evecs))
    t = tick("descriptors", t)
    C = solve_fmap(ax, ay, bx0.evals, by0.evals, w_desc=w_desc, w_lap=w_lap, mask=mask,
                   w_dcomm=w_dcomm, dcomm_ops=dcomm, w_orient=w_orient, orient_ops=orient)
    t = tick("solve", t)
    if refine == "zoomout":
        samples = zoomout_sample_sets(X, Y, zoomout_samples)
        C, p2p = zoomout(C, bx.evecs, by.evecs, by.mass, k_final, step, samples=samples, return_p2p=True)
    elif refine == "icp":
        C = icp_refine(C, bx0.evecs, by0.evecs, icp_iters)
        p2p = adjoint_fmap_to_pointmap(C, bx0.evecs, by0.evecs)
    elif refine == "none":
        # The adjoint conversion is far more accurate for the non-orthogonal maps of a descriptor
        # solve (3.5 vs 13 on FAUST_r 000→004).
        p2p = adjoint_fmap_to_pointmap(C, bx0.evecs, by0.evecs)
    else:
        raise ValueError(f"unknown refinement {refine!r} (expected 'zoomout', 'icp' or 'none')")
    tick("refine", t)
    return MatchResult(p2p=p2p.cpu().numpy(), fmap=C, timings=timings)
