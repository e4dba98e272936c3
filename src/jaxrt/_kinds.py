"""The names of the acceleration structures (kept apart from :mod:`jaxrt.accel` so that the
command line can offer them without importing JAX)."""

__all__ = ["ACCELS"]

#: ``"kd"`` (SAH kd-tree), ``"bsp"`` (midpoint BSP tree), ``"bvh"`` (binned SAH bounding
#: volume hierarchy), ``"none"`` (brute force).
ACCELS = ("kd", "bsp", "bvh", "none")
