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

Packets of one ray (W = 1) have a loop of their own, with no stack: a ray goes from leaf to
leaf along the leaves' *ropes* (the node beyond each face of a leaf's box, see
:func:`jaxrt.tree.node_ropes`): it leaves a leaf by the face it exits through and walks down
from that face's rope to the leaf it is in there. Leaves come front to back along the ray, so
a closest-hit ray ends as soon as the next cell starts beyond its best hit. A ray from a
point whose leaf is known (:func:`locate`, one descent per point shared by all the rays from
it) starts there instead of at the root. Each iteration leaves a finished leaf, reads two
nodes' packed rows on the way down (an interior node's row holds the heads of the two levels
below it, so each takes the ray down up to three levels: see :func:`_treelet`), enters the
leaf it gets to and tests one primitive, in that order. While a ray tests a leaf's
primitives, the same gathers *walk ahead*: down its exit face's rope to the leaf it goes on
to there, through the empty leaves it meets, so that when the leaf is done the ray goes on
from where the walk got to.

Every ``refill`` iterations, slots whose packet is finished write their results and load the
next packets from the queue (persistent slots), so the long tail of a few slow packets does not
keep the whole batch waiting. Rays one by one refill sooner: with a static closest hit every
:data:`CLOSEST_REFILL` iterations, with any hit (shadow rays) as soon as one lane in
:data:`REFILL_FREE` is free (and at least :data:`REFILL_MIN` iterations apart).

Hits are accepted anywhere in the ray's global range ``(tmin, best)``, not only inside the
current cell, and all cell decisions are conservative (intervals and boxes are grown by a
few ulps; a ray one by one that meets a split plane within a few ulps of where it enters a
node goes to the side it comes from, and leaves it by the split face), so rounding can cost
an extra visit but never a missed hit. Rays parallel to a split plane and rays starting on one
are decided by their origin's coordinate, with no division.

Statistics, per ray (counted only on iterations where the ray was live in its packet's step):
``interior`` nodes visited, ``leaves`` entered (empty ones included), primitive ``tests``,
and ``iterations``; rays one by one count the nodes and empty leaves they walk ahead through
too, also when the ray then ends in its leaf. Per packet: ``steps`` (loop iterations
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
from .tree import LEAF, TREELET_LEVELS, FrozenTree

__all__ = ["Rays", "Counters", "COUNTERS", "TraceResult", "trace", "trace_rays", "locate"]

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


def _once(count):
    """``once(x)``: x computed once per loop step, and ``bits(*flags)``: flags packed in one
    int32 computed once (read them back with :func:`_bit`).

    XLA-CPU gives every array a step writes a kernel of its own, which recomputes whatever
    that array depends on. A division is "expensive" to XLA and never duplicated, so a value
    shared by several outputs is divided by a one that XLA cannot see through: it depends on
    ``count``, a count of the call's rays or packets, which is never negative. (It depended
    on the first ray's ``tmin`` until 2026-12-18, and a ``tmin`` of -1e30 made the loop run
    forever.) Ints go through float32: x86 has no vector integer division, and LLVM would
    emit one scalar division per lane. ``once(x, bound)`` needs ints below ``bound`` in
    magnitude, exact below 2**24 (larger bounds leave x as it is).
    """
    one = jnp.where(count < 0, 2.0, 1.0).astype(jnp.float32)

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


#: Entries per block of :func:`prefix_count`'s products (16 was the fastest of 16 to 128).
_SCAN_BLOCK = 16


def prefix_count(flags) -> jax.Array:
    """How many of ``flags[: i + 1]`` are set, for each i ((n,) booleans -> (n,) int32): an
    inclusive prefix sum. XLA-CPU's ``cumsum`` (a reduce-window) took 28 us for 4096 lanes
    (an eighth of a refill) and 1.7 ms for 524,288 entries; this one 7 us and 0.44 ms: the
    sums within blocks of :data:`_SCAN_BLOCK` as one product with a triangular matrix of
    ones, then the blocks' totals the same way. Exact: in float32 every partial sum is an
    integer below 2**24 (longer vectors take ``cumsum``)."""
    n = flags.shape[0]
    if n >= 1 << 24:
        return jnp.cumsum(flags.astype(jnp.int32))
    return _block_sums(flags.astype(jnp.float32)).astype(jnp.int32)


def _block_sums(x):
    n, b = x.shape[0], _SCAN_BLOCK
    if n <= b:
        return jnp.cumsum(x)
    m = -(-n // b)
    blocks = jnp.pad(x, (0, m * b - n)).reshape(m, b)
    upper = (jnp.arange(b)[:, None] <= jnp.arange(b)[None, :]).astype(jnp.float32)
    within = blocks @ upper  # sums within each block
    totals = within[:, -1]
    return (within + (_block_sums(totals) - totals)[:, None]).reshape(-1)[:n]


def _queue(has_work):
    """The positions of the entries with work, in order (then the out-of-range fill
    ``len``), and how many there are: empty packets and rays cost the loop nothing."""
    n = has_work.shape[0]
    # One prefix sum gives each entry with work its place in the queue (jnp.nonzero takes two
    # and a histogram: a dozen more kernels to compile, and as many passes over the entries).
    place = prefix_count(has_work) - 1
    at = jnp.where(has_work, place, n)
    queue = jnp.full((n,), n, jnp.int32).at[at].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return queue, place[-1] + 1


def _assign(free, next_, queue, queued, current):
    """Give the free slots the next entries of the queue, in slot order: returns the slots'
    entries (``len(queue)``: none), which slots got one, and the queue's next position."""
    n = queue.shape[0]
    i32 = jnp.int32
    new = next_ + prefix_count(free) - 1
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


#: :func:`locate` walks down at most this many levels: the loop's steps take the deeper
#: points the rest of the way (a descent for all the points lasts as long as its deepest
#: one's: all the way, the tree's shadow rays ran 5-10 % slower). A fixed depth, not a share
#: of the points, so that a point's start does not depend on the points beside it.
LOCATE_DEPTH = 16


def locate(tree: FrozenTree, x, y, z):
    """The leaf whose cell holds each point (any shape; a point on a split plane goes left),
    or for points deeper than :data:`LOCATE_DEPTH` a node on the way there; -1 for points
    outside the tree's box or not finite. Rays from those points start there (:func:`trace`'s
    ``start``), so that the loop need not walk down to it for each of them.

    Any node whose closed cell holds a ray's origin is a correct start for it: a ray starting
    on a face of its leaf and leaving at once goes on through that face's rope.
    """
    p = tuple(jnp.ravel(c) for c in (x, y, z))
    inside = functools.reduce(
        jnp.logical_and, [(p[k] >= tree.lo[k]) & (p[k] <= tree.hi[k]) for k in range(3)]
    )

    def deeper(carry):
        node, level, _ = carry
        ax = tree.axis[node]
        inner = inside & (ax != LEAF)
        right = _select_axis(ax, *p) > tree.split[node]
        node = jnp.where(inner, tree.child[node] + right.astype(jnp.int32), node)
        return node, level + 1, jnp.any(inner)

    zero = jnp.zeros(p[0].shape, jnp.int32)
    go_on = lambda c: c[2] & (c[1] < LOCATE_DEPTH)  # noqa: E731
    node, _, _ = lax.while_loop(go_on, deeper, (zero, 0, jnp.asarray(True)))
    return jnp.where(inside, node, -1).reshape(jnp.shape(x))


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
    start=None,
) -> TraceResult:
    """Trace packets of rays through a frozen tree.

    Arguments:
        tree: the frozen tree (:func:`jaxrt.tree.freeze`).
        rows: the primitive rows, (P, ROW) float32 (:class:`jaxrt.primitives.PrimTable`).
        rays: the rays, (packets, W) per field.
        any_hit: stop each ray at its first hit inside (tmin, tmax) (shadow rays) instead of
            finding the closest one.
        slots: packets in flight at once. stack: stack entries per slot (> tree depth; W > 1
            only: rays one by one need none).
        refill: iterations between refills of finished slots (rays one by one: with a
            closest hit known when compiling, at most :data:`CLOSEST_REFILL`; with any-hit,
            as soon as enough lanes are free, see :data:`REFILL_FREE`, at most ``refill``).
        triangles, spheres: whether the scene has primitives of that kind (static: the test
            for an absent kind is left out of the loop).
        counters: count the per-ray statistics (False leaves them out of the loop: the
            result's ``stats`` is None, and ``steps`` and ``idle`` are zeros).
        start: rays one by one (W = 1): None, or each ray's first leaf, (P, 1) int32, as
            :func:`locate` gives it for the rays' origins (-1: start at the root).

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
        start=start,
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
    start=None,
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
            refill=refill,
            triangles=triangles,
            spheres=spheres,
            counters=counters,
            start=start,
        )
    S, W, D, P = slots, width, stack, num_packets
    f32, i32 = jnp.float32, jnp.int32
    lanes = (S, W)
    slot_ids = jnp.arange(S)
    # The queue lists only packets with at least one ray: empty packets cost nothing.
    queue, queued = _queue(jnp.any(rays.tmin < rays.tmax, axis=1))
    root_box = jnp.broadcast_to(tree.box[0], (S, 6))
    once, bits = _once(queued)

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
    """Rays in flight one per lane (packet width 1): every field is (S,).

    A lane walks its ray from leaf to leaf along the leaves' ropes: no stack."""

    ray_id: jax.Array  # the ray's index, P when the lane holds none
    ray: Rays
    inv: tuple  # reciprocal directions x, y, z
    #: The node to visit next (>= 0); in a leaf, its exit node r as ``_in_leaf(r)``: the rope
    #: of the face the ray leaves it by (-1 on the scene's boundary), walked down ahead while
    #: the leaf's primitives are tested; :data:`_DONE` when the ray is finished.
    node: jax.Array
    t_in: jax.Array  # where the ray enters that node (or the current leaf)
    t_out: jax.Array  # where it enters its exit node (leaves the leaf and the empty ones after)
    cur: jax.Array  # next primitive of the current leaf in leaf_prims
    end: jax.Array  # end of the current leaf
    best: jax.Array
    prim: jax.Array
    stats: Counters | None  # None without counters (a lane's steps are its iterations)

    @property
    def done(self):
        """The lane's ray is finished (or the lane holds none): one array fewer to write."""
        return self.node == _DONE


#: ``_Lanes.node`` of a finished lane: below every rope that ``_in_leaf`` encodes.
_DONE = -(2**31)


def _in_leaf(exit_node):
    """``_Lanes.node`` of a lane in a leaf whose exit node is ``exit_node`` (-1, 0, 1, ... ->
    -1, -2, -3, ...; its own inverse): the exit node needs no array of its own, and a step
    writes one output fewer (the tree's camera rays 0.92-0.95x, shadow rays 0.94-0.96x, the
    sphereflake's 0.94-0.97x, in-process A/B, 2026-12-18)."""
    return -2 - exit_node


#: Rays one by one with any-hit refill their free lanes as soon as one lane in
#: ``REFILL_FREE`` is free, at least ``REFILL_MIN`` and at most ``refill`` iterations apart,
#: instead of every ``refill`` (8) iterations: shadow rays are short (the tree's: 5.6 to 20.8
#: iterations a ray, by light), and with a fixed period a finished lane waits ~4 iterations
#: for its next ray. 1024x1024 frames, KD (2026-12-14): tree 0.94x, sphereflake 0.99-1.01x,
#: ships 1.00x. Every ray so (closest-hit too): tree 0.93x but sphereflake 1.03x (its camera
#: and reflected rays slower); a lane in 2 or 4, or at least 1, 3 or 4 iterations apart: no
#: better on the tree's shadow rays; refilling every 4 iterations instead of 8 for all rays:
#: the tree's shadow rays 0.98x, the sphereflake's frame 1.05x.
REFILL_FREE = 3
REFILL_MIN = 2

#: Rays one by one with a static closest hit (``jaxrt.intersect``) refill every this many
#: iterations at most (``refill`` if smaller): since a ray takes ~11 iterations (part 14 of
#: the benchmark notes), a lane waiting ~4 of 8 for its next ray was a large share.
#: `jaxrt.intersect` (in-process A/B, 6-8 rounds, 2026-12-22): the tree's camera rays
#: 0.972x / 0.947x / 0.986x, the sphereflake's 0.967x / 0.941x / 0.968x; refilling as soon
#: as a third of the lanes are free (as shadow rays do) 0.986x / 0.964x. A frame's
#: closest-hit passes (any-hit chosen at run time, in a loop shared with shadow rays) keep
#: ``refill``: every 4 there read the tree's frame 1.00x / 1.03x / 1.055x, ships' 0.96x /
#: 1.08x / 0.99x, the sphereflake's 0.985x / 1.006x.
CLOSEST_REFILL = 4

#: Primitives of a leaf a ray one by one tests per iteration where the tree keeps their rows
#: in leaf order (a tree of one kind: the second row lies beside the first), else 1 (rows
#: by id: two more gathers a test). Once the walk down took three levels a row, the tree's
#: camera rays spent most iterations testing: iterations per ray 14.5 -> 10.9, its shadow
#: rays from the point 8.1 -> 5.4; `jaxrt.intersect` 0.92x / 0.84x (in-process A/B,
#: 2026-12-22). Two a step by id on the sphereflake: iterations 12.6 -> 10.5, no faster;
#: with its spheres' rows in leaf order too, its frames 0.92-0.95x.
LEAF_ROW_TESTS = 2


def _side_points(o, d, t):
    """Where each ray is at ``t``, moved back along its direction by a few ulps of its
    coordinates: (x, y, z). At a node on its way down a ray goes right where this point lies
    right of the split, else left (:func:`_treelet`): so a ray that meets the split plane
    within a few ulps of ``t`` goes to the child it comes from (it then leaves that child by
    the split face: a step more, never a skipped cell), and a ray parallel to the plane (its
    point is its origin's) goes by its origin's side, on the plane to the left."""
    f32 = jnp.float32
    out = []
    for k in range(3):
        p = o[k] + t * d[k]
        margin = _REL * (jnp.abs(o[k]) + jnp.abs(t * d[k]))
        out.append(p - jnp.sign(d[k]).astype(f32) * margin)
    return tuple(out)


def _treelet(row, node, q):
    """Down an interior node's packed row (S, NODE_WORDS) and the heads it holds of the two
    levels below (:func:`jaxrt.tree.pack_nodes`), as far as the rays' points ``q``
    (:func:`_side_points`) lead in :data:`~jaxrt.tree.TREELET_LEVELS` levels, from ``node``
    (the row's): (the node each ray gets to, how many interior nodes it went down; a leaf's
    row: ``node`` and 0)."""
    f32, i32 = jnp.float32, jnp.int32
    axis, split, child = row[:, 0], lax.bitcast_convert_type(row[:, 1], f32), row[:, 2]
    levels, right = 0, 0  # levels gone down; the sides taken, as an index among the heads
    for level in range(TREELET_LEVELS):
        inner = axis != LEAF
        side = (_select_axis(axis, *q) > split).astype(i32)
        node = jnp.where(inner, child + side, node)
        levels, right = levels + inner.astype(i32), 2 * right + side
        if level + 1 < TREELET_LEVELS:
            # The head of the node gone down to, among this level's 2 ** (level + 1).
            first = 4 + 2 * ((1 << (level + 1)) - 2)
            split_bits, link = _pick(row, first, right, 1 << (level + 1))
            split = lax.bitcast_convert_type(split_bits, f32)
            axis = jnp.where(inner, link & 3, LEAF)
            child = link >> 2
    return node, levels


def _pick(row, first, index, count):
    """Words ``first + 2 * index`` and the one after of each row, ``index`` < ``count``."""
    split, link = row[:, first], row[:, first + 1]
    for k in range(1, count):
        take = index == k
        split = jnp.where(take, row[:, first + 2 * k], split)
        link = jnp.where(take, row[:, first + 2 * k + 1], link)
    return split, link


def _leave(row, o, d, inv):
    """A leaf's exit (packed rows): where the ray leaves its box, and the rope of that face."""
    f32 = jnp.float32
    box = lax.bitcast_convert_type(row[:, 4:10], f32)
    t_best, rope = None, None
    for k in range(3):
        up = d[k] > 0.0
        t_k = jnp.where(
            d[k] == 0.0, jnp.inf, (jnp.where(up, box[:, 3 + k], box[:, k]) - o[k]) * inv[k]
        )
        r_k = jnp.where(up, row[:, 11 + 2 * k], row[:, 10 + 2 * k])
        if t_best is None:
            t_best, rope = t_k, r_k
        else:
            nearer = t_k < t_best
            t_best, rope = jnp.minimum(t_best, t_k), jnp.where(nearer, r_k, rope)
    return t_best, rope


class _SingleLoop(NamedTuple):
    lanes: _Lanes
    next: jax.Array
    idle: jax.Array
    out: jax.Array  # (P, words) int32: a result row per ray, see _single_outputs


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


def _trace_single(
    tree, rows, rays, any_hit, *, slots, refill, triangles, spheres, counters, start
) -> TraceResult:
    """:func:`trace_rays` for packets of one ray: each lane walks its own ray along ropes.

    A ray starts at the root, or in its ``start`` leaf (:func:`locate` of its origin: -1 for
    the root), which saves the loop the steps down to it. Each iteration, every lane in turn
    leaves its leaf for its exit node (when its primitives are tested), visits a node
    (descends an interior node, or enters a leaf and finds where the ray leaves it) and
    tests one primitive of its leaf; all three use the state as the previous step left it.
    A lane still testing its leaf visits its exit node instead: it walks the rope of its exit
    face down at the leaf's exit, and passes through an empty leaf there to that leaf's
    rope, so the descent after a leaf overlaps its tests (the walk takes the decisions the
    lane would take after the leaf: the same cells, in the same order, and the same hits;
    the tree's camera rays 20.4 -> 18.6 iterations, its shadow rays from the point 11.0 ->
    9.5, the sphereflake's 19.2 -> 18.3 and 11.6 -> 10.7; 2026-12-22). Leaves come front to
    back along the ray: a closest-hit ray ends as soon as the next cell starts beyond its
    best hit. There is no stack.
    """
    P = rays.dx.shape[0]
    S = slots
    f32, i32 = jnp.float32, jnp.int32
    flat = Rays(*(c[:, 0] for c in rays))
    root_box = tree.box[0]
    n_refs = tree.leaf_prims.shape[0]
    num_nodes = tree.nodes.shape[0]

    # Clip the rays to the root box; each starts in its ``start`` leaf, or at the root.
    o3, d3 = (flat.ox, flat.oy, flat.oz), (flat.dx, flat.dy, flat.dz)
    inv3 = tuple(_inv(c) for c in d3)
    lo0, hi0 = _clip_box(root_box, o3, d3, inv3, flat.tmin, flat.tmax)
    first = jnp.zeros((P,), i32) if start is None else jnp.maximum(start.reshape(-1), 0)
    queue, queued = _queue((flat.tmin < flat.tmax) & (lo0 <= hi0))
    once, bits = _once(queued)  # shared values computed once per step (see _once)

    def write(loop: _SingleLoop) -> jax.Array:
        """The result rows with the finished lanes' rows written (an empty lane's: dropped)."""
        s = loop.lanes
        t = lax.bitcast_convert_type(jnp.where(s.prim >= 0, s.best, jnp.inf), i32)
        row = jnp.stack([t, s.prim, *(s.stats if counters else ())], axis=1)
        return loop.out.at[jnp.where(s.done, s.ray_id, P)].set(row, mode="drop")

    def load(loop: _SingleLoop) -> _SingleLoop:
        """Write finished lanes' results, then give free lanes the next rays of the queue."""
        s = loop.lanes
        free = s.done
        out = write(loop)
        rid, gets, nxt = _assign(free, loop.next, queue, queued, s.ray_id)
        src = jnp.clip(rid, 0, P - 1)
        ray = Rays(*(jnp.where(gets, c[src], old) for c, old in zip(flat, s.ray, strict=True)))
        # The reciprocals and the root box entry again, from the ray (the same values bit for
        # bit, and four gathers fewer per refill: shadow rays 0.92-0.97x in an A/B).
        d = (ray.dx, ray.dy, ray.dz)
        inv = tuple(_inv(c) for c in d)
        lo, _ = _clip_box(root_box, (ray.ox, ray.oy, ray.oz), d, inv, ray.tmin, ray.tmax)
        zero = jnp.zeros((S,), i32)
        lanes = _Lanes(
            ray_id=rid,
            ray=ray,
            inv=inv,
            node=jnp.where(gets, first[src], s.node),
            t_in=jnp.where(gets, lo, s.t_in),
            t_out=s.t_out,
            cur=jnp.where(gets, 0, s.cur),
            end=jnp.where(gets, 0, s.end),
            best=jnp.where(gets, ray.tmax, s.best),
            prim=jnp.where(gets, -1, s.prim),
            stats=Counters(*(jnp.where(gets, zero, c) for c in s.stats)) if counters else None,
        )
        return _SingleLoop(lanes, nxt, loop.idle, out)

    def step(_, loop: _SingleLoop) -> _SingleLoop:
        s = loop.lanes
        ray, inv = s.ray, s.inv
        o = (ray.ox, ray.oy, ray.oz)
        d = (ray.dx, ray.dy, ray.dz)
        active = ~s.done
        cap = s.best + _REL * jnp.abs(s.best)
        # Leave a leaf whose primitives are all tested, for its exit node. The ray ends where
        # that is the scene's boundary, or where the next cell starts beyond its best hit
        # (and so does the rest of a leaf whose cell starts there).
        in_leaf = s.cur < s.end
        leaving = active & ~in_leaf & (s.node < 0)
        beyond = jnp.where(in_leaf, s.t_in, s.t_out) > cap
        # A lane in a leaf holds the node it goes on to (its exit rope, walked down while it
        # tests the leaf's primitives); -1 on the scene's boundary.
        exit_node = _in_leaf(s.node)
        finished = active & ((leaving & (exit_node < 0)) | ((leaving | in_leaf) & beyond))
        following = leaving & ~finished
        at_node = active & ~finished & ~in_leaf & ((s.node >= 0) | following)
        ahead = active & ~finished & in_leaf & (exit_node >= 0)
        word = bits(finished, following, at_node, ahead)
        finished, following = _bit(word, 0), _bit(word, 1)
        at_node, ahead = _bit(word, 2), _bit(word, 3)
        node = once(jnp.where(following | ahead, exit_node, s.node), num_nodes)
        t_in = jnp.where(following, s.t_out, s.t_in)
        # Visit the node: at an interior node go down its row's three levels towards the
        # leaf the ray is in, then read the row of the node got to: go down three levels
        # more, or enter the leaf and find where the ray leaves it. A lane testing a leaf
        # walks its exit node down instead, towards the leaf where the ray goes on (at the
        # leaf's exit t), with the same gathers. (Its point at that t, once for both rows.)
        walking = at_node | ahead
        t_at = jnp.where(ahead, s.t_out, t_in)
        q = tuple(once(c) for c in _side_points(o, d, t_at))
        down, levels = _treelet(tree.nodes[jnp.clip(node, 0)], node, q)
        node = once(jnp.where(walking, down, node), num_nodes)
        row = tree.nodes[jnp.clip(node, 0)]
        down, more = _treelet(row, node, q)
        inner = row[:, 0] != LEAF
        t_exit, rope = _leave(row, o, d, inv)
        count = row[:, 3]
        # An empty leaf met walking ahead is passed through: its rope becomes the exit node
        # and its exit the point where the ray goes on.
        word = bits(walking & inner, at_node & ~inner, ahead & ~inner & (count == 0))
        interior, entering, passed = _bit(word, 0), _bit(word, 1), _bit(word, 2)
        node = jnp.where(interior, down, jnp.where(entering | passed, rope, node))
        node = jnp.where(ahead | entering, _in_leaf(node), node)
        cur = once(jnp.where(entering, row[:, 2], s.cur), n_refs)
        end = jnp.where(entering, row[:, 2] + count, s.end)
        t_out = jnp.where(entering | passed, jnp.maximum(t_exit, t_at), s.t_out)
        # Test the current leaf's next primitives: their rows, and their ids, from the tree's
        # rows in leaf order where it keeps them (a tree of one kind: two a step, see
        # LEAF_ROW_TESTS), else one by id from the table.
        testing = active & ~finished & (cur < end)
        by_leaf = tree.leaf_rows.size > 0
        best, prim, tested = s.best, s.prim, 0
        for j in range(LEAF_ROW_TESTS if by_leaf else 1):
            ref = jnp.clip(cur + j, 0, n_refs - 1)
            if by_leaf:
                got = tree.leaf_rows[ref]
                pid, prow = lax.bitcast_convert_type(got[:, -1], i32), got[:, :-1]
            else:
                pid = tree.leaf_prims[ref]
                prow = rows[pid]
            cols = row_columns(prow, triangles=triangles, spheres=spheres)
            th, _, _ = hit_row(cols, *o, *d, ray.tmin, best, triangles=triangles, spheres=spheres)
            if spheres or by_leaf:
                # Read by the new best and by the flag word: XLA-CPU would test twice (the
                # sphereflake's compiled step 377 -> 340 ops, its frame 0.96-0.97x). A gather
                # that one fusion alone reads is fused into it, each column read then a gather
                # of its own: with rows by id a triangle test computed once lost so (the tree's
                # frame 1.02-1.03x); the leaf rows' id column is read apart, so their gather
                # stays whole (the tree's shadow passes 0.93-0.955x).
                th = once(th)
            now = testing & (cur + j < end)
            better = _bit(bits(now & (th < best)), 0)
            best = jnp.where(better, th, best)
            prim = jnp.where(better, pid, prim)
            tested = tested + now.astype(i32)
        cur = jnp.where(testing, cur + tested, cur)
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
                interior=c.interior + jnp.where(walking, levels + more, 0),
                leaves=c.leaves + i(entering) + i(passed),
                tests=c.tests + tested,
                iterations=c.iterations + i(live),
            )
        lanes = s._replace(
            node=node,
            t_in=t_in,
            t_out=t_out,
            cur=cur,
            end=end,
            best=best,
            prim=prim,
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
            t_in=zf,
            t_out=zf,
            cur=zi,
            end=zi,
            best=zf,
            prim=zi - 1,
            stats=Counters(*(zi for _ in COUNTERS)) if counters else None,
        ),
        next=jnp.asarray(0, i32),
        idle=jnp.asarray(0, i32),
        out=_single_outputs(P, counters, queued),
    )

    def cond(loop: _SingleLoop):
        # Every lane is done when the largest node is _DONE (a max of int32 compiles to a
        # kernel a tenth the size of an any() of booleans).
        return (jnp.max(loop.lanes.node) > _DONE) | (loop.next < queued)

    if any_hit is False:
        period = min(refill, CLOSEST_REFILL)

        def body(loop: _SingleLoop) -> _SingleLoop:
            return lax.fori_loop(0, period, step, load(loop))

    else:
        # Refill when enough lanes are free (see REFILL_FREE); a closest-hit call of an
        # executable that takes any-hit at run time keeps the fixed period (see
        # CLOSEST_REFILL).
        free_enough = S // REFILL_FREE
        if any_hit is not True:
            free_enough = jnp.where(any_hit, free_enough, S + 1)

        def stepping(c):
            i, loop = c
            free = jnp.sum((loop.lanes.node == _DONE).astype(i32))
            wait = (free < free_enough) | (loop.next >= queued)
            return (i < REFILL_MIN) | ((i < refill) & wait & (free < S))

        def body(loop: _SingleLoop) -> _SingleLoop:
            c = (jnp.asarray(0, i32), load(loop))
            return lax.while_loop(stepping, lambda c: (c[0] + 1, step(c[0], c[1])), c)[1]

    state = lax.while_loop(cond, body, state)
    out = write(state)
    stats = Counters(*(out[:, _STATS + k] for k in range(len(COUNTERS)))) if counters else None
    return TraceResult(
        lax.bitcast_convert_type(out[:, _T:_PRIM], f32),
        out[:, _PRIM : _PRIM + 1],
        Counters(*(c[:, None] for c in stats)) if counters else None,
        stats.iterations if counters else jnp.zeros((P,), i32),
        state.idle,
    )
