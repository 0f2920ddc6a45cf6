"""Simulator frames <-> rclpy messages (the only gran_sim module that builds messages)."""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from gran_common import topics
from gran_common.conversions import cloud_msg, header
from gran_common.timing import step_to_ns


def frame_messages(frame: Any, frame_dt: float, width: float, height: float
                   ) -> tuple[Any, Any, int]:
    """(PointCloud2 in frame "box", BoxState in "world", stamp ns) of a simulator Frame."""
    from gran_msgs.msg import BoxState
    t = step_to_ns(frame.step, frame_dt)
    cloud = cloud_msg(frame.positions, t, topics.FRAME_BOX)
    bs = BoxState(header=header(t, topics.FRAME_WORLD), step=int(frame.step),
                  x=float(frame.box_pos[0]), y=float(frame.box_pos[1]),
                  vx=float(frame.box_vel[0]), vy=float(frame.box_vel[1]),
                  ax=float(frame.box_acc[0]), ay=float(frame.box_acc[1]),
                  width=float(width), height=float(height))
    return cloud, bs, t


def episode_info_msg(episode_id: str, cfg: Any, width: float, seed: int) -> Any:
    from gran_msgs.msg import EpisodeInfo
    return EpisodeInfo(header=header(0, topics.FRAME_WORLD), episode_id=episode_id,
                       material=cfg.material, num_particles=cfg.scene.n_particles,
                       num_frames=cfg.num_frames, settle_frames=cfg.settle_frames,
                       frame_dt=cfg.solver.frame_dt, box_width=float(width),
                       box_height=cfg.scene.wall_height, frequency=0.0, amplitude=0.0,
                       seed=int(seed), config_json=json.dumps(cfg.to_dict()))


def walls_msg(walls: np.ndarray) -> Any:
    return cloud_msg(walls, 0, topics.FRAME_BOX)
