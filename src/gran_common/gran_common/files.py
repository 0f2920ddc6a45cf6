"""Small file helpers shared by the packages (no ROS)."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["write_json_atomic"]


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as JSON (indent 1) to ``path`` through ``<path>.tmp`` and os.replace, so
    a reader, or a run resumed after a kill, sees the old file or the new one, never a part."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)
    return path
