"""gran_common.files.write_json_atomic: the file holds the whole new document, no temporary
is left behind, and a failed write leaves the old file as it was."""
from __future__ import annotations

import json

import pytest

from gran_common.files import write_json_atomic


def test_write_replaces_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "doc.json"
    assert write_json_atomic(path, {"a": 1}) == path
    write_json_atomic(path, {"b": [1, 2]})
    assert json.loads(path.read_text()) == {"b": [1, 2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["doc.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "doc.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json_atomic(path, {"bad": object()})  # not JSON-serialisable
    assert json.loads(path.read_text()) == {"a": 1}
