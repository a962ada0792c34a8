from glob import glob

from setuptools import find_packages, setup

package_name = "sls_uq_monitor"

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
    description=("Distribution-propagation core, online uncertainty monitor, MCAP recorder, bag replay, "
                 "offline Monte Carlo comparison and the sls-uq command line."),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'uq_monitor = sls_uq_monitor.monitor.node:main',
            'recorder = sls_uq_monitor.recorder:main',
            'replay = sls_uq_monitor.replay:main',
            'sls-uq = sls_uq_monitor.cli:main',
        ],
    },
)
