"""Would offset-free MPC help? The learned model's one-step residuals along each tuning
target's own motion, and its multi-step predictions with and without a disturbance estimate.

Offset-free MPC adds an estimated disturbance d to the model, x_{k+1} = f(x_k, u_k) + E d,
with d taken from the newest one-step residual r = x_k - f(x_{k-1}, u_{k-1}) (E: the newest
frame block of the stacked state). That helps when the residuals persist (a model bias) and
hurts when they are noise. This script measures which, on the model and the plant alone:

- it re-simulates each tuning target's own motion (the target's recorded commands, config
  and seed), projects every frame (gran_model_node's projection) and stacks the states;
- residuals: RMS, median lag-1 autocorrelation and median |mean| / std over the 2m reduced
  coordinates of the newest frame;
- from every 3rd step k it rolls the model forward H = 10, 30, 60 steps under the recorded
  commands, (a) as is, (b) adding the last residual every step, (c) adding it decayed by
  0.9^j, (d) adding the mean of the last 5 residuals; the error is the full-space RMSE [mm]
  between the reconstructions of the predicted and the measured reduced state at k + H.

  python bench/model_bias.py --model models/reference --targets runs/reproduce/targets/tuning \
      --json bench/results/model_bias.json

Only tuning targets are accepted (by their recorded split), as for `tune`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HORIZONS = (10, 30, 60)
VARIANTS = ("model", "last_residual", "decayed_0.9", "mean_of_5")


def own_motion_states(model, system, target) -> tuple[np.ndarray, np.ndarray]:
    """Stacked states X [N+1, n] of steps C..C+N and the commands U [N] (U[i] is the command
    of X[i]) of the target's own motion re-simulated: C zero commands from its recorded
    config and seed (its initial frames, checked by start_scene), then its N recorded
    commands, as the target was made and as the closed loop commands step C on."""
    from gran_ddp.inprocess_loop import start_scene
    from gran_model.stacked_state import box_coordinate

    C, lay = int(model.history), system.layout
    scene = start_scene(target, C)
    U = np.asarray(target.reference_accels, dtype=np.float64)
    frames = scene.frames
    for u in U:
        frames.append(scene.sim.step(float(u)))
    Z = np.stack([model.pca.project(f.positions) for f in frames])
    Bx = np.stack([box_coordinate(f.box_pos, f.box_vel, scene.dt) for f in frames])
    X = np.stack([lay.stack(Z[k - C:k + 1], Bx[k - C:k + 1]) for k in range(C, len(frames))])
    return X, U


def prediction_errors(model, system, X: np.ndarray, U: np.ndarray) -> dict:
    """Residual statistics and the H-step errors [mm] of each variant (module docstring);
    X [N+1, n], U [N] as own_motion_states returns them."""
    blk, m2 = system.layout.block, 2 * int(model.num_modes)
    K = X.shape[0] - 1
    pred = system.step(X[:-1], U.reshape(-1, 1))
    R = np.zeros_like(X[:, -blk:])
    R[1:] = X[1:, -blk:] - pred[:, -blk:]  # R[i]: residual of the step into X[i]
    rz = R[1:, :m2]
    ac = [np.corrcoef(rz[:-1, i], rz[1:, i])[0, 1] for i in range(m2)]
    out = {"residual_rms_mm": 1e3 * float(np.sqrt(np.mean(rz ** 2))),
           "lag1_autocorrelation_median": float(np.median(ac)),
           "mean_over_std_median": float(np.median(np.abs(rz.mean(0)) / rz.std(0)))}

    def full_space_mm(x_pred: np.ndarray, x_meas: np.ndarray) -> np.ndarray:
        zp = x_pred[:, -blk:][:, :m2].reshape(len(x_pred), -1, 2)
        zm = x_meas[:, -blk:][:, :m2].reshape(len(x_meas), -1, 2)
        d = np.stack([np.asarray(model.pca.reconstruct(a)) - np.asarray(model.pca.reconstruct(b))
                      for a, b in zip(zp, zm)])
        return 1e3 * np.sqrt(np.mean(np.sum(d ** 2, axis=-1), axis=-1))

    for H in HORIZONS:
        starts = np.arange(5, K - H + 1, 3)  # >= 5 residuals known before the start
        if starts.size == 0:
            continue
        res = {}
        for name in VARIANTS:
            d = {"model": np.zeros_like(R[starts]), "last_residual": R[starts],
                 "decayed_0.9": R[starts],
                 "mean_of_5": np.mean([R[starts - j] for j in range(5)], axis=0)}[name]
            x = X[starts].copy()
            for j in range(H):
                x = system.step(x, U[starts + j].reshape(-1, 1))
                x[:, -blk:] += d * (0.9 ** j if name == "decayed_0.9" else 1.0)
            res[name] = float(np.mean(full_space_mm(x, X[starts + H])))
        out[f"H{H}_mm"] = res
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--targets", required=True, nargs="+", help="tuning .npz files or dirs")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    from gran_common.threads import apply_thread_policy

    apply_thread_policy(a.threads)
    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.onpolicy import OnPolicyError, load_tuning_targets
    from gran_model.model_io import load_model

    try:  # tuning targets only, by their recorded split (the one check of gran_ddp)
        targets = [t for _, t in load_tuning_targets(a.targets)]
    except OnPolicyError as err:
        print(err, file=sys.stderr)
        return 2
    model = load_model(a.model)
    system = GranularSystem(model)
    results, t0 = {}, time.perf_counter()
    for target in targets:
        X, U = own_motion_states(model, system, target)
        results[target.name] = r = prediction_errors(model, system, X, U)
        hs = "  ".join(f"H{H}: " + " / ".join(f"{r[f'H{H}_mm'][v]:.2f}" for v in VARIANTS)
                       for H in HORIZONS if f"H{H}_mm" in r)
        print(f"{target.name:20s} residual {r['residual_rms_mm']:.3f} mm, lag-1 autocorr "
              f"{r['lag1_autocorrelation_median']:.2f}, |mean|/std "
              f"{r['mean_over_std_median']:.2f};  {hs}", flush=True)
    summary = {f"H{H}_mm": {v: float(np.median([r[f"H{H}_mm"][v] for r in results.values()]))
                            for v in VARIANTS} for H in HORIZONS}
    print("median over targets, " + " | ".join(VARIANTS) + ": " + "  ".join(
        f"H{H}: " + " / ".join(f"{summary[f'H{H}_mm'][v]:.2f}" for v in VARIANTS)
        for H in HORIZONS))
    if a.json:
        Path(a.json).write_text(json.dumps({"model": a.model, "per_target": results,
                                            "median": summary,
                                            "seconds": time.perf_counter() - t0}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
