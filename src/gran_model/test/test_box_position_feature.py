"""GNSConfig.box_position_feature: without it the prediction does not depend on where the box
stands (the reduced particles are in the box frame), in the reference GNS, the fast path and
the NumPy path; with it (the GNS default) it does, so the test can fail.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gran_model.gnn import GNSConfig
from gran_model.gnn_numpy import NumpyGNS
from gran_model.transition import LearnedModel


def _shifted(model: LearnedModel, X: np.ndarray, dx: float) -> np.ndarray:
    """X with every frame's box coordinate moved by dx [m] in x (a rigid shift)."""
    L, Xs = model.transition.layout, X.copy()
    for k in range(L.num_frames):
        Xs[:, L.box_x_index(k)] += dx
    return Xs


def _sand(model: LearnedModel, X: np.ndarray) -> np.ndarray:
    """The newest frame's reduced coordinates [B, 2m] of stacked states X [B, n]."""
    return X[:, model.transition.layout.reduced_slice(-1)]


@pytest.mark.parametrize("feature", [True, False])
def test_prediction_depends_on_the_box_position_only_with_the_feature(make_small_model,
                                                                      feature):
    model, X, u = make_small_model(seed=2, states=5, box_position_feature=feature)
    Xs = _shifted(model, X, 0.15)
    Xt, Xst = torch.as_tensor(X), torch.as_tensor(Xs)
    Ut = torch.as_tensor(u)[:, None]
    ref = _sand(model, model.step(Xt, Ut).detach().numpy())
    ref_s = _sand(model, model.step(Xst, Ut).detach().numpy())
    fast = model.fast_path(torch.float64, script=False)
    npy = NumpyGNS.from_model(model, np.float64)
    paths = {"reference": (ref, ref_s),
             "fast": (_sand(model, fast.step(Xt, Ut[:, 0]).numpy()),
                      _sand(model, fast.step(Xst, Ut[:, 0]).numpy())),
             "numpy": (_sand(model, npy.step(X, u)), _sand(model, npy.step(Xs, u)))}
    scale = np.abs(ref - _sand(model, X)).max()  # the step's own motion
    for name, (a, b) in paths.items():
        change = np.abs(a - b).max()
        if feature:
            assert change > 1e-3 * scale, (
                f"{name}: a 0.15 m box shift changed the prediction by only {change:.3g} "
                f"(step {scale:.3g}) although the box position is a feature")
        else:
            assert change <= 1e-12 * max(scale, 1.0), (
                f"{name}: a 0.15 m box shift changed the prediction by {change:.3g} without "
                "the box position feature")
    # Jacobians: no sensitivity to the box position columns without the feature
    _, A, _ = model.jacobians(Xt, Ut)
    L = model.transition.layout
    rows = L.reduced_slice(-1)
    cols = [L.box_x_index(k) for k in range(L.num_frames)]
    # the box x columns enter through the velocity and acceleration features as well; their
    # sum over the frames (a rigid shift of the whole history) is the position's share
    shift_sens = np.abs(A[:, rows][:, :, cols].sum(-1).detach().numpy()).max()
    if feature:
        assert shift_sens > 1e-6
    else:
        assert shift_sens < 1e-12, f"d(prediction)/d(box shift) = {shift_sens:.3g}"


def test_fine_tuning_may_switch_the_feature_off_only():
    """A model's weights stay valid without the feature; other config changes are refused
    (gran_model.training.train with init_model compares the configs)."""
    a = dataclasses.asdict(GNSConfig())
    b = dataclasses.asdict(GNSConfig(box_position_feature=False))
    assert [k for k in a if a[k] != b[k]] == ["box_position_feature"]
    with pytest.raises(ValueError, match="box_position_feature must be true or false"):
        GNSConfig(box_position_feature="no")
