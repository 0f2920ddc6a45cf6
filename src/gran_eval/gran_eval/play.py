"""Player node: `ros2 run gran_eval play BAG [--rate R | --as-fast-as-possible] [--topics ...]
[--wait-for-subscribers N] [--clock]`.

Republishes a bag's messages on their topics with their recorded types, as serialized CDR
(rclpy's `Publisher.publish(bytes)` publishes raw data), in log-time order:
- default: at the recorded timing scaled by `--rate` (2 = twice as fast); `--max-gap` caps
  pauses (useful when the bag mixes simulation and wall-clock log times);
- `--as-fast-as-possible`: one message after the other with a pause of `--spacing` seconds
  (default 1 ms) in between. Publishers are reliable with a history that holds the whole
  topic, so nothing is dropped on the sending side; a subscriber whose keep-last queue is
  shorter than a burst it cannot keep up with can still lose messages: raise `--spacing`, or
  use `--ack-each` (wait until every reliable subscriber acknowledged each message; with Fast
  DDS's default 3 s heartbeat period this costs up to 3 s per message).
At the end the player waits (up to `--ack-timeout` s) until every message was acknowledged.
QoS per topic: see gran_eval.playback (latched topics transient local).
`--wait-for-subscribers N` waits (up to `--wait-timeout` s) until every played volatile topic
has at least N matched subscriptions (latched topics keep their message for late subscribers,
so they are not waited for), then `--settle` s more. `--clock` publishes rosgraph_msgs/Clock
on /clock with the playback's bag time (before every message and at `--clock-rate` Hz in
between; the bag's own /clock messages are then not replayed). Prints the number of messages
per topic at the end.
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from gran_common import topics
from gran_common.bagio import BagError
from gran_eval.playback import bag_topics, raw_messages, select
from gran_eval.recording import QosSpec, RecordingError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ros2 run gran_eval play",
                                description="Replay a rosbag2 bag on its topics.")
    p.add_argument("bag", help="bag directory (a cut-off MCAP bag is recovered first)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rate", type=float, default=1.0,
                      help="speed factor of the recorded timing (default 1)")
    mode.add_argument("--as-fast-as-possible", action="store_true",
                      help="publish each message once the previous one was acknowledged")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                   help="play only these topics (default: all of the bag)")
    p.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                   help="before starting, wait until every played non-latched topic has N "
                        "subscribers")
    p.add_argument("--settle", type=float, default=0.3, metavar="SEC",
                   help="after the subscribers were found, wait SEC s more so that they also "
                        "match the player's publishers on their side (DDS discovery is not "
                        "symmetric; a volatile subscriber misses what is published earlier)")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="SEC",
                   help="longest wait for subscribers (then it starts with a warning)")
    p.add_argument("--ack-each", action="store_true",
                   help="--as-fast-as-possible: wait for the acknowledgement of every message")
    p.add_argument("--ack-timeout", type=float, default=5.0, metavar="SEC",
                   help="longest wait for acknowledgements (per message with --ack-each, and "
                        "at the end)")
    p.add_argument("--spacing", type=float, default=0.001, metavar="SEC",
                   help="--as-fast-as-possible: pause after every message (default 1 ms)")
    p.add_argument("--max-gap", type=float, default=None, metavar="SEC",
                   help="cap every pause between messages at SEC bag seconds")
    p.add_argument("--clock", action="store_true", help="publish /clock from the bag time")
    p.add_argument("--clock-rate", type=float, default=40.0, metavar="HZ",
                   help="with --clock: /clock rate between messages (default 40 Hz)")
    p.add_argument("--linger", type=float, default=0.2, metavar="SEC",
                   help="keep the publishers alive SEC s after the last message (latched "
                        "topics stay available to late subscribers meanwhile)")
    return p


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    checks = [("--rate", args.rate > 0),
              ("--wait-for-subscribers", args.wait_for_subscribers >= 0),
              ("--wait-timeout", args.wait_timeout >= 0), ("--ack-timeout", args.ack_timeout > 0),
              ("--spacing", args.spacing >= 0), ("--clock-rate", args.clock_rate > 0),
              ("--linger", args.linger >= 0), ("--settle", args.settle >= 0),
              ("--max-gap", args.max_gap is None or args.max_gap >= 0)]
    for name, ok in checks:
        if not ok:
            parser.error(f"{name} has an invalid value (rates > 0, times and counts >= 0)")
    return args


class Player:
    """Publishers for the played topics and the replay loop (the node is `self.node`)."""

    def __init__(self, args: argparse.Namespace, stop: Any, context: Any = None) -> None:
        import rclpy

        from gran_eval.rosio import message_class, to_rclpy_qos

        self.args = args
        self.stop = stop
        infos = bag_topics(args.bag)
        self.infos = select(infos, args.topics)
        if args.clock:
            self.infos.pop(topics.CLOCK, None)
        self.node = rclpy.create_node("gran_player", context=context)
        self.log = self.node.get_logger()
        self.pubs: dict[str, Any] = {}
        for name, info in self.infos.items():
            qos = info.publisher_qos()
            self.pubs[name] = self.node.create_publisher(message_class(info.msgtype), name,
                                                         to_rclpy_qos(qos))
        self.clock_pub = None
        if args.clock:
            from rosgraph_msgs.msg import Clock
            self.clock_pub = self.node.create_publisher(
                Clock, topics.CLOCK, to_rclpy_qos(QosSpec("best_effort", "volatile",
                                                          "keep_last", 1)))
            self._clock_msg = Clock()
        self.counts = {name: 0 for name in self.infos}

    # -- helpers ---------------------------------------------------------------------------
    def wait_for_subscribers(self) -> bool:
        n = self.args.wait_for_subscribers
        if n <= 0:
            return True
        deadline = time.monotonic() + self.args.wait_timeout
        while not self.stop:
            short = [t for t, p in self.pubs.items()
                     if not self.infos[t].latched and p.get_subscription_count() < n]
            if not short:
                time.sleep(self.args.settle)
                return True
            if time.monotonic() >= deadline:
                self.log.warning(f"starting although {short} have fewer than {n} subscribers")
                return False
            time.sleep(0.02)
        return False

    def publish_clock(self, t_ns: int) -> None:
        if self.clock_pub is not None:
            t_ns = max(int(t_ns), 0)
            self._clock_msg.clock.sec = t_ns // 10**9
            self._clock_msg.clock.nanosec = t_ns % 10**9
            self.clock_pub.publish(self._clock_msg)

    def sleep_until(self, wall: float, bag_t0: int, wall_t0: float) -> None:
        """Sleep until monotonic time `wall`, publishing /clock in between if asked."""
        period = 1.0 / self.args.clock_rate
        while not self.stop:
            now = time.monotonic()
            if now >= wall:
                return
            if self.clock_pub is not None:
                self.publish_clock(bag_t0 + int((now - wall_t0) * self.args.rate * 1e9))
            time.sleep(min(wall - now, period if self.clock_pub is not None else 0.05))

    # -- replay ----------------------------------------------------------------------------
    def run(self) -> None:
        from rclpy.duration import Duration

        ack = Duration(seconds=self.args.ack_timeout)
        afap = self.args.as_fast_as_possible
        wall_t0 = time.monotonic()
        bag_t0 = prev_t = None
        offset = 0.0  # [s] due time of the current message after wall_t0
        for topic, _type, t_ns, raw in raw_messages(self.args.bag, list(self.pubs)):
            if self.stop:
                break
            if bag_t0 is None:
                bag_t0 = prev_t = t_ns
            if not afap:
                gap = max(t_ns - prev_t, 0) * 1e-9
                if self.args.max_gap is not None:
                    gap = min(gap, self.args.max_gap)
                offset += gap / self.args.rate
                self.sleep_until(wall_t0 + offset, bag_t0, wall_t0)
                if self.stop:
                    break
            prev_t = t_ns
            self.publish_clock(t_ns)
            pub = self.pubs[topic]
            pub.publish(raw)
            self.counts[topic] += 1
            if afap:
                if self.args.ack_each and not pub.wait_for_all_acked(ack):
                    self.log.warning(f"{topic}: message {self.counts[topic]} not acknowledged "
                                     f"within {self.args.ack_timeout} s")
                if self.args.spacing > 0:
                    time.sleep(self.args.spacing)
        for name, pub in self.pubs.items():
            if not pub.wait_for_all_acked(ack):
                self.log.warning(f"{name}: not every message acknowledged at the end")
        end = time.monotonic() + self.args.linger
        while not self.stop and time.monotonic() < end:
            time.sleep(0.02)

    def summary(self) -> str:
        width = max([len(t) for t in self.counts] + [5])
        lines = [f"{t:<{width}}  {c:>8d}  {self.infos[t].msgtype}"
                 for t, c in sorted(self.counts.items())]
        lines.append(f"{'total':<{width}}  {sum(self.counts.values()):>8d}")
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    argv = list(sys.argv if argv is None else argv)
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from gran_eval.rosio import StopFlag

    args = parse_args(remove_ros_args(argv)[1:])
    stop = StopFlag()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    try:
        try:
            player = Player(args, stop)
        except (BagError, RecordingError) as exc:
            print(f"play: error: {exc}", file=sys.stderr)
            return 2
        try:
            print(f"play: {args.bag}: {sum(i.count for i in player.infos.values())} messages "
                  f"on {len(player.infos)} topics", flush=True)
            player.wait_for_subscribers()
            player.run()
        finally:
            player.node.destroy_node()
        state = "interrupted" if stop else "done"
        print(f"play: {state}\n{player.summary()}", flush=True)
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
