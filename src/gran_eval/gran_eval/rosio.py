"""rclpy-side helpers shared by the recorder and player nodes (imports rclpy lazily).

- `message_class("pkg/msg/Name")`: the generated rclpy message class (what
  rosidl_runtime_py.utilities.get_message does; that package is not available as a wheel).
- `to_rclpy_qos` / `offered_qos`: QosSpec <-> rclpy QoSProfile / graph endpoint info.
- `StopFlag`: SIGINT / SIGTERM handlers that only set a flag, so a node's loop can finish its
  work (flush, close the bag) before it exits.
"""
from __future__ import annotations

import importlib
import signal
from typing import Any

from gran_eval.recording import QosSpec, RecordingError, offered_from_endpoints


def message_class(msgtype: str) -> Any:
    """Import the rclpy message class of "pkg/msg/Name" (raises RecordingError if absent)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise RecordingError(f"message type {msgtype!r} must have the form pkg/msg/Name")
    pkg, _, name = parts
    try:
        module = importlib.import_module(f"{pkg}.msg")
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise RecordingError(f"message type {msgtype!r} cannot be imported ({exc}); is its "
                             f"package built and sourced?") from exc


def to_rclpy_qos(spec: QosSpec) -> Any:
    """rclpy QoSProfile of a QosSpec (deadline / lifespan / liveliness left at defaults)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(
        history=(HistoryPolicy.KEEP_ALL if spec.history == "keep_all"
                 else HistoryPolicy.KEEP_LAST),
        depth=max(int(spec.depth), 1),
        reliability=(ReliabilityPolicy.BEST_EFFORT if spec.reliability == "best_effort"
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE))


def _ns(d: Any) -> int:
    try:
        return int(d.nanoseconds)
    except AttributeError:
        return 0


def offered_qos(node: Any, topic: str) -> list[QosSpec]:
    """QoS profiles offered by the publishers of `topic` now in the graph (may be empty)."""
    dicts = []
    for info in node.get_publishers_info_by_topic(topic):
        q = info.qos_profile
        dicts.append({
            "reliability": q.reliability.name.lower(),
            "durability": q.durability.name.lower(),
            "history": q.history.name.lower(),
            "depth": int(q.depth),
            "deadline_ns": _ns(q.deadline), "lifespan_ns": _ns(q.lifespan),
            "liveliness": q.liveliness.name.lower(),
            "liveliness_lease_ns": _ns(q.liveliness_lease_duration)})
    return offered_from_endpoints(dicts)


class StopFlag:
    """Set by SIGINT or SIGTERM (handlers installed on construction, main thread only)."""

    def __init__(self) -> None:
        self.signal: int | None = None
        signal.signal(signal.SIGINT, self._set)
        signal.signal(signal.SIGTERM, self._set)

    def _set(self, signum: int, _frame: Any) -> None:
        self.signal = signum

    def __bool__(self) -> bool:
        return self.signal is not None
