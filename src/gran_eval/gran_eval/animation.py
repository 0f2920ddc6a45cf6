"""Episode animation for the report: episode.gif, the run in the world frame (no ROS).

Each GIF frame draws the particle cloud of one simulator frame at its world position (box
frame + box position, the /tf world -> box translation), the box walls, and the target shape
as an outline (its convex hull) carried with the box, so the approach to the target is seen
as the cloud filling the outline. Frames are subsampled to at most `max_frames`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def hull(points: np.ndarray) -> np.ndarray:
    """Convex hull [h+1, 2] (closed polygon, counter-clockwise) of points [n, 2] (monotone
    chain); fewer than 3 distinct points are returned as they are."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    ring = np.array(lower[:-1] + upper[:-1])
    return np.vstack([ring, ring[:1]])


def write_episode_gif(run: Any, out: Path, target: np.ndarray | None = None,
                      max_frames: int = 60, fps: float = 12.0) -> Path | None:
    """Write out/episode.gif from RunData `run` (clouds [n, 2] box frame, box [x, ...] world);
    `target` [n, 2] box frame (m) is drawn as an outline. Returns the path, or None when the
    run has no cloud with a box position."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    steps = [k for k in sorted(run.clouds) if k in run.box]
    if not steps:
        return None
    steps = steps[:: max(1, int(np.ceil(len(steps) / max_frames)))] + (
        [steps[-1]] if (len(steps) - 1) % max(1, int(np.ceil(len(steps) / max_frames)))
        else [])
    world = {k: run.clouds[k] + np.array([run.box[k][0], 0.0]) for k in steps}
    allp = np.vstack(list(world.values()))
    if run.walls is not None and len(run.walls):
        allp = np.vstack([allp] + [np.asarray(run.walls) + np.array([run.box[k][0], 0.0])
                                   for k in (steps[0], steps[-1])])
    outline = hull(target) if target is not None else None
    xs = [allp[:, 0]]
    if outline is not None:
        xs += [outline[:, 0] + run.box[k][0] for k in (steps[0], steps[-1])]
    x0, x1 = float(min(x.min() for x in xs)), float(max(x.max() for x in xs))
    y1 = float(max(allp[:, 1].max(), outline[:, 1].max() if outline is not None else 0))
    pad = 0.05 * max(x1 - x0, y1, 1e-3)
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(-pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("world x [m]")
    ax.set_ylabel("world y [m]")
    sand = ax.scatter([], [], s=4, c="#c8a165")
    walls = ax.scatter([], [], s=2, c="#404040")
    (line,) = ax.plot([], [], "--", c="#d62728", lw=1.2, label="target outline")
    title = ax.set_title("")
    if outline is not None:
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()

    def draw(i: int):
        k = steps[i]
        off = np.array([run.box[k][0], 0.0])
        sand.set_offsets(world[k])
        if run.walls is not None and len(run.walls):
            walls.set_offsets(np.asarray(run.walls) + off)
        if outline is not None:
            line.set_data(outline[:, 0] + off[0], outline[:, 1])
        title.set_text(f"frame {k} (t = {k * run.frame_dt:.2f} s), box x = {off[0]:.3f} m")
        return sand, walls, line, title

    anim = FuncAnimation(fig, draw, frames=len(steps), blit=False)
    path = Path(out) / "episode.gif"
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
