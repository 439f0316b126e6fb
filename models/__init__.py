"""Models: the stacked hourglass network."""
