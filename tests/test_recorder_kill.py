"""A recorder killed with SIGKILL keeps every message it wrote: numbered BoxState messages are
published at 100 Hz to `ros2 run gran_eval record`, the recorder is SIGKILLed mid-run, and the
recovered bag must hold a gap-free prefix 0..k-1 of the sequence with k at least the number
of messages published up to 0.5 s before the kill (the recorder writes and flushes each
message in its callback, so only what arrived in the last instants may be missing; 0.5 s is
50 periods of margin for a loaded 2-core machine)."""
from __future__ import annotations

import signal
import time

import pytest
from rosbags.rosbag2 import Reader

from gran_common import topics
from gran_common.bagio import is_complete, read_messages, recover_bag
from rosutil import RosRun, ros_context, spin_until

rclpy = pytest.importorskip("rclpy")

from gran_msgs.msg import BoxState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

pytestmark = pytest.mark.ros
RATE_HZ = 100.0
RUN_S = 1.5
MARGIN_S = 0.5


def test_sigkill_keeps_a_gap_free_prefix(tmp_path):
    bag = tmp_path / "killed"
    with ros_context() as ctx:
        node = rclpy.create_node("kill_test_publisher", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        pub = node.create_publisher(BoxState, topics.BOX_STATE,
                                    QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        rec = RosRun("gran_eval", "record", "--out", str(bag), topics.BOX_STATE,
                     log_dir=tmp_path)
        published: list[float] = []
        try:
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 30), rec.log()
            # reader-side match (printed by the recorder): from now on nothing may be lost
            assert spin_until(ex, lambda: f"matched {topics.BOX_STATE}:" in rec.log(), 30), \
                rec.log()
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < RUN_S:
                due = t0 + k / RATE_HZ
                time.sleep(max(0.0, due - time.monotonic()))
                msg = BoxState(step=k, x=0.25 * k)
                msg.header.stamp.sec, msg.header.stamp.nanosec = k, 0
                pub.publish(msg)
                published.append(time.monotonic())
                k += 1
            t_kill = time.monotonic()
            rec.send(signal.SIGKILL)
            rec.proc.wait(10)
            assert rec.proc.returncode == -signal.SIGKILL
        finally:
            rec.stop()
            ex.shutdown()
            node.destroy_node()
    # the recorder's guardian process closes the killed recorder's bag (metadata.yaml and
    # an MCAP footer) so that a plain rosbags Reader opens it without the project's code
    deadline = time.monotonic() + 30
    while not is_complete(bag) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert is_complete(bag), "the guardian did not close the killed recorder's bag"
    cutoff = list(bag.glob("*.mcap.cutoff"))
    assert cutoff, "the cut-off file is kept beside the bag"
    assert b"zstd" in cutoff[0].read_bytes()[:4096], "chunks are zstd-compressed by default"
    assert recover_bag(bag) == -1  # nothing left to recover
    with Reader(bag) as r:
        kept = sum(c.msgcount for c in r.connections)
    steps = [m.step for t, _, _, m in read_messages(bag) if t == topics.BOX_STATE]
    required = sum(t <= t_kill - MARGIN_S for t in published)
    assert kept == len(steps)
    assert steps == list(range(len(steps))), f"not a gap-free prefix: {steps[:5]}..{steps[-5:]}"
    assert required >= 0.5 * RUN_S * RATE_HZ  # the check is not vacuous
    assert len(steps) >= required, (len(steps), required, len(published))
    assert len(steps) <= len(published)
    with Reader(bag) as r:  # a plain rosbags reader opens the recovered bag
        (conn,) = r.connections
        assert conn.msgtype == "gran_msgs/msg/BoxState" and conn.msgcount == len(steps)
    xs = [m.x for t, _, _, m in read_messages(bag)]
    assert xs == [0.25 * k for k in range(len(steps))]
