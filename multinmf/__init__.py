"""Sparse-NMF segmentation of triangle meshes, at any resolution."""

__version__ = "0.1.0"
