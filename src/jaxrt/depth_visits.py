"""Where in a tree the rays' work goes: a reference walk that counts, per depth level, the
interior nodes each ray visits, the leaves it enters and the primitives it tests.

The traversal's own counters (:class:`jaxrt.traverse.Counters`) are totals per ray; they
cannot say at which depth the work was done, and that is what the SAH's prediction is made
of (:attr:`jaxrt.tree_profile.DepthLevel.sah_cost`, a sum of one term per level). So
:func:`visits_by_depth` walks the same rays through the same tree with the textbook
algorithms, one node per step and a stack per ray:

* a split tree front to back (Havran's TA_B^rec order): at an interior node the ray's
  interval is cut at the plane, the near child is visited first and the far one stacked
  where the ray reaches it; a closest-hit ray stops once its best hit lies inside the leaf's
  interval, an any-hit ray at its first hit;
* a bounding volume hierarchy near child first: the ray is clipped to both children's boxes,
  and a stacked child that starts beyond the best hit is skipped.

Every leaf's primitives are all tested. The walk is a diagnostic, a plain vectorised loop
in JAX (no packets, no persistent slots); its hits are returned so that a caller can check
them against :func:`jaxrt.intersect`, and its totals are close to, not equal to, the
traversal's counters (the per-ray rope loop walks ahead, the packet loop visits per packet).
A tree's primitives outside it (:data:`jaxrt.accel.OUTSIDE_MAX`) are tested first and counted
in ``outside_tests``.

Example:
    >>> import numpy as np, jaxrt
    >>> from jaxrt.depth_visits import visits_by_depth
    >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])
    >>> v = visits_by_depth(jaxrt.build(scene, "bvh"), [[0, 0, -5]], [[0, 0, 1]])
    >>> int(v.prim[0]), float(v.tests.sum())
    (0, 1.0)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .accel import Accel
from .errors import SceneError
from .primitives import hit_row, row_columns
from .tree import LEAF, node_boxes
from .tree_profile import node_depths

__all__ = ["DepthVisits", "visits_by_depth"]

#: A cell's interval and a box's entry are widened by this relative slack, so that rounding
#: can cost the walk an extra visit but never a hit (as in the traversal).
_REL = 4e-6

#: Rays walked per call of the compiled walk.
_BATCH = 4096


class DepthVisits(NamedTuple):
    """What :func:`visits_by_depth` counted: per depth level d (the root is 0), the mean per
    ray of interior nodes visited, leaves entered and primitive tests, (D,) float64 each;
    ``outside_tests``, the mean tests of primitives outside the tree; ``rays``; and the
    walk's hits, t (+inf on a miss) and prim (-1), (N,) each."""

    interior: np.ndarray
    leaves: np.ndarray
    tests: np.ndarray
    outside_tests: float
    rays: int
    t: np.ndarray
    prim: np.ndarray


class _Tree(NamedTuple):
    """The tree's arrays as the walk reads them (device arrays)."""

    axis: jax.Array
    split: jax.Array
    child: jax.Array
    count: jax.Array
    box: jax.Array  # (N, 6)
    depth: jax.Array
    leaf_prims: jax.Array
    rows: jax.Array
    outside: jax.Array


def visits_by_depth(
    accel: Accel, origins, directions, *, any_hit: bool = False, t_min=0.0, t_max=np.inf
) -> DepthVisits:
    """Walk rays through ``accel``'s tree and count the work per depth level (see the module).

    Arguments:
        accel: a tree of :func:`jaxrt.build` (not ``"none"``).
        origins, directions: (N, 3) rays in the scene's coordinates.
        any_hit: shadow rays: stop at the first hit inside (t_min, t_max).
        t_min, t_max: scalars or (N,) arrays.

    Returns:
        :class:`DepthVisits`.

    Raises:
        SceneError: for brute force (no tree) or rays of mismatched shapes.
    """
    if accel.arrays is None:
        raise SceneError("visits_by_depth needs a tree (accel 'none' has none)")
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    if o.shape != d.shape:
        raise SceneError(f"origins {o.shape} and directions {d.shape} differ in shape")
    n = o.shape[0]
    # In the tree's frame (as jaxrt.intersect puts them): t stays the caller's.
    o = ((o - accel.origin) / accel.scale).astype(np.float32)
    d = (d / accel.scale).astype(np.float32)
    lo = np.broadcast_to(np.asarray(t_min, np.float32), (n,))
    hi = np.broadcast_to(np.asarray(t_max, np.float32), (n,))
    arrays = accel.arrays
    depth = node_depths(arrays)
    levels = int(depth.max(initial=0)) + 1
    tree = _Tree(
        axis=jnp.asarray(arrays.axis, jnp.int32),
        split=jnp.asarray(arrays.split, jnp.float32),
        child=jnp.asarray(arrays.child, jnp.int32),
        count=jnp.asarray(arrays.count, jnp.int32),
        box=jnp.asarray(node_boxes(arrays), jnp.float32),
        depth=jnp.asarray(depth, jnp.int32),
        leaf_prims=jnp.asarray(
            arrays.leaf_prims if arrays.leaf_prims.size else np.zeros(1, np.int32), jnp.int32
        ),
        rows=accel.prims.rows,
        outside=jnp.asarray(np.asarray(accel.tree.outside), jnp.int32),
    )
    walk = _walk_program(bool(arrays.bvh), bool(any_hit), levels, arrays.stats.depth + 2)
    sums = np.zeros((3, levels))
    outside = 0.0
    t_out, p_out = np.empty(n, np.float32), np.empty(n, np.int32)
    for start in range(0, n, _BATCH):
        part = slice(start, min(start + _BATCH, n))
        k = part.stop - part.start
        rays = [_padded(a[part], fill) for a, fill in ((o, 0.0), (d, 1.0), (lo, np.inf), (hi, 0.0))]
        t, prim, hist, out_tests = walk(tree, *(jnp.asarray(a, jnp.float32) for a in rays))
        t_out[part], p_out[part] = np.asarray(t)[:k], np.asarray(prim)[:k]
        sums += np.asarray(hist)[:, :k].sum(axis=1)
        outside += float(np.asarray(out_tests)[:k].sum())
    mean = sums / max(n, 1)
    return DepthVisits(mean[0], mean[1], mean[2], outside / max(n, 1), n, t_out, p_out)


def _padded(a: np.ndarray, fill: float) -> np.ndarray:
    """``a`` with rows of ``fill`` up to :data:`_BATCH` rows (padding rays carry none)."""
    return np.concatenate([a, np.full((_BATCH - a.shape[0], *a.shape[1:]), fill, a.dtype)])


@functools.cache
def _walk_program(bvh: bool, any_hit: bool, levels: int, stack: int):
    """The compiled walk of a batch of rays: (t, prim, per-depth counts (3, N, levels),
    outside tests (N,))."""

    def one(tree: _Tree, o, d, tmin, tmax):
        walked = _walk_ray(
            tree, o, d, tmin, tmax, bvh=bvh, any_hit=any_hit, levels=levels, size=stack
        )
        return walked

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0), out_axes=(0, 0, 1, 0)))


def _test(tree: _Tree, pid, o, d, tmin, best):
    """t of a hit of primitive ``pid`` inside (tmin, best), else +inf."""
    t, _, _ = hit_row(row_columns(tree.rows[pid]), *o, *d, tmin, best)
    return t


def _clip(box, o, d, t0, t1):
    """The ray's interval [t0, t1] inside ``box`` (6,), widened by the slack (empty: t0 > t1)."""
    for k in range(3):
        inv = jnp.where(d[k] == 0, jnp.inf, 1.0 / jnp.where(d[k] == 0, 1.0, d[k]))
        a, b = (box[k] - o[k]) * inv, (box[3 + k] - o[k]) * inv
        inside = (o[k] >= box[k]) & (o[k] <= box[3 + k])
        par = d[k] == 0
        near = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(a, b))
        far = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(a, b))
        t0, t1 = jnp.maximum(t0, near), jnp.minimum(t1, far)
    return t0 - _REL * jnp.abs(t0), t1 + _REL * jnp.abs(t1)


class _State(NamedTuple):
    node: jax.Array  # the node to visit, -1: pop
    t0: jax.Array  # its interval (split trees) or entry (BVH: t0 only)
    t1: jax.Array
    stk: jax.Array  # (size, 3) float32: node (as a float), t0, t1
    sp: jax.Array
    best: jax.Array
    prim: jax.Array
    hist: jax.Array  # (3, levels): interior, leaves, tests per depth
    done: jax.Array


class _Ray(NamedTuple):
    """One ray of the walk: origin and direction as x, y, z scalars, and its tmin."""

    o: tuple
    d: tuple
    tmin: jax.Array


def _walk_ray(tree: _Tree, o, d, tmin, tmax, *, bvh, any_hit, levels, size):
    """One ray's walk (vmapped by the caller): the state's loop over :func:`_step`."""
    ray = _Ray(tuple(o[k] for k in range(3)), tuple(d[k] for k in range(3)), tmin)
    f32, i32 = jnp.float32, jnp.int32
    # The primitives outside the tree first: the tree looks for a nearer hit.
    best, prim = tmax, jnp.asarray(-1, i32)
    for k in range(tree.outside.shape[0]):
        t = _test(tree, tree.outside[k], ray.o, ray.d, tmin, best)
        prim = jnp.where(t < best, tree.outside[k], prim)
        best = jnp.minimum(best, t)
    live = tmin < tmax
    out_tests = jnp.where(live, tree.outside.shape[0], 0)
    t0, t1 = _clip(tree.box[0], ray.o, ray.d, tmin, best)
    start = live & (t0 <= t1) & ~(any_hit & (prim >= 0))
    s = _State(
        node=jnp.where(start, 0, -1).astype(i32),
        t0=t0,
        t1=t1,
        stk=jnp.zeros((size, 3), f32),
        sp=jnp.asarray(0, i32),
        best=best,
        prim=prim,
        hist=jnp.zeros((3, levels), i32),
        done=~start,
    )
    step = functools.partial(_step, tree, ray, bvh=bvh, any_hit=any_hit)
    s = lax.while_loop(lambda s: ~s.done, step, s)
    t = jnp.where(s.prim >= 0, s.best, jnp.inf)
    return t, s.prim, s.hist, out_tests


def _step(tree: _Tree, ray: _Ray, s: _State, *, bvh, any_hit) -> _State:
    """Visit the current node (an interior one, or a leaf), or pop the next from the stack."""
    node = jnp.maximum(s.node, 0)
    is_leaf = tree.axis[node] == LEAF
    visiting = s.node >= 0
    inner = (_bvh_interior if bvh else _split_interior)(tree, ray, s, node)
    leaf, ends = _leaf(tree, ray, s, node, bvh=bvh, any_hit=any_hit)
    popped = _pop(s)
    pick = lambda x, y, z: jnp.where(visiting, jnp.where(is_leaf, y, x), z)  # noqa: E731
    s = jax.tree.map(pick, inner, leaf, popped)
    ended = visiting & is_leaf & ends
    empty = (s.node < 0) & (s.sp == 0)
    return s._replace(done=ended | empty)


def _leaf(tree: _Tree, ray: _Ray, s: _State, node, *, bvh, any_hit):
    """Test every primitive of the leaf; returns the state and whether the ray ends."""
    first, count = tree.child[node], tree.count[node]

    def test(i, c):
        best, prim = c
        pid = tree.leaf_prims[first + i]
        t = _test(tree, pid, ray.o, ray.d, ray.tmin, best)
        return jnp.minimum(best, t), jnp.where(t < best, pid, prim)

    best, prim = lax.fori_loop(0, count, test, (s.best, s.prim))
    hist = s.hist.at[1, tree.depth[node]].add(1).at[2, tree.depth[node]].add(count)
    if any_hit:
        ends = prim >= 0
    elif bvh:
        ends = jnp.asarray(False)
    else:  # the best hit lies in this cell: nothing beyond can be nearer
        ends = best <= s.t1 + _REL * jnp.abs(s.t1)
    done = s._replace(best=best, prim=prim, hist=hist, node=jnp.asarray(-1, jnp.int32))
    return done, ends


def _push(s: _State, node, t0, t1, when) -> _State:
    row = jnp.stack([node.astype(jnp.float32), t0, t1])
    stk = jnp.where(when, s.stk.at[s.sp].set(row), s.stk)
    return s._replace(stk=stk, sp=jnp.where(when, s.sp + 1, s.sp))


def _bvh_interior(tree: _Tree, ray: _Ray, s: _State, node) -> _State:
    """Clip the ray to both children's boxes: go to the nearer one it enters, stack the
    other where it enters both."""
    hist = s.hist.at[0, tree.depth[node]].add(1)
    left = tree.child[node]
    entry, reach = [], []
    for c in (left, left + 1):
        a, b = _clip(tree.box[c], ray.o, ray.d, ray.tmin, s.best)
        entry.append(a)
        reach.append(a <= b)
    near_left = entry[0] <= entry[1]
    near = jnp.where(near_left, left, left + 1)
    far = jnp.where(near_left, left + 1, left)
    r_near = jnp.where(near_left, reach[0], reach[1])
    r_far = jnp.where(near_left, reach[1], reach[0])
    t_near = jnp.where(near_left, entry[0], entry[1])
    t_far = jnp.where(near_left, entry[1], entry[0])
    s = _push(s._replace(hist=hist), far, t_far, jnp.inf, r_near & r_far)
    go = jnp.where(r_near, near, jnp.where(r_far, far, -1))
    return s._replace(node=go.astype(jnp.int32), t0=jnp.where(r_near, t_near, t_far))


def _split_interior(tree: _Tree, ray: _Ray, s: _State, node) -> _State:
    """Cut the ray's interval at the plane: go to the near side, stack the far one where
    the ray reaches it (conservatively: a ray within the slack of the plane goes to both)."""
    hist = s.hist.at[0, tree.depth[node]].add(1)
    left = tree.child[node]
    a = tree.axis[node]
    o, d = ray.o, ray.d
    oa = jnp.where(a == 0, o[0], jnp.where(a == 1, o[1], o[2]))
    da = jnp.where(a == 0, d[0], jnp.where(a == 1, d[1], d[2]))
    split = tree.split[node]
    ts = jnp.where(da == 0, jnp.inf, (split - oa) / jnp.where(da == 0, 1.0, da))
    slack = _REL * (jnp.abs(ts) + 1.0)
    below = (oa < split) | ((oa == split) & (da <= 0))
    near = jnp.where(below, left, left + 1)
    far = jnp.where(below, left + 1, left)
    only_near = (ts > s.t1 + slack) | (ts < -slack) | (da == 0)
    only_far = ~only_near & (ts < s.t0 - slack)
    both = ~only_near & ~only_far
    s = _push(s._replace(hist=hist), far, jnp.maximum(ts - slack, s.t0), s.t1, both)
    return s._replace(
        node=jnp.where(only_far, far, near).astype(jnp.int32),
        t1=jnp.where(both, jnp.minimum(ts + slack, s.t1), s.t1),
    )


def _pop(s: _State) -> _State:
    """The top of the stack (dropped where it starts beyond the best hit)."""
    top = s.stk[jnp.maximum(s.sp - 1, 0)]
    beyond = top[1] > s.best + _REL * jnp.abs(s.best)
    node = jnp.where(beyond, -1, top[0].astype(jnp.int32))
    return s._replace(node=node, t0=top[1], t1=top[2], sp=s.sp - 1)
