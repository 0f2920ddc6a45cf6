"""2D MLS-MPM simulator of sand in a rigid open box (NGF and Drucker-Prager), dataset
generator and simulator node.

Public API (imported lazily, so `gran_sim.config` alone does not load Taichi):
`SimConfig`, `ConfigError`, `Simulator`, `Frame`, `SimulationError`, `run_episodes`,
`EpisodeArrays`, `ensure_taichi`.
"""

from importlib import import_module
from typing import Any

_EXPORTS = {
    "SimConfig": "config", "ConfigError": "config", "substep_plan": "config",
    "Simulator": "solver", "Frame": "solver", "SimulationError": "solver",
    "run_episodes": "episodes", "EpisodeArrays": "episodes",
    "ensure_taichi": "ti_backend",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'gran_sim' has no attribute {name!r}")
