<?xml version="1.0"?>
<!-- ROS 1: the towel corner detector on an Xtion's topics (openni2_launch), publishing grasp points.

  ROS_PACKAGE_PATH=$PWD/utils/ros_launch:$ROS_PACKAGE_PATH roslaunch towel_corners towel_corners.launch
  ... start_camera:=true       also start the Xtion (needs the openni2_launch package)
  ... camera:=xtion            the camera's namespace (topics /xtion/depth_registered/image_raw, ...)
  ... crop:=none               the whole frame instead of the checkpoint's crop box (or crop:=TOP,LEFT,H,W)
  ... average:=4               a still scene: the median of the last 4 depth frames (average_reset_mm:=,
                               average_reset_frac:= when it restarts; docs/realtime.md, Averaging a still scene)
  ... grasp_inset:=0            grasp poses at the cloth's tips (mm inside them; default 17.7, a 25 mm tape's centroid)
  ... python:=/path/to/venv/bin/python   the Python that has the project's requirements
-->
<launch>
  <arg name="ckpt" default="$(dirname)/../../checkpoints/best_ckpt/model.pth" />
  <arg name="python" default="python3" />
  <arg name="camera" default="camera" />
  <arg name="start_camera" default="false" />
  <arg name="threshold" default="0.3" />
  <arg name="camera_timeout" default="2.0" />
  <arg name="crop" default="" doc="crop box of the 640x480 frames, top,left,height,width, or none (default: the checkpoint's)" />
  <!-- empty: realtime.py's own defaults (it reads an empty value as not given), so they live in one place -->
  <arg name="average" default="" doc="frames whose per-pixel depth median the detector runs on (default: realtime.py's, 1 = off)" />
  <arg name="average_reset_mm" default="" doc="a pixel moved when it differs from the median by more than this, mm (default: realtime.py's)" />
  <arg name="average_reset_frac" default="" doc="the window restarts when more than this fraction of pixels moved (default: realtime.py's)" />
  <arg name="grasp_inset" default="" doc="grasp points this far inside the cloth's tip, mm (default: realtime.py's, where a 25 mm tape's centroid lies)" />
  <arg name="extra" default="" doc="more realtime.py flags, e.g. '--compile' or '--rgb_topic none'" />

  <include if="$(arg start_camera)" file="$(find openni2_launch)/launch/openni2.launch">
    <arg name="camera" value="$(arg camera)" />
    <arg name="depth_registration" value="true" />
  </include>

  <!-- realtime.py is no catkin script: the package's towel_corners_node runs it with $(arg python) -->
  <node pkg="towel_corners" type="towel_corners_node" name="towel_corners" output="screen" required="true"
        launch-prefix="$(arg python)"
        args="--ckpt $(arg ckpt) --source ros --publish --display off --jsonl /dev/null
              --depth_topic /$(arg camera)/depth_registered/image_raw --rgb_topic /$(arg camera)/rgb/image_raw
              --threshold $(arg threshold) --camera_timeout $(arg camera_timeout) --crop=$(arg crop)
              --average=$(arg average) --average_reset_mm=$(arg average_reset_mm)
              --average_reset_frac=$(arg average_reset_frac) --grasp_inset=$(arg grasp_inset) $(arg extra)" />
</launch>
