"""Package boundaries, read from the sources (AST): who may import whom, and every imported
first-party or ROS package declared as an <exec_depend> in the importer's package.xml."""
import ast
import re
import xml.etree.ElementTree as ET

import pytest

from helpers import REPO

PACKAGES = sorted(p.parent.name for p in REPO.glob("*/package.xml"))


def imported_packages(package: str) -> dict[str, set[str]]:
    """{top-level name imported anywhere in the package's modules (lazy imports too): {modules}}."""
    out: dict[str, set[str]] = {}
    for path in sorted((REPO / package / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                out.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return out


def exec_depends(package: str) -> set[str]:
    root = ET.parse(REPO / package / "package.xml").getroot()
    return {e.text.strip() for e in root.iter() if e.tag in ("exec_depend", "depend") and e.text}


def ros_packages() -> set[str]:
    """Packages of the ROS install (ament index), plus what is recognisably ROS by its name."""
    from ament_index_python.packages import get_packages_with_prefixes
    return set(get_packages_with_prefixes())


def is_ros(name: str, index: set[str]) -> bool:
    return name in index or name == "rclpy" or re.fullmatch(r"\w+_(msgs|interfaces)", name) is not None


def test_the_project_packages_are_found():
    assert {"sls_graph", "sls_thermal_plant", "sls_pid_controller", "sls_uq_monitor"} <= set(PACKAGES)


def test_the_controller_needs_neither_the_simulator_nor_the_monitor():
    imports = imported_packages("sls_pid_controller")
    bad = {name: sorted(where) for name, where in imports.items() if name in ("sls_thermal_plant", "sls_uq_monitor")}
    assert not bad, f"sls_pid_controller imports {bad}"
    assert "sls_graph" in imports


def test_sls_graph_imports_no_other_project_package():
    imports = imported_packages("sls_graph")
    bad = {name: sorted(where) for name, where in imports.items() if name in PACKAGES and name != "sls_graph"}
    assert not bad, f"sls_graph imports {bad}"


@pytest.mark.parametrize("package", PACKAGES)
def test_every_imported_project_or_ros_package_is_an_exec_depend(package):
    index = ros_packages()
    declared = exec_depends(package)
    missing = {name: sorted(where) for name, where in imported_packages(package).items()
               if name != package and (name in PACKAGES or is_ros(name, index)) and name not in declared}
    assert not missing, f"{package}/package.xml lacks <exec_depend> for {missing}"
