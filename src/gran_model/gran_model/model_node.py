"""`ros2 run gran_model model_node`: projects every simulator cloud into the PCA subspace
and predicts the next subspace state with the learned model.

Subscribes /gran/cloud, /gran/box_state, /gran/box_command, /gran/walls; publishes
/gran/subspace_state (projection of frame k with its reconstruction error) and
/gran/subspace_prediction (model prediction of frame k+1 from frames k-C..k and the command
of step k), so that model error is visible online and in bags. Bad inputs (clouds with a
wrong point count, NaN or a wrong frame; non-finite or absurd box states, commands and
walls) are dropped with a rate-limited logged reason; nothing non-finite is published, memory
stays bounded, and no message can end the process (see gran_model.online).
"""
from __future__ import annotations

import sys

from gran_common.node_params import (
    ParamSpec,
    declare,
    help_text,
    quiet_interrupt,
    spin_node,
    wants_help,
)

SPECS = [
    ParamSpec("model_dir", "", "model directory (state_dict + metadata.json); required"),
    ParamSpec("device", "cpu", "torch device (cpu default; cuda only when asked)",
              choices=("cpu", "cuda")),
    ParamSpec("frame_id", "box", "frame_id the clouds must carry"),
    ParamSpec("use_walls_topic", True, "take the box particles from /gran/walls (the box "
              "width of the running episode)"),
    ParamSpec("max_command", 1000.0, "[m/s^2] commands with a larger |a| are dropped",
              0.01, 1e6),
    ParamSpec("keep", 256, "frames / commands kept per table (bounds the memory)", 16, 100_000),
]


@quiet_interrupt("model_node")
def main(args: list[str] | None = None) -> int:
    if wants_help(args):
        print(help_text("gran_model model_node", __doc__.strip().splitlines()[0], SPECS))
        return 0
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    from gran_msgs.msg import BoxCommand, BoxState, SubspaceState
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from gran_common import topics
    from gran_common.cloud import CloudError
    from gran_common.conversions import cloud_positions, qos
    from gran_common.guard import RateLimitedLog, guarded
    from gran_common.timing import stamp_to_step

    from .conversions import subspace_msg
    from .model_io import ModelLoadError, load_model
    from .online import BadInput, OnlineProjector
    from .stacked_state import box_coordinate

    class ModelNode(Node):
        def __init__(self) -> None:
            super().__init__("model_node")
            self.p = declare(self, SPECS)
            if not self.p["model_dir"]:
                raise ValueError("parameter model_dir is required")
            self.model = load_model(self.p["model_dir"], device=self.p["device"])
            self.online = OnlineProjector(self.model, expected_frame=self.p["frame_id"],
                                          keep=self.p["keep"],
                                          max_command=self.p["max_command"])
            self.dt = self.model.dt
            self.warn = RateLimitedLog(self.get_logger().warn)
            self.pub_state = self.create_publisher(SubspaceState, topics.SUBSPACE_STATE,
                                                   qos(topics.SUBSPACE_STATE))
            self.pub_pred = self.create_publisher(SubspaceState, topics.SUBSPACE_PREDICTION,
                                                  qos(topics.SUBSPACE_PREDICTION))
            subs = [(PointCloud2, topics.CLOUD, self.on_cloud, 100),
                    (BoxState, topics.BOX_STATE, self.on_box, 100),
                    (BoxCommand, topics.BOX_COMMAND, self.on_command, 100)]
            if self.p["use_walls_topic"]:
                subs.append((PointCloud2, topics.WALLS, self.on_walls, 10))
            for mtype, topic, cb, depth in subs:
                self.create_subscription(mtype, topic, guarded(cb, self.warn, f"{topic} "
                                                               "callback"), qos(topic, depth))
            self.dropped = 0
            self.get_logger().info(
                f"model {self.model.model_id}: {self.model.num_modes} modes, C = "
                f"{self.model.history}, {self.model.pca.num_particles} particles")

        def publish_states(self, states) -> None:
            for s in states:
                self.pub_state.publish(subspace_msg(s.step, s.z, s.box, s.rmse,
                                                    s.num_particles, False,
                                                    self.model.model_id, self.dt))
            self.predict()

        def predict(self) -> None:
            for step, z, box in self.online.ready_predictions():
                self.pub_pred.publish(subspace_msg(step, z, box, float("nan"),
                                                   self.model.pca.num_particles, True,
                                                   self.model.model_id, self.dt))
            while self.online.rejected:
                self.warn(self.online.rejected.pop(0))

        def on_cloud(self, msg: PointCloud2) -> None:
            try:
                step = stamp_to_step(msg.header.stamp.sec, msg.header.stamp.nanosec, self.dt)
                pos = cloud_positions(msg)
                self.publish_states(self.online.add_cloud(step, pos, msg.header.frame_id))
                while self.online.rejected:  # e.g. frames lost in a burst
                    self.warn(self.online.rejected.pop(0))
            except (BadInput, CloudError, ValueError) as why:
                self.dropped += 1
                self.warn(f"dropped cloud: {why}")

        def on_box(self, msg: BoxState) -> None:
            try:
                self.publish_states(self.online.add_box(int(msg.step), box_coordinate(
                    [msg.x, msg.y], [msg.vx, msg.vy], self.dt)))
            except (BadInput, ValueError) as why:
                self.warn(f"dropped box state: {why}")

        def on_command(self, msg: BoxCommand) -> None:
            try:
                self.online.add_command(int(msg.step), float(msg.accel_x))
            except BadInput as why:
                self.warn(f"dropped box command: {why}")
                return
            try:
                self.predict()
            except (ValueError, RuntimeError) as why:
                self.warn(f"prediction for step {msg.step + 1} failed: {why}")

        def on_walls(self, msg: PointCloud2) -> None:
            try:
                self.online.add_walls(cloud_positions(msg))
            except (CloudError, ValueError) as why:
                self.warn(f"ignored /gran/walls: {why}")

    return spin_node(ModelNode, "model_node", (ModelLoadError, ValueError), args)


if __name__ == "__main__":
    sys.exit(main())
