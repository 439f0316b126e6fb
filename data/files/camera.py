"""The report's camera (an Asus Xtion; a Kinect alike): OpenNI's default intrinsics for its 640x480 registered
depth, used wherever a focal length is needed and the frames do not give one."""

XTION_INTRINSICS = (570.3422, 570.3422, 319.5, 239.5)  # fx, fy, cx, cy (pixels)
