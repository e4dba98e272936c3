"""Tree traversal as one jitted ``lax.while_loop``: rays in persistent slots.

Rays come in *packets* of W rays (W = 64 for 8x8 pixel tiles of coherent rays, W = 1 for
incoherent ones). ``slots`` packets are in flight at once; each loop iteration moves every slot
one step. Packets of W > 1 rays walk the tree together:

* at an interior node, each ray's parametric interval is split at the plane; the packet goes
  to the child that any of its live rays needs, near child first (by the majority of its
  rays' directions), and pushes the other child when some ray needs both;
* in a leaf, one primitive per iteration is tested against all rays of the packet;
* when a slot has nothing left to do here, it pops the next node from its stack, and each
  ray's interval in that node is recomputed by clipping the ray to the node's box, cut at
  the ray's best hit so far (so cells beyond a found hit are skipped).

Packets of one ray (W = 1) have a loop of their own, closer to TA_B^rec: a stack entry holds
the far child *and the ray's interval in it*, so a pop gathers three numbers instead of a box
to clip; entries lie front to back along the ray, so a closest-hit ray ends as soon as the
next cell starts beyond its best hit; empty leaves are never visited (a packed node's flags
say which children are empty); each iteration pops, visits one node and tests one primitive,
in that order.

Every ``refill`` iterations, slots whose packet is finished write their results and load the
next packets from the queue (persistent slots), so the long tail of a few slow packets does not
keep the whole batch waiting.

Hits are accepted anywhere in the ray's global range ``(tmin, best)``, not only inside the
current cell, and all cell decisions are conservative (intervals and boxes are grown by a
few ulps), so rounding can cost an extra visit but never a missed hit. Rays parallel to a split
plane and rays starting on one are decided by their origin's coordinate, with no division.

Statistics, per ray (counted only on iterations where the ray was live in its packet's step):
``interior`` nodes visited, ``leaves`` entered (for W = 1, non-empty ones: empty leaves are
skipped), primitive ``tests``, and ``iterations``. Per packet: ``steps`` (loop iterations
from load to finish). Per call: ``idle`` slot-iterations (slots with no packet while others
ran).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .primitives import hit_row, row_columns
from .tree import LEAF, LEFT_EMPTY, RIGHT_EMPTY, FrozenTree

__all__ = ["Rays", "Counters", "COUNTERS", "TraceResult", "trace", "trace_rays"]

_REL = 4e-6  # relative slack for interval and box decisions (about 32 float32 ulps)


class Rays(NamedTuple):
    """Rays in packets: every field is (P, W) float32 (P packets of W rays).

    The origin fields may instead be (P, 1): a packet whose rays share one origin (camera
    rays, shadow rays from a light), which saves per-ray work in the loop.

    Lanes that carry no ray have ``tmin >= tmax`` (e.g. tmin = +inf).
    """

    ox: jax.Array
    oy: jax.Array
    oz: jax.Array
    dx: jax.Array
    dy: jax.Array
    dz: jax.Array
    tmin: jax.Array
    tmax: jax.Array


class Counters(NamedTuple):
    """The per-ray traversal statistics: the one definition of their names.

    Each field has the rays' shape; see the module docstring for what is counted.
    """

    interior: jax.Array
    leaves: jax.Array
    tests: jax.Array
    iterations: jax.Array


#: The counter names, in order (``Counters._fields``).
COUNTERS = Counters._fields


class TraceResult(NamedTuple):
    """What a trace returns: per-ray fields are (P, W), ``steps`` is (P,), ``idle`` a scalar."""

    t: jax.Array
    prim: jax.Array
    stats: Counters | None  # None when traced without counters
    steps: jax.Array
    idle: jax.Array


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


def _inv(d):
    return jnp.where(d == 0.0, jnp.inf, 1.0 / jnp.where(d == 0.0, 1.0, d))


def _clip_box(box, o, d, inv, t0, t1):
    """Clip rays (S, W) to per-slot boxes (S, 6), or rays (S,) to one box (6,); returns the
    grown interval (lo, hi)."""
    for k in range(3):
        blo, bhi = box[..., k : k + 1], box[..., 3 + k : 4 + k]
        a = (blo - o[k]) * inv[k]
        b = (bhi - o[k]) * inv[k]
        par = d[k] == 0.0
        inside = (o[k] >= blo) & (o[k] <= bhi)
        near = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(a, b))
        far = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(a, b))
        t0 = jnp.maximum(t0, near)
        t1 = jnp.minimum(t1, far)
    return t0 - _REL * jnp.abs(t0), t1 + _REL * jnp.abs(t1)


def _once(data):
    """``once(x)``: x computed once per loop step, and ``bits(*flags)``: flags packed in one
    int32 computed once (read them back with :func:`_bit`).

    XLA-CPU gives every array a step writes a kernel of its own, which recomputes whatever
    that array depends on. A division is "expensive" to XLA and never duplicated, so a value
    shared by several outputs is divided by a one that XLA cannot see through (it depends on
    ``data``). Ints go through float32: x86 has no vector integer division, and LLVM would
    emit one scalar division per lane. ``once(x, bound)`` needs ints below ``bound`` in
    magnitude, exact below 2**24 (larger bounds leave x as it is).
    """
    one = jnp.where(jnp.ravel(data)[0] == -1.0e30, 2.0, 1.0).astype(jnp.float32)

    def once(x, bound=1 << 8):
        if x.dtype == jnp.float32:
            return x / one
        if bound > 1 << 24:
            return x
        return (x.astype(jnp.float32) / one).astype(x.dtype)

    def bits(*flags):
        return once(sum(f.astype(jnp.int32) << k for k, f in enumerate(flags)))

    return once, bits


def _bit(word, k):
    return (word & (1 << k)) != 0


def _queue(has_work):
    """The positions of the entries with work, in order (then the out-of-range fill
    ``len``), and how many there are: empty packets and rays cost the loop nothing."""
    n = has_work.shape[0]
    # One prefix sum gives each entry with work its place in the queue (jnp.nonzero takes two
    # and a histogram: a dozen more kernels to compile, and as many passes over the entries).
    place = jnp.cumsum(has_work.astype(jnp.int32)) - 1
    at = jnp.where(has_work, place, n)
    queue = jnp.full((n,), n, jnp.int32).at[at].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return queue, place[-1] + 1


def _assign(free, next_, queue, queued, current):
    """Give the free slots the next entries of the queue, in slot order: returns the slots'
    entries (``len(queue)``: none), which slots got one, and the queue's next position."""
    n = queue.shape[0]
    i32 = jnp.int32
    new = next_ + jnp.cumsum(free.astype(i32)) - 1
    gets = free & (new < queued)
    ids = jnp.where(free, jnp.where(gets, queue[jnp.clip(new, 0, n - 1)], n), current)
    return ids, gets, jnp.minimum(next_ + jnp.sum(free.astype(i32)), queued)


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


def _select_axis(ax, x, y, z):
    return jnp.where(ax == 0, x, jnp.where(ax == 1, y, z))


@functools.partial(
    jax.jit,
    static_argnames=("any_hit", "slots", "stack", "refill", "triangles", "spheres", "counters"),
)
def trace(
    tree: FrozenTree,
    rows,
    rays: Rays,
    *,
    any_hit: bool = False,
    slots: int = 64,
    stack: int = 32,
    refill: int = 8,
    triangles: bool = True,
    spheres: bool = True,
    counters: bool = True,
) -> TraceResult:
    """Trace packets of rays through a frozen tree.

    Arguments:
        tree: the frozen tree (:func:`jaxrt.tree.freeze`).
        rows: the primitive rows, (P, ROW) float32 (:class:`jaxrt.primitives.PrimTable`).
        rays: the rays, (packets, W) per field.
        any_hit: stop each ray at its first hit inside (tmin, tmax) (shadow rays) instead of
            finding the closest one.
        slots: packets in flight at once. stack: stack entries per slot (> tree depth).
        refill: iterations between refills of finished slots.
        triangles, spheres: whether the scene has primitives of that kind (static: the test
            for an absent kind is left out of the loop).
        counters: count the per-ray statistics (False leaves them out of the loop: the
            result's ``stats`` is None, and ``steps`` and ``idle`` are zeros).

    Returns:
        A :class:`TraceResult`: ``t`` (+inf on a miss) and ``prim`` (-1 on a miss) per ray,
        and the statistics.
    """
    return trace_rays(
        tree,
        rows,
        rays,
        any_hit,
        slots=slots,
        stack=stack,
        refill=refill,
        triangles=triangles,
        spheres=spheres,
        counters=counters,
    )


def trace_rays(
    tree: FrozenTree,
    rows,
    rays: Rays,
    any_hit,
    *,
    slots: int = 64,
    stack: int = 32,
    refill: int = 8,
    triangles: bool = True,
    spheres: bool = True,
    counters: bool = True,
) -> TraceResult:
    """:func:`trace` inside a jitted function, with ``any_hit`` either a Python bool (the loop
    is specialised for it) or a boolean scalar array (one compiled loop serves closest-hit
    and shadow rays, chosen at run time)."""
    num_packets, width = rays.dx.shape
    if width == 1:
        return _trace_single(
            tree,
            rows,
            rays,
            any_hit,
            slots=slots,
            stack=stack,
            refill=refill,
            triangles=triangles,
            spheres=spheres,
            counters=counters,
        )
    S, W, D, P = slots, width, stack, num_packets
    f32, i32 = jnp.float32, jnp.int32
    lanes = (S, W)
    slot_ids = jnp.arange(S)
    # The queue lists only packets with at least one ray: empty packets cost nothing.
    queue, queued = _queue(jnp.any(rays.tmin < rays.tmax, axis=1))
    root_box = jnp.broadcast_to(tree.box[0], (S, 6))
    once, bits = _once(rays.tmin)

    def write(loop: _Loop) -> _Outputs:
        s = loop.slots
        return _write(loop.out, s.done, s.pkt, s.best, s.prim, s.stats, s.steps)

    def load(loop: _Loop) -> _Loop:
        """Write finished slots' results, then give free slots the next packets."""
        s = loop.slots
        free = s.done
        out = write(loop)
        pkt, gets, nxt = _assign(free, loop.next, queue, queued, s.pkt)
        src = jnp.clip(pkt, 0, P - 1)
        g = gets[:, None]
        ray = Rays(*(jnp.where(g, c[src], old) for c, old in zip(rays, s.ray, strict=True)))
        ray = ray._replace(tmin=jnp.where(g | ~free[:, None], ray.tmin, jnp.inf))
        # Clip the new rays to the root box.
        o3, d3 = (ray.ox, ray.oy, ray.oz), (ray.dx, ray.dy, ray.dz)
        inv = tuple(_inv(c) for c in d3)
        lo0, hi0 = _clip_box(root_box, o3, d3, inv, ray.tmin, ray.tmax)
        zero = jnp.zeros(lanes, i32)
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
            steps=jnp.where(gets, 0, s.steps) if counters else None,
            stats=Counters(*(jnp.where(g, zero, c) for c in s.stats)) if counters else None,
        )
        return _Loop(slots_, nxt, loop.idle, out)

    def step(_, loop: _Loop) -> _Loop:
        s = loop.slots
        active = ~s.done
        ray, inv = s.ray, s.inv
        o = (ray.ox, ray.oy, ray.oz)
        d = (ray.dx, ray.dy, ray.dz)
        best, prim, lo, hi = s.best, s.prim, s.lo, s.hi
        if isinstance(any_hit, bool):
            unhit = (prim < 0) if any_hit else True
        else:
            unhit = (prim < 0) | ~any_hit
        cap = best + _REL * jnp.abs(best)
        live = _bit(bits(active[:, None] & (lo <= jnp.minimum(hi, cap)) & unhit), 0)
        cur, end = s.cur, s.end
        # Visit the current node: descend an interior node, or enter a leaf.
        node = s.node
        at_node = active & (cur >= end) & (node >= 0)
        n = jnp.clip(node, 0)
        ax, split, child, count = tree.axis[n], tree.split[n], tree.child[n], tree.count[n]
        is_leaf = ax == LEAF
        entering = at_node & is_leaf
        interior = at_node & ~is_leaf
        a = ax[:, None]
        sp_ = split[:, None]
        oa = _select_axis(a, *o)
        da = _select_axis(a, *d)
        ia = _select_axis(a, *inv)
        ts = (sp_ - oa) * ia
        slack = _REL * (jnp.abs(ts) + (jnp.abs(sp_) + jnp.abs(oa)) * jnp.abs(ia))
        ts_lo = once(jnp.where(da != 0.0, ts - slack, -jnp.inf))
        ts_hi = once(jnp.where(da != 0.0, ts + slack, jnp.inf))
        pos, neg = da > 0.0, da < 0.0
        # Each ray's interval in the left (<= split) and the right child.
        l_lo = jnp.where(neg, jnp.maximum(lo, ts_lo), lo)
        l_hi = jnp.where(pos, jnp.minimum(hi, ts_hi), jnp.where(neg | (oa <= sp_), hi, -jnp.inf))
        r_lo = jnp.where(pos, jnp.maximum(lo, ts_lo), lo)
        r_hi = jnp.where(neg, jnp.minimum(hi, ts_hi), jnp.where(pos | (oa >= sp_), hi, -jnp.inf))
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
        stk = s.stk.at[slot_ids, jnp.where(push, s.sp, D)].set(far, mode="drop")
        sp = jnp.where(push, s.sp + 1, s.sp)
        tl = take_left[:, None]
        desc = interior[:, None]
        lo = jnp.where(desc, jnp.where(tl, l_lo, r_lo), lo)
        hi = jnp.where(desc, jnp.where(tl, l_hi, r_hi), hi)
        node = jnp.where(interior, jnp.where(go_any, nxt, -1), node)
        end = jnp.where(entering, child + count, end)
        cur = once(jnp.where(entering, child, cur), tree.leaf_prims.shape[0])
        node = jnp.where(entering, -1, node)
        # Test one primitive of the current leaf (entered now or before) against the packet.
        in_leaf = active & (cur < end)
        pid = tree.leaf_prims[jnp.clip(cur, 0, tree.leaf_prims.shape[0] - 1)]
        row = rows[pid]
        cols = row_columns(row, triangles=triangles, spheres=spheres, keep=True)
        th, _, _ = hit_row(cols, *o, *d, ray.tmin, best, triangles=triangles, spheres=spheres)
        th = once(th)
        testing = in_leaf[:, None] & live
        better = _bit(bits(testing & (th < best)), 0)
        best = jnp.where(better, th, best)
        prim = jnp.where(better, pid[:, None], prim)
        cur = jnp.where(in_leaf, cur + 1, cur)
        # Pop when this slot has nothing left here; finish when the stack is empty (or, for
        # any-hit, when every ray of the packet has its answer).
        need_pop = active & (node < 0) & (cur >= end)
        if any_hit is False:
            finished = need_pop & (sp == 0)
        else:
            settled = ~jnp.any((prim < 0) & (ray.tmin < ray.tmax), axis=1)
            finished = active & ((any_hit & settled) | (need_pop & (sp == 0)))
        popping = need_pop & ~finished
        word = bits(finished, popping)
        finished, popping = _bit(word, 0), _bit(word, 1)
        top = stk[slot_ids, jnp.clip(sp - 1, 0)]
        p_lo, p_hi = _clip_box(tree.box[top], o, d, inv, ray.tmin, best)
        p_lo, p_hi = once(p_lo), once(p_hi)
        pp = popping[:, None]
        lo = jnp.where(pp, p_lo, lo)
        hi = jnp.where(pp, p_hi, hi)
        node = jnp.where(popping, top, node)
        sp = jnp.where(popping, sp - 1, sp)
        # Statistics.
        i = lambda m: m.astype(i32)  # noqa: E731
        c = s.stats
        if counters:
            c = Counters(
                interior=c.interior + i(interior[:, None] & live),
                leaves=c.leaves + i(entering[:, None] & live),
                tests=c.tests + i(testing),
                iterations=c.iterations + i(live),
            )
        slots_ = s._replace(
            best=best,
            prim=prim,
            lo=lo,
            hi=hi,
            node=node,
            cur=cur,
            end=end,
            stk=stk,
            sp=sp,
            done=s.done | finished,
            steps=s.steps + i(active) if counters else None,
            stats=c,
        )
        idle = loop.idle + jnp.sum(i(s.done)) if counters else loop.idle
        return loop._replace(slots=slots_, idle=idle)

    zf = jnp.zeros(lanes, f32)
    zi = jnp.zeros(lanes, i32)
    zs = jnp.zeros((S,), i32)
    state = _Loop(
        slots=_Slots(
            pkt=jnp.full((S,), P, i32),
            ray=Rays(*(jnp.zeros((S, c.shape[1]), f32) for c in rays)),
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
            steps=zs if counters else None,
            stats=Counters(*(zi for _ in COUNTERS)) if counters else None,
        ),
        next=jnp.asarray(0, i32),
        idle=jnp.asarray(0, i32),
        out=_no_outputs((P, W), counters),
    )

    def cond(loop: _Loop):
        return (jnp.min(loop.slots.done.astype(jnp.int32)) == 0) | (loop.next < queued)

    def body(loop: _Loop) -> _Loop:
        return lax.fori_loop(0, refill, step, load(loop))

    # The last packets' results (no refill after the loop: only the writes).
    state = lax.while_loop(cond, body, state)
    o = write(state)
    steps = o.steps if counters else jnp.zeros((P,), i32)
    return TraceResult(o.t, o.prim, o.stats, steps, state.idle)


class _Lanes(NamedTuple):
    """Rays in flight one per lane (packet width 1): every field is (S,), the stack (S, D, 3).

    A stack entry is a far child with the ray's interval in it, so a pop needs no box."""

    ray_id: jax.Array  # the ray's index, P when the lane holds none
    ray: Rays
    inv: tuple  # reciprocal directions x, y, z
    node: jax.Array  # node to visit next, -1 when none, _DONE when the ray is finished
    lo: jax.Array  # the ray's interval in that node (or in the current leaf)
    hi: jax.Array
    cur: jax.Array  # next primitive of the current leaf in leaf_prims
    end: jax.Array  # end of the current leaf
    sp: jax.Array
    stack: jax.Array  # (S, D, 3) int32: far child, the float32 bits of its lo and hi
    best: jax.Array
    prim: jax.Array
    steps: jax.Array | None  # None without counters
    stats: Counters | None

    @property
    def done(self):
        """The lane's ray is finished (or the lane holds none): one array fewer to write."""
        return self.node == _DONE


#: ``_Lanes.node`` of a finished lane.
_DONE = -2


class _SingleLoop(NamedTuple):
    lanes: _Lanes
    next: jax.Array
    idle: jax.Array
    out: _Outputs


def _trace_single(
    tree, rows, rays, any_hit, *, slots, stack, refill, triangles, spheres, counters
) -> TraceResult:
    """:func:`trace_rays` for packets of one ray: each lane walks its own ray.

    Each iteration, every lane in turn pops its stack (when it has nothing left to do),
    visits one node (descends an interior node, or enters a leaf) and tests one primitive of
    its leaf; all three use the state as the previous step left it, so the compiled step has
    short chains. Stack entries are ordered front to back along the ray: a closest-hit ray ends
    as soon as the next cell starts beyond its best hit.
    """
    P = rays.dx.shape[0]
    S, D = slots, stack
    f32, i32 = jnp.float32, jnp.int32
    flat = Rays(*(c[:, 0] for c in rays))
    lane_ids = jnp.arange(S)
    queue, queued = _queue(flat.tmin < flat.tmax)
    root_box = tree.box[0]
    n_refs = tree.leaf_prims.shape[0]
    num_nodes = tree.nodes.shape[0]

    def write(loop: _SingleLoop) -> _Outputs:
        s = loop.lanes
        return _write(loop.out, s.done, s.ray_id, s.best, s.prim, s.stats, s.steps)

    def load(loop: _SingleLoop) -> _SingleLoop:
        """Write finished lanes' results, then give free lanes the next rays of the queue."""
        s = loop.lanes
        free = s.done
        out = write(loop)
        rid, gets, nxt = _assign(free, loop.next, queue, queued, s.ray_id)
        src = jnp.clip(rid, 0, P - 1)
        ray = Rays(*(jnp.where(gets, c[src], old) for c, old in zip(flat, s.ray, strict=True)))
        o3, d3 = (ray.ox, ray.oy, ray.oz), (ray.dx, ray.dy, ray.dz)
        inv = tuple(jnp.where(gets, _inv(c), old) for c, old in zip(d3, s.inv, strict=True))
        # Clip the new rays to the root box (a ray missing it has nothing to visit).
        lo0, hi0 = _clip_box(root_box, o3, d3, inv, ray.tmin, ray.tmax)
        zero = jnp.zeros((S,), i32)
        lanes = _Lanes(
            ray_id=rid,
            ray=ray,
            inv=inv,
            node=jnp.where(gets, jnp.where(lo0 <= hi0, 0, -1), s.node),
            lo=jnp.where(gets, lo0, s.lo),
            hi=jnp.where(gets, hi0, s.hi),
            cur=jnp.where(gets, 0, s.cur),
            end=jnp.where(gets, 0, s.end),
            sp=jnp.where(gets, 0, s.sp),
            stack=s.stack,
            best=jnp.where(gets, ray.tmax, s.best),
            prim=jnp.where(gets, -1, s.prim),
            steps=jnp.where(gets, 0, s.steps) if counters else None,
            stats=Counters(*(jnp.where(gets, zero, c) for c in s.stats)) if counters else None,
        )
        return _SingleLoop(lanes, nxt, loop.idle, out)

    once, bits = _once(flat.tmin)  # shared values computed once per step (see _once)

    def step(_, loop: _SingleLoop) -> _SingleLoop:
        s = loop.lanes
        ray, inv = s.ray, s.inv
        o = (ray.ox, ray.oy, ray.oz)
        d = (ray.dx, ray.dy, ray.dz)
        active = ~s.done
        cap = s.best + _REL * jnp.abs(s.best)
        # Pop when the lane has nothing left to do. A cell starting beyond the best hit ends
        # the ray: the cells below it on the stack start further along the ray still (and
        # so does the rest of a leaf whose cell starts there).
        in_leaf = s.cur < s.end
        idle = active & ~in_leaf & (s.node < 0)
        top = jnp.clip(s.sp - 1, 0)
        entry = s.stack[lane_ids, top]
        t_node = entry[:, 0]
        t_lo = lax.bitcast_convert_type(entry[:, 1], f32)
        t_hi = lax.bitcast_convert_type(entry[:, 2], f32)
        beyond = jnp.where(in_leaf, s.lo, t_lo) > cap
        finished = active & ((idle & (s.sp == 0)) | ((idle | in_leaf) & beyond))
        popping = idle & ~finished
        at_node = active & ~finished & ~in_leaf & ((s.node >= 0) | popping)
        word = bits(finished, popping, at_node)
        finished, popping, at_node = _bit(word, 0), _bit(word, 1), _bit(word, 2)
        node = once(jnp.where(popping, t_node, s.node), num_nodes)
        lo = jnp.where(popping, t_lo, s.lo)
        hi = jnp.where(popping, t_hi, s.hi)
        sp = jnp.where(popping, s.sp - 1, s.sp)
        # Visit the node: descend an interior node (near child first; push the far one with
        # the ray's interval in it), or enter a leaf. Empty leaves are never visited.
        packed = tree.nodes[jnp.clip(node, 0)]
        flags, child, count = packed[:, 0], packed[:, 2], packed[:, 3]
        split = lax.bitcast_convert_type(packed[:, 1], f32)
        ax = flags & 3  # the axis (or LEAF) in the low two bits, the empty-child flags above
        oa = _select_axis(ax, *o)
        da = _select_axis(ax, *d)
        ia = _select_axis(ax, *inv)
        ts = (split - oa) * ia
        slack = _REL * (jnp.abs(ts) + (jnp.abs(split) + jnp.abs(oa)) * jnp.abs(ia))
        moving = da != 0.0
        ts_lo = once(jnp.where(moving, ts - slack, -jnp.inf))
        ts_hi = once(jnp.where(moving, ts + slack, jnp.inf))
        # The near child is the one the ray starts in: the left one when the ray moves up
        # the axis or, parallel to the plane, starts on its left. A parallel ray enters the
        # far child only when it lies on the plane.
        near_left = (da > 0.0) | (~moving & (oa <= split))
        n_hi = jnp.minimum(hi, ts_hi)
        f_lo = jnp.maximum(lo, ts_lo)
        near_empty = (flags & jnp.where(near_left, LEFT_EMPTY, RIGHT_EMPTY)) != 0
        far_empty = (flags & jnp.where(near_left, RIGHT_EMPTY, LEFT_EMPTY)) != 0
        go_near = (lo <= jnp.minimum(n_hi, cap)) & ~near_empty
        go_far = (f_lo <= jnp.minimum(hi, cap)) & (moving | (oa == split)) & ~far_empty
        word = bits(at_node & (ax != LEAF), at_node & (ax == LEAF), go_near, go_far, near_left)
        interior, entering = _bit(word, 0), _bit(word, 1)
        go_near, go_far, near_left = _bit(word, 2), _bit(word, 3), _bit(word, 4)
        near = jnp.where(near_left, child, child + 1)
        far = jnp.where(near_left, child + 1, child)
        push = interior & go_near & go_far
        at = jnp.where(push, sp, D)
        as_bits = lambda x: lax.bitcast_convert_type(x, i32)  # noqa: E731
        entry = jnp.stack([far, as_bits(f_lo), as_bits(hi)], axis=1)
        stack_ = s.stack.at[lane_ids, at].set(entry, mode="drop")
        sp = jnp.where(push, sp + 1, sp)
        lo = jnp.where(interior & ~go_near, f_lo, lo)
        hi = jnp.where(interior & go_near, n_hi, hi)
        node = jnp.where(
            interior,
            jnp.where(go_near, near, jnp.where(go_far, far, -1)),
            jnp.where(entering, -1, node),
        )
        cur = once(jnp.where(entering, child, s.cur), n_refs)
        end = jnp.where(entering, child + count, s.end)
        # Test one primitive of the current leaf.
        testing = active & ~finished & (cur < end)
        pid = tree.leaf_prims[jnp.clip(cur, 0, n_refs - 1)]
        row = rows[pid]
        cols = row_columns(row, triangles=triangles, spheres=spheres)
        th, _, _ = hit_row(cols, *o, *d, ray.tmin, s.best, triangles=triangles, spheres=spheres)
        better = _bit(bits(testing & (th < s.best)), 0)
        best = jnp.where(better, th, s.best)
        prim = jnp.where(better, pid, s.prim)
        cur = jnp.where(testing, cur + 1, cur)
        ends = finished
        if any_hit is not False:
            ends = ends | (active & (prim >= 0) & any_hit)
        node = jnp.where(ends, _DONE, node)
        # Statistics.
        i = lambda m: m.astype(i32)  # noqa: E731
        live = active & ~finished
        c = s.stats
        if counters:
            c = Counters(
                interior=c.interior + i(interior),
                leaves=c.leaves + i(entering),
                tests=c.tests + i(testing),
                iterations=c.iterations + i(live),
            )
        lanes = s._replace(
            node=node,
            lo=lo,
            hi=hi,
            cur=cur,
            end=end,
            sp=sp,
            stack=stack_,
            best=best,
            prim=prim,
            steps=s.steps + i(live) if counters else None,
            stats=c,
        )
        idle = loop.idle + jnp.sum(i(s.done)) if counters else loop.idle
        return loop._replace(lanes=lanes, idle=idle)

    zf = jnp.zeros((S,), f32)
    zi = jnp.zeros((S,), i32)
    state = _SingleLoop(
        lanes=_Lanes(
            ray_id=jnp.full((S,), P, i32),
            ray=Rays(*(zf for _ in flat)),
            inv=(zf, zf, zf),
            node=zi + _DONE,
            lo=zf,
            hi=zf,
            cur=zi,
            end=zi,
            sp=zi,
            stack=jnp.zeros((S, D, 3), i32),
            best=zf,
            prim=zi - 1,
            steps=zi if counters else None,
            stats=Counters(*(zi for _ in COUNTERS)) if counters else None,
        ),
        next=jnp.asarray(0, i32),
        idle=jnp.asarray(0, i32),
        out=_no_outputs((P,), counters),
    )

    def cond(loop: _SingleLoop):
        # Every lane is done when the largest node is _DONE (a max of int32 compiles to a
        # kernel a tenth the size of an any() of booleans).
        return (jnp.max(loop.lanes.node) > _DONE) | (loop.next < queued)

    def body(loop: _SingleLoop) -> _SingleLoop:
        return lax.fori_loop(0, refill, step, load(loop))

    state = lax.while_loop(cond, body, state)
    o = write(state)
    col = lambda a: a[:, None]  # noqa: E731
    return TraceResult(
        col(o.t),
        col(o.prim),
        Counters(*map(col, o.stats)) if counters else None,
        o.steps if counters else jnp.zeros((P,), i32),
        state.idle,
    )
