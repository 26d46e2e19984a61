"""The classical functional-map pipeline: solve, convert, refine, transfer (see the package docstring for the map convention)."""
from .algebra import compose, invert, shape_difference_area, shape_difference_conformal, transfer_function, transfer_labels, transfer_labels_p2p
from .network import consistent_latent_basis, consistent_zoomout, cycle_consistency_error, latent_fmaps
from .convert import adjoint_blocks_to_pointmap, adjoint_fmap_to_pointmap, fmap_to_pointmap, knn, pointmap_to_fmap
from .distances import geodesic_refine, metric_distortion
from .quality import orthogonality_error, select_pointmap
from .refine import feature_refine, icp_refine, zoomout
from .solve import descriptor_commutativity_operators, laplacian_mask, orientation_operators, solve_fmap, solve_rowwise

__all__ = [
    "solve_fmap", "solve_rowwise", "laplacian_mask", "descriptor_commutativity_operators", "orientation_operators",
    "fmap_to_pointmap", "adjoint_fmap_to_pointmap", "adjoint_blocks_to_pointmap", "pointmap_to_fmap", "knn",
    "icp_refine", "zoomout", "feature_refine", "geodesic_refine", "metric_distortion", "orthogonality_error",
    "select_pointmap",
    "compose", "invert", "transfer_function", "transfer_labels", "transfer_labels_p2p",
    "shape_difference_area", "shape_difference_conformal",
    "consistent_latent_basis", "consistent_zoomout", "cycle_consistency_error", "latent_fmaps",
]
