"""The BVH loop: packets of W rays (W = 1 too) walk a bounding volume hierarchy with a short
stack per slot.

A hierarchy's packed row of an interior node holds both children's boxes and what each child
is (:func:`jaxrt.tree.freeze_bvh`), so each iteration a slot at a node reads one row, clips
its rays to both boxes, goes to the child its rays enter first (where some ray enters both,
the one most of them enter first) and stacks the other with the nearest entry t of its rays.
A leaf child is entered at once. Each iteration every slot in flight takes the same named
steps: :func:`_visit` (an interior node's row), :func:`_test_leaf` (the current leaf's next
primitives against the packet's rays) and :func:`_pop` (the next stacked child that some
ray still reaches before its best hit, or the packet's end). Every ``refill`` iterations
finished slots write their results and load the next packets (persistent slots, as in the
split trees' loops); slots of one ray refill as the split trees' lanes do (closest hit every
few steps, any hit as soon as enough slots are free: :func:`._single._refill_body`).

Counters, per ray, as for the split trees: ``interior`` rows visited while the ray was live,
``leaves`` entered, primitive ``tests`` and ``iterations``. A packet's leaf is tested against
all of its live rays (a popped leaf's box is not clipped again), so its rays count the tests
they took.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..primitives import hit_row, row_columns
from ..tree import BVH_CHILD_WORDS, BVH_EMPTY, FrozenTree
from ._common import (
    _REL,
    COUNTERS,
    Counters,
    Rays,
    TraceResult,
    _bit,
    _clip_box,
    _enter_root,
    _idle,
    _once,
    _queue,
    _refill_every,
    _reset_counters,
)
from ._packets import _next_packets, _no_outputs, _Outputs, _write_slots
from ._single import _refill_body

#: Primitives of a leaf tested per iteration by a slot of one ray where the tree keeps its
#: rows in leaf order (as :data:`jaxrt.traverse.LEAF_ROW_TESTS` for the split trees).
BVH_LEAF_TESTS = 2

#: Interior nodes a slot visits per iteration at most: after a visit whose nearer child is an
#: interior node, the slot visits that child in the same iteration (one more row gathered).
BVH_VISITS = 2

#: Words of a stack entry: the child's id or first entry, its count word, the entry t's bits.
_ENTRY = 3


class _Slots(NamedTuple):
    """The packets in flight: per-slot fields are (S,), per-lane fields (S, W)."""

    pkt: jax.Array  # (S,) packet index, P when the slot holds none
    ray: Rays  # (S, W) (origins (S, 1) when shared)
    inv: tuple  # (S, W) x 3: reciprocal directions
    node: jax.Array  # (S,) the row (interior node) to visit next, -1 when none
    cur: jax.Array  # (S,) next primitive of the current leaf in leaf_prims
    end: jax.Array  # (S,) end of the current leaf
    sp: jax.Array  # (S,) stack depth
    stk: jax.Array  # (S, D, _ENTRY) stacked children
    best: jax.Array  # (S, W) nearest hit so far (tmax while none)
    prim: jax.Array  # (S, W) its primitive, -1 while none
    done: jax.Array  # (S,) the slot's packet is finished (or the slot is empty)
    steps: jax.Array | None  # (S,) loop iterations since the packet was loaded (counted)
    stats: Counters | None  # (S, W); None without counters


class _Loop(NamedTuple):
    """The while loop's carry."""

    slots: _Slots
    next: jax.Array
    idle: jax.Array
    out: _Outputs


class _Walk(NamedTuple):
    """What every step of one call's loop reads: the call's arguments and settings, and the
    values computed once before the loop."""

    tree: FrozenTree
    rows: jax.Array
    rays: Rays  # (P, W) per field
    any_hit: object  # a Python bool, or a boolean scalar array (chosen at run time)
    triangles: bool
    spheres: bool
    counters: bool
    stack: int
    slot_ids: jax.Array
    queue: jax.Array
    queued: jax.Array
    root_box: jax.Array  # (S, 6)
    once: Callable
    bits: Callable


class _View(NamedTuple):
    """The slots' rays as a step sees them before it moves."""

    o: tuple
    d: tuple
    cap: jax.Array  # (S, W) the best hit, grown by a few ulps
    live: jax.Array  # (S, W) the ray still looks for a hit


def _view(k: _Walk, s: _Slots, active) -> _View:
    ray = s.ray
    if isinstance(k.any_hit, bool):
        unhit = (s.prim < 0) if k.any_hit else True
    else:
        unhit = (s.prim < 0) | ~k.any_hit
    cap = s.best + _REL * jnp.abs(s.best)
    live = _bit(k.bits(active[:, None] & (ray.tmin < ray.tmax) & unhit), 0)
    return _View((ray.ox, ray.oy, ray.oz), (ray.dx, ray.dy, ray.dz), cap, live)


def _f32(words):
    return lax.bitcast_convert_type(words, jnp.float32)


def _visit(k: _Walk, s: _Slots, active, v: _View):
    """Visit an interior node: clip the rays to both children's boxes, go to the nearer child
    any ray enters (a leaf: enter it) and stack the other where some ray enters both. Returns
    the slots moved and which visited a node."""
    once, bits = k.once, k.bits
    at_node = active & (s.node >= 0) & (s.cur >= s.end)
    row = k.tree.nodes[jnp.clip(s.node, 0)]
    tmin = s.ray.tmin
    enter, reach = [], []
    for c in range(2):
        w = BVH_CHILD_WORDS * c  # the child's words: box, row or first entry, count
        box = _f32(row[:, w : w + 6])
        lo, hi = _clip_box(box, v.o, v.d, s.inv, tmin, v.cap)
        lo = once(lo)
        ok = v.live & (lo <= hi) & (row[:, w + 7 : w + 8] != BVH_EMPTY)
        enter.append(lo)
        reach.append(ok)
    go_l, go_r = (jnp.any(r, axis=1) for r in reach)
    both_rays = reach[0] & reach[1]
    if s.best.shape[1] == 1:
        near_left = (enter[0] <= enter[1])[:, 0]
    else:  # the child most of the rays that enter both enter first
        first = jnp.sum(both_rays & (enter[0] <= enter[1]), axis=1)
        near_left = 2 * first >= jnp.sum(both_rays, axis=1)
    both = go_l & go_r
    take_left = jnp.where(both, near_left, go_l)
    word = bits(at_node & (go_l | go_r), take_left, at_node & both)
    going, take_left, push = _bit(word, 0), _bit(word, 1), _bit(word, 2)
    left_ref, right_ref = row[:, 6], row[:, BVH_CHILD_WORDS + 6]
    left_cnt, right_cnt = row[:, 7], row[:, BVH_CHILD_WORDS + 7]
    ref = jnp.where(take_left, left_ref, right_ref)
    cnt = jnp.where(take_left, left_cnt, right_cnt)
    # The other child, with the nearest entry of the rays that reach it.
    far_ref = jnp.where(take_left, right_ref, left_ref)
    far_cnt = jnp.where(take_left, right_cnt, left_cnt)
    far_lo = jnp.where(take_left[:, None], enter[1], enter[0])
    far_reach = jnp.where(take_left[:, None], reach[1], reach[0])
    far_t = jnp.min(jnp.where(far_reach, far_lo, jnp.inf), axis=1)
    entry = jnp.stack([far_ref, far_cnt, lax.bitcast_convert_type(far_t, jnp.int32)], axis=1)
    stk = s.stk.at[k.slot_ids, jnp.where(push, s.sp, k.stack)].set(entry, mode="drop")
    sp = jnp.where(push, s.sp + 1, s.sp)
    leaf = going & (cnt > 0)
    node = jnp.where(at_node, jnp.where(going & ~leaf, ref, -1), s.node)
    cur = once(jnp.where(leaf, ref, s.cur), k.tree.leaf_prims.shape[0])
    end = jnp.where(leaf, ref + cnt, s.end)
    moved = s._replace(node=node, cur=cur, end=end, sp=sp, stk=stk)
    return moved, at_node, leaf


def _test_leaf(k: _Walk, s: _Slots, active, v: _View):
    """Test the current leaf's next primitives against the slot's live rays: from the tree's
    rows in leaf order where it keeps them (two a step for a slot of one ray, see
    :data:`BVH_LEAF_TESTS`), else by id from the table. Returns the slots moved and how many
    primitives each ray tested."""
    tree, cur, end, best, prim = k.tree, s.cur, s.end, s.best, s.prim
    tri, sph = k.triangles, k.spheres
    n_refs = tree.leaf_prims.shape[0]
    by_leaf = tree.leaf_rows.size > 0
    per_step = BVH_LEAF_TESTS if by_leaf and best.shape[1] == 1 else 1
    in_leaf = active & (cur < end)
    tested = 0
    for j in range(per_step):
        ref = jnp.clip(cur + j, 0, n_refs - 1)
        if by_leaf:
            got = tree.leaf_rows[ref]
            pid, prow = lax.bitcast_convert_type(got[:, -1], jnp.int32), got[:, :-1]
        else:
            pid = tree.leaf_prims[ref]
            prow = k.rows[pid]
        cols = row_columns(prow, triangles=tri, spheres=sph, keep=True)
        th, _, _ = hit_row(cols, *v.o, *v.d, s.ray.tmin, best, triangles=tri, spheres=sph)
        th = k.once(jnp.broadcast_to(jnp.asarray(th, jnp.float32), best.shape))  # (no kind: inf)
        now = (in_leaf & (cur + j < end))[:, None] & v.live
        better = _bit(k.bits(now & (th < best)), 0)
        best = jnp.where(better, th, best)
        prim = jnp.where(better, pid[:, None], prim)
        tested = tested + now.astype(jnp.int32)
    cur = jnp.where(in_leaf, jnp.minimum(cur + per_step, end), cur)
    return s._replace(best=best, prim=prim, cur=cur), tested


def _pop(k: _Walk, s: _Slots, active, v: _View):
    """A slot with nothing left here takes the top of its stack: a child that a live ray
    reaches before its best hit (a leaf is entered at once; one that none reaches is
    dropped), or finishes when the stack is empty (any hit: when every ray has its answer).
    Returns the slots moved and which packets finished."""
    node, sp, any_hit = s.node, s.sp, k.any_hit
    need_pop = active & (node < 0) & (s.cur >= s.end)
    if any_hit is False:
        finished = need_pop & (sp == 0)
    else:
        settled = ~jnp.any((s.prim < 0) & (s.ray.tmin < s.ray.tmax), axis=1)
        finished = active & ((any_hit & settled) | (need_pop & (sp == 0)))
    popping = need_pop & ~finished
    top = s.stk[k.slot_ids, jnp.clip(sp - 1, 0)]
    ref, cnt = top[:, 0], top[:, 1]
    t = lax.bitcast_convert_type(top[:, 2], jnp.float32)
    reaches = t <= jnp.max(jnp.where(v.live, v.cap, -jnp.inf), axis=1)
    word = k.bits(finished, popping, popping & reaches, popping & reaches & (cnt > 0))
    finished, popping, taking, leaf = (_bit(word, j) for j in range(4))
    node = jnp.where(taking & ~leaf, ref, node)
    cur = jnp.where(leaf, ref, s.cur)
    end = jnp.where(leaf, ref + cnt, s.end)
    sp = jnp.where(popping, sp - 1, sp)
    return s._replace(node=node, cur=cur, end=end, sp=sp), finished, leaf


def _step(k: _Walk, loop: _Loop) -> _Loop:
    """One iteration of every slot: visit a node, test primitives, pop."""
    s = loop.slots
    active = ~s.done
    v = _view(k, s, active)
    moved, visited, entered = _visit(k, s, active, v)
    visits = visited.astype(jnp.int32)
    for _ in range(BVH_VISITS - 1):  # on down while the child gone to is interior
        moved, again, enters = _visit(k, moved, active, v)
        visits, entered = visits + again.astype(jnp.int32), entered | enters
    moved, tested = _test_leaf(k, moved, active, v)
    moved, finished, popped_leaf = _pop(k, moved, active, v)
    i = lambda x: x.astype(jnp.int32)  # noqa: E731
    c = s.stats
    if k.counters:
        c = Counters(
            interior=c.interior + jnp.where(v.live, visits[:, None], 0),
            leaves=c.leaves + i((entered | popped_leaf)[:, None] & v.live),
            tests=c.tests + tested,
            iterations=c.iterations + i(v.live),
        )
    slots_ = moved._replace(
        done=s.done | finished,
        steps=s.steps + i(active) if k.counters else None,
        stats=c,
    )
    return loop._replace(slots=slots_, idle=_idle(loop.idle, s, k.counters))


def _load(k: _Walk, loop: _Loop) -> _Loop:
    """Write finished slots' results, then give free slots the next packets, at the root."""
    s = loop.slots
    free = s.done
    out, pkt, gets, nxt, ray = _next_packets(k, loop)
    g = gets[:, None]
    inv, lo0, hi0 = _enter_root(ray, k.root_box)
    # A ray that misses the root box carries no ray (its best stays tmax: a miss).
    ray = ray._replace(tmin=jnp.where(g & ~(lo0 <= hi0), jnp.inf, ray.tmin))  # (NaN: a miss)
    zero = jnp.zeros(s.best.shape, jnp.int32)
    slots_ = _Slots(
        pkt=pkt,
        ray=ray,
        inv=inv,
        node=jnp.where(gets, 0, s.node),
        cur=jnp.where(gets, 0, s.cur),
        end=jnp.where(gets, 0, s.end),
        sp=jnp.where(gets, 0, s.sp),
        stk=s.stk,
        best=jnp.where(g, ray.tmax, s.best),
        prim=jnp.where(g, -1, s.prim),
        done=~gets & free,
        steps=jnp.where(gets, 0, s.steps) if k.counters else None,
        stats=_reset_counters(s.stats, g, zero),
    )
    return _Loop(slots_, nxt, loop.idle, out)


def _start(k: _Walk, slots: int, width: int) -> _Loop:
    S, D, P = slots, k.stack, k.rays.dx.shape[0]
    f32, i32 = jnp.float32, jnp.int32
    zf = jnp.zeros((S, width), f32)
    zi = jnp.zeros((S, width), i32)
    zs = jnp.zeros((S,), i32)
    return _Loop(
        slots=_Slots(
            pkt=jnp.full((S,), P, i32),
            ray=Rays(*(jnp.zeros((S, c.shape[1]), f32) for c in k.rays)),
            inv=(zf, zf, zf),
            node=zs - 1,
            cur=zs,
            end=zs,
            sp=zs,
            stk=jnp.zeros((S, D, _ENTRY), i32),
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


def _trace_bvh(
    tree, rows, rays, any_hit, *, slots, stack, refill, triangles, spheres, counters
) -> TraceResult:
    """:func:`~jaxrt.traverse.trace_rays` through a bounding volume hierarchy (see the
    module), for packets of any width."""
    S, P = slots, rays.dx.shape[0]
    # The queue lists only packets with a ray that enters the root box: the others cost
    # nothing.
    _, lo0, hi0 = _enter_root(rays, tree.box[0])
    queue, queued = _queue(jnp.any((rays.tmin < rays.tmax) & (lo0 <= hi0), axis=1))
    once, bits = _once(queued)
    k = _Walk(
        tree, rows, rays, any_hit, triangles, spheres, counters, stack, jnp.arange(S), queue,
        queued, jnp.broadcast_to(tree.box[0], (S, 6)), once, bits,
    )  # fmt: skip

    def cond(loop: _Loop):
        return (jnp.min(loop.slots.done.astype(jnp.int32)) == 0) | (loop.next < queued)

    load = lambda loop: _load(k, loop)  # noqa: E731
    step = lambda loop: _step(k, loop)  # noqa: E731
    if rays.dx.shape[1] == 1:  # rays one by one refill as the split trees' lanes do
        free = lambda loop: jnp.sum(loop.slots.done.astype(jnp.int32))  # noqa: E731
        body = _refill_body(any_hit, S, refill, queued, free, load, step)
    else:
        body = _refill_every(refill, load, step)
    state = lax.while_loop(cond, body, _start(k, S, rays.dx.shape[1]))
    o = _write_slots(state)
    steps = o.steps if counters else jnp.zeros((P,), jnp.int32)
    return TraceResult(o.t, o.prim, o.stats, steps, state.idle)
