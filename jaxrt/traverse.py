"""Tree traversal as one jitted ``lax.while_loop``: ray packets in persistent slots.

Rays come in *packets* of W rays (W = 64 for 8x8 pixel tiles, W = 1 for incoherent rays:
the same code serves both). ``slots`` packets are in flight at once; each loop iteration moves
every slot one step:

* at an interior node, each ray's parametric interval is split at the plane; the packet goes
  to the child that any of its live rays needs, near child first (by the majority of its
  rays' directions), and pushes the other child when some ray needs both;
* in a leaf, one primitive per iteration is tested against all rays of the packet;
* when a slot has nothing left to do here, it pops the next node from its stack, and each
  ray's interval in that node is recomputed by clipping the ray to the node's box, cut at
  the ray's best hit so far (so cells beyond a found hit are skipped).

Every ``refill`` iterations, slots whose packet is finished write their results and load the
next packets from the queue (persistent slots), so the long tail of a few slow packets does not
keep the whole batch waiting.

Hits are accepted anywhere in the ray's global range ``(tmin, best)``, not only inside the
current cell, and all cell decisions are conservative (intervals and boxes are grown by a
few ulps), so rounding can cost an extra visit but never a missed hit. Rays parallel to a split
plane and rays starting on one are decided by their origin's coordinate, with no division.

Statistics, per ray (counted only on iterations where the ray was live in its packet's step):
``interior`` nodes visited, ``leaves`` entered, primitive ``tests``, and ``iterations``. Per
packet: ``steps`` (loop iterations from load to finish). Per call: ``idle`` slot-iterations
(slots with no packet while others ran).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .primitives import ROW, hit_row
from .tree import LEAF, FrozenTree

__all__ = ["Rays", "TraceResult", "trace", "brute_force"]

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


class TraceResult(NamedTuple):
    """What a trace returns; per-ray fields are (P, W), ``steps`` is (P,), ``idle`` a scalar."""

    t: jax.Array
    prim: jax.Array
    interior: jax.Array
    leaves: jax.Array
    tests: jax.Array
    iterations: jax.Array
    steps: jax.Array
    idle: jax.Array


def _inv(d):
    return jnp.where(d == 0.0, jnp.inf, 1.0 / jnp.where(d == 0.0, 1.0, d))


def _clip_box(box, o, d, inv, t0, t1):
    """Clip rays (S, W) to per-slot boxes (S, 6); returns the grown interval (lo, hi)."""
    for k in range(3):
        blo, bhi = box[:, k:k + 1], box[:, 3 + k:4 + k]
        a = (blo - o[k]) * inv[k]
        b = (bhi - o[k]) * inv[k]
        par = d[k] == 0.0
        inside = (o[k] >= blo) & (o[k] <= bhi)
        near = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(a, b))
        far = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(a, b))
        t0 = jnp.maximum(t0, near)
        t1 = jnp.minimum(t1, far)
    return t0 - _REL * jnp.abs(t0), t1 + _REL * jnp.abs(t1)


def _select_axis(ax, x, y, z):
    return jnp.where(ax == 0, x, jnp.where(ax == 1, y, z))


@functools.partial(jax.jit, static_argnames=("any_hit", "slots", "stack", "refill", "triangles",
                                             "spheres"))
def trace(tree: FrozenTree, rows, rays: Rays, *, any_hit: bool = False, slots: int = 64,
          stack: int = 32, refill: int = 8, triangles: bool = True,
          spheres: bool = True) -> TraceResult:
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

    Returns:
        A :class:`TraceResult`: ``t`` (+inf on a miss) and ``prim`` (-1 on a miss) per ray,
        and the statistics.
    """
    num_packets, width = rays.dx.shape
    S, W, D, P = slots, width, stack, num_packets
    f32, i32 = jnp.float32, jnp.int32
    lanes = (S, W)
    slot_ids = jnp.arange(S)
    # The queue lists only packets with at least one ray: empty packets cost nothing.
    has_rays = jnp.any(rays.tmin < rays.tmax, axis=1)
    queue = jnp.nonzero(has_rays, size=P, fill_value=P)[0].astype(i32)
    queued = jnp.sum(has_rays.astype(i32))

    def load(state):
        """Write finished slots' results, then give free slots the next packets."""
        free = state["done"]
        out_at = jnp.where(free, state["pkt"], P)  # P is out of range: dropped
        outs = dict(state["out"])
        outs["t"] = outs["t"].at[out_at].set(jnp.where(state["prim"] >= 0, state["best"], jnp.inf), mode="drop")
        outs["prim"] = outs["prim"].at[out_at].set(state["prim"], mode="drop")
        for k in ("interior", "leaves", "tests", "iterations"):
            outs[k] = outs[k].at[out_at].set(state["n_" + k], mode="drop")
        outs["steps"] = outs["steps"].at[out_at].set(state["steps"], mode="drop")
        # Assign the next packets of the queue in slot order.
        rank = jnp.cumsum(free.astype(i32)) - 1
        new = state["next"] + rank
        gets = free & (new < queued)
        pkt = jnp.where(free, jnp.where(gets, queue[jnp.clip(new, 0, P - 1)], P), state["pkt"])
        nxt = jnp.minimum(state["next"] + jnp.sum(free.astype(i32)), queued)
        src = jnp.clip(pkt, 0, P - 1)
        g = gets[:, None]
        ray = {k: jnp.where(g, getattr(rays, k)[src], state["ray"][k]) for k in Rays._fields}
        ray["tmin"] = jnp.where(gets[:, None] | ~free[:, None], ray["tmin"], jnp.inf)
        o = (ray["ox"], ray["oy"], ray["oz"])
        d = (ray["dx"], ray["dy"], ray["dz"])
        inv = tuple(_inv(c) for c in d)
        root_box = jnp.broadcast_to(tree.box[0], (S, 6))
        lo0, hi0 = _clip_box(root_box, o, d, inv, ray["tmin"], ray["tmax"])
        zero = jnp.zeros(lanes, i32)
        s = dict(state)
        s.update(
            out=outs, pkt=pkt, next=nxt, ray=ray, inv=inv,
            node=jnp.where(gets, 0, state["node"]),
            cur=jnp.where(gets, 0, state["cur"]), end=jnp.where(gets, 0, state["end"]),
            sp=jnp.where(gets, 0, state["sp"]),
            lo=jnp.where(g, lo0, state["lo"]), hi=jnp.where(g, hi0, state["hi"]),
            best=jnp.where(g, ray["tmax"], state["best"]),
            prim=jnp.where(g, -1, state["prim"]),
            done=~gets & free,
            steps=jnp.where(gets, 0, state["steps"]),
        )
        for k in ("interior", "leaves", "tests", "iterations"):
            s["n_" + k] = jnp.where(g, zero, state["n_" + k])
        return s

    def step(_, s):
        active = ~s["done"]
        ray, inv = s["ray"], s["inv"]
        o = (ray["ox"], ray["oy"], ray["oz"])
        d = (ray["dx"], ray["dy"], ray["dz"])
        best, prim, lo, hi = s["best"], s["prim"], s["lo"], s["hi"]
        unhit = (prim < 0) if any_hit else True
        cap = best + _REL * jnp.abs(best)
        live = active[:, None] & (lo <= jnp.minimum(hi, cap)) & unhit
        cur, end = s["cur"], s["end"]
        # Visit the current node: descend an interior node, or enter a leaf.
        node = s["node"]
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
        ts_lo = jnp.where(da != 0.0, ts - slack, -jnp.inf)
        ts_hi = jnp.where(da != 0.0, ts + slack, jnp.inf)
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
        near_left = jnp.sum(live & pos, axis=1) >= jnp.sum(live & neg, axis=1)
        both = go_l & go_r
        take_left = jnp.where(both, near_left, go_l)
        nxt = jnp.where(take_left, child, child + 1)
        far = jnp.where(take_left, child + 1, child)
        push = interior & both
        stk = s["stk"].at[slot_ids, jnp.where(push, s["sp"], D)].set(far, mode="drop")
        sp = jnp.where(push, s["sp"] + 1, s["sp"])
        tl = take_left[:, None]
        desc = interior[:, None]
        lo = jnp.where(desc, jnp.where(tl, l_lo, r_lo), lo)
        hi = jnp.where(desc, jnp.where(tl, l_hi, r_hi), hi)
        node = jnp.where(interior, jnp.where(go_l | go_r, nxt, -1), node)
        end = jnp.where(entering, child + count, end)
        cur = jnp.where(entering, child, cur)
        node = jnp.where(entering, -1, node)
        # Test one primitive of the current leaf (entered now or before) against the packet.
        in_leaf = active & (cur < end)
        pid = tree.leaf_prims[jnp.clip(cur, 0, tree.leaf_prims.shape[0] - 1)]
        row = rows[pid]
        cols = [row[:, k:k + 1] for k in range(ROW)]
        th, _, _ = hit_row(cols, *o, *d, ray["tmin"], best, triangles=triangles, spheres=spheres)
        testing = in_leaf[:, None] & live
        better = testing & (th < best)
        best = jnp.where(better, th, best)
        prim = jnp.where(better, pid[:, None], prim)
        cur = jnp.where(in_leaf, cur + 1, cur)
        # Pop when this slot has nothing left here; finish when the stack is empty (or, for
        # any-hit, when every ray of the packet has its answer).
        need_pop = active & (node < 0) & (cur >= end)
        if any_hit:
            settled = ~jnp.any((prim < 0) & (ray["tmin"] < ray["tmax"]), axis=1)
            finished = active & (settled | (need_pop & (sp == 0)))
        else:
            finished = need_pop & (sp == 0)
        popping = need_pop & ~finished
        top = stk[slot_ids, jnp.clip(sp - 1, 0)]
        p_lo, p_hi = _clip_box(tree.box[top], o, d, inv, ray["tmin"], best)
        pp = popping[:, None]
        lo = jnp.where(pp, p_lo, lo)
        hi = jnp.where(pp, p_hi, hi)
        node = jnp.where(popping, top, node)
        sp = jnp.where(popping, sp - 1, sp)
        # Statistics.
        i = lambda m: m.astype(i32)
        out = dict(s)
        out.update(
            best=best, prim=prim, lo=lo, hi=hi, node=node, cur=cur, end=end, stk=stk, sp=sp,
            done=s["done"] | finished,
            steps=s["steps"] + i(active),
            idle=s["idle"] + jnp.sum(i(s["done"])),
            n_interior=s["n_interior"] + i(interior[:, None] & live),
            n_leaves=s["n_leaves"] + i(entering[:, None] & live),
            n_tests=s["n_tests"] + i(testing),
            n_iterations=s["n_iterations"] + i(live),
        )
        return out

    zf = jnp.zeros(lanes, f32)
    zi = jnp.zeros(lanes, i32)
    state = dict(
        pkt=jnp.full((S,), P, i32), next=jnp.asarray(0, i32), done=jnp.ones((S,), bool),
        ray={k: jnp.zeros((S, getattr(rays, k).shape[1]), f32) for k in Rays._fields},
        inv=(zf, zf, zf),
        node=jnp.zeros((S,), i32), cur=jnp.zeros((S,), i32), end=jnp.zeros((S,), i32),
        sp=jnp.zeros((S,), i32), stk=jnp.zeros((S, D), i32),
        lo=zf, hi=zf, best=zf, prim=zi - 1, steps=jnp.zeros((S,), i32),
        idle=jnp.asarray(0, i32),
        n_interior=zi, n_leaves=zi, n_tests=zi, n_iterations=zi,
        out=dict(
            t=jnp.full((P, W), jnp.inf, f32), prim=jnp.full((P, W), -1, i32),
            interior=jnp.zeros((P, W), i32), leaves=jnp.zeros((P, W), i32),
            tests=jnp.zeros((P, W), i32), iterations=jnp.zeros((P, W), i32),
            steps=jnp.zeros((P,), i32),
        ),
    )

    def cond(s):
        return jnp.any(~s["done"]) | (s["next"] < queued)

    def body(s):
        s = load(s)
        return lax.fori_loop(0, refill, step, s)

    state = lax.while_loop(cond, body, state)
    state = load(state)
    o = state["out"]
    return TraceResult(o["t"], o["prim"], o["interior"], o["leaves"], o["tests"], o["iterations"],
                       o["steps"], state["idle"])


@functools.partial(jax.jit, static_argnames=("any_hit", "block"))
def brute_force(rows, ox, oy, oz, dx, dy, dz, tmin, tmax, *, any_hit: bool = False,
                block: int = 128):
    """Test every ray against every primitive: the oracle, and the paper's "no tree".

    Arguments:
        rows: (P, ROW) primitive rows with P a multiple of ``block`` (buckets are).
        ox..tmax: (N,) rays. any_hit: accept any hit (the result's t is then some hit's t).

    Returns:
        (t, prim): (N,) nearest (or any) hit distance, +inf on a miss, and its primitive id,
        -1 on a miss.
    """
    num = rows.shape[0]
    block = min(block, num)
    ray = [c[:, None] for c in (ox, oy, oz, dx, dy, dz)]

    def body(b, carry):
        best, prim = carry
        chunk = lax.dynamic_slice_in_dim(rows, b * block, block, axis=0)
        cols = [chunk[None, :, k] for k in range(ROW)]
        t, _, _ = hit_row(cols, *ray, tmin[:, None], best[:, None])
        tb = jnp.min(t, axis=1)
        ids = b * block + jnp.arange(block, dtype=jnp.int32)[None, :]
        pb = jnp.min(jnp.where(t == tb[:, None], ids, jnp.iinfo(jnp.int32).max), axis=1)
        better = tb < best
        return jnp.where(better, tb, best), jnp.where(better, pb, prim)

    best, prim = lax.fori_loop(0, num // block, body,
                               (tmax.astype(jnp.float32), jnp.full(ox.shape, -1, jnp.int32)))
    return jnp.where(prim >= 0, best, jnp.inf), prim
