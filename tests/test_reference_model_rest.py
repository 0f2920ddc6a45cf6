"""The committed reference model on a known answer of the physics: sand at rest in a box at
rest stays at rest.

The start is a target cloud of the presets (the simulator's sand after it settled, box at
rest) repeated over the C+1 history frames, i.e. zero velocity; the command is zero for 60
frames (1 s). The true answer is no motion: the simulator's settled layers move < 1 mm/s
(gran_sim's settled-layer validation). The learned model creeps: 4.64 mm (example1) and
7.29 mm (example2) over the second (the base model it was fine-tuned from, models/base:
3.00 / 9.74 mm, README "What the model gets wrong"; the pair before, trained on the A = 0.48
data: 4.35 / 9.80 and 4.82 / 12.61 mm; the model trained on the ti.svd data: 2.62 / 5.22 mm;
the APIC-data model: 6.78 / 2.58 mm). The bound of the passing
test, 15 mm (10 mm until the base model), sits above that so that the test
fails on a model that drifts worse (a broken normalisation, a diverged training), and the
strict xfail keeps the physical answer in view: it passes, and so fails as xfail, once a
model holds the sand within 1 mm.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "models" / "reference"
PRESETS = ("example1", "example2")


@functools.lru_cache(maxsize=1)
def _reference():
    """(model, GranularSystem) of the committed reference, loaded once for all cases."""
    import torch

    from gran_ddp.granular_system import GranularSystem
    from gran_model.model_io import load_model

    torch.set_num_threads(1)
    model = load_model(REFERENCE)
    return model, GranularSystem(model)


@functools.cache
def _creep_mm(name: str) -> float:
    """RMS particle displacement [mm] of the model's cloud after 60 zero commands from rest
    (gran_ddp.own_motion.rest_creep)."""
    from gran_ddp.own_motion import rest_creep
    from gran_ddp.targets import load_target

    model, system = _reference()
    return 1e3 * rest_creep(model, load_target(name), 1.0, system)


@pytest.mark.parametrize("name", PRESETS)
def test_reference_model_keeps_resting_sand_within_15_mm_per_second(name):
    creep = _creep_mm(name)
    assert np.isfinite(creep) and creep < 15.0, (
        f"{name}: the reference model moves resting sand by {creep:.2f} mm in 1 s of zero "
        "command (committed model: 4.64 / 7.29 mm; bound 15 mm)")


@pytest.mark.xfail(strict=True, reason="known defect: the reference model creeps 4.6-7.3 mm "
                   "per second at rest (README, 'What the model gets wrong')")
@pytest.mark.parametrize("name", PRESETS)
def test_reference_model_keeps_resting_sand_at_rest(name):
    creep = _creep_mm(name)
    assert creep < 1.0, f"{name}: {creep:.2f} mm in 1 s at rest (physical answer: < 1 mm)"
