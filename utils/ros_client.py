"""The ROS client layer lives in :mod:`data.ros_client` (``data.capture`` uses it, and data/ imports nothing
from utils/). This name stays for the node, the replay tool, the docs and the tests: it is the same module
object, so ``utils.ros_client.X`` and ``data.ros_client.X`` are one thing (patching either patches both)."""

import sys

from data import ros_client as _impl

sys.modules[__name__] = _impl
