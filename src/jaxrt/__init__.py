"""jaxrt: a Whitted ray tracer written as JAX array programs, for studying BSP and KD trees.

This file only re-exports the public API; each module behind it owns one concept (see
``docs/design.md``): ``scene`` (data), ``io`` (NFF, meshes, images), ``builders`` (NumPy tree
builders), ``tree`` (frozen arrays), ``primitives`` (ray-primitive tests, brute force),
``traverse`` (the jitted tree walk), ``accel`` (``build``, ``intersect``, the one ray cast),
``camera``, ``shade``, ``whitted`` (the renderer) and ``scenes`` (generators).
"""

from . import devices as _devices

_devices.configure()  # one CPU device per core; must precede any JAX operation

from . import scenes as scenes  # noqa: E402
from .accel import ACCELS as ACCELS  # noqa: E402
from .accel import Accel as Accel  # noqa: E402
from .accel import Hits as Hits  # noqa: E402
from .accel import build as build  # noqa: E402
from .accel import intersect as intersect  # noqa: E402
from .errors import JaxrtError as JaxrtError  # noqa: E402
from .errors import SceneError as SceneError  # noqa: E402
from .errors import SceneFileError as SceneFileError  # noqa: E402
from .heatmaps import compare_heatmaps as compare_heatmaps  # noqa: E402
from .heatmaps import heatmap as heatmap  # noqa: E402
from .heatmaps import save_heatmaps as save_heatmaps  # noqa: E402
from .io import load as load  # noqa: E402
from .io import read_image as read_image  # noqa: E402
from .io import save as save  # noqa: E402
from .io import write_image as write_image  # noqa: E402
from .scene import Camera as Camera  # noqa: E402
from .scene import Materials as Materials  # noqa: E402
from .scene import Scene as Scene  # noqa: E402
from .scene import default_light_intensity as default_light_intensity  # noqa: E402
from .stats import KindStats as KindStats  # noqa: E402
from .stats import RenderStats as RenderStats  # noqa: E402
from .traverse import COUNTERS as COUNTERS  # noqa: E402
from .traverse import Counters as Counters  # noqa: E402
from .tree_profile import depth_profile as depth_profile  # noqa: E402
from .tree_profile import format_depth_profiles as format_depth_profiles  # noqa: E402
from .tree_profile import plot_depth_profiles as plot_depth_profiles  # noqa: E402
from .whitted import PreparedRender as PreparedRender  # noqa: E402
from .whitted import RenderResult as RenderResult  # noqa: E402
from .whitted import prepare_render as prepare_render  # noqa: E402
from .whitted import render as render  # noqa: E402

__all__ = [
    "JaxrtError",
    "SceneError",
    "SceneFileError",
    "Camera",
    "Materials",
    "Scene",
    "default_light_intensity",
    "ACCELS",
    "Accel",
    "Hits",
    "Counters",
    "COUNTERS",
    "build",
    "intersect",
    "load",
    "save",
    "write_image",
    "read_image",
    "RenderResult",
    "PreparedRender",
    "render",
    "prepare_render",
    "scenes",
    "RenderStats",
    "KindStats",
    "heatmap",
    "compare_heatmaps",
    "save_heatmaps",
    "depth_profile",
    "format_depth_profiles",
    "plot_depth_profiles",
]
__version__ = "0.1.0"
