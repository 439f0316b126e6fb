"""Live: the corner detector, its frame sources, the ONNX export, the ROS node and the bag replayer."""
