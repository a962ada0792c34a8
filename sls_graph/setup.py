from setuptools import find_packages, setup

package_name = "sls_graph"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="SLS-UQ maintainers",
    maintainer_email="maintainers@sls-uq.example.org",
    description="The SLS loop's graph contract: topics, message types and QoS, parameter helpers, stamp and "
                "tick rules, image conversion, camera and print-job geometry, and the /sls/uq/* wire format.",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
