"""Starts of a full plan besides the zero command: a library of planner-like commands.

iLQR is a local method: from the zero command it finds the nearest local minimum of the
shape cost, and on some targets a push in the other direction first, or a stop, leads to a
much lower one (tuning targets, first MPC plan, `bench/plan_starts.py`: tune_push_pos cost
21.9 from zero, 9.7 from a "stop" command; tune_reversal 36.7 and 21.9 from a "piecewise"
one). The library holds
the dataset's planner-like command families (gran_sim.command_families: piecewise-constant
pushes, bang-bang switching, stops braked to rest, dither), each braked to rest at the end
and kept inside the workspace by the families' governor, for a fixed set of seeds, so it is
deterministic. The starts are screened by the task cost of their model rollout (one
rollout each) and the best few are refined by the solver beside the zero start
(gran_ddp.planner.plan, ``PlannerConfig.plan_starts``).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["LIBRARY_SEEDS", "screen_starts", "start_library"]

LIBRARY_SEEDS = 8  # seeds per command family


def start_library(horizon: int, u_max: float, frame_dt: float,
                  max_excursion: float = 0.2,
                  seeds: int = LIBRARY_SEEDS) -> tuple[list[str], np.ndarray]:
    """(names, U [K, horizon]) of the library: every family of
    gran_sim.command_families for seeds 0..seeds-1, ending at rest, |u| <= u_max [m/s^2],
    box within +-max_excursion [m] of its start; frame_dt [s] is the model's step."""
    from gran_sim.command_families import FAMILIES, family_accels

    if horizon < 1 or seeds < 1:
        raise ValueError(f"horizon = {horizon} and seeds = {seeds} must be >= 1")
    names, rows = [], []
    for family in FAMILIES:
        for seed in range(seeds):
            rows.append(family_accels(family, seed, num_steps=horizon, settle_frames=1,
                                      frame_dt=frame_dt, u_max=u_max,
                                      max_excursion=max_excursion, end_at_rest=True))
            names.append(f"{family}{seed}")
    return names, np.stack(rows)


def screen_starts(rollout: Callable[[np.ndarray], np.ndarray],
                  cost: Callable[[np.ndarray, np.ndarray], float],
                  names: list[str], library: np.ndarray, count: int,
                  ) -> list[tuple[str, np.ndarray]]:
    """The ``count`` library rows whose model rollout ``rollout(U [N]) -> X [N+1, n]`` has
    the lowest task cost ``cost(X, U [N, 1])``, lowest first (ties: library order); rows
    whose rollout or cost is not finite are left out."""
    if count < 0:
        raise ValueError(f"count = {count} must be >= 0")
    scored = []
    for i, U in enumerate(library):
        X = rollout(U)
        J = float(cost(X, U.reshape(-1, 1))) if np.all(np.isfinite(X)) else float("inf")
        if np.isfinite(J):
            scored.append((J, i))
    scored.sort()
    return [(names[i], library[i]) for _, i in scored[:count]]
