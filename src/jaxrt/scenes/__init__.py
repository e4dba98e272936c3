"""Built-in scenes: the paper's three test scenes and a small default.

* ``balls``: SPD's sphereflake (size factor 0..7, default 6 = the paper's 597 871 spheres);
* ``tree``: SPD's tree, tessellated to 44 triangles per branch (size factor 0..16, default 11
  = the paper's 180 182 triangles);
* ``ships``: our own substitute with the paper's counts (1004 triangles, 13 spheres, 2 lights);
  it has no size factor;
* ``glass``: the ships scene with a glass ball in front of the fleet (refraction; our own);
* ``default``: the scene ``jaxrt render`` uses with no arguments, a small sphereflake (size
  factor 2: 91 spheres and the floor) at 256 x 256, so that it renders quickly.

Resolution: the SPD scenes keep SPD's NFF camera (512 x 512) so that they round-trip with the
real SPD files, while the paper renders everything at 1024 x 1024; :func:`paper_resolution`
gives the latter, for the command line and benchmarks (``scene.camera.with_resolution(
*paper_resolution(name))``). The ships camera is already 1024 x 1024.

Example:
    >>> from jaxrt import scenes
    >>> scenes.get("balls", size_factor=1).num_spheres
    10
"""

from __future__ import annotations

from collections.abc import Callable

from ..errors import SceneError
from ..scene import Scene
from . import _balls, _tree
from ._balls import balls, sphereflake_spheres
from ._glass import glass
from ._ships import ships
from ._size import check_size_factor
from ._table import PAPER_TABLE1, format_table1, table1
from ._tree import tree, tree_branches

__all__ = [
    "names",
    "get",
    "paper_resolution",
    "PAPER_SCENES",
    "PAPER_RESOLUTION",
    "balls",
    "tree",
    "ships",
    "glass",
    "default",
    "table1",
    "format_table1",
    "PAPER_TABLE1",
    "sphereflake_spheres",
    "tree_branches",
]

#: The paper's test scenes, in Table 1's order.
PAPER_SCENES = ("ships", "tree", "balls")
#: The paper renders every scene at 1024 x 1024.
PAPER_RESOLUTION = (1024, 1024)

DEFAULT_SIZE_FACTOR = 2
DEFAULT_RESOLUTION = (256, 256)


def default() -> Scene:
    """The default scene: a sphereflake of size factor 2 (91 spheres + floor) at 256 x 256."""
    scene = balls(DEFAULT_SIZE_FACTOR)
    return scene.replace(camera=scene.camera.with_resolution(*DEFAULT_RESOLUTION), name="default")


# name -> (generator taking size_factor or None, largest size factor, or None for none)
_REGISTRY: dict[str, tuple[Callable[..., Scene], int | None]] = {
    "ships": (ships, None),
    "tree": (tree, _tree.MAX_SIZE_FACTOR),
    "balls": (balls, _balls.MAX_SIZE_FACTOR),
    "glass": (glass, None),
    "default": (default, None),
}


def names() -> list[str]:
    """The names :func:`get` knows: the paper's scenes in Table 1's order, then "glass" and
    "default"."""
    return list(_REGISTRY)


def _known() -> str:
    return ", ".join(names())


def get(name: str, *, size_factor: int | None = None) -> Scene:
    """Generate a built-in scene by name.

    Arguments:
        name: one of :func:`names`.
        size_factor: the SPD size factor for "balls" (0..7) and "tree" (0..16); None gives the
            paper's size (6 and 11). Scenes without a size factor accept only None.

    Raises:
        SceneError: unknown name (the message lists the known ones), or a size factor that the
            scene does not have or that is out of range.
    """
    if not isinstance(name, str) or name not in _REGISTRY:
        raise SceneError(f"unknown scene {name!r}; known scenes: {_known()}")
    make, largest = _REGISTRY[name]
    if size_factor is None:
        return make()
    if largest is None:
        raise SceneError(
            f"scene {name!r} has no size factor (scenes with one: "
            f"{', '.join(n for n, (_, lim) in _REGISTRY.items() if lim is not None)})"
        )
    return make(check_size_factor(name, size_factor, largest))


def paper_resolution(name: str) -> tuple[int, int]:
    """The resolution (width, height) the paper renders a scene at: (1024, 1024).

    The SPD scenes' own cameras keep the NFF's 512 x 512; use this to render as the paper did.

    Raises:
        SceneError: for a name that is not one of the paper's scenes (:data:`PAPER_SCENES`);
            the message lists them. "default" is not a paper scene (it renders at 256 x 256).
    """
    if name not in PAPER_SCENES:
        raise SceneError(f"{name!r} is not one of the paper's scenes: {', '.join(PAPER_SCENES)}")
    return PAPER_RESOLUTION
