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


def subspace_from_msg(msg: Any, num_modes: int | None = None,
                      max_abs: float = 1e3) -> tuple[int, np.ndarray, np.ndarray]:
    """(step, z [m, 2], box [2]) of a SubspaceState.

    Raises ValueError naming the field if the message is inconsistent, if `num_modes` is
    given and the message has another m, or if a coordinate or the box position is not
    finite or beyond +-`max_abs` (m).
    """
    coords = np.asarray(msg.coords, dtype=np.float64)
    if coords.size != 2 * int(msg.num_modes):
        raise ValueError(f"SubspaceState has {coords.size} coords for num_modes "
                         f"{msg.num_modes} (needs {2 * int(msg.num_modes)})")
    if num_modes is not None and int(msg.num_modes) != int(num_modes):
        raise ValueError(f"SubspaceState has num_modes {msg.num_modes}; the model has "
                         f"{num_modes} (from another model?)")
    if not np.all(np.isfinite(coords)) or (coords.size and np.max(np.abs(coords)) > max_abs):
        raise ValueError(f"SubspaceState coords contain NaN, inf or values beyond "
                         f"+-{max_abs:g} m")
    box = np.array([msg.box_x, msg.box_y], dtype=np.float64)
    if not np.all(np.isfinite(box)) or np.max(np.abs(box)) > max_abs:
        raise ValueError(f"SubspaceState box position {box.tolist()} is not finite within "
                         f"+-{max_abs:g} m")
    return int(msg.step), coords.reshape(-1, 2), box
