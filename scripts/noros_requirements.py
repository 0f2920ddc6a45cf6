"""Print the pinned requirements for a machine with a system ROS 2 Jazzy install.

Takes the direct dependencies of requirements/requirements.in, drops the ROS 2 wheels and
the build tools ROS provides (colcon, catkin_pkg) and numpy (the system ROS message
extensions are built against the distribution's numpy ABI), and pins each remaining one to
its version in requirements/lock.txt. Used by scripts/setup.sh (docker/Dockerfile path).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

SKIP = re.compile(r"^(ros-jazzy-|colcon|catkin|numpy$)", re.IGNORECASE)


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def main() -> None:
    req_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "requirements")
    pins = {}
    for line in (req_dir / "lock.txt").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, ver = line.split("==", 1)
            pins[norm(name)] = ver.strip()
    for line in (req_dir / "requirements.in").read_text().splitlines():
        name = line.split("#", 1)[0].strip()
        if not name or SKIP.match(name):
            continue
        ver = pins.get(norm(name))
        print(f"{name}=={ver}" if ver else name)


if __name__ == "__main__":
    main()
