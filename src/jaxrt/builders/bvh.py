"""Bounding volume hierarchies with the binned surface area heuristic, built one level at a
time in NumPy (Wald, "On fast construction of SAH-based bounding volume hierarchies", 2007).

Every node of a level is split at once: the primitives' centres are binned along each axis
of the node's centre bounds, each bin's count and bounds are gathered with one ``ufunc.at``
per bound, prefix and suffix sweeps over the bins give the cost of every split between two
bins, and each node takes its cheapest one, or becomes a leaf where splitting costs more
than testing its primitives. Each primitive is listed in exactly one leaf; a node's box is
the bounds of its own primitives, so the children's boxes may overlap.

The top of a large hierarchy is planned on one even sample of the primitives instead: a
top level bins each node's part of the sample and only sends every primitive to its side;
the primitives are sorted into the nodes below the top once, and the top's boxes are made
from their children's at the end.

The result is a :class:`~jaxrt.tree.TreeArrays` with ``bvh=True``: ``axis`` is the axis an
interior node was split on (``LEAF`` for leaves), ``split`` is unused (0), ``child`` and
``count`` are as for split trees (children next to each other, a leaf's first entry in
``leaf_prims`` and its count), and ``boxes`` holds every node's box.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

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

#: The top of the hierarchy, down to nodes of about this many primitives, is planned on one
#: even sample of the primitives (:data:`SAMPLE` for each node it plans): a top level only
#: sends each primitive to its side, and the working set is sorted into the nodes below the
#: top once, instead of being moved on, and its nodes' bounds found, level by level.
TOP_UNTIL = 512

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
        # The working set: the primitives' ids and their (3, n) float32 bounds and centres,
        # rows of one (9, n) array (moved on with one gather), in one of two buffers.
        self.buffer, self.spare = np.empty(9 * n, np.float32), np.empty(9 * n, np.float32)
        self.work = np.concatenate([lo, hi, lo / 2 + hi / 2], out=self._view(self.buffer, n))
        self.ids = np.arange(n, dtype=np.int64)

    @staticmethod
    def _view(buffer, n: int):
        return buffer[: 9 * n].reshape(9, n)

    @property
    def centre(self):
        return self.work[6:9]

    def run(self):
        top = self._top()
        n_top, n_front = top.axis.size, top.frontier.size
        axis, child, count, boxes = [], [], [], []
        # Below the top, level by level from its frontier nodes (numbered 0.. here, their
        # children after them): ranges [start, end) of ``order``; the working set holds
        # their primitives in the same order.
        end = np.cumsum(top.size)
        start = end - top.size
        depth = top.depth[top.frontier]
        base = 0
        while start.size:
            node_box, split_axis, left_size = self._level(start, end, depth)
            inner = left_size >= 0
            # Number the children of the interior nodes after this level, in pairs.
            first_child = base + start.size + 2 * (np.cumsum(inner) - inner)
            axis.append(np.where(inner, split_axis, LEAF))
            child.append(np.where(inner, first_child - n_front + n_top, start))
            count.append(np.where(inner, 0, end - start))
            boxes.append(node_box)
            base += start.size
            s, m, e = start[inner], start[inner] + left_size[inner], end[inner]
            start = np.stack([s, m], axis=1).reshape(-1)
            end = np.stack([m, e], axis=1).reshape(-1)
            depth = np.repeat(depth[inner] + 1, 2)
        # The top's nodes first, then those below it; a frontier node's entries are those of
        # its node on the first level below the top.
        below = [np.concatenate(a) for a in (axis, child, count, boxes)]
        top_rows = (
            top.axis,
            top.child,
            np.zeros(n_top, np.int64),
            np.zeros((n_top, 6), np.float32),
        )
        axis, child, count, boxes = (
            np.concatenate([t, b[n_front:]]) for t, b in zip(top_rows, below, strict=True)
        )
        for a, b in zip((axis, child, count, boxes), below, strict=True):
            a[top.frontier] = b[:n_front]
        # A top node's box: its children's (the deepest top nodes first).
        for d in range(int(top.depth.max()), -1, -1):
            nodes = np.flatnonzero((top.depth == d) & (top.axis != LEAF))
            pair = boxes[top.child[nodes, None] + np.arange(2)]
            boxes[nodes] = np.concatenate([pair[:, :, :3].min(1), pair[:, :, 3:].max(1)], 1)
        return (
            axis.astype(np.int32),
            child.astype(np.int32),
            count.astype(np.int32),
            boxes.astype(np.float32, copy=False),
            self.order.astype(np.int32),
        )

    def _top(self) -> _Top:
        """Split the top of the hierarchy (:data:`TOP_UNTIL`) from an even sample of the
        primitives, each node from an even :data:`SAMPLE` of its part of it; sort the working
        set into the frontier nodes. A node is split at the top where it holds more than
        ``max_leaf`` primitives and :data:`SAMPLE` of the sample, and the split its sample
        finds leaves primitives on both sides; otherwise it is a frontier node (as are the
        nodes of the top's last level), split further below the top."""
        n = self.ids.size
        levels = int(min(np.log2(max(n / TOP_UNTIL, 1)), self.max_depth, 13))
        m = min(SAMPLE << levels, n)
        sample = np.take(self.work, np.arange(m) * n // m, axis=1)
        s_node = np.zeros(m, np.int64)  # each sampled primitive's top node
        node = np.zeros(n, np.int64)  # each primitive's top node
        # Per top node: axis (LEAF for a frontier node), first child, depth.
        axis, child, depth = np.array([LEAF]), np.array([-1]), np.array([0])
        active, size = np.array([0]), np.array([n])  # the last level's nodes, their sizes
        for d in range(levels):
            k = active.size
            # The active nodes' samples, node after node (k: a sample of no active node);
            # each node's even SAMPLE of them.
            local_of = np.full(axis.size, k, np.int64)
            local_of[active] = np.arange(k)
            s_local = local_of[s_node]
            order = np.argsort(s_local.astype(np.int16), kind="stable")  # (a radix sort)
            sample, s_node, s_local = sample[:, order], s_node[order], s_local[order]
            s_count = np.bincount(s_local, minlength=k + 1)[:k]
            planned = np.flatnonzero((size > self.max_leaf) & (s_count >= SAMPLE))
            if not planned.size:
                break
            plan = self._plan_top(sample, planned, np.cumsum(s_count) - s_count, s_count, k)
            # Each primitive's side where its node is split; split where both sides hold some.
            p_local = local_of[node]
            right = ~plan.goes_left(self.centre, p_local)
            sides = np.bincount(2 * p_local + right, minlength=2 * k + 2)[: 2 * k].reshape(k, 2)
            inner = np.isfinite(plan.cost[:k]) & (sides > 0).all(1)
            if not inner.any():
                break
            # Number the children in pairs after the top's nodes so far.
            first = axis.size + 2 * (np.cumsum(inner) - inner)
            axis[active[inner]], child[active[inner]] = plan.axis[:k][inner], first[inner]
            children = 2 * int(inner.sum())
            axis = np.append(axis, np.full(children, LEAF))
            child = np.append(child, np.full(children, -1))
            depth = np.append(depth, np.full(children, d + 1))
            # Each primitive (and sampled one) of a split node to its child.
            to, go = np.append(first, -1), np.append(inner, False)
            node = np.where(go[p_local], to[p_local] + right, node)
            s_right = ~plan.goes_left(sample[6:9], s_local)
            s_node = np.where(go[s_local], to[s_local] + s_right, s_node)
            active = np.stack([first[inner], first[inner] + 1], 1).reshape(-1)
            size = sides[inner].reshape(-1)
        frontier = np.flatnonzero(axis == LEAF)
        if frontier.size > 1:
            # The working set, frontier node after frontier node.
            rank = np.zeros(axis.size, np.int16)
            rank[frontier] = np.arange(frontier.size)
            of = rank[node]  # each primitive's frontier node
            self._keep(np.argsort(of, kind="stable"))
            size = np.bincount(of, minlength=frontier.size)
        else:
            size = np.array([n])
        return _Top(axis, child, depth, frontier, size)

    def _plan_top(self, sample, planned, first, count, k_nodes: int) -> _Plan:
        """The splits of a top level's ``planned`` nodes (of ``k_nodes``, and one more for the
        primitives of none), each binned from an even :data:`SAMPLE` of its ``count`` sampled
        primitives from ``first`` on in ``sample``."""
        local, where = _even_sample(first[planned], count[planned])
        rows = sample[:, where]
        sizes = np.full(planned.size, SAMPLE)
        box, c_lo, c_hi = _bounds(rows, local, SAMPLE * np.arange(planned.size), sizes)
        got = self._best_splits(self.bins, local, rows, None, c_lo, c_hi, box, True)
        cost, split_axis, cut, low, scale = got
        plan = _Plan(k_nodes + 1)
        plan.set(planned, cost, split_axis, _plane(low, cut, scale))
        return plan

    def _level(self, start, end, depth):
        """Split a level's nodes (their primitives: the working set, node after node):
        returns their boxes (K, 6), the axis each is divided on and its left child's size
        (-1 for a leaf), with the working set moved on to the next level."""
        k_nodes = start.size
        size = end - start
        offsets = np.cumsum(size) - size
        seg = np.repeat(np.arange(k_nodes), size)  # each working primitive's node
        box, c_lo, c_hi = _bounds(self.work, seg, offsets, size)
        may_split = (size > 1) & (depth < self.max_depth)
        left_size = np.full(k_nodes, -1, np.int64)
        plan = self._plan(may_split, size, offsets, seg, box, c_lo, c_hi)
        goes_left = plan.goes_left(self.centre, seg)
        cost = plan.cost
        leaf_cost = self.cost.leaf(size)
        split = may_split & np.isfinite(cost) & ((cost < leaf_cost) | (size > self.max_leaf))
        split_axis = plan.axis
        # (A sampled node's split divides its sample, and so all of its primitives.)
        n_left = _per_node(goes_left & split[seg], offsets, size)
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
        moving = divided[seg]
        # The leaves' primitives are done: into their ranges of ``order``.
        done = ~moving
        self.order[start[seg[done]] + rank[done]] = self.ids[done]
        # The others keep their nodes' order, so a divided node's entries start in ``moved``
        # where its kept size sums up to: its left ones go there in their order, its right
        # ones after all of its left ones.
        # (32-bit indices: the working set holds fewer than 2^31 primitives.)
        moved = np.flatnonzero(moving).astype(np.int32)
        m_left = goes_left[moved]
        kept = size[divided]
        first = np.cumsum(kept) - kept
        before = np.cumsum(m_left, dtype=np.int32)  # left ones up to this entry, any node
        n_left = np.zeros(size.size, np.int64)
        n_left[divided] = before[first + kept - 1]
        before -= m_left
        at_first = before[first]
        n_left[divided] -= at_first
        left = before + np.repeat((first - at_first).astype(np.int32), kept)
        right = np.arange(moved.size, dtype=np.int32) - before
        right += np.repeat((n_left[divided] + at_first).astype(np.int32), kept)
        where = np.empty(moved.size, np.int32)
        where[np.where(m_left, left, right)] = moved
        self._keep(where)
        return n_left

    def _keep(self, where):
        """The working set's primitives ``where`` (int indices), in that order."""
        self.ids = self.ids[where]
        # (Into the other of two buffers: a fresh array each level costs its page faults.)
        self.spare, buffer = self.buffer, self.spare
        # (``mode="clip"``: with the default, ``take`` fills a temporary and copies it to out.)
        out = self._view(buffer, where.size)
        self.work = np.take(self.work, where, axis=1, out=out, mode="clip")
        self.buffer = buffer

    def _plan(self, may_split, size, offsets, seg, box, c_lo, c_hi) -> _Plan:
        """Each node's cheapest split (:class:`_Plan`), its groups costed on two threads."""
        k_nodes = size.size
        plan = _Plan(k_nodes)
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
        # The unsampled groups' primitives, group after group (each in the level's order).
        group_of = np.full(k_nodes, len(groups), np.int16)
        for g, (_, few, _, nodes) in enumerate(groups):
            if not few:
                group_of[nodes] = g
        member = group_of[seg]
        in_group = np.argsort(member, kind="stable")  # (16 bits: a radix sort)
        group_size = np.bincount(member, minlength=len(groups) + 1)
        group_end = np.cumsum(group_size)

        def best(g):
            b, few, all_axes, nodes = groups[g]
            if few:
                local, where = _even_sample(offsets[nodes], size[nodes])
                weight = (size[nodes] / SAMPLE).astype(np.float32)
            else:
                where = in_group[group_end[g] - group_size[g] : group_end[g]]
                position = np.zeros(k_nodes, np.int64)
                position[nodes] = np.arange(nodes.size)  # the group's nodes, 0..len - 1
                local = position[seg[where]]
                weight = None
            rows = np.take(self.work, where, axis=1, mode="clip")
            cost, axis, cut, low, scale = self._best_splits(
                b, local, rows, weight, c_lo[:, nodes], c_hi[:, nodes], box[nodes], all_axes
            )
            return cost, axis, _plane(low, cut, scale)

        # (NumPy leaves the GIL in most of the sweeps: the groups run on two threads.)
        for (_, _, _, nodes), got in zip(
            groups, self.pool.map(best, range(len(groups))), strict=True
        ):
            plan.set(nodes, *got)
        return plan

    def _best_splits(self, b, seg, rows, weight, c_lo, c_hi, box, every_axis):
        """The cheapest split of each of K nodes between two of ``b`` bins on one of the
        three axes (``every_axis``; else on the axis of its largest centre extent), from the
        primitives whose rows of the working set are ``rows`` (``seg``: their nodes, 0..K -
        1; ``weight``: None, or per node the primitives each of them stands for): per node its
        cost (+inf where no boundary divides them), axis, last bin on the left, and the bins'
        origin and scale on the axis."""
        k_nodes = c_lo.shape[1]
        nodes = np.arange(k_nodes)
        ext = c_hi - c_lo
        if every_axis:
            axes = np.broadcast_to(np.arange(3)[:, None], (3, k_nodes))
            c = rows[6:9]
        else:
            axes = np.argmax(ext, axis=0)[None]
            c = rows[6 + axes[0, seg], np.arange(seg.size)][None]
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
            lo_d, hi_d = rows[d], rows[3 + d]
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


def _bounds(work, seg, offsets, size):
    """Each node's box (K, 6) and the bounds of its primitives' centres (3, K) each, from
    the rows ``work`` of its primitives (node after node; ``seg``: their nodes); zeros for an
    empty node."""
    k_nodes = size.size
    nonempty = size > 0
    if seg.size < 8 * k_nodes:
        # Many small nodes: one ``ufunc.at`` a row (reduceat pays per node, 4x slower
        # where nodes hold two or three primitives).
        low = np.full((6, k_nodes), np.inf, np.float32)  # lower bounds, centres' minima
        high = np.full((6, k_nodes), -np.inf, np.float32)  # upper bounds, centres' maxima
        for row, (a, b) in enumerate(zip((0, 1, 2, 6, 7, 8), (3, 4, 5, 6, 7, 8), strict=True)):
            np.minimum.at(low[row], seg, work[a])
            np.maximum.at(high[row], seg, work[b])
        low[:, ~nonempty] = high[:, ~nonempty] = 0
    else:
        low, high = np.zeros((6, k_nodes), np.float32), np.zeros((6, k_nodes), np.float32)
        at = offsets[nonempty]
        low[:3, nonempty] = np.minimum.reduceat(work[0:3], at, axis=1)
        low[3:, nonempty] = np.minimum.reduceat(work[6:9], at, axis=1)
        high[:3, nonempty] = np.maximum.reduceat(work[3:6], at, axis=1)
        high[3:, nonempty] = np.maximum.reduceat(work[6:9], at, axis=1)
    box = np.concatenate([low[:3], high[:3]]).T
    return box, low[3:], high[3:]


def _even_sample(first, count):
    """:data:`SAMPLE` evenly spaced entries of each range [first, first + count): the
    ranges' numbers (0..K - 1, each SAMPLE times) and the entries."""
    local = np.repeat(np.arange(first.size), SAMPLE)
    step = np.tile(np.arange(SAMPLE), first.size)
    return local, first[local] + step * count[local] // SAMPLE


def _plane(low, cut, scale):
    """The plane where the bin after ``cut`` starts (bins from ``low``, ``scale`` a unit)."""
    return low + (cut + 1) / np.where(scale > 0, scale, np.inf)


def _per_node(flags, offsets, size):
    """How many of each node's primitives (node after node) have ``flags`` set."""
    total = np.concatenate([[0], np.cumsum(flags)])
    return total[offsets + size] - total[offsets]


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


class _Top(NamedTuple):
    """The top of a hierarchy, its nodes in levels (the root first, children in pairs): per
    node its split axis (``LEAF`` for a frontier node, split below the top), first child
    (-1 for a frontier node) and depth; the frontier nodes in order, and their sizes (the
    working set holds their primitives, node after node)."""

    axis: np.ndarray
    child: np.ndarray
    depth: np.ndarray
    frontier: np.ndarray
    size: np.ndarray


class _Plan:
    """Each node's chosen split on a level: its cost, axis and plane (a primitive whose
    centre lies below the plane goes to the left child)."""

    def __init__(self, k_nodes: int):
        self.cost = np.full(k_nodes, np.inf)
        self.axis = np.zeros(k_nodes, np.int64)
        self.plane = np.zeros(k_nodes, np.float32)

    def set(self, nodes, cost, axis, plane):
        self.cost[nodes], self.axis[nodes], self.plane[nodes] = cost, axis, plane

    def goes_left(self, centre, seg):
        """Whether each working primitive (``seg``: its node) lies on its node's left side.
        (For a binned node: its bin at most the cut, up to a rounding; a node that one side
        would leave empty is halved instead, see :meth:`_Build._level`.)"""
        n = seg.size
        flat = np.take(centre.reshape(-1), self.axis[seg] * n + np.arange(n))
        return flat < np.take(self.plane, seg)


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
