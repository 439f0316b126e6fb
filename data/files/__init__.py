"""Files: the report's on-disk format (CSV labels, depth and RGB images, the crop, a split's layout, atomic
writes)."""
