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


GARBAGE = bytes(range(256)) * 8  # not UTF-8, not any binary mesh format


@pytest.mark.parametrize(
    "ext, reason",
    [
        ("stl", "could not be read as STL: neither a binary STL nor UTF-8 text"),
        ("obj", "could not be read as OBJ: not UTF-8 text"),
        ("off", "could not be read as OFF: not UTF-8 text"),
        ("glb", "could not be read as GLB: incorrect header on GLB file"),
        ("ply", "could not be read as PLY: Not a ply file!"),
        ("gltf", "could not be read as GLTF: not JSON"),
    ],
)
def test_garbage_mesh_gives_the_real_reason(tmp_path, ext, reason):
    bad = tmp_path / f"bad.{ext}"
    bad.write_bytes(GARBAGE)
    with pytest.raises(SceneFileError) as err:
        load(bad)
    msg = str(err.value)
    assert err.value.line is None and msg.startswith(f"{bad}: {reason}"), msg
    assert "\n" not in msg and len(msg) < len(str(bad)) + 300
    # trimesh's ImportError of its encoding guesser is explained, not passed on bare
    assert "No module named" not in msg


def test_internal_trimesh_errors_name_the_format_and_the_exception(tmp_path):
    # valid glTF JSON whose mesh points at a missing accessor: trimesh fails inside
    doc = (
        '{"asset": {"version": "2.0"}, "meshes": [{"primitives": [{"attributes": '
        '{"POSITION": 0}}]}], "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}]}'
    )
    bad = tmp_path / "acc.gltf"
    bad.write_text(doc)
    with pytest.raises(SceneFileError) as err:
        load(bad)
    msg = err.value.message
    assert msg.startswith("could not be read as GLTF (") and "Error: " in msg, msg
    faces = tmp_path / "faces.obj"
    faces.write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    with pytest.raises(SceneFileError) as err:
        load(faces)
    assert err.value.message.startswith("could not be read as OBJ"), err.value.message


def test_reason_is_one_line_and_cut():
    from jaxrt.io.mesh import _reason

    msg = _reason("obj", ValueError("bad\nthing " + "y" * 5000), b"")
    assert "\n" not in msg and len(msg) < 300 and "characters)" in msg
    assert _reason("stl", KeyError("x"), b"") == "could not be read as STL (KeyError: 'x')"
    assert "not enough memory" in _reason("glb", MemoryError(), b"")
    missing = ModuleNotFoundError("No module named 'networkx'", name="networkx")
    assert "optional module 'networkx'" in _reason("obj", missing, b"")


def test_gltf_buffer_that_is_not_a_regular_file_is_refused(tmp_path):
    import os

    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    os.symlink("/dev/zero", tmp_path / "data.bin")
    doc = '{"asset": {"version": "2.0"}, "buffers": [{"uri": "data.bin", "byteLength": 36}]}'
    (tmp_path / "m.gltf").write_text(doc)
    with pytest.raises(SceneFileError) as err:
        load(tmp_path / "m.gltf")
    assert "data.bin: not a regular file" in str(err.value)


def test_cli_garbage_mesh_one_line_no_output(tmp_path, capsys):
    from jaxrt.cli import main

    for ext in ("stl", "obj", "glb"):
        bad = tmp_path / f"bad.{ext}"
        bad.write_bytes(GARBAGE)
        out = tmp_path / "out.png"
        assert main(["render", str(bad), "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"jaxrt: error: {bad}: could not be read as")
        assert not out.exists()
