"""gran_ddp.targets.expand_target_items: the one reading of a target list."""
from __future__ import annotations

import json

import pytest

from gran_ddp.targets import TargetError, expand_target_items


def test_directories_files_presets_and_suite_roots(tmp_path):
    (tmp_path / "b.npz").write_bytes(b"")
    (tmp_path / "a.npz").write_bytes(b"")
    root = tmp_path / "suite"
    (root / "tuning").mkdir(parents=True)
    (root / "tuning" / "t1.npz").write_bytes(b"")
    (root / "top.npz").write_bytes(b"")
    (root / "suite.json").write_text(json.dumps({}))
    got = expand_target_items([str(tmp_path), "example1"])
    assert got == [str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "example1"]
    assert expand_target_items([root], suite_split="tuning") == [str(root / "tuning/t1.npz")]
    assert expand_target_items([root]) == [str(root / "top.npz")]
    with pytest.raises(TargetError, match="'example2' is a preset"):
        expand_target_items(["example2"], presets=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TargetError, match="holds no .npz"):
        expand_target_items([str(tmp_path / "empty")])
    with pytest.raises(TargetError, match="not a directory, a .npz file or a preset"):
        expand_target_items(["nope.npz"])
    with pytest.raises(TargetError, match="twice"):
        expand_target_items([str(tmp_path / "a.npz"), str(tmp_path)])
