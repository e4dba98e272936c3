"""Bounding volume hierarchies with the binned surface area heuristic, built one level at a
time in NumPy (Wald, "On fast construction of SAH-based bounding volume hierarchies", 2007).

Every node of a level is split at once: the primitives' centres are binned along each axis
of the node's centre bounds, each bin's count and bounds are gathered with one ``ufunc.at``
per bound, prefix and suffix sweeps over the bins give the cost of every split between two
bins, and each node takes its cheapest one, or becomes a leaf where splitting costs more
than testing its primitives. Each primitive is listed in exactly one leaf; a node's box is
the bounds of its own primitives, so the children's boxes may overlap.

The result is a :class:`~jaxrt.tree.TreeArrays` with ``bvh=True``: ``axis`` is the axis an
interior node was split on (``LEAF`` for leaves), ``split`` is unused (0), ``child`` and
``count`` are as for split trees (children next to each other, a leaf's first entry in
``leaf_prims`` and its count), and ``boxes`` holds every node's box.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..tree import LEAF, TreeArrays
from ._level import SahCost, check_kwargs
from .protocol import bvh_tree

__all__ = ["build_bvh", "BVH_DEFAULTS"]

#: Nodes of at least this many primitives are binned along all three axes; smaller ones
#: along the axis of their largest centre extent only.
EVERY_AXIS_FROM = 16

#: A node of more primitives than this bins an even sample of this many of them (the split
#: is then costed from the sample; its primitives are all sent to their side).
SAMPLE = 256

#: Defaults of :func:`build_bvh`.
#:
#: * ``bins=16``: bins per axis along a node's centre bounds (Wald 2007 uses 8 to 32; more
#:   bins find slightly cheaper splits for a slower build).
#: * ``max_leaf=8``: a node of more primitives is split even where the SAH would keep it a
#:   leaf (at the cheapest split; at the median of its primitives where all their centres
#:   fall in one bin, e.g. coincident primitives).
#: * ``max_depth=64``: a node at this depth is a leaf whatever it holds.
#: * ``traversal_cost`` / ``intersection_cost``: C_T and C_I of the SAH, the same constants as
#:   the kd-tree's, so that the trees' SAH costs compare.
BVH_DEFAULTS = dict(
    bins=16,
    max_leaf=8,
    max_depth=64,
    traversal_cost=15.0,
    intersection_cost=20.0,
)


def build_bvh(scene, **kwargs) -> TreeArrays:
    """Build a binned-SAH bounding volume hierarchy for ``scene``.

    Keyword arguments (defaults in :data:`BVH_DEFAULTS`):
        bins: bins per axis (2 to 256).
        max_leaf: the largest leaf the build keeps where a split exists (>= 1).
        max_depth: deepest allowed leaf depth (root = 0; 1 to 128).
        traversal_cost, intersection_cost: C_T and C_I of the SAH.

    Returns:
        The :class:`~jaxrt.tree.TreeArrays` (``bvh=True``, ``stats.kind == "bvh"``).

    Raises:
        TypeError: for an unknown keyword.
        ValueError: for a parameter out of its range.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> bvh = build_bvh(scene)
        >>> bvh.bvh, int(bvh.leaf_prims.size)
        (True, 2)
    """
    t0 = time.perf_counter()
    params = check_kwargs("build_bvh", kwargs, BVH_DEFAULTS)
    cost = SahCost(params["traversal_cost"], params["intersection_cost"])
    for name, low, high in (("bins", 2, 256), ("max_leaf", 1, 1 << 20), ("max_depth", 1, 128)):
        value = params[name]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {value!r}")
        if not low <= value <= high:
            raise ValueError(f"{name} must lie in {low}..{high}, got {value}")
    lo, hi = scene.primitive_bounds()
    # Boxes in float32, rounded outwards so that each holds its primitive.
    lo = np.nextafter(lo.astype(np.float32), np.float32(-np.inf))
    hi = np.nextafter(hi.astype(np.float32), np.float32(np.inf))
    with ThreadPoolExecutor(2, thread_name_prefix="jaxrt-bvh") as pool:
        tree = _Build(lo, hi, params, cost, pool).run()
    return _finish(tree, params, cost, scene.num_primitives, time.perf_counter() - t0)


class _Build:
    """The level-at-a-time build. The primitives still in nodes to split (the *working set*)
    are kept node after node in arrays of their own (ids, bounds, centres: float32), which
    each level partitions into the children's order and rids of those that reached a leaf;
    a leaf's primitives are written to ``order`` at its range, its entries of ``leaf_prims``."""

    def __init__(self, lo, hi, params, cost: SahCost, pool):
        n = lo.shape[1]
        self.pool = pool
        self.bins = params["bins"]
        self.max_leaf = params["max_leaf"]
        self.max_depth = params["max_depth"]
        self.cost = cost
        self.order = np.zeros(n, np.int64)
        # The working set: (3, n) float32 bounds and centres, and the primitives' ids.
        self.lo, self.hi = lo, hi
        self.centre = lo / 2 + hi / 2
        self.ids = np.arange(n, dtype=np.int64)

    def run(self):
        n = self.ids.size
        axis, child, count, boxes = [], [], [], []
        # The level's nodes: ranges [start, end) of ``order``; the working set holds their
        # primitives in the same order.
        start, end = np.array([0], np.int64), np.array([n], np.int64)
        base, depth = 0, 0
        while start.size:
            node_box, split_axis, left_size = self._level(start, end, depth)
            inner = left_size >= 0
            # Number the children of the interior nodes after this level, in pairs.
            first_child = base + start.size + 2 * (np.cumsum(inner) - inner)
            axis.append(np.where(inner, split_axis, LEAF))
            child.append(np.where(inner, first_child, start))
            count.append(np.where(inner, 0, end - start))
            boxes.append(node_box)
            base += start.size
            s, m, e = start[inner], start[inner] + left_size[inner], end[inner]
            start = np.stack([s, m], axis=1).reshape(-1)
            end = np.stack([m, e], axis=1).reshape(-1)
            depth += 1
        return (
            np.concatenate(axis).astype(np.int32),
            np.concatenate(child).astype(np.int32),
            np.concatenate(count).astype(np.int32),
            np.concatenate(boxes).astype(np.float32),
            self.order.astype(np.int32),
        )

    def _level(self, start, end, depth):
        """Split a level's nodes (their primitives: the working set, node after node):
        returns their boxes (K, 6), the axis each is divided on and its left child's size
        (-1 for a leaf), with the working set moved on to the next level."""
        k_nodes = start.size
        size = end - start
        offsets = np.cumsum(size) - size
        seg = np.repeat(np.arange(k_nodes), size)  # each working primitive's node
        box = np.zeros((k_nodes, 6), np.float32)
        c_lo = np.zeros((3, k_nodes), np.float32)
        c_hi = np.zeros((3, k_nodes), np.float32)
        nonempty = size > 0
        if seg.size:
            at = offsets[nonempty]
            box[nonempty, :3] = np.minimum.reduceat(self.lo, at, axis=1).T
            box[nonempty, 3:] = np.maximum.reduceat(self.hi, at, axis=1).T
            c_lo[:, nonempty] = np.minimum.reduceat(self.centre, at, axis=1)
            c_hi[:, nonempty] = np.maximum.reduceat(self.centre, at, axis=1)
        may_split = (size > 1) & (depth < self.max_depth)
        left_size = np.full(k_nodes, -1, np.int64)
        plan = self._plan(may_split, size, offsets, seg, box, c_lo, c_hi)
        goes_left = plan.goes_left(self.centre, seg)
        cost = plan.cost
        leaf_cost = self.cost.leaf(size)
        split = may_split & np.isfinite(cost) & ((cost < leaf_cost) | (size > self.max_leaf))
        split_axis = plan.axis
        # (A sampled node's split divides its sample, and so all of its primitives.)
        n_left = np.bincount(seg, weights=goes_left & split[seg], minlength=k_nodes)
        split &= (n_left > 0) & (n_left < size)
        # Nodes too big for a leaf that no bin boundary divides: halved in their order.
        halve = may_split & ~split & (size > self.max_leaf)
        rank = np.arange(seg.size) - offsets[seg]
        h = halve[seg]
        goes_left[h] = rank[h] < size[seg[h]] // 2
        divided = split | halve
        moving = divided[seg]
        goes_left &= moving
        n_left = self._move_on(start, size, seg, rank, divided, goes_left)
        left_size[divided] = n_left[divided]
        split_axis[halve] = np.argmax(box[halve, 3:] - box[halve, :3], axis=1)
        return box, split_axis, left_size

    def _move_on(self, start, size, seg, rank, divided, goes_left):
        """Write the primitives of the level's leaves to ``order`` and keep the others as the
        next level's working set, each divided node's left ones first (``goes_left``), each
        side in its order; returns each node's left count."""
        k_nodes = size.size
        moving = divided[seg]
        # The leaves' primitives are done: into their ranges of ``order``.
        done = ~moving
        self.order[start[seg[done]] + rank[done]] = self.ids[done]
        # The others, each node's left ones first, each side in its order.
        n_left = np.bincount(seg, weights=goes_left, minlength=k_nodes).astype(np.int64)
        moved = np.flatnonzero(moving)
        m_seg, m_left = seg[moved], goes_left[moved]
        kept = np.where(divided, size, 0)
        new_off = np.cumsum(kept) - kept
        before_l = np.cumsum(m_left) - m_left  # left ones before this one, any node
        before_r = np.cumsum(~m_left) - ~m_left
        first = np.searchsorted(m_seg, np.arange(k_nodes))[m_seg]  # its node's first entry
        dest = new_off[m_seg] + np.where(
            m_left, before_l - before_l[first], n_left[m_seg] + before_r - before_r[first]
        )
        where = np.empty(moved.size, np.int64)
        where[dest] = moved
        self.ids = self.ids[where]
        self.lo, self.hi, self.centre = (
            np.take(a, where, axis=1) for a in (self.lo, self.hi, self.centre)
        )
        return n_left

    def _plan(self, may_split, size, offsets, seg, box, c_lo, c_hi) -> _Plan:
        """Each node's cheapest split (:class:`_Plan`), its groups binned on two threads."""
        k_nodes = size.size
        plan = _Plan.none(k_nodes)
        # Nodes are binned in groups of alike size, each with at most as many bins as its
        # smallest node has primitives (a level of many small nodes sweeps few bins); a node
        # of more than SAMPLE primitives bins an even sample of SAMPLE of them.
        width = np.minimum(self.bins, 1 << np.floor(np.log2(np.maximum(size, 2))).astype(np.int64))
        width = np.where(may_split, width, 0)
        sampled = size > SAMPLE
        every = size >= EVERY_AXIS_FROM
        groups = []
        for b in np.unique(width[width > 0]):
            for few, all_axes in ((False, False), (False, True), (True, True)):
                nodes = np.flatnonzero((width == b) & (sampled == few) & (every == all_axes))
                # A large group in two halves, one per worker thread.
                cut = np.searchsorted(np.cumsum(size[nodes]), size[nodes].sum() / 2)
                halves = (nodes[:cut], nodes[cut:]) if size[nodes].sum() > 4096 else (nodes,)
                groups += [(int(b), few, all_axes, h) for h in halves if h.size]

        def best(group):
            b, few, all_axes, nodes = group
            if few:
                local = np.repeat(np.arange(nodes.size), SAMPLE)
                step = np.tile(np.arange(SAMPLE), nodes.size)
                where = offsets[nodes][local] + step * size[nodes][local] // SAMPLE
                weight = (size[nodes] / SAMPLE).astype(np.float32)
            else:
                member = np.zeros(k_nodes, bool)
                member[nodes] = True
                where = np.flatnonzero(member[seg])
                local = np.searchsorted(nodes, seg[where])  # the group's nodes, 0..len - 1
                weight = None
            return self._best_splits(
                b, local, where, weight, c_lo[:, nodes], c_hi[:, nodes], box[nodes],
                every_axis=all_axes,
            )  # fmt: skip

        # (NumPy leaves the GIL in most of the sweeps: the groups run on two threads.)
        for (b, _, _, nodes), got in zip(groups, self.pool.map(best, groups), strict=True):
            plan.set(nodes, b, *got)
        return plan

    def _best_splits(self, b, seg, where, weight, c_lo, c_hi, box, every_axis=True):
        """The cheapest split of each of K nodes between two of ``b`` bins on one of the
        three axes (``every_axis``; else on the axis of its largest centre extent), from the
        primitives ``where`` in the working set (``seg``: their nodes, 0..K - 1; ``weight``:
        None, or per node the primitives each of them stands for): per node its cost (+inf
        where no boundary divides them), axis, last bin on the left, and the bins' origin and
        scale on the axis."""
        k_nodes = c_lo.shape[1]
        nodes = np.arange(k_nodes)
        ext = c_hi - c_lo
        if every_axis:
            axes = np.broadcast_to(np.arange(3)[:, None], (3, k_nodes))
            c = self.centre[:, where]
        else:
            axes = np.argmax(ext, axis=0)[None]
            c = self.centre[axes[0, seg], where][None]
        n_axes = axes.shape[0]
        ext, low = np.take_along_axis(ext, axes, 0), np.take_along_axis(c_lo, axes, 0)
        scale = np.where(ext > 0, b / np.where(ext > 0, ext, 1), 0).astype(np.float32)
        bins = _bins(c, low[:, seg], scale[:, seg], b)
        # Per axis, bin and node (the node fastest): count and bounds.
        key = (np.arange(n_axes)[:, None] * b + bins) * k_nodes + seg
        cells = n_axes * b * k_nodes
        counts = np.bincount(key.reshape(-1), minlength=cells).reshape(n_axes, b, k_nodes)
        if weight is not None:
            counts = counts * weight
        lo = np.full((3, cells), np.inf, np.float32)
        hi = np.full((3, cells), -np.inf, np.float32)
        for d in range(3):
            lo_d, hi_d = self.lo[d, where], self.hi[d, where]
            for a in range(n_axes):
                np.minimum.at(lo[d], key[a], lo_d)
                np.maximum.at(hi[d], key[a], hi_d)
        lo, hi = lo.reshape(3, n_axes, b, k_nodes), hi.reshape(3, n_axes, b, k_nodes)
        # Sweeps: the left side holds bins 0..i, the right side bins i + 1.. (i < b - 1).
        n_l = _running(np.add, counts, 1)[:, :-1]
        n_r = n_l[:, -1:] + counts[:, -1:] - n_l
        a_l = _area(_running(np.minimum, lo, 2), _running(np.maximum, hi, 2))
        rev_lo, rev_hi = lo[:, :, ::-1], hi[:, :, ::-1]
        a_r = _area(_running(np.minimum, rev_lo, 2), _running(np.maximum, rev_hi, 2))
        area = _area(box[:, :3].T.astype(np.float64), box[:, 3:].T.astype(np.float64))
        inv = np.where(area > 0, 1.0 / np.where(area > 0, area, 1.0), 0.0).astype(np.float32)
        ci, ct = self.cost.intersection_cost, self.cost.traversal_cost
        cost = a_l[:, :-1] * n_l + a_r[:, ::-1][:, 1:] * n_r
        cost = ct + np.float32(ci) * cost * inv
        cost = np.where((n_l > 0) & (n_r > 0), cost, np.inf).reshape(n_axes * (b - 1), k_nodes)
        best = np.argmin(cost, axis=0)
        pick, cut = best // (b - 1), best % (b - 1)
        return cost[best, nodes], axes[pick, nodes], cut, low[pick, nodes], scale[pick, nodes]


def _running(op, a, axis: int):
    """``op.accumulate(a, axis)`` as one ``op`` per step along ``axis``, each over a whole
    slice: the bins' axis is short (<= 16) and not the last, where ``accumulate`` runs one
    element at a time (15x slower on a level's (3, 3, 16, 15,000) bounds)."""
    out = np.empty_like(a)
    first = (slice(None),) * axis
    out[(*first, 0)] = a[(*first, 0)]
    for i in range(1, a.shape[axis]):
        op(out[(*first, i - 1)], a[(*first, i)], out=out[(*first, i)])
    return out


def _bins(c, low, scale, b):
    """The bins (int64) of centres ``c`` whose bins start at ``low``, ``scale`` bins per unit
    (float32), of ``b`` bins: the same arithmetic where a node is binned and where its
    primitives are then sent to a side."""
    bins = ((c - low) * scale).astype(np.int64)
    return np.minimum(bins, b - 1, out=bins)


class _Plan:
    """Each node's chosen split on a level: cost, axis, the last bin on the left, and the
    bins' count, origin and scale on the axis."""

    def __init__(self, cost, axis, cut, width, low, scale):
        self.cost, self.axis, self.cut = cost, axis, cut
        self.width, self.low, self.scale = width, low, scale

    @classmethod
    def none(cls, k_nodes: int) -> _Plan:
        zero = np.zeros(k_nodes, np.int64)
        flat = np.zeros(k_nodes, np.float32)
        return cls(np.full(k_nodes, np.inf), zero, zero.copy(), zero + 2, flat, flat.copy())

    def set(self, nodes, b, cost, axis, cut, low, scale):
        self.cost[nodes], self.axis[nodes], self.cut[nodes] = cost, axis, cut
        self.width[nodes], self.low[nodes], self.scale[nodes] = b, low, scale

    def goes_left(self, centre, seg):
        """Whether each working primitive (``seg``: its node) lies on its node's left side:
        its bin at most the cut, i.e. its centre below the plane where the next bin starts
        (the same decision up to a rounding; a node that one side of it would leave empty is
        halved instead, see :meth:`_Build._level`)."""
        n = seg.size
        plane = self.low + (self.cut + 1) / np.where(self.scale > 0, self.scale, np.inf)
        flat = np.take(centre.reshape(-1), self.axis[seg] * n + np.arange(n))
        return flat < np.take(plane.astype(np.float32), seg)


def _area(lo, hi):
    """Surface areas of boxes (3, ...) (0 for an empty box, whose lo exceeds its hi)."""
    e = np.maximum(hi - lo, 0)
    return 2 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


def _finish(tree, params, cost: SahCost, primitives: int, seconds: float) -> TreeArrays:
    """The :class:`~jaxrt.tree.TreeArrays` of a built hierarchy, with its figures."""
    axis, child, count, boxes, order = tree
    if primitives == 0:
        boxes = np.zeros((1, 6), np.float32)
    fixed = {k: v for k, v in params.items() if k not in ("traversal_cost", "intersection_cost")}
    return bvh_tree(
        axis, child, count, order, boxes, kind="bvh", primitives=primitives, params=fixed,
        build_seconds=seconds, traversal_cost=cost.traversal_cost,
        intersection_cost=cost.intersection_cost,
    )  # fmt: skip
