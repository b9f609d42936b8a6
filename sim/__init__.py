"""Simulation: MuJoCo robots, excitation signals and open-loop data collection.

The main names are importable from the package. Collection: ``from sim.collect import
collect`` (the name ``collect`` is the submodule; the import machinery rebinds the package
attribute, so the function is not re-exported here).
"""

from sim.collect import CollectResult
from sim.excitation import Excitation, InitialStates, episode_rngs
from sim.flow import FlowForcing
from sim.noise import NoiseModel
from sim.physics import physics_resolution
from sim.robots import Robot, load_robot

__all__ = ["CollectResult", "Excitation", "FlowForcing", "InitialStates", "NoiseModel", "Robot",
           "episode_rngs", "load_robot", "physics_resolution"]
