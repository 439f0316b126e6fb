"""Data: the report's on-disk format, loading, channels, targets and augmentation."""

import cv2

# OpenCV's own thread pool is not fork-safe: a DataLoader or multiprocessing worker forked after
# the parent used it can hang. The images here are small, so one thread costs little.
cv2.setNumThreads(0)
