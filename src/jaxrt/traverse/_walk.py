"""How rays one by one move through the tree's nodes: :func:`locate`, the leaf that holds a
point (where rays from it start); the points that decide a ray's side at a split
(:func:`_side_points`); the walk down an interior node's packed row (:func:`_treelet`); and a
leaf's exit, where the ray leaves its box and the rope of that face (:func:`_leave`).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax import lax

from ..tree import LEAF, TREELET_LEVELS, FrozenTree
from ._common import _REL, _select_axis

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
