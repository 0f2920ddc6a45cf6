"""Dataset generation: a design of scripted episodes -> one rosbag2 (MCAP) bag per episode
plus `manifest.json` (layout in docs/ARCHITECTURE.md, "Dataset on disk").

Resumable: an episode whose bag is complete is kept and skipped; half-written bags never
look complete (gran_common.bagio.write_episode writes to a hidden staging directory and
renames). Several workers each run batches of episodes in one Simulator (one kernel
launch advances the whole batch); the workers come from a gran_common.engine TaskEngine: a
local process pool (default) or Ray (a private local instance or a cluster). The batches
(jobs) are cut from the pending episodes in design order whatever the engine, and the
simulator is deterministic, so every engine writes the same bags bit for bit. A job is
idempotent: one run again after its worker died (Ray retries it) rewrites nothing that an
earlier attempt finished.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gran_common.bagio import BagError, EpisodeData, is_complete, write_episode
from gran_common.engine import LocalEngine, TaskEngine
from gran_common.files import write_json_atomic

from .config import SimConfig
from .design import EpisodeSpec
from .version import is_compatible, simulator_version

MANIFEST_VERSION = 1


@dataclass(frozen=True)
class GenerationJob:
    """Everything a worker needs: output dir, config (as dict), specs, arch, threads."""

    out: str
    config: dict
    specs: tuple[EpisodeSpec, ...]
    arch: str
    threads: int | None


def episode_dir(out: Path, episode_id: str) -> Path:
    return out / "episodes" / episode_id


def pending(out: Path, specs: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
    """Specs whose bag is not complete yet (stale staging directories are removed; raises
    BagError for an incomplete directory this generator did not write)."""
    todo = []
    for s in specs:
        d = episode_dir(out, s.episode_id)
        stage = d.with_name("." + d.name + ".partial")
        if stage.exists():
            shutil.rmtree(stage)
        if d.exists() and not is_complete(d):
            # episodes are written to the staging directory and renamed when complete, so an
            # incomplete directory here was not written by this generator: never delete it
            raise BagError(f"{d} exists but is not a complete episode bag (not written by "
                           "generate_dataset); move it away or choose another --out")
        if not d.exists():
            todo.append(s)
    return todo


def _run_job(job: GenerationJob) -> list[str]:
    """Simulate and write the episodes of one job (runs in a worker process); returns their ids.

    Idempotent: an episode already complete on disk (an earlier attempt of this job wrote
    it before its worker died) is kept as it is, and the same batch is simulated again so
    the other episodes are the same bits as in an uninterrupted run.
    """
    from .episodes import run_episodes
    from .ti_backend import ensure_taichi
    cfg = SimConfig.from_dict(job.config)
    ensure_taichi(job.arch, job.threads)
    steps = cfg.num_frames - 1
    accels = np.stack([s.accels(steps, cfg.settle_frames, cfg.solver.frame_dt)
                       for s in job.specs])
    eps = run_episodes(cfg, accels, [s.seed for s in job.specs],
                       widths=[s.width for s in job.specs], arch=job.arch,
                       batch_size=len(job.specs))
    done = []
    for spec, ep in zip(job.specs, eps):
        info = dict(episode_id=spec.episode_id, material=cfg.material,
                    settle_frames=cfg.settle_frames, frame_dt=cfg.solver.frame_dt,
                    box_width=spec.width, box_height=cfg.scene.wall_height,
                    frequency=spec.frequency, amplitude=spec.amplitude, seed=spec.seed,
                    config=cfg.to_dict())
        path = episode_dir(Path(job.out), spec.episode_id)
        if not is_complete(path):
            try:
                write_episode(path, EpisodeData(positions=ep.positions, box_pos=ep.box_pos,
                                                box_vel=ep.box_vel, accel=ep.accel,
                                                walls=ep.walls, info=info))
            except (BagError, OSError):
                if not is_complete(path):  # not a concurrent attempt that finished first
                    raise
        done.append(spec.episode_id)
    return done


def config_hash(cfg: SimConfig) -> str:
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def write_manifest(out: Path, design: str, cfg: SimConfig, specs: Sequence[EpisodeSpec],
                   command: str, extra: dict | None = None) -> Path:
    """Write (atomically) DIR/manifest.json describing the design and each episode's status."""
    episodes = []
    for s in specs:
        d = episode_dir(out, s.episode_id)
        episodes.append({**s.to_dict(), "path": str(d.relative_to(out)),
                         "status": "done" if is_complete(d) else "pending"})
    manifest = {"format_version": MANIFEST_VERSION, "design": design,
                "num_episodes": len(specs),
                "num_done": sum(e["status"] == "done" for e in episodes),
                "num_particles": cfg.scene.n_particles, "num_frames": cfg.num_frames,
                "settle_frames": cfg.settle_frames, "frame_dt": cfg.solver.frame_dt,
                "material": cfg.material, "config": cfg.to_dict(),
                "config_hash": config_hash(cfg), "sim_version": simulator_version(),
                "command": command,
                "topics": {"cloud": "/gran/cloud", "box_state": "/gran/box_state",
                           "box_command": "/gran/box_command",
                           "episode_info": "/gran/episode_info", "walls": "/gran/walls"},
                "episodes": episodes, **(extra or {})}
    return write_json_atomic(out / "manifest.json", manifest)


def check_compatible(out: Path, cfg: SimConfig, design: str) -> None:
    """Refuse to resume into a directory made with another configuration or design."""
    path = out / "manifest.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    if old.get("config_hash") != config_hash(cfg) or old.get("design") != design:
        raise ValueError(f"{out} holds a dataset of design {old.get('design')!r} with config "
                         f"hash {old.get('config_hash')}; this run is design {design!r} with "
                         f"hash {config_hash(cfg)}. Use another --out or the same settings.")
    if not is_compatible(old.get("sim_version")):
        raise ValueError(f"{out} holds a dataset of simulator {old.get('sim_version')!r}; this "
                         f"simulator is {simulator_version()!r}. Use another --out.")


def generate(out: str | Path, specs: Sequence[EpisodeSpec], cfg: SimConfig, design: str,
             workers: int = 1, batch_size: int = 8, arch: str = "cpu",
             progress: Callable[[int, int], None] | None = None,
             command: str | None = None, engine: TaskEngine | None = None) -> dict[str, Any]:
    """Generate every pending episode of `specs` into `out`; return a summary dict.

    workers: processes of the default local engine (each runs batches of `batch_size`
    episodes per Simulator); engine: the TaskEngine that runs the jobs instead (its
    parallelism sets the Taichi CPU threads of each job); progress(done, total) is called
    as episodes finish (done counts skipped ones too). The manifest is rewritten atomically
    after each finished job, from what is complete on disk.
    """
    if workers < 1 or batch_size < 1:
        raise ValueError(f"workers = {workers} and batch_size = {batch_size} must be >= 1")
    out = Path(out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    check_compatible(out, cfg, design)
    cmd = command or " ".join(sys.argv)
    ids = [s.episode_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids of the design are not unique")
    todo = pending(out, specs)
    write_manifest(out, design, cfg, specs, cmd)
    total, done = len(specs), len(specs) - len(todo)
    if progress:
        progress(done, total)
    t0 = time.monotonic()
    eng = engine if engine is not None else LocalEngine(workers)
    if eng.name == "local":
        par = eng.parallelism
        threads = None if par == 1 else max(1, (os.cpu_count() or 1) // par)
    else:  # a Ray task reserves task_cpus CPUs of its node
        threads = max(1, int(getattr(eng, "task_cpus", 1)))
    jobs = [GenerationJob(str(out), cfg.to_dict(), tuple(todo[i:i + batch_size]), arch, threads)
            for i in range(0, len(todo), batch_size)]
    try:
        for _, finished in eng.map_unordered(_run_job, jobs):
            done += len(finished)
            write_manifest(out, design, cfg, specs, cmd)
            if progress:
                progress(done, total)
    finally:
        if engine is None:
            eng.close()
    elapsed = time.monotonic() - t0
    write_manifest(out, design, cfg, specs, cmd,
                   extra={"last_run_seconds": round(elapsed, 2),
                          "last_run_episodes": len(todo)})
    return {"out": str(out), "total": total, "generated": len(todo),
            "skipped": total - len(todo), "seconds": elapsed}
