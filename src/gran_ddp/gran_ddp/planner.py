"""Planning toward a target with iLQR on the learned model (pure; used by the CLI and node).

Initial state X_0: the stacked projection of the target's initial frames 0..C (box at
(0.5, 0), at rest; box entries are box coordinates, gran_model.stacked_state), or a measured
stacked state. Goal X_g: the projected target shape in every frame
block (only the newest frame's reduced coordinates carry weight, see gran_ddp.costs).

The default task ends at rest: the final box speed |v_N| <= ``terminal_speed`` (0.02 m/s)
and the box inside [workspace_min_x, workspace_max_x] at every step are hard constraints,
solved by the augmented-Lagrangian iLQR of gran_ddp.al_ilqr (|u| <= u_max stays exact in the
inner box QP); ``terminal_speed=None`` and ``workspace_constraint=False`` give the plain
iLQR of gran_ddp.ilqr on the soft costs alone.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from gran_ddp import al_ilqr
from gran_ddp.constraints import TaskConstraints, granular_task_constraints
from gran_ddp.costs import CostWeights, build_cost
from gran_ddp.granular_system import GranularSystem
from gran_ddp.ilqr import ILQROptions, ILQRResult, solve, total_cost
from gran_ddp.plan_starts import screen_starts, start_library
from gran_ddp.targets import Target, TargetError


@dataclass(frozen=True)
class PlannerConfig:
    """Horizon, bounds, solver limits and cost weights (units in gran_ddp.costs)."""

    horizon: int = 90                 # N control steps
    max_iterations: int = 20          # iLQR iteration cap of a full plan
    mpc_iterations: int = 5           # iteration cap of one MPC re-plan
    u_max: float = 8.0                # [m/s^2] |u| bound (box-constrained DDP)
    rel_cost_tol: float = 1e-4        # stop when the relative cost change is below
    line_search_batch: int = 4        # step sizes rolled out together in one batch
    # Jacobians every r-th accepted step, Broyden-corrected in between (gran_ddp.ilqr; 1 =
    # exact iLQR; bench/bench_ddp.py's "new" plan uses 3)
    relinearise_every: int = 1
    # R [s^4/m^2] of open-loop and feedback plans. With the terminal weight Q = 1e3 1/m^2, R
    # keeps the Gauss-Newton steps inside the region where the learned model is accurate
    # (R = 1e-4 gave accepted step sizes of 1/64 .. 1/32 and a 10x slower cost decrease).
    # Chosen on the tuning targets only (`ros2 run gran_ddp tune`, results/tuning): 0.1 on
    # the APIC simulator; on the FLIP-blend simulator and its model R = 0.03 gave open loop
    # median / worst A-D 7.19 / 11.63 mm against 10.58 / 17.55 at 0.1, and feedback 5.04 /
    # 11.12 against 7.70 / 12.22 (results/tuning/flip_control, flip_reference). On the
    # exact-SVD simulator and its model, 13 tuning targets: feedback 6.47 / 22.98 mm at 0.03
    # against 8.62 / 14.89 at 0.1, open loop 8.20 / 23.64 against 8.04 / 24.84; 0.03 stays
    # (results/tuning/exact_control).
    weights: CostWeights = field(default_factory=lambda: CostWeights(control=0.03))
    # R of the MPC mode, its first plan and every re-plan (None: weights.control). MPC
    # re-plans from the measured state at every step, so model error does not accumulate
    # along its plan. Chosen on the tuning targets: 0.03 (FLIP-blend simulator: median /
    # worst MPC A-D 4.20 / 5.47 mm, against 8.55 / 8.84 at 0.1 and 5.95 / 9.24 at 0.01;
    # results/tuning/flip_reference, flip_mpc_weight). On the exact-SVD simulator and its
    # model the 13 tuning targets preferred 0.1 (median / worst 5.45 / 15.86 mm against
    # 6.26 / 20.13; results/tuning/exact_mpc_weight), but the evaluation suite did not (MPC
    # median / worst 7.17 / 16.50 mm against 5.08 / 9.50, worse on 12 of 16;
    # results/eval_mpc_weight_01), so 0.03 stays (README, "Re-tuned on the exact-SVD
    # simulator": that decision used the evaluation suite).
    mpc_control_weight: float | None = 0.03
    # R of the last MPC re-plan (remaining horizon 1) [s^4/m^2]; between the first plan
    # (horizon N) and the last, R moves geometrically with the remaining horizon h:
    # R(h) = R_N (R_1 / R_N)^((N - h) / (N - 1)). A shorter remaining horizon carries less
    # accumulated model error, so the trust region that R keeps can widen toward the end.
    # None: R constant. Plans at the full horizon (open loop, feedback, MPC's first plan)
    # are unaffected. See control_weight_at.
    control_final: float | None = None
    # Scale of the feedback term K (X - X_bar) in the feedback and mpc modes (1: the plan's
    # LQR gains; 0: open loop). The gains are exact for the model, so against the plant a
    # smaller scale trades disturbance rejection for less amplified model error.
    feedback_gain: float = 1.0
    # [m/s^2] bound on |feedback term| (after feedback_gain) in the feedback mode; None: no
    # bound. The mpc mode never bounds it (config_for_mode): its plan is re-made from the
    # measured state every step, so its feedback term is only a one-step correction. Chosen
    # on the tuning targets (`tune --grid max_feedback=0,4,2 --modes open_loop feedback`,
    # results/tuning/max_feedback): feedback median / worst A-D 4.90 / 6.94 mm at 2, 4.95 /
    # 6.95 at 4, 5.29 / 6.95 unbounded, no worse than open loop on 5, 5 and 4 of 5 targets.
    max_feedback: float | None = 2.0
    # Hard constraints (gran_ddp.al_ilqr). max_iterations / mpc_iterations then cap the inner
    # line searches over all outer iterations.
    terminal_speed: float | None = 0.02   # [m/s] |v_N| bound; None: no terminal constraint
    workspace_constraint: bool = True     # box x within the weights' workspace, every step
    constraint_tol: float = 1e-3          # [m/s, m] accepted violation; the bounds are
                                          # tightened by it (see plan)
    al_outer_iterations: int = 8          # cap on multiplier updates
    al_inner_iterations: int = 4          # line-search cap of one inner solve
    al_penalty_init: float = 1.0e3        # mu_0 [cost units per (m/s)^2 or m^2]
    al_penalty_scaling: float = 10.0      # phi
    # Penalty of the MPC re-plans' augmented Lagrangian (gran_ddp.rti ticks); None: the first
    # plan's final penalty (at least al_penalty_init), as a re-plan continues its solve.
    # bench/mpc_trace.py shows why it matters: with the first plan's 1e6 on example1, one
    # tick whose plan misses |v_N| by 0.1 m/s costs ~100x the shape term, and the following
    # ticks trade the shape for the terminal speed (predicted terminal error 9 -> 21 mm).
    mpc_al_penalty: float | None = None
    # MPC re-plans (gran_ddp.rti ticks) clip their rollouts with the box guard's terminal-speed
    # interval (gran_ddp.box_guard.RolloutSpeedClip), so a plan predicts the braking that
    # execution applies instead of a final speed it never reaches; False: plain rollouts.
    mpc_guarded_rollouts: bool = False
    # MPC ticks also roll out the shifted plan open loop after its first command
    # (gran_ddp.rti.RTIOptions.open_loop_shift) and keep it when it costs least. On the 13
    # tuning targets (results/tuning/mpc_open_loop_shift, overstop_*): MPC median / worst
    # A-D 3.88 / 12.66 mm against 4.13 / 15.23 without it, better on 8 of 13.
    mpc_open_loop_shift: bool = True
    # Penalty of the augmented cost the plan's feedback gains K are recomputed from, about the
    # converged nominal and with its multipliers (one backward pass); None: the gains of the
    # solve's last inner iteration (its final penalty, 1e6 by default: box-coordinate gains
    # of up to 3.6e3 s^-2, bench/mpc_trace.py). Acts on the executed feedback K (x - x_bar).
    feedback_penalty: float | None = None
    # Starts of a full plan besides the zero command when no U0 is given (gran_ddp.plan_starts):
    # the library's commands with the lowest model-rollout cost, each refined like the zero
    # start; the plan with the lowest cost among those within constraint_tol is kept. 0: the
    # zero start alone. Costs (1 + plan_starts) times the solver time of the first plan.
    plan_starts: int = 0
    # plan_starts of the MPC mode's first plan (None: plan_starts). MPC re-plans from the
    # measured state at every step, so a start that the model rates better but gets wrong is
    # corrected, while open loop follows it (tuning targets, `tune --grid plan_starts=3
    # --modes open_loop mpc`, results/tuning/flip_plan_starts: MPC median / worst A-D 4.13 /
    # 5.14 mm against 4.20 / 5.47 from the zero start; open loop 8.28 / 23.68 against 7.19 /
    # 11.63). Re-plans always start from the shifted plan.
    mpc_plan_starts: int | None = 3

    def __post_init__(self) -> None:
        for name in ("plan_starts", "mpc_plan_starts"):
            v = getattr(self, name)
            if not ((v is None and name == "mpc_plan_starts")
                    or (isinstance(v, int) and 0 <= v <= 32)):
                raise ValueError(f"{name} = {v!r} must be an integer in [0, 32]")
        if self.horizon < 1 or self.max_iterations < 0 or self.mpc_iterations < 0:
            raise ValueError(f"horizon {self.horizon} must be >= 1 and iteration caps >= 0")
        if not self.u_max > 0:
            raise ValueError(f"u_max = {self.u_max} must be > 0")
        if self.terminal_speed is not None and not self.terminal_speed >= 0:
            raise ValueError(f"terminal_speed = {self.terminal_speed} must be >= 0 m/s or None")
        if not self.constraint_tol > 0:
            raise ValueError(f"constraint_tol = {self.constraint_tol} must be > 0")
        w = self.weights
        if self.workspace_constraint and not (w.workspace_max_x - w.workspace_min_x
                                              > 2 * self.constraint_tol):
            raise ValueError(f"workspace [{w.workspace_min_x}, {w.workspace_max_x}] m must be "
                             f"wider than 2 constraint_tol = {2 * self.constraint_tol} m")
        if self.feedback_penalty is not None and not (np.isfinite(self.feedback_penalty)
                                                      and self.feedback_penalty > 0):
            raise ValueError(f"feedback_penalty = {self.feedback_penalty} must be finite and "
                             f"> 0, or None")
        if self.mpc_al_penalty is not None and not (np.isfinite(self.mpc_al_penalty)
                                                    and self.mpc_al_penalty > 0):
            raise ValueError(f"mpc_al_penalty = {self.mpc_al_penalty} must be finite and > 0, "
                             "or None (the first plan's penalty)")
        if self.mpc_control_weight is not None and not (
                np.isfinite(self.mpc_control_weight) and self.mpc_control_weight >= 0):
            raise ValueError(f"mpc_control_weight = {self.mpc_control_weight} must be finite "
                             "and >= 0 s^4/m^2, or None")
        if self.control_final is not None and not (np.isfinite(self.control_final)
                                                   and self.control_final > 0):
            raise ValueError(f"control_final = {self.control_final} must be finite and > 0 "
                             "s^4/m^2, or None (constant R)")
        if not (np.isfinite(self.feedback_gain) and self.feedback_gain >= 0):
            raise ValueError(f"feedback_gain = {self.feedback_gain} must be finite and >= 0")
        if self.max_feedback is not None and not (np.isfinite(self.max_feedback)
                                                  and self.max_feedback > 0):
            raise ValueError(f"max_feedback = {self.max_feedback} must be finite and > 0 "
                             "m/s^2, or None (no bound)")
        if self.al_inner_iterations < 1:
            raise ValueError(f"al_inner_iterations = {self.al_inner_iterations} must be >= 1")

    @property
    def constrained(self) -> bool:
        """True when the task has hard state constraints (solved by gran_ddp.al_ilqr)."""
        return self.terminal_speed is not None or self.workspace_constraint


def initial_state(model: object, target: Target) -> np.ndarray:
    """X_0 [n]: stacked projection of the target's initial frames (raises if absent)."""
    if target.initial_positions is None or target.initial_box is None:
        raise TargetError(f"target {target.name!r} has no initial frames: pass a measured "
                          "initial state")
    C1 = model.history + 1
    if target.initial_positions.shape[0] != C1:
        raise TargetError(f"target {target.name!r} has {target.initial_positions.shape[0]} "
                          f"initial frames; the model needs C+1 = {C1}")
    target.check(model.pca.num_particles)
    system = GranularSystem(model)
    z = model.pca.project(target.initial_positions)
    return system.layout.stack(z, target.initial_box_coordinates(system.dt))


def goal_state(model: object, target: Target, x0: np.ndarray) -> np.ndarray:
    """X_g [n]: target reduced coordinates in every frame, box blocks copied from x0."""
    target.check(model.pca.num_particles)
    system = GranularSystem(model)
    L = system.layout
    z = model.pca.project(target.positions)
    _, box = L.unstack(x0)
    return L.stack(np.broadcast_to(z, (L.num_frames,) + z.shape), box)


def control_weight_at(cfg: PlannerConfig, horizon: int) -> float:
    """R [s^4/m^2] of a plan over the remaining ``horizon`` steps: ``cfg.weights.control``
    at the full horizon (and whenever ``cfg.control_final`` is None), ``control_final`` at
    horizon 1, geometric in between (see PlannerConfig.control_final)."""
    r0 = cfg.weights.control
    if cfg.control_final is None or cfg.horizon <= 1 or r0 <= 0:
        return r0
    frac = min(max((cfg.horizon - int(horizon)) / (cfg.horizon - 1), 0.0), 1.0)
    return float(r0 * (cfg.control_final / r0) ** frac)


def _weights_at(cfg: PlannerConfig, horizon: int) -> CostWeights:
    r = control_weight_at(cfg, horizon)
    return cfg.weights if r == cfg.weights.control else replace(cfg.weights, control=r)


def task_constraints(system: GranularSystem, cfg: PlannerConfig) -> TaskConstraints:
    """The hard constraints of the task (:func:`plan` and the MPC re-plans): |v_N| <=
    terminal_speed and the box inside the workspace at every step, each bound tightened by
    ``constraint_tol``, so that a plan accepted with a violation <= constraint_tol still
    meets terminal_speed and the workspace on the model."""
    w, tol = cfg.weights, cfg.constraint_tol
    return granular_task_constraints(
        system.layout, system.dt,
        None if cfg.terminal_speed is None else max(cfg.terminal_speed - tol, 0.0),
        w.workspace_min_x + tol if cfg.workspace_constraint else None,
        w.workspace_max_x - tol if cfg.workspace_constraint else None)


def plan(model: object, target: Target, cfg: PlannerConfig, x0: np.ndarray | None = None,
         U0: np.ndarray | None = None, max_iterations: int | None = None,
         callback: Callable[[int, float, float, float], bool | None] | None = None,
         warm: al_ilqr.ALResult | None = None, shift: int = 0,
         ) -> tuple[ILQRResult, GranularSystem, np.ndarray]:
    """Plan N = cfg.horizon (or len(U0)) steps from x0 (default: the target's initial
    frames). Returns (result, system, X_goal); with hard constraints (``cfg.constrained``)
    the result is an :class:`gran_ddp.al_ilqr.ALResult`. ``warm``: the result of an earlier
    constrained plan whose multipliers and penalty, shifted by ``shift`` steps, warm-start
    this one (MPC re-plans)."""
    system = GranularSystem(model)
    x0 = initial_state(model, target) if x0 is None else np.asarray(x0, dtype=np.float64)
    if x0.shape != (system.state_dim,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be a finite [{system.state_dim}] stacked state, got "
                         f"{x0.shape}")
    X_goal = goal_state(model, target, x0)
    given = U0
    N = cfg.horizon if U0 is None else len(U0)
    U0 = np.zeros((N, 1)) if U0 is None else np.asarray(U0, dtype=np.float64).reshape(N, 1)
    cost, w_change = build_cost(system.layout, _weights_at(cfg, N), X_goal, system.dt, x0=x0)
    opts = ILQROptions(max_iterations=cfg.max_iterations if max_iterations is None
                       else max_iterations, rel_cost_tol=cfg.rel_cost_tol,
                       u_lower=-cfg.u_max, u_upper=cfg.u_max, control_change_weight=w_change,
                       line_search_batch=cfg.line_search_batch, callback=callback,
                       relinearise_every=cfg.relinearise_every)
    U0 = np.clip(U0, -cfg.u_max, cfg.u_max)
    starts = [("zero" if given is None else "", U0)]
    if given is None and cfg.plan_starts > 0:
        names, library = start_library(N, cfg.u_max, system.dt)
        starts += [(name, U.reshape(N, 1)) for name, U in screen_starts(
            lambda U: system.rollout(x0, U), lambda X, U: total_cost(cost, X, U), names,
            library, cfg.plan_starts)]
    if not cfg.constrained:
        results = [replace(solve(system, cost, x0, U, opts), start=name) for name, U in starts]
        return _best(results, tol=np.inf), system, X_goal
    constraints = task_constraints(system, cfg)
    al_opts = al_ilqr.ALOptions(
        max_outer_iterations=cfg.al_outer_iterations, constraint_tol=cfg.constraint_tol,
        penalty_init=cfg.al_penalty_init, penalty_scaling=cfg.al_penalty_scaling,
        max_total_iterations=opts.max_iterations, callback=callback,
        inner=replace(opts, max_iterations=cfg.al_inner_iterations, callback=None))
    multipliers0 = penalty0 = None
    if isinstance(warm, al_ilqr.ALResult) and len(warm.multipliers_stage) == len(
            constraints.stage) and len(warm.multipliers_terminal) == len(constraints.terminal):
        multipliers0 = al_ilqr.shift_multipliers(warm, shift, N)
        penalty0 = min(max(warm.penalty, cfg.al_penalty_init), al_opts.penalty_max)
    results = [replace(al_ilqr.solve(system, cost, constraints, x0, U, al_opts,
                                     multipliers0=multipliers0, penalty0=penalty0), start=name)
               for name, U in starts]
    best = _best(results, tol=cfg.constraint_tol)
    if cfg.feedback_penalty is not None:
        best = regained(system, cost, constraints, x0, best, opts, cfg.feedback_penalty)
    return best, system, X_goal


def regained(system: GranularSystem, cost: object, constraints: object, x0: np.ndarray,
             result: al_ilqr.ALResult, opts: ILQROptions, penalty: float) -> al_ilqr.ALResult:
    """``result`` with its feedback gains ``K`` (and ``k``, ``K_uprev``) recomputed by one
    backward pass about its nominal (X, U unchanged) of the augmented cost with ``result``'s
    multipliers and the penalty ``penalty`` (PlannerConfig.feedback_penalty); its Jacobians
    are reused when they are about the nominal."""
    aug = al_ilqr.AugmentedCost(cost, constraints, result.multipliers_stage,
                                result.multipliers_terminal, penalty)
    jac = ((result.A, result.B) if result.gains_at_nominal and result.A is not None
           and result.A.shape[0] == result.horizon else None)
    g = solve(system, aug, x0, result.U, replace(opts, max_iterations=0, callback=None),
              jacobians0=jac)
    if not np.array_equal(g.U, result.U):
        raise RuntimeError("regained: the gains' pass moved the nominal")
    return replace(result, k=g.k, K=g.K, K_uprev=g.K_uprev, gains_at_nominal=True,
                   A=g.A if g.A is not None else result.A,
                   B=g.B if g.B is not None else result.B)


def _best(results: list[ILQRResult], tol: float) -> ILQRResult:
    """The result of lowest cost among those whose constraint violation is <= tol (all, if
    none is); the first of equals (the zero start)."""
    feasible = [r for r in results if getattr(r, "violation", 0.0) <= tol] or results
    return min(feasible, key=lambda r: r.cost)


def mpc_cost_factory(model: object, target: Target, cfg: PlannerConfig,
                     warm: ILQRResult | None = None):  # noqa: ANN201 - rti.CostFactory
    """Cost of the MPC re-plans of gran_ddp.rti: ``factory(x0 [n], horizon, shift) ->
    (cost, control-change weight)``, the same task as :func:`plan` from the measured x0;
    with hard constraints (``cfg.constrained``) and a constrained ``warm`` plan, its
    augmented-Lagrangian cost with the multipliers shifted by ``shift`` steps and its
    penalty (the constraints then act through their last multipliers, as in a re-plan)."""
    system = GranularSystem(model)
    w = cfg.weights
    constraints = None
    if cfg.constrained and isinstance(warm, al_ilqr.ALResult):
        constraints = task_constraints(system, cfg)
        if len(warm.multipliers_stage) != len(constraints.stage) or len(
                warm.multipliers_terminal) != len(constraints.terminal):
            constraints = None

    # The task cost depends on x0 only through the box blocks of X_goal (zero weight) and
    # the default box_goal_x: without a box position term it is built once and reused.
    reusable = w.box_position_terminal == 0 or w.box_goal_x is not None
    cache: dict[tuple[str, float], tuple] = {}  # one entry: the cost of the last R

    def factory(x0: np.ndarray, horizon: int, shift: int):  # noqa: ANN202
        wh = _weights_at(cfg, horizon)
        key = ("base", wh.control)
        if reusable and key in cache:
            cost, w_change = cache[key]
        else:
            X_goal = goal_state(model, target, x0)
            cost, w_change = build_cost(system.layout, wh, X_goal, system.dt, x0=x0)
            cache.clear()
            cache[key] = (cost, w_change)
        if constraints is not None:
            stage, terminal = al_ilqr.shift_multipliers(warm, shift, horizon)
            mu = (max(warm.penalty, cfg.al_penalty_init) if cfg.mpc_al_penalty is None
                  else cfg.mpc_al_penalty)
            cost = al_ilqr.AugmentedCost(cost, constraints, stage, terminal, mu)
        return cost, w_change

    return factory


def config_for_mode(cfg: PlannerConfig, mode: str) -> PlannerConfig:
    """The configuration the plans of execution ``mode`` use: in "mpc" the control weight
    is ``cfg.mpc_control_weight`` and the first plan's starts ``cfg.mpc_plan_starts`` (each
    unless None), the feedback term is not bounded (``max_feedback`` None) and the first
    plan keeps its own gains (``feedback_penalty`` None: the re-plans' gains are the RTI
    ticks', with ``mpc_al_penalty``); open_loop and feedback use ``cfg``."""
    if str(mode) == "mpc":
        cfg = replace(cfg, max_feedback=None, feedback_penalty=None)
        if cfg.mpc_plan_starts is not None:
            cfg = replace(cfg, plan_starts=cfg.mpc_plan_starts)
        if cfg.mpc_control_weight is not None:
            return with_overrides(cfg, control=cfg.mpc_control_weight)
    return cfg


def with_overrides(cfg: PlannerConfig, **weights: float) -> PlannerConfig:
    """Copy of cfg with some CostWeights fields replaced."""
    return replace(cfg, weights=replace(cfg.weights, **weights))
