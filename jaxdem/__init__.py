"""jaxdem: a differentiable particle simulator in JAX for the fracture of solids and
the flow of granular materials (Brighenti, Carpinteri & Corbari 2015).

The public names below are imported from their modules on first use, so that
``import jaxdem`` (and ``jaxdem --version``, ``jaxdem --help``) loads neither JAX nor
the model."""
import importlib
import sys
import types

__version__ = "0.1.0"

#: each public name and the module it lives in
_EXPORTS = {
    "SceneError": "errors",
    **dict.fromkeys(("Body", "Box", "Group", "Load", "Material", "Plane", "Run", "Scene"), "scene"),
    **dict.fromkeys(("load_scene", "scene_from_dict", "scene_to_toml"), "config"),
    "Model": "model",
    **dict.fromkeys(("Params", "State"), "state"),
    "build": "build",
    **dict.fromkeys(("HealthError", "OutputError", "Result", "SimulationError", "resume", "simulate"),
                   "runner"),
    "HealthWarning": "health",
    **dict.fromkeys(("SweepResult", "load_sweep", "resume_sweep", "sweep"), "sweep"),
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """``jaxdem.sweep`` (and any public name that is also a module's name) stays the
    function when its module is imported: the import system binds a submodule to its
    parent's attribute of that name; the module stays in ``sys.modules``."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == name:
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
