"""The trees are the trees their papers describe, not only valid ones: every KD split is the
cheapest plane an exhaustive SAH search finds (and every leaf one no plane beats), every BSP
split is the middle of its node's longest axis, and the built-in scenes' trees keep their size
and SAH cost. A tree that is valid but worse (a cost constant off, a plane off the middle)
passes every correctness test and still distorts the BSP-versus-KD comparison; these catch it.
"""

from __future__ import annotations

import numpy as np
import pytest

import jaxrt
from jaxrt import Scene
from jaxrt.builders import build_bsp, build_kd
from jaxrt.builders._level import Prepared, round_out_f32
from jaxrt.tree import LEAF, node_boxes

#: The KD builder in its exact mode: every node's planes swept over every reference bound
#: (no binning, no sample), no leaf forced by a reference count, no clipping of triangles (so
#: that a reference's bounds in a node are its padded box, rounded out to float32, cut to the
#: node's).
EXACT = dict(exact_below=10**9, min_prims=1, sample=0, clip_triangles=False)


def _scene(seed: int, n_tri: int, n_sph: int) -> Scene:
    rng = np.random.default_rng(seed)
    centre = rng.random((n_tri, 1, 3)) * 4
    tris = centre + rng.normal(size=(n_tri, 3, 3)) * rng.uniform(0.05, 0.6, (n_tri, 1, 1))
    c = rng.random((n_sph, 3)) * 4
    r = rng.uniform(0.02, 0.4, n_sph)
    return Scene.build(triangles=tris, spheres=np.c_[c, r], lights=[[0, 0, 9]])


def _subtree_refs(tree) -> list[np.ndarray]:
    """Each node's references: the primitives its subtree's leaves list."""
    refs: list = [None] * tree.num_nodes
    for i in range(tree.num_nodes - 1, -1, -1):  # children come after their parents
        if tree.axis[i] == LEAF:
            start, n = int(tree.child[i]), int(tree.count[i])
            refs[i] = np.unique(tree.leaf_prims[start : start + n])
        else:
            c = int(tree.child[i])
            refs[i] = np.union1d(refs[c], refs[c + 1])
    return refs


def _depths(tree) -> np.ndarray:
    depth = np.zeros(tree.num_nodes, int)
    for i in range(tree.num_nodes):
        if tree.axis[i] != LEAF:
            depth[tree.child[i] : tree.child[i] + 2] = depth[i] + 1
    return depth


def _area(lo, hi) -> float:
    e = hi - lo
    return 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


def _split_cost(lo, hi, b_lo, b_hi, axis, s, ct, ci, bonus) -> float:
    """The SAH cost of cutting the box (lo, hi) at ``s`` on ``axis``, its references' bounds
    (3, R) cut to the box: left holds those whose lower bound is at most s, right those
    whose upper bound is at least s (touching the plane: both)."""
    n_l = int(np.sum(b_lo[axis] <= s))
    n_r = int(np.sum(b_hi[axis] >= s))
    hi_l, lo_r = hi.copy(), lo.copy()
    hi_l[axis], lo_r[axis] = s, s
    cost = ct + ci * (_area(lo, hi_l) * n_l + _area(lo_r, hi) * n_r) / _area(lo, hi)
    return cost * (bonus if n_l == 0 or n_r == 0 else 1.0)


def _cheapest_plane(lo, hi, b_lo, b_hi, ct, ci, bonus) -> float:
    """The least SAH cost over every candidate plane: each reference bound, in float32,
    strictly inside the box, on each axis (inf where there is none)."""
    best = np.inf
    for axis in range(3):
        for s in np.unique(np.r_[b_lo[axis], b_hi[axis]].astype(np.float32)):
            s = float(s)
            if lo[axis] < s < hi[axis]:
                best = min(best, _split_cost(lo, hi, b_lo, b_hi, axis, s, ct, ci, bonus))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_every_kd_split_is_the_cheapest_plane_an_exhaustive_search_finds(seed):
    """Built exactly, each interior node's plane costs what the cheapest of all candidate
    planes costs, and beats leaving the node a leaf; each leaf that could split has no plane
    cheaper than itself (the SAH: C_T = 15, C_I = 20, empty bonus 0.8, written out here)."""
    scene = _scene(seed, n_tri=14 + seed, n_sph=10)
    tree = build_kd(scene, **EXACT)
    prep = Prepared(scene)
    prim_lo, prim_hi = round_out_f32(prep.prim_lo, prep.prim_hi)
    ct, ci, bonus = 15.0, 20.0, 0.8
    boxes = node_boxes(tree).astype(np.float64)
    refs, depth = _subtree_refs(tree), _depths(tree)
    interior = np.flatnonzero(tree.axis != LEAF)
    assert interior.size >= 5  # the search below has splits to judge
    for i in range(tree.num_nodes):
        lo, hi = boxes[i, :3], boxes[i, 3:]
        r = refs[i]
        b_lo = np.maximum(prim_lo[:, r].astype(np.float64), lo[:, None])
        b_hi = np.minimum(prim_hi[:, r].astype(np.float64), hi[:, None])
        best = _cheapest_plane(lo, hi, b_lo, b_hi, ct, ci, bonus)
        leaf_cost = ci * r.size
        if tree.axis[i] != LEAF:
            axis, s = int(tree.axis[i]), float(tree.split[i])
            chosen = _split_cost(lo, hi, b_lo, b_hi, axis, s, ct, ci, bonus)
            assert chosen == pytest.approx(best, rel=1e-9), (i, chosen, best)
            assert chosen < leaf_cost * (1 + 1e-9), (i, chosen, leaf_cost)
        elif r.size > 1 and depth[i] < tree.stats.params["max_depth"]:
            assert best >= leaf_cost * (1 - 1e-9), (i, best, leaf_cost)


@pytest.mark.parametrize("seed", range(4))
def test_every_bsp_split_is_the_middle_of_its_nodes_longest_axis(seed):
    scene = _scene(seed, n_tri=30, n_sph=30)
    tree = build_bsp(scene)
    boxes = node_boxes(tree).astype(np.float64)
    interior = np.flatnonzero(tree.axis != LEAF)
    assert interior.size >= 10
    for i in interior:
        lo, hi = boxes[i, :3], boxes[i, 3:]
        axis = int(np.argmax(hi - lo))
        assert tree.axis[i] == axis, i
        assert tree.split[i] == np.float32(0.5 * (lo[axis] + hi[axis])), i


#: The built-in scenes' trees at small sizes, as built today (nodes, SAH cost): a change of
#: a builder that moves these is a change of the study's trees, to be made on purpose and
#: pinned again here.
PINNED = {
    ("balls", 2, "kd"): (173, 84.90),
    ("balls", 2, "bsp"): (63, 135.86),
    ("tree", 2, "kd"): (137, 66.20),
    ("tree", 2, "bsp"): (87, 117.84),
    ("ships", None, "kd"): (2051, 75.27),
    ("ships", None, "bsp"): (259, 112.74),
}


@pytest.mark.parametrize("name, size_factor, kind", sorted(PINNED, key=str))
def test_the_built_in_scenes_trees_keep_their_size_and_sah_cost(name, size_factor, kind):
    nodes, cost = PINNED[name, size_factor, kind]
    scene = jaxrt.scenes.get(name, size_factor=size_factor)
    stats = jaxrt.build(scene, kind).stats
    assert stats.nodes == pytest.approx(nodes, rel=0.03)
    assert stats.sah_cost == pytest.approx(cost, rel=0.02)


@pytest.mark.parametrize("accel", ["kd", "bsp", "none"])
def test_intersect_puts_sphere_hits_on_the_nearest_sphere_at_o_plus_t_d(accel):
    """Through ``jaxrt.intersect`` and every accelerator: each hit point o + t d lies on the
    sphere the hit names, and that sphere is the nearest along the ray (float64 oracle)."""
    rng = np.random.default_rng(7)
    c = rng.uniform(-3, 3, (40, 3))
    r = rng.uniform(0.1, 0.6, 40)
    scene = Scene.build(spheres=np.c_[c, r], lights=[[0, 0, 9]])
    o = rng.uniform(-6, 6, (500, 3))
    d = c[rng.integers(0, 40, 500)] + rng.normal(size=(500, 3)) * 0.5 - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d, c, r = (np.asarray(a, np.float32).astype(np.float64) for a in (o, d, c, r))
    hits = jaxrt.intersect(jaxrt.build(scene, accel), o, d, stats=False)
    t, prim = np.asarray(hits.t, np.float64), np.asarray(hits.prim)
    # The oracle: every ray against every sphere, the nearest root in front of the origin.
    oc = o[:, None, :] - c[None]
    b = np.sum(oc * d[:, None, :], axis=2)
    disc = b * b - (np.sum(oc * oc, axis=2) - r * r)
    root = np.sqrt(np.maximum(disc, 0.0))
    near = np.where(-b - root > 0, -b - root, -b + root)
    near = np.where((disc > 0) & (near > 0), near, np.inf)
    want_t, want = near.min(axis=1), np.argmin(near, axis=1)
    clear = np.isinf(want_t) | (np.sort(near, axis=1)[:, 1] > want_t * (1 + 1e-4))
    clear &= np.all((disc <= 0) | (np.abs(disc) > 1e-4), axis=1)  # no grazing ray
    hit = prim >= 0
    assert clear.sum() > 400 and hit[clear].sum() > 100
    np.testing.assert_array_equal(hit[clear], np.isfinite(want_t[clear]))
    ok = clear & hit
    np.testing.assert_array_equal(prim[ok], want[ok])
    np.testing.assert_allclose(t[ok], want_t[ok], rtol=1e-5, atol=1e-5)
    p = o[ok] + t[ok, None] * d[ok]
    np.testing.assert_allclose(np.linalg.norm(p - c[prim[ok]], axis=1), r[prim[ok]], atol=1e-4)
