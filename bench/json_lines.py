"""Results of a bench script as JSON lines: each printed as it comes, all kept for one JSON
file that also records the simulator version, the host kind and the command.

Imported by the bench scripts run as ``python bench/<script>.py`` (bench/ is then on the path).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


class JsonLines:
    """Collects result dicts; :meth:`emit` prints one as a JSON line, :meth:`write` saves all."""

    def __init__(self) -> None:
        self.lines: list[dict] = []

    def emit(self, d: dict) -> None:
        self.lines.append(d)
        print(json.dumps(d), flush=True)

    def write(self, path: str, script: str, argv: list[str] | None, **extra) -> None:
        """Write ``{"sim_version", "host", "command", **extra, "lines"}`` to ``path``;
        ``argv`` None means the process's own arguments."""
        from gran_sim.version import host_signature, simulator_version

        args = sys.argv[1:] if argv is None else argv
        Path(path).write_text(json.dumps({
            "sim_version": simulator_version(), "host": host_signature(),
            "command": f"python bench/{script} " + " ".join(args), **extra,
            "lines": self.lines}, indent=1))
