"""The per-ray loop's lanes and their step: rays one by one (W = 1), each lane walking its
own ray along the leaves' ropes, with no stack.

Each iteration every lane takes the same named steps, each on the state the previous
iteration left: :func:`_leave_leaf` (a leaf whose primitives are all tested, for its exit
node; or the ray's end), :func:`_visit` (down an interior node's packed rows, or into a leaf;
a lane still testing its leaf walks its exit node down ahead instead) and :func:`_test_leaf`
(the leaf's next primitives). The loop around the steps is :mod:`._single`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..primitives import hit_row, row_columns
from ..tree import LEAF, FrozenTree
from ._common import _REL, Counters, Rays, _bit, _idle
from ._walk import _leave, _side_points, _treelet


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
    writes one output fewer (which made the loop faster)."""
    return -2 - exit_node


#: Primitives of a leaf a ray one by one tests per iteration where the tree keeps their rows
#: in leaf order (a tree of one kind: the second row lies beside the first), else 1 (rows
#: by id: two more gathers a test). Once the walk down took three levels a row, the tree's
#: camera rays spent most iterations testing, and two a step took a quarter of them off. Two
#: a step by id on the sphereflake took fewer iterations but was no faster; with its spheres'
#: rows in leaf order too, its frames were faster.
LEAF_ROW_TESTS = 2


class _SingleLoop(NamedTuple):
    """The per-ray while loop's carry."""

    lanes: _Lanes
    next: jax.Array
    idle: jax.Array
    out: jax.Array  # (P, words) int32: a result row per ray, see _single_outputs


class _Single(NamedTuple):
    """What every step of one call's per-ray loop reads: the call's arguments and settings,
    and the values computed once before the loop."""

    tree: FrozenTree
    rows: jax.Array
    rays: Rays  # (P,) per field
    any_hit: object  # a Python bool, or a boolean scalar array (chosen at run time)
    triangles: bool
    spheres: bool
    counters: bool
    first: jax.Array  # (P,) the node each ray starts at
    queue: jax.Array  # the rays with work, in order (see _queue)
    queued: jax.Array  # how many
    root_box: jax.Array  # (6,)
    once: Callable  # see _once
    bits: Callable


class _Moves(NamedTuple):
    """What :func:`_leave_leaf` decided for each lane (S,)."""

    active: jax.Array  # the lane holds a ray that was not finished before this step
    finished: jax.Array  # the ray ends this step
    at_node: jax.Array  # the lane visits a node to go down (or enter a leaf) this step
    ahead: jax.Array  # the lane tests its leaf and walks its exit node down ahead


class _Visited(NamedTuple):
    """What :func:`_visit` did in each lane (S,), for the counters."""

    walking: jax.Array  # went down nodes (at_node or ahead)
    levels: jax.Array  # interior nodes gone down, first row
    more: jax.Array  # and second row
    entering: jax.Array  # entered a leaf
    passed: jax.Array  # passed through an empty leaf walking ahead


def _leave_leaf(k: _Single, s: _Lanes):
    """Leave a leaf whose primitives are all tested, for its exit node. The ray ends where
    that is the scene's boundary, or where the next cell starts beyond its best hit (and so
    does the rest of a leaf whose cell starts there). Returns the lanes moved and the
    step's :class:`_Moves`."""
    active = ~s.done
    cap = s.best + _REL * jnp.abs(s.best)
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
    word = k.bits(finished, following, at_node, ahead)
    finished, following = _bit(word, 0), _bit(word, 1)
    at_node, ahead = _bit(word, 2), _bit(word, 3)
    node = k.once(jnp.where(following | ahead, exit_node, s.node), k.tree.nodes.shape[0])
    t_in = jnp.where(following, s.t_out, s.t_in)
    return s._replace(node=node, t_in=t_in), _Moves(active, finished, at_node, ahead)


def _visit(k: _Single, s: _Lanes, m: _Moves):
    """Visit the node: at an interior node go down its row's three levels towards the leaf
    the ray is in, then read the row of the node got to: go down three levels more, or enter
    the leaf and find where the ray leaves it. A lane testing a leaf walks its exit node down
    instead, towards the leaf where the ray goes on (at the leaf's exit t), with the same
    gathers. Returns the lanes moved and what they did (:class:`_Visited`)."""
    tree, once, bits, node, ahead = k.tree, k.once, k.bits, s.node, m.ahead
    o, d = (s.ray.ox, s.ray.oy, s.ray.oz), (s.ray.dx, s.ray.dy, s.ray.dz)
    num_nodes = tree.nodes.shape[0]
    walking = m.at_node | ahead
    t_at = jnp.where(ahead, s.t_out, s.t_in)
    # (The ray's point at that t, once for both rows.)
    q = tuple(once(c) for c in _side_points(o, d, t_at))
    down, levels = _treelet(tree.nodes[jnp.clip(node, 0)], node, q)
    node = once(jnp.where(walking, down, node), num_nodes)
    row = tree.nodes[jnp.clip(node, 0)]
    down, more = _treelet(row, node, q)
    inner = row[:, 0] != LEAF
    t_exit, rope = _leave(row, o, d, s.inv)
    count = row[:, 3]
    # An empty leaf met walking ahead is passed through: its rope becomes the exit node
    # and its exit the point where the ray goes on.
    word = bits(walking & inner, m.at_node & ~inner, ahead & ~inner & (count == 0))
    interior, entering, passed = _bit(word, 0), _bit(word, 1), _bit(word, 2)
    node = jnp.where(interior, down, jnp.where(entering | passed, rope, node))
    node = jnp.where(ahead | entering, _in_leaf(node), node)
    cur = once(jnp.where(entering, row[:, 2], s.cur), tree.leaf_prims.shape[0])
    end = jnp.where(entering, row[:, 2] + count, s.end)
    t_out = jnp.where(entering | passed, jnp.maximum(t_exit, t_at), s.t_out)
    moved = s._replace(node=node, cur=cur, end=end, t_out=t_out)
    return moved, _Visited(walking, levels, more, entering, passed)


def _test_leaf(k: _Single, s: _Lanes, m: _Moves):
    """Test the current leaf's next primitives: their rows, and their ids, from the tree's
    rows in leaf order where it keeps them (a tree of one kind: two a step, see
    :data:`LEAF_ROW_TESTS`), else one by id from the table. Returns the lanes moved and how
    many primitives each tested."""
    tree, ray, cur, end, i32 = k.tree, s.ray, s.cur, s.end, jnp.int32
    o, d = (ray.ox, ray.oy, ray.oz), (ray.dx, ray.dy, ray.dz)
    tri, sph = k.triangles, k.spheres
    n_refs = tree.leaf_prims.shape[0]
    testing = m.active & ~m.finished & (cur < end)
    by_leaf = tree.leaf_rows.size > 0
    best, prim, tested = s.best, s.prim, 0
    for j in range(LEAF_ROW_TESTS if by_leaf else 1):
        ref = jnp.clip(cur + j, 0, n_refs - 1)
        if by_leaf:
            got = tree.leaf_rows[ref]
            pid, prow = lax.bitcast_convert_type(got[:, -1], i32), got[:, :-1]
        else:
            pid = tree.leaf_prims[ref]
            prow = k.rows[pid]
        cols = row_columns(prow, triangles=tri, spheres=sph)
        th, _, _ = hit_row(cols, *o, *d, ray.tmin, best, triangles=tri, spheres=sph)
        if k.spheres or by_leaf:
            # Read by the new best and by the flag word: XLA-CPU would test twice (the
            # sphereflake's compiled step 377 -> 340 ops, its frame 0.96-0.97x). A gather
            # that one fusion alone reads is fused into it, each column read then a gather
            # of its own: with rows by id a triangle test computed once lost so (the tree's
            # frame 1.02-1.03x); the leaf rows' id column is read apart, so their gather
            # stays whole (the tree's shadow passes 0.93-0.955x).
            th = k.once(th)
        now = testing & (cur + j < end)
        better = _bit(k.bits(now & (th < best)), 0)
        best = jnp.where(better, th, best)
        prim = jnp.where(better, pid, prim)
        tested = tested + now.astype(i32)
    cur = jnp.where(testing, cur + tested, cur)
    return s._replace(best=best, prim=prim, cur=cur), tested


def _step(k: _Single, loop: _SingleLoop) -> _SingleLoop:
    """One iteration of every lane: leave a tested leaf, visit a node, test primitives."""
    s = loop.lanes
    moved, m = _leave_leaf(k, s)
    moved, v = _visit(k, moved, m)
    moved, tested = _test_leaf(k, moved, m)
    ends = m.finished
    if k.any_hit is not False:
        ends = ends | (m.active & (moved.prim >= 0) & k.any_hit)
    node = jnp.where(ends, _DONE, moved.node)
    # Statistics.
    i = lambda x: x.astype(jnp.int32)  # noqa: E731
    live = m.active & ~m.finished
    c = s.stats
    if k.counters:
        c = Counters(
            interior=c.interior + jnp.where(v.walking, v.levels + v.more, 0),
            leaves=c.leaves + i(v.entering) + i(v.passed),
            tests=c.tests + tested,
            iterations=c.iterations + i(live),
        )
    lanes = moved._replace(node=node, stats=c)
    return loop._replace(lanes=lanes, idle=_idle(loop.idle, s, k.counters))
