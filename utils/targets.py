"""Training targets: the gaussian math lives in :mod:`data.targets` (data/ imports nothing from utils/)."""

from data.targets import gaussian_heatmap

__all__ = ["gaussian_heatmap"]
