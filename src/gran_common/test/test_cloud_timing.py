"""PointCloud2 layout and step <-> stamp conversions."""
from types import SimpleNamespace

import numpy as np
import pytest

from gran_common.cloud import FLOAT64, CloudError, decode_xy, encode_xy
from gran_common.timing import stamp_to_step, step_to_ns, step_to_stamp


def test_encode_decode_round_trip_to_float32_precision():
    rng = np.random.default_rng(1)
    pos = rng.uniform(-0.5, 0.5, size=(257, 2))
    lay = encode_xy(pos)
    fields = [SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in lay.fields]
    out = decode_xy(fields, lay.data, lay.point_step, lay.width, lay.height, lay.is_bigendian)
    # float32 keeps 24 bits of mantissa: |x| <= 0.5 m gives an error below 0.5 * 2^-24 m.
    assert np.abs(out - pos).max() <= 0.5 * 2.0**-24
    assert lay.row_step == 12 * 257 and lay.width == 257 and lay.height == 1


def test_decode_float64_big_endian_with_extra_field():
    pos = np.array([[0.1, -0.2], [0.3, 0.4]])
    rows = np.zeros(2, dtype=[("i", ">u4"), ("x", ">f8"), ("y", ">f8")])
    rows["x"], rows["y"] = pos[:, 0], pos[:, 1]
    fields = [SimpleNamespace(name="i", offset=0, datatype=6, count=1),
              SimpleNamespace(name="x", offset=4, datatype=FLOAT64, count=1),
              SimpleNamespace(name="y", offset=12, datatype=FLOAT64, count=1)]
    out = decode_xy(fields, rows.tobytes(), 20, 2, 1, True)
    np.testing.assert_array_equal(out, pos)


@pytest.mark.parametrize("bad, match", [
    (dict(fields=[("x", 0, 7, 1)]), "no 'y' field"),
    (dict(fields=[("x", 0, 7, 1), ("y", 4, 5, 1)]), "datatype 5"),
    (dict(data=b"\x00" * 11), "11 bytes"),
])
def test_decode_rejects_malformed_clouds(bad, match):
    lay = encode_xy(np.zeros((1, 2)))
    fields = bad.get("fields", [f[:4] for f in lay.fields])
    fields = [SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
    with pytest.raises(CloudError, match=match):
        decode_xy(fields, bad.get("data", lay.data), 12, 1, 1, False)


def test_encode_rejects_nan_and_bad_shape():
    with pytest.raises(CloudError, match="NaN"):
        encode_xy(np.array([[0.0, np.nan]]))
    with pytest.raises(CloudError, match=r"\[n, 2\]"):
        encode_xy(np.zeros((3, 3)))


def test_step_stamp_round_trip():
    for k in (0, 1, 59, 60, 95, 10_000):
        sec, ns = step_to_stamp(k)
        assert stamp_to_step(sec, ns) == k
        assert sec * 10**9 + ns == step_to_ns(k)
    with pytest.raises(ValueError, match="not a frame time"):
        stamp_to_step(0, 8_000_000)  # half a frame at 60 Hz
    with pytest.raises(ValueError, match="step must be >= 0"):
        step_to_ns(-1)
