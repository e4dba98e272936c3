"""SAH kd-trees, built one level at a time in NumPy (paper section 3.2).

Split cost (Wald & Havran 2006 form): ``cost = lambda * (C_T + C_I (S_A/S_V N_A + S_B/S_V N_B))``
where ``lambda = empty_bonus`` (0.8) when one side holds no primitive and 1 otherwise. A node
becomes a leaf when its best split costs at least ``C_I * N`` (the cost of not splitting).

Candidate planes, per node, on all three axes:

* nodes with at most ``exact_below`` references: every reference's (clipped) lower and upper
  bound that lies strictly inside the node, with exact counts (a segmented sweep: the bounds of
  all such nodes are sorted once per axis under a key ``node + position``, and counts come from
  ``searchsorted``);
* larger nodes: min-max binning with ``clip(N // 2, 4, bins)`` equal bins per axis (a
  reference's lower bound is counted in the bin holding it, its upper bound likewise; the bin
  boundaries are the candidates). All binned nodes of a level share one ragged flat array.

Candidate positions are rounded to float32 before they are costed, and a candidate that rounds
onto the node's boundary is discarded. Classification is conservative (``lo <= split`` goes left,
``hi >= split`` goes right; see :mod:`jaxrt.build.bsp`). With ``clip_triangles`` a triangle that
straddles the plane is clipped to each half-space and its child bounds become the bounds of
that part intersected with its previous bounds ("perfect splits", made incrementally, one plane
per level); when the intersection is empty the triangle does not touch the child and is dropped.
Spheres keep their box clipped to the node box.
"""

from __future__ import annotations

import time

import numpy as np

from .bsp import LevelBuilder, Prepared, check_kwargs, default_depth, empty_tree, to_f32

__all__ = ["build_kd", "KD_DEFAULTS"]

#: Defaults of :func:`build_kd`.
#:
#: * ``traversal_cost=15, intersection_cost=20, empty_bonus=0.8``: Wald & Havran's constants.
#: * ``max_depth=None``: ``round(8 + 1.3 floor(log2 N))`` capped at 48 (pbrt-v3 / Mitsuba).
#: * ``min_prims=1``: nodes with at most one reference become leaves. (Left to the SAH, a single
#:   primitive still gets empty space cut off it while that removes more than half the area.)
#: * ``bins=32``: min-max bins per axis for large nodes; a node with N references gets
#:   ``clip(N // 2, 4, bins)`` bins (the binned work scales with nodes x bins; full 32 bins
#:   everywhere cost about 3x the time on the sphereflake for the same SAH cost).
#: * ``exact_below=4``: exact sweep over the primitive bounds for nodes with at most this many
#:   references (16 gave 3 % fewer nodes and the same SAH cost, at ~1.3x the build time).
#: * ``clip_triangles=True``: perfect splits for triangles.
KD_DEFAULTS = dict(
    traversal_cost=15.0,
    intersection_cost=20.0,
    empty_bonus=0.8,
    max_depth=None,
    min_prims=1,
    bins=32,
    exact_below=4,
    clip_triangles=True,
)


def _sah_cost(b, a, planes, lo, hi, sa, nl, nr):
    """Split costs of candidate planes on axis ``a``; planes, nl, nr: (K, C); boxes (3, K)."""
    e = hi - lo
    eb = e[(a + 1) % 3][:, None]
    ec = e[(a + 2) % 3][:, None]
    lo_a = lo[a][:, None]
    hi_a = hi[a][:, None]
    cross = eb * ec
    side = eb + ec
    sa_l = 2.0 * (cross + (planes - lo_a) * side)
    sa_r = 2.0 * (cross + (hi_a - planes) * side)
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = b.ct + b.ci * (sa_l * nl + sa_r * nr) / sa[:, None]
    cost = np.where((nl == 0) | (nr == 0), cost * b.empty_bonus, cost)
    valid = (planes > lo_a) & (planes < hi_a)
    return np.where(valid, cost, np.inf)


def _first_per_segment(cost, seg_start, seg_len):
    """Per segment of ``cost``: the minimum and the index of its first occurrence."""
    seg_min = np.minimum.reduceat(cost, seg_start)
    hit = np.flatnonzero(cost == np.repeat(seg_min, seg_len))
    seg = np.repeat(np.arange(seg_start.size), seg_len)[hit]
    first = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    return seg_min, hit[first]


def _choose_binned(b, nodes, nbk, n, node_lo, node_hi, sa, r_node, r_lo, r_hi):
    """Min-max binned SAH for ``nodes``, node i with ``nbk[i]`` bins per axis (a ragged layout:
    the bins of all nodes lie in one flat array, so that every node is handled at once)."""
    m = node_lo.shape[1]
    k = nodes.size
    f32 = np.float32
    local = np.full(m, -1, np.int64)
    local[nodes] = np.arange(k)
    ln_all = local[r_node]
    rsel = np.flatnonzero(ln_all >= 0)
    ln = ln_all[rsel]
    bstart = np.cumsum(nbk) - nbk
    total = int(nbk.sum())
    bin_node = np.repeat(np.arange(k), nbk)
    within = np.arange(total) - np.repeat(bstart, nbk)
    frac = ((within + 1) / np.repeat(nbk, nbk)).astype(f32)    # boundary after each bin
    not_last = within < np.repeat(nbk, nbk) - 1
    lo = node_lo[:, nodes]
    hi = node_hi[:, nodes]
    ext = hi - lo
    cnt = n[nodes]
    n_b = np.repeat(cnt.astype(f32), nbk)
    inv_sa_b = np.repeat((2.0 / sa[nodes]).astype(f32), nbk)
    ref_base = bstart[ln]
    nb_top = nbk[ln] - 1
    best = np.full(k, np.inf)
    best_axis = np.zeros(k, np.int64)
    best_frac = np.zeros(k)
    for a in range(3):
        ea = ext[a]
        scale = np.where(ea > 0, nbk / np.where(ea > 0, ea, 1.0), 0.0).astype(f32)
        off = lo[a].astype(f32)[ln]
        sc = scale[ln]
        bl = ((r_lo[a, rsel] - off) * sc).astype(np.int64)
        bh = ((r_hi[a, rsel] - off) * sc).astype(np.int64)
        np.clip(bl, 0, nb_top, out=bl)
        np.clip(bh, 0, nb_top, out=bh)
        hl = np.bincount(ref_base + bl, minlength=total)
        hh = np.bincount(ref_base + bh, minlength=total)
        cl = np.cumsum(hl)
        ch = np.cumsum(hh)
        nl = (cl - np.repeat(cl[bstart] - hl[bstart], nbk)).astype(f32)
        nr = n_b - (ch - np.repeat(ch[bstart] - hh[bstart], nbk)).astype(f32)
        e_b = np.repeat(ea.astype(f32), nbk)
        eb = ext[(a + 1) % 3]
        ec = ext[(a + 2) % 3]
        cross = np.repeat((eb * ec).astype(f32), nbk)
        side = np.repeat((eb + ec).astype(f32), nbk)
        w = frac * e_b
        cost = (cross + w * side) * nl
        cost += (cross + (e_b - w) * side) * nr
        cost *= inv_sa_b * f32(b.ci)
        cost += f32(b.ct)
        cost[(nl == 0) | (nr == 0)] *= f32(b.empty_bonus)
        cost[~not_last | (e_b <= 0)] = np.inf
        c_min, at = _first_per_segment(cost, bstart, nbk)
        better = c_min < best
        best = np.where(better, c_min, best)
        best_axis = np.where(better, a, best_axis)
        best_frac = np.where(better, frac[at], best_frac)
    rows = np.arange(k)
    blo = lo[best_axis, rows]
    bhi = hi[best_axis, rows]
    split = to_f32(blo + (bhi - blo) * best_frac.astype(np.float64))
    best = np.where((split > blo) & (split < bhi), best, np.inf)
    return best, best_axis, split


def _choose_exact(b, nodes, n, node_lo, node_hi, sa, r_node, r_lo, r_hi):
    m = node_lo.shape[1]
    k = nodes.size
    local = np.full(m, -1, np.int64)
    local[nodes] = np.arange(k)
    ln_all = local[r_node]
    rsel = np.flatnonzero(ln_all >= 0)
    ln = ln_all[rsel]                      # non-decreasing: refs are sorted by node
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
            cost = b.ct + b.ci * 2.0 * (sa_l * nl + sa_r * nr) * inv_sa
            cost = np.where((nl == 0) | (nr == 0), cost * b.empty_bonus, cost)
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


def _choose_sah(b, cand, n, node_lo, node_hi, sa, r_node, r_lo, r_hi):
    nc = n[cand]
    best = np.full(cand.size, np.inf)
    axis = np.zeros(cand.size, np.int64)
    split = np.zeros(cand.size)
    # Exact sweep for small nodes; binning above, with N / 2 bins (at least 4, at most
    # ``bins``): the binned work scales with nodes x bins, so small nodes get few bins.
    exact = nc <= b.exact_below
    nbk = np.minimum(b.bins, np.maximum(4, nc // 2))
    for mask, fn, extra in ((exact, _choose_exact, ()), (~exact, _choose_binned, None)):
        pos = np.flatnonzero(mask)
        if pos.size:
            args = () if extra is not None else (nbk[pos],)
            c, a, s = fn(b, cand[pos], *args, n, node_lo, node_hi, sa, r_node, r_lo, r_hi)
            best[pos], axis[pos], split[pos] = c, a, s
    ok = best < b.ci * nc
    return axis, split, ok


def build_kd(scene, **kwargs):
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
        clip_triangles: clip straddling triangles to the split plane ("perfect splits").

    Returns:
        The :class:`~jaxrt.tree.TreeArrays` (stats.kind = "kd").

    Raises:
        TypeError: for an unknown keyword.
    """
    t0 = time.perf_counter()
    params = check_kwargs("build_kd", kwargs, KD_DEFAULTS)
    prep = Prepared(scene)
    n = prep.num_prims
    if params["max_depth"] is None:
        params["max_depth"] = default_depth(n)
    if params["bins"] < 2:
        raise ValueError("bins must be at least 2")
    if n == 0:
        return empty_tree(prep, "kd", params, t0)
    builder = LevelBuilder(prep, max_depth=params["max_depth"], min_prims=params["min_prims"],
                           clip_triangles=params["clip_triangles"], max_no_progress=None,
                           traversal_cost=params["traversal_cost"],
                           intersection_cost=params["intersection_cost"])
    builder.empty_bonus = float(params["empty_bonus"])
    builder.bins = int(params["bins"])
    builder.exact_below = int(params["exact_below"])
    tree = builder.run(_choose_sah)
    tree.stats.kind = "kd"
    tree.stats.params = params
    tree.stats.build_seconds = time.perf_counter() - t0
    return tree
