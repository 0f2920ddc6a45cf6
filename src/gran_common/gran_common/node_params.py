"""Declaring node parameters from one table: name, default, description, range, read-only.

A node lists its parameters once (`ParamSpec`s), declares them with descriptors, and reads
them back into a plain dict that its frozen config dataclass is built from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    lo: float | None = None          # inclusive numeric range (None: unbounded)
    hi: float | None = None
    choices: tuple[str, ...] = ()    # allowed values of a string parameter
    read_only: bool = True


def declare(node: Any, specs: list[ParamSpec]) -> dict[str, Any]:
    """Declare every spec on `node` with a ParameterDescriptor; return {name: value}.

    Raises ValueError naming the parameter if a value is outside its range or choices.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    values = {}
    for s in specs:
        desc = ParameterDescriptor(description=s.description, read_only=s.read_only)
        if s.choices:
            desc.additional_constraints = f"one of {list(s.choices)}"
        if s.lo is not None and s.hi is not None and not isinstance(s.default, bool):
            if isinstance(s.default, int):
                desc.integer_range = [IntegerRange(from_value=int(s.lo), to_value=int(s.hi),
                                                   step=0)]
            elif isinstance(s.default, float):
                desc.floating_point_range = [FloatingPointRange(from_value=float(s.lo),
                                                                to_value=float(s.hi), step=0.0)]
        value = node.declare_parameter(s.name, s.default, desc).value
        if s.choices and value not in s.choices:
            raise ValueError(f"parameter {s.name} = {value!r} is not allowed: choose one of "
                             f"{list(s.choices)}")
        if s.lo is not None and not isinstance(value, (bool, str)) and not (
                s.lo <= value <= (s.hi if s.hi is not None else float("inf"))):
            raise ValueError(f"parameter {s.name} = {value!r} is outside [{s.lo}, {s.hi}]")
        values[s.name] = value
    return values


def help_text(prog: str, summary: str, specs: list[ParamSpec]) -> str:
    """usage text listing the parameters (for `ros2 run <pkg> <node> --help`)."""
    lines = [f"usage: ros2 run {prog} [--ros-args -p NAME:=VALUE ... "
             "--params-file FILE.yaml]", "", summary, "", "parameters:"]
    for s in specs:
        rng = f" [{s.lo}, {s.hi}]" if s.lo is not None else ""
        ch = f" {{{', '.join(s.choices)}}}" if s.choices else ""
        lines.append(f"  {s.name} (default {s.default!r}{rng}{ch}): {s.description}")
    return "\n".join(lines)
