"""Utilities: metrics, training loop, checkpoints, pictures."""
