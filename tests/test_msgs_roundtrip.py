"""Every gran_msgs interface round-trips between two in-process nodes over real DDS topics,
a real service and a real action, with every field checked."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from rosutil import ros_context, spin_until

rclpy = pytest.importorskip("rclpy")

from gran_msgs.action import PlanToTarget  # noqa: E402
from gran_msgs.msg import BoxCommand, BoxState, EpisodeInfo, Plan, SubspaceState  # noqa: E402
from gran_msgs.srv import ResetSim  # noqa: E402
from rclpy.action import ActionClient, ActionServer  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

_counter = itertools.count(1)


def fill(msg):
    """Give every field of `msg` a distinct non-default value (recursively); return msg."""
    for name, typ in msg.get_fields_and_field_types().items():
        v = next(_counter)
        if typ in ("double", "float"):
            setattr(msg, name, v + 0.25)
        elif typ.startswith(("uint", "int", "octet")) and "[" not in typ and "<" not in typ:
            setattr(msg, name, v % 200 + 1)
        elif typ == "boolean":
            setattr(msg, name, True)
        elif typ == "string":
            setattr(msg, name, f"s{v}-ünïcode")
        elif typ.startswith("sequence<double"):
            setattr(msg, name, np.arange(v % 7 + 3, dtype=np.float64) * 0.5 + v)
        elif "/" in typ:
            fill(getattr(msg, name))
        else:
            raise AssertionError(f"test does not know how to fill {name}: {typ}")
    return msg


def assert_same(a, b, path=""):
    assert type(a) is type(b), path
    for name, typ in a.get_fields_and_field_types().items():
        x, y = getattr(a, name), getattr(b, name)
        if "/" in typ and not typ.startswith("sequence"):
            assert_same(x, y, f"{path}.{name}")
        elif typ.startswith("sequence"):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{path}.{name}")
            assert len(x) > 0, f"{path}.{name} was not filled"
        else:
            assert x == y, f"{path}.{name}: {x!r} != {y!r}"


@pytest.fixture()
def two_nodes():
    with ros_context() as ctx:
        a = rclpy.create_node("roundtrip_sender", context=ctx)
        b = rclpy.create_node("roundtrip_receiver", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(a)
        ex.add_node(b)
        try:
            yield a, b, ex
        finally:
            ex.shutdown()
            a.destroy_node()
            b.destroy_node()


@pytest.mark.parametrize("msg_type", [BoxState, BoxCommand, SubspaceState, Plan, EpisodeInfo])
def test_message_round_trip(two_nodes, msg_type):
    a, b, ex = two_nodes
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    got = []
    topic = f"/test/roundtrip/{msg_type.__name__.lower()}"
    b.create_subscription(msg_type, topic, got.append, qos)
    pub = a.create_publisher(msg_type, topic, qos)
    sent = fill(msg_type())
    assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
    pub.publish(sent)
    assert spin_until(ex, lambda: len(got) > 0, 10.0), "message did not arrive"
    assert_same(sent, got[0])


def test_reset_service_round_trip(two_nodes):
    a, b, ex = two_nodes
    req_sent = fill(ResetSim.Request())
    resp_sent = fill(ResetSim.Response())
    seen = []

    def handle(req, resp):
        seen.append(req)
        for name in resp.get_fields_and_field_types():
            setattr(resp, name, getattr(resp_sent, name))
        return resp

    b.create_service(ResetSim, "/test/roundtrip/reset", handle)
    cli = a.create_client(ResetSim, "/test/roundtrip/reset")
    assert spin_until(ex, cli.service_is_ready, 10.0)
    fut = cli.call_async(req_sent)
    assert spin_until(ex, fut.done, 10.0)
    assert_same(req_sent, seen[0])
    assert_same(resp_sent, fut.result())


def test_plan_action_round_trip(two_nodes):
    a, b, ex = two_nodes
    goal_sent = fill(PlanToTarget.Goal())
    fb_sent = fill(PlanToTarget.Feedback())
    result_sent = fill(PlanToTarget.Result())
    seen_goals = []

    def execute(handle):
        seen_goals.append(handle.request)
        handle.publish_feedback(fb_sent)
        handle.succeed()
        return result_sent

    ActionServer(b, PlanToTarget, "/test/roundtrip/plan", execute)
    client = ActionClient(a, PlanToTarget, "/test/roundtrip/plan")
    assert spin_until(ex, client.server_is_ready, 10.0)
    feedback = []
    send = client.send_goal_async(goal_sent, feedback_callback=lambda m: feedback.append(m))
    assert spin_until(ex, send.done, 10.0)
    handle = send.result()
    assert handle.accepted
    res = handle.get_result_async()
    assert spin_until(ex, res.done, 10.0)
    assert spin_until(ex, lambda: len(feedback) > 0, 5.0)
    assert_same(goal_sent, seen_goals[0])
    assert_same(fb_sent, feedback[0].feedback)
    assert_same(result_sent, res.result().result)
