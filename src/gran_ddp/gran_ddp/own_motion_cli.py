"""`ros2 run gran_ddp own_motion --model M --targets DIR [...] --out FILE.json`: the learned
model's prediction of every target's own motion against the target (gran_ddp.own_motion).

Prints a line per target (mm) and the median; writes the JSON document that
`ros2 run gran_eval results --own-motion FILE.json` adds to the results tables. Exit status 0
done, 2 bad input.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    p = argparse.ArgumentParser(prog="own_motion", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--targets", required=True, nargs="+",
                   help="target .npz files or directories (a suite root: its eval/)")
    p.add_argument("--out", default=None, help="JSON file to write")
    p.add_argument("--trajectory", type=int, default=0, metavar="EVERY",
                   help="also re-simulate each motion and print the model's error against the "
                        "simulator every EVERY frames (0: no)")
    p.add_argument("--at-rest", type=float, default=0.0, metavar="SECONDS",
                   help="also hold each target cloud at rest (zero velocity, box at rest) and "
                        "print how far the model moves it in SECONDS of zero command "
                        "(gran_ddp.own_motion.rest_creep; physical answer ~0; 0: no)")
    args = p.parse_args(argv)
    if not (args.at_rest >= 0):
        p.error(f"--at-rest must be >= 0 s, got {args.at_rest}")

    import numpy as np

    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.own_motion import own_motion_errors, own_motion_trajectory, rest_creep
    from gran_ddp.targets import TargetError, expand_target_items, load_target
    from gran_model.model_io import ModelLoadError, load_model

    try:
        model = load_model(args.model)
        files = expand_target_items(args.targets, presets=False, suite_split="eval")
        if not files:
            raise TargetError(f"no target files in {args.targets}")
        targets = [load_target(f) for f in files]
        system = GranularSystem(model)
        doc = own_motion_errors(model, targets, system)
        if args.at_rest > 0:
            for t in targets:
                doc["targets"][t.name]["rest_creep"] = rest_creep(model, t, args.at_rest,
                                                                  system)
                doc["targets"][t.name]["rest_seconds"] = args.at_rest
    except (ModelLoadError, TargetError, OSError) as err:
        print(f"own_motion: {err}", file=sys.stderr)
        return 2
    rows = doc["targets"]
    for name, r in rows.items():
        print(f"{name:20s} model vs target {1e3 * r['model_vs_target']:7.2f} mm   "
              f"vs floor {1e3 * r['model_vs_floor']:7.2f} mm"
              + (f"   at rest {1e3 * r['rest_creep']:6.2f} mm in {args.at_rest:g} s"
                 if "rest_creep" in r else ""))
    if args.trajectory > 0:
        for t in targets:
            try:
                tr = own_motion_trajectory(model, t, system)
            except TargetError as err:
                print(f"own_motion: {err}", file=sys.stderr)
                return 2
            ks = range(0, len(tr["model_vs_sim"]), args.trajectory)
            print(f"{t.name}: frame k of the motion / model vs simulator [mm] / PCA floor [mm]"
                  " / command u_k [m/s^2]")
            for label, vals, fmt in (("k", list(ks), "{:6d}"),
                                     ("model", [1e3 * tr["model_vs_sim"][k] for k in ks],
                                      "{:6.1f}"),
                                     ("floor", [1e3 * tr["floor"][k] for k in ks], "{:6.1f}"),
                                     ("u", [tr["accel"][k] if k < len(tr["accel"]) else 0.0
                                            for k in ks], "{:6.1f}")):
                print(f"  {label:6s}" + "".join(fmt.format(v) for v in vals))
    med = float(np.median([r["model_vs_target"] for r in rows.values()]))
    print(f"median model vs target over {len(rows)} targets: {1e3 * med:.2f} mm")
    if args.at_rest > 0:
        creep = float(np.median([r["rest_creep"] for r in rows.values()]))
        print(f"median at rest over {len(rows)} targets: {1e3 * creep:.2f} mm in "
              f"{args.at_rest:g} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
