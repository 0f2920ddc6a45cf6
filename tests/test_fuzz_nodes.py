"""Seeded fuzz of every node over real topics, services and actions.

For each node and each topic, service and action it consumes, malformed versions of every
field are sent (NaN, +-inf, huge, negative, wrong sizes and counts, old / future / max step
indices, duplicates, bursts, empty), in a seeded random order. Asserted: the process stays
alive, the reasons are logged (rate-limited: fewer lines than bad messages) with no
traceback, nothing non-finite is published, and the next good message is handled.
The fast variant (make test) sends each case once; the slow variant repeats with more
seeds and longer bursts (pytest --run-slow).
"""
from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from gran_msgs.action import PlanToTarget  # noqa: E402
from gran_msgs.msg import BoxCommand, BoxState, Plan, SubspaceState  # noqa: E402
from gran_msgs.srv import ResetSim  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from gran_common import topics  # noqa: E402
from gran_common.conversions import cloud_msg, qos  # noqa: E402
from gran_common.timing import step_to_ns  # noqa: E402
from rosutil import RosRun, ros_context, spin_until  # noqa: E402
from tf2_msgs.msg import TFMessage  # noqa: E402
from tiny_model import make_tiny_model_dir  # noqa: E402

BAD = [math.nan, math.inf, -math.inf, 1e9, -1e12, 1e308]
MAX_U32 = 2**32 - 1


def _finite(*values) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=np.float64))) for v in values)


def _warn_lines(log: str) -> int:
    return sum(1 for line in log.splitlines() if "[WARN]" in line or "WARN" in line[:40])


def _raw_cloud(base, step, frame="box", **patch):
    msg = cloud_msg(base, step_to_ns(step), frame)
    for k, v in patch.items():
        setattr(msg, k, v)
    return msg


def _nan_cloud(base, step, value):
    msg = cloud_msg(base, step_to_ns(step), "box")
    raw = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 3).copy()
    raw[len(raw) // 2, 1] = value
    msg.data = raw.tobytes()
    return msg


def _cloud_cases(base, rng):
    """(label, message) of malformed clouds."""
    out = [("too few points", cloud_msg(base[:-3], step_to_ns(6), "box")),
           ("empty", _raw_cloud(base[:0], 6)),
           ("wrong frame", cloud_msg(base, step_to_ns(6), "world")),
           ("non-frame stamp", _raw_cloud(base, 6)),
           ("max stamp", _raw_cloud(base, 6)),
           ("truncated data", _raw_cloud(base, 6)),
           ("point_step 0", _raw_cloud(base, 6, point_step=0)),
           ("no fields", _raw_cloud(base, 6, fields=[])),
           ("int8 x field", _raw_cloud(base, 6, fields=[
               PointField(name="x", offset=0, datatype=1, count=1),
               PointField(name="y", offset=4, datatype=7, count=1)]))]
    out[3][1].header.stamp.nanosec += 6_000_000  # more than a quarter frame off
    out[4][1].header.stamp.sec = 2**31 - 1
    out[5][1].data = bytes(out[5][1].data)[:-7]
    out += [(f"coordinate {v}", _nan_cloud(base, 6, v)) for v in (math.nan, math.inf, 3e38)]
    rng.shuffle(out)
    return out


def test_model_node_fuzz(tmp_path):
    _model_node_fuzz(tmp_path, 0, 1)


@pytest.mark.slow
def test_model_node_fuzz_long(tmp_path):
    _model_node_fuzz(tmp_path, 1, 4)


def _model_node_fuzz(tmp_path, seed, rounds):
    model_dir = make_tiny_model_dir(tmp_path / "model", num_particles=40)
    from gran_model.model_io import load_model
    model = load_model(model_dir)
    proc = RosRun("gran_model", "model_node", "--ros-args", "-p", f"model_dir:={model_dir}",
                  log_dir=tmp_path)
    rng = np.random.default_rng(seed)
    base = model.pca.mean[:, None] + np.zeros((40, 2))
    frames = [base + rng.normal(scale=1e-3, size=(40, 2)) for _ in range(6)]
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("model_fuzzer", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            states, preds, bad_out = {}, {}, []

            def on_out(m, table):
                vals = [m.coords, m.box_x, m.box_y] + ([] if m.predicted
                                                       else [m.reconstruction_rmse])
                if not _finite(*vals):  # predictions carry rmse NaN by definition
                    bad_out.append(m)
                table[m.step] = m

            node.create_subscription(SubspaceState, topics.SUBSPACE_STATE,
                                     lambda m: on_out(m, states),
                                     qos(topics.SUBSPACE_STATE, 100))
            node.create_subscription(SubspaceState, topics.SUBSPACE_PREDICTION,
                                     lambda m: on_out(m, preds),
                                     qos(topics.SUBSPACE_PREDICTION, 100))
            pc = node.create_publisher(PointCloud2, topics.CLOUD, qos(topics.CLOUD, 100))
            pb = node.create_publisher(BoxState, topics.BOX_STATE, qos(topics.BOX_STATE, 100))
            pu = node.create_publisher(BoxCommand, topics.BOX_COMMAND,
                                       qos(topics.BOX_COMMAND, 100))
            pw = node.create_publisher(PointCloud2, topics.WALLS, qos(topics.WALLS))

            def good(k):
                pb.publish(BoxState(step=k, x=0.5, y=0.0, width=0.4))
                pc.publish(cloud_msg(frames[k], step_to_ns(k), "box"))

            def good_episode():
                states.clear()
                preds.clear()
                deadline = time.monotonic() + 30
                while 0 not in states and time.monotonic() < deadline:
                    good(0)
                    spin_until(ex, lambda: 0 in states, 0.3)
                for k in range(1, 6):
                    good(k)
                assert spin_until(ex, lambda: len(states) >= 6, 20), proc.log()
                for _ in range(60):
                    pu.publish(BoxCommand(step=5, accel_x=1.0))
                    if spin_until(ex, lambda: 6 in preds, 0.3):
                        break
                assert 6 in preds, (sorted(states), sorted(preds), proc.log()[-3000:])

            assert spin_until(ex, lambda: pc.get_subscription_count() > 0
                              and pu.get_subscription_count() > 0, 60.0), proc.log()
            good_episode()
            sent = 0
            for _ in range(rounds):
                for _label, msg in _cloud_cases(base, rng):
                    pc.publish(msg)
                    sent += 1
                for v in rng.permutation(BAD):
                    pb.publish(BoxState(step=6, x=float(v), y=0.0))
                    pb.publish(BoxState(step=6, x=0.5, y=float(v)))
                    pu.publish(BoxCommand(step=int(rng.integers(0, 7)), accel_x=float(v)))
                    pw.publish(_nan_cloud(frames[0][:8], 0, float(v)))
                    sent += 4
                pw.publish(_raw_cloud(base[:0], 0))  # empty walls
                for step in (MAX_U32, 10**6):  # future and max steps, duplicated
                    for _ in range(2):
                        pb.publish(BoxState(step=step, x=0.5, y=0.0))
                        pu.publish(BoxCommand(step=step, accel_x=0.5))
                        sent += 2
                spin_until(ex, lambda: False, 0.5)  # the bad ones are taken before the burst
                for _ in range(50 * rounds):  # a burst of duplicates of an old frame
                    pu.publish(BoxCommand(step=2, accel_x=0.25))
                    sent += 1
                ex.spin_once(timeout_sec=0.01)
            spin_until(ex, lambda: False, 2.0)
            assert proc.alive(), proc.log()[-3000:]
            good_episode()  # the next good messages are handled
            assert proc.alive() and not bad_out, [(m.step, m.coords[:4]) for m in bad_out]
            node.destroy_node()
            ex.shutdown()
        log = proc.log()
        assert "Traceback" not in log, log[-3000:]
        for why in ("dropped cloud", "points", "NaN", "'world'", "dropped box state",
                    "dropped box command", "ignored /gran/walls"):
            assert why in log, (why, log[-3000:])
        assert _warn_lines(log) < sent, "reasons are not rate-limited"
    finally:
        proc.stop()


def _target_file(path):
    from gran_ddp.targets import Target
    from gran_model.synthetic import make_synthetic_episodes
    ep = make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3, frames=30,
                                 seed=3)[0]
    Target(name="synthetic", positions=ep.positions[-1], initial_positions=ep.positions[:6],
           initial_box=ep.box_pos[:6], box_width=0.2).save(path)
    return ep


def _goal(client, ex, goal, timeout=30.0):
    send = client.send_goal_async(goal)
    assert spin_until(ex, send.done, timeout)
    return send.result()


def test_ddp_node_fuzz_and_watchdog_while_planning(tmp_path):
    _ddp_fuzz(tmp_path, 0, 1)


@pytest.mark.slow
def test_ddp_node_fuzz_long(tmp_path):
    _ddp_fuzz(tmp_path, 1, 4)


def _ddp_fuzz(tmp_path, seed, rounds):
    from gran_model.model_io import load_model
    model_dir = make_tiny_model_dir(tmp_path / "model")
    model = load_model(model_dir)
    ep = _target_file(tmp_path / "target.npz")
    rng = np.random.default_rng(seed)
    # bad target files: absurd, NaN, garbage bytes, empty, wrong particle count
    far = ep.positions[-1] * 1e12
    np.savez(tmp_path / "absurd.npz", positions=far)
    np.savez(tmp_path / "nan.npz", positions=np.full((40, 2), np.nan))
    (tmp_path / "garbage.npz").write_bytes(rng.bytes(300))
    (tmp_path / "empty.npz").write_bytes(b"")
    np.savez(tmp_path / "small.npz", positions=np.zeros((10, 2)))
    ddp = RosRun("gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={model_dir}",
                 "-p", "horizon:=8", "-p", "max_iterations:=3", "-p", "state_timeout:=0.5",
                 "-p", "u_max:=3.0", "-p", "max_horizon:=400", log_dir=tmp_path)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("ddp_fuzzer", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            cmds, bad_out, plans = {}, [], []

            def on_cmd(m):
                if not _finite(m.accel_x, m.feedforward, m.feedback, m.nominal_state):
                    bad_out.append(m)
                cmds[m.step] = m

            node.create_subscription(BoxCommand, topics.BOX_COMMAND, on_cmd,
                                     qos(topics.BOX_COMMAND, 100))
            node.create_subscription(Plan, topics.PLAN, plans.append, qos(topics.PLAN))
            pub = node.create_publisher(SubspaceState, topics.SUBSPACE_STATE,
                                        qos(topics.SUBSPACE_STATE, 100))
            client = ActionClient(node, PlanToTarget, topics.PLAN_ACTION)
            assert spin_until(ex, client.server_is_ready, 60.0), ddp.log()
            # -- the action: every bad goal field is refused with the reason ------------
            tgt = str(tmp_path / "target.npz")
            bad_goals = [dict(target=tgt, horizon=20000), dict(target=tgt, horizon=401),
                         dict(target=tgt, max_iterations=10**6), dict(target=tgt, mode=7),
                         dict(target=""), dict(target=str(tmp_path / "nope.npz")),
                         dict(target="x" * 5000), dict(target=tgt, model_dir="/nonexistent"),
                         *[dict(target=str(tmp_path / f"{n}.npz"))
                           for n in ("absurd", "nan", "garbage", "empty", "small")]]
            order = rng.permutation(len(bad_goals))
            for _ in range(rounds):
                for i in order:
                    t0 = time.monotonic()
                    assert not _goal(client, ex, PlanToTarget.Goal(**bad_goals[i])).accepted
                    assert time.monotonic() - t0 < 20, f"goal {bad_goals[i]} starved the node"
            h = _goal(client, ex, PlanToTarget.Goal(target=tgt, mode=1))
            assert h.accepted
            res = h.get_result_async()
            assert spin_until(ex, res.done, 120.0), ddp.log()
            assert res.result().result.success, res.result().result.message
            assert spin_until(ex, lambda: plans, 10.0)
            assert plans[-1].header.stamp.sec == 0  # simulation time of step 5 (0.083 s)
            assert plans[-1].header.stamp.nanosec == step_to_ns(5, model.dt)
            # -- the topic: malformed states, then the good ones ------------------------
            z = model.pca.project(ep.positions[:6])
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)

            def state(k, coords=None, **kw):
                j = min(k, 5)
                c = z[j].reshape(-1) if coords is None else coords
                args = dict(step=k, num_modes=4, coords=c, box_x=float(ep.box_pos[j, 0]),
                            box_y=float(ep.box_pos[j, 1]))
                args.update(kw)
                return SubspaceState(**args)

            sent = 0
            for _ in range(rounds):
                cases = [state(5, z[5].reshape(-1)[:6], num_modes=3),  # another model's m
                         state(5, z[5].reshape(-1)[:7]), state(5, np.zeros(0), num_modes=0),
                         state(5, np.zeros(2000), num_modes=1000),
                         state(MAX_U32), state(10**6), state(5, box_x=1e12)]
                for v in BAD:
                    c = z[5].reshape(-1).copy()
                    c[int(rng.integers(c.size))] = v
                    cases += [state(5, c), state(5, box_x=v), state(5, box_y=v)]
                for i in rng.permutation(len(cases)):
                    pub.publish(cases[i])
                    sent += 1
                for _ in range(30 * rounds):  # burst of duplicates of an unplanned step
                    pub.publish(state(2))
                    sent += 1
            spin_until(ex, lambda: False, 1.0)
            assert ddp.alive(), ddp.log()[-3000:]
            assert 5 not in cmds, "a malformed state produced a command"
            for _ in range(30):  # the next good states are handled
                for k in range(6):
                    pub.publish(state(k))
                if spin_until(ex, lambda: 5 in cmds, 0.3):
                    break
            assert 5 in cmds and cmds[5].mode == BoxCommand.MODE_FEEDBACK, ddp.log()[-3000:]
            # -- a long plan runs while the watchdog keeps braking ----------------------
            long_goal = _goal(client, ex, PlanToTarget.Goal(target=tgt, mode=1, horizon=400,
                                                            max_iterations=1000))
            assert long_goal.accepted
            t0 = time.monotonic()
            assert spin_until(ex, lambda: 6 in cmds, 10.0), ddp.log()[-3000:]
            assert cmds[6].mode == BoxCommand.MODE_SAFE and time.monotonic() - t0 < 5.0
            # braking from the last known velocity (box moved 5 -> 4 between frames 4, 5)
            v = (ep.box_pos[5, 0] - ep.box_pos[4, 0]) / model.dt
            assert cmds[6].accel_x == pytest.approx(float(np.clip(-v / 0.25, -3, 3)),
                                                    abs=1e-6)
            cancel = long_goal.cancel_goal_async()
            assert spin_until(ex, cancel.done, 20.0)
            res = long_goal.get_result_async()
            assert spin_until(ex, res.done, 30.0), "the cancelled plan did not stop"
            assert not res.result().result.success
            # SIGTERM while planning: a clean, quick exit without a traceback
            again = _goal(client, ex, PlanToTarget.Goal(target=tgt, mode=1, horizon=400,
                                                        max_iterations=1000))
            assert again.accepted
            spin_until(ex, lambda: False, 1.0)
            assert not bad_out, bad_out[:2]
            node.destroy_node()
            ex.shutdown()
        t0 = time.monotonic()
        rc = ddp.stop(signal.SIGTERM, timeout=30)
        # 130: the node's "interrupted" exit (spin_node), when the shutdown races the
        # stopped plan's last action-server call (rcl: "context is invalid"); both clean
        assert time.monotonic() - t0 < 20 and rc in (0, 130, -signal.SIGTERM), rc
        log = ddp.log()
        assert "Traceback" not in log, log[-3000:]
        for why in ("horizon 20000 exceeds max_horizon 400", "max_iterations 1000000",
                    "mode 7", "the model has 4", "allowed +-100",
                    "dropped subspace state", "goal cancelled"):
            assert why in log, (why, log[-4000:])
        assert _warn_lines(log) < sent + len(bad_goals) * rounds
    finally:
        ddp.stop()


def test_ddp_node_pipelined_mpc_survives_bad_late_and_missing_states(tmp_path):
    """MPC with the pipelined RTI (the default): each good state gets its MPC command while
    malformed states, repeats and a far-future step arrive between them; a late state gets
    the safe command and the next tick starts from the measured state (the stale preparation
    is dropped)."""
    from gran_model.model_io import load_model
    model_dir = make_tiny_model_dir(tmp_path / "model")
    model = load_model(model_dir)
    ep = _target_file(tmp_path / "target.npz")
    rng = np.random.default_rng(5)
    ddp = RosRun("gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={model_dir}",
                 "-p", "horizon:=12", "-p", "max_iterations:=3", "-p", "state_timeout:=2.0",
                 "-p", "u_max:=3.0", log_dir=tmp_path)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("ddp_mpc_fuzzer", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            cmds, bad_out = {}, []

            def on_cmd(m):
                if not _finite(m.accel_x, m.feedforward, m.feedback, m.nominal_state):
                    bad_out.append(m)
                cmds.setdefault(m.step, m)

            node.create_subscription(BoxCommand, topics.BOX_COMMAND, on_cmd,
                                     qos(topics.BOX_COMMAND, 100))
            pub = node.create_publisher(SubspaceState, topics.SUBSPACE_STATE,
                                        qos(topics.SUBSPACE_STATE, 100))
            client = ActionClient(node, PlanToTarget, topics.PLAN_ACTION)
            assert spin_until(ex, client.server_is_ready, 60.0), ddp.log()
            h = _goal(client, ex, PlanToTarget.Goal(target=str(tmp_path / "target.npz"),
                                                    mode=2))
            assert h.accepted
            res = h.get_result_async()
            assert spin_until(ex, res.done, 120.0), ddp.log()
            assert res.result().result.success, res.result().result.message
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
            z = model.pca.project(ep.positions)

            def state(k, coords=None, **kw):
                j = min(k, len(z) - 1)
                c = z[j].reshape(-1) if coords is None else coords
                args = dict(step=k, num_modes=4, coords=c, box_x=float(ep.box_pos[j, 0]),
                            box_y=float(ep.box_pos[j, 1]))
                args.update(kw)
                return SubspaceState(**args)

            def junk(k):
                c = z[k].reshape(-1).copy()
                c[int(rng.integers(c.size))] = BAD[int(rng.integers(len(BAD)))]
                return [state(k, c), state(k, z[k].reshape(-1)[:6], num_modes=3),
                        state(k, box_x=math.inf), state(MAX_U32), state(k - 1)]  # a repeat

            for k in range(5):
                pub.publish(state(k))
            for k in range(5, 16):
                if k == 10:  # state 10 comes late: the watchdog brakes first
                    assert spin_until(ex, lambda: 10 in cmds, 15.0), ddp.log()[-3000:]
                    assert cmds[10].mode == BoxCommand.MODE_SAFE
                    pub.publish(state(10))
                    continue
                pub.publish(state(k))
                for m in junk(k + 1):  # while step k+1's tick is being prepared
                    pub.publish(m)
                assert spin_until(ex, lambda k=k: k in cmds, 20.0), (k, ddp.log()[-3000:])
            assert ddp.alive(), ddp.log()[-3000:]
            # the steps driven here (the watchdog may brake step 16 later: not asserted)
            got = {k: cmds[k].mode for k in range(5, 16) if k in cmds}
            # step 11's tick starts from the measured state (10's preparation is stale)
            assert got == {**{k: BoxCommand.MODE_MPC for k in range(5, 10)},
                           10: BoxCommand.MODE_SAFE,
                           **{k: BoxCommand.MODE_MPC for k in range(11, 16)}}, got
            assert not bad_out, bad_out[:2]
            node.destroy_node()
            ex.shutdown()
        rc = ddp.stop(signal.SIGTERM, timeout=30)
        assert rc in (0, 130, -signal.SIGTERM), rc  # 130: "interrupted" (see _ddp_fuzz)
        log = ddp.log()
        assert "Traceback" not in log, log[-3000:]
        assert "dropped subspace state" in log and "safe command for step 10" in log, log[-3000:]
    finally:
        ddp.stop()


def test_sim_node_fuzz(tmp_path):
    sim = RosRun("gran_sim", "sim_node", "--ros-args", "-p", "n_particles:=64",
                 "-p", "controlled_steps:=6", "-p", "start_subscribers:=1",
                 "-p", "command_timeout:=30.0", "-p", "max_accel:=10.0", log_dir=tmp_path)
    rng = np.random.default_rng(3)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("sim_fuzzer", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            states, bad_out = {}, []

            def on_state(m):
                if not _finite(m.x, m.y, m.vx, m.ax, m.width):
                    bad_out.append(m)
                states[m.step] = m

            node.create_subscription(BoxState, topics.BOX_STATE, on_state,
                                     qos(topics.BOX_STATE, 100))
            tfs = {}  # /tf world -> box of every frame, at the frame's stamp
            node.create_subscription(
                TFMessage, topics.TF,
                lambda m: tfs.__setitem__(round((m.transforms[0].header.stamp.sec + 1e-9 *
                                                 m.transforms[0].header.stamp.nanosec) * 60),
                                          m.transforms[0]), qos(topics.TF, 100))
            pub = node.create_publisher(BoxCommand, topics.BOX_COMMAND,
                                        qos(topics.BOX_COMMAND, 100))
            reset = node.create_client(ResetSim, topics.RESET_SERVICE)
            assert spin_until(ex, lambda: 5 in states, 120.0), sim.log()[-3000:]
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
            cases = [BoxCommand(step=5, accel_x=float(v)) for v in BAD]
            cases += [BoxCommand(step=s, accel_x=1.0) for s in (0, 4, 6, MAX_U32)]
            for i in rng.permutation(len(cases)):
                pub.publish(cases[i])
            spin_until(ex, lambda: 6 in states, 1.0)
            assert 6 not in states, "a malformed command advanced the simulator"
            assert spin_until(ex, reset.service_is_ready, 10.0)
            for w in (math.nan, math.inf, -1.0, 1e9, 1e-6):
                fut = reset.call_async(ResetSim.Request(box_width=w, seed=MAX_U32))
                assert spin_until(ex, fut.done, 20.0)
                assert not fut.result().success and "box_width" in fut.result().message
            pub.publish(BoxCommand(step=5, accel_x=2.0))  # the next good command
            assert spin_until(ex, lambda: 6 in states, 20.0), sim.log()[-3000:]
            assert states[6].ax == pytest.approx(2.0) and not bad_out
            assert spin_until(ex, lambda: 6 in tfs, 5.0)
            for k in (5, 6):
                tr = tfs[k]
                assert (tr.header.frame_id, tr.child_frame_id) == ("world", "box")
                assert tr.transform.translation.x == pytest.approx(states[k].x)
                assert tr.transform.rotation.w == 1.0
            assert sim.alive()
            node.destroy_node()
            ex.shutdown()
        log = sim.log()
        assert "Traceback" not in log and "rejected command" in log, log[-3000:]
    finally:
        sim.stop()


def test_bad_parameters_and_files_give_one_line_errors(tmp_path):
    """Out-of-range or mistyped parameters, a missing model and an empty accel_file directory
    end the node with exit code 2 and one line naming the parameter (no traceback)."""
    import subprocess

    from rosutil import node_env
    model = make_tiny_model_dir(tmp_path / "model")
    (tmp_path / "empty").mkdir()
    cases = [("gran_ddp", "ddp_node", [f"model_dir:={model}", "horizon:=0"], "horizon"),
             ("gran_ddp", "ddp_node", [f"model_dir:={model}", "u_max:=abc"], "u_max"),
             ("gran_ddp", "ddp_node", [f"model_dir:={model}", "mpc_control_weight:=-0.5"],
              "mpc_control_weight"),
             ("gran_model", "model_node", [f"model_dir:={model}", "max_command:=-1.0"],
              "max_command"),
             ("gran_model", "model_node", [f"model_dir:={tmp_path / 'none'}"], "none"),
             ("gran_sim", "sim_node", ["mode:=free_run", f"accel_file:={tmp_path / 'empty'}"],
              "accel_file")]
    for pkg, exe, params, word in cases:
        args = ["ros2", "run", pkg, exe, "--ros-args"]
        for p in params:
            args += ["-p", p]
        res = subprocess.run(args, capture_output=True, text=True, env=node_env(), timeout=120)
        assert res.returncode == 2, (exe, params, res.returncode, res.stderr[-2000:])
        assert "Traceback" not in res.stderr and word in res.stderr, (exe, res.stderr[-2000:])


def test_ctrl_c_during_start_up_ends_without_a_traceback(tmp_path):
    """SIGINT while a node is still importing or starting (loading the model, compiling
    Taichi) ends it quietly."""
    model = make_tiny_model_dir(tmp_path / "model")
    rng = np.random.default_rng(5)
    for pkg, exe, params in (("gran_ddp", "ddp_node", [f"model_dir:={model}"]),
                             ("gran_sim", "sim_node", ["n_particles:=64"])):
        args = ["--ros-args"] + [x for p in params for x in ("-p", p)]
        proc = RosRun(pkg, exe, *args, log_dir=tmp_path)
        time.sleep(float(rng.uniform(1.5, 3.0)))
        rc = proc.stop(signal.SIGINT, timeout=90)  # generous: a loaded 2-core machine
        log = proc.log()
        assert "Traceback" not in log, (exe, log[-2000:])
        assert rc in (0, 130, -signal.SIGINT), (exe, rc, log[-2000:])
