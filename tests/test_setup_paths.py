"""scripts/setup.sh's system-ROS path, testable without Docker: the detection of a ROS 2
Jazzy install (here a fake one) and the filter that keeps only the non-ROS pins of the lock
(ROS wheels, colcon/catkin and numpy dropped; every other direct requirement pinned to its
lock version), on fake requirement files. The Dockerfile copies what `make demo` needs."""
from __future__ import annotations

import os
import subprocess

from rosutil import ROOT


def _detect(tmp_path, ros_dir, **env):
    req = tmp_path / "req"
    req.mkdir(exist_ok=True)
    (req / "requirements.in").write_text(
        "# fake direct requirements\nros-jazzy-rclpy\ncolcon-common-extensions\nnumpy\n"
        "torch  # the model\nPyYAML\nunpinned-pkg\n")
    (req / "lock.txt").write_text("# fake lock\nros-jazzy-rclpy==7.1.1\nnumpy==2.4.6\n"
                                  "torch==2.15.0\npyyaml==6.0.4\ncolcon-common-extensions"
                                  "==0.3.0\n")
    res = subprocess.run(["bash", str(ROOT / "scripts" / "setup.sh")], capture_output=True,
                         text=True, timeout=60,
                         env=dict(os.environ, GRAN_ROS_DIR=str(ros_dir),
                                  GRAN_SETUP_DETECT_ONLY="1", GRAN_REQUIREMENTS_DIR=str(req),
                                  **env))
    assert res.returncode == 0, res.stderr
    return res.stdout.split()


def test_system_ros_detection_and_non_ros_filter(tmp_path):
    fake = tmp_path / "opt_ros_jazzy"
    fake.mkdir()
    assert _detect(tmp_path, fake) == ["SYSTEM_ROS=0"]  # no setup.bash: the PyPI wheels
    (fake / "setup.bash").write_text("# fake ROS 2 Jazzy\n")
    out = _detect(tmp_path, fake)
    assert out[0] == "SYSTEM_ROS=1"
    assert out[1:] == ["torch==2.15.0", "PyYAML==6.0.4", "unpinned-pkg"]
    assert _detect(tmp_path, fake, GRAN_USE_WHEELS="1") == ["SYSTEM_ROS=0"]


def test_dockerfile_copies_what_the_default_command_needs():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    copied = {line.split()[1] for line in text.splitlines() if line.startswith("COPY ")}
    for needed in ("models", "config", "src", "scripts", "requirements", "tools"):
        assert needed in copied, needed
    assert (ROOT / "models" / "reference" / "metadata.json").is_file()
    assert "make demo" in text
