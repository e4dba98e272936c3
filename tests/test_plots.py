"""Tests of the depth profile (jaxrt.tree_profile) and the counter heatmaps (jaxrt.heatmaps)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

import jaxrt
from jaxrt.errors import JaxrtError, SceneError
from jaxrt.heatmaps import STATISTICS, compare_heatmaps, heatmap, save_heatmaps
from jaxrt.stats import KindStats, PacketCounts, RenderStats
from jaxrt.traverse import COUNTERS, Counters
from jaxrt.tree import LEAF, TreeArrays, TreeStats, node_boxes
from jaxrt.tree_profile import (
    DepthLevel,
    depth_profile,
    format_depth_profiles,
    node_depths,
    plot_depth_profiles,
)

C_T, C_I = 1.0, 2.0  # distinct costs, so a swapped C_T / C_I shows


# ----------------------------------------------------------------------------------------------
# Trees
# ----------------------------------------------------------------------------------------------
def make_tree(axis, split, child, count, leaf_prims, lo=(0, 0, 0), hi=(1, 1, 1), **stats):
    n = len(axis)
    leaf = np.asarray(axis) == LEAF
    defaults = dict(
        kind="hand",
        nodes=n,
        leaves=int(leaf.sum()),
        empty_leaves=int((leaf & (np.asarray(count) == 0)).sum()),
        depth=0,
        references=len(leaf_prims),
        primitives=len(set(leaf_prims)),
        sah_cost=0.0,
        params={"traversal_cost": C_T, "intersection_cost": C_I},
    )
    defaults.update(stats)
    return TreeArrays(
        axis=np.asarray(axis, np.int32),
        split=np.asarray(split, np.float32),
        child=np.asarray(child, np.int32),
        count=np.asarray(count, np.int32),
        leaf_prims=np.asarray(leaf_prims, np.int32),
        lo=np.asarray(lo, np.float64),
        hi=np.asarray(hi, np.float64),
        stats=TreeStats(**defaults),
    )


def tiny_tree() -> TreeArrays:
    """The unit cube split at x = 0.5 (node 0) into a leaf of 3 primitives (node 1) and a node
    split at y = 0.25 (node 2) into an empty leaf (node 3) and a leaf of 2 (node 4).

    Surface areas: root 6; nodes 1, 2: 4; node 3 ([.5,1]x[0,.25]x[0,1]): 1.75; node 4: 3.25.
    SAH terms (C_T = 1, C_I = 2, over SA(root) = 6): depth 0: 6/6; depth 1: (4 + 2*3*4)/6 =
    28/6; depth 2: (2*0*1.75 + 2*2*3.25)/6 = 13/6; total 47/6.
    """
    return make_tree(
        axis=[0, LEAF, 1, LEAF, LEAF],
        split=[0.5, 0, 0.25, 0, 0],
        child=[1, 0, 3, 3, 3],
        count=[0, 3, 0, 0, 2],
        leaf_prims=[0, 1, 2, 1, 3],
        depth=2,
        sah_cost=47 / 6,
    )


def complete_tree(levels: int) -> TreeArrays:
    """A complete binary tree of ``levels`` levels (2**levels - 1 nodes), one primitive per
    leaf, breadth-first numbered (node i's children: 2i + 1, 2i + 2), splits at the middle."""
    n, inner = 2**levels - 1, 2 ** (levels - 1) - 1
    i = np.arange(n)
    return make_tree(
        axis=np.where(i < inner, i % 3, LEAF),
        split=np.zeros(n),  # planes on a box face: the areas do not matter here
        child=np.where(i < inner, 2 * i + 1, i - inner),
        count=(i >= inner).astype(np.int32),
        leaf_prims=np.arange(n - inner),
        depth=levels - 1,
    )


@pytest.fixture(scope="module")
def real_trees():
    """Real BSP and KD trees of a sphere scene and a triangle scene (with empty leaves)."""
    scenes = {
        "balls": jaxrt.scenes.get("balls", size_factor=2),
        "tree": jaxrt.scenes.get("tree", size_factor=4),
    }
    return {
        (s, k): jaxrt.build(scene, k).arrays for s, scene in scenes.items() for k in ("bsp", "kd")
    }


# ----------------------------------------------------------------------------------------------
# Depth profile
# ----------------------------------------------------------------------------------------------
def test_tiny_tree_by_hand():
    prof = depth_profile(tiny_tree())
    assert [lv.depth for lv in prof] == [0, 1, 2]
    assert [lv.nodes for lv in prof] == [1, 2, 2]
    assert [lv.interior for lv in prof] == [1, 1, 0]
    assert [lv.leaves for lv in prof] == [0, 1, 2]
    assert [lv.empty_leaves for lv in prof] == [0, 0, 1]
    assert [lv.references for lv in prof] == [0, 3, 2]
    assert [lv.max_prims_per_leaf for lv in prof] == [0, 3, 2]
    assert math.isnan(prof[0].mean_prims_per_leaf)
    assert math.isnan(prof[0].mean_prims_per_nonempty_leaf)
    assert [lv.mean_prims_per_leaf for lv in prof[1:]] == [3.0, 1.0]  # (0 + 2) / 2 leaves
    assert [lv.mean_prims_per_nonempty_leaf for lv in prof[1:]] == [3.0, 2.0]
    # Areas over SA(root) = 6; the SAH terms and shares worked in tiny_tree's docstring.
    np.testing.assert_allclose([lv.interior_area for lv in prof], [1, 4 / 6, 0], rtol=1e-12)
    np.testing.assert_allclose([lv.leaf_ref_area for lv in prof], [0, 12 / 6, 6.5 / 6], rtol=1e-12)
    np.testing.assert_allclose([lv.sah_cost for lv in prof], [6 / 6, 28 / 6, 13 / 6], rtol=1e-12)
    np.testing.assert_allclose(
        [lv.sah_share for lv in prof], [6 / 47, 28 / 47, 13 / 47], rtol=1e-12
    )
    assert all(isinstance(lv, DepthLevel) for lv in prof)


def test_tiny_tree_costs_and_accel_input():
    tree = tiny_tree()
    # Explicit costs override the tree's parameters: C_T = 0 leaves only the leaf terms.
    prof = depth_profile(tree, traversal_cost=0.0, intersection_cost=1.0)
    np.testing.assert_allclose(
        [lv.sah_share for lv in prof], [0, 12 / 18.5, 6.5 / 18.5], rtol=1e-12
    )

    class AccelLike:  # what jaxrt.build returns: the tree as .arrays
        arrays = tree

    assert depth_profile(AccelLike()) == depth_profile(tree)
    no_costs = make_tree([LEAF], [0], [0], [1], [0], params={})
    with pytest.raises(SceneError, match="traversal_cost"):
        depth_profile(no_costs)


def test_node_depths_and_bad_trees():
    np.testing.assert_array_equal(node_depths(tiny_tree()), [0, 1, 1, 2, 2])
    # Node 4 is unreachable: depth -1, and left out of the profile.
    lone = make_tree([0, LEAF, LEAF, LEAF], [0.5, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [])
    np.testing.assert_array_equal(node_depths(lone), [0, 1, 1, -1])
    assert sum(lv.nodes for lv in depth_profile(lone)) == 3
    # A cycle (node 2's children are nodes 1 and 2 again) and a child outside the arrays.
    cycle = make_tree([0, LEAF, 1], [0.5, 0, 0.5], [1, 0, 1], [0, 0, 0], [])
    with pytest.raises(SceneError, match="not a tree"):
        node_depths(cycle)
    with pytest.raises(SceneError, match="not a tree"):
        depth_profile(cycle)
    outside = make_tree([0, LEAF, LEAF], [0.5, 0, 0], [2, 0, 0], [0, 0, 0], [])
    with pytest.raises(SceneError, match="outside"):
        depth_profile(outside)
    # Two interior nodes sharing children, with unreached nodes to spare (no overflow).
    shared = make_tree(
        [0, 1, 1, LEAF, LEAF, LEAF, LEAF], [0.5] * 3 + [0] * 4, [1, 3, 3, 0, 0, 0, 0], [0] * 7, []
    )
    with pytest.raises(SceneError, match="twice"):
        depth_profile(shared)


@pytest.mark.parametrize("scene", ["balls", "tree"])
@pytest.mark.parametrize("kind", ["bsp", "kd"])
def test_real_trees(real_trees, scene, kind):
    tree = real_trees[scene, kind]
    st = tree.stats
    prof = depth_profile(tree)
    assert len(prof) == st.depth + 1
    assert [lv.depth for lv in prof] == list(range(st.depth + 1))
    assert sum(lv.nodes for lv in prof) == st.nodes
    assert sum(lv.leaves for lv in prof) == st.leaves
    assert sum(lv.empty_leaves for lv in prof) == st.empty_leaves
    assert sum(lv.references for lv in prof) == st.references
    assert all(lv.nodes == lv.interior + lv.leaves for lv in prof)
    assert prof[0].nodes == 1 and prof[-1].interior == 0
    np.testing.assert_array_equal([lv.nodes for lv in prof], np.bincount(node_depths(tree)))
    assert max(lv.max_prims_per_leaf for lv in prof) == tree.count.max()
    # The shares sum to 1; the per-level areas give back the builder's SAH cost.
    assert math.isclose(sum(lv.sah_share for lv in prof), 1.0, rel_tol=1e-12)
    c_t, c_i = st.params["traversal_cost"], st.params["intersection_cost"]
    cost = sum(c_t * lv.interior_area + c_i * lv.leaf_ref_area for lv in prof)
    assert math.isclose(cost, st.sah_cost, rel_tol=1e-6)
    assert math.isclose(sum(lv.sah_cost for lv in prof), st.sah_cost, rel_tol=1e-6)
    # The walk's boxes are node_boxes': the per-level areas agree with them.
    boxes = node_boxes(tree).astype(np.float64)  # (float32 values; areas in float64)
    e = boxes[:, 3:] - boxes[:, :3]
    sa = (
        2
        * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0])
        / (2 * (e[0, 0] * e[0, 1] + e[0, 1] * e[0, 2] + e[0, 2] * e[0, 0]))
    )
    depth = node_depths(tree)
    inner = tree.axis != LEAF
    np.testing.assert_allclose(
        [lv.interior_area for lv in prof],
        np.bincount(depth[inner], sa[inner], minlength=len(prof)),
        rtol=1e-12,
    )


def test_empty_scene_tree():
    tree = jaxrt.build(jaxrt.Scene.build(lights=[[1, 1, 1]]), "kd").arrays
    (root,) = depth_profile(tree)
    assert (root.nodes, root.leaves, root.empty_leaves, root.max_prims_per_leaf) == (1, 1, 1, 0)
    assert root.sah_share == 0.0 and root.mean_prims_per_leaf == 0.0
    assert math.isnan(root.mean_prims_per_nonempty_leaf)


def test_million_node_tree():
    """A complete tree of 2^20 - 1 nodes is profiled level by level (the walk is vectorised;
    benchmarks, not tests, time it)."""
    tree = complete_tree(20)  # 1 048 575 nodes
    prof = depth_profile(tree)
    assert [lv.nodes for lv in prof] == [2**k for k in range(20)]
    assert prof[-1].leaves == 2**19 and prof[-2].leaves == 0
    assert sum(lv.references for lv in prof) == 2**19


def test_format_depth_profiles(real_trees):
    profiles = {k: depth_profile(real_trees["balls", k]) for k in ("bsp", "kd")}
    text = format_depth_profiles(profiles)
    lines = text.splitlines()
    deepest = max(len(p) for p in profiles.values())
    assert len(lines) == 2 + deepest + 1  # header, rule, one row per depth, the "all" row
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[0] == "depth"
    for k in ("bsp", "kd"):
        for col in ("nodes", "leaves", "empty", "prims/leaf", "prims/non-empty", "max", "SAH %"):
            assert f"{k} {col}" in header
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert [r[0] for r in rows] == [str(d) for d in range(deepest)] + ["all"]
    assert len({len(line) for line in lines}) == 1  # padded: every line equally long
    for k, prof in profiles.items():
        col = {name: header.index(f"{k} {name}") for name in ("nodes", "empty", "SAH %")}
        for d, lv in enumerate(prof):
            assert rows[d][col["nodes"]] == str(lv.nodes)
            assert rows[d][col["empty"]] == str(lv.empty_leaves)
            assert float(rows[d][col["SAH %"]]) == pytest.approx(100 * lv.sah_share, abs=0.05)
        for d in range(len(prof), deepest):  # the shallower tree's missing levels are blank
            assert rows[d][col["nodes"]] == ""
        assert rows[-1][col["nodes"]] == str(real_trees["balls", k].stats.nodes)
        assert rows[-1][col["SAH %"]] == "100.0"
    # The root level has no leaf: its means and max read "-".
    assert rows[0][header.index("kd prims/leaf")] == "-"
    assert rows[0][header.index("kd max")] == "-"


def test_plot_depth_profiles():
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    profiles = {"bsp": depth_profile(complete_tree(12)), "kd": depth_profile(tiny_tree())}
    fig = plot_depth_profiles(profiles, title="t")
    assert isinstance(fig, Figure)
    ax_nodes, ax_prims, ax_sah = fig.axes
    assert [len(ax.get_lines()) for ax in fig.axes] == [6, 4, 2]  # lines per tree kind
    labels = [line.get_label() for line in ax_nodes.get_lines()]
    assert labels[:3] == ["bsp nodes", "bsp leaves", "bsp empty leaves"]
    assert labels[3] == "kd nodes"
    assert ax_nodes.get_yscale() == "log"  # 1 .. 2048 nodes per level: three decades
    assert ax_sah.get_yscale() == "linear"
    np.testing.assert_allclose(
        ax_sah.get_lines()[1].get_ydata(), [100 * 6 / 47, 100 * 28 / 47, 100 * 13 / 47]
    )
    np.testing.assert_array_equal(ax_nodes.get_lines()[0].get_xdata(), np.arange(12))
    assert "depth" in ax_sah.get_xlabel() and fig.get_suptitle() == "t"
    # No leaves at depth 0: no max drawn there (a gap, not a 0).
    assert np.isnan(ax_prims.get_lines()[1].get_ydata()[0])
    assert len(plot_depth_profiles({}).axes) == 3


# ----------------------------------------------------------------------------------------------
# Heatmaps
# ----------------------------------------------------------------------------------------------
H, W = 6, 8


def kind_stats(scale: int, seed: int) -> KindStats:
    """Hand-made counters: counter i of pixel (y, x) = scale * (i + 1) * (y * W + x) + seed."""
    base = np.arange(H * W, dtype=np.int64).reshape(H, W)
    counters = Counters(*(scale * (i + 1) * base + seed for i in range(len(COUNTERS))))
    return KindStats(
        counters=counters,
        rays=np.full((H, W), 2, np.int64),
        packets=PacketCounts(packets=1, steps=1, idle=0),
    )


def render_stats(scale: int) -> RenderStats:
    return RenderStats(
        primary=kind_stats(scale, 0),
        reflections=(kind_stats(scale, 1),),
        shadow=kind_stats(scale, 2),
        shadow_per_light=(kind_stats(scale, 3), kind_stats(scale, 4)),
    )


class Result:
    """A RenderResult-like object: .stats and .image."""

    def __init__(self, stats, image):
        self.stats, self.image = stats, image


def colorbar_label(fig, index=0) -> str:
    images = [im for ax in fig.axes for im in ax.images if im.colorbar is not None]
    return images[index].colorbar.ax.get_ylabel()


def test_heatmap_figure_and_colorbar():
    pytest.importorskip("matplotlib")
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    st = render_stats(1)
    fig = heatmap(st, "tests", "shadow.light1")
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 2  # the map and its colour bar
    (im,) = fig.axes[0].images
    assert im.colorbar is not None and im.colorbar.ax is fig.axes[1]
    assert colorbar_label(fig) == "primitive tests per pixel\n(shadow.light1 rays)"
    np.testing.assert_array_equal(im.get_array(), st.shadow_per_light[1].counters.tests)
    assert im.get_clim() == (0.0, float(st.shadow_per_light[1].counters.tests.max()))
    # tests = 3 * (0 .. 47) + 4 over 2 rays a pixel
    assert fig.axes[0].get_title() == f"shadow.light1 tests: {(3 * 23.5 + 4) / 2:.3g} per ray"

    # Every statistic of every kind; vmax, title and log scale.
    for kind in st.kinds():
        for counter in STATISTICS:
            assert "per pixel" in colorbar_label(heatmap(st, counter, kind))
    fig = heatmap(st, "rays", vmax=1.5, title="mine", log=True)
    (im,) = fig.axes[0].images
    assert isinstance(im.norm, LogNorm) and im.get_clim() == (1.0, 1.5)
    assert colorbar_label(fig) == "rays cast per pixel\n(primary rays, log scale)"
    assert fig.axes[0].get_title() == "mine"


def test_heatmap_inputs_and_errors():
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    st = render_stats(1)
    # A render result, one KindStats, a bare array, and drawing into given axes.
    fig = heatmap(Result(st, None), "interior", "reflection1")
    assert fig.axes[0].images[0].get_array().max() == st.reflections[0].counters.interior.max()
    fig = heatmap(st.shadow, "leaves")
    assert colorbar_label(fig) == "leaves entered per pixel"
    fig = heatmap(np.ones((3, 4)), "iterations")
    assert colorbar_label(fig) == "traversal loop iterations per pixel"
    assert fig.axes[0].get_title() == "iterations"
    host = Figure()
    ax1, ax2 = host.subplots(1, 2)
    assert heatmap(st, "tests", ax=ax2) is host
    assert len(host.axes) == 3 and ax2.images and not ax1.images
    with pytest.raises(SceneError, match="unknown statistic"):
        heatmap(st, "visits")
    with pytest.raises(SceneError, match="reflection2"):
        heatmap(st, "tests", "reflection2")
    with pytest.raises(SceneError, match=r"\(H, W\) array"):
        heatmap(np.ones((2, 2, 3)))


def test_compare_heatmaps_one_shared_scale():
    pytest.importorskip("matplotlib")
    bsp, kd = render_stats(1), render_stats(5)
    image = np.linspace(0, 1, H * W * 3).reshape(H, W, 3)
    results = {"bsp": Result(bsp, image), "kd": Result(kd, image)}
    fig = compare_heatmaps(results, "tests")
    # The image, the two maps, one colour bar.
    assert len(fig.axes) == 4
    assert [ax.get_title().split(":")[0] for ax in fig.axes[:3]] == ["image", "bsp", "kd"]
    heat = [ax.images[0] for ax in fig.axes[1:3]]
    top = float(max(bsp.primary.counters.tests.max(), kd.primary.counters.tests.max()))
    assert top > float(bsp.primary.counters.tests.max())  # a per-panel scale would differ
    assert [im.get_clim() for im in heat] == [(0.0, top), (0.0, top)]
    assert heat[0].colorbar is None and heat[1].colorbar is not None  # one bar for both
    assert colorbar_label(fig) == "primitive tests per pixel\n(primary rays)"
    shown = fig.axes[0].images[0].get_array()
    assert shown.shape == (H, W, 3) and shown.max() <= 1.0
    assert f"max {top:.4g}" in fig.get_suptitle()

    # The robust scale: a percentile of both panels' pixels pooled.
    fig = compare_heatmaps({"bsp": bsp, "kd": kd}, "leaves", "shadow", percentile=90)
    pooled = np.concatenate([bsp.shadow.counters.leaves.ravel(), kd.shadow.counters.leaves.ravel()])
    p90 = float(np.percentile(pooled, 90))
    assert len(fig.axes) == 3  # no image: the results are bare RenderStats
    assert [ax.images[0].get_clim() for ax in fig.axes[:2]] == [(0.0, p90)] * 2
    assert "p90" in fig.get_suptitle()
    fig = compare_heatmaps(results, "rays", images=False, vmax=7)
    assert len(fig.axes) == 3 and fig.axes[0].images[0].get_clim() == (0.0, 7.0)
    fig = compare_heatmaps(results, images={"bsp image": image, "kd image": image})
    assert len(fig.axes) == 5
    with pytest.raises(SceneError, match="at least one"):
        compare_heatmaps({})


def test_save_heatmaps(tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    st = render_stats(2)
    paths = save_heatmaps(Result(st, None), tmp_path / "maps", "kd")
    expected = {f"kd.{kind}.{counter}.png" for kind in st.kinds() for counter in STATISTICS}
    assert len(paths) == len(expected) == 5 * 5
    assert {p.name for p in paths} == expected
    assert {p.name for p in (tmp_path / "maps").iterdir()} == expected
    for p in paths:
        with Image.open(p) as img:
            assert img.format == "PNG" and img.size[0] > 50 and img.size[1] > 50
    paths = save_heatmaps(st, tmp_path, "", counters=("tests",), kinds=("primary",))
    assert [p.name for p in paths] == ["primary.tests.png"]
    with pytest.raises(SceneError):
        save_heatmaps(st, tmp_path, "x", counters=("nope",))


@pytest.mark.parametrize(
    "call",
    [
        lambda: heatmap(render_stats(1)),
        lambda: compare_heatmaps({"kd": render_stats(1)}),
        lambda: save_heatmaps(render_stats(1), "unused", "kd"),
        lambda: plot_depth_profiles({"kd": depth_profile(tiny_tree())}),
    ],
    ids=["heatmap", "compare_heatmaps", "save_heatmaps", "plot_depth_profiles"],
)
def test_missing_matplotlib(monkeypatch, tmp_path, call):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(JaxrtError, match=r"needs matplotlib: pip install 'jaxrt\[plot\]'"):
        call()
    assert not (tmp_path / "unused").exists()
    # The tables need no matplotlib.
    assert "depth" in format_depth_profiles({"kd": depth_profile(tiny_tree())})
