"""Launch the whole graph for users who have launch_ros (a ROS 2 Jazzy install):

    ros2 launch sls_uq_monitor sls_loop.launch.py scenario:=paper_uniform record:=true

Without launch_ros (the registry's wheels have none), use `sls-uq run`, which starts the same nodes.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description():
    config_dir = os.path.join(get_package_share_directory("sls_uq_monitor"), "config")
    params = PathJoinSubstitution([config_dir, [LaunchConfiguration("scenario"), ".yaml"]])
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value="paper_gaussian",
                              description="scenario file in share/sls_uq_monitor/config (without .yaml)"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder"),
        DeclareLaunchArgument("monitor", default_value="true", description="start the uq_monitor"),
        Node(package="sls_uq_monitor", executable="recorder", name="recorder", parameters=[params],
             condition=IfCondition(LaunchConfiguration("record"))),
        Node(package="sls_uq_monitor", executable="uq_monitor", name="uq_monitor", parameters=[params],
             condition=IfCondition(LaunchConfiguration("monitor"))),
        Node(package="sls_pid_controller", executable="pid_controller", name="pid_controller", parameters=[params]),
        Node(package="sls_thermal_plant", executable="thermal_camera", name="thermal_camera", parameters=[params]),
        Node(package="sls_thermal_plant", executable="thermal_plant", name="thermal_plant", parameters=[params]),
    ])
