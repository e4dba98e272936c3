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
from .errors import MAX_IMAGE_SIDE, SceneError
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
from .stats import KindStats, PacketCounts, RenderStats
from .traverse import COUNTERS, Counters, Rays
from .tree import FrozenTree, TreeStats

__all__ = ["RenderResult", "PreparedRender", "render", "prepare_render"]

PACKET = TILE * TILE


@dataclasses.dataclass
class RenderResult:
    """What :func:`render` returns.

    Attributes:
        image: linear RGB, float32, shape (H, W, 3).
        timings: seconds: ``build`` (tree), ``compile`` (jit lowering and compilation, 0 when the
            compiled function was cached), ``execute`` (tracing and shading), ``total``.
        stats: the traversal statistics per ray kind (:class:`~jaxrt.stats.RenderStats`:
            ``primary``, ``reflections[k]``, ``shadow``, ``shadow_per_light[i]``, each with
            (H, W) counter arrays, rays per pixel, totals and packet counters).
        tree_stats: the acceleration structure's :class:`~jaxrt.tree.TreeStats`.

    In Jupyter a result shows as its image (sRGB).
    """

    image: np.ndarray
    timings: dict
    stats: RenderStats
    tree_stats: TreeStats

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
    scene_size: jax.Array  # the scene's size (:meth:`~jaxrt.scene.Scene.size`), for offsets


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


class _KindOut(NamedTuple):
    """One ray kind's statistics from a chunk: per-ray counters and rays cast, (P, 64) (shadow
    rays: (L, P, 64), one row per light), and the packet counters, (1, 3) (shadow: (1, L, 3)),
    with a leading axis of one so that the devices' rows stack up."""

    stats: Counters
    rays: jax.Array
    packets: jax.Array


class _ChunkOut(NamedTuple):
    """What the chunk program returns."""

    color: jax.Array  # (3, P, 64)
    traced: tuple  # _KindOut of the primary rays, then each reflection level
    shadow: _KindOut  # per light


def _kind_out(r: _Pass, cast) -> _KindOut:
    return _KindOut(r.stats, cast.astype(jnp.int32), r.packets[None])


def _trace_levels(frame: _Frame, tiles, settings: RenderSettings, sink):
    """Primary rays and up to ``depth`` reflections, level by level (unrolled).

    Returns the levels' hits (:class:`_Level`), and the statistics of the primary rays and of
    each reflection level (:class:`_KindOut`).
    """
    width, height = frame.size[0], frame.size[1]
    ox, oy, oz, dx, dy, dz, valid, _, _ = primary_rays(frame.basis, tiles, width, height)
    shape = dx.shape
    inf = jnp.full(shape, jnp.inf, jnp.float32)
    rays = Rays(ox, oy, oz, dx, dy, dz, jnp.where(valid, 0.0, jnp.inf), inf)
    r = _trace_pass(frame, rays, settings, sink, any_hit=False, width=PACKET)
    traced = [_kind_out(r, valid)]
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
        point = shading_point(surf, r.t, d, frame.materials, hit, frame.scene_size)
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
        traced.append(_kind_out(r, active))
    return levels, tuple(traced)


def _light_levels(frame: _Frame, points: ShadingPoint, settings: RenderSettings, sink):
    """Direct light from every light at the stacked hits of all levels.

    Shadow rays do not change where reflections go, so the hits of all levels come stacked
    along the packet axis and each light's shadow rays for all of them are traced in one pass
    (one traversal loop in the program per light loop, not one per level).

    Returns ((r, g, b) direct light, and the shadow rays' statistics per light, summed over the
    levels: a :class:`_KindOut` whose arrays have a leading light axis).
    """
    stacked = points.hit.shape
    n_levels = stacked[0] // (settings.depth + 1)

    def per_pixel(a):  # (levels x P, 64) -> (P, 64): sum over the levels
        return a.reshape(settings.depth + 1, n_levels, *stacked[1:]).sum(axis=0)

    def light_step(i, carry):
        rgb, stats, rays_cast, packets = carry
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
            # This light's row of the statistics.
            stats = Counters(
                *(a.at[i].set(per_pixel(c)) for a, c in zip(stats, r.stats, strict=True))
            )
            rays_cast = rays_cast.at[i].set(per_pixel(light.facing.astype(jnp.int32)))
            packets = packets.at[i].set(r.packets)
        contrib = direct_light(points, light, lc, visible)
        return tuple(a + b for a, b in zip(rgb, contrib, strict=True)), stats, rays_cast, packets

    zero = jnp.zeros(stacked, jnp.float32)
    rows = frame.lights.count if settings.shadows else 0  # no shadow rays: no statistics
    per_light = jnp.zeros((rows, n_levels, *stacked[1:]), jnp.int32)
    carry = (
        (zero, zero, zero),
        Counters(*(per_light for _ in COUNTERS)),
        per_light,
        jnp.zeros((rows, 3), jnp.int32),
    )
    direct, stats, rays_cast, packets = lax.fori_loop(0, frame.lights.count, light_step, carry)
    return direct, _KindOut(stats, rays_cast, packets[None])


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
    """One chunk of tiles (P, 2) on one device: a :class:`_ChunkOut`."""
    levels, traced = _trace_levels(frame, tiles, settings, sink)
    # Stack the levels' hits along the packet axis (the second-to-last of every field).
    points = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=-2), *[lv.point for lv in levels])
    direct, shadow = _light_levels(frame, points, settings, sink)
    return _ChunkOut(_composite(frame, levels, points, direct), traced, shadow)


@functools.cache
def _chunk_program(settings: RenderSettings, n_devices: int):
    """The jitted chunk renderer for these settings, split over the devices (each device
    traces its share of the chunk's tiles, dealt out in turn, on its own core), and the
    progress sink its host callbacks report to."""
    sink = _ProgressSink()
    body = functools.partial(_render_chunk, settings=settings, sink=sink)
    rep, split = P(), P(devices.AXIS)
    per_light = P(None, devices.AXIS)  # (L, P, 64): split along the packets
    out_specs = _ChunkOut(per_light, split, _KindOut(per_light, per_light, split))
    fn = jax.jit(
        jax.shard_map(
            body, mesh=devices.mesh(), in_specs=(rep, split), out_specs=out_specs, check_vma=False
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
        self._num_lights = scene.num_lights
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
            jnp.float32(scene.size()),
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
        # Results are kept in the chunks' own layout (rows of 64 lanes, chunk after chunk: plain
        # copies) and put in image order once at the end.
        rows = sum(c.shape[0] for c in self._host_chunks)
        color = np.zeros((3, rows, PACKET), np.float32)
        traced = [_HostKind.zeros((rows, PACKET)) for _ in range(1 + self.settings.depth)]
        lights = self._num_lights if self.settings.shadows else 0
        shadow = _HostKind.zeros((lights, rows, PACKET))
        start = time.perf_counter()
        with self._progress_bar() as bar:
            self._sink.bar = None if bar.disable else bar
            try:
                # Chunk c + 1 is queued before chunk c's results are copied out.
                pending, row = None, 0
                for chunk in self._chunks:
                    out = self._compiled(self._frame, chunk)
                    if pending is not None:
                        row = _store(color, traced, shadow, row, pending)
                    pending = out
                _store(color, traced, shadow, row, pending)
            finally:
                self._sink.bar = None
        pixels = _pixel_rows(self._host_chunks, width, height)
        image = np.stack([c.reshape(-1)[pixels] for c in color], axis=-1)
        per_light = tuple(shadow.kind(pixels, i) for i in range(lights))
        if not lights:  # no shadow rays: every light's statistics are zero
            per_light = (_no_rays(height, width),) * self._num_lights
        stats = RenderStats(
            primary=traced[0].kind(pixels),
            reflections=tuple(k.kind(pixels) for k in traced[1:]),
            shadow=shadow.total(pixels) if lights else _no_rays(height, width),
            shadow_per_light=per_light,
        )
        timings = dict(self.timings, execute=time.perf_counter() - start)
        timings["total"] = timings["build"] + timings["compile"] + timings["execute"]
        return RenderResult(image, timings, stats, self.accel.stats)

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

    Limits: an image side above :data:`jaxrt.errors.MAX_IMAGE_SIDE` (65536 pixels) is refused,
    and so is a render whose estimated host memory (:func:`_render_memory`: the image and the
    per-pixel ray statistics, which grow with ``max_depth``, and the chunk buffers) exceeds the
    machine's physical memory (or a container's cgroup limit), before anything image-sized is
    allocated. Render smaller (``width``/``height``, ``jaxrt render --size``) or with fewer
    reflection levels (``max_depth``, ``--depth``) to go on.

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
    _check_memory(width, height, int(max_depth), scene.num_lights, int(chunk_tiles))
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
            one. Per ray is the default: in the recorded run (benchmarks/RESULTS.md, 1024x1024)
            the sphereflake took 20.9 s per ray against 34.3 s with shadows in packets (hit
            points on tiny spheres make a tile's shadow rays diverge), while packets were faster
            on flat scenes (tree 8.1 s against 10.7 s, ships 4.1 s against 6.3 s).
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


class _HostKind(NamedTuple):
    """Host arrays of one ray kind, filled chunk by chunk in the chunks' layout: counters and
    rays (..., rows, 64) int32, packet counters (..., 3) int64 (shadow rays: a leading light
    axis)."""

    stats: Counters
    rays: np.ndarray
    packets: np.ndarray

    @classmethod
    def zeros(cls, shape) -> _HostKind:
        return cls(
            Counters(*(np.zeros(shape, np.int32) for _ in COUNTERS)),
            np.zeros(shape, np.int32),
            np.zeros((*shape[:-2], 3), np.int64),
        )

    def store(self, row: int, got: _KindOut) -> None:
        """Copy one chunk's rows (and add its packet counters), from ``row`` on."""
        # Per light: the scene's lights only (the rest of the chunk's rows is padding).
        lights = self.rays.shape[0] if self.rays.ndim == 3 else None
        for dst, src in zip((*self.stats, self.rays), (*got.stats, got.rays), strict=True):
            src = np.asarray(src)[:lights]
            dst[..., row : row + src.shape[-2], :] = src
        self.packets[...] += np.asarray(got.packets, np.int64).sum(axis=0)[:lights]

    def kind(self, pixels, *index) -> KindStats:
        """The :class:`KindStats` in image layout (of light ``index`` for shadow rays)."""
        return KindStats(
            Counters(*(a[index].reshape(-1)[pixels] for a in self.stats)),
            self.rays[index].reshape(-1)[pixels],
            PacketCounts(*(int(x) for x in self.packets[index])),
        )

    def total(self, pixels) -> KindStats:
        """Shadow rays: the sum over the lights, in image layout."""
        return KindStats(
            Counters(*(a.sum(axis=0, dtype=np.int32).reshape(-1)[pixels] for a in self.stats)),
            self.rays.sum(axis=0, dtype=np.int32).reshape(-1)[pixels],
            PacketCounts(*(int(x) for x in self.packets.sum(axis=0))),
        )


def _no_rays(height: int, width: int) -> KindStats:
    """The statistics of a ray kind none of which was cast (read-only zero arrays)."""
    zero = np.broadcast_to(np.zeros((), np.int32), (height, width))
    return KindStats(Counters(*(zero for _ in COUNTERS)), zero, PacketCounts(0, 0, 0))


def _store(color, traced, shadow, row: int, out: _ChunkOut) -> int:
    """Copy a chunk's results into the host arrays from ``row`` on; returns the next row."""
    out = jax.device_get(out)
    c = np.asarray(out.color)
    color[:, row : row + c.shape[1]] = c
    for host, got in zip(traced, out.traced, strict=True):
        host.store(row, got)
    if shadow.rays.shape[0]:
        shadow.store(row, out.shadow)
    return row + c.shape[1]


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
    width: int, height: int, max_depth: int, num_lights: int = 1, chunk_tiles: int = 16384
) -> int:
    """Estimated host memory, in bytes, of rendering a ``width`` x ``height`` image: the float32
    image (and its final copy), the int32 statistics arrays (5 per ray kind per pixel; the
    kinds are primary, one per reflection level, each light's shadow rays and their sum), the
    tile lists and the chunk buffers (two chunks in flight, on the device and copied to the
    host). The tree and the compiled program come on top; they do not grow with the image."""
    pixels = width * height
    tiles = -(-width // TILE) * -(-height // TILE)
    kinds = 1 + max_depth + num_lights + 1
    per_pixel = 2 * 3 * 4 + kinds * (len(COUNTERS) + 1) * 4
    chunk_pixels = max(1, min(chunk_tiles, tiles)) * PACKET
    per_chunk_pixel = 3 * 4 + kinds * (len(COUNTERS) + 1) * 4
    return pixels * per_pixel + tiles * 96 + 4 * chunk_pixels * per_chunk_pixel


def _machine_memory() -> int | None:
    """Physical memory in bytes, or a smaller cgroup (container) limit; None if unknown."""
    import os

    limits = []
    try:
        limits.append(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        pass
    for name in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(name) as fh:
                text = fh.read(64).strip()
        except OSError:
            continue
        if text.isdigit():
            limits.append(int(text))
    limits = [m for m in limits if m > 0]
    return min(limits) if limits else None


def _check_memory(
    width: int, height: int, max_depth: int, num_lights: int, chunk_tiles: int
) -> None:
    """Refuse a render whose :func:`_render_memory` exceeds :func:`_machine_memory`."""
    need = _render_memory(width, height, max_depth, num_lights, chunk_tiles)
    have = _machine_memory()
    if have is not None and need > have:
        gib = 1024**3
        raise SceneError(
            f"a {width}x{height} render with max_depth {max_depth} needs about "
            f"{need / gib:.1f} GiB of memory (image and per-pixel ray statistics), more than "
            f"this machine's {have / gib:.1f} GiB; render smaller (--size, or width=/height=) "
            f"or with fewer reflection levels (--depth, max_depth=)"
        )
