"""jaxrt: a Whitted ray tracer written as JAX array programs, for studying BSP and KD trees."""

from .errors import JaxrtError, SceneError, SceneFileError
from .scene import Camera, Materials, Scene, default_light_intensity

__all__ = [
    "JaxrtError", "SceneError", "SceneFileError",
    "Camera", "Materials", "Scene", "default_light_intensity",
]
__version__ = "0.1.0"
