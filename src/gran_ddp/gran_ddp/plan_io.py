"""Plans on disk (plan.npz + plan.json) and the paper's Fig. 4 a/b plots (pure)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gran_ddp.ilqr import ILQRResult
from gran_model.stacked_state import StackedLayout


def save_plan(out: str | Path, result: ILQRResult, layout: StackedLayout, start_step: int,
              X_goal: np.ndarray, info: dict) -> Path:
    """Write out/plan.npz (U, X, k, K, costs, X_goal) and out/plan.json (summary)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "plan.npz", U=result.U, X=result.X, k=result.k, K=result.K,
                        cost_history=result.cost_history, X_goal=X_goal,
                        regulariser_history=result.regulariser_history,
                        alpha_history=result.alpha_history, start_step=start_step,
                        num_modes=layout.num_modes, history=layout.history)
    summary = {"horizon": result.horizon, "state_dim": layout.n, "control_dim": 1,
               "start_step": start_step, "final_cost": result.cost,
               "initial_cost": float(result.cost_history[0]),
               "iterations": result.iterations, "converged": result.converged,
               "termination": result.termination, "timings_s": result.timings,
               "sign_convention": "u_k = u_bar_k + K_k (X_k - X_bar_k)", **info}
    (out / "plan.json").write_text(json.dumps(summary, indent=1))
    return out


def load_plan(path: str | Path) -> dict:
    """Arrays of a saved plan directory (or plan.npz) as a dict."""
    path = Path(path)
    f = path / "plan.npz" if path.is_dir() else path
    if not f.is_file():
        raise FileNotFoundError(f"no plan at {path} (expected plan.npz)")
    with np.load(f, allow_pickle=False) as data:  # never unpickle a user file
        return {k: data[k] for k in data.files}


def plot_plan(out: str | Path, result: ILQRResult, layout: StackedLayout, dt: float,
              title: str = "") -> list[Path]:
    """cost.png (cost per iteration) and box_x.png (box x over time), as Fig. 4 a, b."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out)
    paths = []
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.semilogy(np.arange(len(result.cost_history)), result.cost_history, "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel("total cost J")
    ax.set_title(f"{title} cost per iteration", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    paths.append(out / "cost.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4, 3))
    bx = result.X[:, layout.box_x_index(-1)]
    ax.plot(np.arange(len(bx)) * dt, bx)
    ax.set_xlabel("time since plan start [s]")
    ax.set_ylabel("box x [m]")
    ax.set_title(f"{title} box x-position", fontsize=9)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    paths.append(out / "box_x.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
