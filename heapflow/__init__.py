"""heapflow: continuum models of granular heap growth in a Hele-Shaw cell.

After Grasselli, Herrmann, Oron and Zapperi, "Effect of impact energy on the
shape of granular heaps".  Data flow in one direction: a scene
(:func:`load_scene`) -> a model -> a solver -> an xarray Dataset / netCDF file;
:func:`sweep` runs a scene over a product of values on dask.distributed.
"""

from __future__ import annotations

from .analysis import detect_dip, fit_profile, steady_profile
from .driver import RunError, run
from .io import OutputFileError, __version__, open_output, scene_of, write_netcdf
from .model import EnergyJumpModel, SteadyModel, steady_model
from .scene import Scene, SceneError, builtin_scenes, load_scene
from .sweep import sweep

__all__ = [
    "EnergyJumpModel",
    "OutputFileError",
    "RunError",
    "Scene",
    "SceneError",
    "SteadyModel",
    "__version__",
    "builtin_scenes",
    "detect_dip",
    "fit_profile",
    "load_scene",
    "open_output",
    "run",
    "scene_of",
    "steady_model",
    "steady_profile",
    "sweep",
    "write_netcdf",
]
