"""Analysis of shapes in correspondence: statistics (Procrustes, PCA shape models), shape differences, segmentation.

Each submodule has one job; this package re-exports its public names, so a new submodule is
added with one import block and its names in the list below.
"""
from .differences import (
    area_ratio,
    difference_eigenpairs,
    difference_features,
    distortion_functions,
    render_functions,
    shape_space,
)
from .segmentation import (
    connected_segments,
    cosegment_by_transfer,
    cosegment_joint,
    ground_truth_labels,
    kmeans,
    label_accuracy,
    spectral_embedding,
    spectral_segmentation,
    voronoi_regions,
    voronoi_segments,
)
from .statistics import (
    generalized_procrustes,
    pca,
    pca_coefficients,
    procrustes,
    render_modes,
    sample_mode,
    to_template,
)

__all__ = [
    "area_ratio", "difference_eigenpairs", "difference_features", "distortion_functions", "generalized_procrustes",
    "pca", "pca_coefficients", "procrustes", "render_functions", "render_modes", "sample_mode", "shape_space",
    "to_template",
    "connected_segments", "cosegment_by_transfer", "cosegment_joint", "ground_truth_labels", "kmeans",
    "label_accuracy", "spectral_embedding", "spectral_segmentation", "voronoi_regions", "voronoi_segments",
]
