"""jaxrt: a Whitted ray tracer written as JAX array programs, for studying BSP and KD trees.

The public API is re-exported here; the modules behind it are one concept each:
``scene`` (data), ``io`` (NFF, meshes, images), ``build`` (NumPy tree builders), ``tree``
(frozen arrays), ``intersect`` and ``traverse`` (jitted), ``shade``, ``render``, ``scenes``.
"""

from .errors import JaxrtError, SceneError, SceneFileError
from .scene import Camera, Materials, Scene, default_light_intensity
from .accel import ACCELS, Accel, build, intersect
from .render import RenderResult, render

__all__ = [
    "JaxrtError", "SceneError", "SceneFileError",
    "Camera", "Materials", "Scene", "default_light_intensity",
    "ACCELS", "Accel", "build", "intersect",
    "RenderResult", "render",
]
__version__ = "0.1.0"
