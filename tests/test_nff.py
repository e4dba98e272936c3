"""NFF reader and writer: every entity, comments, line endings, errors, round trips, speed."""

from __future__ import annotations

import glob
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jaxrt.errors import SceneError, SceneFileError
from jaxrt.io import format_nff, load, load_nff, parse_nff, save, save_nff
from jaxrt.scene import Camera, Materials, Scene, default_light_intensity

VIEW = """v
from 1 -5 2
at 0 0.5 0
up 0 0 1
angle 40
hither 0.01
resolution 64 48
"""

REPO = Path(__file__).resolve().parents[1]

# Tiny radii and such warn that float32 cannot resolve them (SceneRangeWarning); these tests
# are about parsing and formatting, not about rendering.
pytestmark = pytest.mark.filterwarnings("ignore::jaxrt.scene.SceneRangeWarning")


def tri_area(tri):  # (T, 3, 3) rows [tri, corner, axis]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def corners(scene):  # (T, 3 corners, 3 axes)
    return scene.tri_vertices.transpose(2, 0, 1)


# Entities -------------------------------------------------------------------------------


def test_view_block():
    s = parse_nff(VIEW + "s 0 0 0 1\n")
    cam = s.camera
    np.testing.assert_array_equal(cam.eye, [1, -5, 2])
    np.testing.assert_array_equal(cam.at, [0, 0.5, 0])
    np.testing.assert_array_equal(cam.up, [0, 0, 1])
    assert cam.fov == 40 and cam.hither == 0.01
    assert (cam.width, cam.height) == (64, 48)


def test_view_block_spread_over_lines_and_tokens():
    text = "v from 1 -5 2 at\n0 0.5 0\nup 0 0 1 angle 40 hither 0.01 resolution\n64\n48\ns 0 0 0 1"
    assert parse_nff(text).camera.width == 64


def test_background_default_black_and_given():
    assert np.array_equal(parse_nff(VIEW + "s 0 0 0 1\n").background, [0, 0, 0])
    s = parse_nff(VIEW + "b 0.1 0.2 0.3\ns 0 0 0 1\n")
    np.testing.assert_array_equal(s.background, [0.1, 0.2, 0.3])


def test_lights_with_and_without_colour():
    s = parse_nff(VIEW + "l 1 2 3\nl 4 5 6 0.5 0.25 1\nl 7 8 9\ns 0 0 0 1\n")
    assert s.num_lights == 3
    np.testing.assert_array_equal(s.light_position, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    d = default_light_intensity(3)
    assert d == pytest.approx(math.sqrt(3) / 6)
    np.testing.assert_array_equal(s.light_color[:, 0], [d, d, d])
    np.testing.assert_array_equal(s.light_color[:, 1], [0.5, 0.25, 1])
    np.testing.assert_array_equal(s.light_color[:, 2], [d, d, d])


def test_no_lights_gets_default_light_and_no_view_gets_framing_camera():
    s = parse_nff("s 0 0 0 1\n")
    assert s.num_lights == 1
    np.testing.assert_allclose(s.light_color, default_light_intensity(1))
    # the framing camera looks at the scene centre
    np.testing.assert_allclose(s.camera.at, [0, 0, 0], atol=1e-12)
    assert np.linalg.norm(s.camera.eye) > 1


def test_materials_fields_and_default_material():
    s = parse_nff(
        VIEW + "s 0 0 0 1\nf 1 0.5 0.25 0.7 0.3 20 0.1 1.5\ns 3 0 0 1\n"
        "f 0 1 0 1 0 1 0 1\np 3 0 0 0 1 0 0 0 1 0\n"
    )
    m = s.materials
    assert m.count == 3
    # default material: white, Kd 1, Ks 0, Shine 1, T 0, ior 1
    np.testing.assert_array_equal(m.color[:, 0], [1, 1, 1])
    assert (m.kd[0], m.ks[0], m.shine[0], m.transmittance[0], m.ior[0]) == (1, 0, 1, 0, 1)
    np.testing.assert_array_equal(m.color[:, 1], [1, 0.5, 0.25])
    assert (m.kd[1], m.ks[1], m.shine[1], m.transmittance[1], m.ior[1]) == (0.7, 0.3, 20, 0.1, 1.5)
    np.testing.assert_array_equal(s.sph_material, [0, 1])
    np.testing.assert_array_equal(s.tri_material, [2])


def test_no_default_material_when_f_comes_first():
    s = parse_nff(VIEW + "f 1 0 0 1 0 1 0 1\ns 0 0 0 1\n")
    assert s.materials.count == 1 and s.sph_material[0] == 0
    np.testing.assert_array_equal(s.materials.color[:, 0], [1, 0, 0])


def test_sphere_and_negative_radius():
    s = parse_nff(VIEW + "s 1 2 3 0.5\ns -1 -2 -3 -2\n")
    np.testing.assert_array_equal(s.sph_center, [[1, -1], [2, -2], [3, -3]])
    np.testing.assert_array_equal(s.sph_radius, [0.5, 2])


def test_many_spheres_fast_path_matches_slow_path():
    rows = np.random.default_rng(1).uniform(-10, 10, size=(50, 4))
    rows[:, 3] = np.abs(rows[:, 3]) + 0.1
    fast = parse_nff("".join("s %r %r %r %r\n" % tuple(r) for r in rows.tolist()))
    slow = parse_nff("".join("s %r %r %r %r\nb 0 0 0\n" % tuple(r) for r in rows.tolist()))
    np.testing.assert_array_equal(fast.sph_center, rows[:, :3].T)
    np.testing.assert_array_equal(fast.sph_radius, rows[:, 3])
    np.testing.assert_array_equal(fast.sph_center, slow.sph_center)


@pytest.mark.parametrize("segments", [3, 8, 12])
def test_cone_tessellated_on_surface(segments):
    base, rb, apex, ra = np.array([1.0, 2, 3]), 2.0, np.array([1.0, 2, 7]), 0.5
    s = parse_nff(VIEW + "c\n1 2 3 2\n1 2 7 0.5\n", cone_segments=segments)
    assert s.num_triangles == 2 * segments
    assert s.tri_smooth.all()
    v = corners(s).reshape(-1, 3)
    axis = (apex - base) / np.linalg.norm(apex - base)
    t = (v - base) @ axis / np.linalg.norm(apex - base)
    assert np.all(np.isclose(t, 0) | np.isclose(t, 1))
    radial = np.linalg.norm((v - base) - np.outer((v - base) @ axis, axis), axis=1)
    np.testing.assert_allclose(radial, rb + (ra - rb) * t, atol=1e-12)
    n = s.tri_normals.transpose(2, 0, 1).reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1)
    # outward: normals point away from the axis
    outward = (v - base) - np.outer((v - base) @ axis, axis)
    assert np.all((n * outward).sum(axis=1) > 0)


def test_cone_inside_only_faces_inwards():
    s = parse_nff(VIEW + "c 0 0 0 -1 0 0 2 -1\n", cone_segments=6)
    v = corners(s).reshape(-1, 3)
    n = s.tri_normals.transpose(2, 0, 1).reshape(-1, 3)
    radial = v.copy()
    radial[:, 2] = 0
    assert np.all((n * radial).sum(axis=1) < 0)
    geo = np.cross(corners(s)[:, 1] - corners(s)[:, 0], corners(s)[:, 2] - corners(s)[:, 0])
    centre = corners(s).mean(axis=1)
    centre[:, 2] = 0
    assert np.all((geo * centre).sum(axis=1) < 0)


def test_polygon_triangle_flat():
    s = parse_nff(VIEW + "p 3\n0 0 0\n1 0 0\n0 1 0\n")
    assert s.num_triangles == 1 and not s.tri_smooth[0]
    np.testing.assert_array_equal(corners(s)[0], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(s.tri_normals[:, :, 0], [[0, 0, 1]] * 3)


def test_polygon_quad_two_triangles_same_orientation():
    s = parse_nff(VIEW + "p 4\n0 0 0\n2 0 0\n2 1 0\n0 1 0\n")
    assert s.num_triangles == 2
    assert tri_area(corners(s)).sum() == pytest.approx(2.0)
    np.testing.assert_allclose(s.tri_normals.transpose(2, 0, 1).reshape(-1, 3), [[0, 0, 1]] * 6)
    # every triangle corner is one of the quad's corners
    quad = {(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)}
    assert {tuple(p) for p in corners(s).reshape(-1, 3).tolist()} <= quad


def polygon_area(pts2d):
    x, y = pts2d[:, 0], pts2d[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def star(k=5, r_out=2.0, r_in=0.8):
    ang = np.pi / 2 + np.arange(2 * k) * np.pi / k
    r = np.where(np.arange(2 * k) % 2 == 0, r_out, r_in)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


@pytest.mark.parametrize("shape", ["L", "star", "comb"])
@pytest.mark.parametrize("plane", ["xy", "yz", "xz-flipped", "tilted"])
def test_concave_polygon_area_and_normals(shape, plane):
    pts2 = {
        "L": np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float),
        "star": np.roll(star(), 1, axis=0),  # vertex 1 is a tip: a convex corner
        "comb": np.array(
            [
                [0, 0],
                [5, 0],
                [5, 3],
                [4, 3],
                [4, 1],
                [3, 1],
                [3, 3],
                [2, 3],
                [2, 1],
                [1, 1],
                [1, 3],
                [0, 3],
            ],
            float,
        ),
    }[shape]
    zeros = np.zeros(len(pts2))
    pts = {
        "xy": np.column_stack([pts2, zeros]),
        "yz": np.column_stack([zeros, pts2]),
        "xz-flipped": np.column_stack([pts2[:, 0], zeros, pts2[:, 1]]),  # normal -y
        "tilted": np.column_stack([pts2[:, 0], pts2[:, 1] * 0.6, pts2[:, 1] * 0.8]),
    }[plane]
    body = "".join("%r %r %r\n" % tuple(p) for p in pts.tolist())
    s = parse_nff(VIEW + f"p {len(pts)}\n" + body)
    assert s.num_triangles == len(pts) - 2
    assert tri_area(corners(s)).sum() == pytest.approx(polygon_area(pts2), rel=1e-12)
    # all triangles face the way the polygon does (first three vertices: a convex corner)
    expected = np.cross(pts[1] - pts[0], pts[2] - pts[0])
    expected /= np.linalg.norm(expected)
    n = s.tri_normals[0].T
    np.testing.assert_allclose(n, np.broadcast_to(expected, n.shape), atol=1e-12)


def test_large_concave_gear_like_polygon():
    k = 72  # a 144-vertex concave face, as in SPD's gears
    ang = np.arange(2 * k) * np.pi / k
    r = np.where(np.arange(2 * k) % 2 == 0, 1.0, 0.9)
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(2 * k, 3.0)])
    s = parse_nff(VIEW + f"p {2 * k}\n" + "".join("%r %r %r\n" % tuple(p) for p in pts.tolist()))
    assert s.num_triangles == 2 * k - 2
    assert tri_area(corners(s)).sum() == pytest.approx(polygon_area(pts[:, :2]), rel=1e-12)


def test_patch_smooth_with_normals():
    s = parse_nff(VIEW + "pp 3\n0 0 0 0 0 1\n1 0 0 0 0 2\n0 1 0 0 1 1\n")
    assert s.num_triangles == 1 and s.tri_smooth[0]
    np.testing.assert_allclose(
        s.tri_normals[:, :, 0], [[0, 0, 1], [0, 0, 1], [0, 2**-0.5, 2**-0.5]]
    )


def test_patch_quad_triangulated_with_matching_normals():
    text = VIEW + "pp 4\n0 0 0 0 0 1\n1 0 0 1 0 1\n1 1 0 1 1 1\n0 1 0 0 1 1\n"
    s = parse_nff(text)
    assert s.num_triangles == 2 and s.tri_smooth.all()
    v = corners(s).reshape(-1, 3)
    n = s.tri_normals.transpose(2, 0, 1).reshape(-1, 3)
    expected = np.column_stack([v[:, 0], v[:, 1], np.ones(len(v))])
    np.testing.assert_allclose(n, expected / np.linalg.norm(expected, axis=1, keepdims=True))


def test_mixed_flat_and_smooth_order_kept():
    s = parse_nff(
        VIEW + "p 3 0 0 0 1 0 0 0 1 0\npp 3 0 0 1 0 0 1 1 0 1 0 0 1 0 1 1 0 0 1\n"
        "p 3 0 0 2 1 0 2 0 1 2\n"
    )
    np.testing.assert_array_equal(s.tri_smooth, [False, True, False])
    np.testing.assert_array_equal(s.tri_vertices[0, 2], [0, 1, 2])


def test_batched_triangles_match_single():
    rng = np.random.default_rng(2)
    tris = rng.normal(size=(20, 3, 3))
    many = parse_nff(
        "".join("p 3\n" + "%r %r %r\n" * 3 % tuple(np.ravel(t).tolist()) for t in tris.tolist())
    )
    np.testing.assert_array_equal(corners(many), tris)
    nrm = rng.normal(size=(20, 3, 3))
    rows = np.concatenate([tris, nrm], axis=2)
    pp = parse_nff(
        "".join(
            "pp 3\n" + "%r %r %r %r %r %r\n" * 3 % tuple(np.ravel(t).tolist())
            for t in rows.tolist()
        )
    )
    np.testing.assert_array_equal(corners(pp), tris)
    np.testing.assert_allclose(
        pp.tri_normals.transpose(2, 0, 1), nrm / np.linalg.norm(nrm, axis=2, keepdims=True)
    )


# Lexical matters ----------------------------------------------------------------------------


def test_comments_crlf_tabs_scientific():
    text = (
        "# a comment line\r\n" + VIEW.replace("\n", "  \r\n") + "b 0 0 0 # trailing comment\r\n"
        "#s 9 9 9 9\r\n"
        "s\t1.11022e-16  -2.5E+01\t3e0 1.0e-1   \r\n"
        "\r\n"
    )
    s = parse_nff(text)
    assert s.num_spheres == 1
    np.testing.assert_array_equal(s.sph_center[:, 0], [1.11022e-16, -25.0, 3.0])
    assert s.sph_radius[0] == 0.1


def test_error_line_numbers_with_crlf_and_comments():
    text = "# one\r\n# two\r\ns 0 0 0 1 # three\r\ns 0 0 x 1\r\n"
    with pytest.raises(SceneFileError) as err:
        parse_nff(text, path="t.nff")
    assert err.value.line == 4 and err.value.path == "t.nff"
    assert str(err.value).startswith("t.nff:4: ")


# Errors ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("v\nfrom 0 0 abc\nat 0 0 0\n", 2, ["expected 3 numbers after 'from'", "'abc'"]),
        ("v\nfrom 0 0 1\nup 0 0 1\n", 3, ["expected 'at'", "'up'"]),
        (
            "v\nfrom 0 -1 0\nat 0 0 0\nup 0 0 1\nangle 45\nhither 1\nresolution 0 10\n",
            7,
            ["resolution"],
        ),
        (
            "v\nfrom 0 -1 0\nat 0 0 0\nup 0 0 1\nangle 45\nhither 1\nresolution 10 -5\n",
            7,
            ["resolution"],
        ),
        (
            "v\nfrom 0 -1 0\nat 0 0 0\nup 0 0 1\nangle 200\nhither 1\nresolution 10 10\n",
            5,
            ["angle"],
        ),
        ("v\nfrom 0 0 0\nat 0 0 0\nup 0 0 1\nangle 45\nhither 1\nresolution 10 10\n", 1, ["view"]),
        ("s 0 0 0 1\nq 1 2 3\n", 2, ["unknown entity 'q'"]),
        ("s 0 0 0 1\n\n\n7\n", 4, ["unexpected number '7'"]),
        (
            "p 4\n0 0 0\n1 0 0\n",
            3,
            ["unexpected end of file in polygon", "expected 4 vertices, got 2"],
        ),
        ("p 4\n0 0 0\n1 0 0\ns 0 0 0 1\n", 4, ["vertex 3", "'s'"]),
        ("p x\n", 1, ["vertex count"]),
        ("p 2\n0 0 0\n1 0 0\n", 1, ["at least 3"]),
        ("pp 3\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0\n", 4, ["end of file", "got 2"]),
        ("s 0 0 nan 1\n", 1, ["non-finite number"]),
        ("s 1 2 3 4\ns 0 0 inf 1\ns 1 1 1 1\n", 2, ["non-finite number"]),
        ("s 0 0 0 1\ns 0 1e400 0 1\n", 2, ["non-finite"]),
        ("s 0 0 0 1\ns 0 0 0 0\ns 1 1 1 1\n", 2, ["radius"]),
        ("s 0 0 0\n", 1, ["end of file", "sphere"]),
        ("s 0 0 0 1\ns 0 0 0\ns 1 1 1 1\n", 3, ["expected 4 numbers after 's'", "'s'"]),
        ("c\n0 0 0 1\n0 0 0 0.5\n", 1, ["degenerate cone"]),
        ("c\n0 0 0 1\n0 0 1\n", 3, ["cone"]),
        ("f 1 1 1 1 0 1 0\ns 0 0 0 1\n", 2, ["expected 8 numbers after 'f'", "'s'"]),
        ("l 1 2\n", 1, ["end of file"]),
        ("l 1 2 3 0.5 0.5\ns 0 0 0 1\n", 2, ["'s'"]),
        ("b 0 0 zz\n", 1, ["'zz'"]),
        (VIEW + VIEW, 8, ["second 'v'"]),
    ],
)
def test_malformed_input_raises_with_line(text, line, words):
    with pytest.raises(SceneFileError) as err:
        parse_nff(text, path="bad.nff")
    assert err.value.line == line, str(err.value)
    for w in words:
        assert w in err.value.message, str(err.value)
    assert isinstance(err.value, SceneError)


def test_malformed_sphere_late_in_a_long_run():
    lines = ["s %d 0 0 1" % k for k in range(1000)]
    lines[900] = "s 1 0 0 bogus"
    with pytest.raises(SceneFileError) as err:
        parse_nff("\n".join(lines))
    assert err.value.line == 901 and "'bogus'" in err.value.message


def test_malformed_triangle_late_in_a_long_run():
    lines = ["p 3 %d 0 0 1 0 0 0 1 0" % k for k in range(500)]
    lines[321] = "p 3 0 0 0 1 0 0 0 1 nan"
    with pytest.raises(SceneFileError) as err:
        parse_nff("\n".join(lines))
    assert err.value.line == 322 and "non-finite" in err.value.message


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(SceneFileError) as err:
        load(tmp_path / "nope.nff")
    assert err.value.line is None and "no such file" in err.value.message
    with pytest.raises(SceneFileError):
        load_nff(tmp_path / "nope.nff")
    (tmp_path / "x.xyzzy").write_text("hello")
    with pytest.raises(SceneFileError) as err:
        load(tmp_path / "x.xyzzy")
    assert err.value.line is None and "unknown" in err.value.message


def test_load_names_scene_after_file(tmp_path):
    p = tmp_path / "ball.nff"
    p.write_text("s 0 0 0 1\n")
    assert load(p).name == "ball"


# Round trips ------------------------------------------------------------------------------

MIXED = (
    VIEW
    + """b 0.1 0.2 0.3
l 1 2 3
l -1 -2 5 0.3 0.4 0.5
s 0 0 0 1
f 1 0.5 0.25 0.7 0.3 20 0.1 1.5
p 5
0 0 0
2 0 0
2 1 0
1 0.5 0
0 1 0
s 0.1 0.2 0.3 0.4
f 0 1 0 1 0 1 0 1
c 0 0 0 1 0 0 1 0.5
pp 3
0 0 0 0 0 1
1 0 0 0 0.1 1
0 1 0 0.3 0 1
s 5 5 5 0.5
"""
)


def assert_same_scene(a: Scene, b: Scene):
    for field in (
        "tri_vertices",
        "tri_normals",
        "tri_smooth",
        "sph_center",
        "sph_radius",
        "light_position",
        "light_color",
        "background",
    ):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    for field in ("color", "kd", "ks", "shine", "transmittance", "ior"):
        va, vb = getattr(a.materials, field), getattr(b.materials, field)
        np.testing.assert_array_equal(
            va[..., a.tri_material], vb[..., b.tri_material], err_msg=field
        )
        np.testing.assert_array_equal(
            va[..., a.sph_material], vb[..., b.sph_material], err_msg=field
        )
    for field in ("eye", "at", "up"):
        np.testing.assert_array_equal(getattr(a.camera, field), getattr(b.camera, field))
    for field in ("fov", "width", "height", "hither"):
        assert getattr(a.camera, field) == getattr(b.camera, field)


def test_round_trip_mixed_scene(tmp_path):
    a = parse_nff(MIXED)
    # triangles come before spheres in the scene: ids survive
    save(a, tmp_path / "out.nff")
    b = load(tmp_path / "out.nff")
    assert_same_scene(a, b)
    # and once more, text identical
    assert format_nff(b) == format_nff(a)


def test_round_trip_built_scene_with_awkward_numbers(tmp_path):
    rng = np.random.default_rng(3)
    # Magnitudes from 1e-20 to 1e8: awkward decimals, inside the supported range (+-1e9).
    tris = rng.normal(size=(30, 3, 3)) * 10.0 ** rng.integers(-20, 9, size=(30, 1, 1))
    spheres = np.column_stack([rng.normal(size=(40, 3)) / 3, rng.uniform(1e-9, 1, 40)])
    mats = Materials(
        rng.uniform(size=(3, 3)),
        [1, 0.5, 0.2],
        [0, 0.5, 0.8],
        [1, 10, 100],
        [0, 0, 0.5],
        [1, 1.3, 1.5],
    )
    a = Scene.build(
        triangles=tris,
        triangle_normals=rng.normal(size=(30, 3, 3)),
        triangle_material=rng.integers(0, 3, 30),
        spheres=spheres,
        sphere_material=rng.integers(0, 3, 40),
        materials=mats,
        lights=[[1, 2, 3], [0.1, 1e-300, -7]],
        background=(0.1, 0.2, 0.3),
        camera=Camera(
            eye=[1 / 3, 2, 3], at=[0, 0, 0], up=[0, 0, 1], fov=33.3, width=17, height=9, hither=1e-7
        ),
    )
    save_nff(a, tmp_path / "a.nff")
    assert_same_scene(a, load_nff(tmp_path / "a.nff"))


def test_save_rejects_other_extensions(tmp_path):
    with pytest.raises(SceneError):
        save(parse_nff("s 0 0 0 1"), tmp_path / "a.obj")


# Every float the supported range (jaxrt.scene.MAX_COORDINATE) allows round-trips exactly.
finite = st.floats(min_value=-5e8, max_value=5e8, allow_nan=False, allow_infinity=False)
radius = st.floats(min_value=1e-100, max_value=5e8)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite, radius), min_size=1, max_size=5))
def test_sphere_numbers_round_trip_exactly(rows):
    cam = Camera(eye=[0, -5, 0], at=[0, 0, 0], up=[0, 0, 1])
    a = Scene.build(spheres=rows, lights=[[1, 1, 1]], camera=cam)
    b = parse_nff(format_nff(a))
    np.testing.assert_array_equal(b.sph_center, a.sph_center)
    np.testing.assert_array_equal(b.sph_radius, a.sph_radius)


coord = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, allow_infinity=False)
unit_ish = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(coord, min_size=9, max_size=9),
    st.lists(unit_ish, min_size=9, max_size=9),
    st.booleans(),
)
def test_triangle_numbers_round_trip_exactly(xs, ns, smooth):
    normals = np.reshape(ns, (1, 3, 3))
    assume(np.all(np.linalg.norm(normals, axis=2) > 1e-6))
    cam = Camera(eye=[0, -5, 0], at=[0, 0, 0], up=[0, 0, 1])
    a = Scene.build(
        triangles=np.reshape(xs, (1, 3, 3)),
        triangle_normals=normals if smooth else None,
        lights=[[1, 1, 1]],
        camera=cam,
    )
    b = parse_nff(format_nff(a))
    np.testing.assert_array_equal(b.tri_vertices, a.tri_vertices)
    np.testing.assert_array_equal(b.tri_normals, a.tri_normals)
    np.testing.assert_array_equal(b.tri_smooth, a.tri_smooth)


# Example scenes and speed --------------------------------------------------------------------


@pytest.mark.parametrize(
    "path", sorted(glob.glob(str(REPO / "scenes" / "*.nff"))), ids=os.path.basename
)
def test_example_scenes_load(path):
    s = load(path)
    assert s.num_primitives > 0 and s.num_lights > 0
    assert_same_scene(s, parse_nff(format_nff(s)))


def test_example_scenes_exist():
    assert len(glob.glob(str(REPO / "scenes" / "*.nff"))) >= 2


def test_big_sphere_file_loads(tmp_path):
    """200 000 spheres in one run (the batched path); benchmarks, not tests, time it."""
    n = 200_000
    rng = np.random.default_rng(4)
    rows = rng.uniform(-1, 1, size=(n, 4))
    rows[:, 3] = np.abs(rows[:, 3]) + 1e-3
    path = tmp_path / "big.nff"
    path.write_text(
        "l 5 5 5\nf 1 1 1 1 0 1 0 1\n" + ("s %.6g %.6g %.6g %.6g\n" * n) % tuple(rows.ravel())
    )
    s = load(path)
    assert s.num_spheres == n
    np.testing.assert_allclose(s.sph_radius, rows[:, 3], rtol=1e-5)


def test_cone_segments_must_be_at_least_three():
    with pytest.raises(SceneError):
        parse_nff("c 0 0 0 1 0 0 1 1", cone_segments=2)
