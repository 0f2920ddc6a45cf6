"""Fixtures shared by the planner tests: the tiny learned model of tests/tiny_model.py (a
test module that needs another model defines its own ``model`` fixture)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from gran_model.model_io import load_model
    from tiny_model import make_tiny_model_dir
    return load_model(make_tiny_model_dir(tmp_path_factory.mktemp("m") / "model"))
