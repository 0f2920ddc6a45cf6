"""Closed-loop execution of a plan on measured subspace states (pure; wrapped by ddp_node).

Keeps the projected states by step, stacks X_k from frames k-C..k, and for every step of
the plan's range returns the command of gran_ddp.execution.PlanExecutor (open_loop,
feedback, or mpc with a warm-started re-plan every `replan_interval` steps from the measured
state). A step whose C+1 frames are incomplete gets the safe command with the reason.

MPC with the real-time iteration (``mpc_scheme="rti"``) is pipelined (``rti_pipeline``,
default), as in Diehl, Bock and Schloeder 2005: the *preparation* of step k+1 (shift,
backward pass, rollouts and re-linearisation of gran_ddp.rti, from the model's prediction
x_pred = F(X_k, u_k) of the next frame stacked on the measured ones) runs right after step
k's command, while the plant computes frame k+1; the *feedback* of step k+1 is then only the
plan's feedback law on the measured state, u = U_0 + K_0 (X_{k+1} - x_pred).
``prepare_pool`` (a concurrent.futures executor; ddp_node gives a one-thread pool) runs the
preparation beside the plant; without one it runs at once. Both give the same commands: the
preparation's inputs are fixed when it is submitted and the feedback waits for it, so
nothing depends on timing. On an exact model (x_pred = X_{k+1}) the pipelined commands equal
the unpipelined ones (``rti_pipeline=False``: the whole tick from the measured state, after
it arrives). On the tuning targets both were alike (median / worst A-D 3.76 / 5.52 mm
pipelined, 3.75 / 5.30 unpipelined, results/tuning/rti_pipeline); in the node graph the
pipelined state -> plan latency was 82.5 ms against 150.5 ms on the host of 21 Dec (49 against
137 ms on that of 15 Dec; README, gran_ddp).
"""
from __future__ import annotations

import time
from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace

import numpy as np

from gran_ddp.box_guard import BoxGuard
from gran_ddp.execution import Command, ExecutionMode, PlanExecutor, StoredPlan
from gran_ddp.ilqr import ILQRResult
from gran_ddp.planner import PlannerConfig, config_for_mode, plan
from gran_ddp.targets import Target


def mode_max_feedback(cfg: PlannerConfig, mode: str | ExecutionMode) -> float | None:
    """The feedback bound [m/s^2] of execution ``mode``: cfg.max_feedback, none in mpc
    (gran_ddp.planner.config_for_mode)."""
    return config_for_mode(cfg, str(ExecutionMode(mode))).max_feedback


def make_executor(cfg: PlannerConfig, mode: str, layout: object, dt: float,
                  brake_time: float = 0.25, replan_interval: int = 1) -> PlanExecutor:
    """The PlanExecutor that runs ``cfg``'s plans in execution ``mode``: |u| <= cfg.u_max,
    the feedback term scaled by cfg.feedback_gain and bounded by the mode's max_feedback
    (config_for_mode: cfg.max_feedback, none in mpc). The one construction of the deployed
    execution (this controller, hence ddp_node, and gran_ddp.onpolicy's executions)."""
    return PlanExecutor(mode, control_dim=1, u_lower=-cfg.u_max, u_upper=cfg.u_max,
                        layout=layout, dt=dt, brake_time=brake_time,
                        replan_interval=replan_interval, feedback_gain=cfg.feedback_gain,
                        max_feedback=mode_max_feedback(cfg, mode))


def make_box_guard(cfg: PlannerConfig, dt: float) -> BoxGuard:
    """The box guard of ``cfg``'s hard constraints (terminal speed, workspace if enabled)."""
    w = cfg.weights
    return BoxGuard(T=dt, u_max=cfg.u_max,
                    x_min=w.workspace_min_x if cfg.workspace_constraint else None,
                    x_max=w.workspace_max_x if cfg.workspace_constraint else None,
                    terminal_speed=cfg.terminal_speed)


def guard_command(guard: BoxGuard, executor: PlanExecutor, cmd: Command, p_prev: float,
                  p_cur: float, dt: float, remaining: int) -> tuple[Command, str | None]:
    """``cmd`` projected by ``guard`` from the exact box kinematics of the step's frame: box
    coordinates p_{k-1}, p_k [m] (gran_model.stacked_state) give b = (p_k + p_{k-1}) / 2 and
    v = (p_k - p_{k-1}) / T; ``remaining``: commands left including this one. Returns the
    command (``executor.last_u`` set to what is applied, the previous control of the next
    step) and the active constraint's name, None if the guard left ``cmd`` unchanged."""
    res = guard.apply(float(cmd.u[0]), 0.5 * (p_cur + p_prev), (p_cur - p_prev) / dt,
                      remaining)
    if not res.changed:
        return cmd, None
    u = cmd.u.copy()
    u[0] = res.a
    executor.last_u = u.copy()
    return replace(cmd, u=u, clipped=True, guarded=True,
                   reason=f"box guard ({res.active}): {float(cmd.u[0]):.3f} -> "
                          f"{res.a:.3f} m/s^2"), res.active


@dataclass
class ReplanInfo:
    """One MPC re-plan (``solve``: the plan installed is a warm-started solve's, else the
    RTI tick's):
    ``seconds`` of compute (a pipelined RTI: its preparation phase, run
    before the step's state arrived); ``latency`` [s] from the step's measured state to its
    plan being installed (pipelined: the wait for the preparation, if still running; else
    the whole re-plan)."""

    step: int
    iterations: int
    cost: float
    seconds: float
    latency: float = 0.0
    solve: bool = False  # a warm-started solve's plan (rti_resolve_every), not a tick's


class ClosedLoopController:
    def __init__(self, model: object, cfg: PlannerConfig, mode: str = "feedback",
                 replan_interval: int = 1, brake_time: float = 0.25,
                 mpc_scheme: str = "rti", box_guard: bool = True,
                 rti_pipeline: bool = True, prepare_pool: Executor | None = None,
                 rti_iterations: int = 1, rti_resolve_every: int = 0) -> None:
        """``mpc_scheme``: "rti" (default; one real-time iteration of gran_ddp.rti every
        ``replan_interval`` steps, 1 = every step) or "replan" (a warm-started plan of
        ``cfg.mpc_iterations`` iterations every ``replan_interval`` steps). ``box_guard``:
        project every planned command onto the accelerations that keep the task's hard box
        constraints satisfiable (gran_ddp.box_guard; counts in ``guard_counts``).
        ``rti_pipeline``: prepare each RTI tick after the previous command, from the model's
        prediction (module docstring); ``prepare_pool`` runs that preparation concurrently.
        ``rti_iterations``: Gauss-Newton iterations per MPC tick (1: the real-time iteration;
        each further one costs one more tick). ``rti_resolve_every``: every this many steps
        after the first plan (0: never) the RTI tick also weighs a warm-started solve of up
        to ``cfg.mpc_iterations`` iterations (as ``mpc_scheme="replan"``) from the same state;
        when the solve's plan costs least, the RTI restarts about it (:meth:`_resolve`)."""
        from gran_ddp.granular_system import GranularSystem
        if mpc_scheme not in ("rti", "replan"):
            raise ValueError(f"mpc_scheme must be 'rti' or 'replan', got {mpc_scheme!r}")
        self.model = model
        self.cfg = cfg
        self.mpc_scheme = mpc_scheme
        self.rti = None  # gran_ddp.rti.RealTimeIteration while a plan is installed (rti)
        self.rti_pipeline = bool(rti_pipeline)
        if not (isinstance(rti_iterations, int) and rti_iterations >= 1):
            raise ValueError(f"rti_iterations must be an integer >= 1, got {rti_iterations!r}")
        self.rti_iterations = rti_iterations
        if not (isinstance(rti_resolve_every, int) and rti_resolve_every >= 0):
            raise ValueError(f"rti_resolve_every must be an integer >= 0 steps, got "
                             f"{rti_resolve_every!r}")
        self.rti_resolve_every = rti_resolve_every
        self.prepare_pool = prepare_pool
        # the prepared tick: (step, Future or result, compute seconds or None)
        self._pending: tuple[int, Future | ILQRResult | None, float | None] | None = None
        self.system = GranularSystem(model)  # the model's one-step prediction (pipeline)
        self.layout = self.system.layout
        self.dt = float(model.dt)
        self.use_guard = box_guard
        self.guard = self._make_guard()
        self.guard_counts: dict[str, int] = {}
        self.executor = make_executor(cfg, mode, self.layout, self.dt, brake_time=brake_time,
                                      replan_interval=replan_interval)
        self.states: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # the installed or last re-planned result and its start step (MPC warm start)
        self.last_result: tuple[ILQRResult | None, int] = (None, 0)
        self.target: Target | None = None
        self.start_step = 0
        self.end_step = -1            # last step with a planned command
        self.commanded: set[int] = set()
        self.replans: list[ReplanInfo] = []
        # the newest MPC re-plan and its start step (ddp_node publishes it on /gran/plan)
        self.last_replan: tuple[ILQRResult, int] | None = None

    def _make_guard(self) -> BoxGuard | None:
        return make_box_guard(self.cfg, self.dt) if self.use_guard else None

    @property
    def mode(self) -> ExecutionMode:
        return self.executor.mode

    def set_mode(self, mode: str) -> None:
        self.executor.mode = ExecutionMode(mode)
        self.executor.max_feedback = mode_max_feedback(self.cfg, self.executor.mode)

    @property
    def engaged(self) -> bool:
        return self.executor.plan is not None

    def install(self, result: ILQRResult, start_step: int, target: Target) -> None:
        """Install a plan whose X_bar[0] stacks frames start_step-C..start_step."""
        self._drain()
        # the execution settings of the cfg this plan was made with (ddp_node sets ctrl.cfg
        # and the mode per goal)
        self.executor.feedback_gain = float(self.cfg.feedback_gain)
        self.executor.max_feedback = mode_max_feedback(self.cfg, self.executor.mode)
        self.executor.set_plan(StoredPlan.from_result(result, start_step))
        self.last_result = (result, start_step)  # warm start of MPC re-plans (multipliers)
        self.rti = None
        if self.mode is ExecutionMode.MPC and self.mpc_scheme == "rti":
            self.rti = self._make_rti(result, start_step, target)
        self.guard = self._make_guard()  # from the cfg of this plan
        self.guard_counts.clear()
        self.target = target
        self.start_step = start_step
        self.end_step = start_step + result.horizon - 1
        self.commanded.clear()
        self.replans.clear()
        self.last_replan = None

    def _make_rti(self, result: ILQRResult, start_step: int, target: Target) -> object:
        """A gran_ddp.rti.RealTimeIteration started from ``result`` (the plan of
        ``start_step``), whose ticks' cost has ``result``'s multipliers."""
        from gran_ddp.ilqr import ILQROptions
        from gran_ddp.planner import mpc_cost_factory
        from gran_ddp.rti import RealTimeIteration, RTIOptions

        clip = None
        if self.cfg.mpc_guarded_rollouts:
            lay = self.system.layout
            clip = make_box_guard(self.cfg, self.dt).speed_clip(lay.box_x_index(-1),
                                                                 lay.box_x_index(-2))
        rti = RealTimeIteration(
            self.system, mpc_cost_factory(self.model, target, self.cfg, result),
            ILQROptions(u_lower=-self.cfg.u_max, u_upper=self.cfg.u_max),
            RTIOptions(speed_clip=clip, open_loop_shift=self.cfg.mpc_open_loop_shift))
        rti.reset(result, start_step)
        return rti

    def _resolve_due(self, step: int) -> bool:
        """True when the MPC tick of ``step`` also weighs a warm-started solve
        (``rti_resolve_every``)."""
        R = self.rti_resolve_every
        return R > 0 and step > self.start_step and (step - self.start_step) % R == 0

    def _replan_tick(self, rti: object, step: int, x: np.ndarray, u_prev: np.ndarray
                     ) -> ILQRResult | None:
        """The MPC re-plan of ``step`` from ``x``: :meth:`_resolve` when one is due, else
        :meth:`_ticks` (pipelined preparation and unpipelined re-plan alike)."""
        work = self._resolve if self._resolve_due(step) else self._ticks
        return work(rti, step, x, u_prev)

    def _resolve(self, rti: object, step: int, x: np.ndarray, u_prev: np.ndarray
                 ) -> ILQRResult | None:
        """The MPC tick of ``step`` from ``x`` [n] with one more candidate: a warm-started
        solve of up to ``cfg.mpc_iterations`` iterations from ``rti``'s shifted nominal
        commands, with the multipliers of the last full solve shifted
        (gran_ddp.planner.plan). One Gauss-Newton step per tick can stay in a poor nominal
        for the rest of an episode after a large deviation (bench/mpc_trace.py, example1:
        the predicted terminal error stayed at 15-17.5 mm from step 26 to step 86); a solve can
        leave it. The tick rolls the solve's commands out open loop beside its own candidates
        (RealTimeIteration.tick ``extra``); when they cost least under the tick's cost, the
        solve's plan (its own gains and multipliers) is returned with ``start`` "resolve",
        and :meth:`_install_replan` restarts the RTI about it; else the tick's plan."""
        s = step - rti.start_step
        U0 = rti.U[s:]
        if len(U0) < 2:
            return None
        prev, prev_start = self.last_result
        solved, _, _ = plan(self.model, self.target, self.cfg, x0=x, U0=U0,
                            max_iterations=self.cfg.mpc_iterations, warm=prev,
                            shift=step - prev_start)
        result = self._ticks(rti, step, x, u_prev, extra=solved.U[None])
        if rti.last_candidate == "extra=0":
            return replace(solved, start="resolve")
        return result

    def disengage(self) -> None:
        self._drain()
        self.executor.clear_plan()

    def reset_states(self) -> None:
        self.states.clear()
        self.commanded.clear()

    def add_state(self, step: int, z: np.ndarray, box: np.ndarray) -> None:
        if step == 0:
            self.reset_states()
        self.states[step] = (np.asarray(z, float), np.asarray(box, float))
        for old in [s for s in self.states if s < step - 4 * (self.layout.history + 1)]:
            del self.states[old]

    def stacked(self, step: int) -> np.ndarray | None:
        C = self.layout.history
        frames = [self.states.get(j) for j in range(step - C, step + 1)]
        if step - C < 0 or any(f is None for f in frames):
            return None
        return self.layout.stack(np.stack([f[0] for f in frames]),
                                 np.stack([f[1] for f in frames]))

    def wants(self, step: int) -> bool:
        """True if `step` is in the plan's range and not commanded yet."""
        return self.engaged and self.start_step <= step <= self.end_step \
            and step not in self.commanded

    def command(self, step: int) -> Command:
        """Command of `step` (call when wants(step)); re-plans first in MPC mode."""
        X = self.stacked(step)
        if X is None:
            cmd = self.executor.safe_command(step, None, f"frames {step - self.layout.history}"
                                             f"..{step} are not all projected",
                                             velocity=self.last_velocity(step + 1))
        else:
            if (self.mode is ExecutionMode.MPC and step > self.start_step
                    and self.executor.due_for_replan(step)):
                if not self._take_prepared(step):
                    self._replan(step, X)
            cmd = self._guarded(self.executor.command(step, X))
            if cmd.source == "plan":
                self._prepare_next(step, X, cmd.u)
        self.commanded.add(step)
        return cmd

    # ------------------------------------------------------------ pipelined RTI
    @property
    def pipelined(self) -> bool:
        """True when MPC ticks are prepared one step ahead (module docstring)."""
        return (self.rti_pipeline and self.rti is not None
                and self.mode is ExecutionMode.MPC)

    def _prepare_next(self, step: int, X: np.ndarray, u: np.ndarray) -> None:
        """Start the preparation of the tick of step+1 from F(X, u) (pipelined RTI)."""
        nxt = step + 1
        plan = self.executor.plan
        if (not self.pipelined or plan is None or self.target is None
                or self.end_step - nxt + 1 < 2
                or nxt - plan.start_step < self.executor.replan_interval):
            return
        self._drain()
        rti, system = self.rti, self.system
        X, u = np.array(X, dtype=np.float64), np.array(u, dtype=np.float64).reshape(1)

        block = self.layout.block

        def prepare() -> tuple[ILQRResult | None, float]:
            t0 = time.perf_counter()
            # the measured frames k-C+1..k and the model's newest frame k+1 (the model's
            # own output would round the measured history to its dtype)
            x_pred = np.concatenate([X[block:], system.f(X, u)[-block:]])
            return self._replan_tick(rti, nxt, x_pred, u), time.perf_counter() - t0

        if self.prepare_pool is None:
            result, seconds = prepare()
            self._pending = (nxt, result, seconds)
        else:
            self._pending = (nxt, self.prepare_pool.submit(prepare), None)

    def _ticks(self, rti: object, step: int, x: np.ndarray, u_prev: np.ndarray,
               extra: np.ndarray | None = None) -> ILQRResult | None:
        """``rti_iterations`` RTI iterations at ``step`` from ``x``: each after the first
        linearises about the nominal the one before left (its X[0] is ``x``); ``extra``:
        candidate commands of the first (RealTimeIteration.tick)."""
        result = rti.tick(step, x, u_prev, extra=extra)
        if extra is not None and rti.last_candidate.startswith("extra"):
            return result  # the caller takes the candidate's own plan
        costs = [] if result is None else [result.cost]
        for _ in range(self.rti_iterations - 1):
            if result is None:
                break
            result = rti.tick(step, x, u_prev)
            costs.append(result.cost)
        if result is not None:
            result.iterations, result.cost_history = len(costs), np.array(costs)
        return result

    def _drain(self) -> tuple[int, ILQRResult | None, float] | None:
        """Wait for the pending preparation (if any) and take it: (step, result, seconds)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        step, job, seconds = pending
        if isinstance(job, Future):
            job, seconds = job.result()  # re-raises the preparation's error here
        return step, job, float(seconds)

    def _take_prepared(self, step: int) -> bool:
        """Install the plan prepared for ``step``; False when none was (then re-plan)."""
        t0 = time.perf_counter()
        got = self._drain()
        if got is None or got[0] != step or not self.pipelined:
            return False
        _, result, seconds = got
        if result is None:
            return True
        self._install_replan(result, step, seconds, time.perf_counter() - t0)
        return True

    def _install_replan(self, result: ILQRResult, step: int, seconds: float,
                        latency: float) -> None:
        end = self.end_step
        self.executor.set_plan(StoredPlan.from_result(result, step))
        self.end_step = end
        solve = self.rti is not None and result.start == "resolve"
        self.replans.append(ReplanInfo(step, result.iterations, result.cost, seconds, latency,
                                       solve))
        self.last_replan = (result, step)
        if solve:  # the RTI restarts about the solve's plan and multipliers
            self.last_result = (result, step)
            self.rti = self._make_rti(result, step, self.target)

    def _guarded(self, cmd: Command) -> Command:
        """cmd projected by the box guard (from the exact box position and velocity of the
        step's frame: b = (p_k + p_{k-1}) / 2, v = (p_k - p_{k-1}) / T)."""
        if self.guard is None or cmd.step - 1 not in self.states or cmd.step not in self.states:
            return cmd
        cmd, active = guard_command(self.guard, self.executor, cmd,
                                    float(self.states[cmd.step - 1][1][0]),
                                    float(self.states[cmd.step][1][0]), self.dt,
                                    self.end_step - cmd.step + 1)
        if active is not None:
            self.guard_counts[active] = self.guard_counts.get(active, 0) + 1
        return cmd

    def last_velocity(self, before: int) -> float | None:
        """Box x velocity (m/s) from the two newest consecutive known frames < `before`."""
        for j in sorted((s for s in self.states if s < before), reverse=True):
            if j - 1 in self.states:
                return float(self.states[j][1][0] - self.states[j - 1][1][0]) / self.dt
        return None

    def safe(self, step: int, reason: str) -> Command:
        """Safe (braking) command of `step`: from the stacked state of step - 1 if complete,
        else from the last known box velocity, else u = 0."""
        X = self.stacked(step - 1)
        cmd = self.executor.safe_command(step, X, reason, velocity=self.last_velocity(step))
        self.commanded.add(step)
        return cmd

    def _replan(self, step: int, X: np.ndarray) -> None:
        remaining = self.end_step - step + 1
        if remaining < 2 or self.target is None:
            return
        if self.rti is not None:  # real-time iteration: one Gauss-Newton step
            self._drain()
            t0 = time.perf_counter()
            u_prev = self.executor.last_u if self.executor.last_u is not None else np.zeros(1)
            result = self._replan_tick(self.rti, step, X, u_prev)
            if result is None:
                return
            seconds = time.perf_counter() - t0
            self._install_replan(result, step, seconds, seconds)
            return
        U0 = self.executor.warm_start(step, remaining)
        t0 = time.perf_counter()
        prev, prev_start = self.last_result
        result, _, _ = plan(self.model, self.target, self.cfg, x0=X, U0=U0,
                            max_iterations=self.cfg.mpc_iterations, warm=prev,
                            shift=step - prev_start)
        end = self.end_step
        self.executor.set_plan(StoredPlan.from_result(result, step))
        self.last_result = (result, step)
        self.end_step = end
        seconds = time.perf_counter() - t0
        self.replans.append(ReplanInfo(step, result.iterations, result.cost, seconds, seconds))
        self.last_replan = (result, step)
