"""The committed preset targets come out of this simulator exactly (initial frames and the
final frame of their own motion) on a host of the kind that made them, and the committed
reference model, trained on data of this simulator or of a version listed as compatible
(gran_sim.version.COMPATIBLE_VERSIONS), loads without a warning."""
from __future__ import annotations

import json
import warnings

import pytest

from rosutil import ROOT

# Across host kinds (gran_sim.version.host_signature) the same code rounds differently:
# the APIC presets made on the hosts of 15 Dec re-simulated on an AVX2-only AMD EPYC
# (21 Dec) differed by 5.6e-6 m in the settled initial frames and 0.31 / 0.28 mm at the end
# of their own motion. Bounds on another host: 10x those.
OTHER_HOST_INITIAL_M = 5e-5
OTHER_HOST_OWN_MOTION_M = 3e-3


def test_presets_resimulate_bit_for_bit():
    """On a host of the presets' signature: bit for bit. On another host kind: within the
    measured cross-host rounding spread (bounds above), with a warning naming both hosts."""
    from gran_ddp.targets import PRESETS, load_target
    from gran_eval.target_baselines import simulate_baselines
    from gran_sim.version import host_signature, is_compatible, simulator_version

    targets = [load_target(p) for p in PRESETS]
    res = simulate_baselines(targets, batch_size=2)
    here = host_signature()
    for t in targets:
        made = t.meta["simulator"]
        assert is_compatible(made["sim_version"]), (t.name, made["sim_version"],
                                                    simulator_version())
        r = res[t.name]
        init, own = r["initial_frames_max_dev"], r["own_motion"]["max_dev"]
        if made.get("host") == here:
            assert init == 0.0 and own == 0.0, (t.name, here, init, own)
        else:
            warnings.warn(f"{t.name}: made on host {made.get('host')!r}, re-simulated on "
                          f"{here!r}: deviations {init:.2e} m initial, {own:.2e} m final "
                          "(bitwise only on the same host kind)", stacklevel=1)
            assert init < OTHER_HOST_INITIAL_M and own < OTHER_HOST_OWN_MOTION_M, (
                t.name, made.get("host"), here, init, own)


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
