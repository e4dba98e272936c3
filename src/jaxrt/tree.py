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

For the per-ray loop, :func:`freeze` also packs each node into one row of four words
(:func:`pack_nodes`), read with one gather, whose first word flags the children that are
empty leaves.

:func:`freeze` pads the arrays to size buckets (powers of two) so that scenes of similar size
reuse one compiled traversal, and returns a :class:`FrozenTree`, a JAX pytree.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Float, Int

from ._padding import bucket_size

__all__ = [
    "LEAF",
    "LEFT_EMPTY",
    "RIGHT_EMPTY",
    "TreeArrays",
    "TreeStats",
    "FrozenTree",
    "freeze",
    "pack_nodes",
    "stack_depth",
    "node_boxes",
]

LEAF = 3


@dataclasses.dataclass(frozen=True)
class TreeStats:
    """Figures of a built tree (the paper's and Havran's usual ones), made whole by the builder
    at the end of the build (frozen: fields cannot be assigned afterwards).

    ``sah_cost`` is the expected cost of a random ray that hits the scene box under the SAH
    cost model with the builder's C_T and C_I: C_T * sum_interior SA(n)/SA(root) +
    C_I * sum_leaves |l| * SA(l)/SA(root). ``build_seconds`` is the builder's wall time, from
    the start of its call to the end; ``params`` its parameters, defaults filled in.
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
    nodes: Int[Array, "N 4"]  # the same nodes packed for one gather: see pack_nodes
    outside: Int[Array, " K"]  # primitives every ray tests besides the tree (K may be 0)
    prim_rows: Float[Array, "P C"]  # a tree of one kind: the rows its test reads (else 0 x 0)


#: Bits of a packed node's first word above its axis: the left / the right child is an
#: empty leaf (a ray need not visit it).
LEFT_EMPTY, RIGHT_EMPTY = 4, 8


def pack_nodes(axis, split, child, count) -> Int[np.ndarray, "N 4"]:
    """Each node as one row of four int32 words, read by one gather in the per-ray loop:
    ``axis | LEFT_EMPTY | RIGHT_EMPTY`` (flags for interior nodes whose child is an empty
    leaf), the split's float32 bits, ``child``, ``count``."""
    axis = np.asarray(axis, np.int32)
    child = np.asarray(child, np.int32)
    count = np.asarray(count, np.int32)
    empty = (axis == LEAF) & (count == 0)
    word = axis.copy()
    inner = np.flatnonzero(axis != LEAF)
    left = child[inner]
    word[inner] |= np.where(empty[left], LEFT_EMPTY, 0) | np.where(empty[left + 1], RIGHT_EMPTY, 0)
    bits = np.asarray(split, np.float32).view(np.int32)
    return np.stack([word, bits, child, count], axis=1)


def stack_depth(tree: TreeArrays) -> int:
    """Traversal stack entries needed by a tree, bucketed so similar trees share a compile
    (at least 32: trees up to depth 30 share one; 16 entries instead cost nothing measurable)."""
    return bucket_size(tree.stats.depth + 2, 32)


def freeze(tree: TreeArrays, minimum: int = 1024, outside=(), prim_rows=None) -> FrozenTree:
    """Pad a NumPy tree to bucket sizes (powers of two, at least ``minimum`` nodes and leaf
    references) and move it to the device; ``outside``: the ids of primitives left out of the
    tree, which every ray tests besides it; ``prim_rows``: for a tree of one kind, the columns
    of the primitive rows that its test reads (by primitive id), which the traversal gathers
    instead of whole rows."""
    n, r = tree.num_nodes, tree.leaf_prims.shape[0]
    # Small trees all pad to the same sizes, so they share one compiled traversal.
    nb, rb = bucket_size(n, minimum), bucket_size(r, minimum)

    def pad(a, size, value, dtype):
        out = np.full(size, value, dtype)
        out[: a.shape[0]] = a
        return jax.device_put(out)  # (jnp.asarray would compile a program per shape)

    boxes = np.zeros((nb, 6), np.float64)
    boxes[:n] = node_boxes(tree)
    # Grow every box a little so that rays grazing a cell still enter it after rounding.
    extent = float(np.max(np.asarray(tree.hi) - np.asarray(tree.lo))) if n else 1.0
    slack = 1e-6 * max(extent, 1e-30) + 1e-6 * np.abs(boxes).max(initial=0.0)
    boxes[:n, :3] -= slack
    boxes[:n, 3:] += slack
    axis = np.full(nb, LEAF, np.int32)
    split = np.zeros(nb, np.float32)
    child = np.zeros(nb, np.int32)
    count = np.zeros(nb, np.int32)
    axis[:n], split[:n], child[:n], count[:n] = tree.axis, tree.split, tree.child, tree.count
    return FrozenTree(
        axis=jax.device_put(axis),
        split=jax.device_put(split),
        child=jax.device_put(child),
        count=jax.device_put(count),
        leaf_prims=pad(tree.leaf_prims, rb, 0, np.int32),
        lo=jax.device_put(np.asarray(tree.lo, np.float32)),
        hi=jax.device_put(np.asarray(tree.hi, np.float32)),
        box=jax.device_put(boxes.astype(np.float32)),
        nodes=jax.device_put(pack_nodes(axis, split, child, count)),
        outside=jax.device_put(np.asarray(outside, np.int32).reshape(-1)),
        prim_rows=jax.device_put(
            np.zeros((0, 0), np.float32) if prim_rows is None else np.asarray(prim_rows, np.float32)
        ),
    )


def node_boxes(tree: TreeArrays) -> Float[np.ndarray, "N 6"]:
    """The box of every node, (N, 6) rows (lo x, y, z, hi x, y, z), walking level by level."""
    n = tree.num_nodes
    boxes = np.zeros((n, 6), np.float64)
    boxes[0, :3], boxes[0, 3:] = tree.lo, tree.hi
    frontier = np.array([0], np.int64)
    while frontier.size:
        inner = frontier[tree.axis[frontier] != LEAF]
        if not inner.size:
            break
        ax = tree.axis[inner].astype(np.int64)
        split = tree.split[inner].astype(np.float64)
        left = tree.child[inner].astype(np.int64)
        right = left + 1
        boxes[left] = boxes[inner]
        boxes[right] = boxes[inner]
        boxes[left, 3 + ax] = np.minimum(boxes[left, 3 + ax], split)
        boxes[right, ax] = np.maximum(boxes[right, ax], split)
        frontier = np.concatenate([left, right])
    return boxes
