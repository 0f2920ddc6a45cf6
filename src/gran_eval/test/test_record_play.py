"""Recorder and player over real topics, launch-free: publishers and subscribers in-process
(private rclpy Context), recorder and player started with `ros2 run gran_eval ...`."""
from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from gran_common import topics
from gran_common.bagio import BagError, BagWriter, cloud_positions, make_header, read_messages
from gran_common.typestore import typestore
from rosutil import RosRun, ros_context, spin_until

rclpy = pytest.importorskip("rclpy")

from gran_msgs.msg import BoxState, EpisodeInfo, Plan  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from gran_common.cloud import encode_xy  # noqa: E402

pytestmark = pytest.mark.ros
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def cloud_msg(pos: np.ndarray, k: int) -> PointCloud2:
    lay = encode_xy(pos)
    msg = PointCloud2(height=lay.height, width=lay.width, is_bigendian=lay.is_bigendian,
                      point_step=lay.point_step, row_step=lay.row_step, is_dense=lay.is_dense)
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in lay.fields]
    msg.data = lay.data
    msg.header.frame_id = "box"
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1000 + k, 500
    return msg


def box_msg(k: int) -> BoxState:
    msg = BoxState(step=k, x=0.5 + 0.001 * k, vx=0.1 * k)
    msg.header.stamp.sec, msg.header.stamp.nanosec = k // 60, (k % 60) * 16_666_667
    return msg


def read_partial(bag: Path, scratch: Path) -> list:
    """Messages of a bag still being written (a copy is recovered and read)."""
    shutil.rmtree(scratch, ignore_errors=True)
    if not bag.exists():
        return []
    shutil.copytree(bag, scratch)
    try:
        return list(read_messages(scratch))
    except BagError:
        return []


def wait_partial(bag: Path, scratch: Path, n: int, timeout: float) -> list:
    deadline = time.monotonic() + timeout
    msgs: list = []
    while time.monotonic() < deadline:
        msgs = read_partial(bag, scratch)
        if len(msgs) >= n:
            break
        time.sleep(0.1)
    return msgs


def wait_matched(rec: RosRun, names, timeout: float = 30.0) -> bool:
    """Wait until the recorder reports a reader-side match for every topic in `names` (only
    then are messages of a volatile topic sure to reach it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        log = rec.log()
        if all(f"matched {t}:" in log for t in names):
            return True
        if not rec.alive():
            return False
        time.sleep(0.05)
    return False


@pytest.fixture()
def node():
    with ros_context() as ctx:
        n = rclpy.create_node("gran_eval_test", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(n)
        try:
            yield n, ex
        finally:
            ex.shutdown()
            n.destroy_node()


def test_record_real_topics_then_sigint_closes_the_bag(node, tmp_path):
    n, ex = node
    rng = np.random.default_rng(1)
    clouds = [rng.uniform(-0.2, 0.2, (25, 2)) for _ in range(12)]
    info_pub = n.create_publisher(EpisodeInfo, topics.EPISODE_INFO, LATCHED)
    info_pub.publish(EpisodeInfo(episode_id="ep-latched", num_particles=25))  # before recorder
    bag = tmp_path / "bag"
    rec = RosRun("gran_eval", "record", "--out", str(bag), f"--expect={topics.CLOUD}=12",
                 f"--expect={topics.BOX_STATE}=13", log_dir=tmp_path)
    try:
        cloud_pub = n.create_publisher(PointCloud2, topics.CLOUD, RELIABLE)
        box_pub = n.create_publisher(BoxState, topics.BOX_STATE, RELIABLE)
        plan_pub = n.create_publisher(Plan, topics.PLAN, LATCHED)
        pubs = (cloud_pub, box_pub, plan_pub, info_pub)
        assert spin_until(ex, lambda: all(p.get_subscription_count() > 0 for p in pubs), 30), \
            rec.log()
        assert wait_matched(rec, (topics.CLOUD, topics.BOX_STATE, topics.PLAN)), rec.log()
        for k, c in enumerate(clouds):
            cloud_pub.publish(cloud_msg(c, k))
            box_pub.publish(box_msg(k))
        plan_pub.publish(Plan(horizon=3, target_name="flat", cost_per_iteration=[3.0, 1.0]))
        got = wait_partial(bag, tmp_path / "scratch", 2 * 12 + 2, 20)
        assert len(got) == 26, rec.log()
        # --expect: the 12th cloud is confirmed; the 13th box state never came
        assert f"record: received 12 messages on {topics.CLOUD}" in rec.log(), rec.log()
        assert "messages on /gran/box_state" not in rec.log()
        assert rec.alive()
    finally:
        code = rec.stop(signal.SIGINT)
    log = rec.log_path.read_text()  # RosRun.log() is for a running process
    assert code == 0, log
    assert (bag / "metadata.yaml").is_file(), log
    assert "/gran/cloud" in log and "total" in log and " 26" in log  # counts printed at exit
    with Reader(bag) as r:
        conns = {c.topic: c for c in r.connections}
        assert {t: c.msgcount for t, c in conns.items()} == {
            topics.CLOUD: 12, topics.BOX_STATE: 12, topics.PLAN: 1, topics.EPISODE_INFO: 1}
        for t, c in conns.items():
            assert c.msgtype == topics.TOPIC_TYPES[t]
            assert c.msgdef.data.strip(), f"{t}: no message definition"
        qos_info = conns[topics.EPISODE_INFO].ext.offered_qos_profiles
        assert qos_info and qos_info[0].durability.name == "TRANSIENT_LOCAL"
        assert conns[topics.CLOUD].ext.offered_qos_profiles[0].durability.name == "VOLATILE"
    assert '"time_source": "header"' in (bag / "metadata.yaml").read_text()
    msgs = list(read_messages(bag))
    steps = [m.step for t, _, _, m in msgs if t == topics.BOX_STATE]
    assert steps == list(range(12))
    got_clouds = [(ns, cloud_positions(m)) for t, _, ns, m in msgs if t == topics.CLOUD]
    for k, (ns, pos) in enumerate(got_clouds):
        assert ns == (1000 + k) * 10**9 + 500  # log time = header stamp (default)
        np.testing.assert_allclose(pos, clouds[k], atol=1e-7)  # float32 fields
    box_ns = [ns for t, _, ns, _ in msgs if t == topics.BOX_STATE]
    assert box_ns[1] == 16_666_667
    info = [m for t, _, _, m in msgs if t == topics.EPISODE_INFO]
    assert info[0].episode_id == "ep-latched"


def test_all_discovered_sqlite3_max_messages_and_receive_time(node, tmp_path):
    n, ex = node
    bag = tmp_path / "bag_sqlite"
    pub = n.create_publisher(String, "/test/chatter", RELIABLE)
    t0 = time.time_ns()
    rec = RosRun("gran_eval", "record", "--out", str(bag), "--all-discovered", "--storage",
                 "sqlite3", "--max-messages", "5", "--time", "receive", "--exclude",
                 "^/(rosout|parameter_events)$", "/gran/box_state", log_dir=tmp_path)
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 30), rec.log()
        assert wait_matched(rec, ("/test/chatter",)), rec.log()
        for i in range(8):
            pub.publish(String(data=f"hello {i}"))
            time.sleep(0.02)
        rec.proc.wait(20)  # stops by itself after 5 messages
    finally:
        code = rec.stop(signal.SIGINT)
    log = rec.log_path.read_text()
    assert code == 0, log
    assert "5 messages" in log
    with Reader(bag) as r:
        assert [c.topic for c in r.connections] == ["/test/chatter"]
        assert r.connections[0].msgtype == "std_msgs/msg/String"
        assert [p.suffix for p in bag.iterdir() if p.suffix == ".db3"] == [".db3"]
    msgs = list(read_messages(bag))
    assert [m.data for *_, m in msgs] == [f"hello {i}" for i in range(5)]
    assert all(t0 <= ns <= time.time_ns() for _, _, ns, _ in msgs)  # receive (wall) times


def write_play_bag(path: Path, n_msgs: int = 10, gap_s: float = 0.1) -> None:
    T = typestore().types
    with BagWriter(path) as w:
        w.write_msg(topics.EPISODE_INFO, topics.TOPIC_TYPES[topics.EPISODE_INFO], 0,
                    T["gran_msgs/msg/EpisodeInfo"](
                        header=make_header(0, "world"), episode_id="played", material="ngf",
                        num_particles=3, num_frames=n_msgs, settle_frames=6, frame_dt=1 / 60,
                        box_width=0.5, box_height=0.3, frequency=0.0, amplitude=0.0, seed=3,
                        config_json="{}"))
        for k in range(n_msgs):
            t = int(round(k * gap_s * 1e9))
            w.write_msg(topics.BOX_STATE, topics.TOPIC_TYPES[topics.BOX_STATE], t,
                        T["gran_msgs/msg/BoxState"](header=make_header(t, "world"), step=k,
                                                    x=0.5 + k, y=0.0, vx=0.0, vy=0.0, ax=0.0,
                                                    ay=0.0, width=0.5, height=0.3))


def _play(n, ex, tmp_path, bag, *args):
    """Run the player against an in-process subscriber; return [(wall time, msg)], infos,
    clocks, player log."""
    got, infos, clocks = [], [], []
    n.create_subscription(BoxState, topics.BOX_STATE, lambda m: got.append((time.monotonic(), m)),
                          QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    n.create_subscription(Clock, topics.CLOCK, clocks.append,  # best effort, as rclpy's clock
                          QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    player = RosRun("gran_eval", "play", str(bag), "--wait-for-subscribers", "1", *args,
                    log_dir=tmp_path)
    try:
        assert spin_until(ex, lambda: len(got) >= 10 or not player.alive(), 60), player.log()
        # late joiner: a latched topic reaches a subscriber created after the publisher
        assert spin_until(ex, lambda: bool(n.get_publishers_info_by_topic(
            topics.EPISODE_INFO)), 10), player.log()
        pinfo = n.get_publishers_info_by_topic(topics.EPISODE_INFO)[0].qos_profile
        assert pinfo.durability == DurabilityPolicy.TRANSIENT_LOCAL
        n.create_subscription(EpisodeInfo, topics.EPISODE_INFO, infos.append, LATCHED)
        spin_until(ex, lambda: bool(infos) or not player.alive(), 10)
        assert player.proc.wait(30) == 0, player.log()
    finally:
        player.stop()
    return got, infos, clocks, player.log_path.read_text()


def test_play_at_recorded_timing_with_clock(node, tmp_path):
    n, ex = node
    bag = tmp_path / "play"
    write_play_bag(bag)  # 10 box states 0.1 s apart
    got, infos, clocks, log = _play(n, ex, tmp_path, bag, "--rate", "2", "--clock",
                                    "--linger", "1.5")
    assert [m.step for _, m in got] == list(range(10)), log
    assert [m.x for _, m in got] == [0.5 + k for k in range(10)]
    span = got[-1][0] - got[0][0]
    # 0.9 s of bag time at rate 2 = 0.45 s; the player never publishes early (lower bound
    # minus delivery jitter of the first message), and a loaded 2-core machine may be late
    assert 0.40 <= span <= 1.5, span
    assert infos and infos[0].episode_id == "played"
    assert clocks, "no /clock published"
    stamps = [c.clock.sec + c.clock.nanosec * 1e-9 for c in clocks]
    assert min(stamps) >= 0.0 and max(stamps) <= 0.9 + 1e-9
    assert stamps == sorted(stamps)
    assert "/gran/box_state" in log and "10" in log


def test_play_as_fast_as_possible(node, tmp_path):
    n, ex = node
    bag = tmp_path / "play_fast"
    write_play_bag(bag, n_msgs=10, gap_s=1.0)  # 9 s of bag time
    got, infos, _clocks, log = _play(n, ex, tmp_path, bag, "--as-fast-as-possible",
                                     "--linger", "1.5")
    assert [m.step for _, m in got] == list(range(10)), log
    assert got[-1][0] - got[0][0] < 1.0  # not at the recorded 9 s
    assert infos and infos[0].episode_id == "played"


def test_help_and_bad_arguments(tmp_path):
    import subprocess

    from rosutil import node_env
    for exe in ("record", "play", "evaluate"):
        out = subprocess.run(["ros2", "run", "gran_eval", exe, "--help"], capture_output=True,
                             text=True, env=node_env(), timeout=60)
        assert out.returncode == 0 and "usage" in out.stdout, out.stderr
    bad = subprocess.run(["ros2", "run", "gran_eval", "record", "--out", str(tmp_path / "b"),
                          "not a topic"], capture_output=True, text=True, env=node_env(),
                         timeout=60)
    assert bad.returncode == 2 and "invalid topic name" in bad.stderr
    for item in ("gran/cloud=3", "/gran/cloud=0", "/gran/cloud=x", "/gran/cloud"):
        bad = subprocess.run(["ros2", "run", "gran_eval", "record", "--out",
                              str(tmp_path / "b"), f"--expect={item}"], capture_output=True,
                             text=True, env=node_env(), timeout=60)
        assert bad.returncode == 2 and "must be TOPIC=N" in bad.stderr, (item, bad.stderr)
    missing = subprocess.run(["ros2", "run", "gran_eval", "play", str(tmp_path / "none")],
                             capture_output=True, text=True, env=node_env(), timeout=60)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_episode_played_into_the_recorder_reads_back_identical(tmp_path):
    """Player -> DDS -> recorder: a dataset episode comes back with every message, type and
    value (clouds byte-identical, as both sides pass the serialized data through)."""
    from gran_common.bagio import EpisodeData, read_episode, write_episode
    rng = np.random.default_rng(7)
    F, n = 20, 50
    ep = EpisodeData(positions=rng.uniform(-0.2, 0.2, (F, n, 2)),
                     box_pos=np.c_[0.5 + rng.normal(scale=0.01, size=F), np.zeros(F)],
                     box_vel=np.c_[rng.normal(size=F), np.zeros(F)], accel=rng.normal(size=F - 1),
                     walls=rng.uniform(-0.3, 0.3, (16, 2)),
                     info=dict(episode_id="round-trip", material="ngf", frame_dt=1 / 60,
                               settle_frames=6, box_width=0.5, box_height=0.3, seed=11))
    src, dst = tmp_path / "src", tmp_path / "dst"
    write_episode(src, ep)
    rec = RosRun("gran_eval", "record", "--out", str(dst), log_dir=tmp_path)
    player = None
    try:
        # the player waits for the recorder's subscriptions (--wait-for-subscribers 1)
        player = RosRun("gran_eval", "play", str(src), "--as-fast-as-possible",
                        "--wait-for-subscribers", "1", log_dir=tmp_path)
        assert player.proc.wait(60) == 0, player.log()
        total = 2 + F + F + (F - 1)
        got = wait_partial(dst, tmp_path / "scratch", total, 20)
        assert len(got) == total, (player.log_path.read_text(), rec.log())
    finally:
        if player is not None:
            player.stop()
        code = rec.stop(signal.SIGINT)
    assert code == 0, rec.log_path.read_text()
    back = read_episode(dst)
    assert back.positions.tobytes() == read_episode(src).positions.tobytes()
    np.testing.assert_array_equal(back.box_pos, ep.box_pos)
    np.testing.assert_array_equal(back.accel, ep.accel)
    assert back.info["episode_id"] == "round-trip"
    with Reader(src) as a, Reader(dst) as b:
        assert {(c.topic, c.msgtype, c.msgcount) for c in a.connections} == \
            {(c.topic, c.msgtype, c.msgcount) for c in b.connections}


def test_sigterm_and_duration_close_the_bag(tmp_path):
    timed = RosRun("gran_eval", "record", "--out", str(tmp_path / "timed"), "--duration", "1.0",
                   topics.BOX_STATE, log_dir=tmp_path)
    term = RosRun("gran_eval", "record", "--out", str(tmp_path / "term"), topics.BOX_STATE,
                  log_dir=tmp_path)
    try:
        assert timed.proc.wait(30) == 0, timed.log()
        assert "stopped (1.0 s)" in timed.log()
        deadline = time.monotonic() + 30
        while "record: recording" not in term.log() and time.monotonic() < deadline:
            time.sleep(0.05)  # printed once the signal handlers are installed
        term.send(signal.SIGTERM)
        assert term.proc.wait(20) == 0, term.log()
        assert f"stopped (signal {int(signal.SIGTERM)})" in term.log()
    finally:
        timed.stop()
        term.stop()
    for name in ("timed", "term"):
        assert (tmp_path / name / "metadata.yaml").is_file()
        with Reader(tmp_path / name) as r:
            assert r.message_count == 0
