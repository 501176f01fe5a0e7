"""Gaussian-splat scenes and the six-camera rasterizer."""
