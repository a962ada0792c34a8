from glob import glob

from setuptools import find_packages, setup

package_name = "sls_thermal_plant"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["models/*.json", "data/mlx90640/*.csv"]},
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
    description=("Heat-bed thermal plant (paper eq. 4/5 on a grid), its reduced-order control model, and "
                 "the MLX90640 thermal-camera model, with their ROS 2 nodes."),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'thermal_plant = sls_thermal_plant.plant_node:main',
            'thermal_camera = sls_thermal_plant.camera_node:main',
        ],
    },
)
