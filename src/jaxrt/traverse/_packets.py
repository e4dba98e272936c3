"""The packet loop: packets of W > 1 rays walk the tree together with a stack per slot.

Each iteration every slot in flight takes the same named steps: :func:`_descend` (split each
ray's interval at an interior node's plane and go to the near child, stacking the far one,
or enter a leaf), :func:`_test_leaf` (one primitive of the current leaf against the packet)
and :func:`_pop` (the next stacked node, or the packet's end); every ``refill`` iterations
:func:`_load` writes finished packets' results and loads the next packets (see the
package's docstring).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..primitives import hit_row, row_columns
from ..tree import LEAF, FrozenTree
from ._common import (
    _REL,
    COUNTERS,
    Counters,
    Rays,
    TraceResult,
    _assign,
    _bit,
    _clip_box,
    _enter_root,
    _fetch,
    _idle,
    _once,
    _queue,
    _refill_every,
    _reset_counters,
    _select_axis,
)


class _Slots(NamedTuple):
    """The packets in flight: per-slot fields are (S,), per-lane fields (S, W)."""

    pkt: jax.Array  # (S,) packet index, P when the slot holds none
    ray: Rays  # (S, W) (origins (S, 1) when shared)
    inv: tuple  # (S, W) x 3: reciprocal directions
    node: jax.Array  # (S,) node to visit next, -1 when none
    cur: jax.Array  # (S,) next primitive of the current leaf in leaf_prims
    end: jax.Array  # (S,) end of the current leaf in leaf_prims
    sp: jax.Array  # (S,) stack depth
    stk: jax.Array  # (S, D) stacked far children
    lo: jax.Array  # (S, W) each ray's interval in the current node
    hi: jax.Array
    best: jax.Array  # (S, W) nearest hit so far (tmax while none)
    prim: jax.Array  # (S, W) its primitive, -1 while none
    done: jax.Array  # (S,) the slot's packet is finished (or the slot is empty)
    steps: jax.Array | None  # (S,) loop iterations since the packet was loaded (counted)
    stats: Counters | None  # (S, W); None without counters


class _Outputs(NamedTuple):
    """Results of finished packets, (P, W) per ray and (P,) per packet."""

    t: jax.Array
    prim: jax.Array
    stats: Counters | None
    steps: jax.Array | None  # None without counters


class _Loop(NamedTuple):
    """The while loop's carry."""

    slots: _Slots
    next: jax.Array  # position of the next packet in the queue
    idle: jax.Array  # slot-iterations without a packet
    out: _Outputs


class _Packets(NamedTuple):
    """What every step of one call's packet loop reads: the call's arguments and settings,
    and the values computed once before the loop."""

    tree: FrozenTree
    rows: jax.Array
    rays: Rays  # (P, W) per field (origins (P, 1) when shared)
    any_hit: object  # a Python bool, or a boolean scalar array (chosen at run time)
    triangles: bool
    spheres: bool
    counters: bool
    stack: int  # D, stack entries per slot
    slot_ids: jax.Array  # (S,) 0 .. S - 1
    queue: jax.Array  # the packets with rays, in order (see _queue)
    queued: jax.Array  # how many
    root_box: jax.Array  # (S, 6) the root's box for every slot
    once: Callable  # see _once
    bits: Callable


class _View(NamedTuple):
    """The slots' rays as a step sees them before it moves."""

    o: tuple  # origins x, y, z
    d: tuple  # directions
    cap: jax.Array  # (S, W) the best hit, grown by a few ulps
    live: jax.Array  # (S, W) the ray still needs the current node


def _no_outputs(shape, counters: bool) -> _Outputs:
    """Outputs before any result is written: misses, per entry of ``shape`` (its first axis
    counts packets)."""
    zeros = jnp.zeros(shape, jnp.int32)
    return _Outputs(
        t=jnp.full(shape, jnp.inf, jnp.float32),
        prim=jnp.full(shape, -1, jnp.int32),
        stats=Counters(*(zeros for _ in COUNTERS)) if counters else None,
        steps=jnp.zeros(shape[:1], jnp.int32) if counters else None,
    )


def _write(out: _Outputs, done, ids, best, prim, stats, steps) -> _Outputs:
    """``out`` with the finished slots' results written at their entries (an entry out of
    range, as for empty slots, is dropped)."""
    at = jnp.where(done, ids, out.t.shape[0])

    def put(dst, value):
        return dst.at[at].set(value, mode="drop")

    return _Outputs(
        t=put(out.t, jnp.where(prim >= 0, best, jnp.inf)),
        prim=put(out.prim, prim),
        stats=None if stats is None else Counters(*map(put, out.stats, stats)),
        steps=None if steps is None else put(out.steps, steps),
    )


def _write_slots(loop: _Loop) -> _Outputs:
    """The outputs with the finished slots' results written."""
    s = loop.slots
    return _write(loop.out, s.done, s.pkt, s.best, s.prim, s.stats, s.steps)


def _next_packets(k, loop):
    """A refill's first half, for any loop whose slots hold packets (this one's and the BVH's):
    the outputs with the finished slots' results written, the free slots' next packets
    (``pkt``, which slots ``gets`` one, the queue's next position) and the slots' rays, those
    of a free slot left without a packet carrying none (tmin = +inf)."""
    s = loop.slots
    free = s.done
    out = _write_slots(loop)
    pkt, gets, nxt, src = _assign(free, loop.next, k.queue, k.queued, s.pkt)
    g = gets[:, None]
    ray = _fetch(k.rays, src, g, s.ray)
    ray = ray._replace(tmin=jnp.where(g | ~free[:, None], ray.tmin, jnp.inf))
    return out, pkt, gets, nxt, ray


def _load(k: _Packets, loop: _Loop) -> _Loop:
    """Write finished slots' results, then give free slots the next packets."""
    s = loop.slots
    free = s.done
    out, pkt, gets, nxt, ray = _next_packets(k, loop)
    g = gets[:, None]
    # Clip the new rays to the root box.
    inv, lo0, hi0 = _enter_root(ray, k.root_box)
    zero = jnp.zeros(s.lo.shape, jnp.int32)
    slots_ = _Slots(
        pkt=pkt,
        ray=ray,
        inv=inv,
        node=jnp.where(gets, 0, s.node),
        cur=jnp.where(gets, 0, s.cur),
        end=jnp.where(gets, 0, s.end),
        sp=jnp.where(gets, 0, s.sp),
        stk=s.stk,
        lo=jnp.where(g, lo0, s.lo),
        hi=jnp.where(g, hi0, s.hi),
        best=jnp.where(g, ray.tmax, s.best),
        prim=jnp.where(g, -1, s.prim),
        done=~gets & free,
        steps=jnp.where(gets, 0, s.steps) if k.counters else None,
        stats=_reset_counters(s.stats, g, zero),
    )
    return _Loop(slots_, nxt, loop.idle, out)


def _view(k: _Packets, s: _Slots, active) -> _View:
    """Which rays still need the current node: live, unfinished, not yet answered (any-hit)."""
    ray = s.ray
    o = (ray.ox, ray.oy, ray.oz)
    d = (ray.dx, ray.dy, ray.dz)
    best, prim, lo, hi = s.best, s.prim, s.lo, s.hi
    if isinstance(k.any_hit, bool):
        unhit = (prim < 0) if k.any_hit else True
    else:
        unhit = (prim < 0) | ~k.any_hit
    cap = best + _REL * jnp.abs(best)
    live = _bit(k.bits(active[:, None] & (lo <= jnp.minimum(hi, cap)) & unhit), 0)
    return _View(o, d, cap, live)


def _children(k: _Packets, ax, split, s: _Slots, v: _View):
    """Each ray's interval in the left (<= split) and the right child of an interior node of
    axis ``ax`` and plane ``split`` (S,): (l_lo, l_hi, r_lo, r_hi), and the rays going up and
    down the axis (pos, neg)."""
    lo, hi = s.lo, s.hi
    a = ax[:, None]
    sp_ = split[:, None]
    oa = _select_axis(a, *v.o)
    da = _select_axis(a, *v.d)
    ia = _select_axis(a, *s.inv)
    ts = (sp_ - oa) * ia
    slack = _REL * (jnp.abs(ts) + (jnp.abs(sp_) + jnp.abs(oa)) * jnp.abs(ia))
    ts_lo = k.once(jnp.where(da != 0.0, ts - slack, -jnp.inf))
    ts_hi = k.once(jnp.where(da != 0.0, ts + slack, jnp.inf))
    pos, neg = da > 0.0, da < 0.0
    l_lo = jnp.where(neg, jnp.maximum(lo, ts_lo), lo)
    l_hi = jnp.where(pos, jnp.minimum(hi, ts_hi), jnp.where(neg | (oa <= sp_), hi, -jnp.inf))
    r_lo = jnp.where(pos, jnp.maximum(lo, ts_lo), lo)
    r_hi = jnp.where(neg, jnp.minimum(hi, ts_hi), jnp.where(pos | (oa >= sp_), hi, -jnp.inf))
    return (l_lo, l_hi, r_lo, r_hi), (pos, neg)


def _descend(k: _Packets, s: _Slots, active, v: _View):
    """Visit the current node: descend an interior node, or enter a leaf. Returns the slots
    moved, and which descended an interior node and which entered a leaf."""
    tree, once, bits = k.tree, k.once, k.bits
    cur, end, node = s.cur, s.end, s.node
    at_node = active & (cur >= end) & (node >= 0)
    n = jnp.clip(node, 0)
    ax, split, child, count = tree.axis[n], tree.split[n], tree.child[n], tree.count[n]
    is_leaf = ax == LEAF
    entering = at_node & is_leaf
    interior = at_node & ~is_leaf
    (l_lo, l_hi, r_lo, r_hi), (pos, neg) = _children(k, ax, split, s, v)
    live, cap = v.live, v.cap
    l_live = live & (l_lo <= jnp.minimum(l_hi, cap))
    r_live = live & (r_lo <= jnp.minimum(r_hi, cap))
    go_l = jnp.any(l_live, axis=1)
    go_r = jnp.any(r_live, axis=1)
    # Near child first (by the majority of the live rays' directions); push the far one.
    near_left = jnp.sum(live & pos, axis=1) >= jnp.sum(live & neg, axis=1)
    both = go_l & go_r
    take_left = jnp.where(both, near_left, go_l)
    word = bits(interior, entering, take_left, go_l | go_r, both)
    interior, entering, take_left = _bit(word, 0), _bit(word, 1), _bit(word, 2)
    go_any, both = _bit(word, 3), _bit(word, 4)
    nxt = jnp.where(take_left, child, child + 1)
    far = jnp.where(take_left, child + 1, child)
    push = interior & both
    stk = s.stk.at[k.slot_ids, jnp.where(push, s.sp, k.stack)].set(far, mode="drop")
    sp = jnp.where(push, s.sp + 1, s.sp)
    tl = take_left[:, None]
    desc = interior[:, None]
    lo = jnp.where(desc, jnp.where(tl, l_lo, r_lo), s.lo)
    hi = jnp.where(desc, jnp.where(tl, l_hi, r_hi), s.hi)
    node = jnp.where(interior, jnp.where(go_any, nxt, -1), node)
    end = jnp.where(entering, child + count, end)
    cur = once(jnp.where(entering, child, cur), tree.leaf_prims.shape[0])
    node = jnp.where(entering, -1, node)
    moved = s._replace(node=node, cur=cur, end=end, sp=sp, stk=stk, lo=lo, hi=hi)
    return moved, interior, entering


def _test_leaf(k: _Packets, s: _Slots, active, v: _View):
    """Test one primitive of the current leaf (entered now or before) against the packet.
    Returns the slots moved, and which rays tested one."""
    tree, cur, end, best = k.tree, s.cur, s.end, s.best
    in_leaf = active & (cur < end)
    pid = tree.leaf_prims[jnp.clip(cur, 0, tree.leaf_prims.shape[0] - 1)]
    row = k.rows[pid]
    cols = row_columns(row, triangles=k.triangles, spheres=k.spheres, keep=True)
    th, _, _ = hit_row(cols, *v.o, *v.d, s.ray.tmin, best, triangles=k.triangles, spheres=k.spheres)
    th = k.once(th)
    testing = in_leaf[:, None] & v.live
    better = _bit(k.bits(testing & (th < best)), 0)
    best = jnp.where(better, th, best)
    prim = jnp.where(better, pid[:, None], s.prim)
    cur = jnp.where(in_leaf, cur + 1, cur)
    return s._replace(best=best, prim=prim, cur=cur), testing


def _pop(k: _Packets, s: _Slots, active, v: _View):
    """Pop when this slot has nothing left here; finish when the stack is empty (or, for
    any-hit, when every ray of the packet has its answer). Returns the slots moved, and
    which packets finished."""
    ray, any_hit, node, sp = s.ray, k.any_hit, s.node, s.sp
    need_pop = active & (node < 0) & (s.cur >= s.end)
    if any_hit is False:
        finished = need_pop & (sp == 0)
    else:
        settled = ~jnp.any((s.prim < 0) & (ray.tmin < ray.tmax), axis=1)
        finished = active & ((any_hit & settled) | (need_pop & (sp == 0)))
    popping = need_pop & ~finished
    word = k.bits(finished, popping)
    finished, popping = _bit(word, 0), _bit(word, 1)
    top = s.stk[k.slot_ids, jnp.clip(sp - 1, 0)]
    p_lo, p_hi = _clip_box(k.tree.box[top], v.o, v.d, s.inv, ray.tmin, s.best)
    p_lo, p_hi = k.once(p_lo), k.once(p_hi)
    pp = popping[:, None]
    lo = jnp.where(pp, p_lo, s.lo)
    hi = jnp.where(pp, p_hi, s.hi)
    node = jnp.where(popping, top, node)
    sp = jnp.where(popping, sp - 1, sp)
    return s._replace(lo=lo, hi=hi, node=node, sp=sp), finished


def _step(k: _Packets, loop: _Loop) -> _Loop:
    """One iteration of every slot: descend or enter a leaf, test a primitive, pop."""
    s = loop.slots
    active = ~s.done
    v = _view(k, s, active)
    moved, interior, entering = _descend(k, s, active, v)
    moved, testing = _test_leaf(k, moved, active, v)
    moved, finished = _pop(k, moved, active, v)
    # Statistics.
    i = lambda x: x.astype(jnp.int32)  # noqa: E731
    c = s.stats
    if k.counters:
        c = Counters(
            interior=c.interior + i(interior[:, None] & v.live),
            leaves=c.leaves + i(entering[:, None] & v.live),
            tests=c.tests + i(testing),
            iterations=c.iterations + i(v.live),
        )
    slots_ = moved._replace(
        done=s.done | finished,
        steps=s.steps + i(active) if k.counters else None,
        stats=c,
    )
    return loop._replace(slots=slots_, idle=_idle(loop.idle, s, k.counters))


def _start(k: _Packets, slots: int, width: int) -> _Loop:
    """The loop's first carry: every slot free, no result written."""
    S, D, P = slots, k.stack, k.rays.dx.shape[0]
    f32, i32 = jnp.float32, jnp.int32
    lanes = (S, width)
    zf = jnp.zeros(lanes, f32)
    zi = jnp.zeros(lanes, i32)
    zs = jnp.zeros((S,), i32)
    return _Loop(
        slots=_Slots(
            pkt=jnp.full((S,), P, i32),
            ray=Rays(*(jnp.zeros((S, c.shape[1]), f32) for c in k.rays)),
            inv=(zf, zf, zf),
            node=zs,
            cur=zs,
            end=zs,
            sp=zs,
            stk=jnp.zeros((S, D), i32),
            lo=zf,
            hi=zf,
            best=zf,
            prim=zi - 1,
            done=jnp.ones((S,), bool),
            steps=zs if k.counters else None,
            stats=Counters(*(zi for _ in COUNTERS)) if k.counters else None,
        ),
        next=jnp.asarray(0, i32),
        idle=jnp.asarray(0, i32),
        out=_no_outputs((P, width), k.counters),
    )


def _trace_packets(
    tree, rows, rays, any_hit, *, slots, stack, refill, triangles, spheres, counters
) -> TraceResult:
    """:func:`~jaxrt.traverse.trace_rays` for packets of W > 1 rays (see the module)."""
    S, P = slots, rays.dx.shape[0]
    slot_ids = jnp.arange(S)
    # The queue lists only packets with at least one ray: empty packets cost nothing.
    queue, queued = _queue(jnp.any(rays.tmin < rays.tmax, axis=1))
    root_box = jnp.broadcast_to(tree.box[0], (S, 6))
    once, bits = _once(queued)
    k = _Packets(
        tree, rows, rays, any_hit, triangles, spheres, counters, stack, slot_ids, queue, queued,
        root_box, once, bits,
    )  # fmt: skip

    def cond(loop: _Loop):
        return (jnp.min(loop.slots.done.astype(jnp.int32)) == 0) | (loop.next < queued)

    load = lambda loop: _load(k, loop)  # noqa: E731
    body = _refill_every(refill, load, lambda loop: _step(k, loop))
    # The last packets' results (no refill after the loop: only the writes).
    state = lax.while_loop(cond, body, _start(k, S, rays.dx.shape[1]))
    o = _write_slots(state)
    steps = o.steps if counters else jnp.zeros((P,), jnp.int32)
    return TraceResult(o.t, o.prim, o.stats, steps, state.idle)
