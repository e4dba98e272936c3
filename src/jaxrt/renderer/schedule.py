"""The scheduler: every tunable of a render, and each choice it makes with its reason.

A frame is a recipe of passes (camera rays; per level, each light's shadow rays and the
reflected rays). For each pass the scheduler picks how its rays are traced: in 8x8 packets
(one tree walk per tile, its rays tested together) or one by one (each ray its own walk, lanes
refilled as rays finish), and whether sparse deep levels move to a compact chunk. A choice the
caller fixed (``camera_packets=True`` ...) is kept; the others follow the rules below. What
was chosen, and why, is ``result.schedule`` (:class:`Choice` per pass kind).

The measurements behind each constant are in ``docs/performance.md``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ..scene import Scene
from ._state import PACKET
from .options import RenderOptions

#: Images of at least this many pixels may trace rays in 8x8 packets by default: below it one
#: traversal program, compiled once, traces every ray of the frame (a packet traversal is a
#: compile of its own, about 2 s cold), and packets' gain is small on few pixels.
CAMERA_PACKETS_FROM = 512 * 512

#: ... camera rays go in packets only where the image has at least this many pixels per
#: primitive: where a tile's rays meet many primitives, a packet walks the union of their paths.
CAMERA_PACKETS_PIXELS = 2

#: Shadow rays of the camera hits go in packets when camera rays do and the image has at least
#: this many pixels per primitive: few primitives, large on screen, keep a tile's shadow rays
#: together; many small ones spread them.
SHADOW_PACKETS_PIXELS = 1024

#: The camera hits' reflected rays go in packets where shadow packets do and at most one
#: primitive in this many is a sphere: rays reflected off a flat triangle stay as coherent as
#: the camera rays, off a sphere they spread.
REFLECTION_PACKETS_SPHERES = 16

#: A level whose reflected rays number at most this fraction of a chunk's lanes on every
#: device goes, with every level below it, into a chunk this many times smaller: the shading
#: programs run over every lane of a chunk, cast or not, so a sparse deep level would cost as
#: much shading as the camera rays' level.
COMPACT_FRACTION = 4

#: Rays traced one by one in flight per device, at most (more leave a pass's tail to few busy
#: lanes, fewer pay a loop step's fixed cost over few rays).
PER_RAY_LANES = 2048


def lanes(width: int, rays: int, slots: int) -> int:
    """Rays in flight per device in a traversal of packets of ``width`` rays, for a chunk of
    ``rays`` rays per device: packets of 64 keep ``rays / 64`` within [512, ``slots`` * 64],
    rays one by one ``rays / 16`` within [512, :data:`PER_RAY_LANES`] (and ``slots`` * 64).

    Fewer lanes than that leave a loop step's fixed cost to few rays; more leave the pass's
    tail to few busy slots.
    """
    if width == 1:
        n = min(max(8 * PACKET, rays // 16), PER_RAY_LANES, slots * PACKET)
    else:
        n = min(max(8 * PACKET, rays // 64), slots * PACKET)
    return int(n - n % PACKET)


class Choice(NamedTuple):
    """One choice of the scheduler: what (``name``: camera_packets, reflection_packets,
    shadow_packets, compaction), the value taken, and why."""

    name: str
    value: bool
    why: str


@dataclasses.dataclass(frozen=True)
class Schedule:
    """How a frame's passes are traced.

    Attributes:
        camera_width: rays per packet of the camera rays (64: 8x8 packets, or 1).
        reflection_width: of the camera hits' reflected rays.
        shadow_width: of the camera hits' shadow rays.
        compact: sparse deep levels may move to a compact chunk (:data:`COMPACT_FRACTION`).
        choices: each choice with its reason, in the order above.
    """

    camera_width: int
    reflection_width: int
    shadow_width: int
    compact: bool
    choices: tuple[Choice, ...]

    def shadow_width_at(self, level: int, compacts: bool) -> int:
        """The width of level ``level``'s shadow rays in the full chunk. The camera hits' go
        as chosen; the reflections' hits are sparse, so theirs go one by one, except where
        the render compacts (``compacts``): then a level still in the full chunk was too
        dense for the compact one, and is dense enough for packets."""
        return self.shadow_width if level == 0 or compacts else 1

    def reflection_width_from(self, level: int, compacts: bool) -> int:
        """The width of the reflected rays of level ``level``'s hits in the full chunk (as
        :meth:`shadow_width_at`)."""
        return self.reflection_width if level == 0 or compacts else 1

    def describe(self) -> str:
        """The choices, one line each (``jaxrt render --verbose``)."""
        return "\n".join(f"{c.name} = {c.value}: {c.why}" for c in self.choices)


def plan(options: RenderOptions, scene: Scene) -> Schedule:
    """The schedule of a render of ``scene`` with (checked) ``options``."""
    pixels = options.width * options.height
    prims = max(scene.num_primitives, 1)
    per_prim = pixels / prims
    big = pixels >= CAMERA_PACKETS_FROM
    size = f"{options.width}x{options.height}"
    choices = []

    def choose(name, given, rule, why):
        if given is not None:
            choices.append(Choice(name, bool(given), "given"))
            return bool(given)
        choices.append(Choice(name, bool(rule), why))
        return bool(rule)

    camera = choose(
        "camera_packets",
        options.camera_packets,
        big and pixels >= CAMERA_PACKETS_PIXELS * scene.num_primitives,
        f"{size}, {per_prim:.3g} pixels per primitive (packets from "
        f"{CAMERA_PACKETS_FROM} pixels and {CAMERA_PACKETS_PIXELS} per primitive)",
    )
    few = pixels >= SHADOW_PACKETS_PIXELS * prims
    spheres = scene.num_spheres
    flat = spheres * REFLECTION_PACKETS_SPHERES <= scene.num_primitives
    reflection = choose(
        "reflection_packets",
        options.reflection_packets,
        camera and few and flat,
        f"camera packets {camera}, {per_prim:.3g} pixels per primitive (packets from "
        f"{SHADOW_PACKETS_PIXELS}), {spheres} spheres of {scene.num_primitives} primitives",
    )
    shadow = choose(
        "shadow_packets",
        options.shadow_packets,
        camera and few,
        f"camera packets {camera}, {per_prim:.3g} pixels per primitive (packets from "
        f"{SHADOW_PACKETS_PIXELS})",
    )
    mirrors = bool(np.any(scene.materials.ks > 0))
    compact = choose(
        "compaction",
        options.compaction,
        big and options.max_depth >= 2 and mirrors,
        f"{size}, max_depth {options.max_depth}, reflecting materials {mirrors}",
    )
    width = {True: PACKET, False: 1}
    return Schedule(width[camera], width[reflection], width[shadow], compact, tuple(choices))
