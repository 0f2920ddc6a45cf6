"""Playback logic without ROS: what a bag holds, publisher QoS, and the replay schedule.

The player node (`gran_eval.play`) publishes the serialized messages of a bag (in log-time
order) on their topics with their types. QoS per topic: transient local ("latched", depth 1)
when every offered profile in the bag's metadata is transient local, or, if the bag has no
QoS metadata for the topic, when it is a latched project topic; best effort if the recorded
publishers were best effort (or it is /clock without metadata); otherwise reliable, volatile,
with a history deep enough to hold the whole topic (at most 1000), so a subscriber that
matched before the start loses nothing.

Schedule: message i is due `offset_i` seconds after the start, with
``offset_i = sum_{j < i} min(t_{j+1} - t_j, max_gap) / rate`` (t = log time; max_gap = None
keeps every gap; gaps are >= 0 as messages are read in log-time order).
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader

from gran_common import topics
from gran_common.bagio import BagError, is_complete, recover_bag
from gran_eval.recording import QosSpec

MAX_DEPTH = 1000


@dataclass
class TopicInfo:
    """A topic of a bag: type, message count and the offered QoS of its metadata."""

    name: str
    msgtype: str
    count: int
    offered: list[QosSpec] = field(default_factory=list)

    @property
    def latched(self) -> bool:
        if self.offered:
            return all(q.durability == "transient_local" for q in self.offered)
        return self.name in topics.LATCHED_TOPICS

    @property
    def best_effort(self) -> bool:
        if self.offered:
            return any(q.reliability == "best_effort" for q in self.offered)
        return self.name in topics.BEST_EFFORT_TOPICS

    def publisher_qos(self) -> QosSpec:
        """QoS to republish this topic with (see module docstring)."""
        if self.latched:
            return QosSpec("best_effort" if self.best_effort else "reliable",
                           "transient_local", "keep_last", 1)
        return QosSpec("best_effort" if self.best_effort else "reliable", "volatile",
                       "keep_last", int(min(max(self.count, 10), MAX_DEPTH)))


def _open(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if not path.is_dir():
        raise BagError(f"bag {path} is not a directory (a rosbag2 bag is a directory with "
                       "metadata.yaml and .mcap files)")
    if not is_complete(path):
        recover_bag(path)
    return path


@contextlib.contextmanager
def _reader(path: str | Path) -> Iterator[Any]:
    """A rosbags Reader of the bag; any error of a truncated, empty or garbage bag becomes a
    BagError that names the bag (the CLIs print it on one line)."""
    try:
        with Reader(_open(path)) as reader:
            yield reader
    except BagError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags/mcap raise many types for bad files
        raise BagError(f"bag {path} cannot be read ({type(err).__name__}: {err})") from err


def bag_topics(path: str | Path) -> dict[str, TopicInfo]:
    """Topics of a bag (recovering a cut-off MCAP bag first)."""
    out: dict[str, TopicInfo] = {}
    with _reader(path) as reader:
        for c in reader.connections:
            qos = [QosSpec.from_bag_qos(q) for q in (c.ext.offered_qos_profiles or [])]
            if c.topic in out:
                out[c.topic].count += c.msgcount
                out[c.topic].offered.extend(qos)
            else:
                out[c.topic] = TopicInfo(c.topic, c.msgtype, c.msgcount, qos)
    return out


def select(infos: dict[str, TopicInfo], wanted: Iterable[str] | None) -> dict[str, TopicInfo]:
    """The topics to play: all of the bag, or `wanted` (each must be in the bag)."""
    if wanted is None:
        return dict(infos)
    wanted = list(wanted)
    missing = [t for t in wanted if t not in infos]
    if missing:
        raise BagError(f"topics {missing} are not in the bag; it holds {sorted(infos)}")
    return {t: infos[t] for t in wanted}


def raw_messages(path: str | Path, wanted: Iterable[str] | None = None
                 ) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield (topic, msgtype, log time ns, serialized CDR bytes) in log-time order."""
    wanted_set = set(wanted) if wanted is not None else None
    with _reader(path) as reader:
        conns = [c for c in reader.connections if wanted_set is None or c.topic in wanted_set]
        for conn, t_ns, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, int(t_ns), bytes(raw)


def schedule_offsets(t_ns: np.ndarray, rate: float = 1.0,
                     max_gap: float | None = None) -> np.ndarray:
    """Offsets [s] after the start at which messages with log times t_ns [k] are due."""
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a finite number > 0, got {rate}")
    if max_gap is not None and not max_gap >= 0:
        raise ValueError(f"max_gap must be >= 0 seconds or None, got {max_gap}")
    t = np.asarray(t_ns, dtype=np.int64)
    if t.size == 0:
        return np.zeros(0)
    gaps = np.diff(t).astype(np.float64) * 1e-9
    if np.any(gaps < 0):
        raise ValueError("log times must be non-decreasing (read the bag in log-time order)")
    if max_gap is not None:
        gaps = np.minimum(gaps, max_gap)
    return np.concatenate([[0.0], np.cumsum(gaps)]) / rate
