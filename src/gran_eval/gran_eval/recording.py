"""Recording logic without ROS: topic selection, QoS choice, log times, the bag write path.

The recorder node (`gran_eval.record`) subscribes to topics as serialized (CDR) messages and
hands each one to `BagRecorder.write`, which writes it with `gran_common.bagio.BagWriter`
(rosbag2 version 9, MCAP by default; one chunk per message, flushed, so a SIGKILL keeps every
message written before it; `gran_common.bagio.recover_bag` makes such a bag readable).

QoS (see docs/ARCHITECTURE.md, "Topics"):
- project topics (gran_common.topics) are subscribed with the reliability and durability of
  the contract: latched topics reliable + transient local, /clock best effort, the rest
  reliable + volatile; every subscription keeps the last RECORDER_DEPTH (1000) messages, so a
  burst waits in the queue instead of being dropped;
- when publishers are already in the graph, the subscription adapts to what they offer
  (rosbag2's rule): reliable only if every publisher is reliable, transient local only if
  every publisher is transient local;
- a connection is added to the bag when its first message arrives, with the publishers'
  offered QoS profiles of that moment as metadata (the subscription's QoS if none is known).

Log time of a message (`time_source`):
- "header" (default): the message's own stamp when it has one: `header.stamp` when its first
  field is a std_msgs/Header, or its leading builtin_interfaces/Time field (rosgraph_msgs/Clock
  `clock`, rcl_interfaces/Log `stamp`); otherwise the receive time. Project messages all carry
  the simulation time of their frame (ARCHITECTURE.md, "Frames, units, time"), so the bag's
  timeline is simulation time and replays at simulation pace. Caveat: messages without a stamp
  get receive (wall-clock) times, which lie on another time base.
- "receive": the recorder's clock when the message was taken (ROS time; system time unless
  use_sim_time).
"""
from __future__ import annotations

import json
import re
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from gran_common import topics
from gran_common.bagio import BagError, BagWriter
from gran_common.typestore import typestore

TIME_SOURCES = ("header", "receive")
STORAGES = ("mcap", "sqlite3")
RELIABILITIES = ("reliable", "best_effort")
DURABILITIES = ("volatile", "transient_local")
HISTORIES = ("keep_last", "keep_all")
INFINITE_NS = 2**63 - 1  # RMW_DURATION_INFINITE
RECORDER_DEPTH = 1000  # keep-last depth of the recorder's subscriptions

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_MSGTYPE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*/msg/[A-Za-z][A-Za-z0-9_]*$")


class RecordingError(ValueError):
    """Bad recorder input (topic name, type, option); the message says what is allowed."""


# --------------------------------------------------------------------------------------------
# QoS

@dataclass(frozen=True)
class QosSpec:
    """A QoS profile in plain values (convertible to rclpy's QoSProfile and rosbags' Qos).

    Durations in nanoseconds; 0 = the middleware default, INFINITE_NS = infinite.
    """

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 10
    deadline_ns: int = 0
    lifespan_ns: int = 0
    liveliness: str = "system_default"
    liveliness_lease_ns: int = 0

    def __post_init__(self) -> None:
        for name, value, allowed in (("reliability", self.reliability, RELIABILITIES),
                                     ("durability", self.durability, DURABILITIES),
                                     ("history", self.history, HISTORIES)):
            if value not in allowed:
                raise RecordingError(f"QoS {name} {value!r} is not one of {allowed}")
        if self.depth < 0:
            raise RecordingError(f"QoS depth must be >= 0, got {self.depth}")

    @property
    def latched(self) -> bool:
        return self.durability == "transient_local"

    def to_bag_qos(self) -> Qos:
        """The rosbags Qos (written into metadata.yaml / the MCAP channel metadata)."""
        def t(ns: int) -> QosTime:
            return QosTime(int(ns) // 10**9, int(ns) % 10**9)
        live = QosLiveliness.__members__.get(self.liveliness.upper(),
                                             QosLiveliness.SYSTEM_DEFAULT)
        return Qos(QosHistory.__members__[self.history.upper()], int(self.depth),
                   QosReliability.__members__[self.reliability.upper()],
                   QosDurability.__members__[self.durability.upper()],
                   t(self.deadline_ns), t(self.lifespan_ns), live, t(self.liveliness_lease_ns),
                   False)

    @classmethod
    def from_bag_qos(cls, q: Qos) -> QosSpec:
        """Inverse of to_bag_qos; unknown / system-default policies map to the defaults."""
        rel = q.reliability.name.lower()
        dur = q.durability.name.lower()
        hist = q.history.name.lower()
        return cls(reliability=rel if rel in RELIABILITIES else "reliable",
                   durability=dur if dur in DURABILITIES else "volatile",
                   history=hist if hist in HISTORIES else "keep_last",
                   depth=max(int(q.depth), 0),
                   deadline_ns=q.deadline.sec * 10**9 + q.deadline.nsec,
                   lifespan_ns=q.lifespan.sec * 10**9 + q.lifespan.nsec,
                   liveliness=q.liveliness.name.lower(),
                   liveliness_lease_ns=(q.liveliness_lease_duration.sec * 10**9
                                        + q.liveliness_lease_duration.nsec))


def project_qos(topic: str) -> QosSpec:
    """QoS of a project topic per the contract (docs/ARCHITECTURE.md), or the default
    (reliable, volatile, keep last 10) for any other topic."""
    if topic in topics.LATCHED_TOPICS:
        return QosSpec("reliable", "transient_local", "keep_last", 1)
    if topic in topics.BEST_EFFORT_TOPICS:
        return QosSpec("best_effort", "volatile", "keep_last", 1)
    return QosSpec("reliable", "volatile", "keep_last", 10)


def subscription_qos(topic: str, offered: Sequence[QosSpec] = (),
                     depth: int = RECORDER_DEPTH) -> QosSpec:
    """QoS to subscribe `topic` with: adapted to the offered profiles if any are known
    (reliable iff all are reliable, transient local iff all are transient local), else the
    contract's `project_qos`; history keep-last `depth` (default RECORDER_DEPTH), deep enough
    that a burst the Python callback cannot keep up with waits in the queue instead of being
    dropped (a transient-local publisher still hands over only what it keeps)."""
    if depth < 1:
        raise RecordingError(f"subscription depth must be >= 1, got {depth}")
    if not offered:
        return replace(project_qos(topic), depth=depth)
    reliable = all(q.reliability == "reliable" for q in offered)
    latched = all(q.durability == "transient_local" for q in offered)
    return QosSpec("reliable" if reliable else "best_effort",
                   "transient_local" if latched else "volatile", "keep_last", depth)


# --------------------------------------------------------------------------------------------
# Topic selection

def normalize_topic(name: str) -> str:
    """Absolute topic name ("/a/b"); a relative name gets a leading "/". Raises on bad names."""
    if not isinstance(name, str) or not name:
        raise RecordingError(f"topic name must be a non-empty string, got {name!r}")
    full = name if name.startswith("/") else "/" + name
    tokens = full[1:].split("/")
    if full.endswith("/") or any(not _TOKEN.match(t) for t in tokens):
        raise RecordingError(f"invalid topic name {name!r}: tokens of letters, digits and '_' "
                             f"(not starting with a digit) separated by '/'")
    return full


def check_msgtype(msgtype: str) -> str:
    """Validate "pkg/msg/Name" and that the typestore knows it (for the bag's definitions)."""
    if not _MSGTYPE.match(msgtype or ""):
        raise RecordingError(f"message type {msgtype!r} must have the form pkg/msg/Name")
    if msgtype not in typestore().types:
        raise RecordingError(f"message type {msgtype!r} is not known to the typestore "
                             f"(ROS 2 Jazzy standard types and gran_msgs)")
    return msgtype


def parse_topic_args(args: Iterable[str]) -> tuple[dict[str, str], list[str]]:
    """Split recorder topic arguments into typed topics and topics whose type is to be
    discovered. An argument is "TOPIC" or "TOPIC:pkg/msg/Name"; project topics
    (gran_common.topics.TOPIC_TYPES) need no type. Returns ({topic: type}, [pending topics]).
    """
    typed: dict[str, str] = {}
    pending: list[str] = []
    for arg in args:
        name, _, msgtype = arg.partition(":")
        topic = normalize_topic(name)
        if msgtype:
            typed[topic] = check_msgtype(msgtype)
        elif topic in topics.TOPIC_TYPES:
            typed[topic] = topics.TOPIC_TYPES[topic]
        elif topic not in pending:
            pending.append(topic)
    return typed, [t for t in pending if t not in typed]


def default_topics() -> dict[str, str]:
    """All project topics with their types."""
    return dict(topics.TOPIC_TYPES)


def is_hidden(topic: str) -> bool:
    """ROS hidden topic: a token starting with '_'."""
    return any(tok.startswith("_") for tok in topic.split("/") if tok)


def new_discovered(graph: Iterable[tuple[str, Sequence[str]]], known: Iterable[str],
                   wanted: Iterable[str] | None = None, include_hidden: bool = False,
                   exclude: str | None = None) -> tuple[dict[str, str], list[str]]:
    """Pick the topics of the graph to subscribe to next.

    Args:
        graph: (topic, [type names]) as rclpy's get_topic_names_and_types returns.
        known: topics already subscribed (skipped).
        wanted: if given, only these topics are taken; else every topic (--all-discovered).
        include_hidden: also take hidden topics.
        exclude: regular expression; matching topics are skipped.

    Returns:
        ({topic: type} to subscribe, [warnings] for topics that cannot be recorded: several
        types on one topic, or a type the typestore does not know).
    """
    known = set(known)
    wanted_set = set(wanted) if wanted is not None else None
    pattern = re.compile(exclude) if exclude else None
    out: dict[str, str] = {}
    warnings: list[str] = []
    for topic, types in graph:
        if topic in known or (wanted_set is not None and topic not in wanted_set):
            continue
        if wanted_set is None and ((is_hidden(topic) and not include_hidden)
                                   or (pattern is not None and pattern.search(topic))):
            continue
        types = list(types)
        if len(types) != 1:
            warnings.append(f"{topic}: {len(types)} types {types}; not recorded")
            continue
        try:
            out[topic] = check_msgtype(types[0])
        except RecordingError as exc:
            warnings.append(f"{topic}: {exc}; not recorded")
    return out, warnings


# --------------------------------------------------------------------------------------------
# Log times

def stamp_kind(msgtype: str) -> str | None:
    """"header" if the type's first field is a std_msgs/Header, "time" if it is a
    builtin_interfaces/Time, None otherwise (the message has no stamp of its own)."""
    defs = typestore().fielddefs.get(msgtype)
    if not defs or not defs[1]:
        return None
    _name, (_kind, sub) = defs[1][0]
    if sub == "std_msgs/msg/Header":
        return "header"
    if sub == "builtin_interfaces/msg/Time":
        return "time"
    return None


def cdr_stamp_ns(raw: bytes | memoryview) -> int | None:
    """Read a leading builtin_interfaces/Time (int32 sec, uint32 nanosec) from a CDR message.

    Both a std_msgs/Header and a bare Time start with it, right after the 4-byte
    encapsulation header (CDR little endian 00 01 or big endian 00 00). Returns None for
    other encapsulations, short data or a nanosec field >= 1e9.
    """
    b = bytes(raw[:12])
    if len(b) < 12 or b[0] != 0:
        return None
    if b[1] == 1:
        sec, nsec = struct.unpack("<iI", b[4:12])
    elif b[1] == 0:
        sec, nsec = struct.unpack(">iI", b[4:12])
    else:
        return None
    if nsec >= 10**9:
        return None
    return sec * 10**9 + nsec


def log_time_ns(raw: bytes | memoryview, kind: str | None, receive_ns: int,
                time_source: str = "header") -> int:
    """Log time of one message (see module docstring); never negative."""
    if time_source not in TIME_SOURCES:
        raise RecordingError(f"time source {time_source!r} is not one of {TIME_SOURCES}")
    if time_source == "header" and kind is not None:
        t = cdr_stamp_ns(raw)
        if t is not None and t >= 0:
            return t
    return max(int(receive_ns), 0)


# --------------------------------------------------------------------------------------------
# Write path

@dataclass
class TopicRecord:
    """One recorded topic: its type, subscription QoS, stamp kind and message count."""

    msgtype: str
    qos: QosSpec
    kind: str | None
    count: int = 0


class BagRecorder:
    """Writes serialized messages into a new rosbag2 bag (no ROS runtime needed).

    Use: `add_topic` for every subscribed topic, `write` for every received message, `close`
    at the end (writes metadata.yaml). `max_messages` (total over all topics) stops further
    writes once reached (`done` becomes true).
    """

    def __init__(self, path: str | Path, storage: str = "mcap", time_source: str = "header",
                 max_messages: int | None = None, compression: str = "zstd") -> None:
        if storage not in STORAGES:
            raise RecordingError(f"storage {storage!r} is not one of {STORAGES}")
        if time_source not in TIME_SOURCES:
            raise RecordingError(f"time source {time_source!r} is not one of {TIME_SOURCES}")
        if max_messages is not None and max_messages < 1:
            raise RecordingError(f"max_messages must be >= 1 (or None), got {max_messages}")
        self.path = Path(path)
        if self.path.exists():
            raise RecordingError(f"bag {self.path} exists already; choose a new --out")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.storage = storage
        self.time_source = time_source
        self.max_messages = max_messages
        self.topics: dict[str, TopicRecord] = {}
        self.total = 0
        try:
            self._writer = BagWriter(self.path, storage=storage,
                                     compression=compression if storage == "mcap" else "none")
        except BagError as err:
            raise RecordingError(str(err)) from err
        self._writer.set_custom_data("gran/recorder", json.dumps(
            {"time_source": time_source, "storage": storage, "compression": compression}))
        self._writer.open()
        self._connected: set[str] = set()
        self._closed = False

    @property
    def done(self) -> bool:
        return self.max_messages is not None and self.total >= self.max_messages

    def add_topic(self, topic: str, msgtype: str, qos: QosSpec) -> None:
        """Declare a recorded topic (its bag connection is added with its first message)."""
        topic = normalize_topic(topic)
        check_msgtype(msgtype)
        if topic in self.topics:
            if self.topics[topic].msgtype != msgtype:
                raise RecordingError(f"topic {topic} already recorded as "
                                     f"{self.topics[topic].msgtype}, not {msgtype}")
            return
        self.topics[topic] = TopicRecord(msgtype, qos, stamp_kind(msgtype))

    def has_connection(self, topic: str) -> bool:
        return topic in self._connected

    def write(self, topic: str, raw: bytes | memoryview, receive_ns: int,
              offered: Callable[[], Sequence[QosSpec]] | Sequence[QosSpec] | None = None
              ) -> bool:
        """Write one serialized message; return False if it was not written (limit reached
        or recorder closed). `offered` (list, or a callable giving it, asked only for the
        topic's first message) gives the publishers' QoS for the bag's metadata."""
        if self._closed or self.done:
            return False
        rec = self.topics.get(topic)
        if rec is None:
            raise RecordingError(f"topic {topic} was not added; known: {sorted(self.topics)}")
        if topic not in self._connected:
            prof = offered() if callable(offered) else offered
            profiles = list(prof) if prof else [rec.qos]
            self._writer.topic(topic, rec.msgtype, [q.to_bag_qos() for q in profiles])
            self._connected.add(topic)
        conn = self._writer.topic(topic, rec.msgtype)
        t = log_time_ns(raw, rec.kind, receive_ns, self.time_source)
        self._writer.write(conn, t, bytes(raw))
        rec.count += 1
        self.total += 1
        return True

    def counts(self) -> dict[str, int]:
        return {t: r.count for t, r in sorted(self.topics.items())}

    def summary(self) -> str:
        """Per-topic counts as aligned text lines."""
        width = max([len(t) for t in self.topics] + [5])
        lines = [f"{t:<{width}}  {r.count:>8d}  {r.msgtype}"
                 for t, r in sorted(self.topics.items())]
        lines.append(f"{'total':<{width}}  {self.total:>8d}")
        return "\n".join(lines)

    def close(self) -> None:
        """Close the bag (metadata.yaml written); idempotent."""
        if not self._closed:
            self._closed = True
            self._writer.close()

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def offered_from_endpoints(profiles: Iterable[Mapping[str, Any]]) -> list[QosSpec]:
    """QosSpecs from plain dicts (keys of QosSpec; unknown policies become defaults)."""
    out = []
    for p in profiles:
        rel = p.get("reliability", "reliable")
        dur = p.get("durability", "volatile")
        hist = p.get("history", "keep_last")
        out.append(QosSpec(
            reliability=rel if rel in RELIABILITIES else "reliable",
            durability=dur if dur in DURABILITIES else "volatile",
            history=hist if hist in HISTORIES else "keep_last",
            depth=max(int(p.get("depth", 0)), 0),
            deadline_ns=int(p.get("deadline_ns", 0)), lifespan_ns=int(p.get("lifespan_ns", 0)),
            liveliness=str(p.get("liveliness", "system_default")),
            liveliness_lease_ns=int(p.get("liveliness_lease_ns", 0))))
    return out
