"""A `rosbags` typestore (ROS 2 Jazzy) that also knows the gran_msgs messages.

The .msg files are found, in order, in $GRAN_MSGS_DIR, in share/gran_msgs/msg of every
prefix of AMENT_PREFIX_PATH, and in the source tree next to this package.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore


def gran_msgs_dir() -> Path:
    """Return the directory that holds gran_msgs' .msg files (raises if none found)."""
    candidates: list[Path] = []
    if os.environ.get("GRAN_MSGS_DIR"):
        candidates.append(Path(os.environ["GRAN_MSGS_DIR"]))
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / "share" / "gran_msgs" / "msg")
    candidates.append(Path(__file__).resolve().parents[2] / "gran_msgs" / "msg")
    for c in candidates:
        if (c / "BoxState.msg").is_file():
            return c
    raise FileNotFoundError("gran_msgs .msg files not found; looked in: "
                            + ", ".join(str(c) for c in candidates))


@functools.lru_cache(maxsize=1)
def typestore() -> Typestore:
    """Return the shared Jazzy typestore with every gran_msgs/msg/* type registered."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(gran_msgs_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"gran_msgs/msg/{path.stem}"))
    store.register(types)
    return store
