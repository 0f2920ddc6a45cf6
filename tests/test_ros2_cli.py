"""The `ros2` command: `ros2 run` finds every console script and passes arguments through;
a missing executable gives an error listing the package's executables."""
from __future__ import annotations

import ast
import subprocess
from pathlib import Path

import pytest

from rosutil import ROOT, node_env


def console_scripts() -> list[tuple[str, str]]:
    """(package, executable) of every console_scripts entry of every ament_python package."""
    found = []
    for setup in sorted((ROOT / "src").glob("*/setup.py")):
        tree = ast.parse(setup.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and " = " in node.value and ":" in node.value:
                found.append((setup.parent.name, node.value.split("=")[0].strip()))
    return found


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["ros2", *args], capture_output=True, text=True, env=node_env(),
                          timeout=timeout)


def test_every_package_has_console_scripts():
    pkgs = {p for p, _ in console_scripts()}
    assert {"gran_sim", "gran_model", "gran_ddp", "gran_eval"} <= pkgs


@pytest.mark.parametrize("pkg, exe", console_scripts())
def test_ros2_run_help(pkg, exe):
    res = run("run", pkg, exe, "--help")
    assert res.returncode == 0, f"{pkg} {exe} --help failed:\n{res.stdout}\n{res.stderr}"
    assert "usage" in (res.stdout + res.stderr).lower()


def test_missing_executable_lists_the_packages_executables():
    res = run("run", "gran_sim", "no_such_exe")
    assert res.returncode != 0
    assert "no_such_exe" in res.stderr and "sim_node" in res.stderr


def test_missing_package_is_reported():
    res = run("run", "no_such_pkg", "x")
    assert res.returncode != 0 and "Package 'no_such_pkg' not found" in res.stderr


def test_arguments_including_ros_args_are_passed_through(tmp_path: Path):
    # A throwaway ament prefix with one executable that echoes its argv.
    prefix = tmp_path / "prefix"
    (prefix / "share/ament_index/resource_index/packages").mkdir(parents=True)
    (prefix / "share/ament_index/resource_index/packages/echo_pkg").write_text("")
    (prefix / "lib/echo_pkg").mkdir(parents=True)
    exe = prefix / "lib/echo_pkg/echo"
    exe.write_text("#!/bin/sh\nfor a in \"$@\"; do echo \"[$a]\"; done\n")
    exe.chmod(0o755)
    env = node_env(AMENT_PREFIX_PATH=f"{prefix}:{node_env()['AMENT_PREFIX_PATH']}")
    res = subprocess.run(["ros2", "run", "echo_pkg", "echo", "a b", "--ros-args", "-p",
                          "x:=1", "-r", "__node:=n"], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split("\n")[:-1] == ["[a b]", "[--ros-args]", "[-p]", "[x:=1]", "[-r]",
                                           "[__node:=n]"]
    listing = subprocess.run(["ros2", "pkg", "executables", "echo_pkg"], capture_output=True,
                             text=True, env=env)
    assert listing.stdout.strip() == "echo_pkg echo"
