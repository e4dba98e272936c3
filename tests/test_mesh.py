"""Mesh loading through trimesh: formats, defaults, errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jaxrt.errors import SceneFileError
from jaxrt.io import load, load_mesh
from jaxrt.io.mesh import MESH_BACKGROUND, MESH_KD


@pytest.fixture
def box():
    return trimesh.creation.box(extents=(2.0, 1.0, 0.5))


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "off"])
def test_formats_load_with_right_triangle_count(tmp_path, box, ext):
    path = tmp_path / f"box.{ext}"
    box.export(path)
    s = load(path)
    assert s.num_triangles == 12 and s.num_spheres == 0
    assert s.name == "box"
    lo, hi = s.bounds()
    np.testing.assert_allclose(hi - lo, [2.0, 1.0, 0.5], atol=1e-6)
    # total area survives: the same surface, not just the same count
    v = s.tri_vertices.transpose(2, 0, 1)
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
    assert area == pytest.approx(box.area, rel=1e-6)


def test_defaults_flat_material_camera_light(tmp_path, box):
    box.export(tmp_path / "b.obj")
    s = load_mesh(tmp_path / "b.obj")
    assert not s.tri_smooth.any()
    # flat normals equal the geometric normals, outward for trimesh's box
    v = s.tri_vertices.transpose(2, 0, 1)
    g = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    for corner in range(3):
        np.testing.assert_allclose(s.tri_normals[corner].T, g, atol=1e-12)
    centres = v.mean(axis=1)
    assert np.all((g * centres).sum(axis=1) > 0)
    assert s.materials.count == 1 and s.materials.kd[0] == MESH_KD and s.materials.ks[0] == 0
    assert (s.tri_material == 0).all()
    np.testing.assert_array_equal(s.background, MESH_BACKGROUND)
    assert s.num_lights == 1
    np.testing.assert_array_equal(s.light_color, np.ones((3, 1)))
    # the camera looks at the mesh centre from outside it
    np.testing.assert_allclose(s.camera.at, [0, 0, 0], atol=1e-9)
    assert np.linalg.norm(s.camera.eye) > 2


def test_gltf_scene_with_several_nodes_is_flattened(tmp_path):
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(subdivisions=1)
    b.apply_translation([5, 0, 0])
    trimesh.Scene([a, b]).export(tmp_path / "two.glb")
    s = load(tmp_path / "two.glb")
    assert s.num_triangles == 12 + 80
    assert s.bounds()[1][0] == pytest.approx(6.0, abs=1e-6)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(SceneFileError) as err:
        load_mesh(tmp_path / "none.obj")
    assert err.value.line is None
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF\x02\x00\x00\x00garbage-garbage")
    with pytest.raises(SceneFileError) as err:
        load(bad)
    assert err.value.line is None and str(bad) in str(err.value)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(SceneFileError):
        load(empty)
