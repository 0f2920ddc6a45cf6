"""`ros2 run gran_ddp make_targets`: simulate targets from held-out box motions.

Presets (default): writes <out>/example1.npz (steep slope) and <out>/example2.npz (mild
slope) and a PNG of each; the committed presets live in gran_ddp/targets/ and were made with
the defaults.

Suite (--suite): the evaluation suite (14 targets of several motion families over the
design's box widths, plus example1/example2) and the separate tuning set (13 targets) of
gran_ddp.target_suite, written to <out>/eval/*.npz, <out>/tuning/*.npz and the manifest
<out>/suite.json (motion, config, seed and simulator version of every target), e.g.

    make_targets --suite --out targets/suite             # all 29 targets
    make_targets --suite --split replicates --out targets/replicates   # 26 tuning replicates
    make_targets --suite --split oscillations --out targets/oscillations   # 15 scenes
    make_targets --suite --out /tmp/t --split tuning --only tune_osc --n-particles 200
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gran_ddp.target_suite import SUITE_SPLITS
from gran_ddp.targets import PRESET_DIR, PRESETS, make_target, preset_motion

DESCRIPTIONS = {"example1": "steep slope: slow push to +x, hard stop",
                "example2": "mild slope: slow push to +x, soft stop"}


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    parser = argparse.ArgumentParser(prog="make_targets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(PRESET_DIR), help="output directory")
    parser.add_argument("--material", default="ngf", choices=["ngf", "dp"])
    parser.add_argument("--n-particles", type=int, default=1000)
    parser.add_argument("--box-width", type=float, default=0.40, help="[m]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the presets")
    parser.add_argument("--only", nargs="+", metavar="NAME",
                        help="make only these targets (preset names, or suite names with "
                             "--suite)")
    parser.add_argument("--suite", action="store_true",
                        help="make the evaluation suite and tuning set instead of the presets")
    parser.add_argument("--split", default="all",
                        choices=list(SUITE_SPLITS),
                        help="with --suite: which targets (replicates: the tuning motions "
                             "in two other widths and seeds each, to <out>/tuning_replicates; "
                             "replicates_more: replicates 3 and 4, the same folder; "
                             "oscillations: 5 more oscillation tuning motions to <out>/tuning "
                             "with replicates 1 and 2 to <out>/tuning_replicates, for a root "
                             "of their own; none of these is part of all)")
    parser.add_argument("--batch-size", type=int, default=8,
                        help="with --suite: episodes simulated together")
    args = parser.parse_args(argv)
    from gran_sim.config import SimConfig
    cfg = SimConfig().replace(material=args.material).with_overrides(
        scene={"n_particles": args.n_particles, "box_width": args.box_width})
    out = Path(args.out)
    if args.suite:
        return _suite(args, cfg, out)
    bad = sorted(set(args.only or ()) - set(PRESETS))
    if bad:
        parser.error(f"--only {bad}: the presets are {list(PRESETS)} (suite targets need "
                     "--suite)")
    out.mkdir(parents=True, exist_ok=True)
    for name in args.only or PRESETS:
        acc = preset_motion(name, cfg.controlled_steps, cfg.solver.frame_dt)
        tgt = make_target(name, acc, cfg, seed=args.seed, width=args.box_width,
                          description=DESCRIPTIONS[name])
        path = tgt.save(out / f"{name}.npz")
        _plot(tgt, out / f"{name}.png")
        print(f"{name}: {path} ({tgt.num_particles} particles, final box "
              f"{tgt.meta['final_box']})")
    return 0


def _suite(args: argparse.Namespace, cfg: object, out: Path) -> int:
    from gran_ddp.target_suite import suite_specs, write_suite
    from gran_ddp.targets import TargetError

    try:
        specs = suite_specs(args.split, args.only)
        command = "make_targets " + " ".join(sys.argv[1:] if len(sys.argv) > 1 else [])
        manifest = write_suite(out, cfg, specs, batch_size=args.batch_size, command=command,
                               progress=lambda d, t: print(f"  simulated {d}/{t}",
                                                           flush=True))
    except TargetError as err:
        print(f"make_targets: {err}", file=sys.stderr)
        return 2
    for e in manifest["targets"]:
        print(f"{e['split']:6s} {e['name']:18s} width {e['width']:.2f} m  seed {e['seed']}  "
              f"final box {e['final_box'][0]:.3f} m")
    print(f"manifest: {out / 'suite.json'} (simulator {manifest['simulator']['sim_version']})")
    return 0


def _plot(tgt, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.scatter(tgt.initial_positions[0, :, 0], tgt.initial_positions[0, :, 1], s=2,
               c="0.7", label="initial")
    ax.scatter(tgt.positions[:, 0], tgt.positions[:, 1], s=2, c="tab:purple", label="target")
    w = tgt.box_width / 2
    ax.plot([-w, -w, w, w], [0.25, 0, 0, 0.25], "k-", lw=1)
    ax.set_aspect("equal")
    ax.set_title(f"{tgt.name}: {tgt.meta.get('description', '')}", fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
