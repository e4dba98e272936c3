"""A render's host memory, estimated before anything image-sized is allocated, and the
refusal of a render that would not fit.
"""

from __future__ import annotations

from .. import _memory
from ..camera import TILE
from ..errors import SceneError
from ..traverse import COUNTERS
from ._state import PACKET


def render_memory(
    width: int,
    height: int,
    max_depth: int,
    num_lights: int = 1,
    chunk_tiles: int = 16384,
    *,
    stats: bool = True,
    frame: bool = True,
    refracts: bool = False,
) -> int:
    """Estimated host memory, in bytes, of rendering a ``width`` x ``height`` image: with
    ``frame``, the float32 image (and its final copy); with ``stats``, the int32 statistics
    arrays (5 per ray kind per pixel; the kinds are primary, one per reflection level, each
    light's shadow rays and their sum, and with ``refracts`` (some material transmits) one per
    refraction level, each level's shadow rays per light and their sum, and each light's sum
    over the levels); always the tile lists and the chunk buffers (two chunks in flight, on
    the device and copied to the host; a render written to a file as it goes holds at most
    about a chunk of rows besides). The tree and the compiled program come on top; they do
    not grow with the image."""
    pixels = width * height
    tiles = -(-width // TILE) * -(-height // TILE)
    kinds = 1 + max_depth + num_lights + 1
    if refracts:
        kinds += max_depth * (2 + num_lights) + num_lights
    per_pixel = (2 * 3 * 4 if frame else 0) + (kinds * (len(COUNTERS) + 1) * 4 if stats else 0)
    chunk_pixels = max(1, min(chunk_tiles, tiles)) * PACKET
    per_chunk_pixel = 3 * 4 + kinds * (len(COUNTERS) + 1) * 4
    return pixels * per_pixel + tiles * 96 + 4 * chunk_pixels * per_chunk_pixel


def check_memory(
    width: int,
    height: int,
    max_depth: int,
    num_lights: int,
    chunk_tiles: int,
    *,
    stats: bool = True,
    frame: bool = True,
    refracts: bool = False,
) -> None:
    """Refuse a render whose :func:`render_memory` exceeds :func:`jaxrt._memory.machine_memory`."""
    need = render_memory(
        width,
        height,
        max_depth,
        num_lights,
        chunk_tiles,
        stats=stats,
        frame=frame,
        refracts=refracts,
    )
    have = _memory.machine_memory()
    if have is not None and need > have:
        gib = 1024**3
        held = "image and per-pixel ray statistics" if stats else "the image"
        raise SceneError(
            f"a {width}x{height} render with max_depth {max_depth} needs about "
            f"{need / gib:.1f} GiB of memory ({held}), more than this machine's "
            f"{have / gib:.1f} GiB; render smaller (--size, or width=/height=)"
            + (", or with fewer reflection levels (--depth, max_depth=)" if stats else "")
            + (
                ", or write it to an .exr as it renders (-o FILE.exr, run(output=))"
                if frame
                else ""
            )
        )
