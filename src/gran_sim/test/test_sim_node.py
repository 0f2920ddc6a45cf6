"""sim_node over real topics: lock-step, the timeout (safe hold) path, rejected commands."""
from __future__ import annotations

import math

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from gran_msgs.msg import BoxCommand, BoxState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from gran_common import topics  # noqa: E402
from gran_common.conversions import cloud_positions, qos  # noqa: E402
from gran_common.timing import stamp_to_step  # noqa: E402
from rosutil import RosRun, ros_context, spin_until  # noqa: E402

N_PART = 200


def test_lockstep_timeout_and_bad_commands(tmp_path):
    sim = RosRun("gran_sim", "sim_node", "--ros-args", "-p", f"n_particles:={N_PART}",
                 "-p", "controlled_steps:=4", "-p", "start_subscribers:=1",
                 "-p", "command_timeout:=1.0",
                 "-p", "brake_time:=0.5", "-p", "max_accel:=10.0", log_dir=tmp_path)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("sim_node_tester", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            states: dict[int, BoxState] = {}
            clouds: dict[int, np.ndarray] = {}
            node.create_subscription(BoxState, topics.BOX_STATE,
                                     lambda m: states.__setitem__(m.step, m),
                                     qos(topics.BOX_STATE, 100))
            node.create_subscription(
                PointCloud2, topics.CLOUD,
                lambda m: clouds.__setitem__(stamp_to_step(m.header.stamp.sec,
                                                           m.header.stamp.nanosec),
                                             cloud_positions(m)), qos(topics.CLOUD, 100))
            pub = node.create_publisher(BoxCommand, topics.BOX_COMMAND, qos(topics.BOX_COMMAND))

            def command(step, a):
                pub.publish(BoxCommand(step=step, accel_x=a, feedforward=a, mode=1))

            # settling: frames 0..5 arrive without any command (C+1 = 6)
            assert spin_until(ex, lambda: 5 in states, 120.0), sim.log()[-3000:]
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
            # bad commands: stale step, NaN, out of range, early step -> rejected, no advance
            for step, a in ((3, 1.0), (5, math.nan), (5, 50.0), (7, 1.0)):
                command(step, a)
            spin_until(ex, lambda: 6 in states, 0.5)
            assert 6 not in states, "a rejected command advanced the simulator"
            # a valid command advances exactly one frame with that acceleration
            command(5, 2.0)
            assert spin_until(ex, lambda: 6 in states, 10.0), sim.log()[-3000:]
            assert states[6].ax == pytest.approx(2.0)
            assert states[6].vx == pytest.approx(2.0 / 60.0, rel=1e-9)
            # no command for step 6: after the 1 s timeout the safe braking command is held
            assert spin_until(ex, lambda: 7 in states, 20.0), sim.log()[-3000:]
            assert states[7].ax == pytest.approx(-states[6].vx / 0.5, rel=1e-6)
            assert spin_until(ex, lambda: len(clouds) >= 8, 5.0)
            node.destroy_node()
            ex.shutdown()
        log = sim.log()
        assert "stale command: step 3" in log
        assert "acceleration nan is not finite" in log
        assert "outside [-10.0, 10.0]" in log
        assert "early command: step 7" in log
        assert "holding the safe command" in log
        assert sorted(states)[:8] == list(range(8))
        assert all(clouds[k].shape == (N_PART, 2) for k in range(8))
        assert all(states[k].ax == 0.0 for k in range(6))
        assert states[0].x == pytest.approx(0.5) and states[0].y == 0.0
    finally:
        sim.stop()


def test_reset_start_waits_for_every_subscriber(tmp_path):
    """reset(start=true) publishes frame 0 only once /gran/box_state and /gran/cloud have
    matched the required subscribers (closed_loop relies on it: a frame published before the
    publisher's side matched was lost under load, and with it the first command)."""
    from gran_msgs.srv import ResetSim
    sim = RosRun("gran_sim", "sim_node", "--ros-args", "-p", f"n_particles:={N_PART}",
                 "-p", "controlled_steps:=2", "-p", "autostart:=false",
                 "-p", "start_subscribers:=1", "-p", "start_cloud_subscribers:=1",
                 "-p", "start_delay:=0.2", log_dir=tmp_path)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("sim_start_tester", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            states: dict[int, BoxState] = {}
            clouds: list[int] = []
            node.create_subscription(BoxState, topics.BOX_STATE,
                                     lambda m: states.__setitem__(m.step, m),
                                     qos(topics.BOX_STATE, 100))
            reset = node.create_client(ResetSim, topics.RESET_SERVICE)
            assert spin_until(ex, reset.service_is_ready, 120.0), sim.log()[-3000:]
            fut = reset.call_async(ResetSim.Request(start=True))
            assert spin_until(ex, fut.done, 30.0) and fut.result().success
            # box_state is matched, /gran/cloud has nobody: the episode must not start
            spin_until(ex, lambda: bool(states), 3.0)
            assert not states, "the simulator started before /gran/cloud had a subscriber"
            node.create_subscription(
                PointCloud2, topics.CLOUD,
                lambda m: clouds.append(stamp_to_step(m.header.stamp.sec,
                                                      m.header.stamp.nanosec)),
                qos(topics.CLOUD, 100))
            assert spin_until(ex, lambda: 5 in states and 5 in clouds, 30.0), \
                sim.log()[-3000:]
            node.destroy_node()
            ex.shutdown()
        assert sorted(states)[:6] == list(range(6))
        assert sorted(clouds)[:6] == list(range(6)), "frame 0 was lost"
    finally:
        sim.stop()
