"""clothsim: a fast, physically based cloth simulator for Python."""

# First: importing kernel_cache sets Numba's cache directory, before any kernel is defined.
from clothsim import kernel_cache  # noqa: F401
from clothsim.materials import MATERIAL_PRESETS, Material
from clothsim.results import Result, ResultError, load_result
from clothsim.scene import (
    BoxSpec,
    CapsuleSpec,
    ClothSpec,
    ColliderSpec,
    CylinderSpec,
    KeyframeSpec,
    MeshSpec,
    OutputSettings,
    PinKeyframeSpec,
    PinSpec,
    PlaneSpec,
    RenderSettings,
    Scene,
    SceneError,
    SimulationSettings,
    SphereSpec,
    load_scene,
)
from clothsim.simulation import Simulation, SimulationError

__all__ = [
    "BoxSpec",
    "CapsuleSpec",
    "ClothSpec",
    "ColliderSpec",
    "CylinderSpec",
    "KeyframeSpec",
    "MATERIAL_PRESETS",
    "Material",
    "MeshSpec",
    "OutputSettings",
    "PinKeyframeSpec",
    "PinSpec",
    "PlaneSpec",
    "RenderSettings",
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
