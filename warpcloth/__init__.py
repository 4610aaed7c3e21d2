"""warpcloth: a differentiable CS184 mass-spring cloth simulator on NVIDIA Warp."""

from ._source_tree import mount_top_level_packages

# Installed, ``warpcloth.kernels``, ``.shaders`` and ``.scenes`` are subpackages; in a source checkout they are the
# repository's top-level folders, mounted here before anything imports them.
mount_top_level_packages()

from . import _quiet  # noqa: F401  importing it quiets Warp unless WARPCLOTH_WARP_LOG=1 (see _quiet.py)
from .diff import FitResult, fit, loss_and_grad
from .options import SolverOptions
from .scene import Cloth, Plane, Scene, SceneError, SimulationSettings, Sphere, load_scene, parse_scene
from .simulator import Simulator
from .stability import DivergenceError, PrecisionError, scene_warnings, stable_timestep


def write_usd(path, scene, trajectory, **kwargs):
    """Writes an animated USD stage of a trajectory; see :func:`warpcloth.usd.write_usd`."""
    from .usd import write_usd as _write_usd  # pxr is heavy: import it only when writing

    return _write_usd(path, scene, trajectory, **kwargs)


__all__ = [
    "Cloth",
    "DivergenceError",
    "FitResult",
    "Plane",
    "PrecisionError",
    "Scene",
    "SceneError",
    "SimulationSettings",
    "Simulator",
    "SolverOptions",
    "Sphere",
    "fit",
    "load_scene",
    "loss_and_grad",
    "parse_scene",
    "scene_warnings",
    "stable_timestep",
    "write_usd",
]
