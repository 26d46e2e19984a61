"""torchfmap: functional maps for non-rigid shape correspondence in PyTorch.

Map convention, used everywhere: a functional map ``C_xy`` has shape ``[k_y, k_x]`` and carries
spectral coefficients of functions on X to functions on Y (``a_y = C_xy a_x``). The pointwise map it
comes from sends each vertex of Y to a vertex of X: ``p2p_yx`` is an index array of length ``n_y``
(pulling back a function is ``f_y = f_x[p2p_yx]``), and ``C_xy = Φ_y⁺ Π_yx Φ_x``. The matcher
(:func:`match`) and the command line speak the user's language instead: for each vertex of the
source, its vertex on the target (``p2p_s2t``), and ``fmap_t2s`` = ``C_xy`` with X = target.

The names below are loaded on first use, so that ``import torchfmap`` (and the command line's
``--help``) does not pay for importing torch.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "Shape": "shape", "ShapeError": "errors", "load_shape": "shape", "save_shape": "shape", "validate_shape": "shape",
    "clean_shape": "shape", "CleanedShape": "shape", "ShapeWarning": "shape",
    "cotan_stiffness": "operators", "mass_matrix": "operators", "laplacian_and_mass": "operators",
    "cut_contacts": "contacts",
    "PreparedShape": "prepared", "prepare": "prepared", "compute_basis": "prepared", "compute_bases": "prepared",
    "diffusion_operators": "prepared", "landmark_vertices": "prepared",
    "SpectralBasis": "spectral", "project": "spectral", "reconstruct": "spectral",
    "cache_dir": "cache", "clear_cache": "cache",
    "hks": "descriptors", "wks": "descriptors", "landmark_hks": "descriptors", "landmark_wks": "descriptors",
    "spectral_descriptors": "descriptors",
    "match": "matching", "MatchResult": "matching", "match_shapes": "matching", "match_with_model": "matching",
    "load_model": "learned", "load_frozen": "frozen", "FrozenModel": "frozen",
    "transfer": "transfers", "push_forward": "transfers", "write_viewer": "viewer",
    "match_collection": "collection", "CollectionResult": "collection",
    "GeodesicDistances": "eval", "geodesic_error": "eval", "evaluate_pairs": "eval",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'torchfmap' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
