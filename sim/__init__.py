"""Simulation: MuJoCo robots, excitation signals and open-loop data collection.

The main names are importable from the package; each is loaded on first use (PEP 562), so
``import sim`` does not import MuJoCo until a robot is needed. Collection:
``from sim.collect import collect``.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "Robot": "sim.robots",
    "load_robot": "sim.robots",
    "Excitation": "sim.excitation",
    "InitialStates": "sim.excitation",
    "episode_rngs": "sim.excitation",
    "CollectResult": "sim.collect",
}
# ``collect`` itself is not re-exported: the name is the submodule ``sim.collect`` (import
# machinery rebinds the package attribute), so use ``from sim.collect import collect``.

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
