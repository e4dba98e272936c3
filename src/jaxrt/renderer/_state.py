"""The typed state a render's device programs pass one another, and how each is split over
the devices.

A chunk of tiles is (P, 64) lanes per array: one row per 8x8 tile, one lane per pixel. Every
program of a render runs split over this process's devices along P (``shard_map``); the
``*_SPEC`` values below are the splits the programs declare, one per NamedTuple.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .. import devices
from ..camera import TILE
from ..primitives import HitPrims, PrimTable, Surface
from ..shade import LightTable, MaterialTable, ShadingPoint, TransmissionTable
from ..traverse import COUNTERS, Counters, Rays
from ..tree import FrozenTree

#: Rays per packet: one 8x8 tile.
PACKET = TILE * TILE


class View(NamedTuple):
    """The camera rays' inputs: the camera (:func:`jaxrt.camera.camera_basis`) and the image
    size (width, height)."""

    basis: jax.Array
    size: jax.Array


class Surfaces(NamedTuple):
    """What shading a hit reads besides its primitive's entries (:class:`HitPrims`): the
    materials, and the scene's size (:meth:`~jaxrt.scene.Scene.size`, for offsets)."""

    materials: MaterialTable
    scene_size: jax.Array


class Sky(NamedTuple):
    """What a pixel shows besides direct light: the ambient term and the background colour."""

    ambient: jax.Array
    background: jax.Array


class Frame(NamedTuple):
    """What every chunk of a frame reads (replicated on every device), in the parts that each
    program takes (so that a scene of another size recompiles only the programs that read
    its primitives or tree)."""

    tree: FrozenTree | None
    prims: PrimTable
    view: View
    surfaces: Surfaces
    lights: LightTable
    sky: Sky
    transmission: TransmissionTable | None  # None: no material transmits


class Pass(NamedTuple):
    """One tracing pass of a chunk: hits, per-ray counters, and the packet-level counters
    (packets traced, their loop iterations, idle slot-iterations), (1, 3) per device."""

    t: jax.Array
    prim: jax.Array
    stats: Counters
    packets: jax.Array


class Bounce(NamedTuple):
    """The rays of one level of the recursion (primary: level 0), as shading needs them."""

    o: tuple  # (x, y, z) origins, (P, 64)
    d: tuple  # (x, y, z) unit directions, (P, 64)
    active: jax.Array  # the level's ray was cast
    weight: jax.Array  # product of the Ks (reflected) and T (refracted) of the bounces to here


class Next(NamedTuple):
    """The next level's rays as the shading program gives them: their origins (the level's
    points pushed off the surface, ``ShadingPoint.origin`` for reflected rays,
    ``Transmitted.origin`` for refracted ones) and their far ends +inf (``Zeros.far``) are
    added by :func:`next_level` on the host, so that no program writes an array twice."""

    d: tuple  # (x, y, z) unit directions, (P, 64)
    active: jax.Array  # the ray is cast
    weight: jax.Array  # product of the Ks and T of the bounces that lead to it
    tmin: jax.Array  # 0 where cast, +inf where not


def next_level(origin: tuple, nxt: Next, far) -> tuple[Bounce, Rays]:
    """The next level's :class:`Bounce` and rays (arrays, or their shapes) from ``origin``
    (x, y, z)."""
    bounce = Bounce(origin, nxt.d, nxt.active, nxt.weight)
    return bounce, Rays(*origin, *nxt.d, nxt.tmin, far)


class KindOut(NamedTuple):
    """One ray kind's statistics from a chunk: per-ray counters and rays cast, (P, 64), and
    the packet counters, (1, 3) per device (so that the devices' rows stack up)."""

    stats: Counters
    rays: jax.Array
    packets: jax.Array


class ChunkOut(NamedTuple):
    """What a chunk's passes leave: the colour, (3, P, 64), and the statistics. A level's
    rays are of the kind of their last bounce: reflection level k holds every path of k
    bounces that ends with a reflection (several rays a pixel where glass splits paths)."""

    color: jax.Array
    traced: tuple  # KindOut of the primary rays, then each reflection level
    shadow: tuple  # KindOut per light, at the hits of primary and reflected rays
    refracted: tuple = ()  # KindOut per refraction level (empty: no material transmits)
    refracted_shadow: tuple = ()  # per refraction level, KindOut per light at its hits


class Zeros(NamedTuple):
    """Zero arrays of a chunk's shape, made once per render on the host (no program needed):
    the colour and each level's direct light start from ``color``, each light's shadow-ray
    statistics from ``kind``."""

    color: jax.Array  # (3, P, 64) float32
    kind: KindOut
    root: jax.Array  # (P, 64) int32, -1: rays traced one by one start at the root
    far: jax.Array  # (P, 64) float32 +inf: the reflected rays' far ends
    one: jax.Array | None = None  # (P, 64) float32 1: a shadow ray's light before any glass

    @classmethod
    def make(cls, packets: int, n_dev: int, counted: bool, ones: bool = False) -> Zeros:
        """The zeros of a chunk of ``packets`` rows of 64 lanes, split over ``n_dev``
        devices; ``counted``: with the per-ray counters; ``ones``: with ``one`` (shadow rays
        through glass, ``RenderOptions.transmissive_shadows``)."""
        zero = np.zeros((packets, PACKET), np.int32)
        return cls(
            jax.device_put(
                np.zeros((3, packets, PACKET), np.float32),
                NamedSharding(devices.mesh(), SPLIT3),
            ),
            devices.split(
                KindOut(
                    Counters(*(zero for _ in COUNTERS)) if counted else None,
                    zero,
                    np.zeros((n_dev, 3), np.int32),
                )
            ),
            devices.split(np.full((packets, PACKET), -1, np.int32)),
            devices.split(np.full((packets, PACKET), np.inf, np.float32)),
            devices.split(np.ones((packets, PACKET), np.float32)) if ones else None,
        )

    def no_pass(self) -> Pass:
        """A :class:`Pass` that found nothing and counted nothing (sums of passes start
        here)."""
        return Pass(self.far, self.root, self.kind.stats, self.kind.packets)


REP, SPLIT, SPLIT3 = P(), P(devices.AXIS), P(None, devices.AXIS)
RAYS_SPEC = Rays(*(SPLIT for _ in Rays._fields))
PASS_SPEC = KIND_SPEC = SPLIT  # every field (counters None without statistics) split alike
BOUNCE_SPEC = Bounce((SPLIT,) * 3, (SPLIT,) * 3, SPLIT, SPLIT)
NEXT_SPEC = Next((SPLIT,) * 3, SPLIT, SPLIT, SPLIT)
HIT_SPEC = HitPrims(SPLIT3, SPLIT3, SPLIT)
POINT_SPEC = ShadingPoint(
    Surface(*(SPLIT for _ in Surface._fields)),
    (SPLIT,) * 3,
    (SPLIT,) * 3,
    MaterialTable(SPLIT3, SPLIT, SPLIT, SPLIT),
    SPLIT,
)
