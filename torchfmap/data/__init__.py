"""Data: shape collections in the standard layout and a generated family of articulated bodies."""
from .datasets import (
    GroundTruth,
    ShapeDataset,
    faust_split,
    ground_truth_map,
    names_in_range,
    pairs,
    read_pairs_file,
    read_vts,
)
from .partial import PartialShape, holes, plane_cut, submesh
from .remesh import (
    decimate,
    ground_truth_offset,
    remesh,
    remesh_manifold,
    remesh_with_correspondence,
    subdivide,
    transfer_correspondence,
)
from .scans import marching_cubes_remesh, scan_like, scan_like_with_info
from .synthetic import (
    JOINT_NAMES,
    JOINT_PARENTS,
    BodyTemplate,
    articulated_body,
    body_template,
    random_pose,
    remesh_variant,
    shape_family,
    write_dataset,
)

__all__ = [
    "ShapeDataset", "GroundTruth", "faust_split", "names_in_range", "pairs", "read_pairs_file",
    "read_vts", "ground_truth_map",
    "JOINT_NAMES", "JOINT_PARENTS", "BodyTemplate", "articulated_body", "body_template",
    "random_pose", "remesh_variant", "shape_family", "write_dataset",
    "decimate", "subdivide", "remesh", "remesh_manifold", "remesh_with_correspondence", "transfer_correspondence",
    "ground_truth_offset",
    "PartialShape", "plane_cut", "holes", "submesh", "scan_like", "scan_like_with_info", "marching_cubes_remesh",
]
