"""SAH kd-trees, built one level at a time in NumPy (paper section 3.2).

Split cost (Wald & Havran 2006 form, :class:`~jaxrt.builders._level.SahCost`):
``cost = lambda * (C_T + C_I (S_A/S_V N_A + S_B/S_V N_B))`` where ``lambda = empty_bonus`` (0.8)
when one side holds no primitive and 1 otherwise. A node becomes a leaf when its best split
costs at least ``C_I * N`` (the cost of not splitting).

Candidate planes, per node, on all three axes:

* nodes with at most ``exact_below`` references: every reference's (clipped) lower and upper
  bound that lies strictly inside the node, with exact counts (up to ``DENSE_MAX`` references:
  all-pairs comparisons in a dense (node, slot) layout padded to a power of two; above that a
  segmented sweep: the bounds are sorted once per axis under a key ``node + position``, and
  counts come from ``searchsorted``);
* larger nodes: min-max binning (only on the longest axis for nodes with at most
  ``longest_axis_below`` references) with ``clip(N // 2, 4, bins)`` equal bins per axis (a
  reference's lower bound is counted in the bin holding it, its upper bound likewise; the bin
  boundaries are the candidates). All binned nodes of a level share one ragged flat array.

Candidate positions are rounded to float32 before they are costed, and a candidate that rounds
onto the node's boundary is discarded. Classification is conservative (``lo <= split`` goes left,
``hi >= split`` goes right; see :mod:`jaxrt.builders._level`). With ``clip_triangles`` a
triangle that straddles the plane is clipped to each half-space and its child bounds become the
bounds of that part intersected with its previous bounds ("perfect splits", made incrementally,
one plane per level); when the intersection is empty the triangle does not touch the child and
is dropped. Spheres keep their box clipped to the node box.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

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

__all__ = ["build_kd", "KD_DEFAULTS"]

#: Exact nodes up to this many references use the dense all-pairs count; larger ones the sort.
DENSE_MAX = 16

#: The binned SAH runs over blocks of consecutive nodes of about this many references.
BINNED_BLOCK = 131072

#: Defaults of :func:`build_kd`.
#:
#: * ``traversal_cost=15, intersection_cost=20, empty_bonus=0.8``: Wald & Havran's constants.
#: * ``max_depth=None``: ``round(8 + 1.3 floor(log2 N))`` capped at 48 (pbrt-v3 / Mitsuba).
#: * ``min_prims=4``: nodes with at most four references become leaves (the paper's "minimum
#:   number of objects"). Left to the SAH (1), splits of such nodes made 4 % of the
#:   sphereflake's nodes, and the exact sweep that chose them cost more than they save with
#:   rays one by one (the measurements, and those of 6 and 8, which build faster but trace
#:   more iterations: ``docs/performance.md``, "The KD builder").
#: * ``bins=32``: min-max bins per axis for large nodes; a node with N references gets
#:   ``clip(N // 2, 4, bins)`` bins (the binned work scales with nodes x bins; full 32 bins
#:   everywhere cost about 3x the time on the sphereflake for the same SAH cost).
#: * ``exact_below=4``: exact sweep over the primitive bounds for nodes with at most this many
#:   references (16 gave 3 % fewer nodes and the same SAH cost, at ~1.3x the build time). With
#:   ``min_prims=4`` every node that may split is binned; ``min_prims=1`` builds the trees of
#:   the previous defaults bit for bit.
#: * ``longest_axis_below=32``: binned nodes with at most this many references bin only their
#:   longest axis (about half the split-selection time on the sphereflake; SAH cost +0.6 % there,
#:   +0.1 % on the tree scene; longest-axis-only everywhere costs +24 % / +7 %).
#: * ``sample=4096``: a block of binned nodes that all hold at least twice this many references
#:   bins a sample of them (every k-th, at least this many per node; counts scaled back, and a
#:   side is empty only where no reference lies): the sphereflake's build 1.87 -> 1.69 s with
#:   the same SAH cost, the tree scene's tree unchanged. 0 bins every reference.
#: * ``clip_triangles=True``: perfect splits for triangles.
KD_DEFAULTS = dict(
    traversal_cost=15.0,
    intersection_cost=20.0,
    empty_bonus=0.8,
    max_depth=None,
    min_prims=4,
    bins=32,
    exact_below=4,
    longest_axis_below=32,
    sample=4096,
    clip_triangles=True,
)


def _sample_stride(k: int) -> int:
    """A sampling stride of about ``k`` that is odd and no multiple of 3 (so that it does not
    follow a scene's 2-, 3- or 9-fold order, such as the sphereflake's nine children)."""
    k = max(1, int(k))
    while k > 1 and (k % 2 == 0 or k % 3 == 0):
        k -= 1
    return k


def _seg_argmin(cost, seg_start):
    """Per segment of ``cost`` (float32, positive or +inf; segments start at ``seg_start``,
    non-empty, in order): the minimum and the index of its first occurrence.

    One ``reduceat`` over int64 keys, a cost's bits above its index: the bits of positive
    floats order as the floats do, so the smallest key holds the minimum and, among equal
    minima, the first index."""
    key = cost.view(np.int32).astype(np.int64)
    key <<= 32
    key |= np.arange(cost.size)
    low = np.minimum.reduceat(key, seg_start)
    return (low >> 32).astype(np.int32).view(np.float32), low & 0xFFFFFFFF


class _Sample(NamedTuple):
    """What binning a sample of each node's references keeps of all of them (see
    :func:`_sample_refs`)."""

    weight: np.ndarray  # (K,) float32: the node's references per sampled reference
    min_lo: np.ndarray  # (3, K): the lowest lower bound of all the node's references
    max_hi: np.ndarray  # (3, K): the highest upper bound of all the node's references


class _Sampled(NamedTuple):
    """The references a block bins: the sampled counts per node of the block, the sampled
    (3, R') bounds and what the sample keeps of all of them."""

    n: np.ndarray
    r_lo: np.ndarray
    r_hi: np.ndarray
    full: _Sample


class _Segments(NamedTuple):
    """The ragged flat layout of :func:`_choose_binned`: one *segment* per binned (node, axis)
    pair, node-major and axis-minor, of ``nb + 1`` count slots each."""

    node: np.ndarray  # (S,) the segment's node (index into the binned nodes)
    axis: np.ndarray  # (S,) the axis it bins
    first: np.ndarray  # (K,) each node's first segment
    one: np.ndarray  # (K,) bool: the node bins only its longest axis
    longest: np.ndarray  # (K,) each node's longest axis
    nb: np.ndarray  # (S,) bins
    slots: np.ndarray  # (S,) count slots, nb + 1 (the last catches bounds at the upper face)
    start: np.ndarray  # (S,) the segment's first slot
    total: int  # slots in all
    ext: np.ndarray  # (S,) the node's extent along the axis
    scale: np.ndarray  # (S,) float32: bins per unit length (0 for a flat extent)


def _choose_binned(
    sah: SahCost, nodes, nbk, nax, n, node_lo, node_hi, sa, r_lo, r_hi, stride: int = 1
):
    """Min-max binned SAH for ``nodes`` (node i: ``nbk[i]`` bins on ``nax[i]`` axes: all
    three, or only its longest one when ``nax[i] == 1``).

    ``stride`` > 1 bins every ``stride``-th reference only (a sample of each node, in the
    references' order) and scales each node's counts to its number of references; a side is
    empty (for the empty-space bonus) only where no reference of the node lies, sampled or not.

    Everything is one ragged flat layout: a *segment* is one (node, axis) pair with
    ``nbk + 1`` count slots (the last one catches bounds at the node's upper face), so that one
    ``bincount`` per bound and axis counts every bin of the level. ``r_lo``/``r_hi``: the
    (3, R) float32 reference bounds. The costs are float32, computed in place.
    """
    lo = node_lo[:, nodes]
    hi = node_hi[:, nodes]
    # Sample the references (large nodes only: every ``stride``-th one)
    full = None
    if stride > 1:
        n, r_lo, r_hi, full = _sample_refs(nodes, n, r_lo, r_hi, stride)
    # Lay out one segment of count slots per binned (node, axis)
    ext = hi - lo
    seg = _segments(nodes.size, nbk, nax, ext)
    cnt = n[nodes]
    # Bin the bounds, then sweep the bins: references on each side of every boundary
    hist = _bin_counts(seg, lo, cnt, nodes, n, r_lo, r_hi)
    nl, nr, within = _side_counts(hist, seg, cnt[seg.node])
    del hist
    if full is not None:
        _scale_sampled(nl, nr, within, seg, lo, full)
    # Cost every boundary and choose each node's cheapest
    cost, frac = _boundary_costs(sah, seg, ext, within, nl, nr, sa[nodes])
    return _cheapest(cost, frac, seg, lo, hi)


def _sample_refs(nodes, n, r_lo, r_hi, stride: int) -> _Sampled:
    """Sample every ``stride``-th reference of the block for :func:`_choose_binned`.

    Node i's references are [start, end) of the block; its sample the multiples of ``stride``
    in that range. Each node's extreme bounds come from all of them."""
    end = np.cumsum(n)
    start = end - n
    sampled = (end + stride - 1) // stride - (start + stride - 1) // stride
    # Segments [start, end) of the binned nodes only (others of the block lie between).
    at = np.stack([start[nodes], end[nodes]], axis=1).reshape(-1)
    if at[-1] == r_lo.shape[1]:
        at = at[:-1]  # the last segment runs to the end
    full = _Sample(
        (n[nodes] / sampled[nodes]).astype(np.float32),
        np.minimum.reduceat(r_lo, at, axis=1)[:, 0::2],
        np.maximum.reduceat(r_hi, at, axis=1)[:, 0::2],
    )
    return _Sampled(sampled, r_lo[:, ::stride], r_hi[:, ::stride], full)


def _segments(k: int, nbk, nax, ext) -> _Segments:
    """The segments of ``k`` nodes with ``nbk`` bins on ``nax`` axes and (3, K) extents."""
    longest = np.argmax(ext, axis=0)
    # Segments: node-major, axis-minor.
    seg_node = np.repeat(np.arange(k), nax)
    first_seg = np.cumsum(nax) - nax
    seg_axis = np.arange(seg_node.size) - np.repeat(first_seg, nax)
    one = nax == 1
    seg_axis[first_seg[one]] = longest[one]
    s_nb = nbk[seg_node]
    s_len = s_nb + 1
    s_start = np.cumsum(s_len) - s_len
    total = int(s_start[-1] + s_len[-1])
    s_ext = ext[seg_axis, seg_node]
    s_scale = np.where(s_ext > 0, s_nb / np.where(s_ext > 0, s_ext, 1.0), 0.0).astype(np.float32)
    return _Segments(
        seg_node, seg_axis, first_seg, one, longest, s_nb, s_len, s_start, total, s_ext, s_scale
    )


def _bin_counts(seg: _Segments, lo, cnt, nodes, n, r_lo, r_hi):
    """How many lower bounds, then upper bounds, fall in each slot of ``seg``: (2 total,).

    Per axis, the references of the nodes that bin it (a mask over the block's references,
    which are sorted by node) are binned into their segment's slots: one key per (reference,
    binned axis, bound), the lower bounds' keys first, then the upper bounds' (offset by
    ``total``), counted by a single ``bincount``."""
    f32 = np.float32
    total = seg.total
    seg_of = np.repeat(seg.first[None, :], 3, axis=0) + np.where(seg.one, 0, np.arange(3)[:, None])
    uses = ~seg.one[None, :] | (np.arange(3)[:, None] == seg.longest[None, :])
    m = n.size
    refs = r_lo.shape[1]
    sels = [np.flatnonzero(uses[a]) for a in range(3)]
    sizes = [int(cnt[sel].sum()) for sel in sels]
    half = sum(sizes)
    keys = np.empty(2 * half, np.int64)
    at = 0
    for a in range(3):
        sel, size = sels[a], sizes[a]
        if not size:
            continue
        c = cnt[sel]
        sg = seg_of[a, sel]
        off = np.repeat(lo[a, sel].astype(f32), c)
        sc = np.repeat(seg.scale[sg], c)
        base = np.repeat(seg.start[sg], c)
        if size == refs:  # every reference of the level: no selection
            rmask = None
        else:
            gmask = np.zeros(m, bool)
            gmask[nodes[sel]] = True
            rmask = np.repeat(gmask, n)
        for rows, first_key, shift in ((r_lo, at, 0), (r_hi, half + at, total)):
            t = rows[a] - off if rmask is None else np.subtract(rows[a][rmask], off)
            t *= sc
            key = keys[first_key : first_key + size]
            np.copyto(key, t, casting="unsafe")  # truncation: t >= 0
            key += base
            if shift:
                key += shift
        at += size
        del t, off, sc, base, rmask
    return np.bincount(keys, minlength=2 * total)


def _side_counts(h, seg: _Segments, s_cnt):
    """Prefix sweeps over the slots' counts ``h`` (:func:`_bin_counts`): per slot, the float32
    references left and right of the boundary after it, and the slot's index in its segment.
    ``s_cnt``: each segment's node's references."""
    total, s_len, first = seg.total, seg.slots, seg.start
    hl, hh = h[:total], h[total:]
    # Counts at the boundary after each slot.
    cl = np.cumsum(hl)
    ch = np.cumsum(hh)
    nl = (cl - np.repeat(cl[first] - hl[first], s_len)).astype(np.float32)
    nr = (np.repeat(s_cnt, s_len) - (ch - np.repeat(ch[first] - hh[first], s_len))).astype(
        np.float32
    )
    within = np.arange(total) - np.repeat(seg.start, s_len)
    return nl, nr, within


def _scale_sampled(nl, nr, within, seg: _Segments, lo, full: _Sample) -> None:
    """Scale a sample's side counts ``nl``, ``nr`` to all references, in place; a side the
    sample saw empty keeps one reference unless no reference of the node lies there (the slot
    of its lowest lower bound, and of its highest upper bound, binned as the keys are)."""
    s_len = seg.slots
    weight, min_lo, max_hi = full
    w = np.repeat(weight[seg.node], s_len)
    nl *= w
    nr *= w
    off = lo[seg.axis, seg.node].astype(np.float32)
    b_lo = ((min_lo[seg.axis, seg.node] - off) * seg.scale).astype(np.int64)
    b_hi = ((max_hi[seg.axis, seg.node] - off) * seg.scale).astype(np.int64)
    nl[(nl == 0) & (within >= np.repeat(b_lo, s_len))] = 1.0
    nr[(nr == 0) & (within < np.repeat(b_hi, s_len))] = 1.0


def _boundary_costs(sah: SahCost, seg: _Segments, ext, within, nl, nr, node_sa):
    """The float32 SAH cost of splitting at every slot's upper boundary (+inf at the last
    boundary of a segment and across a flat extent), and the boundary's fraction of the
    extent. ``node_sa``: the nodes' surface areas."""
    f32 = np.float32
    s_len, seg_axis, seg_node = seg.slots, seg.axis, seg.node
    frac = ((within + 1) / np.repeat(seg.nb, s_len)).astype(f32)
    e_a = seg.ext
    e_b = ext[(seg_axis + 1) % 3, seg_node]
    e_c = ext[(seg_axis + 2) % 3, seg_node]
    cross = np.repeat((e_b * e_c).astype(f32), s_len)
    side = np.repeat((e_b + e_c).astype(f32), s_len)
    e_a32 = np.repeat(e_a.astype(f32), s_len)
    wpos = frac * e_a32
    # Half areas of the children at each boundary, cross + position * side, in place (the
    # right child's reuses e_a32: (e_a - wpos) * side + cross).
    area_l = wpos * side
    area_l += cross
    area_r = e_a32
    area_r -= wpos
    area_r *= side
    area_r += cross
    factor = np.repeat(sah.half_area_factor(node_sa).astype(f32)[seg_node], s_len)
    cost = sah.split(area_l, nl, area_r, nr, factor=factor, out=area_l)
    bad = within >= np.repeat(seg.nb - 1, s_len)
    bad |= np.repeat(e_a <= 0, s_len)
    cost[bad] = np.inf
    return cost, frac


def _cheapest(cost, frac, seg: _Segments, lo, hi):
    """Each node's cheapest boundary over its segments: (best cost, +inf where the float32
    plane falls on the node's boundary; axis; split position)."""
    best, at = _seg_argmin(cost, seg.start[seg.first])
    s = np.searchsorted(seg.start, at, "right") - 1
    axis = seg.axis[s]
    rows = np.arange(seg.first.size)
    blo = lo[axis, rows]
    bhi = hi[axis, rows]
    split = to_f32(blo + (bhi - blo) * frac[at].astype(np.float64))
    best = np.where((split > blo) & (split < bhi), best.astype(np.float64), np.inf)
    return best, axis, split


def _choose_dense(sah: SahCost, nodes, n, start, node_lo, node_hi, sa, box_lo, box_hi, p):
    """Exact SAH over every bound of every reference (all three axes) for nodes with at most
    ``p`` references, in a dense (3, K, p) layout (padding: lower +inf, upper -inf)."""
    k = nodes.size
    r = box_lo.size // 3
    cnt = n[nodes]
    tot = int(cnt.sum())
    loc = np.repeat(np.arange(k) * p - np.cumsum(cnt) + cnt, cnt) + np.arange(tot)
    ref = np.repeat(start[nodes] - np.cumsum(cnt) + cnt, cnt) + np.arange(tot)
    dlo = np.full((3, k * p), np.inf, np.float32)
    dhi = np.full((3, k * p), -np.inf, np.float32)
    for a in range(3):
        dlo[a, loc] = box_lo[a * r + ref]
        dhi[a, loc] = box_hi[a * r + ref]
    dlo = dlo.reshape(3, k, p)
    dhi = dhi.reshape(3, k, p)
    cand = np.concatenate([dlo, dhi], axis=2)  # (3, K, 2p)
    # Counts by a loop over the p slots (a reduction over a short last axis is slow).
    nl = np.zeros(cand.shape, np.int16)
    nr = np.zeros(cand.shape, np.int16)
    for j in range(p):
        nl += dlo[:, :, j : j + 1] <= cand
        nr += dhi[:, :, j : j + 1] >= cand
    lo = node_lo[:, nodes]
    hi = node_hi[:, nodes]
    ext = hi - lo
    c = cand.astype(np.float64)
    cost = np.empty((3, k, 2 * p))
    node_sa = sa[nodes][:, None]
    for a in range(3):
        eb = ext[(a + 1) % 3][:, None]
        ec = ext[(a + 2) % 3][:, None]
        cross, side = eb * ec, eb + ec
        sa_l = cross + (c[a] - lo[a][:, None]) * side
        sa_r = cross + (hi[a][:, None] - c[a]) * side
        with np.errstate(invalid="ignore"):  # padding slots: inf * 0
            ca = sah.split(sa_l, nl[a], sa_r, nr[a], node_area=node_sa, out=sa_l)
        ok = (c[a] > lo[a][:, None]) & (c[a] < hi[a][:, None])
        cost[a] = np.where(ok, ca, np.inf)
    flat = cost.transpose(1, 0, 2).reshape(k, 6 * p)
    j = np.argmin(flat, axis=1)
    rows = np.arange(k)
    best = flat[rows, j]
    axis = j // (2 * p)
    split = c.transpose(1, 0, 2).reshape(k, 6 * p)[rows, j]
    return best, axis, np.where(np.isfinite(split), split, 0.0)


def _choose_exact(sah: SahCost, nodes, n, node_lo, node_hi, sa, r_node, r_lo, r_hi):
    """Exact SAH over every bound of every reference (all three axes) for ``nodes``: the
    segmented sort-based sweep (counts from ``searchsorted`` on sorted node + position keys)."""
    m = node_lo.shape[1]
    k = nodes.size
    local = np.full(m, -1, np.int64)
    local[nodes] = np.arange(k)
    ln_all = local[r_node]
    rsel = np.flatnonzero(ln_all >= 0)
    ln = ln_all[rsel]  # non-decreasing: refs are sorted by node
    cnt = n[nodes]
    start = np.cumsum(cnt) - cnt
    lo = node_lo[:, nodes]
    hi = node_hi[:, nodes]
    ext = hi - lo
    r = rsel.size
    costs = np.empty((r, 6))
    values = np.empty((r, 6))
    key_base = 2.0 * ln
    st = np.repeat(start, cnt)
    n_r = np.repeat(cnt, cnt).astype(np.float64)
    inv_sa = np.repeat(1.0 / sa[nodes], cnt)
    for a in range(3):
        ea = ext[a]
        inv = np.where(ea > 0, 1.0 / np.where(ea > 0, ea, 1.0), 0.0)
        off = np.repeat(lo[a], cnt)
        top = np.repeat(hi[a], cnt)
        e_r = np.repeat(ea, cnt)
        iv = np.repeat(inv, cnt)
        eb = ext[(a + 1) % 3]
        ec = ext[(a + 2) % 3]
        cross = np.repeat(eb * ec, cnt)
        side = np.repeat(eb + ec, cnt)
        # Sorted (node, position) keys of the lower and upper bounds. Sorting keeps each node's
        # block in place, so row p of a sorted array still belongs to node ln[p].
        sorted_lo = np.sort(key_base + np.clip((r_lo[a, rsel] - off) * iv, 0.0, 1.0))
        sorted_hi = np.sort(key_base + np.clip((r_hi[a, rsel] - off) * iv, 0.0, 1.0))
        for col, keys in ((2 * a, sorted_lo), (2 * a + 1, sorted_hi)):
            # Candidate planes: the bounds (recovered from the keys), rounded to float32.
            c = to_f32(off + (keys - key_base) * e_r)
            nl = np.searchsorted(sorted_lo, keys, "right") - st
            nr = n_r - (np.searchsorted(sorted_hi, keys, "left") - st)
            sa_l = cross + (c - off) * side
            sa_r = cross + (top - c) * side
            cost = sah.split(sa_l, nl, sa_r, nr, inv_node_area=inv_sa, out=sa_l)
            costs[:, col] = np.where((c > off) & (c < top), cost, np.inf)
            values[:, col] = c
    j = np.argmin(costs, axis=1)
    rows = np.arange(r)
    cmin = costs[rows, j]
    node_min = np.minimum.reduceat(cmin, start)
    hit = np.flatnonzero(cmin == np.repeat(node_min, cnt))
    _, first = np.unique(ln[hit], return_index=True)
    pick = hit[first]
    return node_min, j[pick] // 2, values[pick, j[pick]]


@dataclasses.dataclass(frozen=True)
class SahSplits:
    """The kd-tree's split selection (a :data:`~jaxrt.builders._level.Chooser`).

    Attributes:
        sah: the cost model.
        bins: most min-max bins per axis (at least 2).
        exact_below: nodes with at most this many references get an exact sweep.
        longest_axis_below: binned nodes with at most this many references bin their longest
            axis only.
        sample: a block of binned nodes that all hold at least twice this many references
            bins every k-th of them, at least this many per node (0: all of them).
    """

    sah: SahCost
    bins: int
    exact_below: int
    longest_axis_below: int
    sample: int = 0

    def __post_init__(self):
        for name in ("bins", "exact_below", "longest_axis_below", "sample"):
            object.__setattr__(self, name, int(getattr(self, name)))
        if self.bins < 2:
            raise ValueError("bins must be at least 2")
        if self.sample < 0:
            raise ValueError("sample must be 0 (off) or positive")

    def __call__(self, level, cand, sa):
        n, node_lo, node_hi, r_node = level.n, level.lo, level.hi, level.r_node
        r_lo, r_hi = level.r_lo, level.r_hi
        nc = n[cand]
        start = np.cumsum(n) - n
        box_lo = r_lo.reshape(-1)
        box_hi = r_hi.reshape(-1)
        best = np.full(cand.size, np.inf)
        axis = np.zeros(cand.size, np.int64)
        split = np.zeros(cand.size)

        def put(pos, res):
            best[pos], axis[pos], split[pos] = res

        exact = nc <= self.exact_below
        # Exact SAH: dense all-pairs counts for small nodes (padded to a power of two), the
        # segmented sort-based sweep above DENSE_MAX references.
        p = 2
        while True:
            pos = np.flatnonzero(exact & (nc <= p) & (nc > p // 2 if p > 2 else True))
            if pos.size:
                # Chunks of at most ~2^22 (node, candidate, reference) triples per axis.
                step = max(1, (1 << 22) // (2 * p * p))
                for c0 in range(0, pos.size, step):
                    q = pos[c0 : c0 + step]
                    put(
                        q,
                        _choose_dense(
                            self.sah, cand[q], n, start, node_lo, node_hi, sa, box_lo, box_hi, p
                        ),
                    )
            if p >= DENSE_MAX:
                break
            p *= 2
        pos = np.flatnonzero(exact & (nc > DENSE_MAX))
        if pos.size:
            put(
                pos, _choose_exact(self.sah, cand[pos], n, node_lo, node_hi, sa, r_node, r_lo, r_hi)
            )
        # Binned SAH above, with N / 2 bins (at least 4, at most ``bins``): the binned work
        # scales with nodes x bins, so small nodes get few bins. Nodes with at most
        # ``longest_axis_below`` references bin only their longest axis.
        pos = np.flatnonzero(~exact)
        if pos.size:
            nbk = np.minimum(self.bins, np.maximum(4, nc[pos] // 2))
            nax = np.where(nc[pos] <= self.longest_axis_below, 1, 3)
            # In blocks of consecutive nodes holding about BINNED_BLOCK references, so that a
            # block's temporaries stay in the cache from one pass over them to the next.
            nodes = cand[pos]
            bid = (np.cumsum(nc[pos]) - nc[pos]) // BINNED_BLOCK
            cuts = np.r_[np.flatnonzero(np.diff(bid)) + 1, pos.size]
            i0 = 0
            for i1 in cuts:
                j0, j1 = nodes[i0], nodes[i1 - 1] + 1
                s0, s1 = start[j0], start[j1 - 1] + n[j1 - 1]
                # A block of large nodes only bins a sample, of at least ``sample`` per node.
                fewest = int(nc[pos[i0:i1]].min())
                stride = 1
                if self.sample and fewest >= 2 * self.sample:
                    stride = _sample_stride(fewest // self.sample)
                put(
                    pos[i0:i1],
                    _choose_binned(
                        self.sah,
                        nodes[i0:i1] - j0,
                        nbk[i0:i1],
                        nax[i0:i1],
                        n[j0:j1],
                        node_lo[:, j0:j1],
                        node_hi[:, j0:j1],
                        sa[j0:j1],
                        r_lo[:, s0:s1],
                        r_hi[:, s0:s1],
                        stride,
                    ),
                )
                i0 = i1
        # Split only where the best split is cheaper than the leaf.
        ok = best < self.sah.leaf(nc)
        return axis, split, ok


def build_kd(scene, **kwargs) -> TreeArrays:
    """Build an SAH kd-tree (paper 3.2) for ``scene``.

    Keyword arguments (defaults in :data:`KD_DEFAULTS`):
        traversal_cost, intersection_cost: C_T and C_I of the SAH.
        empty_bonus: factor applied to a split's cost when one side is empty.
        max_depth: deepest allowed leaf depth (root = 0); None means
            ``round(8 + 1.3 floor(log2 N))`` capped at 48.
        min_prims: nodes with at most this many references become leaves.
        bins: most min-max bins per axis for nodes with more than ``exact_below`` references
            (a node with N references gets ``clip(N // 2, 4, bins)``).
        exact_below: nodes with at most this many references use an exact sweep.
        longest_axis_below: binned nodes with at most this many references consider only
            their longest axis (0: all three axes everywhere).
        sample: binned nodes of at least twice this many references bin a sample of at least
            this many of them (0: every reference).
        clip_triangles: clip straddling triangles to the split plane ("perfect splits").

    Returns:
        The :class:`~jaxrt.tree.TreeArrays` (``stats.kind == "kd"``).

    Raises:
        TypeError: for an unknown keyword.
        ValueError: for ``bins < 2``, a negative ``sample``, a negative or non-finite
            traversal_cost, an intersection_cost that is not positive and finite, or an
            empty_bonus outside (0, 1].
    """
    t0 = time.perf_counter()
    params = check_kwargs("build_kd", kwargs, KD_DEFAULTS)
    splits = SahSplits(
        SahCost(params["traversal_cost"], params["intersection_cost"], params["empty_bonus"]),
        bins=params["bins"],
        exact_below=params["exact_below"],
        longest_axis_below=params["longest_axis_below"],
        sample=params["sample"],
    )
    prep = Prepared(scene)
    n = prep.num_prims
    if params["max_depth"] is None:
        params["max_depth"] = default_depth(n)
    if n == 0:
        tree = empty_tree(prep)
    else:
        builder = LevelBuilder(
            prep,
            splits,
            cost=splits.sah,
            max_depth=params["max_depth"],
            min_prims=params["min_prims"],
            clip_triangles=params["clip_triangles"],
        )
        tree = builder.run()
    return tree.finish(kind="kd", params=params, build_seconds=time.perf_counter() - t0)
