"""Simulation: MuJoCo robots, excitation signals and open-loop data collection.

The main names are importable from the package; each is loaded on first use (PEP 562), so
``import sim`` does not import MuJoCo until a robot is needed. Collection:
``from sim.collect import collect``.
"""

from __future__ import annotations

from densnav_data.lazy import lazy_exports

_EXPORTS = {
    "Robot": "sim.robots",
    "load_robot": "sim.robots",
    "Excitation": "sim.excitation",
    "InitialStates": "sim.excitation",
    "episode_rngs": "sim.excitation",
    "CollectResult": "sim.collect",
    "FlowForcing": "sim.flow",
    "NoiseModel": "sim.noise",
    "physics_resolution": "sim.batched",
}
# ``collect`` itself is not re-exported: the name is the submodule ``sim.collect`` (import
# machinery rebinds the package attribute), so use ``from sim.collect import collect``.

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("sim", globals(), _EXPORTS)
