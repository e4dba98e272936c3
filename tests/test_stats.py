"""Traversal statistics: counts worked out by hand, and the statistics' outputs (jaxrt stats,
EXR channels) end to end."""

import json

import numpy as np
import pytest

import jaxrt
from jaxrt.cli import main


@pytest.fixture(scope="module")
def two_leaf_bsp():
    """Two unit spheres at x = 0 and x = 10: the midpoint BSP (min_prims=1) splits the root once
    across x, and each sphere gets a leaf of its own."""
    scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [10, 0, 0, 1]], lights=[[5, 5, 5]])
    accel = jaxrt.build(scene, "bsp", min_prims=1)
    a = accel.arrays
    assert a.axis.tolist() == [0, 3, 3] and a.count.tolist() == [0, 1, 1]
    assert a.leaf_prims[a.child[1] : a.child[1] + 1].tolist() == [0]  # left leaf: sphere 0
    return accel


@pytest.mark.parametrize("packet_width", [1, 64])
def test_counters_of_rays_through_a_two_leaf_tree(two_leaf_bsp, packet_width):
    origins = [[-5, 0, 0], [15, 0, 0], [-5, 0.9, 0.9], [-5, 5, 0]]
    directions = [[1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0]]
    hits = jaxrt.intersect(two_leaf_bsp, origins, directions, packet_width=packet_width)
    if packet_width == 64:  # rays in one packet walk together: only check what is per ray
        assert hits.prim.tolist() == [0, 1, -1, -1]
        return
    # Ray 0 hits sphere 0 in the near leaf; the far leaf lies beyond the hit: 1 node, 1 leaf,
    # 1 test. Ray 1 likewise from the other side. Ray 2 passes both spheres inside the scene
    # box: both leaves, a test in each. Ray 3 misses the scene box: nothing.
    assert hits.prim.tolist() == [0, 1, -1, -1]
    assert hits.stats.interior.tolist() == [1, 1, 1, 0]
    assert hits.stats.leaves.tolist() == [1, 1, 2, 0]
    assert hits.stats.tests.tolist() == [1, 1, 2, 0]
    # One iteration each for rays 0 and 1 (the root's row, then the leaf's in the same
    # iteration: see jaxrt.traverse), two for ray 2 (the second leaf by the first one's rope).
    assert hits.stats.iterations.tolist() == [1, 1, 2, 0]


def test_a_ray_testing_a_leaf_walks_ahead_to_the_leaf_it_goes_on_to():
    """Rays one by one walk their exit rope down while they test a leaf. The midpoint BSP
    (min_prims=4) of four spheres near x = 0 and five near x = 20: the root splits at x = 10
    (leaf 1: the four), node 2 at x = 15.5 (leaf 3: empty), node 4 at y = 3 (leaves 5 and 6,
    three spheres each). A ray from (-5, 10, 0) to (20, 0, 0) misses leaf 1's spheres, crosses
    y = 3 at x = 12.5 and hits sphere 4 in leaf 5. A tree of spheres keeps their rows in leaf
    order, so a step tests two (jaxrt.traverse.LEAF_ROW_TESTS). Iteration 1 goes down the
    root's row to leaf 1, enters it and tests two spheres; while it tests the other two
    (iteration 2), the walk follows leaf 1's exit rope to the empty leaf 3 (the rope is pushed
    down to it) and passes it to its rope, node 4, at its exit (x = 15.5, y = 1.8); iteration 3
    goes down node 4 there to leaf 5, enters it and tests two of its spheres, iteration 4 the
    third: 4 iterations (5 without the walk: the empty leaf would take one of its own).
    Walking down node 4 where the ray leaves leaf 1 (y = 4) or enters it would go to leaf 6
    and test its spheres too."""
    left = [[0, 0, 0, 1], [0, 6, 0, 1], [0, 0, 4, 1], [0, 6, 4, 1]]
    right = [[20, 0, 0, 1], [20, 6, 0, 1], [20, 0, 4, 1], [20, 6, 4, 1], [20, 3, 2, 0.5]]
    scene = jaxrt.Scene.build(spheres=left + right, lights=[[5, 5, 5]])
    accel = jaxrt.build(scene, "bsp", min_prims=4)
    a = accel.arrays
    assert a.axis.tolist() == [0, 3, 0, 3, 1, 3, 3]
    # The tree holds coordinates in the scene's frame: (x - accel.origin) / accel.scale.
    planes = a.split[[0, 2, 4]] * accel.scale + accel.origin[a.axis[[0, 2, 4]]]
    assert planes.tolist() == pytest.approx([10.0, 15.5, 3.0], rel=1e-5)
    assert a.count.tolist() == [0, 4, 0, 0, 0, 3, 3]
    hits = jaxrt.intersect(accel, [[-5, 10, 0]], [[25, -10, 0]], packet_width=1)
    assert hits.prim.tolist() == [4]
    s = hits.stats
    assert (s.interior.tolist(), s.leaves.tolist(), s.tests.tolist()) == ([2], [3], [7])
    assert s.iterations.tolist() == [4]


@pytest.mark.parametrize("count", [1, 2, 3, 4])
def test_a_ray_one_by_one_tests_two_triangles_of_a_leaf_a_step(count):
    """A tree of triangles keeps their rows in leaf order, and a ray one by one tests two of
    its leaf's triangles per iteration (jaxrt.traverse.LEAF_ROW_TESTS), never one of the next
    leaf's: ``count`` small triangles in one leaf (the KD tree of up to four is its root), a
    ray through the leaf that misses them all tests each once, in ceil(count / 2) iterations."""
    tris = [[[x, 0, 0], [x + 0.5, 0, 0], [x, 0.5, 0]] for x in range(count)]
    scene = jaxrt.Scene.build(triangles=tris, lights=[[5, 5, 5]])
    accel = jaxrt.build(scene, "kd")
    assert accel.arrays.axis.tolist() == [3] and accel.tree.leaf_rows.size > 0
    hits = jaxrt.intersect(accel, [[0.4, 0.4, -5]], [[0, 0, 1]], packet_width=1)
    assert hits.prim.tolist() == [-1]
    assert hits.stats.leaves.tolist() == [1] and hits.stats.interior.tolist() == [0]
    assert hits.stats.tests.tolist() == [count]
    assert hits.stats.iterations.tolist() == [-(-count // 2)]
    hit = jaxrt.intersect(accel, [[0.1, 0.1, -5]], [[0, 0, 1]], packet_width=1)
    assert hit.prim.tolist() == [0] and hit.stats.tests.tolist() == [count]


def test_stats_command_writes_heatmaps_profiles_and_json(tmp_path, capsys):
    out = tmp_path / "st"
    args = ["stats", "balls", "--size-factor", "1", "--size", "16", "--depth", "1"]
    assert main([*args, "-o", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "BSP:" in text and "KD:" in text and "BVH:" in text and "Tree profile by depth" in text
    names = {p.name for p in out.iterdir()}
    assert {"bsp.png", "kd.png", "bvh.png", "depth_profile.png", "stats.json"} <= names
    assert {"kd.primary.tests.png", "bsp.shadow.leaves.png", "compare.primary.tests.png"} <= names
    assert "bvh.primary.interior.png" in names
    assert "SAH cost per depth against the work of 256 camera rays" in text and "r = " in text
    report = json.loads((out / "stats.json").read_text())
    for accel in ("bsp", "kd", "bvh"):
        r = report[accel]
        assert r["tree"]["kind"] == accel and r["rays"]["primary"]["rays"] == 16 * 16
        assert set(r["per_ray"]["primary"]) == {"nodes", *jaxrt.COUNTERS}
        assert sum(lv["nodes"] for lv in r["depth_profile"]) == r["tree"]["nodes"]
        sah = r["sah_against_measured"]
        assert len(sah) == r["tree"]["depth"] + 1 and "sah_correlation" in r
        # Each level's SAH term is the depth profile's; every camera ray enters the root.
        assert [x["predicted"] for x in sah] == [lv["sah_cost"] for lv in r["depth_profile"]]
        assert sah[0]["interior"] + (r["tree"]["nodes"] == 1) == 1.0
    # --json prints the same report.
    assert main([*args, "--accel", "kd", "--json", "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["kd"]["rays"] == report["kd"]["rays"]
    # Trees named one by one, "both" among them: each once, in the order given.
    assert main([*args, "--accel", "bvh", "both", "--json", "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert [k for k in printed if k in ("bsp", "kd", "bvh")] == ["bvh", "bsp", "kd"]
    assert printed["bvh"]["rays"] == report["bvh"]["rays"]


def test_render_stats_exr_channels_round_trip(tmp_path):
    png, exr = tmp_path / "a.png", tmp_path / "a.exr"
    args = ["render", "balls", "--size-factor", "1", "--size", "16", "--depth", "1"]
    assert main([*args, "-o", str(png), "--stats", str(exr), "--no-progress"]) == 0
    channels = jaxrt.read_image(exr, channels=True)
    scene = jaxrt.scenes.get("balls", size_factor=1)
    want = jaxrt.render(scene, width=16, height=16, max_depth=1, stats=True, progress=False)
    np.testing.assert_allclose(channels["RGB"], want.image, rtol=1e-6)
    expected = want.stats.channels()
    assert set(expected) <= set(channels)
    assert "primary.tests" in expected and "shadow.light2.rays" in expected
    for name, array in expected.items():
        np.testing.assert_array_equal(channels[name], array, err_msg=name)
    assert main([*args, "-o", str(png), "--stats", str(tmp_path / "a.png")]) == 2
