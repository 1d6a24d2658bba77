"""jaxdem: a differentiable particle simulator in JAX for the fracture of solids and
the flow of granular materials (Brighenti, Carpinteri & Corbari 2015)."""
__version__ = "0.1.0"

from .errors import SceneError  # noqa: E402
from .scene import Body, Box, Load, Material, Plane, Run, Scene  # noqa: E402
from .config import load_scene, scene_from_dict, scene_to_toml  # noqa: E402
from .model import Model, Params, State, build  # noqa: E402
from .runner import OutputError, Result, SimulationError, resume, simulate  # noqa: E402
from .sweep import SweepResult, load_sweep, sweep  # noqa: E402

__all__ = ["SceneError", "Body", "Box", "Load", "Material", "Plane", "Run", "Scene",
           "load_scene", "scene_from_dict", "scene_to_toml", "Model", "Params", "State",
           "build", "Result", "SimulationError", "OutputError", "simulate", "resume", "sweep", "SweepResult", "load_sweep"]
