"""``render(scene)``: a Whitted ray tracer over ray packets, driven pass by pass from Python.

Per pixel (see the README for the exact model):

1. a primary ray through the pixel centre; at its nearest hit,
2. one shadow ray per light that faces the surface, between the hit point and the light (any
   hit; traced one by one from the point, in packets from the light, their shared origin);
3. Lambert ``Kd * colour * I * max(0, N.L)`` plus Phong ``Ks * I * max(0, R.V)^shine`` for each
   light that reaches the point (``I``: the light's intensity);
4. where ``Ks > 0``, a reflected ray whose colour is added weighted by ``Ks``; a ray that hits
   nothing returns the background colour.

``max_depth`` counts reflected rays after the primary hit: 3 (the paper's "third level") means
the primary ray and up to three bounces, each with its shadow rays.

The driver (:class:`PreparedRender`) resolves the accel, plans chunks of tiles (one tile of
8x8 pixels is one packet), so memory stays bounded for any image size, and compiles a render's
programs once (:meth:`PreparedRender.compile`): the traversal (:func:`_trace_program`: one
executable for rays traced one by one, closest-hit or any-hit chosen at run time, and one for
camera rays in 8x8 packets) and six small programs: camera rays (:func:`_primary_program`),
the primitives' entries at a level's hits (:func:`_hit_program`), shading the hits and
making their reflected rays (:func:`_shade_program`), a light's
shadow rays (:func:`_shadow_program`) and direct light (:func:`_light_program`), and
compositing a level into the pixels (:func:`_composite_program`). Per chunk the recursion is
unrolled in Python (:meth:`PreparedRender._render_chunk`): for each level, trace, shade, then
each light's shadow rays and direct light, composite, and reflect; a level whose hits reflect
nothing ends it. Each program runs split over the devices (``shard_map``).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from . import _memory, devices
from ._padding import bucket_size
from .accel import ACCELS, Accel, TraceConfig, build, cast, locate, outside_pass
from .camera import TILE, camera_basis, primary_rays, tile_order
from .errors import MAX_IMAGE_SIDE, SceneError
from .primitives import HitPrims, PrimTable, Surface, surface_of
from .processes import ProcessError, gather, share
from .scene import Scene
from .shade import (
    LightTable,
    MaterialTable,
    ShadingPoint,
    direct_light,
    reflect,
    sample_light,
    shading_point,
)
from .stats import KindStats, PacketCounts, RenderStats
from .traverse import COUNTERS, Counters, Rays, prefix_count
from .tree import FrozenTree, TreeStats

__all__ = ["RenderResult", "PreparedRender", "render", "prepare_render"]

PACKET = TILE * TILE

#: Images of at least this many pixels trace their camera rays in 8x8 packets by default
#: (``render(camera_packets=None)``); smaller ones per ray, with the other rays' program.
CAMERA_PACKETS_FROM = 512 * 512

#: ... and only where the image has at least this many pixels per primitive: where a tile's
#: rays meet many primitives, a packet walks the union of their paths. 1024x1024, KD, the
#: camera rays' traversal in a frame, packets against one by one (2026-12-14): the
#: sphereflake at size factor 6 (1.75 pixels per primitive) 1.10 against 0.85 s (frame 6.3
#: -> 5.9 s one by one), the tree at size factor 13 (1.45) 1.34 against 0.95 s; but the tree
#: at 12 (2.9) 0.93 against 0.98 s, at 11 (5.8) 0.69 against 0.92 s, the sphereflake at 5 (16)
#: 0.52 against 0.78 s.
CAMERA_PACKETS_PIXELS = 2

#: Shadow rays go in 8x8 packets by default (``render(shadow_packets=None)``) when camera rays
#: do and the image has at least this many pixels per primitive: few primitives, large on
#: screen, keep a tile's shadow rays together. At 1024x1024 (execute, KD, 2026-12-13): ships
#: (1,017 primitives) 3.52 -> 2.68 s, sphereflake SF2 (93) 4.17 -> 2.89 s, SF3 (822) 5.17 ->
#: 5.17 s, but SF4 (7,383) 6.39 -> 8.93 s and the tree at SF11 (180,182) 4.45 -> 5.56 s.
#: (The tree wins at SF9, 45,014 primitives, 3.77 -> 3.33 s: its shadow rays cross foliage
#: only near the tree; no single count fits both scenes, so the rule stays on the safe side.)
#: Only the camera hits' shadow rays go in packets: the hits of reflected rays are sparse
#: (ships: 56, 12 and 3 % of the pixels at levels 1 to 3) and a packet of a few live rays
#: walks the tree as one of 64; one by one, ships' shadow rays of levels 2 and 3 took 0.08
#: and 0.06 s against 0.16 and 0.13 s in packets (level 1: 0.26 s either way).
SHADOW_PACKETS_PIXELS = 1024

#: The camera hits' reflected rays go in 8x8 packets by default (``render(reflection_packets=
#: None)``) where shadow packets do and at most one primitive in this many is a sphere: a
#: tile's rays reflected off one flat triangle stay together, off a sphere they spread.
#: 1024x1024, KD, every call waited for (2026-12-14): ships (13 spheres of 1,017 primitives)
#: 2.21-2.30 -> 2.08 s (its first reflections 0.42 -> 0.25 s); but the sphereflake at size
#: factor 3 (822 primitives, 820 spheres) 3.04 -> 3.15 s (0.21 -> 0.43 s), at 2 (93, 91
#: spheres) 2.39-2.49 -> 2.33 s. Deeper reflections are sparse: one by one on ships' levels
#: 2 and 3 0.09 + 0.04 s, in packets 0.16 + 0.12 s. The price is a traversal program of its
#: own (packets whose rays have origins of their own): ships' frame compiles in 6.9 s cold
#: instead of 4.8 s, 1.26 s instead of 1.03 s from the persistent cache.
REFLECTION_PACKETS_SPHERES = 16


#: A level whose reflected rays (traced one by one) number at most this fraction of a chunk's
#: pixels on every device goes, with every level below it, into a chunk this many times
#: smaller (``render(compaction=None)``): the shading programs run over a chunk's every lane,
#: cast or not, and a per-ray traversal deals out every lane, so that ships' level 3 (3 % of
#: the pixels) cost as much shading as level 0. The compact chunk's colour and statistics
#: are added back into the chunk's at the end.
COMPACT_FRACTION = 4


@dataclasses.dataclass
class RenderResult:
    """What :func:`render` returns.

    Attributes:
        image: linear RGB, float32, shape (H, W, 3).
        timings: seconds: ``build`` (tree), ``compile`` (jit lowering and compilation, 0 when the
            compiled function was cached), ``execute`` (tracing and shading), ``total``.
        stats: with ``render(..., stats=True)``, the traversal statistics per ray kind
            (:class:`~jaxrt.stats.RenderStats`: ``primary``, ``reflections[k]``, ``shadow``,
            ``shadow_per_light[i]``, each with (H, W) counter arrays, rays per pixel, totals
            and packet counters); None otherwise.
        tree_stats: the acceleration structure's :class:`~jaxrt.tree.TreeStats`.
        rays: the rays cast (camera, reflected and shadow rays), with or without statistics.

    In Jupyter a result shows as its image (sRGB).
    """

    image: np.ndarray
    timings: dict
    stats: RenderStats | None
    tree_stats: TreeStats
    rays: int

    def _repr_png_(self) -> bytes:
        """The image as PNG bytes (sRGB, 8 bits), for notebooks."""
        import io

        from PIL import Image

        from .io.image import srgb_encode

        pixels = np.clip(np.round(srgb_encode(self.image) * 255.0), 0, 255).astype(np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(pixels, "RGB").save(buffer, format="PNG")
        return buffer.getvalue()


class RenderSettings(NamedTuple):
    """The static settings of a render (hashable: the compiled programs depend on them)."""

    trace: TraceConfig
    depth: int
    shadows: bool
    camera_width: int  # packet width of camera rays (64 or 1)
    reflection_width: int  # packet width of reflected rays (64 or 1)
    shadow_width: int  # packet width of shadow rays (64 or 1)
    slots: int  # at most this many packets of 64 rays in flight per device (see _lanes)
    stats: bool  # count the per-ray traversal statistics
    progress: bool  # show a progress bar
    compact: bool = False  # sparse deep levels in a compact chunk (COMPACT_FRACTION)


class _View(NamedTuple):
    """The camera rays' inputs: the camera (:func:`jaxrt.camera.camera_basis`) and the image
    size (width, height)."""

    basis: jax.Array
    size: jax.Array


class _Surfaces(NamedTuple):
    """What shading a hit reads besides its primitive's entries (:class:`HitPrims`): the
    materials, and the scene's size (:meth:`~jaxrt.scene.Scene.size`, for offsets)."""

    materials: MaterialTable
    scene_size: jax.Array


class _Sky(NamedTuple):
    """What a pixel shows besides direct light: the ambient term and the background colour."""

    ambient: jax.Array
    background: jax.Array


class _Frame(NamedTuple):
    """What every chunk of a frame reads (replicated on every device), in the parts that each
    program takes (so that a scene of another size recompiles only the programs that read
    its primitives or tree)."""

    tree: FrozenTree | None
    prims: PrimTable
    view: _View
    surfaces: _Surfaces
    lights: LightTable
    sky: _Sky


class _Pass(NamedTuple):
    """One tracing pass of a chunk: hits, per-ray counters, and the packet-level counters
    (packets traced, their loop iterations, idle slot-iterations), (1, 3) per device."""

    t: jax.Array
    prim: jax.Array
    stats: Counters
    packets: jax.Array


class _Bounce(NamedTuple):
    """The rays of one level of the recursion (primary: level 0), as shading needs them."""

    o: tuple  # (x, y, z) origins, (P, 64)
    d: tuple  # (x, y, z) unit directions, (P, 64)
    active: jax.Array  # the level's ray was cast
    weight: jax.Array  # product of the Ks of the reflections that led here


class _Next(NamedTuple):
    """The next level's rays as the shading program gives them: their origins are the
    level's points (``ShadingPoint.origin``) and their far ends +inf (``_Zeros.far``), which
    :func:`_next_level` adds on the host, so that no program writes an array twice."""

    d: tuple  # (x, y, z) unit directions, (P, 64)
    active: jax.Array  # the ray is cast
    weight: jax.Array  # product of the Ks of the reflections that lead to it
    tmin: jax.Array  # 0 where cast, +inf where not


def _next_level(point: ShadingPoint, nxt: _Next, far) -> tuple[_Bounce, Rays]:
    """The next level's :class:`_Bounce` and rays (arrays, or their shapes)."""
    bounce = _Bounce(point.origin, nxt.d, nxt.active, nxt.weight)
    return bounce, Rays(*point.origin, *nxt.d, nxt.tmin, far)


class _KindOut(NamedTuple):
    """One ray kind's statistics from a chunk: per-ray counters and rays cast, (P, 64), and
    the packet counters, (1, 3) per device (so that the devices' rows stack up)."""

    stats: Counters
    rays: jax.Array
    packets: jax.Array


class _ChunkOut(NamedTuple):
    """What a chunk's passes leave: the colour, (3, P, 64), and the statistics."""

    color: jax.Array
    traced: tuple  # _KindOut of the primary rays, then each reflection level
    shadow: tuple  # _KindOut per light, summed over the levels (empty without shadows)


# The programs of a render, each compiled once and shared by every pass and level that needs
# it: the traversal (one executable per packet width, closest-hit or any-hit chosen at run
# time) and six small shading programs (and, for rays from points traced one by one, the one
# that finds the points' leaves). Each runs split over the devices (shard_map): a
# device traces and shades its share of the chunk's tiles, dealt out in turn, on its core.
# Only the traversal, the hits' gather (_hit_program) and the points' leaves (_locate_program)
# read the tree or the primitive table, so only they are compiled again for a scene of another
# size bucket.

_REP, _SPLIT, _SPLIT3 = P(), P(devices.AXIS), P(None, devices.AXIS)
_RAYS = Rays(*(_SPLIT for _ in Rays._fields))
_PASS = _KIND = _SPLIT  # every field (counters None without statistics) split alike
_BOUNCE = _Bounce((_SPLIT,) * 3, (_SPLIT,) * 3, _SPLIT, _SPLIT)
_NEXT = _Next((_SPLIT,) * 3, _SPLIT, _SPLIT, _SPLIT)
_HIT = HitPrims(_SPLIT3, _SPLIT3, _SPLIT)
_POINT = ShadingPoint(
    Surface(*(_SPLIT for _ in Surface._fields)),
    (_SPLIT,) * 3,
    (_SPLIT,) * 3,
    MaterialTable(_SPLIT3, _SPLIT, _SPLIT, _SPLIT),
    _SPLIT,
)


def _program(body, in_specs, out_specs, *, shading=True):
    """``body`` jitted and split over the devices (the cached ``_*_program`` functions take
    the device count only so that it is part of their cache keys). ``shading``: a program of
    a few passes over the rays, compiled for a short compile (:data:`_SHADING_OPTIONS`)."""
    fn = jax.jit(
        jax.shard_map(
            body, mesh=devices.mesh(), in_specs=in_specs, out_specs=out_specs, check_vma=False
        )
    )
    if shading:
        _SHADING.add(fn)
    _OUT_SPECS[fn] = out_specs
    return fn


#: XLA-CPU compiler options for the shading programs: XLA's older kernel emitter compiles a
#: kernel in about a third of the time of its newer one (15 ms of CPU per kernel, whatever its
#: size), and the shading programs have ~70 kernels that each run once or a few times per
#: level; it made the tree's frame compile 0.6 s shorter and its execute no slower. The
#: traversal keeps the newer emitter: its loop runs 1.7x slower with the older one.
_SHADING_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_SHADING: set = set()
_OUT_SPECS: dict = {}  # each program's out_specs (the split of its outputs)


def _compile(lowered, shading: bool):
    """``lowered.compile()``, with :data:`_SHADING_OPTIONS` for a shading program on CPU
    (a JAX that does not know the option compiles with its defaults)."""
    if shading and devices.platform() == "cpu":
        try:
            return lowered.compile(compiler_options=_SHADING_OPTIONS)
        except Exception as e:  # noqa: BLE001 (XLA raises its own runtime error type)
            if "compile option" not in str(e):
                raise
    return lowered.compile()


@functools.cache
def _trace_program(
    config: TraceConfig, width: int, lanes: int, any_hit, counters: bool, n_devices: int
):
    """The traversal: (tree, rows, rays, any_hit) -> :class:`_Pass`; ``width`` 64 keeps the
    tiles as packets, 1 traces per ray; ``lanes`` rays in flight per device; ``counters``
    False leaves the per-ray counters out of the loop (a render without statistics).

    ``any_hit`` None takes closest-hit or any-hit from the ``any_hit`` argument at run time (one
    executable for reflected and shadow rays; measured at 1-2 % slower per ray than a loop
    specialised for one or the other); True or False specialises the loop (packets: a run-time
    choice cost 15 % on camera rays) and ignores the argument. Traced one by one, the rays
    also take the leaf each starts in (``start``: :func:`_locate_program`, or -1 for the root)
    after ``any_hit``."""

    def body(tree, rows, rays, flag, *extra):
        start = extra[0] if width == 1 else None
        prior = extra[1:] if width == 1 else extra
        r = cast(
            tree,
            rows,
            rays,
            config,
            any_hit=flag[()] if any_hit is None else any_hit,
            packet_width=width,
            slots=lanes // width,
            counters=counters,
            prior=prior[0] if prior else None,
            start=start,
        )
        if counters:
            steps = r.steps
            packets = jnp.stack([jnp.sum((steps > 0).astype(jnp.int32)), jnp.sum(steps), r.idle])
        else:  # nothing counted: no reductions to compile (they were 7 kernels)
            packets = jnp.zeros((3,), jnp.int32)
        return _Pass(r.t, r.prim, r.stats, packets[None])

    specs = (_REP, _REP, _RAYS, _REP) + ((_SPLIT,) if width == 1 else ())
    specs += ((_SPLIT, _SPLIT),) if config.outside else ()
    return _program(body, specs, _PASS, shading=False)


@functools.cache
def _locate_program(n_devices: int):
    """The leaf that holds each of a level's points, where its reflected and shadow rays
    start: (tree, point origins) -> (P, 64) int32 (-1 outside the tree). One descent per
    point serves every ray from it (each light's shadow ray and the reflected ray), instead
    of a loop step per level for each ray."""

    def body(tree, origin):
        return locate(tree, *origin)

    # XLA's newer kernel emitter (as the traversal): a descent 15 % faster (balls 0.175 ->
    # 0.145 s a frame), a small compile either way.
    return _program(body, (_REP, (_SPLIT,) * 3), _SPLIT, shading=False)


@functools.cache
def _outside_program(config: TraceConfig, n_devices: int):
    """The rays' test against the primitives outside the tree (``config.outside``):
    (tree, rows, rays) -> (the rays' far ends cut at their hits, the hits) for the traversal
    to merge. A program of its own, so that the traversal's loop compiles one test only."""

    def body(tree, rows, rays):
        cut, prior = outside_pass(tree, rows, rays, config)
        # Only the new far ends: the other fields are the rays' own (a copy of each cost the
        # sphereflake's frame ~0.1 s).
        return cut.tmax, prior

    # XLA's newer kernel emitter (as the traversal): the test runs in half the time (the
    # sphereflake's frame: 0.22 -> 0.12 s over its 12 shadow passes), a small compile.
    return _program(body, (_REP, _REP, _RAYS), (_SPLIT, (_SPLIT, _SPLIT)), shading=False)


@functools.cache
def _primary_program(per_ray: bool, n_devices: int):
    """Camera rays of a chunk's tiles: (view, tiles) -> (rays, their :class:`_Bounce`).
    Traced per ray, their origins come per ray (the layout of reflected rays, so that one
    traversal executable serves both); in packets, one per packet (the shared camera origin
    saves work in the loop)."""

    def body(view: _View, tiles):
        width, height = view.size[0], view.size[1]
        ox, oy, oz, dx, dy, dz, valid, _, _ = primary_rays(view.basis, tiles, width, height)
        shape = dx.shape
        o = tuple(jnp.broadcast_to(c, shape) for c in (ox, oy, oz))
        inf = jnp.full(shape, jnp.inf, jnp.float32)
        rays = Rays(*(o if per_ray else (ox, oy, oz)), dx, dy, dz, jnp.where(valid, 0.0, inf), inf)
        weight = jnp.where(valid, 1.0, 0.0).astype(jnp.float32)
        return rays, _Bounce(o, (dx, dy, dz), valid, weight)

    return _program(body, (_REP, _SPLIT), (_RAYS, _BOUNCE))


@functools.cache
def _hit_program(n_devices: int):
    """The primitive table's entries at a pass's hits: (prims, prim) -> :class:`HitPrims`,
    one column per ray ((12 or 9, P * 64); the material (P * 64,)), split over the devices
    along the rays. The one shading step that reads the table: a
    scene of another size recompiles only this gather (and the traversal), not the shading."""

    def body(prims: PrimTable, prim):
        return prims.at(prim.reshape(-1))

    return _program(body, (_REP, _SPLIT), _HIT)


@functools.cache
def _shade_program(n_devices: int):
    """A level's hits ready for shading, and the reflected rays of the next level:
    (surfaces, bounce, pass, its :class:`HitPrims`) -> (point, :class:`_Next`, the level's
    :class:`_KindOut`, how many reflected rays are cast (1,) per device)."""

    def body(surfaces: _Surfaces, b: _Bounce, r: _Pass, at: HitPrims):
        shape = r.t.shape
        hit = b.active & (r.prim >= 0)
        flat = lambda a: a.reshape(-1)  # noqa: E731
        surf = surface_of(at, *map(flat, b.o), *map(flat, b.d), flat(r.t))
        surf = jax.tree.map(lambda a: a.reshape(shape), surf)
        point = shading_point(surf, r.t, b.d, surfaces.materials, hit, surfaces.scene_size)
        # Reflected rays where the surface is specular.
        active = hit & (point.material.ks > 0.0)
        weight = b.weight * jnp.where(active, point.material.ks, 0.0)
        d = reflect(*b.d, surf.nx, surf.ny, surf.nz)
        nxt = _Next(d, active, weight, jnp.where(active, 0.0, jnp.inf))
        kind = _KindOut(r.stats, b.active.astype(jnp.int32), r.packets)
        return point, nxt, kind, jnp.sum(active.astype(jnp.int32))[None]

    outs = (_POINT, _NEXT, _KIND, _SPLIT)
    return _program(body, (_REP, _BOUNCE, _PASS, _HIT), outs)


@functools.cache
def _shadow_program(per_ray: bool, n_devices: int):
    """Shadow rays between light ``i`` and the points that it faces: (lights, point, i) ->
    rays, any hit before the far end counting. Traced per ray, a ray starts at the point (its
    origin pushed off the surface) and ends at the light: an occluder near the point is met
    first (in a 512x512 frame the sphereflake's shadow rays take 6 % fewer loop iterations
    than from the light, the tree's 1 %); the layout of reflected rays, so that one traversal
    executable serves both. In packets, from the light (one origin per packet, as camera
    rays) to the point, stopping just short of it."""

    def body(lights: LightTable, point: ShadingPoint, i):
        lp, lc = lights.position[:, i], lights.color[:, i]
        light = sample_light(point, lp, lc)
        shape = point.hit.shape
        tmin = jnp.where(light.facing, 0.0, jnp.inf)
        if per_ray:
            d = tuple(jnp.broadcast_to(lp[k], shape) - point.origin[k] for k in range(3))
            return Rays(*point.origin, *d, tmin, jnp.ones(shape, jnp.float32))
        at_light = [jnp.broadcast_to(lp[k], (shape[0], 1)) for k in range(3)]
        d = tuple(point.origin[k] - lp[k] for k in range(3))
        return Rays(*at_light, *d, tmin, jnp.full(shape, 1.0 - 1e-6, jnp.float32))

    return _program(body, (_REP, _POINT, _REP), _RAYS)


@functools.cache
def _light_program(shadows: bool, n_devices: int):
    """Light ``i``'s direct light added at the points, and its shadow rays' statistics added
    to the light's: (lights, point, i, direct, [shadow pass, statistics]) -> direct[, stats]."""

    def body(lights: LightTable, point: ShadingPoint, i, direct, *shadow):
        lp, lc = lights.position[:, i], lights.color[:, i]
        light = sample_light(point, lp, lc)
        visible = light.facing
        if shadows:
            r, acc = shadow
            visible = light.facing & (r.prim < 0)
        contrib = direct_light(point, light, lc, visible)
        direct = jnp.stack([a + b for a, b in zip(direct, contrib, strict=True)])
        if not shadows:
            return direct
        counted = None if r.stats is None else zip(acc.stats, r.stats, strict=True)
        acc = _KindOut(
            None if counted is None else Counters(*(a + c for a, c in counted)),
            acc.rays + light.facing.astype(jnp.int32),
            acc.packets + r.packets,
        )
        return direct, acc

    ins = (_REP, _POINT, _REP, _SPLIT3) + ((_PASS, _KIND) if shadows else ())
    outs = (_SPLIT3, _KIND) if shadows else _SPLIT3
    return _program(body, ins, outs)


@functools.cache
def _composite_program(n_devices: int):
    """A level's local colour (direct light plus ambient, or the background on a miss),
    weighted by its reflection weight, added to the pixels: (sky, point, bounce, direct,
    color) -> color."""

    def body(sky: _Sky, point: ShadingPoint, b: _Bounce, direct, color):
        mat = point.material
        out = []
        for k in range(3):
            local = jnp.where(
                point.hit, direct[k] + sky.ambient * mat.kd * mat.color[k], sky.background[k]
            )
            out.append(color[k] + jnp.where(b.active, b.weight * local, 0.0))
        return jnp.stack(out)

    return _program(body, (_REP, _POINT, _BOUNCE, _SPLIT3, _SPLIT3), _SPLIT3)


@functools.cache
def _compact_program(capacity: int, n_devices: int):
    """A level's reflected rays that are cast, moved to the front of a smaller chunk:
    (bounce, start leaves) of (P, 64) per device -> the same of (``capacity`` / 64, 64),
    the rays' near ends (0, +inf for padding), and each lane's place in the chunk it came
    from (:func:`_merge_program`'s ``lanes``; the chunk's lane count for padding). The caller
    checks that no device has more than ``capacity`` rays cast (more would be dropped); the
    rays' origins and directions are the bounce's, their far ends +inf (:func:`_next_level`)."""

    def body(b: _Bounce, start):
        cast_ = b.active.reshape(-1)
        n = cast_.shape[0]
        # Where each cast ray goes, and which ray each compact lane takes (then one gather
        # per array: cheaper than a scatter each).
        dest = jnp.where(cast_, prefix_count(cast_) - 1, capacity)
        lanes = jnp.full((capacity,), n, jnp.int32)
        lanes = lanes.at[dest].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
        shape = (capacity // PACKET, PACKET)
        active = (lanes < n).reshape(shape)

        def take(a):
            return a.reshape(-1)[jnp.minimum(lanes, n - 1)].reshape(shape)

        weight = jnp.where(active, take(b.weight), 0.0)
        bounce = _Bounce(tuple(map(take, b.o)), tuple(map(take, b.d)), active, weight)
        tmin = jnp.where(active, 0.0, jnp.inf)
        return bounce, tmin, jnp.where(active, take(start), -1), lanes.reshape(shape)

    return _program(body, (_BOUNCE, _SPLIT), (_BOUNCE, _SPLIT, _SPLIT, _SPLIT))


@functools.cache
def _merge_program(spec, n_devices: int):
    """What compact levels left (colour, or a :class:`_KindOut`), added into the chunk's:
    (chunk's, compact, lanes) -> chunk's. ``spec``: the split of the arrays (the colour's
    leads with its 3 channels). Per-lane arrays add at ``lanes`` (from
    :func:`_compact_program`), arrays of the same shape (packet counters) as they are."""

    def body(full, part, lanes):
        def add(f, c):
            if f.shape == c.shape:
                return f + c
            lead = f.shape[: f.ndim - 2]
            flat = f.reshape(*lead, -1).at[..., lanes.reshape(-1)]
            return flat.add(c.reshape(*lead, -1), mode="drop").reshape(f.shape)

        return jax.tree.map(add, full, part)

    return _program(body, (spec, spec, _SPLIT), spec)


class _Compact(NamedTuple):
    """The programs of the compact levels (:data:`COMPACT_FRACTION`): the same programs as
    the full chunk's, compiled for the compact chunk's shape, with rays one by one."""

    compact: object  # _compact_program
    trace: object  # reflected and shadow rays, one by one
    outside: object | None
    hit: object
    shade: object
    locate: object | None
    shadow: object | None
    light: object
    composite: object
    merge_color: object
    merge_kind: object


class _Programs(NamedTuple):
    """The compiled programs of one render (see :meth:`PreparedRender.compile`); the three
    traversals are often one and the same executable (shadow rays in packets trace like camera
    rays, reflections and shadow rays per ray alike)."""

    primary: object
    trace_primary: object  # camera rays in 8x8 packets
    trace_reflected: object | None  # None without reflections
    trace_shadow: object | None  # None without shadows
    outside_primary: object | None  # the rays' test against primitives outside the tree,
    outside_reflected: object | None  # before each traversal (None: the tree holds every
    outside_shadow: object | None  # primitive, or no such rays)
    hit: object
    shade: object
    locate: object | None  # None: no tree, or no rays from the points traced one by one
    shadow: object | None
    light: object
    composite: object
    # The rays from reflections' hits, one by one where the camera hits' go in packets (None:
    # the camera hits' programs serve, or there are no such rays): see SHADOW_PACKETS_PIXELS.
    deep_shadow: object | None = None
    trace_deep_shadow: object | None = None
    outside_deep_shadow: object | None = None
    trace_deep_reflected: object | None = None
    outside_deep_reflected: object | None = None
    # The compact levels' programs (None: no compact levels; see COMPACT_FRACTION).
    compact: _Compact | None = None


class _Zeros(NamedTuple):
    """Zero arrays of a chunk's shape, made once per render on the host (no program needed):
    the colour and each level's direct light start from ``color``, each light's shadow-ray
    statistics from ``kind``."""

    color: jax.Array  # (3, P, 64) float32
    kind: _KindOut
    root: jax.Array  # (P, 64) int32, -1: rays traced one by one start at the root
    far: jax.Array  # (P, 64) float32 +inf: the reflected rays' far ends

    @classmethod
    def make(cls, packets: int, n_dev: int, counted: bool) -> _Zeros:
        """The zeros of a chunk of ``packets`` rows of 64 lanes, split over ``n_dev``
        devices; ``counted``: with the per-ray counters."""
        zero = np.zeros((packets, PACKET), np.int32)
        return cls(
            jax.device_put(
                np.zeros((3, packets, PACKET), np.float32),
                NamedSharding(devices.mesh(), _SPLIT3),
            ),
            devices.split(
                _KindOut(
                    Counters(*(zero for _ in COUNTERS)) if counted else None,
                    zero,
                    np.zeros((n_dev, 3), np.int32),
                )
            ),
            devices.split(np.full((packets, PACKET), -1, np.int32)),
            devices.split(np.full((packets, PACKET), np.inf, np.float32)),
        )


# Programs compiled in this process, by program and argument shapes: the compile (running
# in a worker thread) and the program's outputs as :func:`_abstract` gives them.
_COMPILED: dict = {}
_compile_pool = None


def _program_for(fn, *args):
    """Start compiling ``fn`` for ``args`` (arrays or their shapes), unless it was compiled in
    this process before; returns (the compile's future, the outputs' shapes and splits).

    Tracing and lowering run here (they hold the GIL); XLA's compile runs in one of two
    worker threads, so that the next program is traced while the last one compiles."""
    global _compile_pool
    avals = tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(args))
    key = (fn, jax.tree_util.tree_structure(args), avals)
    entry = _COMPILED.get(key)
    if entry is None:
        traced = fn.trace(*args)
        # Traced.out_info is newer than jit(...).trace; older JAX traces once more for it.
        info = getattr(traced, "out_info", None)
        outs = _abstract(jax.eval_shape(fn, *args) if info is None else info, _OUT_SPECS[fn])
        lowered = traced.lower()
        if _compile_pool is None:
            from concurrent.futures import ThreadPoolExecutor

            _compile_pool = ThreadPoolExecutor(2, thread_name_prefix="jaxrt-compile")
        future = _compile_pool.submit(_compile, lowered, fn in _SHADING)
        entry = _COMPILED[key] = (future, outs)
    return entry


def _abstract(out_info, out_specs):
    """Outputs' shapes and dtypes with the devices' split (what the next program of a chain is
    compiled for): ``out_specs`` is the program's (a prefix of the outputs' tree)."""
    mesh = devices.mesh()

    def typed(spec, sub):
        return jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=NamedSharding(mesh, spec)),
            sub,
        )

    return jax.tree.map(typed, out_specs, out_info, is_leaf=lambda x: isinstance(x, P))


def _prior_like(rays):
    """The shapes of the outside hits of ``rays`` (t, prim), as the traversal takes them."""
    d = rays.dx
    return (d, jax.ShapeDtypeStruct(d.shape, jnp.int32, sharding=d.sharding))


def _finish(future):
    """The compiled program of a :func:`_program_for` future (a failed compile is forgotten,
    so that a later call tries again, and raised)."""
    try:
        return future.result()
    except BaseException:
        for key, (f, _) in list(_COMPILED.items()):
            if f is future:
                del _COMPILED[key]
        raise


#: Rays traced one by one in flight per device, at most: 4096 made the tree's and the
#: sphereflake's 1024x1024 frames 1-2 % slower than 2048, and 1024 no faster.
PER_RAY_LANES = 2048


def _lanes(width: int, rays: int, slots: int) -> int:
    """Rays in flight per device in a traversal of packets of ``width`` rays, for a chunk of
    ``rays`` rays per device: packets of 64 keep ``rays / 64`` within [512, ``slots`` * 64],
    rays one by one ``rays / 16`` within [512, :data:`PER_RAY_LANES`] (and ``slots`` * 64).

    Fewer lanes than that leave a loop step's fixed cost (~18 us a step of 8x8 packets, on
    top of ~1.1 us per packet) to few rays; more leave the pass's tail to few busy slots. At
    1024x1024 (524,288 rays per device) packets get 8192 lanes, 4x what they had: tree and
    sphereflake frames 3-4 % faster; at 512x512 they keep 2048 (8192 was 7 % slower there).
    """
    if width == 1:
        n = min(max(8 * PACKET, rays // 16), PER_RAY_LANES, slots * PACKET)
    else:
        n = min(max(8 * PACKET, rays // 64), slots * PACKET)
    return int(n - n % PACKET)


def _resolve_accel(scene: Scene, accel) -> Accel:
    if isinstance(accel, Accel):
        return accel
    if isinstance(accel, str):
        if accel not in ACCELS:
            raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
        return build(scene, accel)
    raise SceneError(f"accel must be a name or an Accel, got {type(accel).__name__}")


def _plan_chunks(
    width: int, height: int, chunk_tiles: int, n_dev: int, processes: int = 1
) -> list[np.ndarray]:
    """The image's tiles cut into equal chunks, padded with (-1, -1) tiles: bands of whole
    rows of tiles, top to bottom, each in Morton order (one band: the whole image in Morton
    order), so that scanlines are finished in order. A chunk's tiles divide evenly between
    the ``processes`` and each one's ``n_dev`` devices (:func:`_local_chunk`)."""
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    unit = n_dev * processes
    per_call = max(min(chunk_tiles, bucket_size(tiles_x * tiles_y, 1)), unit)
    per_call = -(-per_call // unit) * unit
    tiles = tile_order(width, height, band_rows=max(1, per_call // tiles_x))
    n_chunks = -(-tiles.shape[0] // per_call)
    padded = np.full((n_chunks * per_call, 2), -1, np.int32)
    padded[: tiles.shape[0]] = tiles
    return [padded[c * per_call : (c + 1) * per_call] for c in range(n_chunks)]


def _local_chunk(chunk: np.ndarray, process: int, processes: int, n_dev: int) -> np.ndarray:
    """Process ``process``'s share of a chunk's tiles (:func:`jaxrt.processes.share`), dealt
    out between its devices in turn (rows in the order a split over the devices wants)."""
    return devices.interleave(share(chunk, process, processes), n_dev)


class PreparedRender:
    """A render ready to compile and run: made by :func:`prepare_render`.

    :meth:`compile` compiles the render's programs (or finds them compiled earlier in this
    process, or in the persistent cache) and returns the seconds it took; :meth:`run` renders
    (compiling first if needed). Each :meth:`run` renders the frame anew.

    Attributes:
        accel: the :class:`~jaxrt.accel.Accel` used. width, height: the image size.
        settings: the static :class:`RenderSettings`. timings: ``build`` and, once compiled,
            ``compile`` seconds.
    """

    def __init__(
        self,
        scene: Scene,
        accel: Accel,
        build_seconds: float,
        width: int,
        height: int,
        settings: RenderSettings,
        ambient: float,
        chunk_tiles: int,
    ):
        self.accel, self.width, self.height, self.settings = accel, width, height, settings
        self._num_lights = scene.num_lights
        self._chunk_tiles = chunk_tiles
        self.timings = {"build": build_seconds}
        self._n_dev = devices.count()
        self._process, self._processes = jax.process_index(), jax.process_count()
        if jax.device_count() != self._n_dev * self._processes:
            raise ProcessError(
                f"the processes of a job must have as many devices each; this one has "
                f"{self._n_dev} of the job's {jax.device_count()} in {self._processes} processes"
            )
        self._plan = _plan_chunks(width, height, chunk_tiles, self._n_dev, self._processes)
        self._host_chunks = [
            _local_chunk(c, self._process, self._processes, self._n_dev) for c in self._plan
        ]
        # Host arrays go to the devices with device_put (jnp.asarray would compile a small
        # program for every new shape: ~20 ms each, a third of a second per render).
        self._chunks = [devices.split(c) for c in self._host_chunks]
        frame = _Frame(
            accel.tree,
            accel.prims,
            _View(
                np.asarray(camera_basis(scene.camera, width, height)),
                np.asarray([width, height], np.int32),
            ),
            _Surfaces(
                MaterialTable.from_materials(scene.materials),
                np.float32(scene.size()),
            ),
            LightTable.from_scene(scene),
            _Sky(np.float32(ambient), scene.background.astype(np.float32)),
        )
        self._frame = devices.replicate(frame)
        self._programs = None
        # The run-time arguments of the programs: closest or any hit, and each light's index.
        closest, any_hit = devices.replicate([np.bool_(False), np.bool_(True)])
        self._any_hit = {False: closest, True: any_hit}
        self._light_ids = devices.replicate([np.int32(i) for i in range(self._num_lights)])
        packets = self._host_chunks[0].shape[0]
        per_device = packets * PACKET // self._n_dev
        self._lanes = {w: _lanes(w, per_device, settings.slots) for w in (1, PACKET)}
        self._zeros = _Zeros.make(packets, self._n_dev, settings.stats)
        # The compact levels' chunk (COMPACT_FRACTION): its lanes per device, and its zeros.
        self._capacity = packets // self._n_dev // COMPACT_FRACTION * PACKET
        self._compact_zeros = None
        self._compact_lanes = _lanes(1, self._capacity, settings.slots)
        if settings.compact and self._capacity:
            compact = self._capacity // PACKET * self._n_dev
            self._compact_zeros = _Zeros.make(compact, self._n_dev, settings.stats)

    def compile(self) -> float:
        """Compile the render's programs, or find them compiled in this process (then ~0 s).

        The programs are the traversal (one executable per packet width and ray layout,
        shared by every pass that uses it) and the small shading kernels; a persistent
        compile cache (:func:`jaxrt.compile_cache`) keeps them between processes.

        Returns:
            The seconds taken (also ``timings["compile"]``).
        """
        if self._programs is not None:
            return self.timings["compile"]
        from .cache import ensure_default

        ensure_default()
        start = time.perf_counter()
        self._programs = self._compile_programs()
        if self._processes > 1:  # the job's render starts when every process has compiled
            gather(np.zeros(1, np.int32))
        self.timings["compile"] = time.perf_counter() - start
        return self.timings["compile"]

    def _compile_programs(self) -> _Programs:
        s, n = self.settings, self._n_dev
        frame, chunk, flag = self._frame, self._chunks[0], self._any_hit[False]
        tree, rows = frame.tree, frame.prims.rows
        color, kind, root, far = self._zeros

        def tracer(width, any_hit):
            return _trace_program(s.trace, width, self._lanes[width], any_hit, s.stats, n)

        # Queue each program (traced here, compiled in the background), in the order of use.
        programs = {}

        def traced(kind, fn, rays, width):
            """Queue the traversal of ``rays`` (in packets of ``width``), then (when the tree
            leaves primitives outside) their test against those, which runs first but is a
            small compile; the hits' shapes."""
            extra = (root,) if width == 1 else ()
            extra += (_prior_like(rays),) if s.trace.outside else ()
            programs["trace_" + kind], out = _program_for(fn, tree, rows, rays, flag, *extra)
            if s.trace.outside:
                programs["outside_" + kind], _ = _program_for(
                    _outside_program(s.trace, n), tree, rows, rays
                )
            return out

        programs["primary"], (rays, bounce) = _program_for(
            _primary_program(s.camera_width == 1, n), frame.view, chunk
        )
        shadows = s.shadows and self._num_lights
        # The reflections' rays one by one where the camera hits' go in packets (see
        # _Programs); with compact levels, those take the rays one by one, and a level too
        # dense for them is dense enough for packets.
        compacts = self._compacts()
        deep_per_ray = shadows and s.depth > 0 and s.shadow_width != 1 and not compacts
        deep_reflected = s.depth > 1 and s.reflection_width != 1 and not compacts
        per_ray = (
            (s.depth > 0 and s.reflection_width == 1)
            or deep_reflected
            or (shadows and (s.shadow_width == 1 or deep_per_ray))
        )
        if per_ray and s.camera_width != 1:
            # The per-ray traversal (reflected and shadow rays: (P, 64) per field) is queued
            # next, before the camera rays' packets: the two largest compiles start together.
            like = Rays(*(rays.dx for _ in Rays._fields))
            extra = (root,) + ((_prior_like(like),) if s.trace.outside else ())
            programs["trace_per_ray"], _ = _program_for(
                tracer(1, None), tree, rows, like, flag, *extra
            )
        hits = traced(
            "primary",
            tracer(s.camera_width, None if s.camera_width == 1 else False),
            rays,
            s.camera_width,
        )
        programs["hit"], at = _program_for(_hit_program(n), frame.prims, hits.prim)
        programs["shade"], (point, nxt, _, _) = _program_for(
            _shade_program(n), frame.surfaces, bounce, hits, at
        )
        next_bounce, reflected = _next_level(point, nxt, far)
        if per_ray and tree is not None:  # the leaves the points' rays start in
            programs["locate"], _ = _program_for(_locate_program(n), tree, point.origin)
        if s.depth > 0:
            fn = tracer(s.reflection_width, None if s.reflection_width == 1 else False)
            traced("reflected", fn, reflected, s.reflection_width)
            if deep_reflected:  # the reflections' reflected rays, one by one
                traced("deep_reflected", tracer(1, None), reflected, 1)
        light_args = ()
        if shadows:
            ids = self._light_ids[0]
            programs["shadow"], srays = _program_for(
                _shadow_program(s.shadow_width == 1, n), frame.lights, point, ids
            )
            # In packets, shadow rays (from the light) take the camera rays' closest-hit loop:
            # the same executable, so no compile of their own (ships: 2.59 s against 2.69 s
            # with an any-hit packet loop). The first hit before the point shadows it.
            fn = tracer(s.shadow_width, None if s.shadow_width == 1 else False)
            shits = traced("shadow", fn, srays, s.shadow_width)
            light_args = (shits, kind)
            if deep_per_ray:  # the reflections' shadow rays, one by one
                programs["deep_shadow"], drays = _program_for(
                    _shadow_program(True, n), frame.lights, point, ids
                )
                traced("deep_shadow", tracer(1, None), drays, 1)
        if self._num_lights:
            programs["light"], _ = _program_for(
                _light_program(s.shadows, n),
                frame.lights,
                point,
                self._light_ids[0],
                color,
                *light_args,
            )
        programs["composite"], _ = _program_for(
            _composite_program(n), frame.sky, point, bounce, color, color
        )
        if compacts:
            self._compile_compact(programs, next_bounce)
        done = {name: _finish(future) for name, future in programs.items()}
        compact = None
        if "c_compact" in done:
            compact = _Compact(**{name: done.get("c_" + name) for name in _Compact._fields})
        done["compact"] = compact
        return _Programs(**{name: done.get(name) for name in _Programs._fields})

    def _compacts(self) -> bool:
        """Whether sparse levels may go to a compact chunk (:data:`COMPACT_FRACTION`)."""
        return self._compact_zeros is not None and self.settings.depth >= 1

    def _compile_compact(self, programs: dict, bounce) -> None:
        """Queue the compact levels' programs into ``programs`` ("c_" and a
        :class:`_Compact` field): ``bounce`` is a full chunk's reflected rays (their
        shapes)."""
        s, n, frame = self.settings, self._n_dev, self._frame
        tree, rows, flag = frame.tree, frame.prims.rows, self._any_hit[False]
        color, kind, root, _ = self._zeros
        zeros = self._compact_zeros
        programs["c_compact"], (bounce, tmin, start, lanes) = _program_for(
            _compact_program(self._capacity, n), bounce, root
        )
        rays = Rays(*bounce.o, *bounce.d, tmin, zeros.far)
        trace = _trace_program(s.trace, 1, self._compact_lanes, None, s.stats, n)
        extra = (start,) + ((_prior_like(rays),) if s.trace.outside else ())
        programs["c_trace"], hits = _program_for(trace, tree, rows, rays, flag, *extra)
        if s.trace.outside:
            programs["c_outside"], _ = _program_for(_outside_program(s.trace, n), tree, rows, rays)
        programs["c_hit"], at = _program_for(_hit_program(n), frame.prims, hits.prim)
        programs["c_shade"], (point, _, level_kind, _) = _program_for(
            _shade_program(n), frame.surfaces, bounce, hits, at
        )
        if tree is not None:
            programs["c_locate"], _ = _program_for(_locate_program(n), tree, point.origin)
        ids = self._light_ids[0]
        light_args = ()
        if s.shadows and self._num_lights:
            programs["c_shadow"], _ = _program_for(
                _shadow_program(True, n), frame.lights, point, ids
            )
            light_args = (hits, zeros.kind)  # shadow rays trace like the reflected (c_trace)
        if self._num_lights:
            programs["c_light"], _ = _program_for(
                _light_program(s.shadows, n), frame.lights, point, ids, zeros.color, *light_args
            )
        programs["c_composite"], _ = _program_for(
            _composite_program(n), frame.sky, point, bounce, zeros.color, zeros.color
        )
        programs["c_merge_color"], _ = _program_for(
            _merge_program(_SPLIT3, n), color, zeros.color, lanes
        )
        programs["c_merge_kind"], _ = _program_for(
            _merge_program(_KIND, n), kind, level_kind, lanes
        )

    def _render_chunk(self, chunk) -> tuple[_ChunkOut, list]:
        """Queue one chunk's passes; returns its :class:`_ChunkOut` and the packet counters of
        its traversal passes, in order (for the progress bar; None for a pass not needed).

        The only wait: after queueing a level's shadow rays, how many of its hits reflect a
        ray; when none does, the deeper levels are not traced (their statistics are zero),
        and when few do, the deeper levels run in a compact chunk (COMPACT_FRACTION)."""
        pr, s, f = self._programs, self.settings, self._frame
        tree, rows = f.tree, f.prims.rows
        closest, any_hit = self._any_hit[False], self._any_hit[True]
        zeros = self._zeros
        color = zeros.color
        rays, bounce = pr.primary(f.view, chunk)

        def trace(fn, outside, rays, flag, width, start):
            extra = (start,) if width == 1 else ()
            if outside is not None:
                tmax, prior = outside(tree, rows, rays)
                rays = rays._replace(tmax=tmax)
                extra += (prior,)
            return fn(tree, rows, rays, flag, *extra)

        hits = trace(
            pr.trace_primary, pr.outside_primary, rays, closest, s.camera_width, zeros.root
        )
        passes = [hits.packets]
        traced = []
        lights = [zeros.kind] * (self._num_lights if s.shadows else 0)
        # The compact levels' programs, once the levels go compact (then lanes: where each
        # compact lane's pixel is in the chunk; their colour and statistics are added into
        # the chunk's at the end).
        cp, lanes = None, None
        for level in range(s.depth + 1):
            q = cp or pr
            at = q.hit(f.prims, hits.prim)
            point, nxt, kind, cast_ = q.shade(f.surfaces, bounce, hits, at)
            reflected, reflected_rays = _next_level(point, nxt, zeros.far)
            traced.append(kind if cp is None else cp.merge_kind(self._zeros.kind, kind, lanes))
            if cp is not None:  # rays one by one, from the compact chunk
                shadow_width = reflection_width = 1
                shadow_program, shadow_trace, shadow_outside = cp.shadow, cp.trace, cp.outside
                reflected_trace, reflected_outside = cp.trace, cp.outside
            else:
                # Rays in packets only from the camera hits (see SHADOW_PACKETS_PIXELS).
                deep = level > 0 and pr.deep_shadow is not None
                shadow_width = 1 if deep else s.shadow_width
                deep_reflected = level > 0 and pr.trace_deep_reflected is not None
                reflection_width = 1 if deep_reflected else s.reflection_width
                shadow_program, shadow_trace, shadow_outside = (
                    (pr.deep_shadow, pr.trace_deep_shadow, pr.outside_deep_shadow)
                    if deep
                    else (pr.shadow, pr.trace_shadow, pr.outside_shadow)
                )
                reflected_trace, reflected_outside = (
                    (pr.trace_deep_reflected, pr.outside_deep_reflected)
                    if deep_reflected
                    else (pr.trace_reflected, pr.outside_reflected)
                )
            # The leaves the points' rays start in, where rays traced one by one leave them
            # (the last level's reflections are not traced).
            shadow_per_ray = bool(lights) and shadow_width == 1
            from_points = shadow_per_ray or (level < s.depth and reflection_width == 1)
            start = q.locate(tree, point.origin) if q.locate and from_points else zeros.root
            # Each light's direct light at the level's hits (its shadow rays traced first).
            direct = zeros.color
            for i in range(self._num_lights):
                light_id = self._light_ids[i]
                if s.shadows:
                    shadow_rays = shadow_program(f.lights, point, light_id)
                    shadow_hits = trace(
                        shadow_trace, shadow_outside, shadow_rays, any_hit, shadow_width, start
                    )
                    passes.append(shadow_hits.packets)
                    direct, lights[i] = q.light(
                        f.lights, point, light_id, direct, shadow_hits, lights[i]
                    )
                else:
                    direct = q.light(f.lights, point, light_id, direct)
            color = q.composite(f.sky, point, bounce, direct, color)
            if level == s.depth:
                break
            cast_ = np.asarray(cast_)  # reflected rays cast, per device
            if not cast_.any():  # no reflected ray: the deeper levels are dark
                skipped = s.depth - level
                traced += [self._zeros.kind] * skipped
                passes += [None] * (skipped * (1 + len(lights)))
                break
            # The next level: the reflected rays, in the compact chunk (one by one) from the
            # first level whose reflected rays all fit in it.
            bounce = reflected
            if cp is None and pr.compact is not None and cast_.max() <= self._capacity:
                cp = pr.compact
                bounce, tmin, start, lanes = cp.compact(bounce, start)
                full_color, full_lights = color, lights
                zeros = self._compact_zeros
                reflected_rays = Rays(*bounce.o, *bounce.d, tmin, zeros.far)
                color, lights = zeros.color, [zeros.kind] * len(lights)
                reflected_trace, reflected_outside = cp.trace, cp.outside
                reflection_width = 1
            hits = trace(
                reflected_trace,
                reflected_outside,
                reflected_rays,
                closest,
                reflection_width,
                start,
            )
            passes.append(hits.packets)
        if cp is not None:  # the compact levels' colour and shadow statistics, added back
            color = cp.merge_color(full_color, color, lanes)
            lights = [cp.merge_kind(a, b, lanes) for a, b in zip(full_lights, lights, strict=True)]
        return _ChunkOut(color, tuple(traced), tuple(lights)), passes

    def run(self, output=None) -> RenderResult:
        """Render the frame: a :class:`RenderResult`.

        Arguments:
            output: None, or an ``.exr`` path to write the image to as it is rendered: a
                block of scanlines as soon as all its tiles are done, so that the whole frame
                is never held (``result.image`` is then None). The file appears, complete,
                when the render ends (written under a temporary name, then renamed; nothing
                is left on an error). Not with statistics (they are whole-frame arrays). In a
                multi-process job only process 0 writes.

        Raises:
            SceneError: ``output`` is not an ``.exr`` path, or given with statistics.
            ProcessError: another process of a multi-process job stopped.
        """
        if output is None:
            self._check_frame_memory()
            self.compile()
            return self._run(_Pixels(self.width, self.height))
        path = Path(output)
        if path.suffix.lower() != ".exr":
            raise SceneError(
                f"run(output=) writes EXR scanlines: the file must end in .exr, got {str(path)!r}"
            )
        if self.settings.stats:
            raise SceneError(
                "run(output=) never holds the whole frame, which the statistics need: render "
                "with stats=True without output=, then write_image()"
            )
        self.compile()
        if self._process != 0:  # process 0 writes what every process rendered
            return self._run(_Pixels(self.width, self.height, discard=True))
        from .io._atomic import write_atomically
        from .io.image import ScanlineWriter

        done = []

        def write(tmp):
            with ScanlineWriter(tmp, self.width, self.height) as lines:
                done.append(self._run(_Pixels(self.width, self.height, lines)))

        write_atomically(path, write)
        return done[0]

    def _check_frame_memory(self) -> None:
        """Refuse (SceneError) a whole frame that would not fit in memory (run() keeps one)."""
        s = self.settings
        lights = self._num_lights
        _check_memory(self.width, self.height, s.depth, lights, self._chunk_tiles, stats=s.stats)

    def _run(self, pixels: _Pixels) -> RenderResult:
        """Render every chunk, its colours into ``pixels``; the result (with ``pixels``'
        whole image, if it keeps one)."""
        width, height = self.width, self.height
        counted = self.settings.stats
        rows = sum(c.shape[0] for c in self._plan) if counted else 0
        # Statistics are kept in the chunks' own layout (rows of 64 lanes, chunk after chunk:
        # plain copies) and put in image order once at the end.
        traced = [_HostKind.zeros((rows, PACKET), counted) for _ in range(1 + self.settings.depth)]
        lights = self._num_lights if self.settings.shadows else 0
        shadow = [_HostKind.zeros((rows, PACKET), counted) for _ in range(lights)]
        layout = []  # the tiles of each chunk, in the rows' order (every process's share)
        start = time.perf_counter()
        with self._progress_bar() as bar:
            # Chunk c + 1 is queued before chunk c's results are waited for and copied out.
            pending, row = None, 0
            for c, chunk in enumerate(self._chunks):
                out = self._render_chunk(chunk)
                if pending is not None:
                    row = self._collect(pending, pixels, traced, shadow, row, layout, bar)
                pending = (c, *out)
            self._collect(pending, pixels, traced, shadow, row, layout, bar)
        image = pixels.finish()
        rays = int(sum(int(k.rays.sum()) for k in (*traced, *shadow)))
        timings = dict(self.timings, execute=time.perf_counter() - start)
        timings["total"] = timings["build"] + timings["compile"] + timings["execute"]
        if not counted:
            return RenderResult(image, timings, None, self.accel.stats, rays)
        where = _pixel_rows(layout, width, height)
        per_light = tuple(k.kind(where) for k in shadow)
        if not lights:  # no shadow rays: every light's statistics are zero
            per_light = (_no_rays(height, width),) * self._num_lights
        stats = RenderStats(
            primary=traced[0].kind(where),
            reflections=tuple(k.kind(where) for k in traced[1:]),
            shadow=_HostKind.total(shadow, where) if lights else _no_rays(height, width),
            shadow_per_light=per_light,
        )
        return RenderResult(image, timings, stats, self.accel.stats, rays)

    def _collect(self, pending, pixels, traced, shadow, row: int, layout: list, bar) -> int:
        """Wait for chunk ``c``'s passes (the progress bar advancing by the chunk's tiles as
        each pass finishes), gather every process's share of it, put its colours into
        ``pixels`` and its statistics into the host arrays from ``row`` on; the next row."""
        c, out, passes = pending
        tiles = int(np.count_nonzero(self._host_chunks[c][:, 0] >= 0))
        for packets in passes:
            if packets is not None:
                packets.block_until_ready()
            bar.update(tiles / len(passes))
        out = jax.device_get(out)
        if self._processes > 1:
            out = _merge(gather(out))
            chunk = np.concatenate(
                [
                    _local_chunk(self._plan[c], q, self._processes, self._n_dev)
                    for q in range(self._processes)
                ]
            )
        else:
            chunk = self._host_chunks[c]
        color = np.asarray(out.color)
        pixels.add(chunk, color)
        layout.append(chunk)
        for host, got in zip(traced, out.traced, strict=True):
            host.store(row, got)
        for host, got in zip(shadow, out.shadow, strict=True):
            host.store(row, got)
        return row + color.shape[1]

    def _progress_bar(self):
        from tqdm import tqdm

        # This process's tiles (in a multi-process job only process 0 shows its bar), a
        # chunk's share for each of its tracing passes as the pass finishes.
        tiles = sum(int(np.count_nonzero(c[:, 0] >= 0)) for c in self._host_chunks)
        return tqdm(
            total=tiles,
            unit="tile",
            disable=not self.settings.progress or self._process != 0,
            leave=False,
            desc=f"render {self.accel.kind} {self.width}x{self.height}",
            bar_format="{l_bar}{bar}| {n:.0f}/{total} tiles [{elapsed}<{remaining}]",
        )


def prepare_render(
    scene: Scene,
    *,
    accel="kd",
    width: int | None = None,
    height: int | None = None,
    max_depth: int = 3,
    shadows: bool = True,
    ambient: float = 0.0,
    chunk_tiles: int = 16384,
    camera_packets: bool | None = None,
    reflection_packets: bool | None = None,
    shadow_packets: bool | None = None,
    compaction: bool | None = None,
    slots: int = 128,
    stats: bool = False,
    progress: bool | None = None,
) -> PreparedRender:
    """Check the arguments, build the accel if named, and plan the render (nothing compiles
    yet): the arguments are :func:`render`'s.

    Limits: an image side above :data:`jaxrt.errors.MAX_IMAGE_SIDE` (65536 pixels) is refused,
    and so is a render whose estimated host memory (:func:`_render_memory`: the per-pixel ray
    statistics, which grow with ``max_depth``, and the chunk buffers; the whole image too when
    :meth:`PreparedRender.run` keeps it, checked there) exceeds the machine's physical memory
    (or a container's cgroup limit), before anything image-sized is allocated. Render smaller
    (``width``/``height``, ``jaxrt render --size``), with fewer reflection levels
    (``max_depth``, ``--depth``), or to an EXR file as it goes (``run(output=)``) to go on.

    Returns:
        A :class:`PreparedRender`: ``.compile()`` returns the compile seconds, ``.run()`` the
        :class:`RenderResult`.

    Raises:
        SceneError: a bad argument, a side over the limit, or not enough memory.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
        >>> job = jaxrt.prepare_render(scene, width=16, height=16, progress=False)
        >>> seconds = job.compile()
        >>> job.run().image.shape
        (16, 16, 3)
    """
    width, height = _resolve_size(scene, width, height)
    if not isinstance(max_depth, (int, np.integer)) or max_depth < 0:
        raise SceneError(f"max_depth must be a non-negative integer, got {max_depth!r}")
    if not np.isfinite(ambient):
        raise SceneError("ambient must be finite")
    # What any render holds (a whole frame is checked by run(), unless written as it goes).
    args = (width, height, int(max_depth), scene.num_lights, int(chunk_tiles))
    _check_memory(*args, stats=bool(stats), frame=False)
    acc = _resolve_accel(scene, accel)
    build_seconds = acc.stats.build_seconds if isinstance(accel, str) else 0.0
    if camera_packets is None:
        pixels = width * height
        many = pixels >= CAMERA_PACKETS_PIXELS * scene.num_primitives
        camera_packets = pixels >= CAMERA_PACKETS_FROM and many
    few = width * height >= SHADOW_PACKETS_PIXELS * max(scene.num_primitives, 1)
    if shadow_packets is None:
        shadow_packets = bool(camera_packets) and few
    if reflection_packets is None:
        flat = scene.num_spheres * REFLECTION_PACKETS_SPHERES <= scene.num_primitives
        reflection_packets = bool(camera_packets) and few and flat
    if compaction is None:
        mirrors = bool(np.any(scene.materials.ks > 0))
        compaction = width * height >= CAMERA_PACKETS_FROM and max_depth >= 2 and mirrors
    settings = RenderSettings(
        trace=acc.config,
        depth=int(max_depth),
        shadows=bool(shadows),
        camera_width=PACKET if camera_packets else 1,
        reflection_width=PACKET if reflection_packets else 1,
        shadow_width=PACKET if shadow_packets else 1,
        slots=int(slots),
        stats=bool(stats),
        progress=bool(sys.stderr.isatty() if progress is None else progress),
        compact=bool(compaction),
    )
    return PreparedRender(
        scene, acc, build_seconds, width, height, settings, ambient, int(chunk_tiles)
    )


def render(
    scene: Scene,
    *,
    accel="kd",
    width: int | None = None,
    height: int | None = None,
    max_depth: int = 3,
    shadows: bool = True,
    ambient: float = 0.0,
    chunk_tiles: int = 16384,
    camera_packets: bool | None = None,
    reflection_packets: bool | None = None,
    shadow_packets: bool | None = None,
    compaction: bool | None = None,
    slots: int = 128,
    stats: bool = False,
    progress: bool | None = None,
) -> RenderResult:
    """Render a scene with Whitted ray tracing (``prepare_render(...).run()``).

    Arguments:
        scene: the :class:`~jaxrt.scene.Scene`.
        accel: "kd", "bsp", "none" (brute force), or a prebuilt :class:`~jaxrt.accel.Accel`.
        width, height: image size; default the scene camera's resolution. Giving only one
            keeps the camera's aspect ratio.
        max_depth: reflected rays after the primary hit (0: no reflections).
        shadows: trace shadow rays (False: every light facing a surface reaches it).
        ambient: an ambient term ``ambient * Kd * colour`` (NFF has none; default 0).
        chunk_tiles: 8x8 tiles per chunk (bounds memory; larger is faster).
        camera_packets: trace camera rays as 8x8 packets (True) or one by one (False). The
            default, None, uses packets from :data:`CAMERA_PACKETS_FROM` pixels (512x512)
            on, where the image has at least :data:`CAMERA_PACKETS_PIXELS` (2) pixels per
            primitive: packets trace camera rays up to twice as fast, but need a traversal
            program of their own, which costs about 2 s to compile (below that size one
            program, compiled once, traces every ray of the frame), and where a tile's rays
            meet many primitives they lose (the sphereflake at 1024x1024: 1.10 against 0.85 s).
        reflection_packets: trace the camera hits' reflected rays as 8x8 packets (True) or
            one by one (False); the reflections' own reflected rays go one by one (with
            ``compaction``, a level too dense for the compact chunk goes like the camera
            hits').
            The default, None, uses packets where shadow packets are the default too and at
            most one primitive in :data:`REFLECTION_PACKETS_SPHERES` is a sphere (rays off
            flat triangles stay as coherent as the camera rays; off spheres they diverge).
        shadow_packets: trace the camera hits' shadow rays as 8x8 packets (all from the
            light, through the camera rays' closest-hit traversal) or one by one; the
            reflections' hits are sparse, and their shadow rays go one by one (with
            ``compaction``, a level too dense for the compact chunk goes like the camera
            hits'; :data:`SHADOW_PACKETS_PIXELS`). The default, None, uses packets
            when camera rays are in packets and the image has at least
            :data:`SHADOW_PACKETS_PIXELS` (1024) pixels per primitive: the ships at 1024x1024
            render in 2.7 s instead of 3.5 s, while on scenes of many small primitives a
            tile's shadow rays diverge and packets lose (the sphereflake at size factor 4: 8.9 s
            against 6.4 s; benchmarks/RESULTS.md).
        compaction: move the reflected rays of the first level whose rays all fit in a
            chunk :data:`COMPACT_FRACTION` times smaller into one, where they and every
            deeper level are shaded and traced (one by one) over fewer lanes; the picture
            and the statistics are the same. The default, None, compacts from
            :data:`CAMERA_PACKETS_FROM` pixels on, with ``max_depth`` at least 2 and some
            material reflecting: at 1024x1024 the ships render in 1.80 s instead of 2.07 s,
            the sphereflake 5.17 s instead of 5.53 s, for the compact chunk's programs'
            compile (1.5-3.5 s cold, 0.4-0.8 s from the persistent cache).
        stats: count the per-ray traversal statistics (``result.stats``); without them
            (the default) the counters are left out of the compiled traversal, which then
            compiles about 10 % faster and runs up to 4 % faster, and ``result.stats`` is None
            (``result.rays``, the rays cast, is there either way).
        slots: at most this many packets of 64 rays in flight per device in a traversal of
            8x8 packets (rays traced one by one: at most :data:`PER_RAY_LANES`, and
            ``slots`` * 64); fewer when a chunk has fewer than 64 times as many rays (16 times
            per ray), since a small image's passes would otherwise be all start-up and tail.
        progress: show a progress bar (one tick per finished tracing pass: the camera rays,
            each reflection level, each light's shadow rays at each level); default: when
            stderr is a terminal.

    Returns:
        A :class:`RenderResult` with ``.image`` (H, W, 3) float32 linear RGB, ``.timings``,
        ``.stats`` and ``.tree_stats``.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
        >>> jaxrt.render(scene, width=16, height=16).image.shape
        (16, 16, 3)
    """
    return prepare_render(
        scene,
        accel=accel,
        width=width,
        height=height,
        max_depth=max_depth,
        shadows=shadows,
        ambient=ambient,
        chunk_tiles=chunk_tiles,
        camera_packets=camera_packets,
        reflection_packets=reflection_packets,
        shadow_packets=shadow_packets,
        compaction=compaction,
        slots=slots,
        stats=stats,
        progress=progress,
    ).run()


class _HostKind(NamedTuple):
    """Host arrays of one ray kind, filled chunk by chunk in the chunks' layout: counters and
    rays (rows, 64) int32, packet counters (3,) int64. Without statistics: no counters, and
    ``rays`` is only their running total (int64 scalar)."""

    stats: Counters | None
    rays: np.ndarray
    packets: np.ndarray

    @classmethod
    def zeros(cls, shape, counted: bool = True) -> _HostKind:
        if not counted:
            return cls(None, np.zeros((), np.int64), np.zeros(3, np.int64))
        return cls(
            Counters(*(np.zeros(shape, np.int32) for _ in COUNTERS)),
            np.zeros(shape, np.int32),
            np.zeros(3, np.int64),
        )

    def store(self, row: int, got: _KindOut) -> None:
        """Copy one chunk's rows (and add its packet counters), from ``row`` on."""
        self.packets[...] += np.asarray(got.packets, np.int64).sum(axis=0)
        if self.stats is None:
            self.rays[...] += np.asarray(got.rays).sum(dtype=np.int64)
            return
        for dst, src in zip((*self.stats, self.rays), (*got.stats, got.rays), strict=True):
            src = np.asarray(src)
            dst[row : row + src.shape[0]] = src

    def kind(self, pixels) -> KindStats:
        """The :class:`KindStats` in image layout."""
        return KindStats(
            Counters(*(a.reshape(-1)[pixels] for a in self.stats)),
            self.rays.reshape(-1)[pixels],
            PacketCounts(*(int(x) for x in self.packets)),
        )

    @staticmethod
    def total(kinds: list[_HostKind], pixels) -> KindStats:
        """The sum of several kinds (shadow rays: over the lights), in image layout."""

        def add(arrays):
            return functools.reduce(np.add, arrays).reshape(-1)[pixels]

        return KindStats(
            Counters(*(add([k.stats[c] for k in kinds]) for c in range(len(COUNTERS)))),
            add([k.rays for k in kinds]),
            PacketCounts(*(int(x) for x in sum(k.packets for k in kinds))),
        )


def _no_rays(height: int, width: int) -> KindStats:
    """The statistics of a ray kind none of which was cast (read-only zero arrays)."""
    zero = np.broadcast_to(np.zeros((), np.int32), (height, width))
    return KindStats(Counters(*(zero for _ in COUNTERS)), zero, PacketCounts(0, 0, 0))


class _Pixels:
    """Chunks' colours put in image order: into the whole frame, or (with ``lines``, a
    :class:`~jaxrt.io.image.ScanlineWriter`) into the rows of tiles not yet written, each row
    written to the file and dropped as soon as all its tiles are in; ``discard``: neither
    (another process writes)."""

    def __init__(self, width: int, height: int, lines=None, *, discard: bool = False):
        self.width, self.height, self.lines, self.discard = width, height, lines, discard
        self.tiles_x, self.tiles_y = -(-width // TILE), -(-height // TILE)
        self.frame = None
        if lines is None and not discard:
            self.frame = np.zeros((self.tiles_y, TILE, self.tiles_x, TILE, 3), np.float32)
        self.pending: dict[int, np.ndarray] = {}  # tile row -> its (8, tiles_x, 8, 3) pixels
        self.filled = np.zeros(self.tiles_y, np.int64)  # tiles in, per row of tiles
        self.written = 0  # rows of tiles written

    def add(self, tiles: np.ndarray, color: np.ndarray) -> None:
        """Put the colours ``color`` (3, R, 64) of the tiles ``tiles`` (R, 2; -1: padding)."""
        if self.discard:
            return
        ok = tiles[:, 0] >= 0
        tiles = tiles[ok]
        block = color[:, ok].reshape(3, -1, TILE, TILE).transpose(1, 2, 3, 0)  # (k, y, x, rgb)
        if self.frame is not None:
            self.frame[tiles[:, 1], :, tiles[:, 0]] = block
            return
        for ty in np.unique(tiles[:, 1]):
            here = tiles[:, 1] == ty
            row = self.pending.get(int(ty))
            if row is None:
                row = self.pending[int(ty)] = np.zeros((TILE, self.tiles_x, TILE, 3), np.float32)
            row[:, tiles[here, 0]] = block[here].transpose(1, 0, 2, 3)
            self.filled[ty] += int(np.count_nonzero(here))
        # Write the complete rows of tiles that come next, in order.
        while self.written < self.tiles_y and self.filled[self.written] == self.tiles_x:
            row = self.pending.pop(self.written).reshape(TILE, self.tiles_x * TILE, 3)
            lines = min(TILE, self.height - self.written * TILE)
            self.lines.write(row[:lines, : self.width])
            self.written += 1

    def finish(self) -> np.ndarray | None:
        """The whole image (H, W, 3), or None when it went to a file (every row checked)."""
        if self.frame is not None:
            shape = (self.tiles_y * TILE, self.tiles_x * TILE, 3)
            return np.ascontiguousarray(self.frame.reshape(shape)[: self.height, : self.width])
        if self.lines is not None and self.written != self.tiles_y:
            raise RuntimeError(f"{self.tiles_y - self.written} rows of tiles were never rendered")
        return None


def _merge(tree):
    """Every process's share of a chunk's results (a leading process axis, from
    :func:`jaxrt.processes.gather`) as one chunk's: the shares' rows one after another."""

    def merge(a):
        a = np.asarray(a)
        if a.ndim == 4:  # colours (processes, 3, R, 64)
            return np.moveaxis(a, 0, 1).reshape(a.shape[1], -1, *a.shape[3:])
        return a.reshape(-1, *a.shape[2:])

    return jax.tree.map(merge, tree)


def _pixel_rows(chunks: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """For every pixel (H, W), its position in the chunks' layout (row * 64 + lane)."""
    tiles = np.concatenate(chunks)
    lane = np.arange(PACKET)
    px = tiles[:, :1] * TILE + lane[None] % TILE
    py = tiles[:, 1:2] * TILE + lane[None] // TILE
    ok = (tiles[:, :1] >= 0) & (px < width) & (py < height)
    where = np.empty((height, width), np.int64)
    where[py[ok], px[ok]] = np.flatnonzero(ok)
    return where


def _resolve_size(scene: Scene, width, height) -> tuple[int, int]:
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


def _render_memory(
    width: int,
    height: int,
    max_depth: int,
    num_lights: int = 1,
    chunk_tiles: int = 16384,
    *,
    stats: bool = True,
    frame: bool = True,
) -> int:
    """Estimated host memory, in bytes, of rendering a ``width`` x ``height`` image: with
    ``frame``, the float32 image (and its final copy); with ``stats``, the int32 statistics
    arrays (5 per ray kind per pixel; the kinds are primary, one per reflection level, each
    light's shadow rays and their sum); always the tile lists and the chunk buffers (two chunks
    in flight, on the device and copied to the host; a render written to a file as it goes
    holds at most about a chunk of rows besides). The tree and the compiled program come on
    top; they do not grow with the image."""
    pixels = width * height
    tiles = -(-width // TILE) * -(-height // TILE)
    kinds = 1 + max_depth + num_lights + 1
    per_pixel = (2 * 3 * 4 if frame else 0) + (kinds * (len(COUNTERS) + 1) * 4 if stats else 0)
    chunk_pixels = max(1, min(chunk_tiles, tiles)) * PACKET
    per_chunk_pixel = 3 * 4 + kinds * (len(COUNTERS) + 1) * 4
    return pixels * per_pixel + tiles * 96 + 4 * chunk_pixels * per_chunk_pixel


def _check_memory(
    width: int,
    height: int,
    max_depth: int,
    num_lights: int,
    chunk_tiles: int,
    *,
    stats: bool = True,
    frame: bool = True,
) -> None:
    """Refuse a render whose :func:`_render_memory` exceeds :func:`jaxrt._memory.machine_memory`."""
    need = _render_memory(
        width, height, max_depth, num_lights, chunk_tiles, stats=stats, frame=frame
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
