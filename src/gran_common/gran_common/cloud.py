"""PointCloud2 layout <-> numpy for 2D particle clouds (no ROS import).

Clouds are unorganised (height 1), little-endian, with float32 fields x, y, z at offsets
0, 4, 8 (point_step 12); z is 0 for the planar scene. Decoding accepts any PointCloud2 whose
x and y fields are FLOAT32 or FLOAT64 (other fields are ignored).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# sensor_msgs/PointField datatype constants
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_NUMPY = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4", UINT32: "u4",
          FLOAT32: "f4", FLOAT64: "f8"}


class CloudError(ValueError):
    """A PointCloud2 that cannot be read as a 2D particle cloud (the message says why)."""


@dataclass(frozen=True)
class CloudLayout:
    """Fields of an encoded cloud, ready to be copied into a PointCloud2 message."""

    height: int
    width: int
    fields: tuple[tuple[str, int, int, int], ...]  # (name, offset, datatype, count)
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool


def encode_xy(positions: np.ndarray) -> CloudLayout:
    """Encode positions [n, 2] (metres) as an x, y, z float32 cloud with z = 0."""
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise CloudError(f"positions must have shape [n, 2], got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise CloudError("positions contain NaN or inf")
    n = pos.shape[0]
    xyz = np.zeros((n, 3), dtype="<f4")
    xyz[:, :2] = pos
    return CloudLayout(
        height=1, width=n,
        fields=(("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)),
        is_bigendian=False, point_step=12, row_step=12 * n, data=xyz.tobytes(), is_dense=True,
    )


def decode_xy(fields: list, data: bytes | bytearray | memoryview | np.ndarray, point_step: int,
              width: int, height: int, is_bigendian: bool) -> np.ndarray:
    """Decode the x, y fields of a PointCloud2 into float64 [width*height, 2].

    `fields` are PointField-like objects (attributes name, offset, datatype, count).
    Raises CloudError naming the problem (missing field, bad type, size mismatch).
    """
    n = int(width) * int(height)
    by_name = {f.name: f for f in fields}
    for name in ("x", "y"):
        if name not in by_name:
            raise CloudError(f"cloud has no '{name}' field (fields: {sorted(by_name)})")
        if by_name[name].datatype not in (FLOAT32, FLOAT64):
            raise CloudError(f"field '{name}' has datatype {by_name[name].datatype}; "
                             f"FLOAT32 ({FLOAT32}) or FLOAT64 ({FLOAT64}) required")
    buf = np.frombuffer(bytes(data) if not isinstance(data, np.ndarray) else data.tobytes(),
                        dtype=np.uint8)
    if point_step <= 0 or buf.size != n * point_step:
        raise CloudError(f"cloud data has {buf.size} bytes, expected width*height*point_step "
                         f"= {n}*{point_step}")
    endian = ">" if is_bigendian else "<"
    out = np.empty((n, 2), dtype=np.float64)
    rows = buf.reshape(n, point_step) if n else buf.reshape(0, max(point_step, 1))
    for j, name in enumerate(("x", "y")):
        f = by_name[name]
        size = 4 if f.datatype == FLOAT32 else 8
        if f.offset + size > point_step:
            raise CloudError(f"field '{name}' at offset {f.offset} exceeds point_step "
                             f"{point_step}")
        col = np.ascontiguousarray(rows[:, f.offset:f.offset + size])
        out[:, j] = col.view(endian + _NUMPY[f.datatype]).reshape(n)
    return out
