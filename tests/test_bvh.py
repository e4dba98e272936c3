"""The bounding volume hierarchy: the builder's rules (each primitive in one leaf, boxes that
hold their primitives and children, leaves no larger than ``max_leaf`` where a split exists),
degenerate scenes against brute force, its counters, the protocol's checks of a hierarchy,
and the same pictures as the kd-tree's wherever hits are unique. (Closest and any hits on
random scenes against the float64 oracle: tests/test_traverse.py.)"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxrt
from jaxrt import SceneError
from jaxrt.builders import BVH_DEFAULTS, build_bvh, bvh_tree, check_bvh
from jaxrt.testing import check_accel
from jaxrt.tree import LEAF


def _mixed(rng, n_tri, n_sph, spread=1.0):
    tris = rng.uniform(-1, 1, (n_tri, 1, 3)) * spread + rng.normal(0, 0.2, (n_tri, 3, 3))
    sph = np.c_[rng.uniform(-1, 1, (n_sph, 3)) * spread, rng.uniform(0.02, 0.3, n_sph)]
    return jaxrt.Scene.build(triangles=tris, spheres=sph, lights=[[0, 0, 9]])


def _leaf_of(arrays):
    """Each entry of leaf_prims's leaf."""
    leaves = np.flatnonzero(arrays.axis == LEAF)
    return np.repeat(leaves, arrays.count[leaves])


def check_structure(scene, arrays, params=BVH_DEFAULTS):
    """The hierarchy's rules, on the arrays as built (in the scene's own frame)."""
    check_bvh(arrays, scene.num_primitives, scene.primitive_bounds())
    # Each primitive in exactly one leaf, every leaf's entries its own range.
    assert np.array_equal(np.sort(arrays.leaf_prims), np.arange(scene.num_primitives))
    leaf = arrays.axis == LEAF
    assert (arrays.count[leaf] >= 1).all() or scene.num_primitives == 0
    # A leaf larger than max_leaf only where no bin boundary could divide it: all of its
    # primitives' centres at one point.
    lo, hi = scene.primitive_bounds()
    centre = (lo + hi) / 2
    for node in np.flatnonzero(leaf & (arrays.count > params["max_leaf"])):
        ids = arrays.leaf_prims[arrays.child[node] : arrays.child[node] + arrays.count[node]]
        assert np.ptp(centre[:, ids], axis=1).max() == 0
    # Interior nodes name the axis they divided.
    assert set(np.unique(arrays.axis[~leaf])) <= {0, 1, 2}


SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(
    seed=st.integers(0, 2**31),
    n_tri=st.integers(0, 80),
    n_sph=st.integers(0, 80),
    bins=st.sampled_from([2, 8, 16, 32]),
    max_leaf=st.integers(1, 6),
)
def test_the_builder_keeps_the_hierarchy_rules(seed, n_tri, n_sph, bins, max_leaf):
    rng = np.random.default_rng(seed)
    scene = _mixed(rng, n_tri, n_sph)
    params = dict(BVH_DEFAULTS, bins=bins, max_leaf=max_leaf)
    arrays = build_bvh(scene, bins=bins, max_leaf=max_leaf)
    check_structure(scene, arrays, params)
    assert arrays.stats.kind == "bvh" and arrays.stats.references == scene.num_primitives
    assert arrays.stats.params["bins"] == bins


@pytest.fixture
def small_top(monkeypatch):
    """The hierarchy's sampled top (``builders.bvh.TOP_UNTIL``) on scenes of a few hundred
    primitives: planned down to nodes of about 8, from 16 sampled primitives a node. Returns
    the top of each build, as the builder made it."""
    from jaxrt.builders import bvh

    monkeypatch.setattr(bvh, "TOP_UNTIL", 8)
    monkeypatch.setattr(bvh, "SAMPLE", 16)
    tops = []
    made = bvh._Build._top

    def top(self):
        tops.append(made(self))
        return tops[-1]

    monkeypatch.setattr(bvh._Build, "_top", top)
    return tops


@settings(SETTINGS, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), n_tri=st.integers(0, 150), n_sph=st.integers(0, 150))
def test_the_sampled_top_keeps_the_hierarchy_rules(small_top, seed, n_tri, n_sph):
    rng = np.random.default_rng(seed)
    scene = _mixed(rng, n_tri, n_sph)
    small_top.clear()
    arrays = build_bvh(scene)
    check_structure(scene, arrays)
    top = small_top[-1]
    if scene.num_primitives >= 64:  # a top of several levels
        assert top.depth.max() >= 2 and top.frontier.size >= 4
    assert top.size.sum() == scene.num_primitives and (top.axis[top.frontier] == LEAF).all()
    # Each top node's children are the next ones of its level, as the arrays have them.
    inner = np.flatnonzero(top.axis != LEAF)
    assert np.array_equal(arrays.child[inner], top.child[inner])
    assert np.array_equal(arrays.axis[inner], top.axis[inner])


def test_the_sampled_top_stops_where_a_node_is_small_and_finds_every_hit(small_top):
    """A ground of two large triangles under 300 small spheres: the root cuts the ground
    off, which stays a frontier node one level down while the spheres' nodes go on; the
    hierarchy finds the hits brute force finds, and costs by the SAH within 5 % of the one
    built without a sampled top (its primitives in the nodes their splits sent them to)."""
    rng = np.random.default_rng(3)
    ground = [[[-9, -9, 0], [9, -9, 0], [9, 9, 0]], [[-9, -9, 0], [9, 9, 0], [-9, 9, 0]]]
    balls = np.c_[rng.uniform(-1, 1, (300, 2)), rng.uniform(0.5, 2, 300), np.full(300, 0.05)]
    scene = jaxrt.Scene.build(triangles=ground, spheres=balls, lights=[[0, 0, 9]])
    from jaxrt.builders import bvh

    arrays = build_bvh(scene)
    check_structure(scene, arrays)
    top = small_top[-1]
    depths = top.depth[top.frontier]
    assert depths.min() == 1 and depths.max() >= 4
    assert check_accel(jaxrt.build(scene, "bvh"), scene, count=2048).hits > 0
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(bvh, "TOP_UNTIL", 1 << 30)
        whole = build_bvh(scene)
    assert small_top[-1].frontier.size == 1
    assert arrays.stats.sah_cost == pytest.approx(whole.stats.sah_cost, rel=0.05)


def test_a_split_node_is_cheaper_by_the_sah_than_its_leaf():
    """Two far-apart clusters: the root divides them, and each cluster's leaf is kept
    where splitting it would cost more than testing it (max_leaf large)."""
    rng = np.random.default_rng(1)
    a = np.c_[rng.normal(-10, 0.01, (3, 3)), np.full(3, 0.5)]
    b = np.c_[rng.normal(10, 0.01, (3, 3)), np.full(3, 0.5)]
    scene = jaxrt.Scene.build(spheres=np.r_[a, b], lights=[[0, 0, 9]])
    arrays = build_bvh(scene, max_leaf=64)
    assert arrays.axis[0] != LEAF and arrays.stats.leaves == 2
    kids = arrays.child[0] + np.arange(2)
    assert (arrays.axis[kids] == LEAF).all() and sorted(arrays.count[kids]) == [3, 3]
    # The cost counts both: C_T for the root, C_I per primitive by the leaves' areas.
    boxes = arrays.boxes.astype(np.float64)
    ext = boxes[:, 3:] - boxes[:, :3]
    area = 2 * (ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0])
    want = (15 * area[0] + 20 * (3 * area[kids]).sum()) / area[0]
    assert arrays.stats.sah_cost == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("bad", [dict(bins=1), dict(max_leaf=0), dict(max_depth=0)])
def test_parameters_out_of_range_are_refused(bad):
    scene = _mixed(np.random.default_rng(0), 4, 4)
    with pytest.raises(ValueError, match=next(iter(bad))):
        build_bvh(scene, **bad)
    with pytest.raises(TypeError, match="unexpected"):
        build_bvh(scene, bin=8)
    with pytest.raises(TypeError, match="bins"):
        build_bvh(scene, bins=8.0)


def _degenerate_scenes():
    rng = np.random.default_rng(7)
    point = np.zeros((40, 3))
    flat = rng.uniform(-1, 1, (60, 3, 3))
    flat[..., 2] = 0.25  # every triangle in the plane z = 0.25
    return {
        "one sphere": jaxrt.Scene.build(spheres=[[0.3, 0, 0, 0.5]], lights=[[0, 0, 9]]),
        "one triangle": jaxrt.Scene.build(
            triangles=[[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], lights=[[0, 0, 9]]
        ),
        "coincident spheres": jaxrt.Scene.build(
            spheres=np.c_[point, np.full(40, 0.5)], lights=[[0, 0, 9]]
        ),
        "coincident triangles": jaxrt.Scene.build(
            triangles=np.repeat([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], 30, axis=0),
            lights=[[0, 0, 9]],
        ),
        "flat": jaxrt.Scene.build(triangles=flat, lights=[[0, 0, 9]]),
        "huge and tiny": jaxrt.Scene.build(
            triangles=[[[-1e4, -1e4, 0], [1e4, -1e4, 0], [0, 1e4, 0]]],
            spheres=np.c_[rng.uniform(-1, 1, (50, 3)), np.full(50, 1e-3)],
            lights=[[0, 0, 9]],
        ),
        "empty": jaxrt.Scene.build(lights=[[0, 0, 9]]),
    }


@pytest.mark.parametrize("name", list(_degenerate_scenes()))
def test_degenerate_scenes_agree_with_brute_force(name):
    scene = _degenerate_scenes()[name]
    arrays = build_bvh(scene)
    check_structure(scene, arrays)
    accel = jaxrt.build(scene, "bvh")
    if scene.num_primitives == 0:
        hits = jaxrt.intersect(accel, [[0, 0, -5]], [[0, 0, 1]])
        assert hits.prim.tolist() == [-1]
        return
    report = check_accel(accel, scene, count=1024)
    assert report.hits > 0
    if name.startswith("coincident"):  # too many for one leaf, halved in their order
        assert arrays.stats.leaves > 1 and arrays.count[arrays.axis == LEAF].max() <= 8


def test_counters_count_the_rows_leaves_and_tests_of_a_ray():
    """One sphere: a root row over its leaf (and an empty leaf), so a ray that hits it
    visits one row, enters one leaf and tests one primitive; a ray beside the scene's box
    does nothing."""
    scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 9]])
    accel = jaxrt.build(scene, "bvh")
    for width in (1, 64):
        hits = jaxrt.intersect(accel, [[0, 0, -5], [5, 5, -5]], [[0, 0, 1]] * 2, packet_width=width)
        assert hits.prim.tolist() == [0, -1]
        s = hits.stats
        assert s.interior[0] == 1 and s.leaves[0] == 1 and s.tests[0] == 1
        assert s.iterations[1] == 0 and s.tests[1] == 0


def test_shadow_rays_stop_at_their_first_occluder():
    """A row of spheres along the ray: the closest hit walks to the first sphere; any hit
    stops at the first one it finds, having tested no more than the closest hit did."""
    spheres = np.c_[np.zeros((16, 2)), np.arange(16) * 3.0, np.ones(16)]
    scene = jaxrt.Scene.build(spheres=spheres, lights=[[0, 0, 99]])
    accel = jaxrt.build(scene, "bvh")
    o, d = [[0, 0, -5]], [[0, 0, 1]]
    closest = jaxrt.intersect(accel, o, d)
    shadow = jaxrt.intersect(accel, o, d, any_hit=True, t_max=100.0)
    assert closest.prim.tolist() == [0] and closest.t[0] == pytest.approx(4.0, rel=1e-5)
    assert shadow.prim[0] >= 0 and shadow.stats.tests[0] <= closest.stats.tests[0]
    far = jaxrt.intersect(accel, o, d, any_hit=True, t_max=3.9)
    assert far.prim.tolist() == [-1]


def _two_leaves():
    return bvh_tree(
        [0, LEAF, LEAF], [1, 0, 1], [0, 1, 1], [0, 1],
        [[0, 0, 0, 3, 1, 1], [0, 0, 0, 1, 1, 1], [2, 0, 0, 3, 1, 1]],
        kind="two", primitives=2,
    )  # fmt: skip


def test_check_bvh_refuses_what_is_no_hierarchy():
    good = _two_leaves()
    lo = np.array([[0.1, 2.1], [0.1, 0.1], [0.1, 0.1]])
    bounds = (lo, lo + 0.8)
    check_bvh(good, 2, bounds)
    outside = good.boxes.copy()
    outside[2, 3] = 4.0  # the right child sticks out of the root
    with pytest.raises(SceneError, match="node 2's box is not inside its parent's"):
        check_bvh(dataclasses.replace(good, boxes=outside), 2)
    with pytest.raises(SceneError, match="primitive 1 is in no leaf"):
        check_bvh(dataclasses.replace(good, leaf_prims=np.array([0, 0], np.int32)), 2)
    moved = (bounds[0] + [[1.5], [0], [0]], bounds[1] + [[1.5], [0], [0]])
    with pytest.raises(SceneError, match="leaf 1's box does not hold primitive 0"):
        check_bvh(good, 2, moved)
    with pytest.raises(SceneError, match="bvh=True"):
        check_bvh(dataclasses.replace(good, bvh=False), 2)
    with pytest.raises(SceneError, match="one .6,. row per node"):
        bvh_tree([0, LEAF, LEAF], [1, 0, 1], [0, 1, 1], [0, 1], [[0] * 6], kind="x", primitives=2)


def test_a_builder_of_ones_own_may_return_a_hierarchy():
    """jaxrt.build takes a callable returning a hierarchy, checks it against the scene's
    primitives, and traces it through the BVH loop."""
    scene = _mixed(np.random.default_rng(5), 30, 30)

    def sloppy(scene):
        arrays = build_bvh(scene)
        boxes = arrays.boxes.copy()
        leaf = int(np.flatnonzero(arrays.axis == LEAF)[0])
        boxes[leaf, :3] = boxes[leaf, 3:]  # a leaf's box shrunk to its far corner
        return dataclasses.replace(arrays, boxes=boxes)

    def small_leaves(scene, leaf=2):
        return build_bvh(scene, max_leaf=leaf)

    mine = jaxrt.build(scene, small_leaves, leaf=1)
    assert mine.config.bvh and mine.kind == "bvh" and mine.stats.params["max_leaf"] == 1
    check_accel(mine, scene, count=1024)
    with pytest.raises(SceneError, match="does not hold primitive"):
        jaxrt.build(scene, sloppy)


@pytest.mark.parametrize("name", ["ships", "balls", "glass"])
def test_the_bvh_renders_the_kd_trees_picture_bit_for_bit(name):
    """Wherever each ray's nearest hit is unique, every tree gives the same hit, so the same
    picture and the same ray counts (their traversal counters differ)."""
    scene = jaxrt.scenes.get(name, **({"size_factor": 1} if name == "balls" else {}))
    kw = dict(width=48, height=40, progress=False, stats=True)
    kd = jaxrt.render(scene, accel="kd", **kw)
    bvh = jaxrt.render(scene, accel="bvh", **kw)
    np.testing.assert_array_equal(bvh.image, kd.image)
    assert bvh.rays == kd.rays
    for kind, stats in kd.stats.kinds().items():
        np.testing.assert_array_equal(bvh.stats.kinds()[kind].rays, stats.rays, err_msg=kind)
    assert bvh.stats.primary.counters.interior.sum() != kd.stats.primary.counters.interior.sum()


# --- the work by depth: the reference walk (jaxrt.depth_visits) ----------------------------


def test_the_walk_by_depth_counts_each_level_of_a_hand_made_hierarchy():
    """Two leaves side by side under the root: a ray through the second leaf's sphere only
    visits the root (depth 0), enters one leaf and tests one sphere (depth 1)."""
    from jaxrt.depth_visits import visits_by_depth

    spheres = [[0.5, 0.5, 0.5, 0.4], [2.5, 0.5, 0.5, 0.4]]
    scene = jaxrt.Scene.build(spheres=spheres, lights=[[0, 0, 9]])

    def two(scene):
        lo, hi = scene.primitive_bounds()
        boxes = [np.r_[lo.min(1), hi.max(1)], np.r_[lo[:, 0], hi[:, 0]], np.r_[lo[:, 1], hi[:, 1]]]
        axis, child, count = [0, LEAF, LEAF], [1, 0, 1], [0, 1, 1]
        return bvh_tree(axis, child, count, [0, 1], boxes, kind="two", primitives=2)

    accel = jaxrt.build(scene, two)
    v = visits_by_depth(accel, [[2.5, 0.5, -5]], [[0, 0, 1]])
    assert v.prim.tolist() == [1] and v.t[0] == pytest.approx(5.1, rel=1e-5)
    np.testing.assert_array_equal(v.interior, [1, 0])
    np.testing.assert_array_equal(v.leaves, [0, 1])
    np.testing.assert_array_equal(v.tests, [0, 1])


@pytest.mark.parametrize("accel", ["kd", "bsp", "bvh"])
def test_the_walk_by_depth_finds_the_traversals_hits(accel):
    """On random rays the walk's closest hits are the traversal's; its leaves and tests add
    up to about the traversal's counters (for the BVH, whose loop walks the same way)."""
    from jaxrt.depth_visits import visits_by_depth
    from jaxrt.testing import probe_rays

    scene = _mixed(np.random.default_rng(11), 60, 60)
    tree = jaxrt.build(scene, accel)
    o, d = probe_rays(scene, 2048, 4)
    v = visits_by_depth(tree, o, d)
    hits = jaxrt.intersect(tree, o, d)
    np.testing.assert_array_equal(v.prim >= 0, hits.prim >= 0)
    hit = hits.prim >= 0
    np.testing.assert_allclose(v.t[hit], hits.t[hit], rtol=1e-5)
    assert v.interior.shape == (tree.stats.depth + 1,) and v.interior[0] > 0
    assert v.tests.sum() > 0 and v.rays == 2048
    if accel == "bvh":
        # (the loop culls a stacked child against the best hit as the step began: a few more)
        assert v.tests.sum() == pytest.approx(hits.stats.tests.mean(), rel=0.15)
        assert v.interior.sum() == pytest.approx(hits.stats.interior.mean(), rel=0.15)
    shadow = visits_by_depth(tree, o, d, any_hit=True, t_max=np.where(hit, hits.t * 0.5, 1e30))
    assert not (shadow.prim >= 0)[hit].any()  # nothing before half way to the closest hit
