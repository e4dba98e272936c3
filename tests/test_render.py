"""Renders of tiny scenes checked against the shading model worked out by hand (float64)."""

import math

import numpy as np
import pytest

import jaxrt
from jaxrt import Camera, Materials, Scene

SIZE = 33  # odd: the centre pixel's ray is the camera axis; all tests share one compile


def camera(eye, at, up=(0, 1, 0), fov=30.0):
    return Camera(eye=eye, at=at, up=up, fov=fov, width=SIZE, height=SIZE)


def pixel_ray(cam: Camera, i: int, j: int):
    """The ray through pixel (column i, row j), computed independently of jaxrt.camera."""
    f = np.asarray(cam.at, float) - cam.eye
    f /= np.linalg.norm(f)
    r = np.cross(f, cam.up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    step = 2 * math.tan(math.radians(cam.fov) / 2) / (SIZE - 1)
    d = f + (i - (SIZE - 1) / 2) * step * r - (j - (SIZE - 1) / 2) * step * u
    return np.asarray(cam.eye, float), d / np.linalg.norm(d)


def quad(z, half, up=True):
    a, b, c, d = [-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]
    return [[a, b, c], [a, c, d]]


@pytest.fixture(scope="module")
def lambert_scene():
    mats = Materials.single(color=(0.8, 0.6, 0.4), kd=0.9, ks=0.0, shine=1.0)
    return Scene.build(
        spheres=[[0, 0, 0, 1]],
        materials=mats,
        lights=[[2, 3, 10]],
        light_colors=[[1.0, 0.5, 0.25]],
        background=(0.1, 0.2, 0.3),
        camera=camera([0, 0, 5], [0, 0, 0]),
    )


@pytest.mark.parametrize("accel", ["none", "kd", "bsp"])
def test_lit_sphere_pixels_equal_lambert(lambert_scene, accel):
    scene = lambert_scene
    img = jaxrt.render(scene, accel=accel).image
    light = scene.light_position[:, 0]
    checked = 0
    for i, j in [(16, 16), (20, 12), (10, 14), (18, 22), (13, 19)]:
        o, d = pixel_ray(scene.camera, i, j)
        b = o @ d
        disc = b * b - (o @ o - 1.0)
        assert disc > 0
        p = o + (-b - math.sqrt(disc)) * d
        n = p / np.linalg.norm(p)
        to_light = light - p
        to_light /= np.linalg.norm(to_light)
        expected = (
            0.9 * np.array([0.8, 0.6, 0.4]) * np.array([1.0, 0.5, 0.25]) * max(n @ to_light, 0.0)
        )
        np.testing.assert_allclose(img[j, i], expected, rtol=2e-4, atol=2e-5)
        checked += 1
    assert checked == 5


def test_miss_equals_background(lambert_scene):
    img = jaxrt.render(lambert_scene, accel="kd").image
    np.testing.assert_array_equal(img[0, 0], np.float32([0.1, 0.2, 0.3]))
    np.testing.assert_array_equal(img[-1, -1], np.float32([0.1, 0.2, 0.3]))


@pytest.fixture(scope="module")
def shadow_scene():
    mats = Materials.concat(
        [Materials.single((1, 1, 1), kd=1.0), Materials.single((0.5, 0.5, 0.5), kd=1.0)]
    )
    return Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=[[0, 0, 1, 0.5]],
        sphere_material=[1],
        materials=mats,
        lights=[[0, 0, 10], [8, 0, 6]],
        light_colors=[[0.7] * 3, [0.2] * 3],
        camera=camera([0, -5, 5], [0, 0, 0], up=(0, 0, 1)),
    )


def test_shadowed_pixel_has_no_diffuse_from_the_blocked_light(shadow_scene):
    scene = shadow_scene
    c = SIZE // 2
    o, d = pixel_ray(scene.camera, c, c)
    p = o + (-o[2] / d[2]) * d  # the floor point seen at the centre: (0, 0, 0)
    np.testing.assert_allclose(p, 0, atol=1e-9)
    l2 = scene.light_position[:, 1] - p
    l2 /= np.linalg.norm(l2)
    only_second = 0.2 * l2[2]  # light 0, straight above, is blocked by the sphere
    both = 0.7 * 1.0 + only_second
    for accel in ("none", "kd", "bsp"):
        img = jaxrt.render(scene, accel=accel).image
        np.testing.assert_allclose(img[c, c], [only_second] * 3, rtol=2e-4)
    unshadowed = jaxrt.render(scene, accel="kd", shadows=False).image
    np.testing.assert_allclose(unshadowed[c, c], [both] * 3, rtol=2e-4)


@pytest.fixture(scope="module")
def mirror_scene():
    mats = Materials.concat(
        [
            Materials.single((1, 1, 1), kd=0.0, ks=0.8, shine=50.0),  # the mirror
            Materials.single(
                (1.0, 0.2, 0.1), kd=0.5, ks=0.0, shine=1.0
            ),  # a matte ball behind the eye
        ]
    )
    return Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=[[0, 0, 10, 1]],
        sphere_material=[1],
        materials=mats,
        lights=[[0, 0, 7]],
        light_colors=[[1.0, 1.0, 1.0]],
        background=(0.3, 0.3, 0.9),
        camera=camera([0, 0, 5], [0, 0, 0]),
    )


def test_mirror_shows_the_ball_behind_the_camera(mirror_scene):
    c = SIZE // 2
    highlight = 0.8 * 1.0  # Ks * I * (R.V)^shine with R = V at normal incidence
    ball = np.array([1.0, 0.2, 0.1]) * 0.5 * 1.0  # Kd * colour * I * N.L, N.L = 1
    for accel in ("none", "kd"):
        img = jaxrt.render(mirror_scene, accel=accel, max_depth=1).image
        np.testing.assert_allclose(img[c, c], highlight + 0.8 * ball, rtol=2e-4)
    flat = jaxrt.render(mirror_scene, accel="kd", max_depth=0).image
    np.testing.assert_allclose(flat[c, c], [highlight] * 3, rtol=2e-4)


def test_reflected_miss_returns_weighted_background(mirror_scene):
    # A pixel near the corner sees the mirror; its reflection misses the ball and the light's
    # highlight there is negligible (shine 50 far off the mirror direction).
    img = jaxrt.render(mirror_scene, accel="kd", max_depth=1).image
    o, d = pixel_ray(mirror_scene.camera, 2, 2)
    p = o + (-o[2] / d[2]) * d
    to_light = mirror_scene.light_position[:, 0] - p
    to_light /= np.linalg.norm(to_light)
    r = -to_light + 2 * to_light[2] * np.array([0, 0, 1.0])
    spec = 0.8 * max(r @ -d, 0) ** 50
    np.testing.assert_allclose(
        img[2, 2], 0.8 * np.array([0.3, 0.3, 0.9]) + spec, rtol=2e-4, atol=1e-6
    )


def test_result_fields_and_statistics(shadow_scene):
    r = jaxrt.render(shadow_scene, accel="kd", max_depth=2)
    assert r.image.shape == (SIZE, SIZE, 3) and r.image.dtype == np.float32
    assert set(r.timings) >= {"build", "compile", "execute", "total"}
    assert list(k for k in r.stats if k not in ("totals", "rays")) == [
        "primary",
        "reflection1",
        "reflection2",
        "shadow",
    ]
    prim = r.stats["primary"]
    assert prim["rays"].shape == (SIZE, SIZE) and prim["rays"].sum() == SIZE * SIZE
    assert prim["leaves"].sum() >= SIZE * SIZE and prim["tests"].sum() > 0
    assert np.all(prim["iterations"] >= prim["leaves"])
    # Matte scene: no reflected rays; every lit floor pixel casts shadow rays.
    assert r.stats["totals"]["reflection1"]["rays"] == 0
    assert r.stats["totals"]["shadow"]["rays"] > SIZE * SIZE
    assert r.stats["rays"] == sum(d["rays"] for d in r.stats["totals"].values())
    # Packet level: the 33x33 image is 25 tiles of 8x8 (5 x 5), each traced as one packet.
    totals = r.stats["totals"]["primary"]
    assert totals["packets"] == 25 and totals["packet_steps"] >= 25
    assert r.stats["totals"]["reflection1"]["packets"] == 0


def test_size_defaults_and_aspect(lambert_scene):
    r = jaxrt.render(lambert_scene, accel="none", width=SIZE)
    assert r.image.shape == (SIZE, SIZE, 3)
    with pytest.raises(jaxrt.SceneError):
        jaxrt.render(lambert_scene, width=-4)
    with pytest.raises(jaxrt.SceneError, match="unknown accel"):
        jaxrt.render(lambert_scene, accel="octree")
