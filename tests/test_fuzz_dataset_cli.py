"""generate_dataset refuses bad arguments with one line (batch size / workers 0, an output
that is a file), never deletes a directory it did not write, and --limit never shrinks an
existing manifest (all before any simulation runs)."""
from __future__ import annotations

import json
import subprocess

from rosutil import node_env


def _run(*args):
    return subprocess.run(["ros2", "run", "gran_sim", "generate_dataset", "--no-progress",
                           *args], capture_output=True, text=True, env=node_env(), timeout=300)


def test_generate_dataset_bad_arguments_and_foreign_directories(tmp_path):
    (tmp_path / "afile").write_text("x")
    for args, word in ((["--batch-size", "0"], "--batch-size"),
                       (["--workers", "0"], "workers"),
                       (["--limit", "-1"], "--limit")):
        res = _run("--out", str(tmp_path / "d"), *args)
        assert res.returncode == 2 and word in res.stderr, (args, res.stderr[-1500:])
        assert "Traceback" not in res.stderr
    res = _run("--out", str(tmp_path / "afile"))
    assert res.returncode == 2 and "is a file" in res.stderr, res.stderr[-1500:]
    out = tmp_path / "ds"
    (out).mkdir()
    (out / "manifest.json").write_text(json.dumps({"num_episodes": 324}))
    res = _run("--out", str(out), "--design", "small", "--limit", "2")
    assert res.returncode == 2 and "would shrink it" in res.stderr, res.stderr[-1500:]
    assert json.loads((out / "manifest.json").read_text()) == {"num_episodes": 324}
    mine = tmp_path / "ds2"
    from gran_sim.design import get_design
    first = get_design("small")[0].episode_id
    foreign = mine / "episodes" / first
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("the user's own file")
    res = _run("--out", str(mine), "--design", "small", "--limit", "1",
               "--set", "scene.n_particles=64")
    assert res.returncode == 2 and "not written by generate_dataset" in res.stderr, \
        res.stderr[-1500:]
    assert (foreign / "notes.txt").read_text() == "the user's own file"
