"""jaxrt: a Whitted ray tracer written as JAX array programs, for studying BSP, KD and BVH trees.

This file only re-exports the public API; each module behind it owns one concept (see
``docs/design.md``): ``scene`` (data), ``io`` (NFF, meshes, images), ``builders`` (NumPy tree
builders), ``tree`` (frozen arrays), ``primitives`` (ray-primitive tests, brute force),
``traverse`` (the jitted tree walk), ``accel`` (``build``, ``intersect``, the one ray cast),
``camera``, ``shade``, ``renderer`` (the renderer), ``processes`` (multi-process jobs) and
``scenes`` (generators).

The names are loaded when first used (``import jaxrt`` itself imports neither JAX nor
trimesh, OpenEXR or matplotlib): ``jaxrt.render`` imports the renderer and JAX on first
access. Importing jaxrt asks JAX for one CPU device per core (:mod:`jaxrt.devices`).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING

from . import devices as _devices

_devices.configure()  # one CPU device per core; must precede any JAX operation

# Each public name and the module that defines it (the one list of re-exports).
_EXPORTS = {
    "JaxrtError": "errors",
    "SceneError": "errors",
    "SceneFileError": "errors",
    "ProcessError": "processes",
    "Camera": "scene",
    "Materials": "scene",
    "Scene": "scene",
    "default_light_intensity": "scene",
    "ACCELS": "accel",
    "Accel": "accel",
    "Hits": "accel",
    "build": "accel",
    "intersect": "accel",
    "Counters": "traverse",
    "COUNTERS": "traverse",
    "load": "io",
    "save": "io",
    "write_image": "io",
    "read_image": "io",
    "RenderOptions": "renderer",
    "RenderResult": "renderer",
    "PreparedRender": "renderer",
    "render": "renderer",
    "prepare_render": "renderer",
    "RenderStats": "stats",
    "KindStats": "stats",
    "heatmap": "heatmaps",
    "compare_heatmaps": "heatmaps",
    "save_heatmaps": "heatmaps",
    "depth_profile": "tree_profile",
    "format_depth_profiles": "tree_profile",
    "plot_depth_profiles": "tree_profile",
    "compile_cache": "cache",
}

__all__ = [*_EXPORTS, "scenes"]
__version__ = "0.1.0"


def __getattr__(name: str):
    """Load a public name, or a submodule (``jaxrt.scenes``, ``jaxrt.io``...), on first access."""
    module = _EXPORTS.get(name)
    if module is None:
        if not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}"):
            return importlib.import_module(f".{name}", __name__)
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


if TYPE_CHECKING:  # what static tools and IDEs see: the same names, imported eagerly
    from . import scenes as scenes
    from .accel import ACCELS as ACCELS
    from .accel import Accel as Accel
    from .accel import Hits as Hits
    from .accel import build as build
    from .accel import intersect as intersect
    from .cache import compile_cache as compile_cache
    from .errors import JaxrtError as JaxrtError
    from .errors import SceneError as SceneError
    from .errors import SceneFileError as SceneFileError
    from .heatmaps import compare_heatmaps as compare_heatmaps
    from .heatmaps import heatmap as heatmap
    from .heatmaps import save_heatmaps as save_heatmaps
    from .io import load as load
    from .io import read_image as read_image
    from .io import save as save
    from .io import write_image as write_image
    from .processes import ProcessError as ProcessError
    from .renderer import PreparedRender as PreparedRender
    from .renderer import RenderOptions as RenderOptions
    from .renderer import RenderResult as RenderResult
    from .renderer import prepare_render as prepare_render
    from .renderer import render as render
    from .scene import Camera as Camera
    from .scene import Materials as Materials
    from .scene import Scene as Scene
    from .scene import default_light_intensity as default_light_intensity
    from .stats import KindStats as KindStats
    from .stats import RenderStats as RenderStats
    from .traverse import COUNTERS as COUNTERS
    from .traverse import Counters as Counters
    from .tree_profile import depth_profile as depth_profile
    from .tree_profile import format_depth_profiles as format_depth_profiles
    from .tree_profile import plot_depth_profiles as plot_depth_profiles
