"""`ros2 run gran_sim sim_node`: the MPM simulator as the "real plant".

Publishes every frame the particle cloud (/gran/cloud), the box state (/gran/box_state),
/tf (world -> box, so a viewer shows the cloud in the world frame) and /clock; once per
episode /gran/episode_info and /gran/walls (latched). Applies box
acceleration commands (/gran/box_command) in lock-step (default) or plays a given sequence
(free_run, which publishes each applied command on /gran/box_command with mode SCRIPTED).
Service /gran/sim/reset restores the initial state. See gran_sim.lockstep for the
protocol and docs/ARCHITECTURE.md for topics and frames.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from gran_common.node_params import (
    ParamSpec,
    declare,
    help_text,
    quiet_interrupt,
    spin_node,
    wants_help,
)

SPECS = [
    ParamSpec("material", "ngf", "constitutive model", choices=("ngf", "dp")),
    ParamSpec("n_particles", 1000, "sand particles", 16, 2_000_000),
    ParamSpec("box_width", 0.40, "inner box width [m]", 0.05, 5.0),
    ParamSpec("seed", 0, "random seed of the particle sampling", 0, 2**31 - 1),
    ParamSpec("arch", "cpu", "taichi backend (cpu default; cuda only when asked)",
              choices=("cpu", "cuda", "gpu", "vulkan", "metal")),
    ParamSpec("mode", "lockstep", "lockstep: wait for the command of every step; "
              "free_run: play accel_file", choices=("lockstep", "free_run")),
    ParamSpec("command_timeout", 2.0, "[s] wait for a step's command before the safe hold",
              0.01, 3600.0),
    ParamSpec("max_accel", 20.0, "[m/s^2] commands with a larger |a| are rejected", 0.1, 1e3),
    ParamSpec("brake_time", 0.25, "[s] time constant of the safe braking command", 0.01, 100.0),
    ParamSpec("settle_frames", 6, "uncontrolled leading frames (C+1)", 1, 1000),
    ParamSpec("controlled_steps", 90, "controlled steps N of an episode", 1, 100_000),
    ParamSpec("autostart", True, "start the episode at launch (else wait for a reset)"),
    ParamSpec("start_subscribers", 0, "a start (autostart or reset with start=true) waits "
              "until /gran/box_state has matched this many subscribers (so that no frame is "
              "published before the loop is connected)", 0, 100),
    ParamSpec("start_cloud_subscribers", 0, "a start also waits until /gran/cloud has "
              "matched this many subscribers", 0, 100),
    ParamSpec("start_delay", 0.5, "[s] a gated start waits this long after the subscriber "
              "counts are reached (DDS matching is asymmetric: the subscriber's side may lag)",
              0.0, 60.0),
    ParamSpec("accel_file", "", "free_run: accelerations of the controlled steps (.npy, "
              ".csv/.txt one per line, .json list, or a bag directory with /gran/box_command)"),
    ParamSpec("free_run_rate", 60.0, "free_run: frames per second (0: as fast as possible)",
              0.0, 1e4),
    ParamSpec("exit_on_done", False, "shut the node down when the episode ends"),
    ParamSpec("config_json", "", 'JSON overrides of the SimConfig, e.g. {"scene": '
              '{"block_height": 0.12}}'),
    ParamSpec("episode_id", "", "name of the episode (default: sim-<seed>-<time>)"),
]


def load_accels(path: str, settle_frames: int) -> dict[int, float]:
    """Accelerations {step: a} from a file or bag; a plain list covers steps C, C+1, ..."""
    p = Path(path)
    if p.is_dir():
        from gran_common.bagio import BagError, read_messages
        try:
            out = {int(m.step): float(m.accel_x)
                   for _, _, _, m in read_messages(p, ["/gran/box_command"])}
        except BagError as err:
            raise ValueError(f"accel_file {path!r}: {err}") from err
        if not out:
            raise ValueError(f"bag {p} has no /gran/box_command messages")
        return out
    if not p.is_file():
        raise ValueError(f"accel_file {path!r} does not exist")
    if p.suffix == ".npy":
        seq = np.load(p, allow_pickle=False).astype(float).reshape(-1)
    elif p.suffix == ".json":
        seq = np.asarray(json.loads(p.read_text()), dtype=float).reshape(-1)
    else:
        seq = np.loadtxt(p, dtype=float, ndmin=1).reshape(-1)
    if not np.all(np.isfinite(seq)):
        raise ValueError(f"accel_file {path!r} holds non-finite values")
    return {settle_frames - 1 + i: float(a) for i, a in enumerate(seq)}


@quiet_interrupt("sim_node")
def main(args: list[str] | None = None) -> int:
    if wants_help(args):
        print(help_text("gran_sim sim_node", __doc__.strip().splitlines()[0], SPECS))
        return 0
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    from gran_msgs.msg import BoxCommand, BoxState, EpisodeInfo
    from gran_msgs.srv import ResetSim
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    from gran_common import topics
    from gran_common.conversions import clock_msg, header, qos, tf_msg
    from gran_common.guard import RateLimitedLog, guarded
    from gran_common.timing import step_to_ns
    from tf2_msgs.msg import TFMessage

    from .config import ConfigError, SimConfig
    from .conversions import episode_info_msg, frame_messages, walls_msg
    from .lockstep import CommandRejected, LockStep, LockStepConfig
    from .solver import SimulationError, Simulator

    class SimNode(Node):
        def __init__(self) -> None:
            super().__init__("sim_node")
            self.p = declare(self, SPECS)
            cfg = SimConfig().replace(material=self.p["material"],
                                      settle_frames=self.p["settle_frames"],
                                      controlled_steps=self.p["controlled_steps"])
            cfg = cfg.with_overrides(scene={"n_particles": self.p["n_particles"],
                                            "box_width": self.p["box_width"]},
                                     solver={"arch": self.p["arch"]})
            if self.p["config_json"]:
                cfg = cfg.with_overrides(**json.loads(self.p["config_json"]))
            self.cfg = cfg
            self.lock = LockStep(LockStepConfig(
                settle_frames=cfg.settle_frames, num_frames=cfg.num_frames,
                timeout=self.p["command_timeout"], max_accel=self.p["max_accel"],
                brake_time=self.p["brake_time"]))
            self.accels: dict[int, float] = {}
            if self.p["mode"] == "free_run":
                if not self.p["accel_file"]:
                    raise ValueError("mode free_run needs the parameter accel_file")
                self.accels = load_accels(self.p["accel_file"], cfg.settle_frames)
            self.pub_cloud = self.create_publisher(PointCloud2, topics.CLOUD, qos(topics.CLOUD))
            self.pub_state = self.create_publisher(BoxState, topics.BOX_STATE,
                                                   qos(topics.BOX_STATE))
            self.pub_clock = self.create_publisher(Clock, topics.CLOCK, qos(topics.CLOCK))
            self.pub_info = self.create_publisher(EpisodeInfo, topics.EPISODE_INFO,
                                                  qos(topics.EPISODE_INFO))
            self.pub_walls = self.create_publisher(PointCloud2, topics.WALLS, qos(topics.WALLS))
            self.pub_tf = self.create_publisher(TFMessage, topics.TF, qos(topics.TF, 100))
            self.warn = RateLimitedLog(self.get_logger().warn)
            self.create_subscription(BoxCommand, topics.BOX_COMMAND,
                                     guarded(self.on_command, self.warn, "command callback"),
                                     qos(topics.BOX_COMMAND))
            self.pub_cmd = self.create_publisher(BoxCommand, topics.BOX_COMMAND,
                                                 qos(topics.BOX_COMMAND))
            self.create_service(ResetSim, topics.RESET_SERVICE, self.on_reset_guarded)
            self.sim: Simulator | None = None
            self.width = cfg.scene.box_width
            self.seed = self.p["seed"]
            self.running = False
            self.done = False
            self.frame = None
            self.last_free_run = 0.0
            self.matched_at: float | None = None  # (both also set by reset_episode)
            self.waiting_since = 0.0
            period = 0.005
            if self.p["mode"] == "free_run" and self.p["free_run_rate"] > 0:
                period = min(period, 1.0 / self.p["free_run_rate"])
            self.create_timer(period, self.tick)
            self.reset_episode(self.seed, self.width, start=self.p["autostart"])

        # -- episode control ------------------------------------------------------------
        def reset_episode(self, seed: int, width: float, start: bool) -> str:
            if self.sim is None or width > self.sim.max_width + 1e-12:
                self.sim = Simulator(self.cfg, arch=self.p["arch"], batch=1, widths=[width])
            else:
                self.sim.set_widths([width])
            self.width, self.seed = width, seed
            self.lock.reset()
            self.done = False
            self.episode_id = self.p["episode_id"] or f"sim-{seed}-{int(time.time())}"
            self.frame = self.sim.reset(seed)
            self.pub_info.publish(episode_info_msg(self.episode_id, self.cfg, width, seed))
            self.pub_walls.publish(walls_msg(self.sim.wall_particles()))
            self.running = False
            self.pending_start = start
            self.waiting_since, self.matched_at = time.monotonic(), None
            if start and not self.start_gated():
                self.start()
            self.get_logger().info(
                f"episode {self.episode_id}: {self.cfg.material}, {self.cfg.scene.n_particles} "
                f"particles, width {width:.3f} m, {self.sim.substeps} substeps/frame, mode "
                f"{self.p['mode']}, {'starting' if start else 'idle until reset(start=true)'}")
            return self.episode_id

        def start_gated(self) -> bool:
            """True if a start must wait for subscribers (start_subscribers > 0 or
            start_cloud_subscribers > 0)."""
            return self.p["start_subscribers"] > 0 or self.p["start_cloud_subscribers"] > 0

        def subscribers_matched(self) -> bool:
            """The publisher side of DDS matching: /gran/box_state and /gran/cloud have
            matched the required number of subscribers."""
            return (self.pub_state.get_subscription_count() >= self.p["start_subscribers"]
                    and self.pub_cloud.get_subscription_count()
                    >= self.p["start_cloud_subscribers"])

        def start(self) -> None:
            """Start stepping the episode: publish frame 0 and let tick() advance."""
            self.pending_start = False
            self.matched_at = None
            self.running = True
            self.publish_frame()

        def publish_frame(self) -> None:
            cloud, state, t = frame_messages(self.frame, self.cfg.solver.frame_dt, self.width,
                                             self.cfg.scene.wall_height)
            self.pub_clock.publish(clock_msg(t))
            self.pub_tf.publish(tf_msg(t, self.frame.box_pos, topics.FRAME_WORLD,
                                       topics.FRAME_BOX))  # the cloud's frame in the world
            self.pub_cloud.publish(cloud)
            self.pub_state.publish(state)

        def advance(self, accel: float, safe: bool = False) -> None:
            try:
                self.frame = self.sim.step(accel)
            except SimulationError as err:
                self.get_logger().error(f"simulation stopped: {err}")
                self.running, self.done = False, True
                return
            self.lock.advanced(safe=safe)
            self.publish_frame()
            if self.lock.finished:
                self.running, self.done = False, True
                self.get_logger().info(
                    f"episode {self.episode_id} finished at frame {self.lock.step} "
                    f"({self.lock.safe_holds} safe holds)")
                if self.p["exit_on_done"]:
                    raise SystemExit(0)

        # -- callbacks ----------------------------------------------------------------
        def tick(self) -> None:
            if not self.running:
                if self.pending_start and self.subscribers_matched():
                    now = time.monotonic()
                    self.matched_at = self.matched_at or now
                    if now - self.matched_at >= self.p["start_delay"]:
                        self.start()
                elif self.pending_start and time.monotonic() - self.waiting_since > 10.0:
                    self.waiting_since = time.monotonic()
                    self.get_logger().warn(
                        "start waits for subscribers: /gran/box_state "
                        f"{self.pub_state.get_subscription_count()} of "
                        f"{self.p['start_subscribers']}, /gran/cloud "
                        f"{self.pub_cloud.get_subscription_count()} of "
                        f"{self.p['start_cloud_subscribers']}")
                return
            if self.p["mode"] == "free_run":
                rate = self.p["free_run_rate"]
                now = time.monotonic()
                if rate > 0 and now - self.last_free_run < 1.0 / rate:
                    return
                self.last_free_run = now
                a = self.accels.get(self.lock.step, 0.0) if self.lock.needs_command() else 0.0
                # the applied command is published like a controller's (as in dataset bags)
                self.pub_cmd.publish(BoxCommand(
                    header=header(step_to_ns(self.lock.step, self.cfg.solver.frame_dt),
                                  topics.FRAME_WORLD),
                    step=self.lock.step, accel_x=a, feedforward=a,
                    mode=BoxCommand.MODE_SCRIPTED))
                self.advance(a)
                return
            if not self.lock.needs_command():
                self.advance(0.0)
            elif self.lock.timed_out(time.monotonic()):
                a = self.lock.safe_command(float(self.frame.box_vel[0]))
                self.get_logger().warn(
                    f"no valid command for step {self.lock.step} within "
                    f"{self.lock.cfg.timeout:.2f} s: holding the safe command a = {a:.3f} "
                    "m/s^2 (braking)")
                self.advance(a, safe=True)

        def on_command(self, msg: BoxCommand) -> None:
            if self.p["mode"] == "free_run":
                if msg.mode != BoxCommand.MODE_SCRIPTED:  # not our own echo
                    self.get_logger().warn(f"free_run mode: ignoring command for step "
                                           f"{msg.step}", throttle_duration_sec=5.0)
                return
            if not self.running:
                self.get_logger().warn(f"rejected command for step {msg.step}: no episode "
                                       "running", throttle_duration_sec=2.0)
                return
            try:
                a = self.lock.check(int(msg.step), float(msg.accel_x))
            except CommandRejected as why:
                self.warn(f"rejected command: {why}")
                return
            self.advance(a)

        def on_reset_guarded(self, req: ResetSim.Request,
                             resp: ResetSim.Response) -> ResetSim.Response:
            """on_reset; any unexpected error refuses the request with its reason."""
            try:
                return self.on_reset(req, resp)
            except Exception as err:  # noqa: BLE001 - a bad request must not end the node
                resp.success, resp.message = False, f"reset failed: {type(err).__name__}: {err}"
                self.warn(resp.message)
                return resp

        def on_reset(self, req: ResetSim.Request, resp: ResetSim.Response) -> ResetSim.Response:
            seed = int(req.seed) or self.seed
            width = float(req.box_width) or self.width
            if not math.isfinite(width) or width < self.cfg.scene.block_width or width > 5.0:
                resp.success = False
                resp.message = (f"box_width {width} m is not allowed: must be in "
                                f"[{self.cfg.scene.block_width}, 5.0]")
                return resp
            try:
                # a start waits for the subscribers like autostart (start_subscribers)
                resp.episode_id = self.reset_episode(seed, width, start=bool(req.start))
            except (ConfigError, ValueError) as err:
                resp.success, resp.message = False, str(err)
                return resp
            resp.success = True
            resp.num_particles = self.cfg.scene.n_particles
            resp.message = f"reset: seed {seed}, width {width:.3f} m, start={bool(req.start)}"
            return resp

    return spin_node(SimNode, "sim_node", (ConfigError, ValueError), args)


if __name__ == "__main__":
    sys.exit(main())
