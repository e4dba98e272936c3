"""The per-ray loop around the lanes' step (:mod:`._lanes`): the queue of rays, the
lanes' refills (every few iterations, or for any-hit rays as soon as enough lanes are free),
the result rows, and :func:`_trace_single`, the loop itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from ._common import (
    COUNTERS,
    Counters,
    Rays,
    TraceResult,
    _assign,
    _enter_root,
    _fetch,
    _once,
    _queue,
    _refill_every,
    _reset_counters,
)
from ._lanes import _DONE, _Lanes, _Single, _SingleLoop, _step

#: Rays one by one with any-hit refill their free lanes as soon as one lane in
#: ``REFILL_FREE`` is free, at least ``REFILL_MIN`` and at most ``refill`` iterations apart,
#: instead of every ``refill`` (8) iterations: shadow rays are short (the tree's: 5.6 to 20.8
#: iterations a ray, by light), and with a fixed period a finished lane waits ~4 iterations
#: for its next ray. Every ray so (closest-hit too) lost on the sphereflake (its camera and
#: reflected rays slower); other shares of free lanes and other least periods did no better,
#: and refilling every 4 iterations instead of 8 for all rays gained less or lost.
REFILL_FREE = 3
REFILL_MIN = 2

#: Rays one by one with a static closest hit (``jaxrt.intersect``) refill every this many
#: iterations at most (``refill`` if smaller): since a ray takes ~11 iterations (part 14 of
#: the benchmark notes), a lane waiting ~4 of 8 for its next ray was a large share.
#: Refilling as soon as a third of the lanes are free (as shadow rays do) gained less. A
#: frame's closest-hit passes (any-hit chosen at run time, in a loop shared with shadow rays)
#: keep ``refill``: every 4 there did not pay.
CLOSEST_REFILL = 4

#: Words of a per-ray result row: t's float32 bits, prim, then the counters if counted. The
#: loop writes a finished lane's row with one scatter (refills are frequent for shadow rays,
#: and one scatter per output cost ~12 us per 4096 lanes each).
_T, _PRIM, _STATS = 0, 1, 2


def _single_outputs(num_rays: int, counters: bool, count) -> jax.Array:
    """The per-ray loop's result rows before any is written: misses. ``count`` (the queued
    rays, never negative) makes the rows a value of the run: as a constant, XLA folded them
    into the program (4 M rays: 100 MB, a second of compile, copied every run)."""
    i32 = jnp.int32
    inf = lax.bitcast_convert_type(jnp.float32(jnp.inf), i32)
    first = jnp.where(count < 0, 0, jnp.stack([inf, jnp.asarray(-1, i32)]))
    rows = [jnp.broadcast_to(first, (num_rays, _STATS))]
    if counters:
        rows.append(jnp.zeros((num_rays, len(COUNTERS)), i32))
    return jnp.concatenate(rows, axis=1)


def _write_rows(k: _Single, loop: _SingleLoop) -> jax.Array:
    """The result rows with the finished lanes' rows written (an empty lane's: dropped)."""
    s = loop.lanes
    i32 = jnp.int32
    t = lax.bitcast_convert_type(jnp.where(s.prim >= 0, s.best, jnp.inf), i32)
    row = jnp.stack([t, s.prim, *(s.stats if k.counters else ())], axis=1)
    return loop.out.at[jnp.where(s.done, s.ray_id, k.rays.dx.shape[0])].set(row, mode="drop")


def _load(k: _Single, loop: _SingleLoop) -> _SingleLoop:
    """Write finished lanes' results, then give free lanes the next rays of the queue."""
    s = loop.lanes
    free = s.done
    out = _write_rows(k, loop)
    rid, gets, nxt, src = _assign(free, loop.next, k.queue, k.queued, s.ray_id)
    ray = _fetch(k.rays, src, gets, s.ray)
    # The reciprocals and the root box entry again, from the ray (the same values bit for
    # bit, and four gathers fewer per refill: shadow rays 0.92-0.97x in an A/B).
    inv, lo, _ = _enter_root(ray, k.root_box)
    zero = jnp.zeros(s.best.shape, jnp.int32)
    lanes = _Lanes(
        ray_id=rid,
        ray=ray,
        inv=inv,
        node=jnp.where(gets, k.first[src], s.node),
        t_in=jnp.where(gets, lo, s.t_in),
        t_out=s.t_out,
        cur=jnp.where(gets, 0, s.cur),
        end=jnp.where(gets, 0, s.end),
        best=jnp.where(gets, ray.tmax, s.best),
        prim=jnp.where(gets, -1, s.prim),
        stats=_reset_counters(s.stats, gets, zero),
    )
    return _SingleLoop(lanes, nxt, loop.idle, out)


def _start(k: _Single, slots: int) -> _SingleLoop:
    """The loop's first carry: every lane free, no result written."""
    S, P = slots, k.rays.dx.shape[0]
    f32, i32 = jnp.float32, jnp.int32
    zf = jnp.zeros((S,), f32)
    zi = jnp.zeros((S,), i32)
    return _SingleLoop(
        lanes=_Lanes(
            ray_id=jnp.full((S,), P, i32),
            ray=Rays(*(zf for _ in k.rays)),
            inv=(zf, zf, zf),
            node=zi + _DONE,
            t_in=zf,
            t_out=zf,
            cur=zi,
            end=zi,
            best=zf,
            prim=zi - 1,
            stats=Counters(*(zi for _ in COUNTERS)) if k.counters else None,
        ),
        next=jnp.asarray(0, i32),
        idle=jnp.asarray(0, i32),
        out=_single_outputs(P, k.counters, k.queued),
    )


def _body(k: _Single, slots: int, refill: int):
    """The outer loop's body: refill the free lanes, then step until the next refill."""
    free = lambda loop: jnp.sum((loop.lanes.node == _DONE).astype(jnp.int32))  # noqa: E731
    load = lambda loop: _load(k, loop)  # noqa: E731
    step = lambda loop: _step(k, loop)  # noqa: E731
    return _refill_body(k.any_hit, slots, refill, k.queued, free, load, step)


def _refill_body(any_hit, slots: int, refill: int, queued, free, load, step):
    """The outer loop's body for rays one by one (this loop's and the BVH loop's): ``load``
    (write the finished lanes' results, give the free ones rays), then ``step`` until the
    next refill. With a closest hit known when compiling, every :data:`CLOSEST_REFILL` steps
    (``refill`` if fewer); otherwise as soon as one lane in :data:`REFILL_FREE` is free, at
    least :data:`REFILL_MIN` and at most ``refill`` steps apart (a closest-hit call of an
    executable that takes any hit at run time keeps the fixed period). ``free(loop)``: how
    many of the ``slots`` lanes are free; ``loop.next``: the next ray of the ``queued``."""
    if any_hit is False:
        return _refill_every(min(refill, CLOSEST_REFILL), load, step)
    S, i32 = slots, jnp.int32
    free_enough = S // REFILL_FREE
    if any_hit is not True:
        free_enough = jnp.where(any_hit, free_enough, S + 1)

    def stepping(c):
        i, loop = c
        n_free = free(loop)
        wait = (n_free < free_enough) | (loop.next >= queued)
        return (i < REFILL_MIN) | ((i < refill) & wait & (n_free < S))

    def body(loop):
        c = (jnp.asarray(0, i32), load(loop))
        return lax.while_loop(stepping, lambda c: (c[0] + 1, step(c[1])), c)[1]

    return body


def _trace_single(
    tree, rows, rays, any_hit, *, slots, refill, triangles, spheres, counters, start
) -> TraceResult:
    """:func:`~jaxrt.traverse.trace_rays` for packets of one ray: each lane walks its own ray
    along ropes.

    A ray starts at the root, or in its ``start`` leaf (:func:`locate` of its origin: -1 for
    the root), which saves the loop the steps down to it. Each iteration, every lane in turn
    leaves its leaf for its exit node (when its primitives are tested), visits a node
    (descends an interior node, or enters a leaf and finds where the ray leaves it) and
    tests one primitive of its leaf; all three use the state as the previous step left it.
    A lane still testing its leaf visits its exit node instead: it walks the rope of its exit
    face down at the leaf's exit, and passes through an empty leaf there to that leaf's
    rope, so the descent after a leaf overlaps its tests (the walk takes the decisions the
    lane would take after the leaf: the same cells, in the same order, and the same hits, in
    fewer iterations a ray on every scene measured). Leaves come front to back along the ray:
    a closest-hit ray ends as soon as the next cell starts beyond its best hit. There is no
    stack.
    """
    P = rays.dx.shape[0]
    f32, i32 = jnp.float32, jnp.int32
    flat = Rays(*(c[:, 0] for c in rays))
    root_box = tree.box[0]
    # Clip the rays to the root box; each starts in its ``start`` leaf, or at the root.
    _, lo0, hi0 = _enter_root(flat, root_box)
    first = jnp.zeros((P,), i32) if start is None else jnp.maximum(start.reshape(-1), 0)
    queue, queued = _queue((flat.tmin < flat.tmax) & (lo0 <= hi0))
    once, bits = _once(queued)  # shared values computed once per step (see _once)
    k = _Single(
        tree, rows, flat, any_hit, triangles, spheres, counters, first, queue, queued,
        root_box, once, bits,
    )  # fmt: skip
    state = _start(k, slots)

    def cond(loop: _SingleLoop):
        # Every lane is done when the largest node is _DONE (a max of int32 compiles to a
        # kernel a tenth the size of an any() of booleans).
        return (jnp.max(loop.lanes.node) > _DONE) | (loop.next < queued)

    state = lax.while_loop(cond, _body(k, slots, refill), state)
    out = _write_rows(k, state)
    stats = Counters(*(out[:, _STATS + j] for j in range(len(COUNTERS)))) if counters else None
    return TraceResult(
        lax.bitcast_convert_type(out[:, _T:_PRIM], f32),
        out[:, _PRIM : _PRIM + 1],
        Counters(*(c[:, None] for c in stats)) if counters else None,
        stats.iterations if counters else jnp.zeros((P,), i32),
        state.idle,
    )
