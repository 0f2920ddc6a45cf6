"""Target shapes for the planner: files, presets, and their projection into the subspace.

A target is a sand shape the simulator itself produced from a held-out box motion (so it is
reachable), stored as an .npz with:

  positions          [n, 2]        target particle positions A (box frame, m)
  initial_positions  [C+1, n, 2]   frames 0..C of the episode it starts from (m)
  initial_box        [C+1, 2]      box bottom centre of those frames (world, m)
  initial_box_vel    [C+1, 2]      box velocity of those frames (m/s); optional, absent means
                                   at rest (the settling frames of every episode are)
  reference_accels   [N]           the held-out commands of steps C..C+N-1 (m/s^2)
  box_width          []            inner box width (m)
  meta_json          []            JSON: name, description, seed, material, SimConfig dict
                                   ("config"), simulator version ("simulator"), final box
                                   position and velocity; suite targets also "split" and
                                   "motion" (family, direction, parameters; see
                                   gran_ddp.target_suite)

Every array is plain numeric or a 0-d unicode string: files load with allow_pickle=False.

User targets need only `positions` (and then plan from the preset's initial frames or a
measured state); the particle count must match the model's PCA.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PRESET_DIR = Path(__file__).resolve().parent / "targets"
PRESETS = ("example1", "example2")


MAX_TARGET_COORD = 100.0  # [m] bound on target coordinates (the box is well under 1 m wide)


class TargetError(ValueError):
    """A target that cannot be used (the message says why)."""


def expand_target_items(items, presets: bool = True, suite_split: str | None = None,
                        what: str = "--targets") -> list[str]:
    """The one reading of a target list (suite, target_baselines, on-policy loop).

    Each item is a directory (its ``*.npz``, sorted; with ``suite_split`` a suite root, i.e.
    one holding ``suite.json``, stands for its ``suite_split``/ folder), a ``.npz`` file, or
    (``presets``) a preset name. Returns the targets as strings, in order. TargetError names
    the bad item and what is allowed: a directory without targets, a missing file, a preset
    where presets are not allowed, a target named twice.
    """
    out: list[str] = []
    for item in items:
        name, p = str(item), Path(item)
        if p.is_dir():
            d = p
            if suite_split and (p / "suite.json").is_file() and (p / suite_split).is_dir():
                d = p / suite_split
            found = sorted(str(f) for f in d.glob("*.npz"))
            if not found:
                raise TargetError(f"{what} {name}: the directory holds no .npz target")
            out += found
        elif name in PRESETS:
            if not presets:
                raise TargetError(f"{what} {name!r} is a preset; only target files and "
                                  "directories are allowed here")
            out.append(name)
        elif p.is_file():
            out.append(name)
        else:
            allowed = "a directory, a .npz file" + (f" or a preset ({', '.join(PRESETS)})"
                                                    if presets else "")
            raise TargetError(f"{what} {name!r}: not {allowed}")
    if len(set(out)) != len(out):
        raise TargetError(f"{what} names a target twice: {out}")
    return out


@dataclass
class Target:
    name: str
    positions: np.ndarray
    initial_positions: np.ndarray | None = None
    initial_box: np.ndarray | None = None
    initial_box_vel: np.ndarray | None = None
    reference_accels: np.ndarray | None = None
    box_width: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def num_particles(self) -> int:
        return int(self.positions.shape[0])

    def initial_box_coordinates(self, dt: float) -> np.ndarray:
        """Box coordinates [C+1, 2] (gran_model.stacked_state.box_coordinate) of the initial
        frames from ``initial_box`` and ``initial_box_vel`` (zero when absent); dt [s]."""
        from gran_model.stacked_state import box_coordinate

        if self.initial_box is None:
            raise TargetError(f"target {self.name!r} has no initial frames")
        vel = np.zeros_like(self.initial_box) if self.initial_box_vel is None else \
            self.initial_box_vel
        return box_coordinate(self.initial_box, vel, dt)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        arrays = {"positions": self.positions, "box_width": np.float64(self.box_width),
                  "meta_json": np.array(json.dumps({"name": self.name, **self.meta}))}
        for key in ("initial_positions", "initial_box", "initial_box_vel",
                    "reference_accels"):
            if getattr(self, key) is not None:
                arrays[key] = np.asarray(getattr(self, key), dtype=np.float64)
        np.savez_compressed(path, **arrays)
        return path

    def check(self, num_particles: int, max_abs: float = MAX_TARGET_COORD) -> None:
        """Raise TargetError unless the target fits a model with `num_particles` and every
        position lies within +-`max_abs` m (an absurd target is refused, not planned)."""
        if self.num_particles != num_particles:
            raise TargetError(f"target {self.name!r} has {self.num_particles} particles; the "
                              f"model's PCA needs {num_particles}")
        for key in ("positions", "initial_positions", "initial_box"):
            a = getattr(self, key)
            if a is not None and a.size and float(np.max(np.abs(a))) > max_abs:
                raise TargetError(f"target {self.name!r}: {key} reach "
                                  f"{float(np.max(np.abs(a))):.3g} m; allowed +-{max_abs:g} m")


def load_target(spec: str | Path) -> Target:
    """Load a preset by name ("example1", "example2") or a target .npz file."""
    spec = str(spec)
    path = PRESET_DIR / f"{spec}.npz" if spec in PRESETS else Path(spec)
    if not path.is_file():
        raise TargetError(f"target {spec!r} is neither a preset {list(PRESETS)} nor an "
                          "existing .npz file")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # empty, garbage
        raise TargetError(f"target file {path} cannot be read: {err}") from err
    if "positions" not in data:
        raise TargetError(f"target file {path} has no 'positions' array")
    pos = np.asarray(data["positions"], dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2 or not np.all(np.isfinite(pos)):
        raise TargetError(f"target positions must be finite [n, 2], got {pos.shape}")
    meta = json.loads(str(data["meta_json"])) if "meta_json" in data else {}
    ip = data.get("initial_positions")
    ib = data.get("initial_box")
    if ip is not None and (ip.ndim != 3 or ip.shape[1:] != pos.shape or ib is None
                           or ib.shape != (ip.shape[0], 2)):
        raise TargetError(f"target {path}: initial_positions {ip.shape} / initial_box "
                          f"{None if ib is None else ib.shape} do not match positions "
                          f"{pos.shape}")
    ibv = data.get("initial_box_vel")
    if ibv is not None and (ib is None or ibv.shape != ib.shape):
        raise TargetError(f"target {path}: initial_box_vel {ibv.shape} does not match "
                          f"initial_box {None if ib is None else ib.shape}")
    return Target(name=meta.pop("name", path.stem), positions=pos, initial_positions=ip,
                  initial_box=ib, initial_box_vel=ibv,
                  reference_accels=data.get("reference_accels"),
                  box_width=float(data.get("box_width", 0.0)), meta=meta)


def preset_motion(name: str, steps: int, dt: float) -> np.ndarray:
    """Held-out box accelerations [steps] (m/s^2) of a preset (commands of the controlled
    steps). Both are a slow push to +x followed by a stop that leaves the box at rest; neither
    is a sinusoid of the training design. `dt` is accepted for the signature's sake: the
    profiles are defined in frames.

    example1 (steep slope): +1.2 m/s^2 for 30 frames, then a hard stop, -9 m/s^2 for 4
      frames: the sand is thrown against the right wall and stays piled there.
    example2 (mild slope): +0.9 m/s^2 for 30 frames, then a soft stop, -3 m/s^2 for 9 frames.
    """
    profiles = {"example1": (1.2, 30, -9.0, 4), "example2": (0.9, 30, -3.0, 9)}
    if name not in profiles:
        raise TargetError(f"no preset motion {name!r}: choose one of {list(PRESETS)}")
    a1, n1, a2, n2 = profiles[name]
    if n1 + n2 > steps:
        raise TargetError(f"preset {name} needs {n1 + n2} steps, got {steps}")
    acc = np.zeros(steps)
    acc[:n1], acc[n1:n1 + n2] = a1, a2
    return acc


def episode_accels(accels: np.ndarray, settle_frames: int) -> np.ndarray:
    """Commands [settle_frames - 1 + N] [m/s^2] of a target's episode: zero over the
    settling steps, then the controlled steps ``accels`` [N] (the layout every target's
    simulation uses: make_target, the suite, the baselines, gran_ddp.own_motion)."""
    return np.concatenate([np.zeros(int(settle_frames) - 1),
                           np.asarray(accels, dtype=np.float64).reshape(-1)])


def recorded_config(target: Target) -> object:
    """The gran_sim SimConfig the target file records (``meta.config``); TargetError when it
    records none or the simulator refuses it (gran_sim imported lazily)."""
    from gran_sim.config import ConfigError, SimConfig

    cfg = target.meta.get("config")
    if not isinstance(cfg, dict):
        raise TargetError(f"target {target.name!r} records no simulator config (meta.config)"
                          ": it cannot be re-simulated")
    try:
        return SimConfig.from_dict(cfg)
    except ConfigError as err:
        raise TargetError(f"target {target.name!r}: recorded config refused: {err}") from err


def make_target(name: str, accels: np.ndarray, cfg: object, seed: int = 0,
                width: float | None = None, description: str = "") -> Target:
    """Simulate one episode with `accels` (controlled steps) and return its final frame as a
    target (gran_sim is imported lazily: only target generation needs the simulator)."""
    from gran_ddp.target_suite import simulator_version
    from gran_sim.episodes import run_episodes
    C1 = cfg.settle_frames
    full = episode_accels(accels, C1)
    w = cfg.scene.box_width if width is None else width
    ep = run_episodes(cfg, full[None], [seed], widths=[w], batch_size=1)[0]
    return Target(name=name, positions=ep.positions[-1], initial_positions=ep.positions[:C1],
                  initial_box=ep.box_pos[:C1], initial_box_vel=ep.box_vel[:C1],
                  reference_accels=np.asarray(accels, float), box_width=float(w),
                  meta={"description": description, "seed": seed, "material": cfg.material,
                        "config": cfg.to_dict(), "simulator": simulator_version(),
                        "final_box": ep.box_pos[-1].tolist(),
                        "final_box_vel": ep.box_vel[-1].tolist()})
