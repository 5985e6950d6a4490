"""clothsim: a fast, physically based cloth simulator for Python."""

from clothsim.materials import MATERIAL_PRESETS, Material
from clothsim.results import Result, ResultError, load_result
from clothsim.scene import (
    ClothSpec,
    OutputSettings,
    PlaneSpec,
    Scene,
    SceneError,
    SimulationSettings,
    SphereSpec,
    load_scene,
)
from clothsim.simulation import Simulation, SimulationError

__all__ = [
    "ClothSpec",
    "MATERIAL_PRESETS",
    "Material",
    "OutputSettings",
    "PlaneSpec",
    "Result",
    "ResultError",
    "Scene",
    "SceneError",
    "Simulation",
    "SimulationError",
    "SimulationSettings",
    "SphereSpec",
    "load_result",
    "load_scene",
]

__version__ = "0.1.0"
