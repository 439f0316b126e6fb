"""ROS 2: the towel corner detector on an Xtion's topics (openni2_camera), publishing grasp points.

    ros2 launch utils/ros_launch/towel_corners.launch.py [ckpt:=PATH] [camera:=camera] [python:=python3] [crop:=none]
        [average:=N] [average_reset_mm:=MM] [average_reset_frac:=F] [grasp_inset:=MM]

The ROS 2 openni2_camera driver (``ros2 launch openni2_camera camera_only.launch.py``, with
``depth_registration: true``) publishes the registered depth on ``/camera/depth/image_raw`` and its
``camera_info`` beside it. realtime.py takes the same path through rclpy as through rospy (data/capture/ros_client.py);
this project's CI has no ROS 2, so this file and that path are untested there.
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration

ROOT = Path(__file__).resolve().parents[2]


def generate_launch_description() -> LaunchDescription:
    arg = LaunchConfiguration
    camera = arg("camera")
    return LaunchDescription([
        DeclareLaunchArgument("ckpt", default_value=str(ROOT / "checkpoints" / "best_ckpt" / "model.pth")),
        DeclareLaunchArgument("camera", default_value="camera"),
        DeclareLaunchArgument("python", default_value="python3"),
        DeclareLaunchArgument("threshold", default_value="0.3"),
        # empty: the checkpoint's crop box (realtime.py reads an empty --crop= as not given)
        DeclareLaunchArgument("crop", default_value=""),
        # empty too: realtime.py's defaults (1 = no averaging, and its reset rule's)
        DeclareLaunchArgument("average", default_value=""),
        DeclareLaunchArgument("average_reset_mm", default_value=""),
        DeclareLaunchArgument("average_reset_frac", default_value=""),
        DeclareLaunchArgument("grasp_inset", default_value=""),
        ExecuteProcess(
            cmd=[arg("python"), str(ROOT / "realtime.py"), "--ckpt", arg("ckpt"), "--source", "ros", "--publish",
                 "--display", "off", "--jsonl", "/dev/null",
                 "--depth_topic", ["/", camera, "/depth/image_raw"], "--rgb_topic", ["/", camera, "/rgb/image_raw"],
                 "--threshold", arg("threshold"), ["--crop=", arg("crop")], ["--average=", arg("average")],
                 ["--average_reset_mm=", arg("average_reset_mm")],
                 ["--average_reset_frac=", arg("average_reset_frac")], ["--grasp_inset=", arg("grasp_inset")]],
            output="screen", sigterm_timeout="2", sigkill_timeout="2"),
    ])
