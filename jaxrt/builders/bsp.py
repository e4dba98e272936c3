"""Midpoint BSP trees, built one level at a time in NumPy (paper section 3.1).

This module also holds the level-at-a-time machinery shared with :mod:`jaxrt.builders.kd`: every
depth of the tree is processed in one go. The references (primitive id, clipped bounds, local
node index) of all nodes of the level live in flat arrays sorted by node; counts, splits,
classification and the partition into the children are segmented NumPy operations keyed by the
node index (``bincount``, ``cumsum``, stable sorts). Python loops once per level only.

Conventions shared by both builders (see :mod:`jaxrt.tree` for the output format):

* Split values are float32 values (rounded *before* primitives are classified), because the
  traversal compares float32 coordinates with them. Node boxes are therefore float32 boxes too.
* Classification is conservative: a reference goes left if its lower bound on the split axis is
  ``<= split`` and right if its upper bound is ``>= split``. A primitive touching or lying in the
  plane goes to both children.
* Primitive bounds are padded by a tiny epsilon (about 1e-6 of the scene extent plus two float32
  ulps of the coordinates' magnitude) so that float rounding in bounds, clipping and float32
  traversal cannot lose a primitive; the root box is the padded scene box rounded outwards to
  float32.
* Breadth-first numbering: the children of the level's split nodes are allocated in order, the
  left child at ``child`` and the right one at ``child + 1``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..tree import LEAF, TreeArrays, TreeStats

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
#:   sphereflake (33 levels: 46 M nodes, 103 references per sphere, 9 GB; spec G), because
#:   midpoint planes keep cutting through spheres; the budget stops it where duplication takes
#:   over. Measured (2026-12-12, 256x256 renders with the BSP, noisy machine): sphereflake budget 2:
#:   depth 29, 277 k nodes, SAH 153, render 6.9 s; budget 3: depth 31, 668 k nodes, SAH 150,
#:   8.0 s; the old depth-26 rule: 71 k nodes, SAH 175, 9.8 s. Tree: budget 2: depth 28, SAH
#:   120, 9.2 s; budget 3: depth 30, 8.7 s; old depth 24: SAH 135, 18.9 s.
#: * ``max_no_progress=1``: a split that does not reduce the larger child's count below the
#:   node's count in *both* children (every reference straddles: coincident primitives, or a
#:   cell inside one big primitive) is "no progress"; a node whose path holds more than this
#:   many such splits becomes a leaf instead. (Counting splits whose larger child keeps every
#:   reference would also count cutting off empty space next to a primitive that spans the
#:   node, such as the sphereflake's floor: the tree then stopped at depth 3.) Memory stays
#:   bounded through the depth limit: 26 levels give 71 k nodes and 1.34 references per
#:   sphere on the sphereflake, while 33 levels and N <= 2 gave 46 M nodes (spec G).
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

PAD_RELATIVE = 1e-6


# ----------------------------------------------------------------------------------------------
# Shared machinery
# ----------------------------------------------------------------------------------------------
def round_out_f32(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Round a box outwards to float32 values (returned as float64)."""
    lo32 = np.asarray(lo, np.float64).astype(np.float32)
    hi32 = np.asarray(hi, np.float64).astype(np.float32)
    lo32 = np.where(lo32.astype(np.float64) > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32.astype(np.float64) < hi, np.nextafter(hi32, np.float32(np.inf)), hi32)
    return lo32.astype(np.float64), hi32.astype(np.float64)


def _round_out_f32(x: np.ndarray, direction: int) -> np.ndarray:
    """``x`` rounded to float32 downwards (direction -1) or upwards (+1), as float32."""
    x32 = x.astype(np.float32)
    wrong = x32 < x if direction > 0 else x32 > x
    if wrong.any():
        x32[wrong] = np.nextafter(x32[wrong], np.float32(direction * np.inf))
    return x32


def to_f32(x: np.ndarray) -> np.ndarray:
    """Round to the nearest float32 value, kept as float64."""
    return np.asarray(x, np.float64).astype(np.float32).astype(np.float64)


def surface_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Surface areas of boxes given as (3, M) arrays."""
    e = np.maximum(hi - lo, 0.0)
    return 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


def default_depth(n: int) -> int:
    """pbrt-v3's automatic depth, ``round(8 + 1.3 floor(log2 N))``, capped at 48 (Mitsuba)."""
    return min(48, int(round(8 + 1.3 * math.floor(math.log2(max(n, 1))))))


class Prepared:
    """Padded primitive bounds and the float32 root box of a scene."""

    def __init__(self, scene):
        self.num_prims = n = int(scene.num_primitives)
        self.num_triangles = int(scene.num_triangles)
        self.tri_vertices = scene.tri_vertices
        if n == 0:
            lo, hi = scene.bounds()
            self.lo, self.hi = round_out_f32(lo, hi)
            self.prim_lo = np.zeros((3, 0))
            self.prim_hi = np.zeros((3, 0))
            self.eps = 0.0
            return
        plo, phi = scene.primitive_bounds()
        slo, shi = plo.min(axis=1), phi.max(axis=1)
        extent = float(np.max(shi - slo))
        magnitude = float(max(np.max(np.abs(slo)), np.max(np.abs(shi))))
        self.eps = eps = PAD_RELATIVE * extent + 2.0 ** -22 * magnitude + 1e-30
        self.prim_lo = plo - eps
        self.prim_hi = phi + eps
        self.lo, self.hi = round_out_f32(slo - 2 * eps, shi + 2 * eps)


def clip_triangles_to_plane(v, axis, s, eps):
    """Bounds of the two parts of triangles cut by the planes ``x[axis] = s``.

    ``v``: corners (3 corners, 3 axes, K); ``axis``: (K,); ``s``: (K,). Returns
    ``(left_lo, left_hi, right_lo, right_hi)``, each (3, K), padded by ``eps``. A part that is
    empty gets lo = +inf, hi = -inf.
    """
    k = v.shape[2]
    cols = np.arange(k)
    d = v[:, axis, cols] - s                                   # (3 corners, K)
    inf = np.inf
    # Candidate points: 3 corners and 3 edge/plane intersections.
    i0 = np.array([0, 1, 2])
    i1 = np.array([1, 2, 0])
    da, db = d[i0], d[i1]                                      # (3 edges, K)
    crosses = (da * db) < 0
    denom = np.where(crosses, da - db, 1.0)
    t = np.where(crosses, da / denom, 0.0)                     # (3 edges, K)
    p = v[i0] + t[:, None, :] * (v[i1] - v[i0])                # (3 edges, 3 axes, K)
    p[:, axis, cols] = s                                       # exactly on the plane
    out = []
    for keep in (d <= 0, d >= 0):
        mask_c = keep[:, None, :]
        mask_e = crosses[:, None, :]
        lo = np.minimum(np.where(mask_c, v, inf).min(axis=0), np.where(mask_e, p, inf).min(axis=0))
        hi = np.maximum(np.where(mask_c, v, -inf).max(axis=0), np.where(mask_e, p, -inf).max(axis=0))
        out += [lo - eps, hi + eps]
    return tuple(out)


class LevelBuilder:
    """Breadth-first builder state and output; a ``choose`` callback picks the splits."""

    def __init__(self, prep: Prepared, *, max_depth: int, min_prims: int, clip_triangles: bool,
                 max_no_progress: int | None, traversal_cost: float, intersection_cost: float):
        self.prep = prep
        self.max_depth = int(max_depth)
        self.min_prims = int(min_prims)
        self.clip_triangles = bool(clip_triangles)
        self.max_no_progress = max_no_progress
        self.ct = float(traversal_cost)
        self.ci = float(intersection_cost)
        self.carry_bounds = True
        self.max_references = None  # stop splitting when a level would exceed this many refs

    def run(self, choose) -> TreeArrays:
        prep = self.prep
        n_prims = prep.num_prims
        f32 = np.float32
        timer = self.timings = {}
        clock = [time.perf_counter()]

        def tick(phase):
            now = time.perf_counter()
            timer[phase] = timer.get(phase, 0.0) + now - clock[0]
            clock[0] = now

        def excl(c):
            return np.cumsum(c) - c

        # Level state. References: node (local index, sorted), primitive id and bounds as one
        # float32 array (6, R): rows 0-2 lower, 3-5 upper bounds, rounded outwards. Since the
        # references are sorted by node, per-reference copies of per-node values are made with
        # ``np.repeat`` over the node counts ``n`` (sequential, cheaper than gathers).
        node_lo = prep.lo[:, None].copy()
        node_hi = prep.hi[:, None].copy()
        r_node = np.zeros(n_prims, np.int64)
        r_prim = np.arange(n_prims, dtype=np.int64)
        n = np.array([n_prims], np.int64)
        box = np.empty((6, n_prims), f32)
        box[:3] = _round_out_f32(np.maximum(prep.prim_lo, node_lo), -1)
        box[3:] = _round_out_f32(np.minimum(prep.prim_hi, node_hi), 1)
        # Without clipping beyond the node box, a reference's clipped bounds classify exactly
        # like its primitive's bounds (the split lies inside the node), so the bounds need not
        # travel with the references: the midpoint BSP only moves primitive ids.
        carry = self.carry_bounds
        if not carry:
            gbox = box.reshape(-1)
            box = None
        bad = np.zeros(1, np.int64)
        root_sa = float(surface_area(node_lo, node_hi)[0])
        inv_root_sa = 1.0 / root_sa if root_sa > 0 else 0.0

        out_axis, out_split, out_child, out_count, out_leaf = [], [], [], [], []
        base = 0          # global index of the level's first node
        leaf_base = 0     # next free offset in leaf_prims
        depth = 0
        sah_interior = 0.0
        sah_leaves = 0.0
        leaves = empty_leaves = 0
        while True:
            m = node_lo.shape[1]
            r = r_node.size
            sa = surface_area(node_lo, node_hi)
            leaf = (n <= self.min_prims) | (n == 0) | (depth >= self.max_depth) | (sa <= 0)
            axis = np.full(m, LEAF, np.int64)
            split = np.zeros(m, np.float64)
            cand = np.flatnonzero(~leaf)
            if cand.size:
                c_axis, c_split, c_ok = choose(self, cand, n, node_lo, node_hi, sa, r_node,
                                               box[:3] if carry else None,
                                               box[3:] if carry else None)
                axis[cand] = np.where(c_ok, c_axis, LEAF)
                split[cand] = np.where(c_ok, c_split, 0.0)
                leaf[cand[~c_ok]] = True
            tick("choose")
            # Classify the references of split nodes (``idx``: their positions, in order).
            start = excl(n)
            sp = np.flatnonzero(axis != LEAF)
            ns = n[sp]
            tot = int(ns.sum())
            seq = np.arange(tot)
            first_ref = start[sp] - excl(ns)
            idx = np.repeat(first_ref, ns) + seq
            ref_rank = np.repeat(np.arange(sp.size), ns)
            s_sp = split[sp].astype(f32)
            s_i = np.repeat(s_sp, ns)
            if carry:
                flat = box.reshape(-1)
                where_l = np.repeat(first_ref + axis[sp] * r, ns) + seq
            else:
                flat = gbox
                where_l = np.repeat(axis[sp] * n_prims, ns) + r_prim[idx]
            go_l = flat[where_l] <= s_i
            where_l += 3 * (r if carry else n_prims)
            go_r = flat[where_l] >= s_i
            del where_l
            rank_l, rank_r = ref_rank[go_l], ref_rank[go_r]
            nl_k = np.bincount(rank_l, minlength=sp.size)
            nr_k = np.bincount(rank_r, minlength=sp.size)
            stop_k = np.zeros(sp.size, bool)
            if self.max_no_progress is not None and sp.size:
                no_prog = np.minimum(nl_k, nr_k) >= ns
                bad_sp = bad[sp] + no_prog
                bad[sp] = bad_sp
                stop_k = bad_sp > self.max_no_progress
            if self.max_references is not None and sp.size:
                # Reference budget: if splitting this level would take the tree past it, the
                # whole level stays leaves (memory and build time stay bounded).
                kept = leaf_base + int(n[leaf].sum()) + int(ns[stop_k].sum())
                if kept + int(nl_k[~stop_k].sum() + nr_k[~stop_k].sum()) > self.max_references:
                    stop_k[:] = True
            if sp.size:
                if stop_k.any():
                    axis[sp[stop_k]] = LEAF
                    split[sp[stop_k]] = 0.0
                    leaf[sp[stop_k]] = True
                    keep = ~np.repeat(stop_k, ns)
                    new_rank = np.cumsum(~stop_k) - 1
                    idx, s_i, go_l, go_r = idx[keep], s_i[keep], go_l[keep], go_r[keep]
                    rank_l = new_rank[rank_l[~stop_k[rank_l]]]
                    rank_r = new_rank[rank_r[~stop_k[rank_r]]]
                    sp, ns, s_sp = sp[~stop_k], ns[~stop_k], s_sp[~stop_k]
                    nl_k, nr_k = nl_k[~stop_k], nr_k[~stop_k]
            is_split = axis != LEAF
            n_split = sp.size
            tick("classify")
            # Leaves of this level.
            cnt_leaf = np.where(leaf, n, 0)
            offs = leaf_base + excl(cnt_leaf)
            out_leaf.append(r_prim[np.repeat(leaf, n)])
            leaf_base += int(cnt_leaf.sum())
            leaves += int(leaf.sum())
            empty_leaves += int((leaf & (n == 0)).sum())
            sah_leaves += float((cnt_leaf * sa)[leaf].sum())
            sah_interior += float(sa[is_split].sum())
            rank = np.cumsum(is_split) - 1
            child = np.where(is_split, base + m + 2 * rank, offs)
            out_axis.append(axis.astype(np.int32))
            out_split.append(split.astype(np.float32))
            out_child.append(child.astype(np.int32))
            out_count.append(cnt_leaf.astype(np.int32))
            if n_split == 0:
                break
            base += m
            depth += 1
            # Children boxes, interleaved (left, right).
            a_sp = axis[sp]
            col = np.arange(n_split)
            new_lo = np.repeat(node_lo[:, sp], 2, axis=1)
            new_hi = np.repeat(node_hi[:, sp], 2, axis=1)
            new_hi[a_sp, 2 * col] = split[sp]
            new_lo[a_sp, 2 * col + 1] = split[sp]
            # Scatter both sides into the children's blocks (left child 2k, right child 2k + 1):
            # compute each reference's destination, invert it into a gather index, then gather
            # the parent arrays row by row (1-D gathers are several times faster than 2-D ones).
            il, ir = idx[go_l], idx[go_r]
            counts = np.empty(2 * n_split, np.int64)
            counts[0::2], counts[1::2] = nl_k, nr_k
            new_start = excl(counts)
            dest_l = np.arange(il.size) + np.repeat(new_start[0::2] - excl(nl_k), nl_k)
            dest_r = np.arange(ir.size) + np.repeat(new_start[1::2] - excl(nr_k), nr_k)
            total = il.size + ir.size
            src = np.empty(total, np.int64)
            src[dest_l] = il
            src[dest_r] = ir
            new_prim = r_prim[src]
            new_node = np.repeat(np.arange(2 * n_split), counts)
            new_box = None
            if carry:
                new_box = np.empty((6, total), f32)
                for row in range(6):
                    np.take(box[row], src, out=new_box[row])
                # Clip the bounds to the child on the split axis.
                nf = new_box.reshape(-1)
                pos = dest_l + np.repeat((a_sp + 3) * total, nl_k)
                nf[pos] = np.minimum(nf[pos], np.repeat(s_sp, nl_k))
                pos = dest_r + np.repeat(a_sp * total, nr_k)
                nf[pos] = np.maximum(nf[pos], np.repeat(s_sp, nr_k))
                del pos
                tick("partition")
                if self.clip_triangles and prep.num_triangles:
                    both = go_l & go_r & (r_prim[idx] < prep.num_triangles)
                    if both.any():
                        b = np.flatnonzero(both)
                        d_l = dest_l[(np.cumsum(go_l) - 1)[b]]
                        d_r = dest_r[(np.cumsum(go_r) - 1)[b]]
                        ax_b = np.repeat(a_sp, ns)[b]
                        valid = self._clip(r_prim[idx[b]], ax_b, s_i[b].astype(np.float64),
                                           d_l, d_r, new_box)
                        if valid is not None:
                            new_box, new_prim, new_node = new_box[:, valid], new_prim[valid], new_node[valid]
                            counts = np.bincount(new_node, minlength=2 * n_split)
                tick("clip")
            r_node, r_prim, box, n = new_node, new_prim, new_box, counts
            node_lo, node_hi = new_lo, new_hi
            bad = np.repeat(bad[sp], 2)
            tick("partition")

        axis_a = np.concatenate(out_axis)
        leaf_prims = np.concatenate(out_leaf).astype(np.int32)
        stats = TreeStats(
            kind="", nodes=int(axis_a.shape[0]), leaves=leaves, empty_leaves=empty_leaves,
            depth=depth, references=int(leaf_prims.shape[0]), primitives=n_prims,
            sah_cost=(self.ct * sah_interior + self.ci * sah_leaves) * inv_root_sa,
        )
        return TreeArrays(
            axis=axis_a, split=np.concatenate(out_split), child=np.concatenate(out_child),
            count=np.concatenate(out_count), leaf_prims=leaf_prims,
            lo=prep.lo.copy(), hi=prep.hi.copy(), stats=stats,
        )

    def _clip(self, tri, ax, s, d_l, d_r, new_box):
        """Tighten the child bounds of triangles straddling their node's plane.

        ``tri``: triangle ids; ``ax``, ``s``: the planes; ``d_l``, ``d_r``: their columns in
        ``new_box`` (6, R'), updated in place. Returns None, or a mask of the columns to keep
        when some triangle's clipped part misses its child bounds (it is dropped there: a
        "perfect split").
        """
        prep = self.prep
        v = prep.tri_vertices[:, :, tri]
        llo, lhi, rlo, rhi = clip_triangles_to_plane(v, ax, s, prep.eps)
        valid = None
        for d, clo, chi in ((d_l, llo, lhi), (d_r, rlo, rhi)):
            clo, chi = round_out_f32(np.maximum(clo, -3e38), np.minimum(chi, 3e38))
            nlo = np.maximum(new_box[:3, d], clo)
            nhi = np.minimum(new_box[3:, d], chi)
            ok = np.all(nlo <= nhi, axis=0)
            new_box[:3, d] = np.where(ok, nlo, new_box[:3, d])
            new_box[3:, d] = np.where(ok, nhi, new_box[3:, d])
            if not ok.all():
                if valid is None:
                    valid = np.ones(new_box.shape[1], bool)
                valid[d[~ok]] = False
        return valid


def check_kwargs(name: str, given: dict, defaults: dict) -> dict:
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise TypeError(f"{name}() got unexpected keyword argument(s): {', '.join(unknown)}")
    params = dict(defaults)
    params.update(given)
    return params


def empty_tree(prep: Prepared, kind: str, params: dict, t0: float) -> TreeArrays:
    stats = TreeStats(kind=kind, nodes=1, leaves=1, empty_leaves=1, depth=0, references=0,
                      primitives=0, sah_cost=0.0, build_seconds=time.perf_counter() - t0,
                      params=params)
    return TreeArrays(axis=np.array([LEAF], np.int32), split=np.zeros(1, np.float32),
                      child=np.zeros(1, np.int32), count=np.zeros(1, np.int32),
                      leaf_prims=np.zeros(0, np.int32), lo=prep.lo, hi=prep.hi, stats=stats)


# ----------------------------------------------------------------------------------------------
# The midpoint BSP
# ----------------------------------------------------------------------------------------------
def _choose_midpoint(b: LevelBuilder, cand, n, node_lo, node_hi, sa, r_node, r_lo, r_hi):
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

    Raises:
        TypeError: for an unknown keyword.
    """
    t0 = time.perf_counter()
    params = check_kwargs("build_bsp", kwargs, BSP_DEFAULTS)
    prep = Prepared(scene)
    n = prep.num_prims
    if params["max_depth"] is None:
        params["max_depth"] = default_depth(n)
    if n == 0:
        return empty_tree(prep, "bsp", params, t0)
    builder = LevelBuilder(prep, max_depth=params["max_depth"], min_prims=params["min_prims"],
                           clip_triangles=False, max_no_progress=params["max_no_progress"],
                           traversal_cost=params["traversal_cost"],
                           intersection_cost=params["intersection_cost"])
    builder.carry_bounds = False
    if params["max_refs_per_prim"] is not None:
        builder.max_references = int(params["max_refs_per_prim"] * n)
    tree = builder.run(_choose_midpoint)
    tree.stats.kind = "bsp"
    tree.stats.params = params
    tree.stats.build_seconds = time.perf_counter() - t0
    return tree
