"""One owner per concept: the PCA projection is gran_model.pca.PCABasis and the stacked-state
layout (with the box kinematics) is gran_model.stacked_state; bag evaluation imports both
without torch."""

import subprocess
import sys

import numpy as np
import pytest

from gran_eval import evaluation
from gran_model.pca import PCABasis
from gran_model.stacked_state import StackedLayout

NO_TORCH = """
import sys
sys.modules["torch"] = None  # any `import torch` now raises ImportError
import numpy as np
from gran_eval import evaluation
from gran_model.pca import PCABasis
from gran_model.stacked_state import StackedLayout, box_coordinate
b = evaluation.as_basis({"mean": np.zeros(4), "W": np.eye(4)[:, :2]})
assert isinstance(b, PCABasis)
z = b.project(np.ones((4, 2)))
assert z.shape == (2, 2)
L = StackedLayout(2, 1)
X = L.stack(np.zeros((2, 2, 2)), box_coordinate(np.zeros((2, 2)), np.zeros((2, 2)), 0.1))
assert evaluation.newest_block(X, 2, 1)[0].shape == (2, 2)
print("ok")
"""


def test_evaluation_uses_the_one_pca_basis():
    assert evaluation.Basis is PCABasis
    mean, W = np.arange(6.0), np.eye(6)[:, :3]
    b = evaluation.as_basis({"mean": mean, "W": W})
    assert isinstance(b, PCABasis) and evaluation.as_basis(b) is b
    with pytest.raises(evaluation.EvaluationError, match="PCA basis"):
        evaluation.as_basis({"mean": mean, "W": np.eye(5)[:, :2]})
    with pytest.raises(ValueError, match="no eigenvalues"):
        b.retained_variance()


def test_bag_evaluation_imports_without_torch():
    run = subprocess.run([sys.executable, "-c", NO_TORCH], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr
    fresh = subprocess.run([sys.executable, "-c", "import sys; import gran_eval.evaluation; "
                            "print('torch' in sys.modules)"], capture_output=True, text=True,
                           timeout=120)
    assert fresh.stdout.strip().endswith("False"), fresh.stderr


def test_one_stacked_layout():
    with pytest.raises(ModuleNotFoundError):
        __import__("gran_ddp.stacked_state")
    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.standin_models import LinearStandIn

    system = GranularSystem(LinearStandIn(num_modes=2, history=2))
    assert type(system.layout) is StackedLayout
    X = np.arange(system.layout.n, dtype=float)
    z, box = evaluation.newest_block(X, 2, 2)
    np.testing.assert_array_equal(z, system.layout.unstack(X)[0][-1])
    np.testing.assert_array_equal(box, X[system.layout.box_slice(-1)])
