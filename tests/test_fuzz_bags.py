"""Bad bags give one-line errors, not tracebacks: zero-byte, truncated and garbage MCAP files,
a file instead of a directory, and a bag cut off by a kill (evaluate refuses to score another
frame than the terminal one and leaves the input directory as it is)."""
from __future__ import annotations

import hashlib
import shutil
import subprocess

import numpy as np
import pytest

from gran_common.bagio import BagWriter, is_complete
from rosutil import node_env

RNG_SEED = 11


def _tree_digest(path):
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        h.update(str(f.relative_to(path)).encode())
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


def _good_bag(path):
    from gran_common.bagio import make_cloud
    with BagWriter(path) as w:
        for k in range(3):
            w.write_msg("/gran/cloud", "sensor_msgs/msg/PointCloud2", k * 10**7,
                        make_cloud(np.zeros((4, 2)) + k, k * 10**7))
    return path


def _bad_bags(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    good = _good_bag(tmp_path / "good")
    mcap = next(good.glob("*.mcap")).read_bytes()
    out = {}
    for name, data in (("zero", b""), ("truncated", mcap[: len(mcap) // 2]),
                       ("garbage", rng.bytes(4096))):
        d = tmp_path / name
        shutil.copytree(good, d)
        next(d.glob("*.mcap")).write_bytes(data)
        out[name] = d
    (tmp_path / "afile").write_bytes(b"not a bag")
    out["file"] = tmp_path / "afile"
    empty = tmp_path / "emptydir"
    empty.mkdir()
    out["empty dir"] = empty
    return out


@pytest.mark.parametrize("tool", ["evaluate", "play"])
def test_bad_bags_give_one_line_errors(tmp_path, tool):
    for name, bag in _bad_bags(tmp_path).items():
        res = subprocess.run(["ros2", "run", "gran_eval", tool, str(bag), *(
            ["--out", str(tmp_path / "rep")] if tool == "evaluate" else [])],
            capture_output=True, text=True, env=node_env(), timeout=120)
        assert res.returncode == 2, (name, res.returncode, res.stderr[-2000:])
        assert "Traceback" not in res.stderr + res.stdout, (name, res.stderr[-2000:])
        assert str(bag) in res.stderr, (name, res.stderr)


def test_cut_off_bag_is_read_without_changing_it(tmp_path):
    from gran_common.bagio import read_messages
    good = _good_bag(tmp_path / "good")
    cut = tmp_path / "cut"
    shutil.copytree(good, cut)
    (cut / "metadata.yaml").unlink()  # what a killed recorder leaves (no metadata)
    before = _tree_digest(cut)
    n = sum(1 for _ in read_messages(cut))
    assert n == 3 and not is_complete(cut) and _tree_digest(cut) == before


def test_evaluate_refuses_a_missing_terminal_frame_and_non_finite_clouds(tmp_path):
    from gran_common.bagio import make_cloud
    good = _good_bag(tmp_path / "good")
    res = subprocess.run(["ros2", "run", "gran_eval", "evaluate", str(good), "--terminal-frame",
                          "99", "--out", str(tmp_path / "rep"), "--no-figures"],
                         capture_output=True, text=True, env=node_env(), timeout=120)
    assert res.returncode == 2 and "no cloud of the terminal frame 99" in res.stderr, res.stderr
    nan_bag = tmp_path / "nan"
    with BagWriter(nan_bag) as w:
        msg = make_cloud(np.zeros((4, 2)), 0)
        data = msg.data.view("<f4").copy()
        data[1] = np.nan
        msg.data = data.view(np.uint8)
        w.write_msg("/gran/cloud", "sensor_msgs/msg/PointCloud2", 0, msg)
    res = subprocess.run(["ros2", "run", "gran_eval", "evaluate", str(nan_bag), "--out",
                          str(tmp_path / "rep2"), "--no-figures"],
                         capture_output=True, text=True, env=node_env(), timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert "NaN" in res.stderr, res.stderr
