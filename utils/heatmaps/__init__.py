"""Heatmaps: their peaks (the gaussian targets are per-sample math in data/samples/targets.py)."""
