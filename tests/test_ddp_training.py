"""Data-parallel training: a 2-process torchrun (DDP, gloo, 127.0.0.1) of a tiny model gives
the loss curve of the 1-process run within TOL, and only rank 0 writes the model directory
(every file the other rank opens for writing is recorded by an audit hook).

torchrun's rendezvous store listens on every interface whatever --master-addr says, so the
torchrun runs in a network namespace of its own whose only interface is loopback
(`unshare --net`, root): nothing it opens can be reached from outside this host."""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys

import pytest

from gran_common.engine import free_loopback_port
from rosutil import node_env

# Float32 sums in another order (the gradient all-reduce, the per-rank loss sums) change the
# last bits of every step; over the ~24 optimisation steps here the losses stay this close
# (measured: 1e-7 relative).
TOL = 1e-5  # relative, on every logged train and validation loss

DRIVER = r'''
import json, os, sys
out, report, K = sys.argv[1], sys.argv[2], int(sys.argv[3])
rank = int(os.environ.get("RANK", "0"))
writes = []
if rank != 0:
    real_out = os.path.realpath(out)
    def audit(event, args):
        if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
            mode, flags = args[1], args[2]
            writing = (mode and any(c in mode for c in "wax+")) or (
                mode is None and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
            path = os.path.realpath(os.fsdecode(args[0]))
            if writing and path.startswith(real_out):
                writes.append(path)
        elif event in ("os.mkdir", "os.rename", "os.replace", "os.remove", "shutil.rmtree"):
            path = os.path.realpath(os.fsdecode(args[0]))
            if path.startswith(real_out):
                writes.append(path)
    sys.addaudithook(audit)
from gran_model.synthetic import make_synthetic_episodes
from gran_model.training import TrainConfig, train
eps = make_synthetic_episodes(num_episodes=4, num_particles=40, hidden_modes=3, frames=24,
                              seed=3)
cfg = TrainConfig(num_modes=4, num_box_particles=6, latent=16, mlp_hidden=16, mp_steps=1,
                  type_embedding=4, epochs=6, batch_size=16, eval_every=2, patience=50,
                  max_val_episodes=1, threads=1, val_fraction=0.25, rollout_steps=K,
                  rollout_stride=2)
res = train(eps, cfg, out, progress=False)
json.dump({"rank": rank, "writes": writes, "model_id": res.model_id},
          open(f"{report}.{rank}.json", "w"))
'''


def run(cmd: list[str], tmp_path) -> None:
    env = node_env(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                   GLOO_SOCKET_IFNAME="lo")
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]


def losses(model_dir) -> list[tuple[float, float]]:
    rows = list(csv.DictReader(open(model_dir / "train_log.csv")))
    return [(float(r["train_loss"]), float(r["val_loss"])) for r in rows]


def loopback_netns() -> list[str] | None:
    """Command prefix that runs a command in a new network namespace with only `lo` up, or
    None where that is not allowed (not root, no unshare / ip)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    probe = subprocess.run(["unshare", "--net", "ip", "link", "set", "lo", "up"],
                           capture_output=True)
    if probe.returncode != 0:
        return None
    return ["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$@"', "netns"]


@pytest.mark.timeout(400)
@pytest.mark.parametrize("steps", [1, 3])  # the one-step loss and the 3-step unrolled loss
def test_two_process_ddp_matches_one_process(tmp_path, steps):
    netns = loopback_netns()
    if netns is None:
        pytest.skip("needs `unshare --net` (root) to keep torchrun's store on loopback")
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    one, two = tmp_path / "one", tmp_path / "two"
    run([sys.executable, str(driver), str(one), str(tmp_path / "r1"), str(steps)], tmp_path)
    run([*netns, sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
         "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
         "--master-port", str(free_loopback_port()),
         str(driver), str(two), str(tmp_path / "r2"), str(steps)], tmp_path)
    a, b = losses(one), losses(two)
    assert len(a) == len(b) == 4  # epochs 0, 2, 4, 6
    for (ta, va), (tb, vb) in zip(a, b):
        assert abs(ta - tb) <= TOL * abs(ta), (a, b)
        assert abs(va - vb) <= TOL * abs(va), (a, b)
    assert a[-1][1] < a[0][1]  # the run trained: validation loss went down
    rank1 = json.loads((tmp_path / "r2.1.json").read_text())
    assert rank1["writes"] == [], f"rank 1 wrote into the model directory: {rank1['writes']}"
    meta = json.loads((two / "metadata.json").read_text())
    assert meta["training"]["distributed"] == {"world_size": 2, "backend": "gloo"}
    assert "distributed" not in json.loads((one / "metadata.json").read_text())["training"]
    assert sorted(p.name for p in one.iterdir()) == sorted(p.name for p in two.iterdir())
    summary = json.loads((two / "train_summary.json").read_text())
    assert summary["processes"] == 2 and summary["train_samples_per_s_per_process"] > 0
