"""Differentiable functional-map layers, losses and descriptor networks."""
from . import functional, losses
from .layers import RegularizedFMap, SoftPointMap, SpectralProjection
from .fmapnet import FMapNet, build_network
from .networks import DiffusionNet, PointMLP

__all__ = ["functional", "losses", "SpectralProjection", "RegularizedFMap", "SoftPointMap", "DiffusionNet", "PointMLP",
           "FMapNet", "build_network"]
