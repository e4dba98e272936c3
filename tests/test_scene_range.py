"""The supported range (jaxrt/scene.py's docstring, README "Supported range"): the same scene
renders the same picture at any scale within it, values outside it are refused naming the entity
(and the NFF line), and scenes float32 cannot resolve get a SceneRangeWarning."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt import scene as scene_module
from jaxrt import shade
from jaxrt.cli import main
from jaxrt.errors import SceneError, SceneFileError
from jaxrt.io import load_mesh, parse_nff
from jaxrt.scene import (
    MAX_COLOR,
    MAX_COORDINATE,
    MAX_POSITION,
    MAX_SHINE,
    Camera,
    Materials,
    Scene,
    SceneRangeWarning,
)

SIZE = 32


def floating_scene(s: float = 1.0, offset: float = 0.0, **changes) -> Scene:
    """Triangles (a floor, a tilted one), spheres above the floor (one mirror, one glossy), two
    lights with shadows, everything scaled by ``s`` and moved by ``offset``. Nothing touches:
    where surfaces meet, the picture depends on the secondary-ray offset at any scale."""
    floor = [
        [[-3, -3, 0], [3, -3, 0], [3, 3, 0]],
        [[-3, -3, 0], [3, 3, 0], [-3, 3, 0]],
        [[-2.5, 1.5, 0.3], [-0.5, 2.5, 0.3], [-1.5, 2.0, 2.0]],
    ]
    spheres = np.array([[0, 0, 1.4, 1], [1.8, -0.8, 0.9, 0.5], [-1.2, -1.5, 0.7, 0.3]])
    spheres = np.concatenate([spheres[:, :3] * s + offset, spheres[:, 3:] * s], axis=1)
    args = dict(
        triangles=np.asarray(floor, float) * s + offset,
        triangle_material=[0, 0, 3],
        spheres=spheres,
        sphere_material=[1, 2, 3],
        materials=Materials(
            color=[[0.8, 0.3, 0.9, 0.2], [0.8, 0.6, 0.9, 0.9], [0.8, 0.3, 0.9, 0.4]],
            kd=[0.8, 0.3, 0.7, 0.9],
            ks=[0.2, 0.7, 0.3, 0.0],
            shine=[10, 50, 30, 1],
            transmittance=[0] * 4,
            ior=[1] * 4,
        ),
        lights=np.array([[4, -3, 6], [-4, -2, 5]]) * s + offset,
        light_colors=[[0.7] * 3, [0.4, 0.4, 0.5]],
        background=(0.1, 0.2, 0.3),
        camera=Camera(
            eye=np.array([2, -7, 3.5]) * s + offset,
            at=np.array([0, 0, 0.8]) * s + offset,
            up=[0, 0, 1],
            fov=45,
            hither=1e-3 * s,
        ),
    )
    args.update(changes)
    return Scene.build(**args)


def picture(scene: Scene) -> np.ndarray:
    # One accel and one size: every scale shares one compiled program (same shapes).
    return jaxrt.render(scene, accel="kd", width=SIZE, height=SIZE, progress=False).image


@pytest.fixture(scope="module")
def reference():
    return picture(floating_scene())


# Translation invariance ---------------------------------------------------------------------


@pytest.mark.parametrize("extents", [10, 100, 1000, 1e5])
def test_moved_scene_renders_the_same_picture(reference, extents):
    """Moved by 10 to 100,000 times its extent (about 9 units), the scene renders the picture it
    renders at the origin: jaxrt traces it about its centre, subtracted in float64 before
    anything becomes float32 (jaxrt.Accel.origin), so nothing depends on where it sits."""
    offset = np.array([1.0, 0.7, -0.3]) * 9.0 * extents
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no precision warning either
        scene = floating_scene(offset=offset)
    image = picture(scene)
    diff = np.abs(image - reference).max(axis=2)
    assert diff.max() <= TOLERANCE, f"{(diff > TOLERANCE).sum()} pixels differ, by {diff.max()}"


def test_translated_moves_everything_and_build_centres_it():
    scene = floating_scene()
    v = np.array([5.0, -2.0, 7.5])
    moved = scene.translated(v)
    np.testing.assert_allclose(moved.centre(), scene.centre() + v)
    np.testing.assert_allclose(moved.light_position, scene.light_position + v[:, None])
    np.testing.assert_allclose(
        moved.camera.eye - moved.camera.at, scene.camera.eye - scene.camera.at
    )
    np.testing.assert_allclose(moved.camera.eye, scene.camera.eye + v)
    np.testing.assert_allclose(moved.sph_radius, scene.sph_radius)
    # What build traces: the scene about its centre, in units of its size (Scene.frame).
    c, size = moved.frame()
    np.testing.assert_array_equal(c, moved.centre())
    assert size == moved.size()
    local, again = moved._local(c, size), moved.translated(-c)
    for name in ("tri_vertices", "sph_center", "light_position"):
        np.testing.assert_array_equal(getattr(local, name), getattr(again, name) / size)
    np.testing.assert_array_equal(local.camera.eye, again.camera.eye / size)
    np.testing.assert_array_equal(local.sph_radius, moved.sph_radius / size)
    assert np.abs(local.centre()).max() < 1e-12
    assert local.size() == pytest.approx(1.0, rel=1e-12)


def test_intersect_of_a_moved_scene_gives_the_same_hits():
    """Rays given in the scene's own coordinates, far from the origin, hit what they hit at
    the origin, at the same distances."""
    rng = np.random.default_rng(0)
    at_origin = floating_scene()
    o = rng.uniform(-4, 4, (512, 3)) + [0, 0, 6]
    d = rng.normal(size=(512, 3)) * [0.3, 0.3, 1] - [0, 0, 1]
    want = jaxrt.intersect(jaxrt.build(at_origin, "kd"), o, d, stats=False)
    offset = np.array([3e5, -2e5, 1e5])
    moved = jaxrt.build(floating_scene(offset=offset), "kd")
    np.testing.assert_allclose(moved.origin, at_origin.centre() + offset)
    got = jaxrt.intersect(moved, o + offset, d, stats=False)
    assert (np.asarray(want.prim) >= 0).sum() > 150
    np.testing.assert_array_equal(got.prim, want.prim)
    np.testing.assert_allclose(got.t, want.t, rtol=1e-5)


# Scale invariance -----------------------------------------------------------------------------

# Tolerance of a moved scene's picture: float32 rounding of the centred inputs (the scene's
# centre is subtracted in float64: jaxrt.Accel.origin). 1e-3 is below one 8-bit step of
# mid-grey: a pixel beyond it has a different hit, or a moved shadow or highlight edge.
TOLERANCE = 1e-3
# A scaled scene is traced in units of its size (jaxrt.Accel.scale), so float32 sees the same
# numbers as at scale 1 and renders the same picture, to float32 rounding of the divided
# inputs (measured 0 here; before the division, up to ~2e-5 per pixel, and on the
# sphereflake 0.3 % of the pixels off by more than 0.05).
SCALED_TOLERANCE = 1e-5
BOUND = MAX_COORDINATE / 3  # the floor's corners reach +-MAX_COORDINATE; camera and lights 2.3e9


@pytest.mark.parametrize(
    "s",
    [
        1e-3,
        1e-1,
        1e1,
        1e3,
        1e6,
        pytest.param(BOUND, id="max-coordinate"),
    ],
)
def test_scaled_scene_renders_the_same_picture(reference, s):
    scene = floating_scene(s)
    if s == BOUND:
        assert np.abs(scene.tri_vertices).max() == pytest.approx(MAX_COORDINATE)
    image = picture(scene)
    assert np.isfinite(image).all()
    diff = np.abs(image - reference).max(axis=2)
    assert diff.max() <= SCALED_TOLERANCE, f"{(diff > 0).sum()} pixels differ, by {diff.max()}"


@pytest.mark.parametrize("s", [1e-3, 1e3])
def test_scaled_sphereflake_renders_the_same_picture(s):
    """The sphereflake's reflections off its smallest spheres turn one float32 rounding of
    the scaled inputs into another hit two bounces later (13 of 4096 pixels off by more than
    1e-5 at size factor 2, before scenes were traced in units of their size): traced in units
    of its size, a scaled copy gives float32 the same numbers."""
    import dataclasses

    scene = jaxrt.scenes.get("balls", size_factor=2)
    cam = scene.camera
    copy = dataclasses.replace(
        scene,
        sph_center=scene.sph_center * s,
        sph_radius=scene.sph_radius * s,
        tri_vertices=scene.tri_vertices * s,
        light_position=scene.light_position * s,
        camera=dataclasses.replace(cam, eye=cam.eye * s, at=cam.at * s, hither=cam.hither * s),
    )

    def image(sc):
        return jaxrt.render(sc, accel="kd", width=64, height=64, progress=False).image

    diff = np.abs(image(copy) - image(scene)).max(axis=2)
    assert diff.max() <= SCALED_TOLERANCE, f"{(diff > 0).sum()} pixels differ, by {diff.max()}"


def test_extreme_values_within_the_range_render_finite():
    """At the colour bounds (every colour, Kd, Ks, intensity and the background 1e4, Shine 0 or
    1e9) a render at the default depth stays finite: float32 holds the products."""
    v = MAX_COLOR
    materials = Materials(
        color=np.full((3, 4), v), kd=[v] * 4, ks=[v] * 4, shine=[0, MAX_SHINE, 0, MAX_SHINE],
        transmittance=[0] * 4, ior=[1] * 4,
    )  # fmt: skip
    scene = floating_scene(
        materials=materials, light_colors=np.full((2, 3), v), background=(v, -v, v)
    )
    image = picture(scene)
    assert np.isfinite(image).all() and np.abs(image).max() > v


# Refused values through the API --------------------------------------------------------------


def _refused(match: str, **changes) -> str:
    with pytest.raises(SceneError, match=match) as err:
        floating_scene(**changes)
    assert "NaN" not in str(err.value)
    return str(err.value)


def test_huge_sphere_names_the_sphere_not_nan_lights():
    # It used to pass as finite, then framing_camera's inf bounds made a NaN default light.
    spheres = [[0, 0, 0, 1], [0, 0, 0, 1e300]]
    msg = _refused("sphere 2 of 2", spheres=spheres, sphere_material=None, camera=None)
    assert "radius 1e+300 is outside the supported range" in msg
    with pytest.raises(SceneError, match=r"sphere 1 of 1: sphere radius 1e\+300"):
        Scene.build(spheres=[[0, 0, 0, 1e300]])
    with pytest.raises(SceneError, match=r"\|centre\| \+ radius 1\.1e\+09"):
        Scene.build(spheres=[[9e8, 0, 0, 2e8]])


@pytest.mark.parametrize(
    "changes, match",
    [
        (
            dict(triangles=[[[0, 0, 0], [1, 0, 0], [0, 2e9, 0]]], triangle_material=None),
            "triangle 1 of 1: vertex coord",
        ),
        (dict(lights=[[0, 0, 5], [2e10, 0, 5]]), "light 2 of 2: position coordinate 2e"),
        (dict(light_colors=[[1, 1, 1], [1, 1e308, 1]]), "light 2 of 2: colour 1e"),
        (dict(background=(0, 0, 1e308)), "background colour 1e"),
        (dict(background=(0, -2e4, 0)), "background colour -20000"),
    ],
)
def test_scene_values_outside_the_range_are_refused(changes, match):
    assert "outside the supported range" in _refused(match, **changes)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("ks", 1e308, "material 1 of 1: Ks 1e"),
        ("kd", 2e4, "material 1 of 1: Kd 20000"),
        ("color", (1, 1e5, 1), "material 1 of 1: colour 100000"),
        ("shine", -1.0, "material 1 of 1: shine -1"),
        ("shine", 1e10, "material 1 of 1: shine 1e"),
    ],
)
def test_material_values_outside_the_range_are_refused(field, value, match):
    with pytest.raises(SceneError, match=match):
        Materials.single(**{field: value})
    with pytest.raises(SceneError, match="transmittance"):
        Materials.single(transmittance=np.inf)


def test_camera_and_normals_outside_the_range_are_refused():
    with pytest.raises(SceneError, match=r"camera: 'from' coordinate -2e\+10"):
        Camera(eye=[0, -2e10, 0], at=[0, 0, 0], up=[0, 0, 1])
    with pytest.raises(SceneError, match=r"camera: 'at' coordinate"):
        Camera(eye=[0, 0, 0], at=[0, 1, 1e11], up=[0, 0, 1])
    for up in (1e-300, 1e300):
        with pytest.raises(SceneError, match="'up' length"):
            Camera(eye=[0, -5, 0], at=[0, 0, 0], up=[0, 0, up])
    s = floating_scene()
    with pytest.raises(SceneError, match="triangle 2 of 3: shading normal component 1e"):
        s.replace(tri_normals=np.where(np.arange(3) == 1, 1e300, s.tri_normals))


def test_values_at_the_bounds_are_accepted():
    m = MAX_COORDINATE
    s = Scene.build(
        triangles=[[[-m, -m, -m], [m, m, -m], [m, -m, m]]],
        spheres=[[m / 2, 0, 0, m / 2]],
        materials=Materials.single(color=(MAX_COLOR,) * 3, kd=-MAX_COLOR, ks=MAX_COLOR, shine=0),
        lights=[[MAX_POSITION, 0, 0]],
        light_colors=[[MAX_COLOR] * 3],
        background=(-MAX_COLOR,) * 3,
    )
    assert np.abs(s.camera.eye).max() <= MAX_POSITION
    Materials.single(shine=MAX_SHINE)
    Camera(eye=[0, -MAX_POSITION, 0], at=[0, 0, MAX_POSITION], up=[0, 0, 1e-10])


# Refused values in NFF files, with the entity and the line ----------------------------------

VIEW = "v\nfrom 0 -5 2\nat 0 0 0\nup 0 0 1\nangle 40\nhither 0.01\nresolution 16 16\n"


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("s 0 0 0 1\ns 0 0 0 1e300\ns 1 1 1 1\n", 2, "sphere radius 1e+300"),  # a run
        ("s 0 0 0 1e300\n", 1, "sphere radius 1e+300"),  # no view, no light
        ("l 1 1 1\ns 0 0 9.9e8\n2e7\n", 3, "sphere |centre| + radius 1.01e+09"),
        ("s 0 0 0 1\ns 0 2e9 0 1\n", 2, "sphere centre coordinate 2e+09"),
        ("p 3\n0 0 0\n1 0 0\n0 2e9 0\n", 4, "polygon vertex 3 coordinate 2e+09"),
        ("p 3 0 0 0 1 0 0 0 1 0\np 3 0 0 0 1 0 0\n0 1 -3e9\n", 3, "polygon vertex 3 coordinate"),
        ("p 4\n0 0 0\n1 0 0\n1 1 0\n0 1 2e9\n", 5, "polygon vertex 4 coordinate 2e+09"),
        ("pp 3\n0 0 0 0 0 1\n1e10 0 0 0 0 1\n0 1 0 0 0 1\n", 3, "polygonal patch vertex 2"),
        (
            "pp 3 0 0 0 0 0 1 1 0 0 0 0 1 0 1 0 0 0 1\n"
            "pp 3 0 0 0 0 0 1 1 0 0 0 0 1\n0 1 2e9 0 0 1\n",
            3,
            "polygonal patch vertex 3",
        ),
        ("c 0 0 0 1\n0 0 1 2e9\n", 2, "cone apex radius 2e+09"),
        ("c 0 0 9.99e8 2e6 0 0 1 0.5\n", 1, "cone base |centre| + radius"),
        ("l 1 1\n2e10\ns 0 0 0 1\n", 2, "light position coordinate 2e+10"),
        ("l 1 1 1 1 1e308 1\ns 0 0 0 1\n", 1, "light colour 1e+308"),
        ("b 0 0\n1e308\ns 0 0 0 1\n", 2, "background colour 1e+308"),
        ("s 0 0 0 1\nf 1 1 1 1\n1e308 1 0 1\ns 0 0 2 1\n", 3, "material Ks 1e+308"),
        ("f 1 1 1 2e4 0 1 0 1\ns 0 0 0 1\n", 1, "material Kd 20000"),
        ("f 1 -1e5 1 1 0 1 0 1\ns 0 0 0 1\n", 1, "material colour (green) -100000"),
        ("f 1 1 1 1 0.5 -3 0 1\ns 0 0 0 1\n", 1, "material Shine -3"),
        ("f 1 1 1 1 0.5 1e10 0 1\ns 0 0 0 1\n", 1, "material Shine 1e+10"),
        ("f 1 1 1 0 0.1 10 1e5 1.5\ns 0 0 0 1\n", 1, "material T 100000"),
        ("f 1 1 1 0 0.1 10\n0.9 0\ns 0 0 0 1\n", 2, "material index of refraction 0"),
        ("f 1 1 1 0 0.1 10 0.9 1e3\ns 0 0 0 1\n", 1, "material index of refraction 1000"),
    ],
)
def test_nff_values_outside_the_range_name_entity_and_line(text, line, words):
    with pytest.raises(SceneFileError) as err:
        parse_nff(text, path="scene.nff")
    assert err.value.line == line, str(err.value)
    assert words in err.value.message and "outside the supported range" in err.value.message
    with pytest.raises(SceneFileError) as err:  # behind a view block, 7 lines further down
        parse_nff(VIEW + text, path="scene.nff")
    assert err.value.line == line + 7


@pytest.mark.parametrize(
    "view, line, words",
    [
        (VIEW.replace("from 0 -5 2", "from 0\n-5e10 2"), 3, "view 'from' coordinate -5e+10"),
        (VIEW.replace("at 0 0 0", "at 0 0 2e10"), 3, "view 'at' coordinate 2e+10"),
        (VIEW.replace("up 0 0 1", "up 0 0 1e-300"), 1, "'up' length 1e-300"),
    ],
)
def test_nff_view_outside_the_range(view, line, words):
    with pytest.raises(SceneFileError) as err:
        parse_nff(view + "s 0 0 0 1\n", path="scene.nff")
    assert err.value.line == line and words in err.value.message


def test_nff_in_range_values_are_kept_exactly():
    text = VIEW + "l 1e10 0 0 1e4 0 -1e4\nb 1e4 0 0\nf 1 1 1 1 1 1e9 0 1\ns 5e8 0 0 5e8\n"
    s = parse_nff(text)
    assert s.sph_radius[0] == 5e8 and s.light_position[0, 0] == 1e10
    assert s.materials.shine[0] == 1e9 and s.background[0] == 1e4


def test_default_light_of_a_distant_view_stays_in_range():
    # The light goes above the camera, which here is near MAX_POSITION: it is kept within it.
    view = VIEW.replace("from 0 -5 2", "from 0 0 9.9e9").replace("up 0 0 1", "up 0 1 1")
    s = parse_nff(view + "s 0 0 0 1e9\n")
    assert s.num_lights == 1 and np.abs(s.light_position).max() == MAX_POSITION


def test_mesh_outside_the_range_is_refused(tmp_path):
    path = tmp_path / "big.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 2e9 0\nf 1 2 3\n")
    with pytest.raises(SceneFileError, match="triangle 1 of 1: vertex coordinate 2e"):
        load_mesh(path)


def test_cli_refuses_a_huge_sphere_in_one_line(tmp_path, capsys):
    path = tmp_path / "huge.nff"
    path.write_text("l 0 0 10\ns 0 0 0 1\ns 0 0 0 1e300\n")
    out = tmp_path / "out.png"
    assert main(["render", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}:3: sphere radius 1e+300" in err[0], err
    assert not out.exists()


# Scenes within the range that float32 cannot resolve: warned about ---------------------------


@pytest.mark.parametrize(
    "changes, words",
    [
        # The camera 1e4 sizes away (the scene's own place does not matter: it is traced about
        # its centre).
        (
            dict(camera=Camera(eye=[2e4, -7e4, 3.5e4], at=[0, 0, 0.8], up=[0, 0, 1], fov=0.01)),
            "secondary rays start",
        ),
        (dict(s=1e-9), "below 1e-08"),
        (dict(lights=[[4e6, -3e6, 6e6]], light_colors=None), "shadow rays stop"),
    ],
)
def test_imprecise_scenes_warn(changes, words):
    with pytest.warns(SceneRangeWarning, match=words):
        floating_scene(**changes)


def test_resolvable_scenes_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for s in (1e-1, 1.0, 1e6):
            assert floating_scene(s).check_precision() is None
        parse_nff(VIEW + "l 1 1 1\ns 0 0 0 1\n")
        assert jaxrt.scenes.get("balls", size_factor=3).check_precision() is None


def test_check_precision_mirrors_the_renderer():
    """check_precision restates the renderer's offset (scene.py does not import shade.py)."""
    assert scene_module._OFFSET == shade.OFFSET
    assert scene_module._OFFSET_FLOOR == shade.OFFSET_FLOOR
    x = [jnp.float32(v) for v in (10.0, -2.0, 3.0, 5.0, 200.0)]
    expected = shade.OFFSET * (shade.OFFSET_FLOOR * 200 + 10 + 5)
    assert float(shade.offset_scale(*x)) == pytest.approx(expected)
