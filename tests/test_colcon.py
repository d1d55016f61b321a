"""ros_ws is a real colcon workspace: it builds, and with the venv's AMENT_PREFIX_PATH the built
packages and node executables run from the install space."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

PACKAGES = {"msgs_json", "topofold", "topofold_sim", "topofold_perception", "topofold_dynamics",
            "topofold_control"}


@pytest.fixture(scope="module")
def built_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    colcon = shutil.which("colcon") or str(Path(sys.executable).parent / "colcon")
    out = tmp_path_factory.mktemp("colcon")
    env = {**os.environ, "AMENT_PREFIX_PATH": sys.prefix}
    result = subprocess.run(
        [colcon, "--log-base", str(out / "log"), "build", "--base-paths", str(REPO / "ros_ws"),
         "--build-base", str(out / "build"), "--install-base", str(out / "install")],
        cwd=out, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"{len(PACKAGES)} packages finished" in result.stdout, result.stdout
    return out / "install"


def _in_workspace(install: Path, command: str, env: dict[str, str] | None = None
                  ) -> subprocess.CompletedProcess:
    script = f'source "{install}/setup.bash" && {command}'
    base = {**(env or os.environ), "AMENT_PREFIX_PATH": sys.prefix}
    return subprocess.run(["bash", "-c", script], cwd=install.parent, env=base,
                          capture_output=True, text=True, timeout=60)


def test_every_package_is_in_the_install_space(built_workspace: Path) -> None:
    for pkg in PACKAGES:
        assert (built_workspace / pkg / "share" / pkg / "package.xml").exists(), pkg
        index = built_workspace / pkg / "share" / "ament_index" / "resource_index" / "packages"
        assert (index / pkg).exists(), pkg
    schemas = built_workspace / "msgs_json" / "lib" / f"python{sys.version_info.major}." \
        f"{sys.version_info.minor}" / "site-packages" / "msgs_json" / "schemas"
    assert (schemas / "TopoGraph.v1.json").exists()


def test_sourced_workspace_imports_from_install_space(built_workspace: Path) -> None:
    out = _in_workspace(built_workspace, f'"{sys.executable}" -c '
                        '"import msgs_json, topofold; print(msgs_json.__file__)"')
    assert out.returncode == 0, out.stderr
    assert str(built_workspace) in out.stdout


def test_built_sim_executable_is_installed(built_workspace: Path) -> None:
    assert (built_workspace / "topofold_sim" / "lib" / "topofold_sim" / "sim").exists()


@pytest.mark.ros
def test_built_node_runs(built_workspace: Path, ros_env: dict[str, str]) -> None:
    exe = built_workspace / "topofold" / "lib" / "topofold" / "demo_talker"
    out = _in_workspace(built_workspace, f'"{exe}" --ros-args -p count:=3 -p rate_hz:=50.0',
                        env=ros_env)
    assert out.returncode == 0, out.stderr
    assert "hello world: 3" in out.stderr + out.stdout
