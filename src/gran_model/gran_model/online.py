"""Online projection and one-step prediction for the model node (no ROS).

Joins the simulator's cloud and box state of each frame by step index, projects the cloud
into the PCA subspace (with its reconstruction error), keeps the last C+1 projected frames,
and, given the command of step k, predicts the subspace state of frame k+1 with the model.
Frames restart at step 0 (a simulator reset) clear the history (the first cloud or box
state of frame 0 after a projected frame resets).

Robustness: every input is checked before it is kept (finite coordinates within
+-`max_coord` m, a box state of two such numbers, a finite command within +-`max_command`
m/s^2, walls of such points); what fails raises BadInput with the reason, and nothing that
fails is stored. Memory is bounded: each table keeps at most `keep` entries (the oldest
inserted go first), so clouds that never get a box state, or commands that never get their
frames, cannot pile up. A prediction that comes out non-finite is dropped (reason in
`rejected`), never published.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gran_model.transition import LearnedModel


class BadInput(ValueError):
    """An input the node must drop (the message is the logged reason)."""


def _bounded(table: dict, keep: int) -> None:
    """Drop the oldest inserted entries of `table` until it holds at most `keep`."""
    while len(table) > keep:
        table.pop(next(iter(table)))


@dataclass
class Projected:
    """Subspace state of one frame: z [m, 2] (m), box [2] (world, m), rmse (m)."""

    step: int
    z: np.ndarray
    box: np.ndarray
    rmse: float
    num_particles: int


class OnlineProjector:
    """See module docstring. `model` gives the PCA basis, C and the learned dynamics."""

    def __init__(self, model: LearnedModel, expected_frame: str = "box",
                 keep: int = 256, max_command: float = 1000.0,
                 max_coord: float = 1000.0) -> None:
        self.model = model
        self.expected_frame = expected_frame
        self.keep = int(keep)
        self.max_command = float(max_command)  # m/s^2
        self.max_coord = float(max_coord)  # m, bound on every position taken in
        self.rejected: list[str] = []  # reasons of dropped predictions (the node logs them)
        self.last_cloud_step: int | None = None
        self.clouds: dict[int, np.ndarray] = {}
        self.boxes: dict[int, np.ndarray] = {}
        self.states: dict[int, Projected] = {}
        self.commands: dict[int, float] = {}
        self.predicted: set[int] = set()

    def reset(self) -> None:
        for d in (self.clouds, self.boxes, self.states, self.commands):
            d.clear()
        self.predicted.clear()

    def validate(self, positions: np.ndarray, frame_id: str) -> None:
        n = self.model.pca.num_particles
        if frame_id != self.expected_frame:
            raise BadInput(f"cloud frame_id {frame_id!r}, expected {self.expected_frame!r}")
        if positions.shape != (n, 2):
            raise BadInput(f"cloud has {positions.shape[0]} points, the model's PCA needs {n}")
        if not np.all(np.isfinite(positions)):
            raise BadInput("cloud contains NaN or inf coordinates")
        if np.max(np.abs(positions)) > self.max_coord:
            raise BadInput(f"cloud has a coordinate of {np.max(np.abs(positions)):.3g} m; "
                           f"allowed |x|, |y| <= {self.max_coord:g} m")

    def add_cloud(self, step: int, positions: np.ndarray, frame_id: str) -> list[Projected]:
        """Add the cloud of frame `step`; return states that became complete."""
        self.validate(positions, frame_id)
        if step == 0 and self.states:  # a new episode (a cloud or box of frame 0 may come
            self.reset()               # first: the other one then joins it, not resets)
        last = self.last_cloud_step
        if last is not None and step > last + 1 and step - last < 10 * self.keep:
            # frames in between never arrived: a burst beyond a queue's depth, or a lost link
            self.rejected.append(f"clouds of frames {last + 1}..{step - 1} never arrived "
                                 "(dropped by a full queue in a burst?)")
        self.last_cloud_step = step if last is None or step > last or step == 0 else last
        self.clouds[step] = positions
        _bounded(self.clouds, self.keep)
        return self._join(step)

    def add_box(self, step: int, box_xy: np.ndarray) -> list[Projected]:
        """Add the box position [2] (world, m) of frame `step`; return completed states."""
        box = np.asarray(box_xy, dtype=np.float64).reshape(-1)
        if (box.shape != (2,) or not np.all(np.isfinite(box))
                or np.max(np.abs(box)) > self.max_coord):
            raise BadInput(f"box state of step {step} is {box.tolist()}; allowed: two finite "
                           f"numbers within +-{self.max_coord:g} m")
        if step < 0:
            raise BadInput(f"box state step {step} is negative")
        if step == 0 and self.states:
            self.reset()
        self.boxes[step] = box
        _bounded(self.boxes, self.keep)
        return self._join(step)

    def add_walls(self, walls: np.ndarray) -> None:
        """Use the wall particles [n_w, 2] (box frame, m) of the running episode; refuses
        non-finite or empty walls (the previous walls stay in use)."""
        w = np.asarray(walls, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] == 0:
            raise BadInput(f"walls must be [n_w > 0, 2] points, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.max(np.abs(w)) > self.max_coord:
            raise BadInput(f"walls contain NaN, inf or coordinates beyond +-{self.max_coord:g}"
                           " m (previous walls kept)")
        self.model.set_walls(w)

    def _join(self, step: int) -> list[Projected]:
        if step in self.clouds and step in self.boxes and step not in self.states:
            q = self.clouds.pop(step)
            z = self.model.pca.project(q)
            rmse = float(self.model.pca.reconstruction_rmse(q))
            self.states[step] = Projected(step, z, self.boxes[step], rmse, q.shape[0])
            self.boxes.pop(step, None)
            _bounded(self.states, self.keep)
            return [self.states[step]]
        return []

    def add_command(self, step: int, accel: float) -> None:
        """Keep the commanded box x acceleration (m/s^2) of step `step` for prediction."""
        a = float(accel)
        if not np.isfinite(a) or abs(a) > self.max_command:
            raise BadInput(f"command of step {step} is {a!r} m/s^2; allowed: finite, |a| <= "
                           f"{self.max_command:g}")
        if step < 0:
            raise BadInput(f"command step {step} is negative")
        self.commands[step] = a
        _bounded(self.commands, self.keep)

    def ready_predictions(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Predictions (step k+1, z [m, 2], box [2]) for every command k whose C+1 frames
        k-C..k are projected and that was not predicted yet."""
        C = self.model.history
        out = []
        for k in sorted(self.commands):
            if k + 1 in self.predicted:
                continue
            frames = [self.states.get(j) for j in range(k - C, k + 1)]
            if k - C < 0 or any(f is None for f in frames):
                continue
            z_hist = np.stack([f.z for f in frames])[None]
            box_hist = np.stack([f.box for f in frames])[None]
            u = self.commands[k]
            with torch.no_grad():
                z_next = self.model.predict_reduced(z_hist, box_hist, np.array([u]))
            dt = self.model.dt
            b = box_hist[0]
            box_next = 2.0 * b[-1] - b[-2] + np.array([u * dt * dt, 0.0])
            self.predicted.add(k + 1)
            z = z_next[0].double().cpu().numpy()
            if np.all(np.isfinite(z)) and np.all(np.isfinite(box_next)):
                out.append((k + 1, z, box_next))
            else:
                self.rejected.append(f"prediction of step {k + 1} is not finite (dropped)")
        for k in [k for k in self.commands if k + 1 in self.predicted]:
            self.commands.pop(k)
        for old in sorted(self.predicted)[:max(0, len(self.predicted) - self.keep)]:
            self.predicted.discard(old)
        return out
