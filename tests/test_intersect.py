"""Ray-primitive tests (jitted, float32) against float64 geometry, property-based."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

import jaxrt
from jaxrt.primitives import ROW, hit_row, pack_primitives, surface_at

N = 256


@jax.jit
def _hit(rows, o, d):
    cols = [rows[:, k] for k in range(ROW)]
    return hit_row(cols, o[0], o[1], o[2], d[0], d[1], d[2], 0.0, jnp.inf)


def f32(a):
    return jnp.asarray(np.asarray(a, np.float32))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), scale=st.sampled_from([1e-3, 1.0, 100.0]))
@example(seed=612517, scale=100.0)  # a sliver seen at a slant: t off by 1.3e-4 in float32
def test_triangle_hits_at_barycentric_targets(seed, scale):
    rng = np.random.default_rng(seed)
    tri = rng.uniform(-1, 1, (N, 3, 3)) * scale
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    normal = np.cross(e1, e2)
    area = np.linalg.norm(normal, axis=1)
    # Targets strictly inside (barycentrics >= 0.02) or strictly outside (one below -0.02).
    b = rng.dirichlet([1, 1, 1], N)
    inside = rng.random(N) < 0.6
    b = np.where(inside[:, None], 0.02 + 0.94 * b, b)
    b[~inside, 0] = -0.05 - rng.random((~inside).sum())
    b[~inside, 1:] = (1 - b[~inside, :1]) * b[~inside, 1:] / b[~inside, 1:].sum(1, keepdims=True)
    target = np.einsum("nk,nkj->nj", b, tri)
    o = target + rng.normal(size=(N, 3)) * 2 * scale
    d = target - o
    cos = np.abs(np.sum(normal * d, 1)) / (area * np.linalg.norm(d, axis=1))
    ok = (cos > 0.05) & (area > 1e-3 * scale * scale)
    scene = jaxrt.Scene.build(triangles=tri, lights=[[0, 0, 1]])
    rows = pack_primitives(scene).rows[:N]
    t, u, v = (np.asarray(a) for a in _hit(rows, f32(o.T), f32(d.T)))
    hit = np.isfinite(t)
    assert np.all(hit[ok & inside]) and not np.any(hit[ok & ~inside])
    # t to float32's rounding, amplified by the test's conditioning: |o - v0| |e1| |e2| over
    # |det| (long rays at slivers seen at a slant; at most 4.3 ulps of it in 450 scenes).
    s = o - tri[:, 0]
    norms = np.linalg.norm(s, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    cond = norms / np.abs(np.sum(normal * d, 1))
    sel = ok & inside
    assert np.all(np.abs(t[sel] - 1.0) <= 1e-5 + 16 * 2.0**-24 * cond[sel])
    np.testing.assert_allclose(u[ok & inside], b[ok & inside, 1], atol=1e-3)
    np.testing.assert_allclose(v[ok & inside], b[ok & inside, 2], atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    radius=st.sampled_from([6.9e-4, 0.05, 1.0, 30.0]),
    far=st.sampled_from([1.0, 10.0]),
)
def test_sphere_hits_match_float64(seed, radius, far):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-far, far, (N, 3))
    r = np.full(N, radius)
    o = c + rng.normal(size=(N, 3)) * (radius + far) * 3
    # Aim at offsets from the centre, from well inside the disc to well outside it.
    aim = c + rng.normal(size=(N, 3)) * radius * 0.8
    d = aim - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # The oracle traces the rays and spheres the float32 code is given (rounding a direction
    # to float32 moves a ray 100 units long by ~6e-6, 1 % of the smallest radius).
    o, d, c, r = (np.asarray(a, np.float32).astype(np.float64) for a in (o, d, c, r))
    oc = o - c
    b = np.sum(oc * d, 1)
    miss_dist = np.linalg.norm(oc - b[:, None] * d, axis=1)
    disc = r * r - miss_dist**2
    t_true = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_true = np.where((disc > 0) & (t_true <= 0), -b + np.sqrt(np.maximum(disc, 0)), t_true)
    # Not tangent: clear of the sphere's rim by more than float32 can place the ray there
    # (its offset from the centre is computed to ~eps32 * |o - c|).
    clear = np.abs(miss_dist - r) > 1e-3 * r + 1e-6 * (np.abs(o).max(1) + np.abs(c).max(1))
    scene = jaxrt.Scene.build(spheres=np.concatenate([c, r[:, None]], 1), lights=[[0, 0, 1]])
    rows = pack_primitives(scene).rows[:N]
    t, _, _ = (np.asarray(a) for a in _hit(rows, f32(o.T), f32(d.T)))
    hit_true = np.isfinite(t_true) & (t_true > 0)
    assert np.array_equal(np.isfinite(t)[clear], hit_true[clear])
    both = clear & hit_true
    # float32: the error of t is about eps32 * |origin| over the ray's grazing factor.
    tol = 2e-6 * (np.abs(o).max(1) + np.abs(t_true)) * r / np.sqrt(np.maximum(disc, 1e-30))
    assert np.all(np.abs(t[both] - t_true[both]) <= tol[both] + 1e-6 * np.abs(t_true[both]))


def test_surface_normals_face_the_ray_and_sphere_points_lie_on_the_sphere():
    scene = jaxrt.Scene.build(
        triangles=[[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]],
        spheres=[[5, 0, 0, 0.001]],
        lights=[[0, 0, 5]],
    )
    prims = pack_primitives(scene)
    o = np.array([[0, 0, 3], [0, 0, -3], [5, 0, 4]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, 1], [0, 0, -1]], np.float32)
    t = np.array([3, 3, 4 - 0.001], np.float32)
    s = jax.jit(surface_at)(
        prims,
        jnp.array([0, 0, 1]),
        *(f32(o[:, k]) for k in range(3)),
        *(f32(d[:, k]) for k in range(3)),
        f32(t),
    )
    np.testing.assert_allclose(np.asarray(s.gz), [1, -1, 1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.nz), [1, -1, 1], atol=1e-6)
    dist = np.sqrt(
        (np.asarray(s.px[2]) - 5) ** 2 + np.asarray(s.py[2]) ** 2 + np.asarray(s.pz[2]) ** 2
    )
    np.testing.assert_allclose(dist, 0.001, rtol=1e-4)


# The watertight test's edge functions ------------------------------------------------------


@jax.jit
def _edge(px, py, qx, qy):
    from jaxrt.primitives import _edge

    return _edge(px, py, qx, qy)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), exponent=st.integers(-12, 12))
def test_edge_functions_have_their_exact_sign_where_float32_rounds_them_to_zero(seed, exponent):
    """``qx py - qy px`` in float32 is exactly 0 wherever the two products round to the same
    float; the watertight test's edge function then has the exact sign (float64 holds both
    products exactly), elsewhere float32's value (no FMA: a fused product would round once,
    and the edge taken the other way would not be exactly the negated value), and the edge
    taken the other way has exactly the negated value."""
    rng = np.random.default_rng(seed)
    n = 4096
    px, py, qx = (rng.uniform(-1, 1, (3, n)) * 2.0**exponent).astype(np.float32)
    # qy chosen so that qy px rounds to qx py: ties in float32, of either exact sign.
    qy = ((qx.astype(np.float64) * py) / px).astype(np.float32)
    step = rng.integers(-1, 2, n)  # or a float32 step up or down from it
    qy = np.where(step == 0, qy, np.nextafter(qy, step.astype(np.float32))).astype(np.float32)
    exact = np.sign(qx.astype(np.float64) * py - qy.astype(np.float64) * px)
    plain = qx * py - qy * px  # NumPy's float32: each product rounded, then the difference
    got = np.asarray(_edge(*map(jnp.asarray, (px, py, qx, qy))))
    back = np.asarray(_edge(*map(jnp.asarray, (qx, qy, px, py))))
    ties = (plain == 0) & (exact != 0)
    assert ties.sum() > n // 10  # the case the exact products are for
    np.testing.assert_array_equal(np.sign(got), exact)
    np.testing.assert_array_equal(got[plain != 0], plain[plain != 0])
    np.testing.assert_array_equal(back, -got)


def test_triangles_without_a_surface_are_never_hit():
    """Collinear corners (and corners that are one point) are a line: no ray hits it, not
    even one through its corners, where the float32 rounding of the rows would leave a
    sliver."""
    line = [[0.1, 0.2, 0.3], [0.35, 0.45, 0.55], [1.1, 1.2, 1.3]]  # collinear
    point = [[0.3, 0.3, 0.3]] * 3
    wall = [[-5, -5, 2], [5, -5, 2], [0, 5, 2]]  # one real triangle, behind them
    scene = jaxrt.Scene.build(triangles=[line, point, wall], lights=[[0, 0, 9]])
    o = np.array([[0.1, 0.2, -3.0], [0.35, 0.45, -3.0], [0.3, 0.3, -3.0], [0.6, 0.7, -3.0]])
    target = np.array([line[0], line[1], point[0], [0.6, 0.7, 0.8]])
    for accel in ("none", "kd"):
        got = jaxrt.intersect(jaxrt.build(scene, accel), o, target - o, stats=False)
        np.testing.assert_array_equal(got.prim, 2)  # through to the wall
