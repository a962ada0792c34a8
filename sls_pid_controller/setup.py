from glob import glob

from setuptools import find_packages, setup

package_name = "sls_pid_controller"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["scenarios/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="SLS-UQ maintainers",
    maintainer_email="maintainers@sls-uq.example.org",
    description="PID laser-power controller (paper eq. 6) with clamp and anti-windup, and its ROS 2 node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'pid_controller = sls_pid_controller.controller_node:main',
        ],
    },
)
