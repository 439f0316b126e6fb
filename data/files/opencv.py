"""OpenCV, imported through here so that its thread policy is set before anything uses it.

OpenCV's own thread pool is not fork-safe: a DataLoader or multiprocessing worker forked after the parent used it
can hang. The images here are small, so one thread costs little. Modules import it from here, where they need it,
so that parsing a label file does not load OpenCV.
"""

import cv2

cv2.setNumThreads(0)

__all__ = ["cv2"]
