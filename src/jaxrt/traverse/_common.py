"""What the packet loop and the per-ray loop share: the rays and results (:class:`Rays`,
:class:`TraceResult`), the one definition of the counters (:class:`Counters`), clipping rays
to boxes, values computed once per step (:func:`_once`), and the refill machinery: the queue
of rays with work (:func:`prefix_count`, :func:`_queue`), free slots given the next entries
(:func:`_assign`), the new rays fetched and clipped to the root box, counters reset.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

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
    entries (``len(queue)``: none), which slots got one, the queue's next position, and the
    entries clipped into range (where to gather the new rays from)."""
    n = queue.shape[0]
    i32 = jnp.int32
    new = next_ + prefix_count(free) - 1
    gets = free & (new < queued)
    ids = jnp.where(free, jnp.where(gets, queue[jnp.clip(new, 0, n - 1)], n), current)
    nxt = jnp.minimum(next_ + jnp.sum(free.astype(i32)), queued)
    return ids, gets, nxt, jnp.clip(ids, 0, n - 1)


def _fetch(rays: Rays, src, gets, old: Rays) -> Rays:
    """The slots' rays, those of the slots that ``gets`` a new one read from ``rays[src]``."""
    return Rays(*(jnp.where(gets, c[src], o) for c, o in zip(rays, old, strict=True)))


def _enter_root(ray: Rays, root_box):
    """The rays' reciprocal directions and their interval (lo, hi) in the root box."""
    d = (ray.dx, ray.dy, ray.dz)
    inv = tuple(_inv(c) for c in d)
    lo, hi = _clip_box(root_box, (ray.ox, ray.oy, ray.oz), d, inv, ray.tmin, ray.tmax)
    return inv, lo, hi


def _reset_counters(stats: Counters | None, gets, zero) -> Counters | None:
    """The counters with the slots that ``gets`` a new ray (or packet) set to ``zero``."""
    return None if stats is None else Counters(*(jnp.where(gets, zero, c) for c in stats))


def _idle(idle, slots, counters: bool):
    """``idle`` plus the slots without work this step (``slots.done``), when counted."""
    return idle + jnp.sum(slots.done.astype(jnp.int32)) if counters else idle


def _refill_every(period: int, load, step):
    """The outer loop's body: ``load`` (refill the free slots), then ``period`` steps."""

    def body(loop):
        return lax.fori_loop(0, period, lambda _, inner: step(inner), load(loop))

    return body


def _select_axis(ax, x, y, z):
    return jnp.where(ax == 0, x, jnp.where(ax == 1, y, z))
