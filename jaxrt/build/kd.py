"""SAH kd-trees, built one level at a time in NumPy (paper section 3.2).

Split cost (Wald & Havran 2006 form): ``cost = lambda * (C_T + C_I (S_A/S_V N_A + S_B/S_V N_B))``
where ``lambda = empty_bonus`` (0.8) when one side holds no primitive and 1 otherwise. A node
becomes a leaf when its best split costs at least ``C_I * N`` (the cost of not splitting).

Candidate planes, per node, on all three axes:

* nodes with at most ``exact_below`` references: every reference's (clipped) lower and upper
  bound that lies strictly inside the node, with exact counts (a segmented sweep: the bounds of
  all such nodes are sorted once per axis under a key ``node + position``, and counts come from
  ``searchsorted``);
* larger nodes: min-max binning with ``bins`` equal bins per axis (a reference's lower bound is
  counted in the bin holding it, its upper bound likewise; the bin boundaries are the
  candidates).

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
#: * ``min_prims=1``: nodes with at most one reference become leaves without costing splits
#:   (the SAH would still cut empty space off single primitives; that costs many nodes for
#:   little: see the report in the benchmarks).
#: * ``bins=32``: min-max bins per axis for nodes above ``exact_below`` references.
#: * ``exact_below=16``: exact sweep over the primitive bounds for nodes with at most this many
#:   references.
#: * ``clip_triangles=True``: perfect splits for triangles.
KD_DEFAULTS = dict(
    traversal_cost=15.0,
    intersection_cost=20.0,
    empty_bonus=0.8,
    max_depth=None,
    min_prims=1,
    bins=32,
    exact_below=16,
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


def _choose_binned(b, nodes, n, node_lo, node_hi, sa, r_node, r_lo, r_hi, nb):
    m = node_lo.shape[1]
    k = nodes.size
    local = np.full(m, -1, np.int64)
    local[nodes] = np.arange(k)
    ln_all = local[r_node]
    rsel = np.flatnonzero(ln_all >= 0)
    ln = ln_all[rsel]
    lo = node_lo[:, nodes]
    hi = node_hi[:, nodes]
    ext = hi - lo
    cnt = n[nodes][:, None]
    sa_k = sa[nodes]
    frac = np.arange(1, nb) / nb
    best = np.full(k, np.inf)
    best_axis = np.zeros(k, np.int64)
    best_split = np.zeros(k)
    rows = np.arange(k)
    for a in range(3):
        ea = ext[a]
        scale = np.where(ea > 0, nb / np.where(ea > 0, ea, 1.0), 0.0)
        base = ln * nb
        off = lo[a][ln]
        sc = scale[ln]
        bl = np.clip(((r_lo[a, rsel] - off) * sc).astype(np.int64), 0, nb - 1)
        bh = np.clip(((r_hi[a, rsel] - off) * sc).astype(np.int64), 0, nb - 1)
        hl = np.bincount(base + bl, minlength=k * nb).reshape(k, nb)
        hh = np.bincount(base + bh, minlength=k * nb).reshape(k, nb)
        nl = np.cumsum(hl, axis=1)[:, :-1]
        nr = cnt - np.cumsum(hh, axis=1)[:, :-1]
        planes = to_f32(lo[a][:, None] + ea[:, None] * frac)
        cost = _sah_cost(b, a, planes, lo, hi, sa_k, nl, nr)
        j = np.argmin(cost, axis=1)
        c = cost[rows, j]
        better = c < best
        best = np.where(better, c, best)
        best_axis = np.where(better, a, best_axis)
        best_split = np.where(better, planes[rows, j], best_split)
    return best, best_axis, best_split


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
    # Exact sweep for small nodes; binning above, with bins = the power of two >= N (at least
    # 4, at most ``bins``): the binned work scales with nodes x bins, not with references.
    groups = [(nc <= b.exact_below, _choose_exact, ())]
    nbins = np.minimum(b.bins, np.maximum(4, 1 << np.ceil(np.log2(np.maximum(nc, 1))).astype(np.int64)))
    for nb in np.unique(nbins[nc > b.exact_below]):
        groups.append(((nc > b.exact_below) & (nbins == nb), _choose_binned, (int(nb),)))
    for mask, fn, extra in groups:
        pos = np.flatnonzero(mask)
        if pos.size:
            c, a, s = fn(b, cand[pos], n, node_lo, node_hi, sa, r_node, r_lo, r_hi, *extra)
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
        bins: min-max bins per axis for nodes with more than ``exact_below`` references.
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
