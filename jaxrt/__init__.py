"""jaxrt: a Whitted ray tracer written as JAX array programs, for studying BSP and KD trees.

The public API is re-exported here; the modules behind it are one concept each:
``scene`` (data), ``io`` (NFF, meshes, images), ``build`` (NumPy tree builders), ``tree``
(frozen arrays), ``intersect`` and ``traverse`` (jitted), ``shade``, ``render``, ``scenes``.
"""

from . import devices as _devices

_devices.configure()  # one CPU device per core; must precede any JAX operation

from .errors import JaxrtError, SceneError, SceneFileError
from .scene import Camera, Materials, Scene, default_light_intensity

# The builders' subpackage is imported first, so that the name ``jaxrt.build`` is bound to the
# function below and stays so (importing a submodule binds its name on the parent package).
from . import build as _builders  # noqa: F401
from .accel import ACCELS, Accel, build, intersect
from .io import load, read_image, save, write_image
from .render import RenderResult, render
from . import scenes

__all__ = [
    "JaxrtError", "SceneError", "SceneFileError",
    "Camera", "Materials", "Scene", "default_light_intensity",
    "ACCELS", "Accel", "build", "intersect",
    "load", "save", "write_image", "read_image",
    "RenderResult", "render", "scenes",
]
__version__ = "0.1.0"
