"""`ros2 run gran_ddp ddp_node`: plans toward a target on request and closes the loop.

Action /gran/plan_to_target (gran_msgs/PlanToTarget): plan with iLQR on the learned model
toward a preset or file target (feedback: the cost of every iteration), publish the plan on
/gran/plan (latched), and execute it. Execution: on every /gran/subspace_state of a planned
step k, stack frames k-C..k and publish /gran/box_command with
u_k = u_bar_k + K_k (X_k - X_bar_k) (feedback, default), u_bar_k (open_loop), or the same on a
plan re-optimised every `replan_interval` steps (mpc; default every step, one real-time
iteration of gran_ddp.rti); clipped to +-u_max. If the state of
the next step is missing for `state_timeout` seconds, the safe (braking) command is sent and
a warning logged; the safe command brakes from the newest known box velocity.

Robustness: goals with a bad or absurd target (coordinates beyond +-100 m), another model's
particle count, a horizon beyond `max_horizon` or an iteration cap beyond `max_iterations_cap`
are refused with the reason. Plans run in their own callback group on a multi-threaded
executor, so state handling and the watchdog stay alive while a plan is computed; a plan is
stopped at its next iteration on cancel or shutdown (SIGINT/SIGTERM). Subspace states of
another model (num_modes), non-finite or absurd ones, and steps more than `max_step_jump`
past the newest state are dropped with a rate-limited reason; a repeated older step does not
reset the watchdog;
no callback can end the process. /gran/plan is stamped with the simulation time of the
plan's first step (the stamp every other topic carries), so bags replay at simulation pace.
"""
from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

from gran_common.node_params import (
    ParamSpec,
    declare,
    help_text,
    quiet_interrupt,
    spin_node,
    wants_help,
)

SPECS = [
    ParamSpec("model_dir", "", "model directory (required)"),
    ParamSpec("device", "cpu", "torch device (cpu default)", choices=("cpu", "cuda")),
    ParamSpec("mode", "feedback", "default execution mode",
              choices=("open_loop", "feedback", "mpc")),
    ParamSpec("horizon", 90, "N, control steps of a plan", 1, 10_000),
    ParamSpec("max_horizon", 1000, "goals with a longer horizon are refused", 1, 10_000),
    ParamSpec("max_iterations_cap", 1000, "goals with more iterations are refused", 1, 10_000),
    ParamSpec("max_iterations", 20,
              "iLQR iteration cap of a full plan (all outer iterations of the constrained task)",
              0, 10_000),
    ParamSpec("mpc_iterations", 5, "iteration cap of one MPC re-plan", 0, 1000),
    ParamSpec("plan_starts", 0, "starts of a full plan besides the zero command: the "
              "library commands of lowest model-rollout cost, each refined; the best plan is "
              "kept (gran_ddp.plan_starts; 0: the zero start only)", 0, 32),
    ParamSpec("mpc_plan_starts", 3, "plan_starts of the mpc mode's first plan (chosen on the "
              "tuning targets, results/tuning/flip_plan_starts)", 0, 32),
    ParamSpec("replan_interval", 1, "MPC: one real-time iteration (gran_ddp.rti) every this "
              "many steps", 1, 10_000),
    ParamSpec("rti_iterations", 1, "MPC: Gauss-Newton iterations per tick (1: the real-time "
              "iteration; each more costs one more tick)", 1, 100),
    ParamSpec("rti_resolve_every", 0, "MPC: every this many steps the tick also weighs a "
              "warm-started solve of up to mpc_iterations iterations and, when it costs least, "
              "restarts the real-time iteration about it (0: never; measured on the tuning "
              "targets, not the default: results/tuning/rti_resolve_every)", 0, 10_000),
    ParamSpec("u_max", 8.0, "[m/s^2] bound on |u|", 0.01, 1000.0),
    ParamSpec("control_weight", 0.03, "[s^4/m^2] R of open_loop and feedback plans", 0.0, 1e6),
    ParamSpec("mpc_control_weight", 0.03, "[s^4/m^2] R of the mpc mode's plan and re-plans "
              "(chosen on the tuning targets, results/tuning)", 0.0, 1e6),
    ParamSpec("feedback_gain", 1.0, "scale of the plan's feedback K (X - X_bar) in the "
              "feedback and mpc modes (1: the LQR gains, 0: open loop)", 0.0, 100.0),
    ParamSpec("max_feedback", 2.0, "[m/s^2] bound on |K (X - X_bar)| in the feedback mode "
              "(0: no bound; the mpc mode is never bounded; chosen on the tuning targets, "
              "results/tuning/max_feedback)", 0.0, 1000.0),
    ParamSpec("state_timeout", 3.0, "[s] wait for the next state before the safe command",
              0.01, 3600.0),
    ParamSpec("max_step_jump", 120, "states more than this many steps past the newest one "
              "are dropped (step 0 always starts a new episode)", 1, 10**9),
    ParamSpec("brake_time", 0.25, "[s] safe command a = -v / brake_time", 0.01, 100.0),
    ParamSpec("publish_replans_every", 1, "MPC: publish every this many-th re-plan on "
              "/gran/plan (and the last ones; 0: only the first plan)", 0, 100_000),
    ParamSpec("box_guard", True, "project every planned command onto the accelerations that "
              "keep the final box speed and the workspace bounds satisfiable on the exact box "
              "kinematics (gran_ddp.box_guard)"),
    ParamSpec("rti_pipeline", True, "MPC: prepare each real-time iteration right after the "
              "previous command, from the model's prediction of the next state, on a worker "
              "thread beside the plant; the next state's command is then the prepared plan's "
              "feedback law (same commands whatever the timing; gran_ddp.controller; false: "
              "each tick from the measured state, after it arrives)"),
    ParamSpec("mpc_guarded_rollouts", False, "MPC: clip the ticks' rollouts with the box "
              "guard's terminal-speed interval (PlannerConfig.mpc_guarded_rollouts; measured on "
              "the tuning targets, not the default)"),
    ParamSpec("mpc_open_loop_shift", True, "MPC: a tick also rolls out the shifted plan open "
              "loop after its first command and keeps it when it costs least "
              "(PlannerConfig.mpc_open_loop_shift; chosen on the tuning targets)"),
    ParamSpec("target", "", "plan toward this target at start-up ('' : wait for a goal)"),
]


@quiet_interrupt("ddp_node")
def main(args: list[str] | None = None) -> int:
    if wants_help(args):
        print(help_text("gran_ddp ddp_node", __doc__.strip().splitlines()[0], SPECS))
        return 0
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    from gran_msgs.action import PlanToTarget
    from gran_msgs.msg import BoxCommand, Plan, SubspaceState
    from rclpy.action import ActionServer, CancelResponse, GoalResponse
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.node import Node

    from gran_common import topics
    from gran_common.conversions import qos
    from gran_common.guard import RateLimitedLog, guarded
    from gran_common.timing import step_to_ns
    from gran_model.conversions import subspace_from_msg
    from gran_model.model_io import ModelLoadError, load_model

    from .controller import ClosedLoopController
    from .conversions import command_msg, plan_msg
    from .planner import PlannerConfig, config_for_mode, plan, with_overrides
    from .targets import TargetError, load_target

    class PlanStopped(RuntimeError):
        """A plan stopped at an iteration boundary (goal cancelled or node shutting down)."""

    class DDPNode(Node):
        def __init__(self) -> None:
            super().__init__("ddp_node")
            self.p = declare(self, SPECS)
            if self.p["horizon"] > self.p["max_horizon"]:
                raise ValueError(f"parameter horizon = {self.p['horizon']} exceeds "
                                 f"max_horizon = {self.p['max_horizon']}")
            self.warn = RateLimitedLog(self.get_logger().warn)
            self.lock = threading.RLock()  # guards self.ctrl / self.model / last_*
            self.stopping = threading.Event()
            if not self.p["model_dir"]:
                raise ValueError("parameter model_dir is required")
            self.models = {}
            # the pipelined RTI's preparation (one at a time, beside the plant)
            self.prepare_pool = ThreadPoolExecutor(max_workers=1,
                                                   thread_name_prefix="rti_prepare")
            self.model = self.get_model(self.p["model_dir"])
            self.cfg = with_overrides(
                PlannerConfig(horizon=self.p["horizon"], max_iterations=self.p["max_iterations"],
                              mpc_iterations=self.p["mpc_iterations"], u_max=self.p["u_max"],
                              plan_starts=self.p["plan_starts"],
                              mpc_plan_starts=self.p["mpc_plan_starts"],
                              mpc_control_weight=self.p["mpc_control_weight"],
                              feedback_gain=self.p["feedback_gain"],
                              max_feedback=self.p["max_feedback"] or None,
                              mpc_guarded_rollouts=self.p["mpc_guarded_rollouts"],
                              mpc_open_loop_shift=self.p["mpc_open_loop_shift"]),
                control=self.p["control_weight"])
            self.ctrl = self.make_controller(self.model, self.p["mode"])
            self.pub_cmd = self.create_publisher(BoxCommand, topics.BOX_COMMAND,
                                                 qos(topics.BOX_COMMAND))
            self.pub_plan = self.create_publisher(Plan, topics.PLAN, qos(topics.PLAN))
            self.last_state_time = None
            self.last_step = -1
            self.target_name: str | None = None  # of the installed plan
            loop_group = MutuallyExclusiveCallbackGroup()  # states + watchdog, never blocked
            plan_group = MutuallyExclusiveCallbackGroup()  # one plan at a time
            self.create_subscription(SubspaceState, topics.SUBSPACE_STATE,
                                     guarded(self.on_state, self.warn, "state callback"),
                                     qos(topics.SUBSPACE_STATE, 100),
                                     callback_group=loop_group)
            ActionServer(self, PlanToTarget, topics.PLAN_ACTION, self.execute,
                         goal_callback=self.on_goal, cancel_callback=self.on_cancel,
                         callback_group=plan_group)
            self.create_timer(0.05, guarded(self.watchdog, self.warn, "watchdog"),
                              callback_group=loop_group)
            if self.p["target"]:
                ok, why = self.make_plan(self.p["target"], self.model, self.p["mode"],
                                         self.cfg)
                if not ok:
                    raise ValueError(why)

        def get_model(self, path: str):
            if path not in self.models:
                self.models[path] = load_model(path, device=self.p["device"])
            return self.models[path]

        def make_controller(self, model, mode: str) -> ClosedLoopController:
            return ClosedLoopController(model, self.cfg, mode=mode,
                                        replan_interval=self.p["replan_interval"],
                                        brake_time=self.p["brake_time"],
                                        box_guard=self.p["box_guard"],
                                        rti_pipeline=self.p["rti_pipeline"],
                                        prepare_pool=self.prepare_pool,
                                        rti_iterations=self.p["rti_iterations"],
                                        rti_resolve_every=self.p["rti_resolve_every"])

        # -- planning ------------------------------------------------------------------
        def on_goal(self, goal) -> GoalResponse:
            try:
                why = self.check_goal(goal)
            except Exception as err:  # noqa: BLE001 - any failure refuses the goal
                why = f"{type(err).__name__}: {err}"
            if why:
                self.get_logger().warn(f"refused plan goal: {why}")
                return GoalResponse.REJECT
            return GoalResponse.ACCEPT

        def on_cancel(self, handle) -> CancelResponse:
            return CancelResponse.ACCEPT

        def check_goal(self, goal) -> str:
            if goal.horizon > self.p["max_horizon"]:
                return (f"horizon {goal.horizon} exceeds max_horizon {self.p['max_horizon']} "
                        "(0 = the node's horizon)")
            if goal.max_iterations > self.p["max_iterations_cap"]:
                return (f"max_iterations {goal.max_iterations} exceeds max_iterations_cap "
                        f"{self.p['max_iterations_cap']}")
            try:
                model = self.get_model(goal.model_dir or self.p["model_dir"])
                load_target(goal.target).check(model.pca.num_particles)
            except (ModelLoadError, TargetError, ValueError) as err:
                return str(err)
            if goal.mode not in (0, 1, 2):
                return f"mode {goal.mode} is not one of 0 (open_loop), 1 (feedback), 2 (mpc)"
            return ""

        def make_plan(self, target_spec, model, mode, cfg, feedback=None) -> tuple[bool, str]:
            target = load_target(target_spec)
            target.check(model.pca.num_particles)
            cfg = config_for_mode(cfg, mode)
            t0 = time.perf_counter()
            result, system, _ = plan(model, target, cfg, callback=feedback)
            with self.lock:
                ctrl = self.make_controller(model, mode) if model is not self.model \
                    else self.ctrl
                ctrl.cfg = cfg
                ctrl.set_mode(mode)
                ctrl.install(result, model.history, target)
                self.ctrl, self.model = ctrl, model
                self.plan_result = result
            # stamped with the simulation time of the plan's first step, like every topic
            msg = plan_msg(result, system.layout, model.history, target.name, model.model_id,
                           cfg.u_max, step_to_ns(model.history, model.dt))
            self.pub_plan.publish(msg)
            self.last_plan_msg = msg
            self.target_name = target.name
            why = (f"planned toward {target.name}: {result.iterations} iterations, cost "
                   f"{result.cost_history[0]:.4g} -> {result.cost:.4g} ({result.termination}) "
                   f"in {time.perf_counter() - t0:.2f} s; mode {mode}"
                   + (f"; start {result.start}" if result.start else ""))
            self.get_logger().info(why)
            return True, why

        def execute(self, handle):
            goal = handle.request
            mode = {0: "open_loop", 1: "feedback", 2: "mpc"}[goal.mode]
            cfg = replace(self.cfg, horizon=goal.horizon or self.cfg.horizon,
                          max_iterations=goal.max_iterations or self.cfg.max_iterations)

            def feedback(it, cost, mu, alpha):
                if self.shutting_down() or handle.is_cancel_requested:
                    raise PlanStopped("plan stopped: " + ("the node is shutting down"
                                                          if self.shutting_down()
                                                          else "goal cancelled"))
                fb = PlanToTarget.Feedback(iteration=it, cost=float(cost),
                                           regularization=float(mu), step_size=float(alpha))
                handle.publish_feedback(fb)

            res = PlanToTarget.Result()
            try:
                ok, why = self.make_plan(goal.target, self.get_model(goal.model_dir or
                                                                     self.p["model_dir"]),
                                         mode, cfg, feedback)
            except Exception as err:  # noqa: BLE001 - a failed plan ends the goal, not the node
                res.success, res.message = False, f"{type(err).__name__}: {err}"
                if self.shutting_down():  # SIGINT/SIGTERM: the context is gone, just end
                    return res
                if isinstance(err, PlanStopped) and handle.is_cancel_requested:
                    handle.canceled()
                else:
                    handle.abort()
                self.get_logger().warn(f"plan goal failed: {res.message}")
                return res
            handle.succeed()
            res.success, res.message, res.plan = ok, why, self.last_plan_msg
            return res

        # -- closed loop ---------------------------------------------------------------
        def on_state(self, msg: SubspaceState) -> None:
            with self.lock:
                self._on_state(msg)

        def _on_state(self, msg: SubspaceState) -> None:
            try:
                step, z, box = subspace_from_msg(msg, num_modes=self.model.num_modes)
            except ValueError as why:
                self.warn(f"dropped subspace state: {why}")
                return
            jump = self.p["max_step_jump"]
            if step != 0 and self.last_step >= 0 and step > self.last_step + jump:
                self.warn(f"dropped subspace state: step {step} is more than max_step_jump = "
                          f"{jump} steps past the newest state {self.last_step} (0 starts a "
                          "new episode)")
                return
            self.ctrl.add_state(step, z, box)
            if step == 0 or step > self.last_step:  # progress (a repeat does not feed the
                self.last_state_time = time.monotonic()  # watchdog)
                self.last_step = step
            if self.ctrl.wants(step):
                cmd = self.ctrl.command(step)
                if cmd.source == "safe":
                    self.warn(f"safe command for step {step}: {cmd.reason}")
                elif cmd.guarded:
                    self.get_logger().info(f"step {step}: {cmd.reason}")
                self.publish(cmd)
                # the wait for the next state starts now, not before a (slow) MPC re-plan
                self.last_state_time = time.monotonic()
                self.publish_replan(step)
                if step == self.ctrl.end_step:
                    rp = self.ctrl.replans
                    mpc = (f"; {len(rp)} MPC re-plans: compute mean "
                           f"{1e3 * sum(r.seconds for r in rp) / len(rp):.1f} ms, state -> "
                           f"plan latency mean {1e3 * sum(r.latency for r in rp) / len(rp):.1f}"
                           f" / max {1e3 * max(r.latency for r in rp):.1f} ms"
                           f"{' (pipelined)' if self.ctrl.rti_pipeline else ''}") if rp else ""
                    self.get_logger().info(f"plan executed up to step {step}; box guard "
                                           f"acted {dict(self.ctrl.guard_counts)}{mpc}")

        def publish_replan(self, step: int) -> None:
            """Publish the MPC re-plan made for `step` (after its command) on /gran/plan, so
            that bags hold every plan in effect (the evaluation's C and tracking errors use
            the newest plan covering a frame)."""
            last = self.ctrl.last_replan
            if last is None or last[1] != step or self.target_name is None:
                return
            result, start = last
            every = self.p["publish_replans_every"]
            if every == 0:
                return
            # the re-plans of the installed plan numbered by steps since its start; the last
            # two (horizon <= 2) always, so the newest covering the final frame is in the bag
            if (start - self.ctrl.start_step) % every and start + 1 < self.ctrl.end_step:
                return
            self.pub_plan.publish(plan_msg(result, self.ctrl.layout, start, self.target_name,
                                           self.model.model_id, self.cfg.u_max,
                                           step_to_ns(start, self.model.dt)))

        def publish(self, cmd) -> None:
            plan = self.ctrl.executor.plan
            i = None if plan is None else self.ctrl.executor.plan_index(cmd.step)
            nominal = None if i is None else plan.X[i]
            self.pub_cmd.publish(command_msg(cmd, self.ctrl.mode.value,
                                             self.model.dt, nominal))

        def watchdog(self) -> None:
            with self.lock:
                self._watchdog()

        def _watchdog(self) -> None:
            nxt = self.last_step + 1
            if (self.last_state_time is None or not self.ctrl.wants(nxt)
                    or time.monotonic() - self.last_state_time < self.p["state_timeout"]):
                return
            cmd = self.ctrl.safe(nxt, f"no subspace state for step {nxt} within "
                                      f"{self.p['state_timeout']:.2f} s")
            self.warn(f"safe command for step {nxt}: {cmd.reason}")
            self.publish(cmd)
            self.last_state_time = time.monotonic()

        def shutting_down(self) -> bool:
            return self.stopping.is_set() or not self.context.ok()

        def destroy_node(self) -> None:
            self.stopping.set()  # a running plan stops at its next iteration
            self.prepare_pool.shutdown(wait=False, cancel_futures=True)
            super().destroy_node()

    return spin_node(DDPNode, "ddp_node", (ModelLoadError, TargetError, ValueError), args,
                     threads=3)


if __name__ == "__main__":
    sys.exit(main())
