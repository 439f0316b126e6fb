<?xml version="1.0"?>
<!-- Makes this folder the ROS 1 package "towel_corners", so that roslaunch can start realtime.py:
     ROS_PACKAGE_PATH=$PWD/utils/ros_launch:$ROS_PACKAGE_PATH roslaunch towel_corners towel_corners.launch -->
<package format="2">
  <name>towel_corners</name>
  <version>0.1.0</version>
  <description>Towel corner detection in depth images (stacked hourglass): grasp points as ROS messages.</description>
  <maintainer email="lab@example.org">towel-corner-detection</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
</package>
