"""Midpoint BSP trees, built one level at a time in NumPy (paper section 3.1).

Each node is split at the middle of its longest axis, rounded to float32. The level-at-a-time
machinery and the conventions shared with :mod:`jaxrt.builders.kd` (float32 split values,
conservative classification, padded bounds, breadth-first numbering) are in
:mod:`jaxrt.builders._level`.
"""

from __future__ import annotations

import time

import numpy as np

from ..tree import TreeArrays
from ._level import (
    LevelBuilder,
    Prepared,
    SahCost,
    check_kwargs,
    default_depth,
    empty_tree,
    to_f32,
)

__all__ = ["build_bsp", "BSP_DEFAULTS"]

#: Defaults of :func:`build_bsp`.
#:
#: * ``min_prims=2``: a node with at most two references becomes a leaf (the paper's "minimum
#:   number of objects").
#: * ``max_depth=None`` means pbrt's ``round(8 + 1.3 floor(log2 N))``, capped at 48, as for
#:   the KD tree (33 on the sphereflake, 30 on the tree). An earlier default,
#:   ``round(7 + log2 N)`` (24 on the tree), left the tree scene with 200 triangles per
#:   non-empty leaf: its 100 x 100 ground quad costs the midpoint splits ~10 levels before they
#:   reach the tree's scale, and the BSP rendered 4x slower than the KD tree.
#: * ``max_refs_per_prim=2``: a reference budget. A level whose split would take the tree past
#:   2 references per primitive is not split. Without it the depth limit alone explodes on the
#:   sphereflake (33 levels: 46 M nodes, 103 references per sphere, 9 GB), because
#:   midpoint planes keep cutting through spheres; the budget stops it where duplication takes
#:   over; a budget of 3 goes two levels deeper for more than twice the nodes and no faster
#:   renders (docs/performance.md, "The BSP builder").
#: * ``max_no_progress=1``: a split that does not reduce the larger child's count below the
#:   node's count in *both* children (every reference straddles: coincident primitives, or a
#:   cell inside one big primitive) is "no progress"; a node whose path holds more than this
#:   many such splits becomes a leaf instead. (Counting splits whose larger child keeps every
#:   reference would also count cutting off empty space next to a primitive that spans the
#:   node, such as the sphereflake's floor: the tree then stopped at depth 3.) Memory stays
#:   bounded through the depth limit: 26 levels give 71 k nodes and 1.34 references per
#:   sphere on the sphereflake, while 33 levels and N <= 2 gave 46 M nodes.
#:   A shallower limit is not worth its build time: depth 24 / 22 on the sphereflake cut the
#:   build by ~10 / ~30 % but raised the SAH cost from 175 to 225 / 341 (depth 28: 158, at
#:   2.5x the nodes); ``min_prims`` 4 or 8 changed the cost by under 0.3 %.
#: * ``traversal_cost`` / ``intersection_cost``: only for the reported SAH cost (same constants
#:   as the KD tree, so that the two compare).
BSP_DEFAULTS = dict(
    max_depth=None,
    min_prims=2,
    max_no_progress=1,
    max_refs_per_prim=2.0,
    traversal_cost=15.0,
    intersection_cost=20.0,
)


def _choose_midpoint(level, cand, sa):
    """The middle of each node's longest axis, rounded to float32 (not ok when that rounds
    onto the node's boundary)."""
    node_lo, node_hi = level.lo, level.hi
    ext = node_hi[:, cand] - node_lo[:, cand]
    axis = np.argmax(ext, axis=0)
    lo = node_lo[axis, cand]
    hi = node_hi[axis, cand]
    s = to_f32(0.5 * (lo + hi))
    ok = (s > lo) & (s < hi)
    return axis, s, ok


def build_bsp(scene, **kwargs) -> TreeArrays:
    """Build a midpoint BSP tree (paper 3.1) for ``scene``.

    Keyword arguments (defaults in :data:`BSP_DEFAULTS`):
        max_depth: deepest allowed leaf depth (root = 0); None means
            ``round(8 + 1.3 floor(log2 N))`` capped at 48.
        min_prims: a node with at most this many references becomes a leaf.
        max_no_progress: a node becomes a leaf when more than this many splits on its path
            (its own included) sent all of the node's references to both children; None
            disables the rule.
        max_refs_per_prim: the reference budget: a level is not split if that would give the
            tree more than this many references per primitive; None disables it.
        traversal_cost, intersection_cost: constants for the reported SAH cost only.

    Each node is split at the middle of its longest axis (rounded to float32); primitives whose
    bounds touch or cross the plane go to both children, with their bounds clipped to the child.

    Returns:
        The :class:`~jaxrt.tree.TreeArrays` (``stats.kind == "bsp"``).

    Raises:
        TypeError: for an unknown keyword.
        ValueError: for a negative or non-finite traversal_cost, an intersection_cost that is not
            positive and finite.
    """
    t0 = time.perf_counter()
    params = check_kwargs("build_bsp", kwargs, BSP_DEFAULTS)
    cost = SahCost(params["traversal_cost"], params["intersection_cost"])
    prep = Prepared(scene)
    n = prep.num_prims
    if params["max_depth"] is None:
        params["max_depth"] = default_depth(n)
    if n == 0:
        tree = empty_tree(prep)
    else:
        budget = params["max_refs_per_prim"]
        builder = LevelBuilder(
            prep,
            _choose_midpoint,
            cost=cost,
            max_depth=params["max_depth"],
            min_prims=params["min_prims"],
            max_no_progress=params["max_no_progress"],
            max_references=None if budget is None else int(budget * n),
            clip_triangles=False,
            carry_bounds=False,
        )
        tree = builder.run()
    return tree.finish(kind="bsp", params=params, build_seconds=time.perf_counter() - t0)
