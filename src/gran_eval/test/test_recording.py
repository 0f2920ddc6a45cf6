"""Recorder and player logic without ROS: topic selection, QoS, log times, the write path,
the replay schedule."""
from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from gran_common import topics
from gran_common.bagio import make_command, make_header, read_messages
from gran_common.typestore import typestore
from gran_eval.playback import bag_topics, raw_messages, schedule_offsets, select
from gran_eval.recording import (
    RECORDER_DEPTH,
    BagRecorder,
    QosSpec,
    RecordingError,
    cdr_stamp_ns,
    log_time_ns,
    new_discovered,
    normalize_topic,
    parse_topic_args,
    project_qos,
    stamp_kind,
    subscription_qos,
)


def test_project_qos_follows_the_contract():
    for t in topics.LATCHED_TOPICS:
        q = project_qos(t)
        assert (q.reliability, q.durability, q.depth) == ("reliable", "transient_local", 1)
    assert project_qos(topics.CLOCK).reliability == "best_effort"
    assert project_qos(topics.CLOUD) == QosSpec("reliable", "volatile", "keep_last", 10)
    assert subscription_qos(topics.PLAN).durability == "transient_local"
    assert subscription_qos(topics.PLAN).depth == RECORDER_DEPTH


def test_subscription_adapts_to_offered_qos():
    rel_tl = QosSpec("reliable", "transient_local", "keep_last", 1)
    be_v = QosSpec("best_effort", "volatile", "keep_last", 5)
    assert subscription_qos("/x", [rel_tl]).durability == "transient_local"
    mixed = subscription_qos("/x", [rel_tl, be_v])
    assert (mixed.reliability, mixed.durability) == ("best_effort", "volatile")
    # a contract-latched topic whose actual publisher is volatile: adapt, else nothing matches
    assert subscription_qos(topics.PLAN, [QosSpec()]).durability == "volatile"
    with pytest.raises(RecordingError, match="depth must be >= 1"):
        subscription_qos("/x", depth=0)


def test_qos_round_trips_through_rosbags():
    q = QosSpec("best_effort", "transient_local", "keep_all", 7, deadline_ns=1_500_000_000)
    back = QosSpec.from_bag_qos(q.to_bag_qos())
    assert back.reliability == "best_effort" and back.durability == "transient_local"
    assert back.history == "keep_all" and back.depth == 7 and back.deadline_ns == 1_500_000_000
    with pytest.raises(RecordingError, match="reliability 'sometimes'"):
        QosSpec(reliability="sometimes")


def test_topic_arguments():
    typed, pending = parse_topic_args(["/gran/cloud", "gran/plan", "/a/b:std_msgs/msg/String",
                                       "/unknown"])
    assert typed == {"/gran/cloud": "sensor_msgs/msg/PointCloud2",
                     "/gran/plan": "gran_msgs/msg/Plan", "/a/b": "std_msgs/msg/String"}
    assert pending == ["/unknown"]
    assert normalize_topic("x/y") == "/x/y"
    for bad in ("", "/a//b", "/1a", "/a b", "/a/"):
        with pytest.raises(RecordingError, match="topic name"):
            normalize_topic(bad)
    with pytest.raises(RecordingError, match="pkg/msg/Name"):
        parse_topic_args(["/a:String"])
    with pytest.raises(RecordingError, match="not known to the typestore"):
        parse_topic_args(["/a:nopkg/msg/Nothing"])


def test_discovery_selection():
    graph = [("/gran/cloud", ["sensor_msgs/msg/PointCloud2"]), ("/a", ["std_msgs/msg/String"]),
             ("/_hidden/x", ["std_msgs/msg/String"]), ("/two", ["std_msgs/msg/String",
                                                                "std_msgs/msg/Int32"]),
             ("/rosout", ["rcl_interfaces/msg/Log"]), ("/odd", ["nopkg/msg/Nothing"])]
    found, warns = new_discovered(graph, known=["/gran/cloud"], exclude="^/rosout$")
    assert found == {"/a": "std_msgs/msg/String"}
    assert any("/two" in w for w in warns) and any("/odd" in w for w in warns)
    found, _ = new_discovered(graph, known=[], wanted=["/_hidden/x"])
    assert found == {"/_hidden/x": "std_msgs/msg/String"}
    found, _ = new_discovered(graph, known=[], include_hidden=True)
    assert "/_hidden/x" in found and "/rosout" in found


def test_stamps_read_from_cdr_match_rosbags_serialisation():
    store = typestore()
    T = store.types
    t_ns = 12 * 10**9 + 345_678_901
    msg = make_command(3, 0.5, t_ns, mode=1)
    raw = store.serialize_cdr(msg, "gran_msgs/msg/BoxCommand")
    assert stamp_kind("gran_msgs/msg/BoxCommand") == "header"
    assert cdr_stamp_ns(raw) == t_ns
    clock = T["rosgraph_msgs/msg/Clock"](clock=T["builtin_interfaces/msg/Time"](sec=7, nanosec=9))
    raw_c = store.serialize_cdr(clock, "rosgraph_msgs/msg/Clock")
    assert stamp_kind("rosgraph_msgs/msg/Clock") == "time"
    assert log_time_ns(raw_c, "time", 1, "header") == 7 * 10**9 + 9
    s = store.serialize_cdr(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
    assert stamp_kind("std_msgs/msg/String") is None
    assert log_time_ns(s, None, 55, "header") == 55
    assert log_time_ns(raw, "header", 55, "receive") == 55
    big = store.serialize_cdr(msg, "gran_msgs/msg/BoxCommand", little_endian=False)
    assert cdr_stamp_ns(big) == t_ns
    assert cdr_stamp_ns(b"\x00\x01\x00\x00") is None


def test_bag_recorder_write_path(tmp_path):
    store = typestore()
    path = tmp_path / "rec"
    rec = BagRecorder(path, max_messages=5)
    rec.add_topic(topics.BOX_COMMAND, "gran_msgs/msg/BoxCommand", subscription_qos("/x"))
    rec.add_topic(topics.PLAN, "gran_msgs/msg/Plan", project_qos(topics.PLAN))
    for k in range(4):
        raw = store.serialize_cdr(make_command(k, 0.1 * k, 10**9 * k, mode=1),
                                  "gran_msgs/msg/BoxCommand")
        assert rec.write(topics.BOX_COMMAND, raw, receive_ns=999)
    plan = store.types["gran_msgs/msg/Plan"](
        header=make_header(5, "box"), horizon=0, state_dim=0, control_dim=1, start_step=0,
        num_modes=0, history=0, nominal_controls=np.zeros(0), nominal_states=np.zeros(0),
        feedforward=np.zeros(0), gains=np.zeros(0), control_min=0.0, control_max=0.0,
        final_cost=0.0, iterations=0, cost_per_iteration=np.zeros(0), converged=False,
        termination="", target_name="t", model_id="m")
    assert rec.write(topics.PLAN, store.serialize_cdr(plan, "gran_msgs/msg/Plan"), 1,
                     offered=[QosSpec("reliable", "transient_local", "keep_last", 1)])
    assert rec.done and not rec.write(topics.PLAN, b"", 1)  # limit of 5 reached
    with pytest.raises(RecordingError, match="not added"):
        BagRecorder(tmp_path / "other").write("/nope", b"", 0)
    assert "total" in rec.summary() and rec.counts()[topics.BOX_COMMAND] == 4
    rec.close()
    rec.close()  # idempotent
    with Reader(path) as r:
        conns = {c.topic: c for c in r.connections}
        assert conns[topics.PLAN].ext.offered_qos_profiles[0].durability.name == \
            "TRANSIENT_LOCAL"
        assert "std_msgs/Header header" in conns[topics.BOX_COMMAND].msgdef.data
    got = list(read_messages(path))
    assert [ns for t, _, ns, _ in got if t == topics.BOX_COMMAND] == [10**9 * k for k in range(4)]
    with pytest.raises(RecordingError, match="exists already"):
        BagRecorder(path)
    with pytest.raises(RecordingError, match="storage"):
        BagRecorder(tmp_path / "x", storage="rosbag1")
    # playback side: topics, QoS for republishing, raw messages
    infos = bag_topics(path)
    assert infos[topics.PLAN].latched and infos[topics.PLAN].publisher_qos().depth == 1
    assert not infos[topics.BOX_COMMAND].latched
    assert infos[topics.BOX_COMMAND].publisher_qos().depth == 10
    assert [t for t, *_ in raw_messages(path, [topics.PLAN])] == [topics.PLAN]
    with pytest.raises(Exception, match="not in the bag"):
        select(infos, ["/gran/cloud"])


def test_schedule_offsets():
    t = np.array([0, 100, 100, 400, 10_000]) * 10**6  # ms -> ns
    np.testing.assert_allclose(schedule_offsets(t, rate=1.0), [0, 0.1, 0.1, 0.4, 10.0])
    np.testing.assert_allclose(schedule_offsets(t, rate=2.0), [0, 0.05, 0.05, 0.2, 5.0])
    np.testing.assert_allclose(schedule_offsets(t, 1.0, max_gap=0.5), [0, 0.1, 0.1, 0.4, 0.9])
    with pytest.raises(ValueError, match="rate"):
        schedule_offsets(t, rate=0)
    with pytest.raises(ValueError, match="non-decreasing"):
        schedule_offsets(t[::-1])
