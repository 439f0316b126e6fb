"""``python -m data.capture``: record frames from a camera or ROS topics (data/capture/record.py)."""

import sys

from data.capture.record import main

sys.exit(main())
