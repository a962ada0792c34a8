"""Launch the PID controller (needs launch_ros, i.e. a ROS 2 Jazzy install):

    ros2 launch sls_pid_controller controller.launch.py scenario:=paper_gaussian
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description():
    config_dir = os.path.join(get_package_share_directory("sls_pid_controller"), "config")
    params = PathJoinSubstitution([config_dir, [LaunchConfiguration("scenario"), ".yaml"]])
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value="paper_gaussian", description="scenario file (no .yaml)"),
        Node(package="sls_pid_controller", executable="pid_controller", name="pid_controller", parameters=[params]),
    ])
