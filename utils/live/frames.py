"""A live source's frame and the source interface, shared by :mod:`utils.live.sources` and :mod:`utils.live.ros_node`
(its own module, so that the ROS source does not import ``utils.live.sources`` back: no import circle)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from data.files.errors import DatasetError

# the sources' defaults, which realtime.py's flags show
MAX_DT = 1 / 60  # s: the largest depth-RGB time gap of a pair
CAMERA_TIMEOUT = 2.0  # s without a depth image before a warning
DEPTH_SCALE = 0.01  # metres per grey level of a depth video


class SourceError(DatasetError):
    """A source cannot be opened or read; the message says why and what to do."""


@dataclass
class Frame:
    index: int  # position in the source
    t: float  # seconds: sensor stamp (bags, ROS), file time (folders) or wall clock (cameras)
    depth_m: np.ndarray  # float32 metres, 0 = no reading
    rgb: np.ndarray | None = None  # uint8 HxWx3 RGB registered to the depth
    name: str = ""
    header: Any = None  # live ROS: the depth message's header (stamp, frame_id), copied into the outputs


class Source:
    """Iterable of frames; ``intrinsics`` is (fx, fy, cx, cy) when the source knows them."""

    description = "source"
    intrinsics: tuple[float, float, float, float] | None = None

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        """Release devices and subscriptions (no-op for files)."""
