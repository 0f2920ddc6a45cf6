"""Recorder node: `ros2 run gran_eval record --out BAG [topics...]`.

Subscribes to topics as serialized messages (rclpy raw subscriptions) and writes them into a
rosbag2 bag (MCAP default, crash safe; `--storage sqlite3`) through
`gran_eval.recording.BagRecorder`. Topics: the given ones ("TOPIC" or "TOPIC:pkg/msg/Name";
non-project topics without a type are subscribed once they appear in the graph), else every
project topic (gran_common.topics.TOPIC_TYPES); `--all-discovered` adds every topic seen in the
graph. QoS and log times: see gran_eval.recording. On SIGINT / SIGTERM (after taking the
messages already queued), after `--duration` seconds or `--max-messages` messages it closes
the bag (metadata written) and prints a count per topic. Exit status 0 on a clean close.
If the recorder is killed (SIGKILL), its guardian process (gran_common.bag_guardian) closes
the bag for it, so that a plain rosbags Reader opens it.

Start-up protocol for callers: the line `record: recording N topics into BAG` means the
subscriptions exist and signals are handled; `record: matched TOPIC: K publisher(s)` is printed
when the recorder's side of a subscription matched a publisher. DDS discovery is asymmetric:
a publisher may see the recorder before the recorder sees it, and what it publishes on a
volatile topic in between is lost, so a caller that must not lose the first messages waits
for the "matched" line of that topic. At the other end, `--expect TOPIC=N` prints
`record: received N messages on TOPIC` once the N-th message of TOPIC is in the bag, so a
caller can stop the recorder when the episode's last messages are recorded, not after a guess.
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from typing import Any

from gran_common.node_params import quiet_interrupt
from gran_eval.recording import (
    RECORDER_DEPTH,
    STORAGES,
    TIME_SOURCES,
    BagRecorder,
    RecordingError,
    default_topics,
    new_discovered,
    parse_topic_args,
    subscription_qos,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ros2 run gran_eval record",
        description="Record topics into a rosbag2 bag (MCAP, crash safe).")
    p.add_argument("topics", nargs="*", metavar="TOPIC[:TYPE]",
                   help="topics to record (default: all project topics); TYPE = pkg/msg/Name, "
                        "needed only for a topic that is neither a project topic nor in the "
                        "graph yet")
    p.add_argument("-o", "--out", required=True, help="bag directory to create (must not exist)")
    p.add_argument("--storage", choices=STORAGES, default="mcap",
                   help="storage plugin (default mcap; only mcap bags survive a SIGKILL)")
    p.add_argument("--compression", choices=("zstd", "none"), default="zstd",
                   help="MCAP chunk compression (default zstd; a plain rosbags Reader reads "
                        "both; 'none' to turn it off)")
    p.add_argument("--no-compression", dest="compression", action="store_const",
                   const="none", help="same as --compression none")
    p.add_argument("--all-discovered", action="store_true",
                   help="also record every topic that appears in the ROS graph")
    p.add_argument("--include-hidden", action="store_true",
                   help="with --all-discovered: also hidden topics (a token starting with _)")
    p.add_argument("--exclude", default=None, metavar="REGEX",
                   help="with --all-discovered: skip topics matching this regular expression")
    p.add_argument("--time", dest="time_source", choices=TIME_SOURCES, default="header",
                   help="log time: 'header' = the message's stamp when it has one, else the "
                        "receive time (default); 'receive' = receive time")
    p.add_argument("--max-messages", type=int, default=None, metavar="N",
                   help="stop after N messages in total")
    p.add_argument("--duration", type=float, default=None, metavar="SEC",
                   help="stop after SEC seconds (wall clock)")
    p.add_argument("--depth", type=int, default=RECORDER_DEPTH, metavar="N",
                   help=f"keep-last depth of every subscription (default {RECORDER_DEPTH})")
    p.add_argument("--expect", action="append", default=[], metavar="TOPIC=N",
                   help="print 'record: received N messages on TOPIC' once N messages of "
                        "TOPIC are recorded (repeatable; lets a caller confirm the last frame)")
    p.add_argument("--discovery-period", type=float, default=0.25, metavar="SEC",
                   help="how often the graph is polled for topics still to subscribe")
    return p


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.max_messages is not None and args.max_messages < 1:
        parser.error(f"--max-messages must be >= 1, got {args.max_messages}")
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration must be > 0 seconds, got {args.duration}")
    if args.depth < 1:
        parser.error(f"--depth must be >= 1, got {args.depth}")
    if not args.discovery_period > 0:
        parser.error(f"--discovery-period must be > 0, got {args.discovery_period}")
    args.expected = {}
    for item in args.expect:
        topic, _, n = item.rpartition("=")
        if not topic.startswith("/") or not n.isdigit() or int(n) < 1:
            parser.error(f"--expect {item!r}: must be TOPIC=N with an absolute topic name and "
                         "N >= 1")
        args.expected[topic] = int(n)
    try:
        args.typed, args.pending = parse_topic_args(args.topics)
    except RecordingError as exc:
        parser.error(str(exc))
    if not args.topics:
        args.typed = default_topics()
    return args


class RecorderNode:
    """The rclpy node around a BagRecorder (composition keeps rclpy out of the core)."""

    def __init__(self, args: argparse.Namespace, context: Any = None) -> None:
        import rclpy

        self.args = args
        self.node = rclpy.create_node("gran_recorder", context=context)
        self.log = self.node.get_logger()
        self.rec = BagRecorder(args.out, storage=args.storage, time_source=args.time_source,
                               max_messages=args.max_messages, compression=args.compression)
        self.subs: dict[str, Any] = {}
        self._warned: set[str] = set()
        for topic, msgtype in args.typed.items():
            self._subscribe(topic, msgtype)
        self.pending = [t for t in args.pending if t not in self.subs]
        if self.pending or args.all_discovered:
            self.node.create_timer(args.discovery_period, self._discover)

    def _subscribe(self, topic: str, msgtype: str) -> None:
        from gran_eval.rosio import message_class, offered_qos, to_rclpy_qos
        cls = message_class(msgtype)
        qos = subscription_qos(topic, offered_qos(self.node, topic), self.args.depth)
        self.rec.add_topic(topic, msgtype, qos)
        from rclpy.event_handler import SubscriptionEventCallbacks
        events = SubscriptionEventCallbacks(
            matched=functools.partial(self._on_matched, topic),
            incompatible_qos=functools.partial(self._on_incompatible, topic))
        self.subs[topic] = self.node.create_subscription(
            cls, topic, functools.partial(self._on_message, topic), to_rclpy_qos(qos), raw=True,
            event_callbacks=events)
        self.log.info(f"recording {topic} [{msgtype}] ({qos.reliability}, {qos.durability}, "
                      f"depth {qos.depth})")

    def _on_matched(self, topic: str, info: Any) -> None:
        # Reader-side match: from now on every message of this publisher reaches the bag
        # (messages published before it can be lost for volatile topics, a DDS property).
        what = "matched" if info.current_count_change >= 0 else "unmatched"
        print(f"record: {what} {topic}: {info.current_count} publisher(s)", flush=True)

    def _on_incompatible(self, topic: str, info: Any) -> None:
        self.log.warning(f"{topic}: a publisher offers a QoS incompatible with the recorder's "
                         f"subscription (policy id {info.last_policy_kind}); not recorded")

    def _on_message(self, topic: str, raw: bytes) -> None:
        from gran_eval.rosio import offered_qos
        now = self.node.get_clock().now().nanoseconds
        written = self.rec.write(topic, raw, now, offered=lambda: offered_qos(self.node, topic))
        n = self.rec.topics[topic].count  # BagRecorder's count of what is in the bag
        if written and n == self.args.expected.get(topic):
            print(f"record: received {n} messages on {topic}", flush=True)

    def _discover(self) -> None:
        graph = self.node.get_topic_names_and_types()
        wanted = None if self.args.all_discovered else self.pending
        found, warnings = new_discovered(graph, self.subs, wanted,
                                         include_hidden=self.args.include_hidden,
                                         exclude=self.args.exclude)
        for w in warnings:
            if w not in self._warned:
                self.log.warning(w)
                self._warned.add(w)
        for topic, msgtype in found.items():
            try:
                self._subscribe(topic, msgtype)
            except RecordingError as exc:
                self.log.warning(f"{topic}: {exc}; not recorded")
        self.pending = [t for t in self.pending if t not in self.subs]

    def close(self) -> None:
        for sub in self.subs.values():
            self.node.destroy_subscription(sub)
        self.rec.close()
        self.node.destroy_node()


def drain(executor: Any, rec: BagRecorder, idle_spins: int = 3, limit: float = 2.0) -> None:
    """After a stop signal: take what already waits in the subscription queues, until
    `idle_spins` spins in a row bring no message (at most `limit` seconds)."""
    deadline = time.monotonic() + limit
    idle = 0
    while idle < idle_spins and time.monotonic() < deadline and not rec.done:
        before = rec.total
        executor.spin_once(timeout_sec=0.02)
        idle = idle + 1 if rec.total == before else 0


@quiet_interrupt("record")
def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    argv = list(sys.argv if argv is None else argv)
    from rclpy.utilities import remove_ros_args

    from gran_common import bag_guardian
    args = parse_args(remove_ros_args(argv)[1:])
    guardian = bag_guardian.start(args.out)
    try:
        return _record(args, argv)
    finally:
        guardian.stdin.close()  # the guardian sees EOF: a closed bag is left as it is
        try:
            guardian.wait(10)
        except Exception:  # noqa: BLE001 - it finishes on its own
            pass


def _record(args: argparse.Namespace, argv: list[str]) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from gran_eval.rosio import StopFlag
    stop = StopFlag()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    try:
        try:
            rn = RecorderNode(args)
        except RecordingError as exc:
            print(f"record: error: {exc}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(rn.node)
        print(f"record: recording {len(rn.subs)} topics into {args.out}"
              + (f" ({len(rn.pending)} awaited)" if rn.pending else ""), flush=True)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        why = "signal"
        try:
            while not stop:
                if rn.rec.done:
                    why = f"{args.max_messages} messages"
                    break
                if t_end is not None and time.monotonic() >= t_end:
                    why = f"{args.duration} s"
                    break
                executor.spin_once(timeout_sec=0.05)
            if stop:
                drain(executor, rn.rec)
        finally:
            executor.shutdown()
            rn.close()
        if stop.signal is not None:
            why = f"signal {stop.signal}"
        print(f"record: stopped ({why}); bag {args.out} closed\n{rn.rec.summary()}", flush=True)
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
