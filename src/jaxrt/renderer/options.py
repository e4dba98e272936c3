"""A render's options, once: :class:`RenderOptions`, which :func:`~jaxrt.render` and
:func:`~jaxrt.prepare_render` both take, checked by name (a misspelt option is an error that
names the closest real one) and by value.
"""

from __future__ import annotations

import dataclasses
import difflib
import sys

import numpy as np

from ..accel import Accel
from ..errors import MAX_IMAGE_SIDE, SceneError
from ..scene import Scene


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """What a render is asked to do; every field has a default.

    Attributes:
        accel: "kd", "bsp", "bvh", "none" (brute force), or a prebuilt :class:`~jaxrt.accel.Accel`.
        width, height: image size; default the scene camera's resolution. Giving only one
            keeps the camera's aspect ratio.
        max_depth: bounces after the primary hit on any path, reflected or refracted (0: no
            reflections; 3, the paper's "third level": the primary ray and up to three
            bounces, each hit with its shadow rays).
        shadows: trace shadow rays (False: every light facing a surface reaches it).
        transmissive_shadows: how many transmissive surfaces (``T > 0``) a shadow ray may
            pass, each multiplying the light by its ``T``: the light goes straight through,
            unbent and uncoloured (no caustics), and more surfaces than this block it. 0, the
            default: glass casts an opaque shadow, as in Whitted's renderer. A scene where no
            material transmits ignores it.
        ambient: an ambient term ``ambient * Kd * colour`` (NFF has none; default 0).
        chunk_tiles: 8x8 tiles per chunk (bounds memory; larger is faster).
        camera_packets: trace camera rays as 8x8 packets (True) or one by one (False).
        reflection_packets: trace the camera hits' reflected rays as 8x8 packets (True) or one
            by one (False); the reflections' own reflected rays go one by one, unless
            ``compaction`` finds their level too dense for the compact chunk.
        shadow_packets: trace the camera hits' shadow rays as 8x8 packets (from the light,
            through the camera rays' closest-hit traversal) or one by one from the points; the
            reflections' shadow rays as ``reflection_packets`` says of theirs.
        compaction: move the reflected rays of the first level whose rays all fit in a chunk
            a quarter of the size into one, where they and every deeper level are shaded and
            traced one by one over fewer lanes (the same picture and statistics, less work).
        slots: at most this many packets of 64 rays in flight per device in a traversal of
            8x8 packets (see :func:`jaxrt.renderer.schedule.lanes`).
        stats: count the per-ray traversal statistics (``result.stats``); without them the
            counters are left out of the compiled traversal, which then compiles and runs a
            little faster (``result.rays``, the rays cast, is there either way).
        progress: show a progress bar (one tick per finished tracing pass); default: when
            stderr is a terminal.

    The four packet and compaction options default to None: the scheduler
    (:mod:`jaxrt.renderer.schedule`) chooses each from the rays of the pass at hand, and
    ``result.schedule`` (``jaxrt render --verbose``) says what it chose and why. True or
    False fixes the choice.

    Example:
        >>> import jaxrt
        >>> opts = jaxrt.RenderOptions(width=16, height=16, progress=False)
        >>> opts.replace(max_depth=1).max_depth
        1
    """

    accel: str | Accel = "kd"
    width: int | None = None
    height: int | None = None
    max_depth: int = 3
    shadows: bool = True
    transmissive_shadows: int = 0
    ambient: float = 0.0
    chunk_tiles: int = 16384
    camera_packets: bool | None = None
    reflection_packets: bool | None = None
    shadow_packets: bool | None = None
    compaction: bool | None = None
    slots: int = 128
    stats: bool = False
    progress: bool | None = None

    @classmethod
    def make(cls, options: RenderOptions | None = None, **changes) -> RenderOptions:
        """``options`` (default: all defaults) with ``changes`` applied, each checked by name.

        Raises:
            SceneError: an unknown option (the message names the closest known one) or an
                ``options`` that is not a :class:`RenderOptions`.
        """
        if options is None:
            options = cls()
        elif not isinstance(options, cls):
            raise SceneError(f"options must be a RenderOptions, got {type(options).__name__}")
        return options.replace(**changes) if changes else options

    def replace(self, **changes) -> RenderOptions:
        """A copy with ``changes`` (checked by name, as :meth:`make`)."""
        names = [f.name for f in dataclasses.fields(self)]
        for name in changes:
            if name not in names:
                close = difflib.get_close_matches(name, names, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise SceneError(f"unknown render option {name!r}{hint}")
        return dataclasses.replace(self, **changes)

    def checked(self, scene: Scene) -> RenderOptions:
        """These options with the image size resolved against ``scene``'s camera and every
        value checked (``progress`` resolved too).

        Raises:
            SceneError: a bad value, or an image side over
                :data:`jaxrt.errors.MAX_IMAGE_SIDE`.
        """
        width, height = resolve_size(scene, self.width, self.height)
        depth = self.max_depth
        if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 0:
            raise SceneError(f"max_depth must be a non-negative integer, got {depth!r}")
        if not np.isfinite(self.ambient):
            raise SceneError("ambient must be finite")
        through = self.transmissive_shadows
        if isinstance(through, bool) or not isinstance(through, (int, np.integer)) or through < 0:
            raise SceneError(
                f"transmissive_shadows must be a non-negative integer, got {through!r}"
            )
        for name in ("chunk_tiles", "slots"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise SceneError(f"{name} must be a positive integer, got {value!r}")
        for name in ("camera_packets", "reflection_packets", "shadow_packets", "compaction"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, (bool, np.bool_)):
                raise SceneError(f"{name} must be True, False or None, got {value!r}")
        progress = sys.stderr.isatty() if self.progress is None else self.progress
        return dataclasses.replace(
            self,
            width=width,
            height=height,
            max_depth=int(depth),
            shadows=bool(self.shadows),
            transmissive_shadows=int(through),
            chunk_tiles=int(self.chunk_tiles),
            slots=int(self.slots),
            stats=bool(self.stats),
            progress=bool(progress),
        )


def resolve_size(scene: Scene, width, height) -> tuple[int, int]:
    """The image size: ``width`` and ``height``, or what the scene camera's aspect ratio
    makes of the one given, or the camera's resolution."""
    cam = scene.camera
    for name, v in (("width", width), ("height", height)):
        if v is not None and (not isinstance(v, (int, np.integer)) or v <= 0):
            raise SceneError(f"image {name} must be a positive integer, got {v!r}")
        if v is not None and v > MAX_IMAGE_SIDE:
            shown = v if v < 10**12 else "more than 10**12"
            raise SceneError(f"image {name} must be at most {MAX_IMAGE_SIDE} pixels, got {shown}")
    if width is None and height is None:
        size, what = (cam.width, cam.height), "the camera's resolution"
    elif height is None:
        size, what = (int(width), max(1, round(width * cam.height / cam.width))), "the image size"
    elif width is None:
        size, what = (max(1, round(height * cam.width / cam.height)), int(height)), "the image size"
    else:
        size, what = (int(width), int(height)), "the image size"
    if max(size) > MAX_IMAGE_SIDE:
        raise SceneError(
            f"{what} {size[0]}x{size[1]} exceeds the limit of {MAX_IMAGE_SIDE} pixels per side"
        )
    return size
