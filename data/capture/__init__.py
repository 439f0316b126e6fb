"""Capture: recording from a camera or ROS (``python -m data.capture``), bags, ingest, colour-tape annotation."""
