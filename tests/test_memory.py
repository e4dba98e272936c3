"""Memory estimates of scenes and builds: a scene or tree too large for the machine is refused
with its estimate before anything large is allocated; ordinary ones still build."""

from __future__ import annotations

import ast
import pathlib

import pytest

import jaxrt
from jaxrt import _memory, accel
from jaxrt.errors import SceneError
from jaxrt.scenes import _balls, _tree

SMALL = 2**30  # a 1 GiB machine


def _no_call(what):
    def fail(*args, **kwargs):
        raise AssertionError(f"{what} was called before the memory check")

    return fail


def test_machine_memory_is_plausible():
    have = _memory.machine_memory()
    assert have is None or have > 2**26


def test_estimates_grow_with_size_and_kind():
    n = 1_000_000
    assert _memory.build_bytes("kd", n, 0) > _memory.build_bytes("bvh", n, 0)
    assert _memory.build_bytes("bvh", n, 0) > _memory.build_bytes("bsp", n, 0)
    assert _memory.build_bytes("bsp", n, 0) > _memory.build_bytes("none", n, 0)
    assert _memory.build_bytes("kd", 2 * n, 0) > _memory.build_bytes("kd", n, 0)
    assert _memory.build_bytes("kd", n, 10**9) == _memory.build_bytes("kd", n, 0) + 10**9
    assert _memory.sphereflake_bytes(5_380_840) > _memory.sphereflake_bytes(597_871)
    assert _memory.frozen_bytes(1000, 3000, 1024, 4) > _memory.frozen_bytes(1000, 3000, 1024)


def test_build_over_memory_is_refused_before_building(monkeypatch):
    scene = jaxrt.scenes.get("balls", size_factor=4)
    monkeypatch.setattr(_memory, "machine_memory", lambda: 2**20)  # 1 MiB
    monkeypatch.setattr(accel, "pack_primitives", _no_call("pack_primitives"))
    import jaxrt.builders as builders

    monkeypatch.setattr(builders, "build_kd", _no_call("build_kd"))
    monkeypatch.setattr(builders, "build_bsp", _no_call("build_bsp"))
    monkeypatch.setattr(builders, "build_bvh", _no_call("build_bvh"))
    for kind in ("kd", "bsp", "bvh", "none"):
        with pytest.raises(SceneError) as err:
            jaxrt.build(scene, kind)
        msg = str(err.value)
        assert "GiB" in msg and "0.0 GiB" in msg and f"{scene.num_primitives:,}" in msg, msg
        assert "smaller" in msg
    assert 'accel="none"' in str(pytest.raises(SceneError, jaxrt.build, scene, "kd").value)


def test_balls_over_memory_are_refused_before_allocating(monkeypatch):
    monkeypatch.setattr(_memory, "machine_memory", lambda: SMALL)
    monkeypatch.setattr(_balls.np, "empty", _no_call("np.empty"))
    with pytest.raises(SceneError) as err:
        jaxrt.scenes.get("balls", size_factor=7)
    msg = str(err.value)
    assert "size factor 7" in msg and "5,380,840 spheres" in msg, msg
    assert "GiB" in msg and "1.0 GiB" in msg and "smaller size factor" in msg


def test_tree_over_memory_is_refused_before_allocating(monkeypatch):
    monkeypatch.setattr(_memory, "machine_memory", lambda: SMALL)
    monkeypatch.setattr(_tree, "tree_branches", _no_call("tree_branches"))
    with pytest.raises(SceneError) as err:
        jaxrt.scenes.get("tree", size_factor=16)
    msg = str(err.value)
    assert "size factor 16" in msg and "GiB" in msg and "1.0 GiB" in msg, msg


def test_accelerator_memory_refuses_the_frozen_tree(monkeypatch):
    scene = jaxrt.scenes.get("balls", size_factor=3)
    monkeypatch.setattr(_memory, "device_memory", lambda: 2**20)
    monkeypatch.setattr(accel, "freeze", _no_call("freeze"))
    with pytest.raises(SceneError) as err:
        jaxrt.build(scene, "bsp")
    msg = str(err.value)
    assert "the device's 0.0 GiB" in msg and "primitive rows" in msg, msg


def test_ordinary_scenes_build_under_the_real_memory():
    # the machine's own figure: what any machine running the tests has room for
    scene = jaxrt.scenes.get("balls", size_factor=3)
    for kind in ("kd", "bsp", "none"):
        tree = jaxrt.build(scene, kind)
        assert tree.stats.primitives > 0
    assert jaxrt.scenes.get("tree", size_factor=3).num_triangles > 0


def test_memory_module_imports_only_errors():
    src = pathlib.Path(_memory.__file__).read_text()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ImportFrom) and node.level:
            assert node.module == "errors", node.module
