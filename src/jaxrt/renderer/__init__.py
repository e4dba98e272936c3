"""The renderer: a Whitted ray tracer over ray packets, driven pass by pass from Python.

Per pixel: a camera ray through the pixel centre; at its nearest hit, one shadow ray per light
that faces the surface, Lambert plus Phong from each light that reaches the point, and where
the surface is specular a reflected ray whose colour is added weighted by ``Ks``, to
``max_depth`` bounces. The recursion is unrolled in Python, level by level; each step is a
small jitted program split over the devices.

The modules, in the order a frame meets them:

* :mod:`.options`: :class:`RenderOptions`, the options of :func:`render` and
  :func:`prepare_render`, checked by name and value;
* :mod:`.schedule`: every tunable, and the choice of how each pass is traced;
* :mod:`.chunks`: the frame cut into chunks of 8x8 tiles;
* :mod:`.programs`, :mod:`.integrator`: the device programs (rays and traversal; Whitted's
  shading, shadow rays and reflections), over the typed state of :mod:`._state`;
* :mod:`.compile`, :mod:`.stages`: the programs compiled once, stage by stage, every tracing
  pass behind one interface (:class:`~.stages.TracePass`);
* :mod:`.levels`: one chunk's recursion, level by level;
* :mod:`.driver`: :class:`PreparedRender`, :func:`prepare_render`, :func:`render`;
* :mod:`.output`, :mod:`.memory`: the result, the image and statistics put together, and
  the memory a render needs.

(Not called ``render``: that name is the public function's.)
"""

from .driver import PreparedRender as PreparedRender
from .driver import prepare_render as prepare_render
from .driver import render as render
from .options import RenderOptions as RenderOptions
from .output import RenderResult as RenderResult
from .schedule import Choice as Choice
from .schedule import Schedule as Schedule

__all__ = [
    "PreparedRender",
    "RenderOptions",
    "RenderResult",
    "Choice",
    "Schedule",
    "prepare_render",
    "render",
]
