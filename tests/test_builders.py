"""Builders as plug-ins: the protocol's checks, jaxrt.testing.check_accel against brute force on
every built-in builder and on docs/builders.md's examples, and a broken builder caught."""

from __future__ import annotations

import dataclasses
import pathlib
import re

import numpy as np
import pytest

import jaxrt
from jaxrt import SceneError
from jaxrt.builders import build_kd, check_split_tree, split_tree
from jaxrt.testing import check_accel
from jaxrt.tree import LEAF

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "builders.md"


def _doc_examples() -> list[dict]:
    """The namespaces after running each example of docs/builders.md (the blocks that start
    with ``import numpy``), in the page's order."""
    blocks = re.findall(r"```python\nimport numpy.*?```", DOC.read_text(), re.S)
    spaces = []
    for code in blocks:
        namespace: dict = {}
        exec(compile(code.strip("`").removeprefix("python\n"), str(DOC), "exec"), namespace)
        spaces.append(namespace)
    return spaces


@pytest.fixture(scope="module")
def examples():
    return _doc_examples()


def _scene():
    rng = np.random.default_rng(3)
    c = rng.uniform(-2, 2, (30, 3))
    tris = rng.uniform(-2, 2, (1, 3, 3)) + rng.normal(size=(40, 3, 3)) * 0.4
    return jaxrt.Scene.build(triangles=tris, spheres=np.c_[c, np.full(30, 0.2)], lights=[[0, 0, 9]])


@pytest.mark.parametrize("accel", ["kd", "bsp", "bvh", "none"])
def test_check_accel_passes_every_built_in_builder(accel):
    for scene in (_scene(), jaxrt.scenes.get("balls", size_factor=1)):
        report = check_accel(jaxrt.build(scene, accel), scene, count=2048)
        assert report.rays == 2048 and report.hits > 200 and report.occluders > 200


def test_the_documented_median_builders_render_and_check(examples):
    """The page's two examples: a median-split BVH and a median-split kd-tree, each checked
    against brute force by its own code, rendering the KD tree's picture."""
    bvh_space, kd_space = examples
    bvh, tree, scene = bvh_space["bvh"], kd_space["tree"], kd_space["scene"]
    assert bvh.kind == "median bvh" and bvh.config.bvh and bvh.stats.leaves > 10
    assert bvh.stats.references == bvh.stats.primitives  # each primitive in one leaf
    assert tree.kind == "median" and tree.stats.nodes > 50 and not tree.config.bvh
    assert tree.stats.params["leaf_size"] == 4 and bvh.stats.params["leaf_size"] == 4
    kd = jaxrt.render(scene, accel="kd", width=64, height=64, progress=False).image
    for space in examples:
        assert space["image"].shape == (64, 64, 3) and space["image"].max() > 0
        # The same picture as the KD tree's, up to float32 ties.
        np.testing.assert_allclose(space["image"], kd, atol=1e-5)
    for accel in (tree, bvh):
        with_stats = jaxrt.render(
            scene, accel=accel, width=16, height=16, stats=True, progress=False
        )
        assert with_stats.stats.primary.counters[2].sum() > 0  # its rays ran primitive tests


def _dropping(builder, which: int):
    """``builder`` with one entry of a leaf of more than one primitive dropped."""

    def broken(scene, **params):
        t = builder(scene, **params)
        leaves = np.flatnonzero((t.axis == LEAF) & (t.count > 1))
        i = leaves[which % leaves.size]
        keep = np.ones(t.leaf_prims.size, bool)
        keep[t.child[i]] = False
        count, child = t.count.copy(), t.child.copy()
        count[i] -= 1
        later = (t.axis == LEAF) & (t.child > t.child[i])
        child[later] -= 1
        return split_tree(
            t.axis, t.split, child, count, t.leaf_prims[keep], t.lo, t.hi,
            kind="broken", primitives=t.stats.primitives,
        )  # fmt: skip

    return broken


def test_check_accel_catches_a_primitive_missing_from_a_leaf():
    scene = _scene()
    failures = 0
    for which in range(4):
        tree = jaxrt.build(scene, _dropping(build_kd, which))
        try:
            check_accel(tree, scene, count=4096)
        except AssertionError as err:
            assert "disagree with brute force" in str(err)
            failures += 1
    assert failures >= 3  # a dropped entry may hide behind a neighbour for every ray


def test_check_accel_catches_a_wrong_primitive_id():
    scene = _scene()
    good = jaxrt.build(scene, "kd")
    arrays = good.arrays
    shifted = dataclasses.replace(
        arrays, leaf_prims=(arrays.leaf_prims + 1) % arrays.stats.primitives
    )
    tree = jaxrt.build(scene, lambda s: shifted)
    with pytest.raises(AssertionError, match="disagree with brute force"):
        check_accel(tree, scene, count=2048)


def _arrays(**changes):
    base = dict(
        axis=[0, LEAF, LEAF], split=[0.5, 0, 0], child=[1, 0, 1], count=[0, 1, 1],
        leaf_prims=[0, 1], lo=[0, 0, 0], hi=[1, 1, 1],
    )  # fmt: skip
    base.update(changes)
    return base


def test_split_tree_counts_its_figures():
    t = split_tree(**_arrays(), kind="two leaves", primitives=2)
    s = t.stats
    assert (s.kind, s.nodes, s.leaves, s.empty_leaves, s.depth, s.references) == (
        "two leaves",
        3,
        2,
        0,
        1,
        2,
    )
    # C_T on the root (area 6), C_I on each half (area 4 each) with one reference: 15 + 20 * 8/6.
    assert s.sah_cost == pytest.approx(15 + 20 * 8 / 6)


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(axis=[5, LEAF, LEAF]), "axis outside"),
        (dict(child=[2, 0, 1]), "children are outside"),
        (dict(count=[0, 1, 2]), "outside leaf_prims"),
        (dict(leaf_prims=[0, 7]), "id outside"),
        (dict(lo=[0, 2, 0]), "root box"),
        (dict(split=[0.5, 0]), "one value per node"),
    ],
)
def test_split_tree_refuses_what_is_no_tree(changes, message):
    with pytest.raises(SceneError, match=message):
        split_tree(**_arrays(**changes), kind="bad", primitives=2)


def test_build_refuses_a_builder_that_returns_something_else():
    scene = _scene()
    with pytest.raises(SceneError, match="must return a jaxrt.tree.TreeArrays"):
        jaxrt.build(scene, lambda s: {"axis": [3]})
    kd = build_kd(scene)
    wrong = dataclasses.replace(kd, stats=dataclasses.replace(kd.stats, nodes=kd.stats.nodes + 1))
    with pytest.raises(SceneError, match="figures"):
        check_split_tree(wrong, scene.num_primitives)
    with pytest.raises(SceneError, match="figures"):
        jaxrt.build(scene, lambda s: wrong)
