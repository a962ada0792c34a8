"""The colcon workspace as ROS tools see it: ament index entries, installed executables, share
files, and the ros2 front end resolving `ros2 run` like ros2run."""
import os
import subprocess

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

PACKAGES = {
    "sls_thermal_plant": {"thermal_plant", "thermal_camera"},
    "sls_pid_controller": {"pid_controller"},
    "sls_uq_monitor": {"uq_monitor", "recorder", "replay", "sls-uq"},
}


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_ament_index_finds_each_package_and_its_files(package):
    # colcon silently builds an invalid package.xml as a plain Python package: no index entry
    prefix = get_package_prefix(package)
    for exe in PACKAGES[package]:
        path = os.path.join(prefix, "lib", package, exe)
        assert os.access(path, os.X_OK), path
    share = get_package_share_directory(package)
    assert os.path.isfile(os.path.join(share, "package.xml"))
    assert {"paper_gaussian.yaml", "paper_uniform.yaml"} <= set(os.listdir(os.path.join(share, "config")))
    assert any(f.endswith(".launch.py") for f in os.listdir(os.path.join(share, "launch")))


def test_ament_index_finds_the_graph_contract_package():
    # sls_graph has no executables, configuration or launch files: only the index entry and package.xml
    prefix = get_package_prefix("sls_graph")
    assert os.path.isfile(os.path.join(prefix, "share", "ament_index", "resource_index", "packages", "sls_graph"))
    assert os.path.isfile(os.path.join(get_package_share_directory("sls_graph"), "package.xml"))


def test_ros2_pkg_executables_lists_every_node():
    out = subprocess.run(["ros2", "pkg", "executables"], capture_output=True, text=True, check=True).stdout
    listed = {tuple(line.split()) for line in out.splitlines()}
    for package, exes in PACKAGES.items():
        assert {(package, e) for e in exes} <= listed


def test_ros2_run_resolves_through_the_index_and_passes_arguments():
    out = subprocess.run(["ros2", "run", "sls_uq_monitor", "sls-uq", "model", "--json"], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    assert '"A"' in out and '"dt": 0.25' in out
    bad = subprocess.run(["ros2", "run", "sls_uq_monitor", "no_such_node"], capture_output=True, text=True)
    assert bad.returncode != 0 and "no_such_node" in bad.stderr and "uq_monitor" in bad.stderr
    missing = subprocess.run(["ros2", "run", "no_such_package", "x"], capture_output=True, text=True)
    assert missing.returncode != 0 and "no_such_package" in missing.stderr
