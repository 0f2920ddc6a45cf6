"""Episodes -> reduced episodes -> training windows; dataset loading and episode split.

An *episode* is any object with the attributes of ``gran_common.bagio.EpisodeData``
(docs/ARCHITECTURE.md): positions [F, n, 2] (box frame, m), box_pos [F, 2] (world, m),
box_vel [F, 2] (m/s), accel [F-1] (command of step k, m/s^2), walls [n_w, 2] (box frame),
info (dict, may hold "episode_id", "frame_dt", "settle_frames", ...).

A training *window* for the prediction of frame t uses frames t-C-1 .. t-1 (C+1 frames) of
reduced coordinates and box coordinates (``p = b + T v / 2``, the stacked-state box entry
of gran_model.stacked_state, exact under the simulator's kinematics) plus the command
u = accel[t-1] of step t-1 (applied from frame t-1 to t); its label is z_t (the acceleration
label z_t - 2 z_{t-1} + z_{t-2} is formed in the model).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gran_model.pca import PCABasis
from gran_model.stacked_state import box_coordinate

FRAME_DT = 1.0 / 60.0  # [s] default frame period (docs/ARCHITECTURE.md)


@dataclass
class Episode:
    """Plain-numpy episode with the EpisodeData fields (see module docstring)."""

    positions: np.ndarray
    box_pos: np.ndarray
    box_vel: np.ndarray
    accel: np.ndarray
    walls: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def episode_id(self) -> str:
        return str(self.info.get("episode_id", ""))

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])


def as_episode(obj: Any, name: str = "episode") -> Episode:
    """Validate an EpisodeData-like object and return a float64 Episode.

    Raises:
        ValueError: naming the field whose shape or values are wrong.
    """
    try:
        pos = np.asarray(obj.positions, dtype=np.float64)
        box = np.asarray(obj.box_pos, dtype=np.float64)
        vel = np.asarray(getattr(obj, "box_vel", np.zeros_like(box)), dtype=np.float64)
        acc = np.asarray(obj.accel, dtype=np.float64).reshape(-1)
        walls = np.asarray(obj.walls, dtype=np.float64)
    except AttributeError as exc:
        raise ValueError(f"{name} lacks a field of EpisodeData: {exc}") from exc
    info = dict(getattr(obj, "info", {}) or {})
    if pos.ndim != 3 or pos.shape[2] != 2:
        raise ValueError(f"{name}.positions must be [F, n, 2], got {pos.shape}")
    F = pos.shape[0]
    if box.shape != (F, 2):
        raise ValueError(f"{name}.box_pos must be [F={F}, 2], got {box.shape}")
    if vel.shape != (F, 2):
        raise ValueError(f"{name}.box_vel must be [F={F}, 2], got {vel.shape}")
    if acc.shape != (F - 1,):
        raise ValueError(f"{name}.accel must be [F-1={F - 1}], got {acc.shape}")
    if walls.ndim != 2 or walls.shape[1] != 2 or walls.shape[0] < 1:
        raise ValueError(f"{name}.walls must be [n_w >= 1, 2], got {walls.shape}")
    for key, arr in (("positions", pos), ("box_pos", box), ("accel", acc), ("walls", walls)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}.{key} contains NaN or infinite values")
    return Episode(pos, box, vel, acc, walls, info)


WALL_SAMPLING = ("contour", "fps")


def subsample_walls(walls: np.ndarray, count: int, method: str = "contour") -> np.ndarray:
    """Pick `count` of the wall particles as the rigid box nodes (deterministic).

    Methods:
        "contour": order the particles along the open box's U-shaped contour (left wall top
            -> floor -> right wall top, by the angle seen from the top centre of the box,
            measured from the downward vertical) and take `count` evenly spaced ones,
            both top ends included. Symmetric for a symmetric box, and the picked positions
            move continuously with the box width.
        "fps": farthest-point sampling from the lowest-left particle.

    Args:
        walls: [n_w, 2] wall particles (box frame, m).
        count: number to keep (all are kept, in order, if count >= n_w).
        method: one of WALL_SAMPLING.

    Returns:
        [count, 2] (or [n_w, 2]) box particles.
    """
    walls = np.asarray(walls, dtype=np.float64)
    if count < 1:
        raise ValueError(f"box particle count must be >= 1, got {count}")
    if method not in WALL_SAMPLING:
        raise ValueError(f"wall sampling must be one of {WALL_SAMPLING}, got {method!r}")
    if count >= walls.shape[0]:
        return walls.copy()
    if method == "contour":
        top = np.array([0.5 * (walls[:, 0].min() + walls[:, 0].max()), walls[:, 1].max()])
        rel = walls - top
        theta = np.arctan2(rel[:, 0], -rel[:, 1])  # -pi/2 left top .. 0 floor .. pi/2 right
        order = np.lexsort((walls[:, 1], walls[:, 0], theta))
        pick = np.round(np.linspace(0, walls.shape[0] - 1, count)).astype(int)
        return walls[order[pick]]
    start = int(np.lexsort((walls[:, 0], walls[:, 1]))[0])
    chosen = [start]
    dist = np.sum((walls - walls[start]) ** 2, axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.sum((walls - walls[nxt]) ** 2, axis=1))
    return walls[np.sort(np.asarray(chosen))]


@dataclass
class ReducedEpisode:
    """An episode projected into the PCA subspace.

    Attributes:
        z: [F, m, 2] reduced coordinates (box frame, m).
        box: [F, 2] box coordinate p = b + (T/2) v of the box bottom centre (world, m; see
            gran_model.stacked_state.box_coordinate).
        accel: [F-1] command of step k (m/s^2).
        box_particles: [n_b, 2] subsampled wall particles (box frame, m).
        positions: [F, n, 2] full-space particles (kept for full-space errors) or None.
        episode_id: name of the episode.
    """

    z: np.ndarray
    box: np.ndarray
    accel: np.ndarray
    box_particles: np.ndarray
    positions: np.ndarray | None
    episode_id: str

    @property
    def num_frames(self) -> int:
        return int(self.z.shape[0])


def reduce_episode(
    episode: Any, pca: PCABasis, num_box_particles: int, keep_positions: bool = True,
    wall_sampling: str = "contour",
) -> ReducedEpisode:
    """Project an episode with the PCA basis, convert its box positions and velocities to box
    coordinates (needs ``info["frame_dt"]``) and subsample its walls (subsample_walls)."""
    ep = as_episode(episode)
    if ep.positions.shape[1] != pca.num_particles:
        raise ValueError(
            f"episode {ep.episode_id!r} has {ep.positions.shape[1]} particles, the PCA basis "
            f"{pca.num_particles}"
        )
    dt = ep.info.get("frame_dt")
    if dt is None or not float(dt) > 0:
        raise ValueError(f"episode {ep.episode_id!r} needs info['frame_dt'] > 0 s for its box "
                         f"coordinates, got {dt!r}")
    return ReducedEpisode(
        z=pca.project(ep.positions),
        box=box_coordinate(ep.box_pos, ep.box_vel, float(dt)),
        accel=ep.accel.copy(),
        box_particles=subsample_walls(ep.walls, num_box_particles, wall_sampling),
        positions=ep.positions if keep_positions else None,
        episode_id=ep.episode_id,
    )


@dataclass
class Windows:
    """Stacked training windows (numpy, float64).

    Attributes:
        z_hist: [S, C+1, m, 2] reduced coordinates of frames t-C-1 .. t-1.
        box_hist: [S, C+1, 2] box coordinates of the same frames.
        u: [S] command of step t-1 (m/s^2).
        z_next: [S, m, 2] reduced coordinates of frame t (the label).
        episode: [S] index of the window's episode in the list it was built from.
        frame: [S] t, the predicted frame.
    """

    z_hist: np.ndarray
    box_hist: np.ndarray
    u: np.ndarray
    z_next: np.ndarray
    episode: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return int(self.u.shape[0])


def make_windows(episodes: Sequence[ReducedEpisode], history: int) -> Windows:
    """All windows (every predicted frame t = C+1 .. F-1) of the given reduced episodes."""
    C = int(history)
    if C < 2:
        raise ValueError(f"history C must be >= 2 (box acceleration needs 3 frames), got {C}")
    zh, bh, us, zn, ei, fr = [], [], [], [], [], []
    for i, ep in enumerate(episodes):
        F = ep.num_frames
        if F < C + 2:
            raise ValueError(f"episode {ep.episode_id!r} has {F} frames, needs >= C+2 = {C + 2}")
        ts = np.arange(C + 1, F)
        idx = ts[:, None] + np.arange(-C - 1, 0)[None, :]
        zh.append(ep.z[idx])
        bh.append(ep.box[idx])
        us.append(ep.accel[ts - 1])
        zn.append(ep.z[ts])
        ei.append(np.full(ts.shape, i))
        fr.append(ts)
    if not zh:
        raise ValueError("make_windows needs at least one episode")
    return Windows(
        np.concatenate(zh), np.concatenate(bh), np.concatenate(us), np.concatenate(zn),
        np.concatenate(ei), np.concatenate(fr),
    )


@dataclass
class Sequences:
    """Stacked training sequences for the unrolled (multi-step) loss (numpy, float64).

    Attributes:
        z: [S, C+1+K, m, 2] reduced coordinates of frames t-C-1 .. t+K-1 (the first C+1 are
            the input history, the last K the labels of the K unrolled steps).
        box: [S, C+1+K, 2] box coordinates of the same frames (given, never predicted).
        u: [S, K] commands of steps t-1 .. t+K-2 (m/s^2).
        episode: [S] index of the sequence's episode in the list it was built from.
        frame: [S] t, the first predicted frame.
    """

    z: np.ndarray
    box: np.ndarray
    u: np.ndarray
    episode: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return int(self.u.shape[0])


def make_sequences(episodes: Sequence[ReducedEpisode], history: int, steps: int,
                   stride: int = 1) -> Sequences:
    """Sequences of `steps` consecutive predicted frames, first frames t = C+1, C+1+stride,
    ... while t + steps - 1 <= F - 1 (an episode shorter than C+1+steps gives none)."""
    C, K = int(history), int(steps)
    if C < 2:
        raise ValueError(f"history C must be >= 2 (box acceleration needs 3 frames), got {C}")
    if K < 1 or stride < 1:
        raise ValueError(f"steps ({steps}) and stride ({stride}) must be >= 1")
    zs, bs, us, ei, fr = [], [], [], [], []
    for i, ep in enumerate(episodes):
        ts = np.arange(C + 1, ep.num_frames - K + 1, int(stride))
        if ts.size == 0:
            continue
        idx = ts[:, None] + np.arange(-C - 1, K)[None, :]
        zs.append(ep.z[idx])
        bs.append(ep.box[idx])
        us.append(ep.accel[ts[:, None] - 1 + np.arange(K)[None, :]])
        ei.append(np.full(ts.shape, i))
        fr.append(ts)
    if not zs:
        raise ValueError(f"make_sequences: no episode has the C+1+K = {C + 1 + K} frames a "
                         f"{K}-step sequence needs")
    return Sequences(np.concatenate(zs), np.concatenate(bs), np.concatenate(us),
                     np.concatenate(ei), np.concatenate(fr))


def split_episodes(
    ids: Sequence[str], val_fraction: float = 0.1, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Deterministic split by episode into (train indices, validation indices).

    At least one episode goes to each side when there are >= 2 episodes.
    """
    n = len(ids)
    if n < 1:
        raise ValueError("split_episodes needs at least one episode")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    # order by a hash of (seed, id): stable under reordering of the input
    keys = [hashlib.sha256(f"{seed}:{ep_id}:{i}".encode()).hexdigest() for i, ep_id in
            enumerate(ids)]
    order = sorted(range(n), key=lambda i: keys[i])
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    val = sorted(order[:n_val])
    train = sorted(order[n_val:])
    return train, val


# ---------------------------------------------------------------------------- on disk
def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_episode_npz(path: str | Path, episode: Any) -> None:
    """Write an episode as .npz (positions, box_pos, box_vel, accel, walls, info JSON)."""
    ep = as_episode(episode)
    np.savez(
        Path(path), positions=ep.positions, box_pos=ep.box_pos, box_vel=ep.box_vel,
        accel=ep.accel, walls=ep.walls, info=np.array(json.dumps(ep.info)),
    )


def load_episode_npz(path: str | Path) -> Episode:
    """Read an episode written by save_episode_npz."""
    with np.load(Path(path), allow_pickle=False) as d:
        info = json.loads(str(d["info"])) if "info" in d else {}
        return as_episode(
            Episode(d["positions"], d["box_pos"], d["box_vel"], d["accel"], d["walls"], info),
            name=str(path),
        )


def save_dataset_npz(directory: str | Path, episodes: Sequence[Any],
                     config: dict[str, Any] | None = None) -> Path:
    """Write DIR/manifest.json + DIR/episodes/<id>.npz (a bag-free dataset, e.g. synthetic)."""
    directory = Path(directory)
    (directory / "episodes").mkdir(parents=True, exist_ok=True)
    entries = []
    for i, e in enumerate(episodes):
        ep = as_episode(e)
        ep_id = ep.episode_id or f"ep{i:05d}"
        save_episode_npz(directory / "episodes" / f"{ep_id}.npz", ep)
        entries.append({"episode_id": ep_id, "status": "ok", "format": "npz"})
    manifest = {"format": "gran_model.npz_dataset/1", "config": config or {},
                "episodes": entries}
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return directory


_OK_STATUS = {"ok", "done", "complete", "completed", "success", "succeeded"}


def _manifest_entries(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    raw = manifest.get("episodes", [])
    if isinstance(raw, dict):
        raw = [dict(v, episode_id=v.get("episode_id", k)) for k, v in raw.items()]
    out = []
    for e in raw:
        if isinstance(e, str):
            e = {"episode_id": e}
        ep_id = e.get("episode_id", e.get("id", e.get("name")))
        if ep_id is None:
            raise ValueError(f"manifest episode entry without an id: {e}")
        status = str(e.get("status", "ok")).lower()
        if status in _OK_STATUS:
            out.append(dict(e, episode_id=str(ep_id)))
    return out


def load_dataset(directory: str | Path, limit: int | None = None) -> tuple[list[Episode], dict]:
    """Load the episodes of a dataset directory.

    Layout (docs/ARCHITECTURE.md): DIR/manifest.json and DIR/episodes/<episode_id>/ (one
    rosbag2 bag, read with gran_common.bagio.read_episode; the entry's "path" relative to DIR
    if given, or absolute, e.g. a dataset that lists another's episodes) or
    DIR/episodes/<episode_id>.npz (or the .npz file the entry's "path" names). Episodes
    whose manifest status is not ok/done (e.g. "pending") are skipped.

    Returns:
        (episodes, info) with info = {"manifest_sha256", "directory", "episode_ids"}.
    """
    directory = Path(directory)
    mpath = directory / "manifest.json"
    if not mpath.is_file():
        raise FileNotFoundError(f"dataset {directory}: manifest.json not found")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"dataset {directory}: manifest.json is not valid JSON: {exc}") from exc
    entries = _manifest_entries(manifest)
    if limit is not None:
        entries = entries[: int(limit)]
    if not entries:
        raise ValueError(f"dataset {directory}: the manifest lists no finished episodes")
    read_episode = None
    episodes: list[Episode] = []
    for e in entries:
        ep_id = e["episode_id"]
        npz = directory / "episodes" / f"{ep_id}.npz"
        bag = directory / str(e.get("path", f"episodes/{ep_id}"))
        if npz.is_file():
            ep = load_episode_npz(npz)
        elif bag.suffix == ".npz" and bag.is_file():  # an entry pointing at an .npz file
            ep = load_episode_npz(bag)
        elif bag.is_dir():
            if read_episode is None:
                try:
                    from gran_common.bagio import read_episode  # noqa: PLC0415
                except ImportError as exc:
                    raise ImportError(
                        "reading bag episodes needs gran_common.bagio (put src/gran_common "
                        "on PYTHONPATH or build the workspace)"
                    ) from exc
            ep = as_episode(read_episode(bag), name=str(bag))
        else:
            raise FileNotFoundError(f"dataset {directory}: episode {ep_id!r} not found "
                                    f"(neither {bag}/ nor {npz})")
        ep.info.setdefault("episode_id", ep_id)
        if not ep.info.get("episode_id"):
            ep.info["episode_id"] = ep_id
        episodes.append(ep)
    info = {
        "directory": str(directory.resolve()),
        "manifest_sha256": file_sha256(mpath),
        "episode_ids": [e.episode_id for e in episodes],
    }
    return episodes, info


def episode_frame_dt(episodes: Sequence[Any], default: float = FRAME_DT) -> float:
    """frame_dt from the episodes' info (must agree), else the default 1/60 s."""
    dts = {round(float(e.info["frame_dt"]), 12) for e in episodes
           if getattr(e, "info", None) and e.info.get("frame_dt")}
    if len(dts) > 1:
        raise ValueError(f"episodes disagree on frame_dt: {sorted(dts)}")
    return float(dts.pop()) if dts else float(default)
