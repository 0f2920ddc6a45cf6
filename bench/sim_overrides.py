"""`--set SECTION.FIELD=NUMBER` command-line overrides of SimConfig, shared by the bench
scripts run as ``python bench/<script>.py`` (bench/ is then on the path)."""
from __future__ import annotations

from collections.abc import Callable


def parse_overrides(items: list[str], error: Callable[[str], object]) -> dict:
    """["ngf.A=2.4", "scene.wall_friction=0.15"] -> {"ngf": {"A": 2.4}, "scene": {...}};
    calls error(message) (argparse's ``parser.error``) on an item of another form."""
    overrides: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        try:
            number = float(value)
        except ValueError:
            sep = ""
        if not (sep and dot and section and name):
            error(f"--set {item!r}: SECTION.FIELD=NUMBER (e.g. ngf.A=2.4 or "
                  f"scene.wall_friction=0.15)")
        overrides.setdefault(section, {})[name] = number
    return overrides
