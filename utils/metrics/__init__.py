"""Metrics: the report's recall and n-precision, and the ViCoS benchmark's F1."""
