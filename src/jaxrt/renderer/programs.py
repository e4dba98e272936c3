"""The device programs that make, trace and move rays: camera rays, the traversal (with the
test of primitives outside the tree and the leaves rays start in), the primitives' entries at
hits, and the compaction of a sparse level's rays into a smaller chunk and back.

Each is cached per argument that changes its code (and the device count, so that it is part
of the cache key) and split over the devices: a device traces its share of the chunk's
tiles, dealt out in turn, on its core. Only the traversal, the hits' gather and the points'
leaves read the tree or the primitive table, so only they compile again for a scene of
another size bucket.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..accel import TraceConfig, cast, locate, outside_pass
from ..camera import primary_rays
from ..primitives import PrimTable
from ..traverse import Rays, prefix_count
from ._state import (
    BOUNCE_SPEC,
    HIT_SPEC,
    PACKET,
    PASS_SPEC,
    RAYS_SPEC,
    REP,
    SPLIT,
    Bounce,
    Pass,
    View,
)
from .compile import program


@functools.cache
def trace_program(
    config: TraceConfig, width: int, lanes: int, any_hit, counters: bool, n_devices: int
):
    """The traversal: (tree, rows, rays, any_hit) -> :class:`Pass`; ``width`` 64 keeps the
    tiles as packets, 1 traces per ray; ``lanes`` rays in flight per device; ``counters``
    False leaves the per-ray counters out of the loop (a render without statistics).

    ``any_hit`` None takes closest-hit or any-hit from the ``any_hit`` argument at run time (one
    executable for reflected and shadow rays, barely slower per ray than a loop specialised for
    one or the other); True or False specialises the loop (packets, where a run-time choice
    costs more) and ignores the argument. Traced one by one, the rays
    also take the leaf each starts in (``start``: :func:`locate_program`, or -1 for the root)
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
        return Pass(r.t, r.prim, r.stats, packets[None])

    specs = (REP, REP, RAYS_SPEC, REP) + ((SPLIT,) if width == 1 else ())
    specs += ((SPLIT, SPLIT),) if config.outside else ()
    return program(body, specs, PASS_SPEC, shading=False)


@functools.cache
def locate_program(n_devices: int):
    """The leaf that holds each of a level's points, where its reflected and shadow rays
    start: (tree, point origins) -> (P, 64) int32 (-1 outside the tree). One descent per
    point serves every ray from it (each light's shadow ray and the reflected ray), instead
    of a loop step per level for each ray."""

    def body(tree, origin):
        return locate(tree, *origin)

    # XLA's newer kernel emitter (as the traversal): a faster descent, a small compile either
    # way.
    return program(body, (REP, (SPLIT,) * 3), SPLIT, shading=False)


@functools.cache
def outside_program(config: TraceConfig, n_devices: int):
    """The rays' test against the primitives outside the tree (``config.outside``):
    (tree, rows, rays) -> (the rays' far ends cut at their hits, the hits) for the traversal
    to merge. A program of its own, so that the traversal's loop compiles one test only."""

    def body(tree, rows, rays):
        cut, prior = outside_pass(tree, rows, rays, config)
        # Only the new far ends: the other fields are the rays' own (no copy of each).
        return cut.tmax, prior

    # XLA's newer kernel emitter (as the traversal): the test runs in half the time, for a
    # small compile.
    return program(body, (REP, REP, RAYS_SPEC), (SPLIT, (SPLIT, SPLIT)), shading=False)


@functools.cache
def primary_program(per_ray: bool, n_devices: int):
    """Camera rays of a chunk's tiles: (view, tiles) -> (rays, their :class:`Bounce`).
    Traced per ray, their origins come per ray (the layout of reflected rays, so that one
    traversal executable serves both); in packets, one per packet (the shared camera origin
    saves work in the loop)."""

    def body(view: View, tiles):
        width, height = view.size[0], view.size[1]
        ox, oy, oz, dx, dy, dz, valid, _, _ = primary_rays(view.basis, tiles, width, height)
        shape = dx.shape
        o = tuple(jnp.broadcast_to(c, shape) for c in (ox, oy, oz))
        inf = jnp.full(shape, jnp.inf, jnp.float32)
        rays = Rays(*(o if per_ray else (ox, oy, oz)), dx, dy, dz, jnp.where(valid, 0.0, inf), inf)
        weight = jnp.where(valid, 1.0, 0.0).astype(jnp.float32)
        return rays, Bounce(o, (dx, dy, dz), valid, weight)

    return program(body, (REP, SPLIT), (RAYS_SPEC, BOUNCE_SPEC))


@functools.cache
def hit_program(n_devices: int):
    """The primitive table's entries at a pass's hits: (prims, prim) -> :class:`HitPrims`,
    one column per ray ((12 or 9, P * 64); the material (P * 64,)), split over the devices
    along the rays. The one shading step that reads the table: a
    scene of another size recompiles only this gather (and the traversal), not the shading."""

    def body(prims: PrimTable, prim):
        return prims.at(prim.reshape(-1))

    return program(body, (REP, SPLIT), HIT_SPEC)


@functools.cache
def compact_program(capacity: int, n_devices: int):
    """A level's reflected rays that are cast, moved to the front of a smaller chunk:
    (bounce, start leaves) of (P, 64) per device -> the same of (``capacity`` / 64, 64),
    the rays' near ends (0, +inf for padding), and each lane's place in the chunk it came
    from (:func:`merge_program`'s ``lanes``; the chunk's lane count for padding). The caller
    checks that no device has more than ``capacity`` rays cast (more would be dropped); the
    rays' origins and directions are the bounce's, their far ends +inf (:func:`next_level`)."""

    def body(b: Bounce, start):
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
        bounce = Bounce(tuple(map(take, b.o)), tuple(map(take, b.d)), active, weight)
        tmin = jnp.where(active, 0.0, jnp.inf)
        return bounce, tmin, jnp.where(active, take(start), -1), lanes.reshape(shape)

    return program(body, (BOUNCE_SPEC, SPLIT), (BOUNCE_SPEC, SPLIT, SPLIT, SPLIT))


@functools.cache
def merge_program(spec, n_devices: int):
    """What compact levels left (colour, or a :class:`KindOut`), added into the chunk's:
    (chunk's, compact, lanes) -> chunk's. ``spec``: the split of the arrays (the colour's
    leads with its 3 channels). Per-lane arrays add at ``lanes`` (from
    :func:`compact_program`), arrays of the same shape (packet counters) as they are."""

    def body(full, part, lanes):
        def add(f, c):
            if f.shape == c.shape:
                return f + c
            lead = f.shape[: f.ndim - 2]
            flat = f.reshape(*lead, -1).at[..., lanes.reshape(-1)]
            return flat.add(c.reshape(*lead, -1), mode="drop").reshape(f.shape)

        return jax.tree.map(add, full, part)

    return program(body, (spec, spec, SPLIT), spec)
