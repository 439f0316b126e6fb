"""Samples: a frame's preprocessing (crop, depth normalisation, channels, letterbox), augmentation, targets,
the dataset."""
