"""The simulator versions listed as compatible (gran_sim.version.COMPATIBLE_VERSIONS) are
reproduced bit for bit: the committed preset targets, simulated by earlier code, come out
of this simulator exactly (initial frames and the final frame of their own motion), and the
committed reference model, trained on data of a listed version, loads without a warning."""
from __future__ import annotations

import json
import warnings

import pytest

from rosutil import ROOT


def test_presets_resimulate_bit_for_bit():
    from gran_ddp.targets import PRESETS, load_target
    from gran_eval.target_baselines import simulate_baselines

    targets = [load_target(p) for p in PRESETS]
    res = simulate_baselines(targets, batch_size=2)
    for t in targets:
        r = res[t.name]
        assert r["initial_frames_max_dev"] == 0.0, (t.name, r["initial_frames_max_dev"])
        assert r["own_motion"]["max_dev"] == 0.0, (t.name, r["own_motion"]["max_dev"])


def test_reference_model_is_of_a_compatible_simulator():
    from gran_model.model_io import check_sim_version
    from gran_sim.version import COMPATIBLE_VERSIONS, is_compatible, simulator_version

    meta_file = ROOT / "models" / "reference" / "metadata.json"
    if not meta_file.is_file():
        pytest.skip("reference model missing")
    meta = json.loads(meta_file.read_text())
    assert is_compatible(meta["sim_version"]), (meta["sim_version"], simulator_version())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_sim_version(meta) is None
    assert not is_compatible("gran_sim-000000000000")
    assert simulator_version() not in COMPATIBLE_VERSIONS
