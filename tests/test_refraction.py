"""Refraction (Whitted's transmitted ray) against known answers.

The geometry (Snell's law, the side a ray meets a surface from, where a refracted ray starts)
is checked ray by ray with :func:`_follow`, which chains the functions the renderer's
refraction program runs (:func:`jaxrt.intersect`, :func:`~jaxrt.primitives.surface_at`,
:func:`~jaxrt.shade.shading_point`, :func:`~jaxrt.primitives.front_side`,
:func:`~jaxrt.shade.transmit`), against float64 optics. The renderer's own use of them (the
weights, total internal reflection sent down the mirror ray, the paths split into levels, the
statistics) is checked on small pictures whose answers are known.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxrt
from jaxrt.primitives import front_side, surface_at
from jaxrt.scene import Camera, Materials
from jaxrt.shade import MaterialTable, TransmissionTable, refract, shading_point, transmit

GLASS = dict(color=(1, 1, 1), kd=0.0, ks=0.0, shine=1.0, transmittance=1.0, ior=1.5)
MATTE = dict(color=(0.9, 0.6, 0.3), kd=1.0, ks=0.0, shine=1.0, transmittance=0.0, ior=1.0)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


# --- Snell's law ---------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    st.floats(0.3, 3.0),
)
def test_refract_obeys_snells_law(d, n, eta):
    """The transmitted direction is a unit vector in the plane of d and n, on the far side,
    with eta sin(incidence) = sin(refraction); total internal reflection exactly where
    eta sin(incidence) > 1."""
    d, n = np.asarray(d), np.asarray(n)
    if np.linalg.norm(d) < 1e-3 or np.linalg.norm(n) < 1e-3:
        return
    d, n = _unit(d), _unit(n)
    if d @ n > -1e-3:  # the normal faces the ray
        n = -n
    if d @ n > -1e-3:
        return
    t, tir = refract(*map(jnp.float32, d), *map(jnp.float32, n), jnp.float32(eta))
    t = np.array([float(c) for c in t])
    sin_i = math.sqrt(max(0.0, 1.0 - (d @ n) ** 2))
    if abs(eta * sin_i - 1.0) < 1e-4:  # too near the critical angle to call in float32
        return
    assert bool(tir) == (eta * sin_i > 1.0)
    if bool(tir):
        return
    np.testing.assert_allclose(np.linalg.norm(t), 1.0, atol=1e-5)
    assert t @ n < 0.0  # through the surface
    # Tangential parts: t's is eta times d's (Snell's law, and the same plane).
    tangent = lambda v: v - (v @ n) * n  # noqa: E731
    np.testing.assert_allclose(tangent(t), eta * tangent(d), atol=2e-5)


# --- paths, ray by ray ---------------------------------------------------------------------


def _follow(scene: jaxrt.Scene, origin, direction, bounces: int):
    """Follow one ray through ``bounces`` hits as the renderer's refraction does: at each
    hit the refracted ray, or the mirror ray where the light is totally reflected.

    Returns:
        Per hit: (the point, the outgoing direction, whether it was totally reflected, the
        origin of the outgoing ray), in the scene's coordinates (float64 arrays).
    """
    accel = jaxrt.build(scene, "kd")
    table = TransmissionTable.from_materials(scene.materials)
    mats = MaterialTable.from_materials(scene.materials)
    size = jnp.float32(scene.size() / accel.scale)
    o, d = np.asarray(origin, np.float64), _unit(direction)
    out = []
    for _ in range(bounces):
        hits = jaxrt.intersect(accel, o[None], d[None], stats=False)
        assert hits.prim[0] >= 0, "the ray left the scene"
        # In the accel's frame (scene = origin + scale * local), as the renderer traces.
        ol = [jnp.float32([c]) for c in (o - accel.origin) / accel.scale]
        dl = [jnp.float32([c]) for c in d]
        t = jnp.float32(hits.t / accel.scale)
        prim = jnp.int32(hits.prim)
        surf = surface_at(accel.prims, prim, *ol, *dl, t)
        point = shading_point(surf, t, dl, mats, jnp.bool_([True]), size)
        front = front_side(accel.prims.at(prim), surf.px, surf.py, surf.pz, *dl)
        got = transmit(point, dl, front, table, t, size)
        assert bool(got.weight[0] > 0), "the ray met a surface that does not transmit"
        local = np.array([float(c[0]) for c in (surf.px, surf.py, surf.pz)])
        p = accel.origin + accel.scale * local
        if bool(got.total[0]):
            n = np.array([float(c[0]) for c in (surf.nx, surf.ny, surf.nz)])
            d, start = d - 2.0 * (d @ n) * n, point.origin
        else:
            d, start = np.array([float(c[0]) for c in got.direction]), got.origin
        o = accel.origin + accel.scale * np.array([float(c[0]) for c in start])
        out.append((p, _unit(d), bool(got.total[0]), o))
    return out


def _ball(center=(0.0, 0.0, 0.0), radius=1.0, ior=1.5) -> jaxrt.Scene:
    return jaxrt.Scene.build(
        spheres=[[*center, radius]], materials=Materials.single(**{**GLASS, "ior": ior})
    )


def _convex(points, faces) -> np.ndarray:
    """Triangles (T, 3, 3) of a convex solid, each wound counter-clockwise seen from outside
    (its normal (v1 - v0) x (v2 - v0) pointing away from the centroid)."""
    points = np.asarray(points, np.float64)
    tris = points[np.asarray(faces)]
    centre = points.mean(axis=0)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    inward = np.einsum("ij,ij->i", n, tris.mean(axis=1) - centre) < 0
    tris[inward] = tris[inward][:, ::-1]
    return tris


def _box(lo, hi) -> np.ndarray:
    """The 12 triangles of an axis-aligned box, wound outwards."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array([[(hi if b >> k & 1 else lo)[k] for k in range(3)] for b in range(8)])
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    faces = [f for a, b, c, e in quads for f in ((a, b, c), (a, c, e))]
    return _convex(corners, faces)


def _slab(thickness=1.0, ior=1.5) -> jaxrt.Scene:
    """A glass slab of triangles, z in [0, thickness], x and y in [-5, 5]."""
    return jaxrt.Scene.build(
        triangles=_box((-5, -5, 0), (5, 5, thickness)),
        materials=Materials.single(**{**GLASS, "ior": ior}),
    )


def test_front_side_tells_outside_from_inside():
    """Spheres: outside is away from the centre; triangles: the side their corners wind
    counter-clockwise; a ray from inside a sphere meets it from the back."""
    scene = jaxrt.Scene.build(triangles=[[[0, 0, 5], [1, 0, 5], [0, 1, 5]]], spheres=[[0, 0, 0, 1]])
    accel = jaxrt.build(scene, "none")
    local = lambda p: [jnp.float32([c, c]) for c in (np.asarray(p) - accel.origin) / accel.scale]  # noqa: E731
    tri, sph = accel.prims.at(jnp.int32([0, 0])), accel.prims.at(jnp.int32([1, 1]))
    zero, z = jnp.float32([0.0, 0.0]), jnp.float32([-1.0, 1.0])  # down, then up
    # The triangle's normal (v1 - v0) x (v2 - v0) is +z: met from the front coming down.
    assert front_side(tri, *local([0.2, 0.2, 5.0]), zero, zero, z).tolist() == [True, False]
    # The sphere's top: coming down from outside, going up from inside.
    assert front_side(sph, *local([0.0, 0.0, 1.0]), zero, zero, z).tolist() == [True, False]


def test_a_ray_through_the_centre_of_a_glass_sphere_passes_straight_through():
    path = _follow(_ball(ior=1.5), (0, 0, -5), (0, 0, 1), 2)
    (p0, d0, tir0, _), (p1, d1, tir1, o1) = path
    np.testing.assert_allclose(p0, [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(p1, [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(d0, [0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(d1, [0, 0, 1], atol=1e-7)
    assert not tir0 and not tir1 and o1[2] > 1.0  # it starts outside, beyond the far side


def _snell64(d, n, eta):
    """Float64 Snell: the direction through a surface of unit normal ``n`` facing ``d``."""
    c = -(d @ n)
    return eta * d + (eta * c - math.sqrt(1.0 - eta * eta * (1.0 - c * c))) * n


@pytest.mark.parametrize("height", [0.2, 0.5, 0.8])
def test_an_off_centre_ray_leaves_at_the_angle_snells_law_gives_twice(height):
    """A ray parallel to the axis at ``height`` off it: bent by Snell's law on the way in and
    again on the way out, each time as a float64 computation from where the ray really is
    (its origins pushed off the surface), and by 2 (i - r) in all up to those offsets."""
    ior = 1.5
    path = _follow(_ball(ior=ior), (0, height, -5), (0, 0, 1), 2)
    (p0, d0, _, o0), (p1, d1, tir, o1) = path
    i = math.asin(height)
    r = math.asin(math.sin(i) / ior)
    np.testing.assert_allclose(p0, [0, height, -math.cos(i)], atol=2e-6)
    np.testing.assert_allclose(d0, _snell64(np.array([0.0, 0, 1]), p0, 1 / ior), atol=2e-6)
    # Inside, from the pushed-off origin o0 to the far side (float64 line and sphere).
    b = o0 @ d0
    p1_64 = o0 + (-b + math.sqrt(b * b - (o0 @ o0 - 1.0))) * d0
    np.testing.assert_allclose(p1, p1_64, atol=2e-6)
    np.testing.assert_allclose(d1, _snell64(d0, -p1_64, ior), atol=3e-6)  # leaving: ior
    # In all: turned by 2 (i - r) towards the axis, and out of the point the chord of
    # central angle pi - 2 r reaches, up to the offsets (~1e-4 of the scene here).
    deviation = 2 * (i - r)
    np.testing.assert_allclose(d1, [0, -math.sin(deviation), math.cos(deviation)], atol=1e-4)
    exit_angle = 2 * r - i  # the entry point is at pi - i from +z
    np.testing.assert_allclose(p1, [0, math.sin(exit_angle), math.cos(exit_angle)], atol=1e-4)
    assert not tir and np.linalg.norm(o1) > 1.0


def test_a_ray_that_starts_inside_a_sphere_leaves_it_by_snells_law():
    """From inside, the ratio of indices is ior (leaving), not 1 / ior."""
    ior = 1.3
    start, d = np.array([0.0, -0.5, 0.0]), _unit([0.0, 0.3, 1.0])
    ((p, out, tir, o),) = _follow(_ball(ior=ior), start, d, 1)
    n = p / np.linalg.norm(p)
    sin_i = math.sqrt(1 - (d @ n) ** 2)
    sin_t = math.sqrt(1 - (out @ n) ** 2)
    assert not tir and out @ n > 0 and np.linalg.norm(o) > 1.0
    np.testing.assert_allclose(sin_t, ior * sin_i, rtol=1e-5)


@pytest.mark.parametrize("degrees", [20.0, 45.0, 70.0])
def test_a_glass_slab_shifts_a_ray_sideways_by_the_textbook_amount(degrees):
    """Through a slab of thickness h: out parallel to the way in, shifted sideways by
    h sin(i - r) / cos(r)."""
    h, ior = 1.0, 1.5
    i = math.radians(degrees)
    d = np.array([math.sin(i), 0.0, -math.cos(i)])
    start = np.array([0.0, 0.0, h]) - 2.0 * d  # enters the top face at x = y = 0
    (p0, d0, _, o0), (p1, d1, tir, _) = _follow(_slab(h, ior), start, d, 2)
    r = math.asin(math.sin(i) / ior)
    up = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(d0, _snell64(d, up, 1 / ior), atol=2e-6)
    # Float64, from where the ray inside really starts (pushed off the top face).
    p1_64 = o0 + (-o0[2] / d0[2]) * d0
    np.testing.assert_allclose(p1, p1_64, atol=2e-6)
    np.testing.assert_allclose(d1, _snell64(d0, up, ior), atol=2e-6)
    np.testing.assert_allclose(d1, d, atol=2e-6)  # parallel to the way in
    # The shift: the exit point's distance from the incoming ray's line, up to the offsets
    # (~2e-5 of the scene's size, here 1e-4 of the thickness).
    off = (p1 - p0) - ((p1 - p0) @ d) * d
    np.testing.assert_allclose(np.linalg.norm(off), h * math.sin(i - r) / math.cos(r), atol=3e-4)
    np.testing.assert_allclose(p1[0] - p0[0], h * math.tan(r), atol=3e-4)
    assert not tir


@pytest.mark.parametrize("past", [-2e-3, 2e-3])
def test_total_internal_reflection_just_past_the_critical_angle_inside_a_slab(past):
    """Inside a slab of triangles, a ray meets the top face at the critical angle
    asin(1 / ior) plus ``past`` radians: refracted (grazing out) just before it, totally
    reflected (mirrored back down, the same angle) just after."""
    ior = 1.5
    critical = math.asin(1.0 / ior)
    i = critical + past
    d = np.array([math.sin(i), 0.0, math.cos(i)])
    ((p, out, tir, o),) = _follow(_slab(1.0, ior), (0.0, 0.0, 0.5), d, 1)
    np.testing.assert_allclose(p[2], 1.0, atol=1e-6)
    assert tir == (past > 0)
    if tir:
        np.testing.assert_allclose(out, [d[0], 0.0, -d[2]], atol=1e-6)
        assert o[2] < 1.0  # the mirror ray starts inside the glass
    else:
        sin_t = ior * math.sin(i)
        np.testing.assert_allclose(out, [sin_t, 0.0, math.sqrt(1 - sin_t**2)], atol=2e-4)
        assert o[2] > 1.0


# --- pictures ------------------------------------------------------------------------------

SIZE = 33  # odd: the middle pixel's ray is the camera's axis


def _quad(corners) -> list:
    a, b, c, d = (np.asarray(p, np.float64) for p in corners)
    return [[a, b, c], [a, c, d]]


def _scene(triangles=(), spheres=(), materials=(), lights=None, eye=(0, 0, -10), **kw):
    """A scene in front of a matte wall (z = 6, material 0) lit from beside the camera (the
    shading varies across the wall, so that a ray bent anywhere else shows), seen along +z.
    ``triangles``/``spheres``: (rows, material index) pairs; ``materials``: dicts of
    :meth:`Materials.single`'s keywords, from index 1."""
    wall = _quad([(-20, -20, 6), (20, -20, 6), (20, 20, 6), (-20, 20, 6)])
    tris = [*wall, *(t for rows, _ in triangles for t in rows)]
    tri_mat = [0, 0, *(m for rows, m in triangles for _ in rows)]
    mats = Materials.concat([Materials.single(**m) for m in (MATTE, *materials)])
    camera = Camera(eye=eye, at=(0, 0, 0), up=(0, 1, 0), fov=40.0, width=SIZE, height=SIZE)
    return jaxrt.Scene.build(
        triangles=np.asarray(tris),
        triangle_material=tri_mat,
        spheres=[s for s, _ in spheres] or None,
        sphere_material=[m for _, m in spheres] or None,
        materials=mats,
        lights=[[2.0, 3.0, -1.0]] if lights is None else lights,
        camera=camera,
        **kw,
    )


def _render(scene, **kw):
    kw = {"width": SIZE, "height": SIZE, "progress": False, "accel": "kd", **kw}
    return jaxrt.render(scene, **kw)


def test_an_invisible_glass_surface_leaves_the_picture_behind_it_unchanged():
    """ior 1, T 1, Kd = Ks = 0: a sphere and a closed box of triangles pass every ray on
    unchanged, so the picture is the scene's without them, up to the rays' offsets; with
    shadows (opaque by default) only their shadows differ: darker, never lighter."""
    air = {**GLASS, "ior": 1.0}
    box = _box((1.0, -3.0, -1.0), (3.0, -1.0, 1.0))
    scene = _scene(triangles=[(box, 1)], spheres=[([-1.0, 1.0, 0.0, 1.5], 1)], materials=[air])
    plain = _scene()
    for shadows in (False, True):
        got = _render(scene, shadows=shadows).image
        want = _render(plain, shadows=shadows).image
        if not shadows:
            np.testing.assert_allclose(got, want, atol=1e-5)
            continue
        assert (got <= want + 1e-5).all()
        assert (got < want - 0.05).any()  # the shadows are there


def test_the_camera_axis_passes_straight_through_a_glass_sphere_and_the_rest_bends():
    ball = [([0.0, 0.0, 0.0, 2.0], 1)]
    got = _render(_scene(spheres=ball, materials=[GLASS]), shadows=False).image
    want = _render(_scene(), shadows=False).image
    mid = SIZE // 2
    np.testing.assert_allclose(got[mid, mid], want[mid, mid], atol=1e-5)
    assert np.abs(got - want).max() > 0.05  # elsewhere the ball bends the rays


def _prism():
    """A right-angle glass prism (extruded along y): a ray along +z enters its face z = 0
    head on, is totally reflected by its hypotenuse x + z = 1 (45 degrees, past glass's
    critical 41.8), and leaves by its face x = -1 head on, along -x, to a green wall."""
    pts = [(x, y, z) for y in (-1.0, 1.0) for x, z in ((-1.0, 0.0), (1.0, 0.0), (-1.0, 2.0))]
    faces = [(0, 1, 2), (3, 4, 5), (0, 1, 4), (0, 4, 3), (1, 2, 5), (1, 5, 4)]
    faces += [(0, 2, 5), (0, 5, 3)]
    green = _quad([(-5, -20, -20), (-5, 20, -20), (-5, 20, 20), (-5, -20, 20)])
    matte_green = {**MATTE, "color": (0.0, 1.0, 0.0)}
    red = {**MATTE, "color": (1.0, 0.0, 0.0)}
    return _convex(pts, faces), green, [GLASS, matte_green, red]


def test_total_internal_reflection_sends_the_transmitted_light_down_the_mirror_ray():
    """Through the prism the camera sees the green wall beside it (weight T^3 = 1: in,
    totally reflected, out), not the red wall behind it; the middle pixel's rays are one
    refraction at level 1, a reflection at level 2 and a refraction at level 3."""
    prism, green, mats = _prism()
    scene = _scene(triangles=[(prism, 1), (green, 2)], materials=mats, lights=[])
    scene = scene.replace(tri_material=np.where(scene.tri_material == 0, 3, scene.tri_material))
    result = _render(scene, ambient=1.0, stats=True, max_depth=3)
    mid = SIZE // 2
    np.testing.assert_allclose(result.image[mid, mid], [0.0, 1.0, 0.0], atol=1e-5)
    st = result.stats
    kinds = {k: int(s.rays[mid, mid]) for k, s in st.kinds(per_light=False).items()}
    assert kinds == {
        "primary": 1,
        "reflection1": 0,
        "reflection2": 1,
        "reflection3": 0,
        "refraction1": 1,
        "refraction2": 0,
        "refraction3": 1,
        "shadow": 0,
        "shadow.refraction1": 0,
        "shadow.refraction2": 0,
        "shadow.refraction3": 0,
    }


def test_from_inside_a_glass_sphere_the_picture_is_the_one_outside_times_t():
    """A camera at the centre of a glass sphere (T 0.7, ior 2): its rays start inside and
    leave head on, unbent, so the picture is the wall's, weighted by T."""
    ball = [([0.0, 0.0, -10.0, 4.0], 1)]
    glass = {**GLASS, "transmittance": 0.7, "ior": 2.0}
    got = _render(_scene(spheres=ball, materials=[glass]), shadows=False).image
    want = _render(_scene(), shadows=False).image
    assert want.max() > 0.2
    np.testing.assert_allclose(got, 0.7 * want, atol=1e-5)


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_a_scene_whose_ks_plus_t_is_at_most_one_never_creates_light(seed):
    """No light sources and no Kd: the only light is the background (1); every bounce
    passes on at most Ks + T <= 1 of it (total internal reflection included), so no pixel
    exceeds 1."""
    rng = np.random.default_rng(seed)
    spheres = [([*rng.uniform(-3, 3, 3), rng.uniform(0.5, 2)], k % 3 + 1) for k in range(4)]
    lo = rng.uniform(-3, 0, 3)
    box = _box(lo, lo + rng.uniform(0.5, 3, 3))
    mats = []
    for _ in range(3):
        t = rng.uniform(0, 1)
        ks = rng.uniform(0, 1 - t)
        mats.append({**GLASS, "ks": ks, "transmittance": t, "ior": rng.uniform(1.0, 2.5)})
    mats[0]["transmittance"] = 1.0 - mats[0]["ks"]  # exactly 1
    scene = _scene(triangles=[(box, 1)], spheres=spheres, materials=mats, lights=[])
    scene = scene.replace(
        background=np.ones(3), tri_material=np.where(scene.tri_material == 0, 2, scene.tri_material)
    )
    image = _render(scene).image
    assert image.max() <= 1.0 + 1e-5
    assert image.max() > 0.5  # light does get through


def test_a_scene_without_transmission_runs_no_refraction_program():
    """Nothing that transmits: no refraction program, no sum of ray kinds, no refraction
    statistics. A material with T > 0 that nothing uses runs them, and changes no bit of the
    picture or of any statistic."""
    plain = _scene(spheres=[([0.0, 0.0, 0.0, 2.0], 0)])
    job = jaxrt.prepare_render(plain, width=SIZE, height=SIZE, progress=False, stats=True)
    job.compile()
    assert job._programs.full.refract is None and job._programs.add_kind is None
    result = job.run()
    assert result.stats.refractions == () and result.stats.refraction_shadow == ()
    unused = _scene(spheres=[([0.0, 0.0, 0.0, 2.0], 0)], materials=[GLASS])
    job = jaxrt.prepare_render(unused, width=SIZE, height=SIZE, progress=False, stats=True)
    job.compile()
    assert job._programs.full.refract is not None
    other = job.run()
    np.testing.assert_array_equal(other.image, result.image)
    for name, kind in result.stats.kinds().items():
        np.testing.assert_array_equal(other.stats.kinds()[name].rays, kind.rays)
        for a, b in zip(other.stats.kinds()[name].counters, kind.counters, strict=True):
            np.testing.assert_array_equal(a, b)
    assert [k.totals.rays for k in other.stats.refractions] == [0, 0, 0]


def _glass_ball():
    """A glass ball with a little mirror (Ks 0.2, T 0.8) before the lit wall."""
    glass = {**GLASS, "ks": 0.2, "transmittance": 0.8}
    return _scene(spheres=[([0.0, 0.0, 0.0, 2.0], 1)], materials=[glass])


def test_refraction_statistics_per_level_and_their_shadow_rays():
    """Every ray that enters a lone ball leaves it (never totally reflected from inside), so
    refraction level 2 has as many rays as level 1; the shadow rays at refracted hits are part
    of the shadow total and of their light's; every kind is an EXR channel."""
    result = _render(_glass_ball(), stats=True)
    st = result.stats
    entered = st.refractions[0].totals.rays
    assert entered > 100 and st.refractions[1].totals.rays == entered
    np.testing.assert_array_equal(st.refractions[1].rays, st.refractions[0].rays)
    assert result.rays == st.rays
    kinds = st.kinds()
    assert {"refraction1", "refraction3", "shadow.refraction1", "shadow.refraction3"} <= set(kinds)
    parts = sum(kinds[f"shadow.light{i}"].totals.rays for i in range(len(st.shadow_per_light)))
    assert parts == st.shadow.totals.rays
    assert sum(s.totals.rays for s in st.refraction_shadow) > 0  # the wall seen through it
    assert sum(s.totals.rays for s in st.refraction_shadow) < st.shadow.totals.rays
    assert "refraction2.tests" in st.channels() and "shadow.refraction2.rays" in st.channels()


@pytest.mark.parametrize("accel", ["kd", "bsp", "bvh", "none"])
def test_glass_pictures_agree_over_trees_compaction_and_packet_widths(accel):
    """The same picture and statistics whether a branch of refracted rays moves to the
    compact chunk or not, with reflected and refracted rays in packets or one by one, and
    through every tree and brute force."""
    scene = _glass_ball()
    want = _render(scene, compaction=False, reflection_packets=False, stats=accel != "none")
    for kw in ({"compaction": True}, {"reflection_packets": True}):
        got = _render(scene, accel=accel, stats=accel != "none", **kw)
        np.testing.assert_allclose(got.image, want.image, atol=1e-5)
        if accel == "none":
            continue
        assert got.rays == want.rays
        for name, kind in want.stats.kinds().items():
            np.testing.assert_array_equal(got.stats.kinds()[name].rays, kind.rays)


# --- shadows through glass (an option) -----------------------------------------------------


def _shaded_by_glass(t=0.5):
    """A ball of transmittance ``t`` between the light and the wall, and the wall alone."""
    glass = {**GLASS, "transmittance": t}
    return _scene(spheres=[([1.0, 1.5, 2.5, 1.0], 1)], materials=[glass]), _scene()


@pytest.mark.parametrize("packets", [False, True])
def test_transmissive_shadows_let_t_of_the_light_through_each_surface(packets):
    """Where the wall's shadow rays cross the ball (two surfaces of T 0.5), the wall gets
    0.25 of its light with transmissive_shadows >= 2, none with fewer (too many surfaces)
    and none by default; everywhere else the light is whole."""
    scene, plain = _shaded_by_glass(0.5)
    want = _render(plain, shadow_packets=packets).image[..., 0]
    seen = {}
    for through in (0, 1, 2, 5):
        r = _render(scene, transmissive_shadows=through, stats=True, shadow_packets=packets)
        wall = r.stats.refractions[0].rays == 0  # pixels that do not see the ball itself
        ratio = r.image[..., 0][wall] / np.maximum(want[wall], 1e-9)
        shaded = ratio < 0.99
        assert shaded.sum() > 50 and np.abs(ratio[~shaded] - 1.0).max() < 1e-5
        seen[through] = ratio[shaded]
    np.testing.assert_allclose(seen[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(seen[1], 0.0, atol=1e-6)
    np.testing.assert_allclose(seen[2], 0.25, atol=1e-5)
    np.testing.assert_array_equal(seen[5], seen[2])


@pytest.mark.parametrize("accel", ["bsp", "bvh", "none"])
def test_transmissive_shadows_agree_over_trees(accel):
    scene = _glass_ball()
    want = _render(scene, transmissive_shadows=3, accel="kd").image
    got = _render(scene, transmissive_shadows=3, accel=accel, compaction=True).image
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_transmissive_shadows_change_nothing_without_glass():
    plain = _scene(spheres=[([1.0, 1.5, 2.5, 1.0], 0)])
    job = jaxrt.prepare_render(plain, width=SIZE, height=SIZE, transmissive_shadows=4)
    job.compile()
    assert job._programs.full.glass_shadow == {}
    np.testing.assert_array_equal(job.run().image, _render(plain).image)
    with pytest.raises(jaxrt.SceneError, match="transmissive_shadows"):
        _render(plain, transmissive_shadows=-1)


def test_an_nff_scene_with_glass_renders_its_refraction():
    """NFF's ``f`` line carries T and the index of refraction: a scene read from NFF with
    T > 0 refracts (and as an opaque mirror with T = 0 it does not)."""
    from jaxrt.io.nff import parse_nff

    text = (
        "v\nfrom 0 0 -10\nat 0 0 0\nup 0 1 0\nangle 40\nhither 1\nresolution 33 33\n"
        "b 0.2 0.3 0.4\nl 2 3 -1\n"
        "f 1 1 1 0 0.1 10 {t} 1.5\ns 0 0 0 2\n"
        "f 0.9 0.6 0.3 1 0 0 0 0\np 4\n-20 -20 6\n20 -20 6\n20 20 6\n-20 20 6\n"
    )
    glass = _render(parse_nff(text.format(t=0.9), path="glass.nff"), stats=True)
    mirror = _render(parse_nff(text.format(t=0.0), path="mirror.nff"), stats=True)
    assert glass.stats.refractions[0].totals.rays > 100 and mirror.stats.refractions == ()
    assert np.abs(glass.image - mirror.image).max() > 0.1
