"""``render(scene)``: a Whitted ray tracer over ray packets, one jitted function per chunk.

Per pixel (see the README for the exact model):

1. a primary ray through the pixel centre; at its nearest hit,
2. one shadow ray per light that faces the surface, traced *from the light* to the hit point
   (any hit; packets of shadow rays share the light as their origin);
3. Lambert ``Kd * colour * I * max(0, N.L)`` plus Phong ``Ks * I * max(0, R.V)^shine`` for each
   light that reaches the point (``I``: the light's intensity);
4. where ``Ks > 0``, a reflected ray whose colour is added weighted by ``Ks``; a ray that hits
   nothing returns the background colour.

``max_depth`` counts reflected rays after the primary hit: 3 (the paper's "third level") means
the primary ray and up to three bounces, each with its shadow rays.

The driver (:class:`PreparedRender`) resolves the accel, plans chunks of tiles (one tile of
8x8 pixels is one packet), compiles one chunk program, and runs it on every chunk, so memory
stays bounded for any image size. Inside the chunk program the recursion is unrolled in three
stages: :func:`_trace_levels` (one closest-hit traversal per level), :func:`_light_levels`
(since shadow rays do not change where reflections go, each light's shadow rays for the hits
of all levels in one traversal) and :func:`_composite`.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import PartitionSpec as P

from . import devices
from ._padding import bucket_size
from .accel import ACCELS, Accel, TraceConfig, build, cast
from .camera import TILE, camera_basis, primary_rays, tile_order
from .errors import SceneError
from .primitives import PrimTable, surface_at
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
from .traverse import COUNTERS, Counters, Rays
from .tree import FrozenTree, TreeStats

__all__ = ["RenderResult", "PreparedRender", "render", "prepare_render", "ray_kinds"]

PACKET = TILE * TILE


def ray_kinds(max_depth: int) -> list[str]:
    """Names of the ray kinds a render with this depth reports statistics for."""
    return ["primary"] + [f"reflection{k}" for k in range(1, max_depth + 1)] + ["shadow"]


@dataclasses.dataclass
class RenderResult:
    """What :func:`render` returns.

    Attributes:
        image: linear RGB, float32, shape (H, W, 3).
        timings: seconds: ``build`` (tree), ``compile`` (jit lowering and compilation, 0 when the
            compiled function was cached), ``execute`` (tracing and shading), ``total``.
        stats: per ray kind ("primary", "reflection1".., "shadow"): a dict of (H, W) int arrays
            ``interior``, ``leaves``, ``tests``, ``iterations`` (shadow: summed over lights and
            levels) and ``rays`` (rays of that kind cast at the pixel); plus ``"totals"``: per kind
            the summed counters and ray counts, with the packet-level ``packets`` (packets
            traced; per-ray tracing counts each ray as a packet), ``packet_steps`` (their loop
            iterations) and ``idle`` (slot-iterations without a packet); and ``"rays"`` (all
            rays).
        tree_stats: the acceleration structure's :class:`~jaxrt.tree.TreeStats`.
    """

    image: np.ndarray
    timings: dict
    stats: dict
    tree_stats: TreeStats


class RenderSettings(NamedTuple):
    """The static settings of a chunk program (hashable: one compiled program per value)."""

    trace: TraceConfig
    depth: int
    shadows: bool
    reflection_width: int  # packet width of reflected rays (64 or 1)
    shadow_width: int  # packet width of shadow rays (64 or 1)
    slots: int  # packets of 64 rays in flight
    progress: bool  # tick the progress bar from the compiled code


class _Frame(NamedTuple):
    """What every chunk of a frame reads (replicated on every device)."""

    tree: FrozenTree | None
    prims: PrimTable
    materials: MaterialTable
    lights: LightTable
    background: jax.Array
    basis: jax.Array  # the camera (:func:`jaxrt.camera.camera_basis`)
    size: jax.Array  # (width, height)
    ambient: jax.Array


class _Pass(NamedTuple):
    """One tracing pass of a chunk: hits, per-ray counters, and the packet-level counters
    (packets traced, their loop iterations, idle slot-iterations), (3,)."""

    t: jax.Array
    prim: jax.Array
    stats: Counters
    packets: jax.Array


class _Level(NamedTuple):
    """The hits of one level of the recursion (primary: level 0)."""

    point: ShadingPoint
    active: jax.Array  # the level's ray was cast
    weight: jax.Array  # product of the Ks of the reflections that led here


class _ProgressSink:
    """Where a compiled chunk program's host callbacks report finished passes: the bar of the
    render in flight with that program (None between renders)."""

    def __init__(self):
        self.bar = None

    def pass_done(self, _packets):
        if self.bar is not None:
            self.bar.update(1)


def _trace_pass(
    frame: _Frame, rays: Rays, settings: RenderSettings, sink, *, any_hit: bool, width: int
) -> _Pass:
    """Cast (P, 64)-laid rays; ``width`` 64 keeps the tiles as packets, 1 traces per ray."""
    r = cast(
        frame.tree,
        frame.prims.rows,
        rays,
        settings.trace,
        any_hit=any_hit,
        packet_width=width,
        slots=settings.slots * PACKET // width,
    )
    packets = jnp.stack([jnp.sum((r.steps > 0).astype(jnp.int32)), jnp.sum(r.steps), r.idle])
    if settings.progress:  # a host callback after the trace (it depends on the trace's result)
        jax.debug.callback(sink.pass_done, packets[0])
    return _Pass(r.t, r.prim, r.stats, packets)


def _kind_stats(stats: Counters, rays) -> dict:
    return dict(stats._asdict(), rays=rays.astype(jnp.int32))


def _trace_levels(frame: _Frame, tiles, settings: RenderSettings, sink):
    """Primary rays and up to ``depth`` reflections, level by level (unrolled).

    Returns the levels' hits (:class:`_Level`), and per ray kind the counters and the packet
    counters.
    """
    width, height = frame.size[0], frame.size[1]
    ox, oy, oz, dx, dy, dz, valid, _, _ = primary_rays(frame.basis, tiles, width, height)
    shape = dx.shape
    inf = jnp.full(shape, jnp.inf, jnp.float32)
    rays = Rays(ox, oy, oz, dx, dy, dz, jnp.where(valid, 0.0, jnp.inf), inf)
    r = _trace_pass(frame, rays, settings, sink, any_hit=False, width=PACKET)
    kinds = {"primary": _kind_stats(r.stats, valid)}
    packets = {"primary": r.packets}
    o = tuple(jnp.broadcast_to(c, shape) for c in (ox, oy, oz))
    d = (dx, dy, dz)
    weight = jnp.where(valid, 1.0, 0.0).astype(jnp.float32)
    active = valid
    levels = []
    for level in range(settings.depth + 1):
        # Shade the level's hits.
        hit = active & (r.prim >= 0)
        flat = lambda a: a.reshape(-1)  # noqa: E731
        surf = surface_at(frame.prims, flat(r.prim), *map(flat, o), *map(flat, d), flat(r.t))
        surf = jax.tree.map(lambda a: a.reshape(shape), surf)
        point = shading_point(surf, r.t, d, frame.materials, hit)
        levels.append(_Level(point, active, weight))
        if level == settings.depth:
            break
        # Reflected rays where the surface is specular.
        active = hit & (point.material.ks > 0.0)
        weight = weight * jnp.where(active, point.material.ks, 0.0)
        o = point.origin
        d = reflect(*d, surf.nx, surf.ny, surf.nz)
        rays = Rays(*o, *d, jnp.where(active, 0.0, jnp.inf), inf)
        r = _trace_pass(frame, rays, settings, sink, any_hit=False, width=settings.reflection_width)
        kinds[f"reflection{level + 1}"] = _kind_stats(r.stats, active)
        packets[f"reflection{level + 1}"] = r.packets
    return levels, kinds, packets


def _light_levels(frame: _Frame, points: ShadingPoint, settings: RenderSettings, sink):
    """Direct light from every light at the stacked hits of all levels.

    Shadow rays do not change where reflections go, so the hits of all levels come stacked
    along the packet axis and each light's shadow rays for all of them are traced in one pass
    (one traversal loop in the program per light loop, not one per level).

    Returns ((r, g, b) direct light, the shadow rays' counters summed over the lights as a
    dict like :func:`_kind_stats`'s, and their packet counters).
    """
    stacked = points.hit.shape

    def light_step(i, carry):
        rgb, stats, packets = carry
        lp, lc = frame.lights.position[:, i], frame.lights.color[:, i]
        light = sample_light(points, lp, lc)
        visible = light.facing
        if settings.shadows:
            # Shadow rays from the light to the offset points, for the facing ones.
            at_light = [jnp.broadcast_to(lp[k], (stacked[0], 1)) for k in range(3)]
            d = tuple(points.origin[k] - lp[k] for k in range(3))
            rays = Rays(
                *at_light,
                *d,
                jnp.where(light.facing, 0.0, jnp.inf),
                jnp.full(stacked, 1.0 - 1e-6, jnp.float32),
            )
            r = _trace_pass(frame, rays, settings, sink, any_hit=True, width=settings.shadow_width)
            visible = light.facing & (r.prim < 0)
            found = _kind_stats(r.stats, light.facing)
            stats = {k: stats[k] + found[k] for k in stats}
            packets = packets + r.packets
        contrib = direct_light(points, light, lc, visible)
        return tuple(a + b for a, b in zip(rgb, contrib, strict=True)), stats, packets

    zero = jnp.zeros(stacked, jnp.float32)
    stats = {k: jnp.zeros(stacked, jnp.int32) for k in (*COUNTERS, "rays")}
    return lax.fori_loop(
        0, frame.lights.count, light_step, ((zero, zero, zero), stats, jnp.zeros(3, jnp.int32))
    )


def _composite(frame: _Frame, levels: list[_Level], points: ShadingPoint, direct):
    """Each level's local colour (direct light plus ambient, or the background on a miss),
    weighted by its reflection weight and summed over the levels: (3, P, 64)."""
    shape = levels[0].active.shape
    mat = points.material
    color = []
    for k in range(3):
        local = jnp.where(
            points.hit, direct[k] + frame.ambient * mat.kd * mat.color[k], frame.background[k]
        )
        c = jnp.zeros(shape, jnp.float32)
        for level, lv in enumerate(levels):
            part = local[level * shape[0] : (level + 1) * shape[0]]
            c = c + jnp.where(lv.active, lv.weight * part, 0.0)
        color.append(c)
    return jnp.stack(color)


def _render_chunk(frame: _Frame, tiles, *, settings: RenderSettings, sink: _ProgressSink):
    """One chunk of tiles (P, 2) on one device: colour (3, P, 64), per-kind statistics, and
    per-kind packet counters (1, 3) (so that the devices' rows stack up)."""
    levels, kinds, packets = _trace_levels(frame, tiles, settings, sink)
    # Stack the levels' hits along the packet axis (the second-to-last of every field).
    points = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=-2), *[lv.point for lv in levels])
    direct, shadow, packets["shadow"] = _light_levels(frame, points, settings, sink)
    shape = levels[0].active.shape
    kinds["shadow"] = {k: v.reshape(len(levels), *shape).sum(axis=0) for k, v in shadow.items()}
    color = _composite(frame, levels, points, direct)
    return color, kinds, {k: v[None] for k, v in packets.items()}


@functools.cache
def _chunk_program(settings: RenderSettings, n_devices: int):
    """The jitted chunk renderer for these settings, split over the devices (each device
    traces its share of the chunk's tiles, dealt out in turn, on its own core), and the
    progress sink its host callbacks report to."""
    sink = _ProgressSink()
    body = functools.partial(_render_chunk, settings=settings, sink=sink)
    rep, split = P(), P(devices.AXIS)
    fn = jax.jit(
        jax.shard_map(
            body,
            mesh=devices.mesh(),
            in_specs=(rep, split),
            out_specs=(P(None, devices.AXIS), split, split),
            check_vma=False,
        )
    )
    return fn, sink


# Compiled chunk programs of this process, by argument shapes and settings.
_COMPILED: dict = {}


def _resolve_accel(scene: Scene, accel) -> Accel:
    if isinstance(accel, Accel):
        return accel
    if isinstance(accel, str):
        if accel not in ACCELS:
            raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
        return build(scene, accel)
    raise SceneError(f"accel must be a name or an Accel, got {type(accel).__name__}")


def _plan_chunks(width: int, height: int, chunk_tiles: int, n_dev: int) -> list[np.ndarray]:
    """The image's tiles in Morton order, cut into equal chunks padded with (-1, -1) tiles,
    each dealt out between the devices in turn."""
    tiles = tile_order(width, height)
    per_call = max(min(chunk_tiles, bucket_size(tiles.shape[0], 1)), n_dev)
    per_call = -(-per_call // n_dev) * n_dev
    n_chunks = -(-tiles.shape[0] // per_call)
    padded = np.full((n_chunks * per_call, 2), -1, np.int32)
    padded[: tiles.shape[0]] = tiles
    return [
        devices.interleave(padded[c * per_call : (c + 1) * per_call], n_dev)
        for c in range(n_chunks)
    ]


class PreparedRender:
    """A render ready to compile and run: made by :func:`prepare_render`.

    :meth:`compile` compiles the chunk program (or finds it compiled earlier in this process)
    and returns the seconds it took; :meth:`run` renders (compiling first if needed). Each
    :meth:`run` renders the frame anew.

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
        self.timings = {"build": build_seconds}
        self._n_dev = devices.count()
        self._host_chunks = _plan_chunks(width, height, chunk_tiles, self._n_dev)
        self._chunks = [devices.split(jnp.asarray(c)) for c in self._host_chunks]
        frame = _Frame(
            accel.tree,
            accel.prims,
            MaterialTable.from_materials(scene.materials),
            LightTable.from_scene(scene),
            jnp.asarray(scene.background.astype(np.float32)),
            jnp.asarray(camera_basis(scene.camera, width, height)),
            jnp.asarray([width, height], jnp.int32),
            jnp.float32(ambient),
        )
        self._frame = devices.replicate(frame)
        self._compiled = None
        self._sink = None

    def compile(self) -> float:
        """Compile the chunk program, or find it compiled in this process (then ~0 s).

        Returns:
            The seconds taken (also ``timings["compile"]``).
        """
        start = time.perf_counter()
        if self._compiled is None:
            args = (self._frame, self._chunks[0])
            key = (
                jax.tree_util.tree_structure(args),
                tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(args)),
                self.settings,
                self._n_dev,
            )
            entry = _COMPILED.get(key)
            if entry is None:
                fn, sink = _chunk_program(self.settings, self._n_dev)
                entry = _COMPILED[key] = (fn.lower(*args).compile(), sink)
            self._compiled, self._sink = entry
            self.timings["compile"] = time.perf_counter() - start
        return self.timings["compile"]

    def run(self) -> RenderResult:
        """Render the frame: a :class:`RenderResult`."""
        self.compile()
        width, height = self.width, self.height
        image = np.zeros((3, height, width), np.float32)
        kinds = ray_kinds(self.settings.depth)
        packet_counts = {k: np.zeros(3, np.int64) for k in kinds}
        stats = {
            k: {s: np.zeros((height, width), np.int64) for s in (*COUNTERS, "rays")} for k in kinds
        }
        start = time.perf_counter()
        with self._progress_bar() as bar:
            self._sink.bar = None if bar.disable else bar
            try:
                # Chunk c + 1 is queued before chunk c's results are copied out.
                pending = None
                for host, chunk in zip(self._host_chunks, self._chunks, strict=True):
                    out = self._compiled(self._frame, chunk)
                    if pending is not None:
                        _scatter(image, stats, packet_counts, *pending, width, height)
                    pending = (host, out)
                _scatter(image, stats, packet_counts, *pending, width, height)
            finally:
                self._sink.bar = None
        timings = dict(self.timings, execute=time.perf_counter() - start)
        timings["total"] = timings["build"] + timings["compile"] + timings["execute"]
        totals = {k: {s: int(v.sum()) for s, v in d.items()} for k, d in stats.items()}
        for k, (n_packets, steps, idle) in packet_counts.items():
            totals[k].update(packets=int(n_packets), packet_steps=int(steps), idle=int(idle))
        stats["totals"] = totals
        stats["rays"] = sum(d["rays"] for d in totals.values())
        return RenderResult(
            np.ascontiguousarray(image.transpose(1, 2, 0)), timings, stats, self.accel.stats
        )

    def _progress_bar(self):
        from tqdm import tqdm

        # One tick per tracing pass per device: primary, each reflection level, and the
        # shadow rays of each light (all levels at once).
        s = self.settings
        passes = (1 + s.depth) + self._frame.lights.count * bool(s.shadows)
        return tqdm(
            total=len(self._chunks) * passes * self._n_dev,
            unit="pass",
            disable=not s.progress,
            leave=False,
            desc=f"render {self.accel.kind} {self.width}x{self.height}",
            bar_format="{l_bar}{bar}| {elapsed}<{remaining}",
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
    reflection_packets: bool = False,
    shadow_packets: bool = False,
    slots: int = 64,
    progress: bool | None = None,
) -> PreparedRender:
    """Check the arguments, build the accel if named, and plan the render (nothing compiles
    yet): the arguments are :func:`render`'s.

    Returns:
        A :class:`PreparedRender`: ``.compile()`` returns the compile seconds, ``.run()`` the
        :class:`RenderResult`.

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
    acc = _resolve_accel(scene, accel)
    build_seconds = acc.stats.build_seconds if isinstance(accel, str) else 0.0
    settings = RenderSettings(
        trace=acc.config,
        depth=int(max_depth),
        shadows=bool(shadows),
        reflection_width=PACKET if reflection_packets else 1,
        shadow_width=PACKET if shadow_packets else 1,
        slots=int(slots),
        progress=bool(sys.stderr.isatty() if progress is None else progress),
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
    reflection_packets: bool = False,
    shadow_packets: bool = False,
    slots: int = 64,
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
        chunk_tiles: 8x8 tiles traced per jitted call (bounds memory; larger is faster).
        reflection_packets: trace reflected rays as 8x8 packets instead of one by one.
        shadow_packets: trace shadow rays as 8x8 packets (all from the light) instead of one by
            one. Per ray is the default: on the sphereflake at 1024x1024 it took 21 s against 39 s
            in packets (hit points on tiny spheres make a tile's shadow rays diverge), while on
            the tree scene packets were 12-40 % faster (benchmarks/RESULTS.md).
        slots: packets in flight per traversal.
        progress: show a progress bar (one tick per tracing pass per device); default: when
            stderr is a terminal. The bar needs host callbacks in the compiled code, and JAX's
            persistent compilation cache does not store such code.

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
        reflection_packets=reflection_packets,
        shadow_packets=shadow_packets,
        slots=slots,
        progress=progress,
    ).run()


def _scatter(image, stats, packet_counts, chunk, out, width, height):
    """Copy a chunk's per-tile results into the image and the statistics arrays."""
    color, kinds, packets = jax.device_get(out)
    for k, v in packets.items():
        packet_counts[k] += np.asarray(v, np.int64).sum(axis=0)
    color = np.asarray(color)
    lane = np.arange(PACKET)
    px = chunk[:, :1] * TILE + lane[None] % TILE
    py = chunk[:, 1:2] * TILE + lane[None] // TILE
    ok = (chunk[:, :1] >= 0) & (px < width) & (py < height)
    px, py = px[ok], py[ok]
    for k in range(3):
        image[k, py, px] = color[k][ok]
    for kind, d in kinds.items():
        for s, v in d.items():
            stats[kind][s][py, px] = np.asarray(v)[ok]


def _resolve_size(scene: Scene, width, height) -> tuple[int, int]:
    cam = scene.camera
    for name, v in (("width", width), ("height", height)):
        if v is not None and (not isinstance(v, (int, np.integer)) or v <= 0):
            raise SceneError(f"image {name} must be a positive integer, got {v!r}")
    if width is None and height is None:
        return cam.width, cam.height
    if height is None:
        return int(width), max(1, round(width * cam.height / cam.width))
    if width is None:
        return max(1, round(height * cam.width / cam.height)), int(height)
    return int(width), int(height)
