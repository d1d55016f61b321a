"""DESIGN.md section 2: the cores never import rclpy or ROS message packages.

Only the thin node modules may: a file called ``node.py``, or anything under a ``nodes/`` or
``ros/`` folder. Imports are read from the syntax tree, so a lazy import inside a function
counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

PACKAGES = ("msgs_json", "topofold", "topofold_sim", "topofold_perception",
            "topofold_dynamics", "topofold_control")
ROS_MODULES = ("rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "rosgraph_msgs",
               "visualization_msgs", "diagnostic_msgs", "builtin_interfaces", "rcl_interfaces",
               "std_srvs")


def is_thin_ros_module(path: Path) -> bool:
    rel = path.relative_to(REPO).parts
    return path.name == "node.py" or "nodes" in rel[:-1] or "ros" in rel[:-1]


def ros_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        else:
            continue
        found += [n for n in names if n.split(".")[0] in ROS_MODULES]
    return found


def core_modules() -> list[Path]:
    files = [p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))]
    return [p for p in files if not is_thin_ros_module(p)]


def test_the_rule_sees_the_cores() -> None:
    cores = core_modules()
    assert REPO / "msgs_json" / "codec.py" in cores
    assert REPO / "topofold" / "measure.py" in cores
    assert not is_thin_ros_module(REPO / "topofold" / "bag" / "cli.py")


def test_the_checker_catches_a_lazy_import(tmp_path: Path) -> None:
    sample = tmp_path / "core.py"
    sample.write_text("def f():\n    from sensor_msgs.msg import Image\n    import rclpy.node\n")
    assert ros_imports(sample) == ["sensor_msgs.msg", "rclpy.node"]


@pytest.mark.parametrize("path", core_modules(), ids=lambda p: str(p.relative_to(REPO)))
def test_core_module_does_not_import_ros(path: Path) -> None:
    assert ros_imports(path) == [], (
        f"{path.relative_to(REPO)} is a core module but imports {ros_imports(path)}; move the "
        "ROS part into the package's node.py (DESIGN.md section 2)")
