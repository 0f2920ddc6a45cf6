"""Real-time iteration (RTI) MPC: one Gauss-Newton (iLQR) iteration per control step.

After Diehl, Bock and Schloeder 2005 ("A real-time iteration scheme for nonlinear
optimization in optimal feedback control"), on the iLQR machinery of :mod:`gran_ddp.ilqr`.
At every control step k (shrinking horizon toward the plan's fixed end):

1. shift: the previous nominal ``X_bar`` [N+1, n], ``U_bar`` [N, 1] and its Jacobians
   ``A`` [N, n, n], ``B`` [N, n, 1] drop the steps already executed (no new linearisation);
2. one backward pass of iLQR about the shifted nominal with the cost of this step (e.g. the
   augmented-Lagrangian cost with shifted multipliers, see :func:`gran_ddp.planner.mpc_cost`);
3. one batched rollout of the policy ``u_t = clip(U_bar_t + alpha k_t + K_t (x_t - X_bar_t))``
   from the *measured* state for a few step sizes alpha (1, 1/2, 1/4 and 0, i.e. the shifted
   plan under its own feedback), with ``RTIOptions.open_loop_shift`` also the shifted plan
   open loop after its first command (a feedback law that amplifies a small deviation cannot
   spoil that one: bench/mpc_trace.py); the trajectory of lowest cost becomes the new
   nominal;
4. "recompute only what changed": the Jacobians are corrected along the change of the
   nominal by the secant (Broyden) update of :func:`gran_ddp.ilqr.broyden_update`, and the
   ``refresh`` steps whose nominal drifted most since their last exact evaluation get exact
   Jacobians (one small batched call), so every step is re-linearised within a few ticks.

No full Jacobian evaluation and no sequential model calls happen in a tick: its cost is one
backward pass plus one batched rollout (bench/bench_ddp.py measures it). The result carries
``K`` about the shifted nominal (``gains_at_nominal=False``), as in every RTI scheme.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from gran_ddp.box_guard import RolloutSpeedClip
from gran_ddp.ilqr import (
    ControlChangeDynamics,
    Cost,
    Dynamics,
    ILQROptions,
    ILQRResult,
    _backward_pass,
    _finish,
    _forward_pass_batch,
    _increase,
    _policy_rollouts,
    _prepare,
    broyden_update,
    trajectory_costs,
)

__all__ = ["RTIOptions", "RealTimeIteration"]

CostFactory = Callable[[np.ndarray, int, int], tuple[Cost, float]]
"""``(x0 [n], horizon N, shift s) -> (cost, control-change weight)``: the cost of the re-plan
``s`` steps after the plan that started the RTI (multipliers shifted by ``s``)."""


@dataclass(frozen=True)
class RTIOptions:
    """Options of one RTI tick (see the module docstring)."""

    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)  # step sizes rolled out together
    refresh: int = 2  # steps re-linearised exactly per tick (most drifted first)
    mu: float = 0.0  # initial regulariser of the backward pass (grows on failure)
    # the box guard's terminal-speed interval on the rollouts (None: plain rollouts)
    speed_clip: RolloutSpeedClip | None = None
    # one more candidate: the shifted plan open loop after its first command (K = 0 for
    # t >= 1), which a feedback law that amplifies a small deviation cannot spoil
    open_loop_shift: bool = False

    def __post_init__(self) -> None:
        if not self.alphas or any(not 0.0 <= a <= 1.0 for a in self.alphas):
            raise ValueError(f"alphas must be a non-empty tuple in [0, 1], got {self.alphas}")
        if self.refresh < 0:
            raise ValueError(f"refresh must be >= 0 steps, got {self.refresh}")


class RealTimeIteration:
    """RTI state between control steps: the nominal, its Jacobians and their drift.

    Args:
        system: the dynamics (``f``/``rollout_policy``, ``jacobians``; gran_ddp's
            GranularSystem).
        cost_factory: builds the cost of a tick (see :data:`CostFactory`).
        solver: bounds (``u_lower``, ``u_upper``) and ``mu_*``/``delta_0`` of the backward
            pass; ``control_change_weight`` is taken from the cost factory.
        options: RTIOptions.
    """

    def __init__(self, system: Dynamics, cost_factory: CostFactory,
                 solver: ILQROptions | None = None, options: RTIOptions | None = None) -> None:
        self.system = system
        self.cost_factory = cost_factory
        self.solver = solver or ILQROptions()
        self.options = options or RTIOptions()
        self.X: np.ndarray | None = None
        self.U: np.ndarray | None = None
        self.A: np.ndarray | None = None
        self.B: np.ndarray | None = None
        self.drift: np.ndarray | None = None
        self.start_step = 0  # control step of X[0]
        # rollout the last tick kept: "alpha=...", "open_loop_shift" or "extra=i"
        self.last_candidate = ""
        self.origin_step = 0  # step of the plan the multipliers belong to
        self.last_timings: dict[str, float] = {}

    @property
    def engaged(self) -> bool:
        return self.X is not None

    def reset(self, result: ILQRResult, start_step: int) -> None:
        """Start from a full plan whose ``X[0]`` is the state of ``start_step``; its
        Jacobians (``result.A``, ``result.B``) are evaluated here if it has none."""
        X = np.asarray(result.X, dtype=np.float64)
        U = np.asarray(result.U, dtype=np.float64)
        A, B = result.A, result.B
        n = X.shape[1]
        if A is None or B is None or A.shape != (U.shape[0], n, n):
            A, B = self.system.jacobians(X[:-1], U)
        self.X, self.U = X.copy(), U.copy()
        self.A, self.B = np.array(A, dtype=np.float64), np.array(B, dtype=np.float64)
        self.drift = np.zeros(U.shape[0])
        self.start_step = self.origin_step = int(start_step)

    def clear(self) -> None:
        self.X = self.U = self.A = self.B = self.drift = None

    def tick(self, step: int, x: np.ndarray, u_prev: np.ndarray | float = 0.0,
             extra: np.ndarray | None = None) -> ILQRResult | None:
        """One RTI iteration for control step ``step`` from the measured state ``x`` [n];
        ``u_prev`` [m]: the command applied at step-1 (control-change penalty). ``extra``
        [E, N, m]: further command sequences over the remaining N steps, rolled out open loop
        from ``x`` and kept when one costs least under this tick's cost (``last_candidate``
        "extra=i"; e.g. a warm-started solve's plan, gran_ddp.controller). Returns the new
        plan (``X[0] = x``; horizon up to the plan's end) or None when no step is left."""
        if self.X is None:
            raise RuntimeError("RealTimeIteration.tick before reset()")
        s = int(step) - self.start_step
        if s < 0:
            raise ValueError(f"step {step} precedes the nominal's start {self.start_step}")
        N = self.U.shape[0] - s
        if N < 1:
            return None
        t0 = time.perf_counter()
        times: dict[str, float] = {}
        Xb, Ub = self.X[s:], self.U[s:]
        A, B, drift = self.A[s:], self.B[s:], self.drift[s:]
        x = np.asarray(x, dtype=np.float64)
        cost, w_change = self.cost_factory(x, N, int(step) - self.origin_step)
        opts = replace(self.solver, control_change_weight=w_change, u_prev=u_prev,
                       max_iterations=1, callback=None)
        dyn, cst, x0a, Ua, o, up, n0 = _prepare(self.system, cost, x, Ub, opts)
        Aa, Ba = A, B
        Xa = Xb
        if up is not None:  # control-change augmentation: previous control as a state
            Aa, Ba = ControlChangeDynamics.augment(A, B)
            prev = np.concatenate([up[None], Ub[:-1]], 0)
            Xa = np.concatenate([Xb, np.concatenate([prev, Ub[-1:]], 0)], 1)
        m = Ua.shape[1]
        d = cst.running_derivatives(Xa[:-1], Ua)
        Phi_x, Phi_xx = cst.terminal_derivatives(Xa[-1])
        times["derivatives"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        mu, delta = float(self.options.mu), 1.0
        while True:
            bw = _backward_pass(Aa, Ba, d, Phi_x, Phi_xx, Ua, mu, o.u_lower, o.u_upper,
                                np.zeros((N, m)))
            if bw.ok:
                break
            mu, delta = _increase(mu, delta, o)
            if mu > o.mu_max:
                raise RuntimeError("RTI backward pass failed up to the regularisation limit")
        times["backward"] = time.perf_counter() - t1
        # rollouts from the measured state: fold its deviation from the nominal at t = 0
        # into u_bar_0, then start the policy at x0
        t1 = time.perf_counter()
        U0 = Ua.copy()
        U0[0] = Ua[0] + bw.K[0] @ (x0a - Xa[0])
        Xs0 = Xa.copy()
        Xs0[0] = x0a
        alphas = self.options.alphas
        sc = self.options.speed_clip
        out = _candidate_rollouts(dyn, Xs0, U0, bw.k, bw.K, alphas, o.u_lower, o.u_upper, sc)
        if out is not None:
            Xs, Us = out
            Js = trajectory_costs(cst, Xs, Us)
            Js[~np.all(np.isfinite(Xs), axis=(1, 2))] = np.inf
        else:
            trials = _forward_pass_batch(dyn, cst, Xs0, U0, bw.k, bw.K, alphas, o.u_lower,
                                         o.u_upper, o.max_state_norm)
            Xs = np.stack([t[0] for t in trials])
            Us = np.stack([t[1] for t in trials])
            Js = np.array([t[2] for t in trials])
        labels = [f"alpha={a:g}" for a in alphas]
        # open-loop candidates: the shifted plan (its first command corrected) and extras
        open_loop = [("open_loop_shift", U0)] if self.options.open_loop_shift else []
        if extra is not None:
            extra = np.asarray(extra, dtype=np.float64)
            if extra.ndim != 3 or extra.shape[1:] != Ua.shape:
                raise ValueError(f"extra must be [E, {N}, {m}] command sequences, got "
                                 f"{extra.shape}")
            open_loop += [(f"extra={i}", Ue) for i, Ue in enumerate(extra)]
        for label, Uc in open_loop:
            Xo, Uo = _shift_rollout(dyn, Xs0, Uc, bw.k, o.u_lower, o.u_upper, sc)
            Jo = trajectory_costs(cst, Xo, Uo)
            Jo[~np.all(np.isfinite(Xo), axis=(1, 2))] = np.inf
            Xs, Us, Js = (np.concatenate([Xs, Xo]), np.concatenate([Us, Uo]),
                          np.concatenate([Js, Jo]))
            labels.append(label)
        best = int(np.argmin(Js))
        self.last_candidate = labels[best]
        if not np.isfinite(Js[best]):
            raise RuntimeError("RTI: every rollout of the tick diverged")
        times["forward"] = time.perf_counter() - t1
        Xn, Un = Xs[best][:, :n0], Us[best]
        # Jacobians: secant update along the change, exact refresh of the most drifted steps
        t1 = time.perf_counter()
        A, B = broyden_update(A, B, Xb, Ub, Xn, Un)
        change = np.linalg.norm(Xn[:-1] - Xb[:-1], axis=1) + np.linalg.norm(Un - Ub, axis=1)
        drift = drift + change
        r = min(self.options.refresh, N)
        if r > 0:
            idx = np.sort(np.argsort(-drift, kind="stable")[:r])
            Ar, Br = self.system.jacobians(Xn[idx], Un[idx])
            A[idx], B[idx] = Ar, Br
            drift[idx] = 0.0
        times["jacobians"] = time.perf_counter() - t1
        self.X, self.U, self.A, self.B, self.drift = Xn, Un, A, B, drift
        self.start_step = int(step)
        times["total"] = time.perf_counter() - t0
        self.last_timings = times
        res = ILQRResult(
            U=Un, X=Xs[best], k=bw.k, K=bw.K, cost=float(Js[best]),
            cost_history=np.array([float(Js[best])]), regulariser_history=np.array([mu]),
            alpha_history=np.array([alphas[best] if best < len(alphas) else 0.0]),
            iterations=1, converged=False,
            termination="max_iterations", timings=times, A=None, B=None,
            gains_at_nominal=False, jacobian_evaluations=0, jacobians_exact=False)
        res = _finish(res, n0, up)
        res.A, res.B = A, B
        return res


def _candidate_rollouts(dyn: Dynamics, X: np.ndarray, U: np.ndarray, k: np.ndarray,
                        K: np.ndarray, alphas: tuple[float, ...], lower: np.ndarray | None,
                        upper: np.ndarray | None, clip: RolloutSpeedClip | None
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """A tick's policy rollouts with ``clip``: the dynamics' fast path if it has one, else
    step by step when there is a clip (:func:`_stepped_rollouts`), else None (the caller
    falls back to the line search's batched forward pass)."""
    args = None if clip is None else (clip.newest, clip.previous, clip.T,
                                      clip.reach(U.shape[0]))
    out = _policy_rollouts(dyn, X, U, k, K, alphas, lower, upper, args)
    if out is None and clip is not None:
        out = _stepped_rollouts(dyn, X, U, k, K, alphas, lower, upper, clip)
    return out


def _stepped_rollouts(dyn: Dynamics, X: np.ndarray, U: np.ndarray, k: np.ndarray,
                      K: np.ndarray, alphas: tuple[float, ...], lower: np.ndarray | None,
                      upper: np.ndarray | None, clip: RolloutSpeedClip | None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Policy rollouts (as ``rollout_policy``) step by step, for dynamics without a fast
    path: ``X`` [N+1, n] nominal (``X[0]`` the start), ``U``, ``k`` [N, m], ``K`` [N, m, n]
    -> ``(X [S, N+1, n], U [S, N, m])`` for the S ``alphas``; with ``clip`` the control
    bounds are applied after it, as by the box guard."""
    N = U.shape[0]
    a = np.asarray(alphas, dtype=np.float64)[:, None]
    reach = None if clip is None else clip.reach(N)
    step = getattr(dyn, "f_batch", None)
    x = np.repeat(X[:1], len(a), 0)
    xs, us = [x], []
    for t in range(N):
        u = U[t][None] + a * k[t][None] + (x - X[t][None]) @ K[t].T
        if clip is not None:
            u = clip.clip(u, x, float(reach[t]))
        if lower is not None or upper is not None:
            u = np.clip(u, lower, upper)
        x = (step(x, u, t) if step is not None
             else np.stack([dyn.f(x[i], u[i], t) for i in range(len(a))]))
        xs.append(x)
        us.append(u)
    return np.stack(xs, 1), np.stack(us, 1)


def _shift_rollout(dyn: Dynamics, X: np.ndarray, U: np.ndarray, k: np.ndarray,
                   lower: np.ndarray | None, upper: np.ndarray | None,
                   clip: RolloutSpeedClip | None) -> tuple[np.ndarray, np.ndarray]:
    """The open-loop shift candidate: ``U`` [N, m] (the shifted plan, its first command
    already corrected for the measured start) rolled out open loop from ``X[0]`` (a policy
    rollout with K = 0 and alpha = 0, so through the same path and clips as the others):
    ``(X [1, N+1, n], U [1, N, m])``."""
    K0 = np.zeros(U.shape + (X.shape[1],))
    out = _candidate_rollouts(dyn, X, U, k, K0, (0.0,), lower, upper, clip)
    return out if out is not None else _stepped_rollouts(dyn, X, U, k, K0, (0.0,), lower,
                                                         upper, None)
