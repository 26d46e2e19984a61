"""Differentiable functional-map layers, losses and descriptor networks."""
