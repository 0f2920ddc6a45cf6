"""Episode bags, the crash-safe writer and recovery of a bag cut off by a kill."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from gran_common import topics
from gran_common.bagio import (
    BagError,
    EpisodeData,
    is_complete,
    read_episode,
    read_messages,
    recover_bag,
    write_episode,
)


def _episode(F=9, n=40, seed=0):
    rng = np.random.default_rng(seed)
    return EpisodeData(
        positions=rng.uniform(-0.2, 0.2, (F, n, 2)),
        box_pos=np.c_[np.linspace(0.5, 0.6, F), np.zeros(F)],
        box_vel=np.c_[rng.normal(size=F), np.zeros(F)],
        accel=rng.normal(size=F - 1), walls=rng.uniform(-0.2, 0.2, (12, 2)),
        info=dict(episode_id="ep-a", material="ngf", frame_dt=1 / 60, settle_frames=6,
                  box_width=0.4, box_height=0.3, frequency=2.0, amplitude=0.05, seed=7,
                  config={"scene": {"width": 0.4}}))


def test_episode_round_trip(tmp_path):
    ep = _episode()
    write_episode(tmp_path / "ep", ep)
    back = read_episode(tmp_path / "ep")
    assert np.abs(back.positions - ep.positions).max() < 1e-7  # float32 cloud
    np.testing.assert_array_equal(back.box_pos, ep.box_pos)
    np.testing.assert_array_equal(back.box_vel, ep.box_vel)
    np.testing.assert_array_equal(back.accel, ep.accel)
    assert back.info["episode_id"] == "ep-a" and back.info["seed"] == 7
    assert back.info["config"] == {"scene": {"width": 0.4}}
    assert back.walls.shape == (12, 2)
    # Readable with plain rosbags, MCAP storage, counts per topic in metadata.
    with Reader(tmp_path / "ep") as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    assert [p.suffix for p in (tmp_path / "ep").glob("*.mcap")] == [".mcap"]
    assert counts[topics.CLOUD] == 9 and counts[topics.BOX_COMMAND] == 8
    assert [p.name for p in (tmp_path / "ep").iterdir()] != []
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_write_episode_refuses_overwrite_and_bad_shapes(tmp_path):
    ep = _episode()
    write_episode(tmp_path / "ep", ep)
    with pytest.raises(BagError, match="exists already"):
        write_episode(tmp_path / "ep", ep)
    ep.accel = ep.accel[:-1]
    with pytest.raises(BagError, match="inconsistent"):
        write_episode(tmp_path / "ep2", ep)


WRITER = """
import sys, time, numpy as np
from gran_common.bagio import BagWriter, make_command
w = BagWriter(sys.argv[1]); w.open()
k = 0
while True:
    w.write_msg("/gran/box_command", "gran_msgs/msg/BoxCommand", k, make_command(k, 0.5 * k, k, 1))
    print(k, flush=True)
    k += 1
    time.sleep(0.005)
"""


def test_bag_cut_off_by_sigkill_keeps_every_written_message(tmp_path):
    bag = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(bag)], stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ))
    last = -1
    deadline = time.monotonic() + 60
    while last < 40 and time.monotonic() < deadline:
        last = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not is_complete(bag)
    msgs = list(read_messages(bag))
    # every message whose write returned (printed after the write) is on disk, in order
    assert len(msgs) >= last + 1
    steps = [m.step for _, _, _, m in msgs]
    assert steps == list(range(len(steps)))
    assert all(m.accel_x == 0.5 * m.step for _, _, _, m in msgs)
    assert not is_complete(bag)  # reading recovers a temporary copy: the input is unchanged
    assert recover_bag(bag) == len(msgs) and is_complete(bag)  # in place, on request
    assert len(list(read_messages(bag))) == len(msgs)  # recovered bag reads normally


def test_reading_missing_bag_is_a_clear_error(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        list(read_messages(tmp_path / "nope"))
