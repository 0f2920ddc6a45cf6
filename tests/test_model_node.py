"""model_node over real topics: projects good clouds, predicts the next state from a
command, and drops clouds with a wrong point count, NaN or a wrong frame (and keeps going)."""
from __future__ import annotations

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from gran_msgs.msg import BoxCommand, BoxState, SubspaceState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from gran_common import topics  # noqa: E402
from gran_common.conversions import cloud_msg, qos  # noqa: E402
from gran_common.timing import step_to_ns  # noqa: E402
from rosutil import RosRun, ros_context, spin_until  # noqa: E402
from tiny_model import make_tiny_model_dir  # noqa: E402


def test_model_node_projects_predicts_and_drops_bad_clouds(tmp_path):
    model_dir = make_tiny_model_dir(tmp_path / "model", num_particles=40)
    from gran_model.model_io import load_model
    model = load_model(model_dir)
    node_proc = RosRun("gran_model", "model_node", "--ros-args", "-p",
                       f"model_dir:={model_dir}", "-p", "use_walls_topic:=false",
                       log_dir=tmp_path)
    rng = np.random.default_rng(0)
    base = model.pca.mean[:, None] + np.zeros((40, 2))
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("model_node_tester", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            states, preds = {}, {}
            node.create_subscription(SubspaceState, topics.SUBSPACE_STATE,
                                     lambda m: states.__setitem__(m.step, m),
                                     qos(topics.SUBSPACE_STATE, 100))
            node.create_subscription(SubspaceState, topics.SUBSPACE_PREDICTION,
                                     lambda m: preds.__setitem__(m.step, m),
                                     qos(topics.SUBSPACE_PREDICTION, 100))
            pc = node.create_publisher(PointCloud2, topics.CLOUD, qos(topics.CLOUD, 100))
            pb = node.create_publisher(BoxState, topics.BOX_STATE, qos(topics.BOX_STATE, 100))
            pu = node.create_publisher(BoxCommand, topics.BOX_COMMAND,
                                       qos(topics.BOX_COMMAND, 100))
            assert spin_until(ex, lambda: pc.get_subscription_count() > 0
                              and pu.get_subscription_count() > 0, 60.0), node_proc.log()
            clouds = {}

            def send(k):
                pb.publish(BoxState(step=k, x=0.5, y=0.0, width=0.4))
                pc.publish(cloud_msg(clouds[k], step_to_ns(k), "box"))

            for k in range(6):
                clouds[k] = base + rng.normal(scale=1e-3, size=(40, 2))
            # DDS matching is asymmetric: repeat frame 0 (a reset, idempotent) until the
            # node's side of the subscriptions is matched and it answers
            deadline = time.monotonic() + 30
            while 0 not in states and time.monotonic() < deadline:
                send(0)
                spin_until(ex, lambda: 0 in states, 0.3)
            for k in range(1, 6):
                send(k)
                ex.spin_once(timeout_sec=0.01)
            # three bad clouds for step 6: too few points, NaN, wrong frame
            t6 = step_to_ns(6)
            pc.publish(cloud_msg(base[:30], t6, "box"))
            msg = cloud_msg(base, t6, "box")  # encode_xy refuses NaN: patch the bytes
            raw = np.frombuffer(bytes(msg.data), "<f4").reshape(40, 3).copy()
            raw[3, 0] = np.nan
            msg.data = raw.tobytes()
            pc.publish(msg)
            pc.publish(cloud_msg(base, t6, "world"))
            assert spin_until(ex, lambda: len(states) == 6, 20.0), node_proc.log()
            for _ in range(60):  # resend: the node's side of /gran/box_command may lag
                pu.publish(BoxCommand(step=5, accel_x=1.0))
                if spin_until(ex, lambda: 6 in preds, 0.3):
                    break
            assert 6 in preds, node_proc.log()
            spin_until(ex, lambda: 6 in states, 1.0)
            assert 6 not in states, "a bad cloud was projected"
            log = node_proc.log()
            assert log.count("dropped cloud") == 3, log
            assert "30 points" in log and "NaN" in log and "'world'" in log
            assert node_proc.alive(), "model_node died on a bad cloud"
            for k in range(6):
                z = np.asarray(states[k].coords).reshape(-1, 2)
                np.testing.assert_allclose(z, model.pca.project(clouds[k]), atol=1e-6)
                assert states[k].reconstruction_rmse == pytest.approx(
                    float(model.pca.reconstruction_rmse(clouds[k])), rel=1e-5, abs=1e-9)
            # the prediction equals the model's own one-step prediction
            z_hist = np.stack([model.pca.project(clouds[k]) for k in range(6)])[None]
            box_hist = np.tile([0.5, 0.0], (1, 6, 1))
            ref = model.predict_reduced(z_hist, box_hist, np.array([1.0]))[0].detach().numpy()
            np.testing.assert_allclose(np.asarray(preds[6].coords).reshape(-1, 2), ref,
                                       atol=1e-5)
            assert preds[6].predicted and preds[6].box_x == pytest.approx(0.5 + 1.0 / 3600)
            node.destroy_node()
            ex.shutdown()
    finally:
        node_proc.stop()
