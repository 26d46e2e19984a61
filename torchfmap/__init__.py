"""torchfmap: functional maps for non-rigid shape correspondence in PyTorch.

Map convention, used everywhere: a functional map ``C_xy`` has shape ``[k_y, k_x]`` and carries
spectral coefficients of functions on X to functions on Y (``a_y = C_xy a_x``). The pointwise map it
comes from sends each vertex of Y to a vertex of X: ``p2p_yx`` is an index array of length ``n_y``
(pulling back a function is ``f_y = f_x[p2p_yx]``), and ``C_xy = Φ_y⁺ Π_yx Φ_x``. The command line
speaks the user's language instead: for each vertex of the source, its vertex on the target.
"""
from .cache import cache_dir, clear_cache
from .descriptors import hks, landmark_hks, landmark_wks, wks
from .operators import cotan_stiffness, laplacian_and_mass, mass_matrix
from .shape import Shape, ShapeError, load_shape, save_shape, validate_shape
from .spectral import SpectralBasis, compute_bases, compute_basis, project, reconstruct

__version__ = "0.1.0"

__all__ = [
    "Shape", "ShapeError", "load_shape", "save_shape", "validate_shape",
    "cotan_stiffness", "mass_matrix", "laplacian_and_mass",
    "SpectralBasis", "compute_basis", "compute_bases", "project", "reconstruct",
    "cache_dir", "clear_cache",
    "hks", "wks", "landmark_hks", "landmark_wks",
]
