"""One-step and rollout errors of reduced-dynamics predictors, in subspace and full space.

A predictor maps (z_hist [B, C+1, m, 2], box_hist [B, C+1, 2], u [B], box_particles
[B, n_b, 2]) to z_next [B, m, 2]. The learned model and the baselines are evaluated the same
way on reduced episodes (frames 0..F-1):

* one-step: frame t predicted from the true frames t-C-1 .. t-1, for every controlled frame
  t = C+1 .. F-1;
* rollout: frames 0..C are true, frames C+1 .. F-1 (all controlled frames) are predicted
  from the model's own previous predictions; the box follows its recorded trajectory and
  the recorded commands (the box is prescribed, only the sand is predicted).

Errors per frame (m):
* subspace: sqrt(mean_i |z_pred_i - z_true_i|^2) over the m reduced particles;
* full space: sqrt(mean_j |q_pred_j - q_sim_j|^2) over the n simulator particles, with
  q_pred = z_pred W^T + mu (reconstruction against the simulator cloud, as the paper's RMSE);
* pca_floor: the same full-space error of the reconstruction of the TRUE z (the part of the
  error that is due to the subspace, not to the dynamics model).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gran_model.data import ReducedEpisode
from gran_model.pca import PCABasis

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def as_predictor(obj: Any) -> Predictor:
    """A numpy predictor from a LearnedModel, a baseline, or a callable."""
    from gran_model.transition import LearnedModel

    if isinstance(obj, LearnedModel):
        def predict(z_hist, box_hist, u, bp):  # noqa: ANN001, ANN202
            with torch.no_grad():
                return obj.predict_reduced(z_hist, box_hist, u, bp).double().cpu().numpy()
        return predict
    if hasattr(obj, "predict_reduced"):
        return lambda z, b, u, bp: np.asarray(obj.predict_reduced(z, b, u, bp), np.float64)
    if callable(obj):
        return obj
    raise TypeError(f"cannot use {type(obj).__name__} as a predictor")


def _groups(episodes: Sequence[ReducedEpisode]) -> dict[int, list[int]]:
    groups: dict[int, list[int]] = {}
    for i, ep in enumerate(episodes):
        groups.setdefault(ep.num_frames, []).append(i)
    return groups


def rollout_batch(predictor: Any, episodes: Sequence[ReducedEpisode], history: int
                  ) -> list[np.ndarray]:
    """Open-loop rollouts of all episodes (batched over episodes of equal length).

    Returns:
        per episode [F, m, 2]: frames 0..C copied from the truth, C+1..F-1 predicted.
    """
    predict = as_predictor(predictor)
    C = int(history)
    out: list[np.ndarray | None] = [None] * len(episodes)
    for F, idx in _groups(episodes).items():
        z = np.stack([episodes[i].z for i in idx]).astype(np.float64)
        box = np.stack([episodes[i].box for i in idx])
        acc = np.stack([episodes[i].accel for i in idx])
        bp = np.stack([episodes[i].box_particles for i in idx])
        pred = z.copy()
        for t in range(C + 1, F):
            pred[:, t] = predict(pred[:, t - C - 1: t], box[:, t - C - 1: t], acc[:, t - 1], bp)
        for j, i in enumerate(idx):
            out[i] = pred[j]
    return out  # type: ignore[return-value]


def one_step_batch(predictor: Any, episodes: Sequence[ReducedEpisode], history: int
                   ) -> list[np.ndarray]:
    """One-step predictions from true histories; per episode [F, m, 2] (first C+1 true)."""
    predict = as_predictor(predictor)
    C = int(history)
    out = []
    for ep in episodes:
        F = ep.num_frames
        ts = np.arange(C + 1, F)
        idx = ts[:, None] + np.arange(-C - 1, 0)[None, :]
        bp = np.broadcast_to(ep.box_particles, (ts.size,) + ep.box_particles.shape)
        pred = ep.z.astype(np.float64).copy()
        pred[ts] = predict(ep.z[idx], ep.box[idx], ep.accel[ts - 1], np.ascontiguousarray(bp))
        out.append(pred)
    return out


def frame_errors(pred_z: np.ndarray, ep: ReducedEpisode, pca: PCABasis | None, history: int
                 ) -> dict[str, np.ndarray]:
    """Per-frame errors over the controlled frames C+1..F-1 (see module docstring)."""
    C = int(history)
    sl = slice(C + 1, ep.num_frames)
    dz = pred_z[sl] - ep.z[sl]
    res = {"subspace": np.sqrt(np.mean(np.sum(dz**2, axis=-1), axis=-1))}
    if pca is not None and ep.positions is not None:
        q_true = ep.positions[sl]
        q_pred = pca.reconstruct(pred_z[sl])
        res["full"] = np.sqrt(np.mean(np.sum((q_pred - q_true) ** 2, axis=-1), axis=-1))
        q_rec = pca.reconstruct(ep.z[sl])
        res["pca_floor"] = np.sqrt(np.mean(np.sum((q_rec - q_true) ** 2, axis=-1), axis=-1))
    return res


def _summary(errs: dict[str, np.ndarray]) -> dict[str, float]:
    out = {}
    for k, v in errs.items():
        out[f"{k}_rmse_mean"] = float(np.mean(v))
        out[f"{k}_rmse_final"] = float(v[-1])
    return out


def _aggregate(per_episode: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    keys = per_episode[0].keys()
    agg = {}
    for k in keys:
        vals = np.array([e[k] for e in per_episode])
        agg[k] = {"mean": float(vals.mean()), "median": float(np.median(vals)),
                  "max": float(vals.max()), "min": float(vals.min())}
    return agg


def evaluate(predictors: dict[str, Any], episodes: Sequence[ReducedEpisode],
             pca: PCABasis | None, history: int) -> dict[str, Any]:
    """Evaluate several predictors on the same reduced episodes.

    Returns:
        {"episodes": [ids], "history": C, "models": {name: {"one_step": {"per_episode",
        "aggregate"}, "rollout": {...}, "rollout_frames": {episode_id: {err: [per frame]}},
        "rollouts": [pred z per episode]}}} (the "rollouts" arrays are not JSON; see
        results_to_json).
    """
    if not episodes:
        raise ValueError("evaluate needs at least one episode")
    results: dict[str, Any] = {"episodes": [ep.episode_id for ep in episodes],
                               "history": int(history), "models": {}}
    for name, pred in predictors.items():
        one = one_step_batch(pred, episodes, history)
        roll = rollout_batch(pred, episodes, history)
        one_ep = [_summary(frame_errors(p, ep, pca, history)) for p, ep in zip(one, episodes)]
        roll_err = [frame_errors(p, ep, pca, history) for p, ep in zip(roll, episodes)]
        roll_ep = [_summary(e) for e in roll_err]
        results["models"][name] = {
            "one_step": {"per_episode": dict(zip(results["episodes"], one_ep)),
                         "aggregate": _aggregate(one_ep)},
            "rollout": {"per_episode": dict(zip(results["episodes"], roll_ep)),
                        "aggregate": _aggregate(roll_ep)},
            "rollout_frames": {ep.episode_id: {k: v.tolist() for k, v in e.items()}
                               for ep, e in zip(episodes, roll_err)},
            "rollouts": roll,
        }
    return results


def results_to_json(results: dict[str, Any]) -> dict[str, Any]:
    """Copy of results without the numpy rollout arrays."""
    out = {k: v for k, v in results.items() if k != "models"}
    out["models"] = {n: {k: v for k, v in r.items() if k != "rollouts"}
                     for n, r in results["models"].items()}
    return out


def markdown_table(results: dict[str, Any]) -> str:
    """Markdown summary: mean over episodes, errors in 1e-3 m (as the paper's RMSE x 1e-3)."""
    lines = [
        f"Episodes: {len(results['episodes'])}; history C = {results['history']}; "
        "errors in 1e-3 m, mean over episodes (median in brackets).",
        "",
        "| model | one-step subspace | one-step full | rollout subspace (mean frame) | "
        "rollout subspace (final) | rollout full (mean frame) | rollout full (final) |",
        "|---|---|---|---|---|---|---|",
    ]

    def cell(agg: dict[str, Any], key: str) -> str:
        if key not in agg:
            return "n/a"
        return f"{1e3 * agg[key]['mean']:.3f} ({1e3 * agg[key]['median']:.3f})"

    floor = None
    for name, r in results["models"].items():
        o, ro = r["one_step"]["aggregate"], r["rollout"]["aggregate"]
        lines.append(f"| {name} | {cell(o, 'subspace_rmse_mean')} | {cell(o, 'full_rmse_mean')} "
                     f"| {cell(ro, 'subspace_rmse_mean')} | {cell(ro, 'subspace_rmse_final')} | "
                     f"{cell(ro, 'full_rmse_mean')} | {cell(ro, 'full_rmse_final')} |")
        floor = ro.get("pca_floor_rmse_mean", floor)
    if floor is not None:
        lines += ["", f"PCA reconstruction floor (true z reconstructed vs simulator), mean frame: "
                      f"{1e3 * floor['mean']:.3f} (1e-3 m)."]
    return "\n".join(lines) + "\n"


def plot_rollout(results: dict[str, Any], episodes: Sequence[ReducedEpisode],
                 pca: PCABasis | None, path: str | Path, episode_index: int = 0,
                 modes: Sequence[int] = (0, 1, 2, 3)) -> Path:
    """PNG: reduced coordinates over time (truth vs predictors), rollout error per frame,
    and the final frame in full space (simulator vs reconstruction of the first model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = episodes[episode_index]
    names = list(results["models"])
    ncol = 3 if pca is not None and ep.positions is not None else 2
    fig, axes = plt.subplots(1, ncol, figsize=(5.0 * ncol, 4.0))
    t = np.arange(ep.num_frames)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ax = axes[0]
    for j, mode in enumerate([m for m in modes if m < ep.z.shape[1]]):
        scale = np.std(ep.z[:, mode, 1]) or 1.0
        off = ep.z[:, mode, 1].mean()
        ax.plot(t, (ep.z[:, mode, 1] - off) / scale + 4 * j, color="k", lw=1.5,
                label="truth" if j == 0 else None)
        for i, name in enumerate(names):
            pred = results["models"][name]["rollouts"][episode_index]
            ax.plot(t, (pred[:, mode, 1] - off) / scale + 4 * j, color=colors[i % 10], lw=1.0,
                    ls="--", label=name if j == 0 else None)
    ax.axvline(results["history"], color="grey", lw=0.7)
    ax.set_xlabel("frame")
    ax.set_ylabel("y of reduced particle (standardised, offset per mode)")
    ax.set_title(f"rollout, episode {ep.episode_id}")
    ax.legend(fontsize=7)
    ax = axes[1]
    key = "full" if ncol == 3 else "subspace"
    for i, name in enumerate(names):
        err = results["models"][name]["rollout_frames"][ep.episode_id][key]
        ax.plot(np.arange(results["history"] + 1, ep.num_frames), 1e3 * np.asarray(err),
                color=colors[i % 10], label=name)
    if ncol == 3:
        floor = results["models"][names[0]]["rollout_frames"][ep.episode_id]["pca_floor"]
        ax.plot(np.arange(results["history"] + 1, ep.num_frames), 1e3 * np.asarray(floor),
                color="k", ls=":", label="PCA floor")
    ax.set_xlabel("frame")
    ax.set_ylabel(f"rollout RMSE, {key} space (1e-3 m)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    if ncol == 3:
        ax = axes[2]
        q = ep.positions[-1]
        pred = results["models"][names[0]]["rollouts"][episode_index]
        qr = pca.reconstruct(pred[-1])
        ax.scatter(q[:, 0], q[:, 1], s=2, c="purple", label="simulator")
        ax.scatter(qr[:, 0], qr[:, 1], s=2, c="tab:blue", label=f"{names[0]} reconstructed")
        ax.scatter(ep.box_particles[:, 0], ep.box_particles[:, 1], s=6, c="k", marker="s",
                   label="box particles")
        ax.set_aspect("equal")
        ax.set_title(f"final frame {ep.num_frames - 1}")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(results: dict[str, Any], episodes: Sequence[ReducedEpisode],
                 pca: PCABasis | None, out_dir: str | Path,
                 extra: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write evaluation.json, evaluation.md and rollout.png into out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = results_to_json(results)
    data.update(extra or {})
    paths = {"json": out_dir / "evaluation.json", "markdown": out_dir / "evaluation.md",
             "figure": out_dir / "rollout.png"}
    paths["json"].write_text(json.dumps(data, indent=1))
    header = "# Learned model evaluation\n\n"
    if extra:
        header += "".join(f"- {k}: {v}\n" for k, v in extra.items()
                          if isinstance(v, (str, int, float))) + "\n"
    paths["markdown"].write_text(header + markdown_table(results))
    plot_rollout(results, episodes, pca, paths["figure"])
    return paths
