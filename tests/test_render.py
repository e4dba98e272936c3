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


@pytest.mark.parametrize("accel", ["none", "kd", "bsp", "bvh"])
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


def _floor_ball_two_lights(ball) -> Scene:
    """A white floor, one grey ball (x, y, z, r), light 0 straight above the origin and a
    dimmer light 1 off to the side; the camera looks at the origin."""
    mats = Materials.concat(
        [Materials.single((1, 1, 1), kd=1.0), Materials.single((0.5, 0.5, 0.5), kd=1.0)]
    )
    return Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=[ball],
        sphere_material=[1],
        materials=mats,
        lights=[[0, 0, 10], [8, 0, 6]],
        light_colors=[[0.7] * 3, [0.2] * 3],
        camera=camera([0, -5, 5], [0, 0, 0], up=(0, 0, 1)),
    )


@pytest.fixture(scope="module")
def shadow_scene():
    return _floor_ball_two_lights([0, 0, 1, 0.5])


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
    for accel in ("none", "kd", "bsp", "bvh"):
        img = jaxrt.render(scene, accel=accel).image
        np.testing.assert_allclose(img[c, c], [only_second] * 3, rtol=2e-4)
    unshadowed = jaxrt.render(scene, accel="kd", shadows=False).image
    np.testing.assert_allclose(unshadowed[c, c], [both] * 3, rtol=2e-4)


@pytest.mark.parametrize("packets", [False, True])
def test_an_occluder_next_to_the_light_shadows_the_point(packets):
    """A shadow ray covers the whole way between the point and the light: a small ball just
    below light 0 shadows the floor as the big ball near the floor does, whether the shadow
    rays are traced one by one (from the point) or in packets (from the light)."""
    scene = _floor_ball_two_lights([0, 0, 9.5, 0.2])  # 0.5 below light 0, far from the floor
    c = SIZE // 2
    l2 = scene.light_position[:, 1] / np.linalg.norm(scene.light_position[:, 1])
    only_second = 0.2 * l2[2]
    for accel in ("none", "kd", "bsp", "bvh"):
        img = jaxrt.render(scene, accel=accel, shadow_packets=packets).image
        np.testing.assert_allclose(img[c, c], [only_second] * 3, rtol=2e-4)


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
    r = jaxrt.render(shadow_scene, accel="kd", max_depth=2, stats=True)
    assert r.image.shape == (SIZE, SIZE, 3) and r.image.dtype == np.float32
    assert set(r.timings) >= {"build", "compile", "execute", "total"}
    st = r.stats
    assert list(st.kinds()) == [
        "primary",
        "reflection1",
        "reflection2",
        "shadow",
        "shadow.light0",
        "shadow.light1",
    ]
    prim = st.primary
    assert prim.rays.shape == (SIZE, SIZE) and prim.rays.sum() == SIZE * SIZE
    assert prim.counters.leaves.sum() >= SIZE * SIZE and prim.counters.tests.sum() > 0
    assert np.all(prim.counters.iterations >= prim.counters.leaves)
    # Matte scene: no reflected rays; every lit floor pixel casts shadow rays.
    assert st.reflections[0].totals.rays == 0
    assert st.shadow.totals.rays > SIZE * SIZE
    assert st.rays == sum(k.totals.rays for k in st.kinds(per_light=False).values())
    # Totals are the sums of the arrays; the lights' shadow arrays sum to the shadow arrays.
    for kind in st.kinds().values():
        assert kind.totals == (*(int(a.sum()) for a in kind.counters), int(kind.rays.sum()))
    for name in (*st.primary.counters._fields, "rays"):
        per_light = sum(s.array(name) for s in st.shadow_per_light)
        np.testing.assert_array_equal(per_light, st.shadow.array(name))
    assert sum(s.packets.packets for s in st.shadow_per_light) == st.shadow.packets.packets
    # Both lights are seen from the floor; the sphere blocks light 0 at the centre only.
    assert all(s.totals.rays > 0 for s in st.shadow_per_light)
    # Packet level: a small image traces its camera rays one by one (one packet per ray)...
    assert prim.packets.packets == SIZE * SIZE and prim.packets.steps >= SIZE * SIZE
    assert st.reflections[0].packets.packets == 0
    # ... and in packets on request: the 33x33 image is 25 tiles of 8x8 (5 x 5), each a packet.
    tiles = jaxrt.render(shadow_scene, accel="kd", max_depth=2, camera_packets=True, stats=True)
    assert tiles.stats.primary.packets.packets == 25 and tiles.stats.primary.packets.steps >= 25
    np.testing.assert_allclose(tiles.image, r.image, atol=1e-6)
    np.testing.assert_array_equal(tiles.stats.primary.rays, prim.rays)


def test_statistics_are_counted_only_when_asked_for(shadow_scene):
    """The default render leaves the counters out of the compiled loop: same picture, the
    same rays cast, no statistics (and a heatmap of it says so)."""
    plain = jaxrt.render(shadow_scene, accel="kd", max_depth=2)
    counted = jaxrt.render(shadow_scene, accel="kd", max_depth=2, stats=True)
    assert plain.stats is None and counted.stats is not None
    np.testing.assert_array_equal(plain.image, counted.image)
    assert plain.rays == counted.rays == counted.stats.rays > SIZE * SIZE
    with pytest.raises(jaxrt.SceneError, match="stats=True"):
        jaxrt.heatmap(plain)


def test_size_defaults_and_aspect(lambert_scene):
    r = jaxrt.render(lambert_scene, accel="none", width=SIZE)
    assert r.image.shape == (SIZE, SIZE, 3)
    with pytest.raises(jaxrt.SceneError):
        jaxrt.render(lambert_scene, width=-4)
    with pytest.raises(jaxrt.SceneError, match="unknown accel"):
        jaxrt.render(lambert_scene, accel="octree")


# Reflections to depth 2 and 3 -------------------------------------------------------------

OFFSET = 3e-5  # README: secondary rays start 3e-5 * (1 + max|p| + t) off the surface


def lambert_phong(p, n, view, light, rgb, kd, color, ks, shine):
    """The model's direct light at p (unit normal n facing the viewer, unit view direction
    towards the viewer) from one visible light: Kd colour I N.L + Ks I max(0, R.V)^shine."""
    to_light = light - p
    to_light /= np.linalg.norm(to_light)
    r = -to_light + 2 * (to_light @ n) * n
    return np.asarray(rgb) * (
        kd * np.asarray(color) * max(n @ to_light, 0.0) + ks * max(r @ view, 0.0) ** shine
    )


@pytest.fixture(scope="module")
def mirror_chain():
    """Two facing mirrors, A (z = 0, Ks 0.5) and B (z = 1, facing down, Ks 0.8), both with
    Kd 0, and a matte ball. The centre pixel's ray, from (-1, 0, 1) down at 45 degrees, hits A
    at (0, 0, 0), B at (1, 0, 1), A at (2, 0, 0), and passes beyond B's end to the ball
    (centre (3.5, 0, 1.5)) at normal incidence: the ball is the third bounce. One light, at
    (2.5, 0, 0.5), between the mirrors, gives each mirror hit a Phong highlight (the third
    hit's at R.V = 1) and the ball N.L = 1; nothing shadows any of them."""
    mats = Materials.concat(
        [
            Materials.single((1, 1, 1), kd=0.0, ks=0.5, shine=4.0),  # A
            Materials.single((1, 1, 1), kd=0.0, ks=0.8, shine=4.0),  # B
            Materials.single((1.0, 0.5, 0.25), kd=0.9, ks=0.0, shine=1.0),  # the ball
        ]
    )
    a = [[-0.5, -1, 0], [2.5, -1, 0], [2.5, 1, 0], [-0.5, 1, 0]]
    b = [[0.5, -1, 1], [1.5, -1, 1], [1.5, 1, 1], [0.5, 1, 1]]
    return Scene.build(
        triangles=[[a[0], a[1], a[2]], [a[0], a[2], a[3]], [b[0], b[1], b[2]], [b[0], b[2], b[3]]],
        triangle_material=[0, 0, 1, 1],
        spheres=[[3.5, 0, 1.5, 0.5]],
        sphere_material=[2],
        materials=mats,
        lights=[[2.5, 0, 0.5]],
        light_colors=[[1.0, 0.8, 0.6]],
        background=(0.2, 0.3, 0.4),
        camera=camera([-1, 0, 1], [0, 0, 0], up=(0, 0, 1)),
    )


def mirror_chain_levels(scene):
    """The centre pixel's chain worked by hand in float64 (offsets included): per level the
    local colour and the reflection weight that multiplies it."""
    light, rgb = scene.light_position[:, 0], scene.light_color[:, 0]
    o, d = pixel_ray(scene.camera, SIZE // 2, SIZE // 2)
    np.testing.assert_allclose(d, np.array([1, 0, -1]) / math.sqrt(2), atol=1e-12)
    up, down = np.array([0.0, 0, 1]), np.array([0.0, 0, -1])
    locals_, weights, weight = [], [], 1.0
    for plane_z, normal, ks in ((0.0, up, 0.5), (1.0, down, 0.8), (0.0, up, 0.5)):
        t = (plane_z - o[2]) / d[2]
        p = o + t * d
        locals_.append(lambert_phong(p, normal, -d, light, rgb, 0.0, (1, 1, 1), ks, 4.0))
        weights.append(weight)
        weight *= ks
        o = p + OFFSET * (1 + np.abs(p).max() + t) * normal
        d = d - 2 * (d @ normal) * normal
    # The ball: the ray passes through its centre.
    centre = np.array([3.5, 0, 1.5])
    t = (centre - o) @ d - 0.5
    p = o + t * d
    n = (p - centre) / 0.5
    np.testing.assert_allclose(n, -d, atol=1e-3)  # off by the offsets only
    locals_.append(lambert_phong(p, n, -d, light, rgb, 0.9, (1.0, 0.5, 0.25), 0.0, 1.0))
    weights.append(weight)
    return np.array(locals_), np.array(weights)


def test_camera_hits_reflect_in_packets_and_the_reflections_one_by_one(mirror_chain):
    """reflection_packets: the camera hits' reflected rays go in 8x8 packets (a traversal of
    their own: packets whose rays have their own origins), the reflections' own one by one;
    the chain's picture is the same."""
    kw = dict(accel="kd", camera_packets=True, progress=False, stats=True)
    job = jaxrt.prepare_render(mirror_chain, reflection_packets=True, **kw)
    result = job.run()
    pr = job._programs
    assert pr.full.reflected[1] != pr.full.reflected[64]
    tiles = ((SIZE + 7) // 8) ** 2
    first, second, third = result.stats.reflections
    assert 0 < first.packets.packets <= tiles < first.totals.rays  # in packets
    assert second.packets.packets == second.totals.rays > 0  # one by one
    assert third.packets.packets == third.totals.rays > 0
    per_ray = jaxrt.render(mirror_chain, **{**kw, "stats": False}, reflection_packets=False)
    np.testing.assert_allclose(result.image, per_ray.image, atol=1e-5)


def test_mirror_chain_weights_multiply_at_depths_2_and_3(mirror_chain):
    local, weight = mirror_chain_levels(mirror_chain)
    np.testing.assert_allclose(weight, [1.0, 0.5, 0.4, 0.2])  # Ks_A, Ks_A Ks_B, Ks_A Ks_B Ks_A
    assert np.all(local[2] > 0.25) and np.all(local[3] > 0.1)  # both terms are large
    c = SIZE // 2
    seen = []
    for depth in (1, 2, 3):
        img = jaxrt.render(mirror_chain, accel="none", max_depth=depth).image
        expected = (weight[: depth + 1, None] * local[: depth + 1]).sum(axis=0)
        np.testing.assert_allclose(img[c, c], expected, rtol=1e-5, atol=1e-6)
        seen.append(img[c, c])
    # Each depth adds a visible term.
    assert np.abs(seen[1] - seen[0]).min() > 0.05 and np.abs(seen[2] - seen[1]).min() > 0.01
    # A tree gives the same chain (at the default depth, 3).
    img = jaxrt.render(mirror_chain, accel="kd").image
    np.testing.assert_allclose(img[c, c], seen[2], atol=1e-5)


# Shadow rays in packets ------------------------------------------------------------------


def floor_and_balls_by_hand(scene, i, j):
    """Pixel (i, j) of a matte scene of a floor in z = 0 (triangles) and spheres, in float64:
    Lambert from every light whose segment to the point no sphere blocks. None where the
    answer is within rounding of a silhouette or a shadow edge."""
    o, d = pixel_ray(scene.camera, i, j)
    mats = scene.materials
    best, p, n, mat = -o[2] / d[2], None, np.array([0.0, 0, 1]), scene.tri_material[0]
    own = -1
    for k in range(scene.num_spheres):
        c, r = scene.sph_center[:, k], scene.sph_radius[k]
        b = (o - c) @ d
        disc = b * b - ((o - c) @ (o - c) - r**2)
        if abs(disc) < 1e-3 * r:
            return None
        if disc > 0 and -b - math.sqrt(disc) < best:
            best, own, mat = -b - math.sqrt(disc), k, scene.sph_material[k]
    p = o + best * d
    if own >= 0:
        n = (p - scene.sph_center[:, own]) / scene.sph_radius[own]
    total = np.zeros(3)
    for k in range(scene.num_lights):
        seg = scene.light_position[:, k] - p
        to_light = seg / np.linalg.norm(seg)
        if n @ to_light <= 0:
            continue
        # Blocked if the segment from the point to the light passes through another sphere.
        blocked = False
        for m in range(scene.num_spheres):
            if m == own:
                continue
            c, r = scene.sph_center[:, m], scene.sph_radius[m]
            s_ = np.clip((c - p) @ seg / (seg @ seg), 0, 1)
            gap = np.linalg.norm(p + s_ * seg - c) - r
            if abs(gap) < 2e-3:
                return None
            blocked |= gap < 0
        if not blocked:
            total += scene.light_color[:, k] * mats.kd[mat] * mats.color[:, mat] * (n @ to_light)
    return total


@pytest.fixture(scope="module")
def many_shadows_scene(shadow_scene):
    """The shadow fixture with five more balls: shadows of several occluders, on the floor
    and on balls (the top ball shades the centre one from the overhead light), fall into the
    same 8x8 tiles, so packets of shadow rays hit different occluders in different leaves."""
    extra = [
        [-1.2, 0.5, 1.5, 0.4],
        [1.0, -0.8, 0.8, 0.3],
        [0.8, 1.2, 2.0, 0.35],
        [-0.9, -1.0, 0.6, 0.25],
        [0.0, 0.0, 2.2, 0.3],
    ]
    spheres = np.concatenate(
        [np.column_stack([shadow_scene.sph_center.T, shadow_scene.sph_radius]), extra]
    )
    return Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=spheres,
        sphere_material=[1] * len(spheres),
        materials=shadow_scene.materials,
        lights=shadow_scene.light_position.T,
        light_colors=shadow_scene.light_color.T,
        camera=shadow_scene.camera,
    )


@pytest.mark.parametrize("name", ["shadow_scene", "many_shadows_scene"])
def test_shadow_and_reflection_packets_match_per_ray_and_hand_values(name, request):
    scene = request.getfixturevalue(name)
    per_ray = jaxrt.render(scene, accel="kd").image
    packets = jaxrt.render(
        scene, accel="kd", camera_packets=True, shadow_packets=True, reflection_packets=True
    ).image
    checked = 0
    for j in range(0, SIZE, 2):
        for i in range(0, SIZE, 2):
            want = floor_and_balls_by_hand(scene, i, j)
            if want is None:
                continue
            np.testing.assert_allclose(packets[j, i], want, rtol=2e-4, atol=2e-5)
            checked += 1
    np.testing.assert_allclose(packets, per_ray, atol=1e-5)
    # Shadows are in the picture; the centre lost the overhead light.
    c = SIZE // 2
    l2 = scene.light_position[:, 1] / np.linalg.norm(scene.light_position[:, 1])
    np.testing.assert_allclose(packets[c, c], [0.2 * l2[2]] * 3, rtol=2e-4)
    shadowed = np.sum(packets[..., 0] < 0.5 * per_ray[..., 0].max())
    assert checked > 200 and shadowed > 5


def test_shadow_packets_take_the_camera_rays_traversal_and_give_the_same_picture(shadow_scene):
    scene = shadow_scene
    # Traced by the camera rays' executable, and the same picture as per ray
    kw = dict(accel="kd", camera_packets=True, progress=False)
    job = jaxrt.prepare_render(scene, shadow_packets=True, **kw)
    image = job.run().image
    assert job._programs.full.shadow[64] == job._programs.camera[64]
    per_ray = jaxrt.render(scene, shadow_packets=False, **kw).image
    np.testing.assert_allclose(image, per_ray, atol=1e-5)
    c = SIZE // 2  # the floor's centre: light 0 blocked by the sphere
    l2 = scene.light_position[:, 1] / np.linalg.norm(scene.light_position[:, 1])
    np.testing.assert_allclose(image[c, c], [0.2 * l2[2]] * 3, rtol=2e-4)


def balls_on_a_mirror_floor(ball_ks: float = 0.0) -> Scene:
    """Forty random balls (Ks ``ball_ks``) on a two-triangle floor that reflects (Ks 0.5),
    two lights."""
    rng = np.random.default_rng(4)
    spheres = np.concatenate([rng.uniform(-2, 2, (40, 2)), rng.uniform(0.3, 1, (40, 1))], 1)
    spheres = np.concatenate([spheres, rng.uniform(0.2, 0.5, (40, 1))], 1)
    mats = Materials.concat(
        [
            Materials.single((1, 1, 1), kd=0.5, ks=0.5),
            Materials.single((0.8, 0.4, 0.2), kd=0.7, ks=ball_ks),
        ]
    )
    return Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=spheres,
        sphere_material=[1] * 40,
        materials=mats,
        lights=[[0, 0, 10], [6, -4, 5]],
        light_colors=[[0.7] * 3, [0.4] * 3],
        camera=camera([0, -7, 4], [0, 0, 0.5], up=(0, 0, 1)),
    )


def test_a_floor_outside_the_tree_renders_the_same_picture(monkeypatch):
    """Many spheres on a two-triangle floor: with the floor left out of the tree (tested by
    every ray first), camera, reflected and shadow rays, per ray and in packets, give the
    picture of the tree that holds everything."""
    from jaxrt import accel as accel_module

    scene = balls_on_a_mirror_floor()
    images = {}
    for outside in (True, False):
        monkeypatch.setattr(accel_module, "OUTSIDE_FROM", 16 if outside else 10**9)
        acc = jaxrt.build(scene, "kd")
        assert acc.config.outside == outside
        for packets in (False, True):
            images[outside, packets] = jaxrt.render(scene, accel=acc, camera_packets=packets).image
    for packets in (False, True):
        np.testing.assert_allclose(images[True, packets], images[False, packets], atol=1e-6)
    # The floor is in the picture, lit and shadowed, and mirrors the spheres.
    floor = images[True, False][-3:, :, 0]
    assert floor.max() > 0.3 and floor.min() < 0.5 * floor.max()


# Ambient ---------------------------------------------------------------------------------


def test_ambient_adds_kd_colour_on_surfaces_and_not_on_the_background(lambert_scene):
    scene = lambert_scene
    plain = jaxrt.render(scene, accel="none").image
    lit = jaxrt.render(scene, accel="none", ambient=0.2).image
    term = 0.2 * 0.9 * np.array([0.8, 0.6, 0.4])
    on_sphere = np.zeros((SIZE, SIZE), bool)
    for j in range(SIZE):
        for i in range(SIZE):
            o, d = pixel_ray(scene.camera, i, j)
            b = o @ d
            disc = b * b - (o @ o - 1.0)
            if abs(disc) < 1e-3:
                continue
            on_sphere[j, i] = disc > 0
            want = plain[j, i] + term if disc > 0 else scene.background
            np.testing.assert_allclose(lit[j, i], want, rtol=1e-5, atol=1e-6)
    assert 200 < on_sphere.sum() < SIZE * SIZE - 200


def test_ambient_reaches_shadowed_points(shadow_scene):
    c = SIZE // 2
    base = jaxrt.render(shadow_scene, accel="kd").image
    lit = jaxrt.render(shadow_scene, accel="kd", ambient=0.2).image
    np.testing.assert_allclose(lit[c, c], base[c, c] + 0.2 * 1.0 * 1.0, rtol=1e-5)


# Smooth (pp) normals ---------------------------------------------------------------------

PP_NFF = """v
from 0 0 5
at 0 0 0
up 0 1 0
angle 30
hither 0.01
resolution 33 33
b 0.1 0.2 0.3
l 2 3 10 1 0.5 0.25
f 0.8 0.6 0.4 0.9 0 1 0 1
pp 3
-2 -2 0 -0.5 -0.5 1
2 -2 0 0.6 0 1
0 2 0 0 0.7 1
"""


def test_smooth_patch_is_lit_with_interpolated_normals():
    scene = jaxrt.io.parse_nff(PP_NFF)
    assert scene.tri_smooth.all() and scene.camera.width == SIZE
    img = jaxrt.render(scene, accel="none").image
    corners = np.array([[-2, -2, 0], [2, -2, 0], [0, 2, 0]], float)
    normals = np.array([[-0.5, -0.5, 1], [0.6, 0, 1], [0, 0.7, 1]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    light, rgb, kd_color = (
        np.array([2, 3, 10.0]),
        np.array([1, 0.5, 0.25]),
        0.9 * np.array([0.8, 0.6, 0.4]),
    )
    e1, e2 = corners[1] - corners[0], corners[2] - corners[0]
    checked = 0
    for j in range(0, SIZE, 3):
        for i in range(0, SIZE, 3):
            o, d = pixel_ray(scene.camera, i, j)
            p = o + (-o[2] / d[2]) * d
            # Barycentrics of p in the triangle (it lies in z = 0).
            m = np.array([e1[:2], e2[:2]]).T
            u, v = np.linalg.solve(m, (p - corners[0])[:2])
            w = 1 - u - v
            if min(u, v, w) < -1e-3:
                np.testing.assert_allclose(img[j, i], [0.1, 0.2, 0.3], rtol=1e-6)
                continue
            if min(u, v, w) < 1e-3:
                continue  # on an edge
            n = w * normals[0] + u * normals[1] + v * normals[2]
            n /= np.linalg.norm(n)
            to_light = (light - p) / np.linalg.norm(light - p)
            want = kd_color * rgb * max(n @ to_light, 0.0)
            flat = kd_color * rgb * max(to_light[2], 0.0)
            np.testing.assert_allclose(img[j, i], want, rtol=2e-4, atol=2e-5)
            checked += np.abs(want - flat).max() > 0.02  # differs from flat shading
    assert checked > 30


def test_a_scene_of_another_size_recompiles_only_the_traversal_and_the_hits_gather(
    lambert_scene,
):
    """Shading reads the hit primitives' entries (HitPrims), never the primitive table, so a
    scene of another size bucket shares every shading program; and it shades its hits alike."""
    from jaxrt import devices
    from jaxrt.renderer import compile, integrator, programs

    first = jaxrt.render(lambert_scene, accel="none")
    # 300 more spheres behind the camera: the brute-force table grows from 128 to 512 rows.
    far = [[x, y, 20.0, 0.1] for x in range(-10, 10) for y in range(15)]
    bigger = Scene.build(
        spheres=[[0, 0, 0, 1], *far],
        materials=lambert_scene.materials,
        lights=lambert_scene.light_position.T,
        light_colors=lambert_scene.light_color.T,
        background=(0.1, 0.2, 0.3),
        camera=lambert_scene.camera,
    )
    before = set(compile.COMPILED)
    second = jaxrt.render(bigger, accel="none")
    new = {key[0] for key in set(compile.COMPILED) - before}
    n = devices.count()
    assert programs.hit_program(n) in new
    shading = {
        integrator.shade_program(n),
        integrator.light_program(True, n),
        integrator.composite_program(n),
        *(integrator.shadow_program(per_ray, n) for per_ray in (True, False)),
        *(programs.primary_program(per_ray, n) for per_ray in (True, False)),
    }
    assert not new & shading
    np.testing.assert_allclose(second.image, first.image, rtol=1e-5, atol=1e-6)


def test_rays_in_flight_follow_the_chunk():
    """Packets of camera rays: a chunk's rays / 64 within [512, slots * 64]; rays one by one:
    rays / 16 within [512, PER_RAY_LANES] (schedule.lanes)."""
    from jaxrt.renderer.schedule import PER_RAY_LANES
    from jaxrt.renderer.schedule import lanes as _lanes

    per_device_1024 = 1024 * 1024 // 2
    assert _lanes(64, per_device_1024, 128) == 8192
    assert _lanes(1, per_device_1024, 128) == PER_RAY_LANES == 2048
    assert _lanes(64, 512 * 512 // 2, 128) == 2048
    assert _lanes(64, per_device_1024, 32) == 2048  # slots caps both
    assert _lanes(1, per_device_1024, 4) == 256
    assert _lanes(64, 128 * 128 // 2, 128) == _lanes(1, 128 * 128 // 2, 128) == 512


@pytest.fixture(scope="module")
def flake():
    """A small sphereflake: reflections and three lights' shadows."""
    return jaxrt.scenes.get("balls", size_factor=1)


def test_an_image_streamed_to_exr_in_scanline_blocks_equals_the_rendered_one(flake, tmp_path):
    """run(output=) writes rows of tiles as they complete (here 4 tiles a chunk: a row of 5
    tiles completes across chunks), never keeping the frame, and the file holds the same
    picture, bit for bit, as the image render() returns."""
    frame = jaxrt.render(flake, width=36, height=20, progress=False)
    job = jaxrt.prepare_render(flake, width=36, height=20, chunk_tiles=4, progress=False)
    out = tmp_path / "flake.exr"
    streamed = job.run(output=out)
    assert streamed.image is None and streamed.rays == frame.rays
    np.testing.assert_array_equal(jaxrt.read_image(out), frame.image)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flake.exr"]


def test_a_failed_streamed_render_leaves_no_file(flake, tmp_path, monkeypatch):
    from jaxrt.io.image import ScanlineWriter

    calls = []

    def failing(self, rows):
        calls.append(rows.shape)
        if len(calls) == 2:
            raise RuntimeError("disk gone")
        return original(self, rows)

    original = ScanlineWriter.write
    monkeypatch.setattr(ScanlineWriter, "write", failing)
    job = jaxrt.prepare_render(flake, width=36, height=20, chunk_tiles=4, progress=False)
    with pytest.raises(RuntimeError, match="disk gone"):
        job.run(output=tmp_path / "flake.exr")
    assert calls[0] == (8, 36, 3)  # a row of tiles: 8 scanlines
    assert list(tmp_path.iterdir()) == []


def test_streaming_takes_exr_only_and_no_statistics(flake, tmp_path):
    job = jaxrt.prepare_render(flake, width=8, height=8, progress=False)
    with pytest.raises(jaxrt.SceneError, match=r"\.exr"):
        job.run(output=tmp_path / "x.png")
    counted = jaxrt.prepare_render(flake, width=8, height=8, stats=True, progress=False)
    with pytest.raises(jaxrt.SceneError, match="statistics"):
        counted.run(output=tmp_path / "x.exr")
    assert list(tmp_path.iterdir()) == []


def test_chunks_are_bands_of_tile_rows_in_order_and_the_progress_bar_counts_tiles():
    from jaxrt.camera import tile_order
    from jaxrt.renderer.chunks import plan_chunks as _plan_chunks

    # 100x50 pixels: 13 x 7 tiles; chunks of 26 tiles are bands of 2 rows of tiles.
    chunks = _plan_chunks(100, 50, 26, n_dev=2)
    tiles = np.concatenate(chunks)
    tiles = tiles[tiles[:, 0] >= 0]
    assert len(tiles) == 13 * 7 and len({tuple(t) for t in tiles}) == 13 * 7
    assert np.all(np.diff(tiles[:, 1] // 2) >= 0)  # band after band, top to bottom
    assert all(len(c) == len(chunks[0]) and len(c) % 2 == 0 for c in chunks)
    one_band = np.concatenate(_plan_chunks(100, 50, 16384, n_dev=2))
    np.testing.assert_array_equal(one_band[one_band[:, 0] >= 0], tile_order(100, 50))
    scene = Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
    job = jaxrt.prepare_render(scene, width=100, height=50, chunk_tiles=26, progress=False)
    with job._progress_bar() as bar:
        assert bar.total == 13 * 7


def test_phong_highlight_follows_the_exponent():
    """direct_light's Phong term is Ks * I * (R.V)^shine (R: the light's mirror direction about
    the normal), at oblique angles and a range of exponents, under jit."""
    import jax
    import jax.numpy as jnp

    from jaxrt.primitives import Surface
    from jaxrt.shade import LightSample, MaterialTable, ShadingPoint, direct_light

    angles = np.linspace(0.0, 1.4, 8)  # the view's angle from the light's mirror direction
    shines = np.array([0.5, 1.0, 3.0, 20.0, 50.0, 100.0, 7.5, 2.0])
    n = angles.size
    zero, one = np.zeros(n, np.float32), np.ones(n, np.float32)
    # Normal +z; light straight above (L = +z, so R = +z); the view tilted by the angle.
    view = (np.sin(angles).astype(np.float32), zero, np.cos(angles).astype(np.float32))
    surface = Surface(zero, zero, zero, zero, zero, one, zero, zero, one, zero, zero, zero)
    mat = MaterialTable(np.stack([one] * 3), zero, one * 0.8, shines.astype(np.float32))
    point = ShadingPoint(surface, (zero,) * 3, view, mat, one > 0)
    light = LightSample((zero, zero, one), one, one > 0)

    @jax.jit
    def spec(point, light):
        return direct_light(point, light, jnp.ones(3, jnp.float32), light.facing)[0]

    got = np.asarray(spec(point, light))
    np.testing.assert_allclose(got, 0.8 * np.cos(angles) ** shines, rtol=1e-5, atol=1e-9)


def test_shadows_seen_in_a_mirror_are_traced_one_by_one_where_camera_hits_use_packets():
    """With shadow packets on, only the camera hits' shadow rays go in packets: the mirror
    shows a ball whose lower side a small ball shadows (rays of level 1), traced one by one
    by the reflected rays' executable, and the picture is brute force's."""
    mats = Materials.concat(
        [
            Materials.single((1, 1, 1), kd=0.0, ks=0.8, shine=50.0),  # the mirror
            Materials.single((1.0, 0.2, 0.1), kd=0.5, ks=0.0, shine=1.0),
        ]
    )
    scene = Scene.build(
        triangles=quad(0.0, 10),
        triangle_material=[0, 0],
        spheres=[[0, 0, 10, 1], [0.3, 0, 8, 0.3]],  # behind the eye: a ball and its occluder
        sphere_material=[1, 1],
        materials=mats,
        lights=[[0, 0, 7]],
        light_colors=[[1.0, 1.0, 1.0]],
        background=(0.3, 0.3, 0.9),
        camera=camera([0, 0, 5], [0, 0, 0]),
    )
    kw = dict(accel="kd", max_depth=1, camera_packets=True, shadow_packets=True, progress=False)
    job = jaxrt.prepare_render(scene, **kw, stats=True)
    result = job.run()
    image = result.image
    pr = job._programs
    assert pr.full.shadow[64] == pr.camera[64]  # the camera hits' shadow rays: packets
    assert pr.full.shadow[1] == pr.full.reflected[1]  # the mirror's: one by one
    # In packets, each level's shadow rays would be at most one packet per 8x8 tile; one by
    # one, each of the mirror's shadow rays counts as a packet.
    tiles = ((SIZE + 7) // 8) ** 2
    assert result.stats.shadow.packets.packets > 2 * tiles
    unshadowed = jaxrt.render(scene, **kw, shadows=False).image
    assert np.sum(np.abs(image - unshadowed).max(axis=-1) > 0.05) > 5  # shadows in the mirror
    oracle = jaxrt.render(scene, accel="none", max_depth=1).image
    np.testing.assert_allclose(image, oracle, atol=1e-5)


@pytest.fixture(scope="module")
def mirror_floor():
    """Forty glossy balls on a mirror floor: nearly every camera hit reflects (level 1 too
    dense for the compact chunk), and a third of the pixels' rays reach level 2."""
    return balls_on_a_mirror_floor(ball_ks=0.3)


def _count_compactions(job) -> list:
    """Compile ``job`` and count its calls of the compaction program (one entry each)."""
    job.compile()
    pr = job._programs
    calls = []

    def compact(*args):
        calls.append(1)
        return pr.compact.compact(*args)

    job._programs = pr._replace(compact=pr.compact._replace(compact=compact))
    return calls


@pytest.mark.parametrize("accel", ["kd", "outside", "none"])
def test_sparse_deep_levels_in_a_compact_chunk_give_the_same_picture_and_statistics(
    mirror_floor, accel, monkeypatch
):
    """compaction=True: the first level whose reflected rays fit in a quarter of the chunk
    (here level 2) goes, with level 3, into the compact chunk; the picture is the full
    chunk's (and brute force's), and every per-pixel statistic the same, ray for ray."""
    from jaxrt import accel as accel_module

    if accel == "outside":  # the floor outside the tree, tested by every ray first
        monkeypatch.setattr(accel_module, "OUTSIDE_FROM", 16)
    acc = jaxrt.build(mirror_floor, "none" if accel == "none" else "kd")
    assert acc.config.outside == (accel == "outside")
    kw = dict(accel=acc, progress=False, stats=accel == "kd")
    job = jaxrt.prepare_render(mirror_floor, compaction=True, **kw)
    calls = _count_compactions(job)
    result = job.run()
    assert calls == [1]
    full = jaxrt.render(mirror_floor, compaction=False, **kw)
    np.testing.assert_allclose(result.image, full.image, atol=1e-6)
    assert result.rays == full.rays
    if accel == "kd":
        reflections = [k.totals.rays for k in result.stats.reflections]
        assert reflections[0] > 0.9 * SIZE * SIZE and 0 < reflections[2] < reflections[1]
        kinds = (result.stats.primary, *result.stats.reflections, *result.stats.shadow_per_light)
        others = (full.stats.primary, *full.stats.reflections, *full.stats.shadow_per_light)
        for got, want in zip(kinds, others, strict=True):
            np.testing.assert_array_equal(got.rays, want.rays)
            for a, b in zip(got.counters, want.counters, strict=True):
                np.testing.assert_array_equal(a, b)
            assert got.packets[:2] == want.packets[:2]  # rays traced and their iterations
    else:
        oracle = jaxrt.render(mirror_floor, accel="none", compaction=False, progress=False)
        np.testing.assert_allclose(result.image, oracle.image, atol=1e-5)


def test_compaction_by_default_from_a_size_with_reflections_below_the_camera_hits(
    mirror_floor, lambert_scene, monkeypatch
):
    from jaxrt.renderer import schedule

    def compacts(scene, **kw):
        return jaxrt.prepare_render(scene, progress=False, **kw).schedule.compact

    assert not compacts(mirror_floor)  # below CAMERA_PACKETS_FROM
    monkeypatch.setattr(schedule, "CAMERA_PACKETS_FROM", SIZE * SIZE)
    assert compacts(mirror_floor)
    assert not compacts(mirror_floor, compaction=False)
    assert not compacts(mirror_floor, max_depth=1)  # one level below the camera hits
    assert not compacts(lambert_scene)  # nothing reflects
    assert compacts(lambert_scene, compaction=True)
    monkeypatch.setattr(schedule, "CAMERA_PACKETS_FROM", SIZE * SIZE + 1)
    assert not compacts(mirror_floor)
