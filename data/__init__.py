"""Data: the report's on-disk format and loading, samples, synthetic generation, capture, interop."""
