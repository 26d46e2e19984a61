"""Per-vertex feature extractors: DiffusionNet and a per-vertex MLP baseline."""
from .diffusionnet import DiffusionNet, DiffusionNetBlock, LearnedTimeDiffusion, MiniMLP, SpatialGradientFeatures
from .mlp import PointMLP

__all__ = ["DiffusionNet", "PointMLP", "DiffusionNetBlock", "LearnedTimeDiffusion", "SpatialGradientFeatures", "MiniMLP"]
