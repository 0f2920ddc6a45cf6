"""ddp_node over real topics: refuses bad goals with the reason, plans with per-iteration
feedback, publishes the latched plan, commands on subspace states with the gain sign
convention, and sends the safe command when a state is missing."""
from __future__ import annotations

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from gran_msgs.action import PlanToTarget  # noqa: E402
from gran_msgs.msg import BoxCommand, Plan, SubspaceState  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from gran_common import topics  # noqa: E402
from gran_common.conversions import qos  # noqa: E402
from rosutil import RosRun, ros_context, spin_until  # noqa: E402
from tiny_model import make_tiny_model_dir  # noqa: E402


def _target_file(path, model):
    from gran_ddp.targets import Target
    from gran_model.synthetic import make_synthetic_episodes
    ep = make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3, frames=30,
                                 seed=3)[0]
    Target(name="synthetic", positions=ep.positions[-1], initial_positions=ep.positions[:6],
           initial_box=ep.box_pos[:6], box_width=0.2).save(path)
    return ep


def _goal(client, ex, goal, feedback=None):
    send = client.send_goal_async(goal, feedback_callback=feedback)
    assert spin_until(ex, send.done, 30.0)
    return send.result()


def test_ddp_node_plans_commands_and_holds_safe(tmp_path):
    from gran_model.model_io import load_model
    model_dir = make_tiny_model_dir(tmp_path / "model")
    model = load_model(model_dir)
    ep = _target_file(tmp_path / "target.npz", model)
    ddp = RosRun("gran_ddp", "ddp_node", "--ros-args", "-p", f"model_dir:={model_dir}",
                 "-p", "horizon:=8", "-p", "max_iterations:=4", "-p", "state_timeout:=0.5",
                 "-p", "u_max:=3.0", log_dir=tmp_path)
    try:
        with ros_context() as ctx:
            node = rclpy.create_node("ddp_tester", context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            cmds, plans = {}, []
            node.create_subscription(BoxCommand, topics.BOX_COMMAND,
                                     lambda m: cmds.__setitem__(m.step, m),
                                     qos(topics.BOX_COMMAND, 100))
            node.create_subscription(Plan, topics.PLAN, plans.append, qos(topics.PLAN))
            pub = node.create_publisher(SubspaceState, topics.SUBSPACE_STATE,
                                        qos(topics.SUBSPACE_STATE, 100))
            client = ActionClient(node, PlanToTarget, topics.PLAN_ACTION)
            assert spin_until(ex, client.server_is_ready, 60.0), ddp.log()
            # refused: a target that does not exist, and one with the wrong particle count
            bad = _goal(client, ex, PlanToTarget.Goal(target=str(tmp_path / "nope.npz")))
            assert not bad.accepted
            np.savez(tmp_path / "small.npz", positions=np.zeros((10, 2)))
            assert not _goal(client, ex, PlanToTarget.Goal(target=str(tmp_path / "small.npz"),
                                                           mode=1)).accepted
            feedback = []
            h = _goal(client, ex, PlanToTarget.Goal(target=str(tmp_path / "target.npz"),
                                                    mode=1),
                      feedback=lambda m: feedback.append(m.feedback))
            assert h.accepted
            res = h.get_result_async()
            assert spin_until(ex, res.done, 120.0), ddp.log()
            result = res.result().result
            assert result.success, result.message
            assert spin_until(ex, lambda: plans, 10.0)
            plan = plans[-1]
            assert plan.horizon == 8 and plan.state_dim == 60 and plan.start_step == 5
            assert len(feedback) == plan.iterations >= 1
            assert list(plan.cost_per_iteration)[1:] == pytest.approx([f.cost for f in feedback])
            U = np.asarray(plan.nominal_controls).reshape(8, 1)
            X = np.asarray(plan.nominal_states).reshape(9, 60)
            K = np.asarray(plan.gains).reshape(8, 1, 60)
            # measured states: frames 0..5 of the target's episode, disturbed on frame 5
            z = model.pca.project(ep.positions[:6])
            z[5] += 1e-3
            assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
            # resend frames 0..5 until the node (whose side of the matching may lag) answers;
            # repeated states overwrite, and each planned step is commanded once
            for _ in range(30):
                for k in range(6):
                    pub.publish(SubspaceState(step=k, num_modes=4, coords=z[k].reshape(-1),
                                              box_x=float(ep.box_pos[k, 0]),
                                              box_y=float(ep.box_pos[k, 1])))
                if spin_until(ex, lambda: 5 in cmds, 0.3):
                    break
            assert 5 in cmds, ddp.log()
            c = cmds[5]
            Xm = np.concatenate([np.r_[z[j].reshape(-1), ep.box_pos[j]] for j in range(6)])
            fb = float((K[0] @ (Xm - X[0]))[0])
            assert c.feedforward == pytest.approx(U[0, 0], abs=1e-9)
            assert c.feedback == pytest.approx(fb, rel=1e-6, abs=1e-9)  # u = u_bar + K dX
            assert c.accel_x == pytest.approx(np.clip(U[0, 0] + fb, -3, 3), abs=1e-9)
            assert c.mode == BoxCommand.MODE_FEEDBACK
            np.testing.assert_allclose(c.nominal_state, X[0])
            # no state for step 6: after 0.5 s the node sends the safe command for step 6
            assert spin_until(ex, lambda: 6 in cmds, 10.0), ddp.log()
            assert cmds[6].mode == BoxCommand.MODE_SAFE
            assert "no subspace state for step 6" in ddp.log()
            assert ddp.alive()
            node.destroy_node()
            ex.shutdown()
        log = ddp.log()
        assert "refused plan goal" in log and "40" in log
    finally:
        ddp.stop()
