"""Tree traversal as one jitted ``lax.while_loop``: rays in persistent slots.

Rays come in *packets* of W rays (W = 64 for 8x8 pixel tiles of coherent rays, W = 1 for
incoherent ones). ``slots`` packets are in flight at once; each loop iteration moves every slot
one step. Packets of W > 1 rays walk the tree together:

* at an interior node, each ray's parametric interval is split at the plane; the packet goes
  to the child that any of its live rays needs, near child first (by the majority of its
  rays' directions), and pushes the other child when some ray needs both;
* in a leaf, one primitive per iteration is tested against all rays of the packet;
* when a slot has nothing left to do here, it pops the next node from its stack, and each
  ray's interval in that node is recomputed by clipping the ray to the node's box, cut at
  the ray's best hit so far (so cells beyond a found hit are skipped).

Packets of one ray (W = 1) have a loop of their own, with no stack: a ray goes from leaf to
leaf along the leaves' *ropes* (the node beyond each face of a leaf's box, see
:func:`jaxrt.tree.node_ropes`): it leaves a leaf by the face it exits through and walks down
from that face's rope to the leaf it is in there. Leaves come front to back along the ray, so
a closest-hit ray ends as soon as the next cell starts beyond its best hit. A ray from a
point whose leaf is known (:func:`locate`, one descent per point shared by all the rays from
it) starts there instead of at the root. Each iteration leaves a finished leaf, reads two
nodes' packed rows on the way down (an interior node's row holds the heads of the two levels
below it, so each takes the ray down up to three levels: see :func:`_treelet`), enters the
leaf it gets to and tests one primitive, in that order. While a ray tests a leaf's
primitives, the same gathers *walk ahead*: down its exit face's rope to the leaf it goes on
to there, through the empty leaves it meets, so that when the leaf is done the ray goes on
from where the walk got to.

Every ``refill`` iterations, slots whose packet is finished write their results and load the
next packets from the queue (persistent slots), so the long tail of a few slow packets does not
keep the whole batch waiting. Rays one by one (through any tree, the BVH too) refill sooner:
with a static closest hit every :data:`CLOSEST_REFILL` iterations, with any hit (shadow rays)
as soon as one lane in :data:`REFILL_FREE` is free (and at least :data:`REFILL_MIN`
iterations apart).

Hits are accepted anywhere in the ray's global range ``(tmin, best)``, not only inside the
current cell, and all cell decisions are conservative (intervals and boxes are grown by a
few ulps; a ray one by one that meets a split plane within a few ulps of where it enters a
node goes to the side it comes from, and leaves it by the split face), so rounding can cost
an extra visit but never a missed hit. Rays parallel to a split plane and rays starting on one
are decided by their origin's coordinate, with no division.

Statistics, per ray (counted only on iterations where the ray was live in its packet's step):
``interior`` nodes visited, ``leaves`` entered (empty ones included), primitive ``tests``,
and ``iterations``; rays one by one count the nodes and empty leaves they walk ahead through
too, also when the ray then ends in its leaf. Per packet: ``steps`` (loop iterations
from load to finish). Per call: ``idle`` slot-iterations (slots with no packet while others
ran).

The package's modules: ``_common`` (what both loops share: rays, results, counters, the
queue and refill helpers), ``_packets`` (the packet loop), ``_lanes`` and ``_single`` (the
per-ray loop: its lanes' step, and the loop around it), ``_walk`` (:func:`locate` and the
per-ray descent and exits) and ``_entry`` (:func:`trace`, :func:`trace_rays`).
"""

from ._common import COUNTERS as COUNTERS
from ._common import Counters as Counters
from ._common import Rays as Rays
from ._common import TraceResult as TraceResult
from ._common import prefix_count as prefix_count
from ._entry import trace as trace
from ._entry import trace_rays as trace_rays
from ._lanes import LEAF_ROW_TESTS as LEAF_ROW_TESTS
from ._single import CLOSEST_REFILL as CLOSEST_REFILL
from ._single import REFILL_FREE as REFILL_FREE
from ._single import REFILL_MIN as REFILL_MIN
from ._walk import LOCATE_DEPTH as LOCATE_DEPTH
from ._walk import _side_points as _side_points
from ._walk import _treelet as _treelet
from ._walk import locate as locate

__all__ = ["Rays", "Counters", "COUNTERS", "TraceResult", "trace", "trace_rays", "locate"]
