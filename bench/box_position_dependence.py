"""Does the learned model's prediction depend on where the box stands? The plant's does not.

The simulator integrates the sand in the box frame (gran_sim.solver: body force g - a_box),
and the reduced particles are box-frame coordinates, so the true dynamics are the same at any
box position: only the box's acceleration history shapes the sand. The GNN also receives the
box's world position as a global feature (GNSConfig.box_position_feature), and the training
design moves the box only within +-0.2 m of its start while the planner's workspace is
+-0.3 m. This script measures, on the tuning targets:

- the plant: each target's own motion re-simulated with the box started ``--sim-shift`` m
  away (``scene.box_start``); the largest box-frame particle deviation of the final frame
  from the unshifted run [mm] (known answer: 0);
- the model: its rollout of the target's own motion from the target's initial frames, once
  as recorded and once with every box coordinate of the initial frames moved by d for each
  ``--shifts`` d [m]; the full-space RMSE between the two predicted final clouds [mm]
  (a translation-invariant model: 0), beside the model's own error against the target for
  scale (``own_motion``).

  python bench/box_position_dependence.py --model models/reference \
      --targets runs/reproduce/targets/tuning --json bench/results/box_position.json

Only tuning targets are accepted (by their recorded split), as for `tune`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def simulator_shift_mm(target, shift: float) -> float:
    """Largest final-frame particle deviation [mm] (box frame) between the target's own
    motion simulated from its recorded scene and from the scene with the box started
    ``shift`` m further in x."""
    from gran_sim.config import SimConfig
    from gran_sim.solver import Simulator
    from gran_sim.ti_backend import ensure_taichi

    ensure_taichi("cpu", 1)
    cfg = SimConfig.from_dict(target.meta["config"])
    finals = []
    for dx in (0.0, shift):
        c = replace(cfg, scene=replace(cfg.scene, box_start=(cfg.scene.box_start[0] + dx,
                                                             cfg.scene.box_start[1])))
        sim = Simulator(c, arch="cpu", batch=1, widths=[target.box_width])
        frame = sim.reset(int(target.meta["seed"]))
        for _ in range(c.settle_frames - 1):
            frame = sim.step(0.0)
        for u in np.asarray(target.reference_accels, dtype=np.float64):
            frame = sim.step(float(u))
        finals.append(np.asarray(frame.positions))
    return 1e3 * float(np.max(np.linalg.norm(finals[1] - finals[0], axis=-1)))


def model_shift_mm(model, system, target, shifts: list[float]) -> dict[str, float]:
    """Full-space RMSE [mm] between the model's final predicted clouds of the target's own
    motion from its initial frames as recorded and with the box moved by each shift [m];
    and the model's error against the target (``own_motion``)."""
    from gran_ddp.planner import initial_state

    lay = system.layout
    x0 = initial_state(model, target)
    U = np.asarray(target.reference_accels, dtype=np.float64).reshape(-1, 1)

    def final_cloud(x: np.ndarray) -> np.ndarray:
        X = system.rollout(x, U)
        z, _ = lay.unstack(X[-1])
        return np.asarray(model.pca.reconstruct(z[-1]))

    def rmse(a: np.ndarray, b: np.ndarray) -> float:
        return 1e3 * float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))

    base = final_cloud(x0)
    out = {"own_motion": rmse(base, np.asarray(target.positions))}
    z, box = lay.unstack(x0)
    for d in shifts:
        out[f"{d:+.2f}"] = rmse(final_cloud(lay.stack(z, box + np.array([d, 0.0]))), base)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, nargs="+", help="model directories")
    p.add_argument("--targets", required=True, nargs="+", help="tuning .npz files or dirs")
    p.add_argument("--shifts", type=float, nargs="+", default=[-0.2, -0.1, 0.1, 0.2])
    p.add_argument("--sim-shift", type=float, default=0.2,
                   help="box start shift of the plant check [m] (0: skip it)")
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
    t0 = time.perf_counter()
    doc: dict = {"shifts": a.shifts, "models": {}}
    if a.sim_shift:
        sim = {t.name: simulator_shift_mm(t, a.sim_shift) for t in targets}
        doc["simulator"] = {"shift": a.sim_shift, "max_deviation_mm": sim}
        print(f"plant, box started {a.sim_shift:+.2f} m away: largest final particle "
              f"deviation {max(sim.values()):.3g} mm over {len(sim)} targets", flush=True)
    cols = ["own_motion"] + [f"{d:+.2f}" for d in a.shifts]
    for mdir in a.model:
        model = load_model(mdir)
        system = GranularSystem(model)
        per = {t.name: model_shift_mm(model, system, t, a.shifts) for t in targets}
        med = {c: float(np.median([r[c] for r in per.values()])) for c in cols}
        doc["models"][mdir] = {"model_id": model.model_id,
                               "box_position_feature": bool(
                                   model.config.box_position_feature),
                               "per_target": per, "median": med}
        print(f"model {mdir} ({model.model_id}): median over {len(per)} targets [mm]: "
              + ", ".join(f"{c} {med[c]:.2f}" for c in cols), flush=True)
        for name, r in per.items():
            print(f"  {name:20s} " + "  ".join(f"{c} {r[c]:6.2f}" for c in cols))
    doc["seconds"] = time.perf_counter() - t0
    if a.json:
        Path(a.json).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
