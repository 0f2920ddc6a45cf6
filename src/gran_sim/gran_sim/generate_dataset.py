"""`ros2 run gran_sim generate_dataset`: simulate a design of scripted episodes into bags.

Examples:
  ros2 run gran_sim generate_dataset --out data/default              # the paper's 324
  ros2 run gran_sim generate_dataset --out data/small --design small --workers 2
  ros2 run gran_sim generate_dataset --out data/x --set scene.n_particles=500
  ros2 run gran_sim generate_dataset --out data/small --design small --engine ray --workers 2
  ros2 run gran_sim generate_dataset --out /shared/data --engine ray --address HEAD_IP:6379

--engine ray without --address starts a private Ray instance on 127.0.0.1 with --workers CPUs;
with --address the jobs go to that cluster (--out must then be a directory every node sees,
e.g. NFS). Any engine writes the same bags bit for bit (docs/SCALE_OUT.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gran_common.bagio import BagError
from gran_common.engine import EngineError, add_engine_arguments, engine_from_args

from .config import SimConfig
from .design import DESIGNS, get_design


def parse_overrides(items: list[str]) -> dict[str, dict]:
    """["scene.n_particles=500", ...] -> {"scene": {"n_particles": 500}} (values as JSON)."""
    sections: dict[str, dict] = {}
    for item in items:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. "
                             "scene.n_particles=500")
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        sections.setdefault(section, {})[name] = parsed
    return sections


def build_config(material: str, overrides: list[str]) -> SimConfig:
    cfg = SimConfig().replace(material=material)
    sections = parse_overrides(overrides)
    top = sections.pop("sim", {})
    if top:
        cfg = cfg.replace(**top)
    return cfg.with_overrides(**sections) if sections else cfg


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    parser = argparse.ArgumentParser(prog="generate_dataset", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="dataset directory (created/resumed)")
    parser.add_argument("--design", default="default", choices=sorted(DESIGNS),
                        help="episode design: default (324, the paper's), medium (48), small "
                             "(8), planner (96 planner-like), augmented (default + planner), "
                             "planner_more (192 further planner-like), augmented_plus "
                             "(augmented + planner_more), target_motions (144 random "
                             "motions of the target families), augmented_targets (augmented "
                             "+ target_motions)")
    parser.add_argument("--material", default="ngf", choices=["ngf", "dp"])
    add_engine_arguments(parser, workers_help="local worker processes, or the CPUs of the "
                         "private Ray instance (--engine ray without --address)")
    parser.add_argument("--batch-size", type=int, default=8,
                        help="episodes advanced together in one simulator (kernel launch)")
    parser.add_argument("--arch", default="cpu", help="taichi backend (cpu default, cuda...)")
    parser.add_argument("--limit", type=int, default=0, help="only the first N episodes")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value, e.g. scene.n_particles=500")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    from .dataset import generate
    if args.batch_size < 1 or args.limit < 0:
        parser.error(f"--batch-size ({args.batch_size}) must be >= 1 and --limit "
                     f"({args.limit}) >= 0")
    if getattr(args, "workers", 1) is not None and getattr(args, "workers", 1) < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        parser.error(f"--out {args.out} is a file, not a dataset directory")
    try:
        cfg = build_config(args.material, args.set)
        specs = get_design(args.design)
        if args.limit:
            specs = specs[:args.limit]
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    manifest = Path(args.out) / "manifest.json"
    if args.limit and manifest.is_file():  # never shrink an existing dataset's manifest
        try:
            known = int(json.loads(manifest.read_text()).get("num_episodes", 0))
        except (OSError, ValueError, AttributeError):
            known = 0
        if known > len(specs):
            parser.error(f"{manifest} lists {known} episodes; --limit {args.limit} would "
                         "shrink it: drop --limit to resume, or use another --out")
    bar = tqdm(total=len(specs), unit="ep", disable=args.no_progress, desc="episodes")

    def progress(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    try:
        engine = engine_from_args(args)
    except (ValueError, EngineError) as err:
        parser.error(str(err))
    try:
        summary = generate(args.out, specs, cfg, args.design, workers=args.workers,
                           batch_size=args.batch_size, arch=args.arch, progress=progress,
                           command=" ".join(["generate_dataset", *(argv or sys.argv[1:])]),
                           engine=engine)
    except KeyboardInterrupt:
        bar.close()
        print("interrupted: finished episodes are kept; run again to resume", file=sys.stderr)
        return 130
    except (BagError, OSError) as err:  # e.g. an episode directory it did not write
        bar.close()
        print(f"generate_dataset: {err}", file=sys.stderr)
        return 2
    finally:
        engine.close()
    bar.close()
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
