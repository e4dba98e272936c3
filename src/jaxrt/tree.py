"""Trees as flat arrays: what the NumPy builders produce and what the jitted traversal reads.

A tree is a binary space partition of the scene box. Node 0 is the root. Every node is one
entry of four parallel arrays:

* ``axis``:  0, 1, 2 for an interior node split across x, y or z; 3 (:data:`LEAF`) for a leaf.
* ``split``: the split plane's coordinate along ``axis`` (interior nodes; 0 for leaves).
* ``child``: interior: index of the left child (coordinates <= split); the right child is
  ``child + 1``. Leaf: offset of its first primitive in ``leaf_prims``.
* ``count``: leaf: number of primitives it lists; interior: 0.

``leaf_prims`` lists global primitive ids (triangles first, then spheres; see
:mod:`jaxrt.scene`). Brute force (``accel="none"``) uses no tree: see
:func:`jaxrt.primitives.brute_force`.

For the per-ray loop, :func:`freeze` also packs each node into one row of
:data:`NODE_WORDS` words (:func:`pack_nodes`), read with one gather: the four fields, the
node's box, and a leaf's *ropes* (:func:`node_ropes`), the node beyond each face of its box.

:func:`freeze` pads the arrays to size buckets (powers of two) so that scenes of similar size
reuse one compiled traversal, and returns a :class:`FrozenTree`, a JAX pytree.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Float, Int

from ._padding import bucket_size
from .devices import host_empty, host_full

__all__ = [
    "LEAF",
    "TreeArrays",
    "TreeStats",
    "FrozenTree",
    "freeze",
    "freeze_bvh",
    "NODE_WORDS",
    "TREELET_LEVELS",
    "pack_nodes",
    "stack_depth",
    "node_boxes",
    "node_ropes",
]

LEAF = 3


@dataclasses.dataclass(frozen=True)
class TreeStats:
    """Figures of a built tree (the paper's and Havran's usual ones), made whole by the builder
    at the end of the build (frozen: fields cannot be assigned afterwards).

    ``sah_cost`` is the expected cost of a random ray that hits the scene box under the SAH
    cost model with the builder's C_T and C_I: C_T * sum_interior SA(n)/SA(root) +
    C_I * sum_leaves |l| * SA(l)/SA(root). ``build_seconds`` is the builder's wall time, from
    the start of its call to the end (through :func:`jaxrt.build`, the freeze too: the nodes'
    boxes and ropes, the padding, the copy to the device); ``params`` its parameters,
    defaults filled in.
    """

    kind: str
    nodes: int
    leaves: int
    empty_leaves: int
    depth: int
    references: int
    primitives: int
    sah_cost: float
    build_seconds: float = 0.0
    params: dict = dataclasses.field(default_factory=dict)

    @property
    def references_per_primitive(self) -> float:
        return self.references / max(self.primitives, 1)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["references_per_primitive"] = self.references_per_primitive
        return d


@dataclasses.dataclass
class TreeArrays:
    """A built tree in NumPy (unpadded), as the builders in :mod:`jaxrt.builders` return it."""

    axis: Int[np.ndarray, " N"]
    split: Float[np.ndarray, " N"]
    child: Int[np.ndarray, " N"]
    count: Int[np.ndarray, " N"]
    leaf_prims: Int[np.ndarray, " R"]
    lo: Float[np.ndarray, 3]
    hi: Float[np.ndarray, 3]
    stats: TreeStats
    #: Every node's box (N, 6) float32, as the builder cut it; None: :func:`node_boxes` walks
    #: the splits down from the root box to find them.
    boxes: Float[np.ndarray, "N 6"] | None = None
    #: A bounding volume hierarchy, not a split tree: every node's box is its primitives'
    #: bounds (``boxes``, required), children's boxes may overlap, ``axis`` is the axis an
    #: interior node was divided on, ``split`` is unused and each primitive is in one leaf
    #: (:func:`freeze_bvh`).
    bvh: bool = False

    @property
    def num_nodes(self) -> int:
        return self.axis.shape[0]


class FrozenTree(NamedTuple):
    """A tree padded to bucket sizes, as device arrays (a pytree; pass it to jitted code).

    Padding nodes are empty leaves; padding in ``leaf_prims`` is never referenced.
    """

    axis: Int[Array, " N"]
    split: Float[Array, " N"]
    child: Int[Array, " N"]
    count: Int[Array, " N"]
    leaf_prims: Int[Array, " R"]
    lo: Float[Array, 3]
    hi: Float[Array, 3]
    box: Float[Array, "N 6"]
    nodes: Int[Array, "N 16"]  # the same nodes packed for one gather: see pack_nodes
    outside: Int[Array, " K"]  # primitives every ray tests besides the tree (K may be 0)
    prim_rows: Float[Array, "P C"]  # a tree of one kind: the rows its test reads (else 0 x 0)
    #: A tree of one kind: those rows in leaf order (as ``leaf_prims`` lists them), each with
    #: its primitive id's bits as a last column (else 0 x 0): see :func:`freeze`.
    leaf_rows: Float[Array, "R D"]


#: Words of a packed node (:func:`pack_nodes`): flags, split, child, count, then for a leaf
#: its box (lo x, y, z, hi x, y, z) and its ropes (:func:`node_ropes`), for an interior node
#: the heads of its children and grandchildren (:data:`TREELET_LEVELS`).
NODE_WORDS = 16

#: Levels of the subtree below an interior node that its packed row describes: the node
#: itself, and the *heads* of its two children and four grandchildren (a head is two words:
#: the split's float32 bits and ``child << 2 | axis``, int32), so that one
#: gather of the row takes a ray down three levels (:mod:`jaxrt.traverse`).
TREELET_LEVELS = 3

#: Nodes a packed row can address: a head keeps the axis in a child index's two low bits.
MAX_PACKED_NODES = 1 << 29


def pack_nodes(
    axis, split, child, count, boxes=None, ropes=None, treelets=None
) -> Int[np.ndarray, "N 16"]:
    """Each node as one row of :data:`NODE_WORDS` int32 words, read by one gather in the
    per-ray loop: ``axis``, the split's float32 bits, ``child``, ``count``; then for a leaf
    the float32 bits of its box (``boxes``, (N, 6) as :func:`node_boxes` gives them; zeros
    if None) and its ropes (``ropes``, (N, 6) as :func:`node_ropes` gives them; -1 if None);
    for an interior node the *heads* of its children (words 4-7, left then right) and
    grandchildren (words 8-15: left's left, left's right, right's left, right's right): a
    node's split bits and ``child << 2 | axis`` (a leaf's low two bits are ``LEAF``, the rest
    is not read; a leaf child's children are ``(0, LEAF)``). ``treelets``: those heads, if
    already made (:func:`_treelets` of the same tree)."""
    n = np.shape(axis)[0]
    if n > MAX_PACKED_NODES:
        raise ValueError(f"a packed tree holds at most {MAX_PACKED_NODES} nodes, got {n}")
    axis = np.asarray(axis, np.int32)
    child = np.asarray(child, np.int32)
    bits = np.asarray(split, np.float32).view(np.int32)
    boxes = np.zeros((n, 6), np.float32) if boxes is None else np.asarray(boxes, np.float32)
    ropes = np.full((n, 6), -1, np.int32) if ropes is None else np.asarray(ropes, np.int32)
    head = np.stack([axis, bits, child, np.asarray(count, np.int32)], axis=1)
    # Into a buffer the CPU devices take without a copy (host_empty), each part's row copied
    # as one item (a concatenate along the rows copies word by word: 1.6x the time).
    out = host_empty((n, NODE_WORDS), np.int32)
    col = 0
    for part in (head, np.ascontiguousarray(boxes).view(np.int32), np.ascontiguousarray(ropes)):
        width = part.shape[1]
        item = np.dtype((np.void, 4 * width))
        out[:, col : col + width].view(item)[:, 0] = part.view(item)[:, 0]
        col += width
    inner, rows = _treelets(axis, split, child) if treelets is None else treelets
    out.view(np.int64).reshape(n, 8)[inner, 2:] = rows
    return out


def _treelets(axis, split, child) -> tuple[np.ndarray, np.ndarray]:
    """The interior nodes, and words 4-15 of their packed rows (:func:`pack_nodes`) as six
    int64s each: three pairs of heads, those of nodes c and c + 1 for c the node's child,
    then for c each child's left child."""
    axis, child = np.asarray(axis, np.int32), np.asarray(child, np.int32)
    n = axis.shape[0]
    inner = np.flatnonzero(axis != LEAF)
    heads = np.empty(n + 2, np.int64)  # a head's two words as one int64 (little-endian)
    words = heads[:n].view(np.int32).reshape(n, 2)
    words[:, 0] = np.asarray(split, np.float32).view(np.int32)
    np.bitwise_or(child << 2, axis, out=words[:, 1])  # (a leaf's axis: its low bits)
    heads[n:] = np.array([0, LEAF], np.int32).view(np.int64)[0]  # n: a leaf's no-child
    pairs = np.stack([heads[:-1], heads[1:]], axis=1).view(np.dtype((np.void, 16)))[:, 0]
    below = np.empty((inner.size, 3), np.int32)
    below[:, 0] = np.take(child, inner)
    for k in (0, 1):
        kid = below[:, 0] + k
        below[:, 1 + k] = np.where(np.take(axis, kid) != LEAF, np.take(child, kid), n)
    return inner, np.take(pairs, below).view(np.int64).reshape(-1, 6)


def stack_depth(tree: TreeArrays) -> int:
    """Traversal stack entries needed by a tree, bucketed so similar trees share a compile
    (at least 32: trees up to depth 30 share one; 16 entries instead cost nothing measurable)."""
    return bucket_size(tree.stats.depth + 2, 32)


def freeze(
    tree: TreeArrays, minimum: int = 1024, outside=(), prim_rows=None, leaf_rows: bool = False
) -> FrozenTree:
    """Pad a NumPy tree to bucket sizes (powers of two, at least ``minimum`` nodes and leaf
    references) and move it to the device; ``outside``: the ids of primitives left out of the
    tree, which every ray tests besides it; ``prim_rows``: for a tree of one kind, the columns
    of the primitive rows that its test reads (by primitive id), which the traversal gathers
    instead of whole rows; ``leaf_rows``: also lay those rows out in leaf order, with their
    ids (``FrozenTree.leaf_rows``), which rays traced one by one read with one gather per
    test instead of two (used for trees of one kind: see :mod:`jaxrt.traverse`)."""
    n, r = tree.num_nodes, tree.leaf_prims.shape[0]
    # Small trees all pad to the same sizes, so they share one compiled traversal.
    nb, rb = bucket_size(n, minimum), bucket_size(r, minimum)

    # The arrays are made in host buffers that CPU devices take without a copy (host_empty):
    # jax.device_put then costs nothing. (jnp.asarray would compile a program per shape.)
    def pad(a, size, value, dtype):
        out = host_full(size, value, dtype)
        out[: a.shape[0]] = a
        return out

    axis = pad(tree.axis, nb, LEAF, np.int32)
    split = pad(tree.split, nb, 0.0, np.float32)
    child = pad(tree.child, nb, 0, np.int32)
    count = pad(tree.count, nb, 0, np.int32)
    # The interior nodes' heads and the leaf rows are gathered on a thread of their own while
    # this one makes the ropes (np.take leaves the GIL, and the builder's threads are done):
    # on the sphereflake they cost its freeze ~10 ms instead of ~140.
    pool = ThreadPoolExecutor(1, thread_name_prefix="jaxrt-freeze")
    treelets = pool.submit(_treelets, axis, split, child)
    rows = pool.submit(_leaf_rows, tree.leaf_prims, rb, prim_rows) if leaf_rows else None
    pool.shutdown(wait=False)
    exact = np.zeros((nb, 6), np.float32)  # the cells the per-ray loop leaves by their ropes
    exact[:n] = node_boxes(tree)
    ropes = np.full((nb, 6), -1, np.int32)
    ropes[:n] = node_ropes(tree, exact[:n])
    # Grow every box a little so that rays grazing a cell still enter it after rounding.
    extent = float(np.max(np.asarray(tree.hi) - np.asarray(tree.lo))) if n else 1.0
    largest = max(-float(exact.min(initial=0.0)), float(exact.max(initial=0.0)))  # max |x|
    slack = 1e-6 * max(extent, 1e-30) + 1e-6 * largest
    # (each bound computed in float64 and rounded once to float32)
    boxes = host_full((nb, 6), 0.0, np.float32)
    grow = np.array([-slack] * 3 + [slack] * 3)
    np.add(exact[:n], grow, out=boxes[:n], dtype=np.float64, casting="same_kind")
    host = FrozenTree(
        axis=axis,
        split=split,
        child=child,
        count=count,
        leaf_prims=pad(tree.leaf_prims, rb, 0, np.int32),
        lo=np.asarray(tree.lo, np.float32),
        hi=np.asarray(tree.hi, np.float32),
        box=boxes,
        nodes=pack_nodes(axis, split, child, count, exact, ropes, treelets.result()),
        outside=np.asarray(outside, np.int32).reshape(-1),
        prim_rows=(
            np.zeros((0, 0), np.float32) if prim_rows is None else np.asarray(prim_rows, np.float32)
        ),
        leaf_rows=np.zeros((0, 0), np.float32) if rows is None else rows.result(),
    )
    return jax.device_put(host)


#: A BVH child's count word in its parent's packed row (:func:`freeze_bvh`) where the child
#: is an empty leaf: never entered.
BVH_EMPTY = -1

#: Words of one child in its BVH parent's packed row (:func:`freeze_bvh`): its box (6),
#: its row or first entry, its count. A row holds two, :data:`NODE_WORDS` in all.
BVH_CHILD_WORDS = 8


def freeze_bvh(
    tree: TreeArrays, minimum: int = 1024, outside=(), prim_rows=None, leaf_rows: bool = False
) -> FrozenTree:
    """:func:`freeze` for a bounding volume hierarchy (``tree.bvh``). ``nodes`` has one row
    per interior node (row 0 the root, then the others in node order), holding what a ray
    needs to choose among its two children with one gather: words 0-7 the left child, 8-15
    the right one (:data:`BVH_CHILD_WORDS` each), a child's words being its box (6, float32
    bits), its row (an interior child) or first entry in ``leaf_prims`` (a leaf), and its
    count: 0 for an interior child, the number of primitives for a leaf, :data:`BVH_EMPTY`
    for an empty leaf. Leaves have no row (half of a hierarchy's nodes). A hierarchy whose
    root is a leaf is frozen as a root over that leaf and an empty one, so that every walk
    starts at row 0. Boxes are grown by the same slack as a split tree's; ``box`` holds each
    row's node's box (``box[0]``: the root's, where rays are clipped); ``axis``, ``child``
    and ``count`` are the node arrays, padded."""
    if not tree.bvh or tree.boxes is None:
        raise ValueError("freeze_bvh needs a bounding volume hierarchy with its boxes")
    axis, child, count = (np.asarray(a) for a in (tree.axis, tree.child, tree.count))
    boxes = np.asarray(tree.boxes, np.float32)
    if axis[0] == LEAF:  # a root over the only leaf and an empty one
        axis = np.array([0, LEAF, LEAF], np.int32)
        child = np.array([1, child[0], 0], np.int32)
        count = np.array([0, count[0], 0], np.int32)
        boxes = np.stack([boxes[0], boxes[0], boxes[0]])
    n, r = axis.shape[0], tree.leaf_prims.shape[0]
    leaf = axis == LEAF
    inner = np.flatnonzero(~leaf)
    m = inner.size
    nb, mb, rb = (bucket_size(k, minimum) for k in (n, m, r))
    extent = float(np.max(boxes[0, 3:] - boxes[0, :3])) if n else 1.0
    largest = float(max(-boxes.min(initial=0.0), boxes.max(initial=0.0)))
    slack = 1e-6 * max(extent, 1e-30) + 1e-6 * largest
    grown = np.empty((n, 6), np.float32)
    # (each bound computed in float64 and rounded once to float32)
    grow = np.array([-slack] * 3 + [slack] * 3)
    np.add(boxes, grow, out=grown, dtype=np.float64, casting="same_kind")
    # Each child's words as its parent's row has them: its box, its row or first entry, its
    # count word.
    row_of = np.cumsum(~leaf, dtype=np.int64) - 1  # an interior node's row
    words = np.empty((n, BVH_CHILD_WORDS), np.int32)
    words[:, :6] = grown.view(np.int32)
    words[:, 6] = np.where(leaf, child, row_of)
    words[:, 7] = np.where(leaf, np.where(count > 0, count, BVH_EMPTY), 0)
    # Each row: its two children's words, gathered into place (the padding rows stay zero
    # pages, untouched).
    pair = np.asarray(child, np.int64)[inner]
    rows = host_empty((mb, 2 * BVH_CHILD_WORDS), np.int32, zeros=True)
    children = np.stack([pair, pair + 1], axis=1).reshape(-1)
    np.take(words, children, axis=0, out=rows[:m].reshape(2 * m, BVH_CHILD_WORDS), mode="clip")
    box = host_full((mb, 6), 0.0, np.float32)
    np.take(grown, inner, axis=0, out=box[:m], mode="clip")

    def pad(a, size, value, dtype):
        out = host_full(size, value, dtype)
        out[: a.shape[0]] = a
        return out

    rows_in_order = _leaf_rows(tree.leaf_prims, rb, prim_rows) if leaf_rows else None
    host = FrozenTree(
        axis=pad(axis, nb, LEAF, np.int32),
        split=host_full(nb, 0.0, np.float32),
        child=pad(child, nb, 0, np.int32),
        count=pad(count, nb, 0, np.int32),
        leaf_prims=pad(tree.leaf_prims, rb, 0, np.int32),
        lo=np.asarray(box[0, :3]),
        hi=np.asarray(box[0, 3:]),
        box=box,
        nodes=rows,
        outside=np.asarray(outside, np.int32).reshape(-1),
        prim_rows=(
            np.zeros((0, 0), np.float32) if prim_rows is None else np.asarray(prim_rows, np.float32)
        ),
        leaf_rows=np.zeros((0, 0), np.float32) if rows_in_order is None else rows_in_order,
    )
    return jax.device_put(host)


def _leaf_rows(leaf_prims, size: int, prim_rows) -> Float[np.ndarray, "R D"]:
    """``prim_rows`` (by primitive id) in the order of ``leaf_prims``, padded to ``size``
    rows (with the row of id 0), each with its id's int32 bits as a last column."""
    if prim_rows is None:
        raise ValueError("leaf rows need the tree's prim_rows")
    rows = np.asarray(prim_rows, np.float32)
    own = np.arange(rows.shape[0], dtype=np.int32).view(np.float32)[:, None]
    ids = np.zeros(size, np.int32)
    ids[: leaf_prims.shape[0]] = leaf_prims
    out = host_empty((size, rows.shape[1] + 1), np.float32)
    return np.take(np.concatenate([rows, own], axis=1), ids, axis=0, out=out)


def _interior_levels(tree: TreeArrays):
    """The tree's interior nodes level by level from the root: (nodes, their axes, their left
    children) per level, int64 (a node's right child is its left one + 1)."""
    axis, child = np.asarray(tree.axis), np.asarray(tree.child, np.int64)
    frontier = np.array([0], np.int64)
    while frontier.size:
        inner = frontier[axis[frontier] != LEAF]
        if not inner.size:
            return
        left = child[inner]
        yield inner, axis[inner].astype(np.int64), left
        frontier = np.concatenate([left, left + 1])


def node_boxes(tree: TreeArrays) -> Float[np.ndarray, "N 6"]:
    """The box of every node, (N, 6) float32 rows (lo x, y, z, hi x, y, z): the builder's
    (``tree.boxes``), or else found walking the splits down level by level."""
    if tree.boxes is not None:
        return np.asarray(tree.boxes, np.float32)
    boxes = np.zeros((tree.num_nodes, 6), np.float64)
    boxes[0, :3], boxes[0, 3:] = tree.lo, tree.hi
    for inner, ax, left in _interior_levels(tree):
        split = tree.split[inner].astype(np.float64)
        right = left + 1
        boxes[left] = boxes[inner]
        boxes[right] = boxes[inner]
        boxes[left, 3 + ax] = np.minimum(boxes[left, 3 + ax], split)
        boxes[right, ax] = np.maximum(boxes[right, ax], split)
    return boxes.astype(np.float32)  # float32 values: the root box's and the splits'


def node_ropes(tree: TreeArrays, boxes=None) -> Int[np.ndarray, "N 6"]:
    """Each leaf's *ropes*: for each face of its box, in the order lo x, hi x, lo y, hi y,
    lo z, hi z (``2 * axis + side``), the smallest node whose cell holds all of the face and
    lies beyond it (-1 where the face is on the scene box's boundary). A ray leaving a leaf
    by a face goes on in that node's subtree, without a stack (Havran's rope trees; Popov et
    al., "Stackless kd-tree traversal for high performance GPU ray tracing", 2007).
    Interior nodes' rows hold the ropes of their own box (the ropes their leaves start from).

    ``boxes``: :func:`node_boxes` of the tree, if already computed.
    """
    n = tree.num_nodes
    box = node_boxes(tree) if boxes is None else np.asarray(boxes, np.float32)
    axis = np.asarray(tree.axis)
    ropes = np.full((n, 6), -1, np.int32)
    # Walk down level by level: a child keeps its parent's ropes, except the one on the
    # split face, which is its sibling. (A row copied as one 24-byte item: 2.5x faster than
    # six int32 columns on the sphereflake's 1 M nodes.)
    rows, flat = ropes.view(np.dtype((np.void, 24))).reshape(n), ropes.reshape(-1)
    for inner, ax, left in _interior_levels(tree):
        right = left + 1
        parents = rows[inner]
        rows[left] = parents
        rows[right] = parents
        flat[left * 6 + 2 * ax + 1] = right
        flat[right * 6 + 2 * ax] = left
    # Push each leaf's ropes down the subtree they point to while one child holds the whole
    # face: the child next to the face where the split is parallel to it, the side the face
    # lies in where the split cuts across its plane but not across the face.
    leaves = np.flatnonzero(axis == LEAF)
    # Per leaf and axis its box's lo and hi side by side, and per node its child, axis and
    # split in one int64 word: one gather each per step down (on the sphereflake's 0.5 M
    # leaves the six faces' walks take 0.35 -> 0.19 s on one thread).
    leaf_box = box[leaves]
    sides = np.stack([leaf_box[:, :3], leaf_box[:, 3:]], axis=2).view(np.int64).reshape(-1)
    head = np.asarray(tree.child, np.int64) << 2 | axis
    head = head << 32 | np.asarray(tree.split, np.float32).view(np.uint32)

    def push_down(face):
        """The face's rope of every leaf, pushed down (NumPy releases the GIL: two threads)."""
        fa, side = face // 2, face % 2
        final = ropes[leaves, face]
        at = np.flatnonzero(final >= 0)  # positions in ``leaves`` going down
        rope = final[at]
        at = at.astype(np.int32)
        while at.size:
            word = head[rope]
            high = (word >> 32).astype(np.int32)
            ax = high & 3
            s = word.astype(np.uint32).view(np.float32)
            # The leaf's lo and hi on the node's axis (a leaf's: any axis, not read).
            lo_hi = sides[at * 3 + np.minimum(ax, 2)].view(np.float32)
            lo, hi = lo_hi[0::2], lo_hi[1::2]
            # The hi face looks into the left child, the lo face into the right one.
            parallel = ax == fa
            left = np.where(parallel, side == 1, hi <= s)
            keep = np.flatnonzero((ax != LEAF) & (parallel | left | (lo >= s)))
            at, rope = at[keep], (high[keep] >> 2) + ~left[keep]
            final[at] = rope
        return final

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        for face, final in enumerate(pool.map(push_down, range(6))):
            ropes[leaves, face] = final
    return ropes
