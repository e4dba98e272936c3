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
the primary ray and up to three bounces, each with its shadow rays. The recursion is unrolled
inside jit: one closest-hit traversal per level, then, since shadow rays do not change where
reflections go, each light's shadow rays for the hits of all levels in one traversal. The image is traced in chunks of tiles (one tile of 8x8 pixels is one packet), so
memory stays bounded for any image size, and every chunk reuses one compiled function.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jax.sharding import PartitionSpec as P

from . import devices
from .accel import ACCELS, Accel, build
from .camera import TILE, camera_basis, primary_rays, tile_order
from .errors import SceneError
from .primitives import surface_at
from .scene import Scene
from .shade import local_light, offset_scale, reflect
from .traverse import Rays, brute_force, trace
from ._padding import bucket_size

__all__ = ["RenderResult", "render", "ray_kinds"]

STATS = ("interior", "leaves", "tests", "iterations")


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
    tree_stats: object


def _cast(tree, rows, stack, rays: Rays, any_hit, width, slots, kinds, progress):
    """Trace (P, 64)-laid rays; ``width`` 64 keeps the tiles as packets, 1 traces per ray.

    Origins may be (P, 1) (shared per packet); they stay so when the packets are kept.
    """
    shape = rays.dx.shape
    if tree is None or width != shape[1]:
        rays = Rays(*(jnp.broadcast_to(c, shape) for c in rays))
    if tree is None:
        flat = [jnp.ravel(c) for c in rays]
        t, prim = brute_force(rows, *flat, any_hit=any_hit)
        live = (flat[6] < flat[7]).astype(jnp.int32)
        zero = jnp.zeros_like(live)
        n_rows = rows.shape[0]
        stats = dict(interior=zero, leaves=zero, tests=live * n_rows,
                     iterations=live * max(n_rows // 128, 1))
        if progress:
            jax.debug.callback(_pass_done, prim[0])
        return (t.reshape(shape), prim.reshape(shape), {k: v.reshape(shape) for k, v in stats.items()},
                jnp.zeros(3, jnp.int32))
    total = shape[0] * shape[1]
    packed = rays if width == shape[1] else Rays(*(c.reshape(total // width, width) for c in rays))
    r = trace(tree, rows, packed, any_hit=any_hit, slots=slots, stack=stack,
              triangles=kinds[0], spheres=kinds[1])
    stats = {k: getattr(r, k).reshape(shape) for k in STATS}
    packets = jnp.stack([jnp.sum((r.steps > 0).astype(jnp.int32)), jnp.sum(r.steps), r.idle])
    if progress:  # a host callback after the trace (it depends on the trace's result)
        jax.debug.callback(_pass_done, packets[0])
    return r.t.reshape(shape), r.prim.reshape(shape), stats, packets


class _Progress:
    """The progress bar of the render in flight: it advances as each device ends a pass."""

    bar = None


def _pass_done(_packets):
    bar = _Progress.bar
    if bar is not None:
        bar.update(1)


def _render_chunk(tree, prims, mats, lights, background, basis, tiles, size, ambient, *,
                  stack, depth, shadows, refl_width, shadow_width, slots, kinds_present, progress):
    rows = prims.rows
    width, height = size[0], size[1]
    ox, oy, oz, dx, dy, dz, valid, _, _ = primary_rays(basis, tiles, width, height)
    shape = dx.shape
    inf = jnp.full(shape, jnp.inf, jnp.float32)
    rays = Rays(ox, oy, oz, dx, dy, dz, jnp.where(valid, 0.0, jnp.inf), inf)
    t, prim, st, pk = _cast(tree, rows, stack, rays, False, TILE * TILE, slots, kinds_present,
                            progress)
    packets = {"primary": pk}
    ox, oy, oz = (jnp.broadcast_to(c, shape) for c in (ox, oy, oz))
    kinds = {"primary": dict(st, rays=valid.astype(jnp.int32))}
    weight = jnp.where(valid, 1.0, 0.0).astype(jnp.float32)
    active = valid
    flat = lambda a: a.reshape(-1)
    levels = []
    # Closest hits, level by level (unrolled): the primary hit and up to `depth` reflections.
    for level in range(depth + 1):
        hit = active & (prim >= 0)
        surf = surface_at(prims, flat(prim), *(flat(c) for c in (ox, oy, oz, dx, dy, dz)), flat(t))
        surf = {k: v.reshape(shape) for k, v in surf.items()}
        m = surf["material"]
        mat = dict(r=mats[0][m], g=mats[1][m], b=mats[2][m], kd=mats[3][m], ks=mats[4][m],
                   shine=mats[5][m])
        eps = offset_scale(surf["px"], surf["py"], surf["pz"], t)
        origin = (surf["px"] + eps * surf["gx"], surf["py"] + eps * surf["gy"],
                  surf["pz"] + eps * surf["gz"])
        levels.append(dict(surf=surf, mat=mat, hit=hit, active=active, weight=weight,
                           origin=origin, view=(-dx, -dy, -dz)))
        if level == depth:
            break
        # Reflected rays where the surface is specular.
        active = hit & (mat["ks"] > 0.0)
        weight = weight * jnp.where(active, mat["ks"], 0.0)
        ox, oy, oz = origin
        dx, dy, dz = reflect(dx, dy, dz, surf["nx"], surf["ny"], surf["nz"])
        rays = Rays(ox, oy, oz, dx, dy, dz, jnp.where(active, 0.0, jnp.inf), inf)
        refl_slots = slots * (TILE * TILE) // refl_width
        t, prim, st, pk = _cast(tree, rows, stack, rays, False, refl_width, refl_slots,
                                kinds_present, progress)
        kinds[f"reflection{level + 1}"] = dict(st, rays=active.astype(jnp.int32))
        packets[f"reflection{level + 1}"] = pk

    # Direct light at every level's hits. Shadow rays do not change where reflections go, so
    # the hits of all levels are stacked along the packet axis and each light's shadow rays for
    # all of them are traced in one pass (one traversal loop in the program, not one per level).
    n = len(levels)
    cat = lambda xs: jnp.concatenate(xs, axis=0)
    surf = {k: cat([lv["surf"][k] for lv in levels]) for k in levels[0]["surf"]}
    surf["origin"] = tuple(cat([lv["origin"][k] for lv in levels]) for k in range(3))
    surf["hit"] = cat([lv["hit"] for lv in levels])
    mat = {k: cat([lv["mat"][k] for lv in levels]) for k in levels[0]["mat"]}
    view = tuple(cat([lv["view"][k] for lv in levels]) for k in range(3))
    stacked = surf["hit"].shape

    def light_step(i, carry):
        rgb, sstats, spackets = carry
        lp, lc = lights[:3, i], lights[3:, i]
        found = {}

        def visible(facing, d):
            if not shadows:
                return facing
            lo = jnp.where(facing, 0.0, jnp.inf)
            at_light = [jnp.broadcast_to(lp[k], (stacked[0], 1)) for k in range(3)]
            srays = Rays(*at_light, d[0], d[1], d[2], lo, jnp.full(stacked, 1.0 - 1e-6, jnp.float32))
            _, occ, s, spk = _cast(tree, rows, stack, srays, True, shadow_width,
                                   slots * (TILE * TILE) // shadow_width, kinds_present, progress)
            found.update(s, rays=facing.astype(jnp.int32), packets=spk)
            return facing & (occ < 0)

        contrib, _, _ = local_light(surf, view, mat, lp, lc, visible)
        rgb = tuple(a + b for a, b in zip(rgb, contrib))
        if found:
            sstats = {k: sstats[k] + found[k] for k in sstats}
            spackets = spackets + found["packets"]
        return rgb, sstats, spackets

    zero = jnp.zeros(stacked, jnp.float32)
    sstats = {k: jnp.zeros(stacked, jnp.int32) for k in (*STATS, "rays")}
    direct, sstats, spackets = lax.fori_loop(0, lights.shape[1], light_step,
                                             ((zero, zero, zero), sstats, jnp.zeros(3, jnp.int32)))
    color = [jnp.zeros(shape, jnp.float32) for _ in range(3)]
    for k, c in enumerate("rgb"):
        local = jnp.where(surf["hit"], direct[k] + ambient * mat["kd"] * mat[c], background[k])
        for level, lv in enumerate(levels):
            part = local[level * shape[0]:(level + 1) * shape[0]]
            color[k] = color[k] + jnp.where(lv["active"], lv["weight"] * part, 0.0)
    kinds["shadow"] = {k: v.reshape(n, *shape).sum(axis=0) for k, v in sstats.items()}
    packets["shadow"] = spackets
    # Per-device packet counters, (1, 3) each so that the devices' rows stack up.
    return jnp.stack(color), kinds, {k: v[None] for k, v in packets.items()}


@functools.lru_cache(maxsize=None)
def _chunk_function(statics: tuple, n_devices: int):
    """The jitted chunk renderer for these static settings, split over the devices: each
    device traces its share of the chunk's tiles (dealt out in turn) on its own core."""
    body = functools.partial(_render_chunk, **dict(statics))
    rep, split = P(), P(devices.AXIS)
    return jax.jit(jax.shard_map(body, mesh=devices.mesh(), in_specs=(rep,) * 6 + (split, rep, rep),
                                 out_specs=(P(None, devices.AXIS), split, split), check_vma=False))


_COMPILED: dict = {}


def _scene_arrays(scene: Scene):
    """Materials (6, M) and lights (6, L) padded to bucket sizes, so that scenes of similar size
    share a compiled render; padding lights have zero intensity and cast no shadow rays."""
    m = scene.materials
    mats = np.zeros((6, bucket_size(m.count, 8)), np.float32)
    mats[:, : m.count] = np.concatenate([m.color, m.kd[None], m.ks[None], m.shine[None]])
    lights = np.zeros((6, bucket_size(scene.num_lights, 1)), np.float32)
    lights[:, : scene.num_lights] = np.concatenate([scene.light_position, scene.light_color])
    return jnp.asarray(mats), jnp.asarray(lights), jnp.asarray(scene.background.astype(np.float32))


def render(scene: Scene, *, accel="kd", width: int | None = None, height: int | None = None,
           max_depth: int = 3, shadows: bool = True, ambient: float = 0.0,
           chunk_tiles: int = 16384, reflection_packets: bool = False,
           shadow_packets: bool = False, slots: int = 64,
           progress: bool | None = None) -> RenderResult:
    """Render a scene with Whitted ray tracing.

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
    width, height = _resolve_size(scene, width, height)
    if not isinstance(max_depth, (int, np.integer)) or max_depth < 0:
        raise SceneError(f"max_depth must be a non-negative integer, got {max_depth!r}")
    if not np.isfinite(ambient):
        raise SceneError("ambient must be finite")
    timings = {"build": 0.0}
    if isinstance(accel, Accel):
        tree = accel
    elif isinstance(accel, str):
        if accel not in ACCELS:
            raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
        tree = build(scene, accel)
        timings["build"] = tree.stats.build_seconds
    else:
        raise SceneError(f"accel must be a name or an Accel, got {type(accel).__name__}")

    tiles = tile_order(width, height)
    n_dev = devices.count()
    per_call = max(min(chunk_tiles, bucket_size(tiles.shape[0], 1)), n_dev)
    per_call = -(-per_call // n_dev) * n_dev
    n_chunks = -(-tiles.shape[0] // per_call)
    padded = np.full((n_chunks * per_call, 2), -1, np.int32)
    padded[: tiles.shape[0]] = tiles
    mats, lights, background = _scene_arrays(scene)
    basis = jnp.asarray(camera_basis(scene.camera, width, height))
    size = jnp.asarray([width, height], jnp.int32)
    show = bool(sys.stderr.isatty() if progress is None else progress)
    statics = tuple(sorted(dict(
        stack=tree.stack, depth=int(max_depth), shadows=bool(shadows),
        refl_width=TILE * TILE if reflection_packets else 1,
        shadow_width=TILE * TILE if shadow_packets else 1, slots=int(slots),
        kinds_present=tree.kinds_present, progress=show).items()))
    fixed = devices.replicate((tree.tree, tree.prims, mats, lights, background, basis))
    extra = devices.replicate((size, jnp.float32(ambient)))
    # Each chunk's tiles dealt out between the devices (kept on the host for the scatter).
    host_chunks = [devices.interleave(padded[c * per_call:(c + 1) * per_call], n_dev)
                   for c in range(n_chunks)]
    chunks = [devices.split(jnp.asarray(c)) for c in host_chunks]
    args = (*fixed, chunks[0], *extra)
    key = (jax.tree_util.tree_structure(args),
           tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(args)), statics, n_dev)
    start = time.perf_counter()
    compiled = _COMPILED.get(key)
    if compiled is None:
        compiled = _chunk_function(statics, n_dev).lower(*args).compile()
        _COMPILED[key] = compiled
    timings["compile"] = time.perf_counter() - start

    image = np.zeros((3, height, width), np.float32)
    kinds = ray_kinds(max_depth)
    packet_counts = {k: np.zeros(3, np.int64) for k in kinds}
    stats = {k: {s: np.zeros((height, width), np.int64) for s in (*STATS, "rays")} for k in kinds}
    from tqdm import tqdm

    start = time.perf_counter()
    # One tick per tracing pass per device: primary, each reflection level, and the shadow
    # rays of each light (all levels at once).
    passes = (1 + max_depth) + lights.shape[1] * bool(shadows)
    bar = tqdm(total=n_chunks * passes * n_dev, unit="pass", disable=not show, leave=False,
               desc=f"render {tree.kind} {width}x{height}", bar_format="{l_bar}{bar}| {elapsed}<{remaining}")
    _Progress.bar = None if bar.disable else bar
    pending = None
    for c in range(n_chunks):
        chunk = host_chunks[c]
        out = compiled(*fixed, chunks[c], *extra)
        if pending is not None:
            _scatter(image, stats, packet_counts, *pending, width, height)
        pending = (chunk, out)
    if pending is not None:
        _scatter(image, stats, packet_counts, *pending, width, height)
    _Progress.bar = None
    bar.close()
    timings["execute"] = time.perf_counter() - start
    timings["total"] = timings["build"] + timings["compile"] + timings["execute"]
    totals = {k: {s: int(v.sum()) for s, v in d.items()} for k, d in stats.items()}
    for k, (n_packets, steps, idle) in packet_counts.items():
        totals[k].update(packets=int(n_packets), packet_steps=int(steps), idle=int(idle))
    stats["totals"] = totals
    stats["rays"] = sum(d["rays"] for d in totals.values())
    return RenderResult(np.ascontiguousarray(image.transpose(1, 2, 0)), timings, stats, tree.stats)


def _scatter(image, stats, packet_counts, chunk, out, width, height):
    """Copy a chunk's per-tile results into the image and the statistics arrays."""
    color, kinds, packets = jax.device_get(out)
    for k, v in packets.items():
        packet_counts[k] += np.asarray(v, np.int64).sum(axis=0)
    color = np.asarray(color)
    lane = np.arange(TILE * TILE)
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
