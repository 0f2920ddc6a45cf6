"""rclpy message <-> numpy helpers shared by the nodes (imports message classes lazily).

Only node wrappers and the packages' own `conversions` modules use this module.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from gran_common.cloud import decode_xy, encode_xy


def header(t_ns: int, frame_id: str) -> Any:
    """std_msgs/Header with stamp t_ns (integer nanoseconds)."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header
    return Header(stamp=Time(sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9)),
                  frame_id=frame_id)


def stamp_ns(msg_header: Any) -> int:
    """Integer nanoseconds of a Header's stamp."""
    return int(msg_header.stamp.sec) * 10**9 + int(msg_header.stamp.nanosec)


def cloud_msg(positions: np.ndarray, t_ns: int, frame_id: str) -> Any:
    """sensor_msgs/PointCloud2 (x, y, z float32, z = 0) of positions [n, 2] in metres."""
    from sensor_msgs.msg import PointCloud2, PointField
    lay = encode_xy(positions)
    msg = PointCloud2()
    msg.header = header(t_ns, frame_id)
    msg.height, msg.width = lay.height, lay.width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in lay.fields]
    msg.is_bigendian, msg.point_step, msg.row_step = lay.is_bigendian, lay.point_step, lay.row_step
    msg.data = lay.data
    msg.is_dense = lay.is_dense
    return msg


def cloud_positions(msg: Any) -> np.ndarray:
    """Positions [n, 2] (float64, metres) of a PointCloud2; raises CloudError if malformed."""
    return decode_xy(msg.fields, msg.data, msg.point_step, msg.width, msg.height,
                     msg.is_bigendian)


def tf_msg(t_ns: int, box_xy: Any, parent: str = "world", child: str = "box") -> Any:
    """tf2_msgs/TFMessage with the transform parent -> child at t_ns: a pure translation by
    the box position box_xy [2] (world, m; the box frame has the world's axes, z = 0)."""
    from geometry_msgs.msg import Transform, TransformStamped, Vector3

    from tf2_msgs.msg import TFMessage
    tr = TransformStamped(header=header(t_ns, parent), child_frame_id=child,
                          transform=Transform(translation=Vector3(
                              x=float(box_xy[0]), y=float(box_xy[1]), z=0.0)))
    return TFMessage(transforms=[tr])


def clock_msg(t_ns: int) -> Any:
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    return Clock(clock=Time(sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9)))


def qos(topic: str, depth: int = 10) -> Any:
    """The project's QoS for a topic: latched topics transient-local depth 1, /clock best
    effort, everything else reliable keep-last `depth` (see docs/ARCHITECTURE.md)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from gran_common.topics import BEST_EFFORT_TOPICS, LATCHED_TOPICS
    if topic in LATCHED_TOPICS:
        return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if topic in BEST_EFFORT_TOPICS:
        return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                          reliability=ReliabilityPolicy.BEST_EFFORT)
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)
