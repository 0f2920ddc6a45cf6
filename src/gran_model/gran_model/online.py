"""Online projection and one-step prediction for the model node (no ROS).

Joins the simulator's cloud and box state of each frame by step index, projects the cloud
into the PCA subspace (with its reconstruction error), keeps the last C+1 projected frames,
and, given the command of step k, predicts the subspace state of frame k+1 with the model.
Frames restart at step 0 (a simulator reset) clear the history.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gran_model.transition import LearnedModel


class BadCloud(ValueError):
    """A cloud the node must drop (the message is the logged reason)."""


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
                 keep: int = 256) -> None:
        self.model = model
        self.expected_frame = expected_frame
        self.keep = keep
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
            raise BadCloud(f"cloud frame_id {frame_id!r}, expected {self.expected_frame!r}")
        if positions.shape != (n, 2):
            raise BadCloud(f"cloud has {positions.shape[0]} points, the model's PCA needs {n}")
        if not np.all(np.isfinite(positions)):
            raise BadCloud("cloud contains NaN or inf coordinates")

    def add_cloud(self, step: int, positions: np.ndarray, frame_id: str) -> list[Projected]:
        """Add the cloud of frame `step`; return states that became complete."""
        self.validate(positions, frame_id)
        if step == 0:
            self.reset()
        self.clouds[step] = positions
        return self._join(step)

    def add_box(self, step: int, box_xy: np.ndarray) -> list[Projected]:
        if not np.all(np.isfinite(box_xy)):
            raise BadCloud(f"box state of step {step} is not finite: {box_xy.tolist()}")
        if step == 0 and self.states:
            self.reset()
        self.boxes[step] = np.asarray(box_xy, dtype=np.float64)
        return self._join(step)

    def _join(self, step: int) -> list[Projected]:
        if step in self.clouds and step in self.boxes and step not in self.states:
            q = self.clouds.pop(step)
            z = self.model.pca.project(q)
            rmse = float(self.model.pca.reconstruction_rmse(q))
            self.states[step] = Projected(step, z, self.boxes[step], rmse, q.shape[0])
            for old in [s for s in self.states if s < step - self.keep]:
                self.states.pop(old, None)
                self.boxes.pop(old, None)
            return [self.states[step]]
        return []

    def add_command(self, step: int, accel: float) -> None:
        self.commands[step] = float(accel)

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
            out.append((k + 1, z_next[0].double().cpu().numpy(), box_next))
        for k in [k for k in self.commands if k + 1 in self.predicted]:
            self.commands.pop(k)
        return out
