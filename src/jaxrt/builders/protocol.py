"""What a tree builder returns, for jaxrt to trace it unchanged: the protocol of plug-in
builders.

A builder is any callable ``builder(scene, **params) -> TreeArrays`` (see docs/builders.md).
:func:`jaxrt.build` accepts one in place of ``"kd"`` or ``"bsp"``, checks what it returns with
:func:`check_split_tree` and freezes it as it freezes its own trees, so that the same traversal,
counters, statistics and heatmaps serve it. A builder that has its arrays but not their
figures makes its result with :func:`split_tree`.

A split tree (a kd-tree, a BSP tree of axis-aligned planes) is four arrays over its nodes,
node 0 the root, with the children of a node next to each other:

* ``axis``: 0, 1 or 2 for an interior node cut across x, y or z; 3 (``jaxrt.tree.LEAF``) for
  a leaf;
* ``split``: an interior node's plane on ``axis`` (float32; a leaf's is ignored);
* ``child``: an interior node's left child (the side ``<= split``), its right child being
  ``child + 1``; a leaf's first entry in ``leaf_prims``;
* ``count``: a leaf's number of entries in ``leaf_prims`` (0 for interior nodes);

plus ``leaf_prims`` (the leaves' primitive ids, triangles first then spheres, as
:class:`jaxrt.Scene` numbers them) and the root box ``lo``, ``hi`` (float32, holding every
primitive). Every primitive must be listed in every leaf whose cell it touches: a ray only
tests the primitives of the leaves it visits (:func:`jaxrt.testing.check_accel` checks this
against brute force).

A bounding volume hierarchy (:func:`bvh_tree`, ``TreeArrays.bvh``) has the same ``axis``
(an interior node's 0-2: the axis it was divided on, which the traversal does not read),
``child`` and ``count`` arrays, no planes (``split`` is zeros), and every node's box
(``boxes``, (N, 6) float32: lo x, y, z, hi x, y, z). Its rules: each leaf's box holds its
primitives, each interior node's box holds its children's, and every primitive is in some
leaf (a primitive may be in several; children's boxes may overlap).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import SceneError
from ..tree import LEAF, TreeArrays, TreeStats, _interior_levels, node_boxes
from ._level import SahCost, surface_area

__all__ = ["split_tree", "check_split_tree", "bvh_tree", "check_bvh"]


def split_tree(
    axis,
    split,
    child,
    count,
    leaf_prims,
    lo,
    hi,
    *,
    kind: str,
    primitives: int,
    params: dict | None = None,
    build_seconds: float = 0.0,
    traversal_cost: float = 15.0,
    intersection_cost: float = 20.0,
) -> TreeArrays:
    """A split tree from its arrays, with its figures counted (:class:`~jaxrt.tree.TreeStats`).

    Arguments:
        axis, split, child, count: (N,) per node, as the module says.
        leaf_prims: (R,) primitive ids of the leaves.
        lo, hi: (3,) the root box.
        kind: the tree's name (``Accel.kind``, the label in statistics and heatmaps).
        primitives: the scene's primitive count.
        params: the builder's parameters, kept in the figures.
        build_seconds: the build's wall time.
        traversal_cost, intersection_cost: C_T and C_I of the reported SAH cost.

    Returns:
        The :class:`~jaxrt.tree.TreeArrays`, checked (:func:`check_split_tree`).

    Raises:
        SceneError: arrays that do not make a split tree.
        ValueError: a traversal or intersection cost out of the SAH's range
            (:class:`~jaxrt.builders._level.SahCost`).

    Example:
        >>> import numpy as np
        >>> from jaxrt.tree import LEAF
        >>> one_leaf = split_tree([LEAF], [0.0], [0], [2], [0, 1], [0, 0, 0], [1, 1, 1],
        ...                       kind="one leaf", primitives=2)
        >>> one_leaf.stats.leaves, one_leaf.stats.sah_cost
        (1, 40.0)
    """
    arrays = TreeArrays(
        axis=np.asarray(axis, np.int32),
        split=np.asarray(split, np.float32),
        child=np.asarray(child, np.int32),
        count=np.asarray(count, np.int32),
        leaf_prims=np.asarray(leaf_prims, np.int32),
        lo=np.asarray(lo, np.float32),
        hi=np.asarray(hi, np.float32),
        stats=TreeStats(kind, 0, 0, 0, 0, 0, primitives, 0.0),
    )
    costs = (traversal_cost, intersection_cost)
    return _counted(arrays, kind, primitives, params, build_seconds, costs)


def _counted(arrays: TreeArrays, kind, primitives, params, build_seconds, costs) -> TreeArrays:
    """``arrays`` checked (:func:`_check_structure`) with their figures: nodes, leaves, depth,
    references and the SAH cost with ``costs`` = (C_T, C_I) over the nodes' boxes."""
    depth = _check_structure(arrays, primitives)
    leaf = arrays.axis == LEAF
    boxes = node_boxes(arrays).astype(np.float64)
    area = surface_area(boxes[:, :3].T, boxes[:, 3:].T)
    sah = SahCost(*costs).tree(area[~leaf].sum(), (arrays.count * area)[leaf].sum(), area[0])
    stats = TreeStats(
        kind=str(kind),
        nodes=int(arrays.axis.size),
        leaves=int(leaf.sum()),
        empty_leaves=int((leaf & (arrays.count == 0)).sum()),
        depth=depth,
        references=int(arrays.leaf_prims.size),
        primitives=int(primitives),
        sah_cost=float(sah),
        build_seconds=float(build_seconds),
        params=dict(params or {}, traversal_cost=costs[0], intersection_cost=costs[1]),
    )
    return dataclasses.replace(arrays, stats=stats)


def check_split_tree(arrays, primitives: int) -> None:
    """Refuse (:class:`~jaxrt.SceneError`, saying what is wrong) what a builder returned where
    it is not a split tree over ``primitives`` primitives: the wrong type, arrays of the wrong
    shapes, an axis out of 0-3, a child outside the tree or reached twice, a leaf's entries
    outside ``leaf_prims``, an id that is no primitive, a root box that is not a box, or
    figures that do not count this tree."""
    if not isinstance(arrays, TreeArrays):
        raise SceneError(
            f"a builder must return a jaxrt.tree.TreeArrays (see jaxrt.builders.split_tree), "
            f"got {type(arrays).__name__}"
        )
    depth = _check_structure(arrays, primitives)
    s = arrays.stats
    if not isinstance(s, TreeStats):
        raise SceneError("the builder's TreeArrays.stats is not a jaxrt.tree.TreeStats")
    leaves = int((arrays.axis == LEAF).sum())
    counted = (s.nodes, s.leaves, s.references, s.depth)
    real = (arrays.axis.size, leaves, arrays.leaf_prims.size, depth)
    if counted != real:
        raise SceneError(
            f"the builder's figures (nodes, leaves, references, depth) {counted} are not its "
            f"tree's {real} (make the result with jaxrt.builders.split_tree)"
        )


def _check_structure(arrays: TreeArrays, primitives: int) -> int:
    """The structural checks of :func:`check_split_tree`; the tree's depth."""
    n = arrays.axis.shape[0] if np.ndim(arrays.axis) == 1 else -1
    for name in ("axis", "split", "child", "count"):
        a = getattr(arrays, name)
        if np.ndim(a) != 1 or a.shape[0] != n or n < 1:
            raise SceneError(f"tree arrays: {name} must be one value per node (N >= 1)")
    if np.ndim(arrays.leaf_prims) != 1:
        raise SceneError("tree arrays: leaf_prims must be one-dimensional")
    lo, hi = np.asarray(arrays.lo, np.float64), np.asarray(arrays.hi, np.float64)
    if (
        lo.shape != (3,)
        or hi.shape != (3,)
        or not (np.isfinite(np.r_[lo, hi]).all() and (lo <= hi).all())
    ):
        raise SceneError("tree arrays: the root box lo, hi must be finite (3,) with lo <= hi")
    axis, child, count = (
        np.asarray(getattr(arrays, k), np.int64) for k in ("axis", "child", "count")
    )
    bad = (axis < 0) | (axis > LEAF)
    if bad.any():
        raise SceneError(f"tree arrays: an axis outside 0-{LEAF} (node {int(np.argmax(bad))})")
    inner = axis != LEAF
    bad = inner & ((child < 1) | (child + 1 >= n))
    if bad.any():
        raise SceneError(f"tree arrays: node {int(np.argmax(bad))}'s children are outside the tree")
    # Each node but the root is the child of exactly one interior node.
    parents = np.zeros(n, np.int64)
    np.add.at(parents, child[inner], 1)
    np.add.at(parents, child[inner] + 1, 1)
    if parents[0] or np.any(parents[1:] != 1):
        raise SceneError("tree arrays: every node but the root must be one node's child, once")
    r = arrays.leaf_prims.size
    bad = ~inner & ((count < 0) | (child < 0) | (child + count > r))
    if bad.any() or np.any(count[inner] != 0):
        raise SceneError(
            "tree arrays: a leaf's entries lie outside leaf_prims (or an interior node has a count)"
        )
    if r and (arrays.leaf_prims.min() < 0 or arrays.leaf_prims.max() >= primitives):
        raise SceneError(f"tree arrays: leaf_prims holds an id outside 0..{primitives - 1}")
    # Walk down level by level: every node must be reached from the root.
    reached, depth = 1, 0
    for _, _, left in _interior_levels(arrays):
        reached += 2 * left.size
        depth += 1
        if reached > n:
            break
    if reached != n:
        raise SceneError("tree arrays: some nodes are not reached from the root")
    return depth


def bvh_tree(
    axis,
    child,
    count,
    leaf_prims,
    boxes,
    *,
    kind: str,
    primitives: int,
    params: dict | None = None,
    build_seconds: float = 0.0,
    traversal_cost: float = 15.0,
    intersection_cost: float = 20.0,
) -> TreeArrays:
    """A bounding volume hierarchy from its arrays, with its figures counted.

    Arguments:
        axis: (N,) per node: 0-2 for an interior node (the axis it was divided on, kept for
            the statistics), ``LEAF`` for a leaf.
        child, count: (N,) as for a split tree: an interior node's left child (its right
            one is ``child + 1``), a leaf's first entry in ``leaf_prims`` and its count.
        leaf_prims: (R,) primitive ids of the leaves.
        boxes: (N, 6) every node's box (lo x, y, z, hi x, y, z); ``boxes[0]`` is the root's.
        kind, primitives, params, build_seconds, traversal_cost, intersection_cost: as for
            :func:`split_tree`; the SAH cost is ``(C_T sum_interior SA + C_I sum_leaves N SA)
            / SA(root)`` over the nodes' boxes.

    Returns:
        The :class:`~jaxrt.tree.TreeArrays` (``bvh=True``), its structure checked (the boxes
        against the primitives: :func:`check_bvh` with the scene's bounds).

    Raises:
        SceneError: arrays that do not make a hierarchy.

    Example:
        >>> from jaxrt.tree import LEAF
        >>> two = bvh_tree([0, LEAF, LEAF], [1, 0, 1], [0, 1, 1], [0, 1],
        ...                [[0, 0, 0, 3, 1, 1], [0, 0, 0, 1, 1, 1], [2, 0, 0, 3, 1, 1]],
        ...                kind="two leaves", primitives=2)
        >>> two.stats.leaves, two.stats.depth
        (2, 1)
    """
    axis = np.asarray(axis, np.int32)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    if boxes.shape[0] != axis.shape[0] or axis.ndim != 1 or axis.size < 1:
        raise SceneError("bvh arrays: boxes must be one (6,) row per node (N >= 1)")
    arrays = TreeArrays(
        axis=axis,
        split=np.zeros(axis.shape[0], np.float32),
        child=np.asarray(child, np.int32),
        count=np.asarray(count, np.int32),
        leaf_prims=np.asarray(leaf_prims, np.int32),
        lo=boxes[0, :3].copy(),
        hi=boxes[0, 3:].copy(),
        stats=TreeStats(kind, 0, 0, 0, 0, 0, primitives, 0.0),
        boxes=boxes,
        bvh=True,
    )
    costs = (traversal_cost, intersection_cost)
    return _counted(arrays, kind, primitives, params, build_seconds, costs)


def check_bvh(arrays, primitives: int, bounds=None) -> None:
    """Refuse (:class:`~jaxrt.SceneError`, saying what is wrong) what a builder returned where
    it is not a bounding volume hierarchy over ``primitives`` primitives: what
    :func:`check_split_tree` refuses, boxes that are not one finite box per node, a child's
    box outside its parent's, a primitive in no leaf, and, given the primitives' ``bounds``
    ((lo, hi), each (3, N), as :meth:`jaxrt.Scene.primitive_bounds` gives them), a leaf's box
    that does not hold its primitives."""
    if not isinstance(arrays, TreeArrays) or not arrays.bvh:
        raise SceneError("a BVH builder must return a jaxrt.tree.TreeArrays with bvh=True "
                         "(see jaxrt.builders.bvh_tree)")  # fmt: skip
    boxes = None if arrays.boxes is None else np.asarray(arrays.boxes, np.float64)
    if boxes is None or boxes.shape != (np.size(arrays.axis), 6):
        raise SceneError("bvh arrays: boxes must be one (6,) row per node")
    check_split_tree(arrays, primitives)
    leaf = np.asarray(arrays.axis) == LEAF
    count = np.asarray(arrays.count)
    real = ~leaf | (count > 0)
    if not np.isfinite(boxes[real]).all() or (boxes[real, :3] > boxes[real, 3:]).any():
        raise SceneError("bvh arrays: every node's box must be finite with lo <= hi")
    # A little slack: boxes are float32 and may round inwards by an ulp or so.
    extent = float(np.max(boxes[0, 3:] - boxes[0, :3], initial=0.0))
    slack = 1e-6 * max(extent, 1e-30) + 1e-6 * float(np.abs(boxes[real]).max(initial=0.0))
    inner = np.flatnonzero(~leaf)
    for side in (0, 1):
        kid = np.asarray(arrays.child, np.int64)[inner] + side
        ok = ~real[kid] | (
            (boxes[kid, :3] >= boxes[inner, :3] - slack).all(axis=1)
            & (boxes[kid, 3:] <= boxes[inner, 3:] + slack).all(axis=1)
        )
        if not ok.all():
            bad = int(kid[np.argmin(ok)])
            raise SceneError(f"bvh arrays: node {bad}'s box is not inside its parent's")
    listed = np.zeros(primitives, bool)
    listed[np.asarray(arrays.leaf_prims, np.int64)] = True
    if not listed.all():
        raise SceneError(f"bvh arrays: primitive {int(np.argmin(listed))} is in no leaf")
    if bounds is not None:
        lo, hi = (np.asarray(a, np.float64) for a in bounds)
        leaves = np.flatnonzero(leaf)
        sizes = count[leaves].astype(np.int64)
        owner = np.repeat(leaves, sizes)
        # Each leaf's entries of leaf_prims, leaf after leaf.
        before = np.repeat(np.cumsum(sizes) - sizes, sizes)
        first = np.repeat(np.asarray(arrays.child, np.int64)[leaves], sizes)
        at = first + np.arange(owner.size) - before
        ids = np.asarray(arrays.leaf_prims, np.int64)[at]
        ok = (lo[:, ids].T >= boxes[owner, :3] - slack).all(axis=1) & (
            hi[:, ids].T <= boxes[owner, 3:] + slack
        ).all(axis=1)
        if not ok.all():
            j = int(np.argmin(ok))
            raise SceneError(
                f"bvh arrays: leaf {int(owner[j])}'s box does not hold primitive {int(ids[j])}"
            )
