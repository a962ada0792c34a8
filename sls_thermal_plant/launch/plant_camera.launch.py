"""Launch the thermal plant and the camera (needs launch_ros, i.e. a ROS 2 Jazzy install):

    ros2 launch sls_thermal_plant plant_camera.launch.py scenario:=paper_gaussian
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description():
    config_dir = os.path.join(get_package_share_directory("sls_thermal_plant"), "config")
    params = PathJoinSubstitution([config_dir, [LaunchConfiguration("scenario"), ".yaml"]])
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value="paper_gaussian", description="scenario file (no .yaml)"),
        Node(package="sls_thermal_plant", executable="thermal_camera", name="thermal_camera", parameters=[params]),
        Node(package="sls_thermal_plant", executable="thermal_plant", name="thermal_plant", parameters=[params]),
    ])
