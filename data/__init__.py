"""Data: the report's on-disk format, loading, channels, targets and augmentation."""
