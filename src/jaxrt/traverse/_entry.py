"""The traversal's entry points: :func:`trace` (jitted) and :func:`trace_rays` (inside jit),
which send packets of W > 1 rays to the packet loop (:mod:`._packets`) and rays one by one
(W = 1) to the per-ray loop (:mod:`._single`).
"""

from __future__ import annotations

import functools

import jax

from ..tree import FrozenTree
from ._bvh import _trace_bvh
from ._common import Rays, TraceResult
from ._packets import _trace_packets
from ._single import _trace_single


@functools.partial(
    jax.jit,
    static_argnames=(
        "any_hit",
        "slots",
        "stack",
        "refill",
        "triangles",
        "spheres",
        "counters",
        "bvh",
    ),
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
    bvh: bool = False,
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
        bvh: the tree is a bounding volume hierarchy (:func:`jaxrt.tree.freeze_bvh`): its
            loop (:mod:`._bvh`) serves every packet width; ``start`` is ignored.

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
        bvh=bvh,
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
    bvh: bool = False,
) -> TraceResult:
    """:func:`trace` inside a jitted function, with ``any_hit`` either a Python bool (the loop
    is specialised for it) or a boolean scalar array (one compiled loop serves closest-hit
    and shadow rays, chosen at run time)."""
    common = dict(slots=slots, refill=refill, triangles=triangles, spheres=spheres)
    common["counters"] = counters
    if rays.dx.shape[1] == 1 and not bvh:  # (rays one by one need no stack)
        return _trace_single(tree, rows, rays, any_hit, start=start, **common)
    loop = _trace_bvh if bvh else _trace_packets
    return loop(tree, rows, rays, any_hit, stack=stack, **common)
