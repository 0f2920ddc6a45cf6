"""Subspace states <-> gran_msgs/SubspaceState (the only gran_model module building messages)."""
from __future__ import annotations

from typing import Any

import numpy as np

from gran_common import topics
from gran_common.conversions import header
from gran_common.timing import step_to_ns


def subspace_msg(step: int, z: np.ndarray, box: np.ndarray, rmse: float, num_particles: int,
                 predicted: bool, model_id: str, frame_dt: float) -> Any:
    """SubspaceState of frame `step`: z [m, 2] (box frame, m), box [2] (world, m)."""
    from gran_msgs.msg import SubspaceState
    return SubspaceState(
        header=header(step_to_ns(step, frame_dt), topics.FRAME_BOX), step=int(step),
        predicted=bool(predicted), num_modes=int(z.shape[0]),
        coords=np.asarray(z, dtype=np.float64).reshape(-1), box_x=float(box[0]),
        box_y=float(box[1]), reconstruction_rmse=float(rmse),
        num_particles=int(num_particles), model_id=model_id)


def subspace_from_msg(msg: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """(step, z [m, 2], box [2]) of a SubspaceState; raises ValueError if inconsistent."""
    coords = np.asarray(msg.coords, dtype=np.float64)
    if coords.size != 2 * int(msg.num_modes):
        raise ValueError(f"SubspaceState has {coords.size} coords for num_modes "
                         f"{msg.num_modes} (needs {2 * int(msg.num_modes)})")
    if not np.all(np.isfinite(coords)):
        raise ValueError("SubspaceState coords contain NaN or inf")
    return int(msg.step), coords.reshape(-1, 2), np.array([msg.box_x, msg.box_y])
