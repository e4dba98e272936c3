"""Every tree returns the hits an independent float64 oracle (tests/oracle64.py) finds, and
the float32 brute force agrees (property-based, through jaxrt.intersect).

Ids, t, u and v are checked each on its own against the oracle; a primitive id other than the
oracle's is accepted only at a true tie (two primitives hit at the same t within tolerance:
coincident primitives, shared edges and vertices), where the id's own float64 hit must be the
nearest. Tolerance (tree against brute force; the oracle's is in tests/oracle64.py): t agrees
to 1e-5 * (1 + t) / max(|cos i|, 0.01), where i is the angle between the ray and the surface
normal at the hit: a float32 hit at grazing incidence is ill-conditioned (an error e in the
hit point moves t by about e / |cos i|; seen: a ray at cos i = 0.007 gave t = 1.00004 by brute
force and 1.00002 through the tree, for a true 1.0).
"""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracle64 import check_any_hit, check_closest, window

import jaxrt

N_RAYS = 512  # one ray count for every example: one compile per mode
SETTINGS = settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def t_close(a, b, cos=1.0):
    both_inf = np.isinf(a) & np.isinf(b)
    scale = 1e-5 / np.maximum(np.abs(cos), 0.01)
    with np.errstate(invalid="ignore"):
        return both_inf | (np.abs(a - b) <= scale * (1 + np.minimum(np.abs(a), np.abs(b))))


def incidence(scene, prim, o, d, t):
    """|cos| of the angle between each ray and the surface normal at its hit (1 on a miss)."""
    out = np.ones(len(prim))
    nt = scene.num_triangles
    hit = np.flatnonzero(prim >= 0)
    dn = d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
    p = prim[hit]
    normal = np.zeros((len(hit), 3))
    tri = p < nt
    if tri.any():
        v = scene.tri_vertices[:, :, p[tri]]
        normal[tri] = np.cross((v[1] - v[0]).T, (v[2] - v[0]).T)
    if (~tri).any():
        s = p[~tri] - nt
        normal[~tri] = o[hit][~tri] + t[hit][~tri, None] * d[hit][~tri] - scene.sph_center[:, s].T
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    out[hit] = np.abs(np.sum(normal * dn, axis=1))
    return out


@st.composite
def scenes(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n_tri = draw(st.integers(0, 60))
    n_sph = draw(st.integers(0 if n_tri else 1, 40))
    centres = rng.uniform(-1, 1, (n_tri, 1, 3))
    tris = centres + rng.normal(0, draw(st.sampled_from([0.05, 0.3, 1.0])), (n_tri, 3, 3))
    if n_tri and draw(st.booleans()):  # axis-aligned triangles: one coordinate constant
        axis = rng.integers(0, 3, n_tri)
        tris[np.arange(n_tri), :, axis] = tris[np.arange(n_tri), :1, axis]
    if n_tri >= 8 and draw(st.booleans()):  # a fan of triangles sharing vertices and edges
        ring = rng.uniform(-1, 1, (9, 3))
        k = min(8, n_tri)
        tris[:k, 0] = ring[0]
        tris[:k, 1] = ring[1 : k + 1]
        tris[:k, 2] = np.roll(ring[1:9], -1, axis=0)[:k]
    sph = np.concatenate([rng.uniform(-1, 1, (n_sph, 3)), rng.uniform(0.02, 0.4, (n_sph, 1))], 1)
    if draw(st.booleans()):  # coincident duplicates
        if n_tri:
            tris = np.concatenate([tris, tris[:3]])
        if n_sph:
            sph = np.concatenate([sph, sph[:2]])
    # Snap some coordinates to a coarse grid so primitives share planes with the splits.
    if draw(st.booleans()):
        tris = np.round(tris * 4) / 4
    return jaxrt.Scene.build(triangles=tris, spheres=sph, lights=[[0, 0, 5]])


def make_rays(scene, tree, seed):
    rng = np.random.default_rng(seed)
    n = N_RAYS
    o = rng.uniform(-1.6, 1.6, (n, 3))  # many start inside the scene box
    d = rng.normal(size=(n, 3))
    # Axis-parallel rays.
    k = n // 8
    d[:k] = 0
    d[np.arange(k), rng.integers(0, 3, k)] = rng.choice([-1.0, 1.0], k)
    # Rays aimed at triangle vertices and edge midpoints (shared ones in fans).
    if scene.num_triangles:
        v = scene.tri_vertices
        idx = rng.integers(0, scene.num_triangles, k)
        target = np.where(
            rng.random((k, 1)) < 0.5, v[0][:, idx].T, (v[0][:, idx].T + v[1][:, idx].T) / 2
        )
        d[k : 2 * k] = target - o[k : 2 * k]
    # Rays starting exactly on split planes; half of them parallel to their plane.
    if tree.arrays is not None:
        inner = np.flatnonzero(tree.arrays.axis < 3)
        if inner.size:
            pick = rng.choice(inner, 2 * k)
            axis = tree.arrays.axis[pick]
            rows = np.arange(2 * k, 4 * k)
            # (in the scene's frame: about its centre, in units of its size)
            o[rows, axis] = tree.arrays.split[pick] * tree.scale + tree.origin[axis]
            d[rows[k:], axis[k:]] = 0.0
    # Rays starting inside spheres (the far hit, or a nearer primitive, is the answer).
    if scene.num_spheres:
        idx = rng.integers(0, scene.num_spheres, k)
        inside = rng.normal(size=(k, 3))
        inside *= rng.uniform(0, 0.9, (k, 1)) / np.linalg.norm(inside, axis=1, keepdims=True)
        o[4 * k : 5 * k] = scene.sph_center[:, idx].T + inside * scene.sph_radius[idx, None]
    bad = ~np.any(d != 0, axis=1)
    d[bad] = [0, 0, 1]
    return o, d


@pytest.mark.parametrize(
    ("accel", "width"),
    [("kd", 1), ("kd", 64), ("bsp", 1), ("bsp", 64), ("bvh", 1), ("bvh", 64), ("none", 1)],
)
@SETTINGS
@given(scene=scenes(), seed=st.integers(0, 2**31))
def test_closest_hit_matches_float64_oracle(accel, width, scene, seed):
    """prim, t, u and v each against the float64 oracle: a wrong id is caught on its own
    (an id other than the oracle's only at a true tie, where the tree's own primitive must be
    hit at the nearest t)."""
    tree = jaxrt.build(scene, accel)
    o, d = make_rays(scene, tree, seed)
    got = jaxrt.intersect(tree, o, d, packet_width=width)
    hits, _ = check_closest(scene, o, d, got)
    # The float32 brute force agrees with the tree: the same t within the grazing-angle rule,
    # or both inside the float64 oracle's window of the nearest hits (a ray aimed at a shared
    # vertex may be accepted by one triangle's barycentric slack in one compiled test and not
    # in the other: seen once, tree t 0.99997 against brute force 0.9999998).
    if accel != "none":
        want = jaxrt.intersect(jaxrt.build(scene, "none"), o, d)
        cos = incidence(scene, want.prim, o, d, want.t)
        lo, hi = window(hits)
        inside = lambda t: (t >= lo) & (t <= hi)  # noqa: E731
        close = t_close(got.t, want.t, cos) | (inside(got.t) & inside(want.t))
        assert np.all(close), np.flatnonzero(~close)[:5]


@pytest.mark.parametrize(
    ("accel", "width"), [("kd", 1), ("kd", 64), ("bsp", 1), ("bsp", 64), ("bvh", 1), ("bvh", 64)]
)
@SETTINGS
@given(scene=scenes(), seed=st.integers(0, 2**31), frac=st.floats(0.05, 1.5))
def test_shadow_answers_match_float64_oracle(accel, width, scene, seed, frac):
    tree = jaxrt.build(scene, accel)
    o, d = make_rays(scene, tree, seed)
    t_max = np.full(N_RAYS, frac * 2.0)
    got = jaxrt.intersect(tree, o, d, any_hit=True, t_max=t_max, packet_width=width)
    # A hit is a real hit of the primitive it names, inside the range; a miss only where
    # nothing is surely hit inside the range.
    check_any_hit(scene, o, d, got, t_max=t_max)
    hit = got.prim >= 0
    assert np.all(got.t[hit] < t_max[hit])
    assert np.all(np.isinf(got.t[~hit]))


@st.composite
def rare_kind_scenes(draw):
    """Scenes of many primitives of one kind and at most four of the other, some large."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    many, few = draw(st.integers(24, 60)), draw(st.integers(3, 4))  # 4 outside, padded
    spheres_rare = draw(st.booleans())
    n_tri, n_sph = (many, few) if spheres_rare else (few, many)
    scale = rng.choice([0.1, 1.0, 3.0], n_tri)[:, None, None]
    tris = rng.uniform(-1, 1, (n_tri, 1, 3)) + rng.normal(0, 1, (n_tri, 3, 3)) * scale
    radius = np.where(rng.random((n_sph, 1)) < 0.3, 1.0, rng.uniform(0.02, 0.3, (n_sph, 1)))
    sph = np.concatenate([rng.uniform(-1, 1, (n_sph, 3)), radius], 1)
    return jaxrt.Scene.build(triangles=tris, spheres=sph, lights=[[0, 0, 5]])


@pytest.mark.parametrize(("accel", "width"), [("kd", 1), ("kd", 64), ("bvh", 1)])
@SETTINGS
@given(scene=rare_kind_scenes(), seed=st.integers(0, 2**31), frac=st.floats(0.05, 1.5))
def test_primitives_outside_the_tree_match_float64_oracle(accel, width, scene, seed, frac):
    """The rarer kind's few primitives left out of the tree (tested by every ray first):
    closest and any hits still match the oracle."""
    from jaxrt import accel as accel_module

    saved = accel_module.OUTSIDE_FROM
    accel_module.OUTSIDE_FROM = 16
    try:
        tree = jaxrt.build(scene, accel)
    finally:
        accel_module.OUTSIDE_FROM = saved
    rare = min(scene.num_triangles, scene.num_spheres)
    assert tree.config.outside and np.asarray(tree.tree.outside).size == 4
    assert tree.config.triangles == (scene.num_triangles > rare)
    o, d = make_rays(scene, tree, seed)
    got = jaxrt.intersect(tree, o, d, packet_width=width)
    check_closest(scene, o, d, got)
    t_max = np.full(N_RAYS, frac * 2.0)
    shadow = jaxrt.intersect(tree, o, d, any_hit=True, t_max=t_max, packet_width=width)
    check_any_hit(scene, o, d, shadow, t_max=t_max)
    # Every ray tested the outside primitives besides its tree tests.
    assert np.all(got.stats.tests >= rare)


def test_a_tree_of_one_kind_gathers_only_the_columns_its_test_reads():
    """Triangles only: 9 columns per primitive (the corners), spheres only: 4, both: the full
    rows (the oracle tests above check the hits through them)."""
    rng = np.random.default_rng(3)
    tris = rng.normal(size=(30, 3, 3))
    sph = np.concatenate([rng.normal(size=(30, 3)), np.full((30, 1), 0.2)], 1)
    for kw, columns in (
        (dict(triangles=tris), 9),
        (dict(spheres=sph), 4),
        (dict(triangles=tris, spheres=sph), 0),
    ):
        scene = jaxrt.Scene.build(lights=[[0, 0, 5]], **kw)
        tree = jaxrt.build(scene, "kd")
        assert tree.tree.prim_rows.shape[1] == columns
        o = rng.uniform(-2, 2, (N_RAYS, 3))
        d = rng.normal(size=(N_RAYS, 3))
        check_closest(scene, o, d, jaxrt.intersect(tree, o, d))
        # One kind: the same rows in leaf order too, each with its id's bits last.
        leaf_rows = np.asarray(tree.tree.leaf_rows)
        if len(kw) == 2:
            assert leaf_rows.size == 0
            continue
        refs = tree.arrays.leaf_prims
        assert leaf_rows.shape == (np.asarray(tree.tree.leaf_prims).shape[0], columns + 1)
        np.testing.assert_array_equal(leaf_rows[: refs.size, -1].view(np.int32), refs)
        np.testing.assert_array_equal(
            leaf_rows[: refs.size, :-1], np.asarray(tree.tree.prim_rows)[refs]
        )
        shadow = jaxrt.intersect(tree, o, d, any_hit=True, t_max=np.full(N_RAYS, 2.0))
        check_any_hit(scene, o, d, shadow, t_max=np.full(N_RAYS, 2.0))


def test_a_huge_negative_t_min_is_only_a_range():
    """The loop's "computed once" divisor once read the first ray's t_min: a t_min of -1e30
    made every loop run forever. In a subprocess, so that a regression fails, not hangs."""
    code = (
        "import numpy as np, jaxrt\n"
        "scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])\n"
        "tree = jaxrt.build(scene, 'kd')\n"
        "o, d = np.tile([[0, 0, -5.0]], (8, 1)), np.tile([[0, 0, 1.0]], (8, 1))\n"
        "for w in (1, 8):\n"
        "    print(jaxrt.intersect(tree, o, d, t_min=-1e30, packet_width=w).t.tolist())\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() and all(
        line == str([4.0] * 8) for line in p.stdout.strip().splitlines()
    ), p.stdout


def test_intersect_under_the_public_api_returns_numpy_per_ray():
    scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [0, 0, 3, 1]], lights=[[0, 0, 9]])
    tree = jaxrt.build(scene, "kd")
    out = jaxrt.intersect(tree, [[0, 0, -5], [5, 5, 5]], [[0, 0, 1], [1, 0, 0]])
    assert set(out.stats._fields) == {"interior", "leaves", "tests", "iterations"}
    assert out.t.shape == (2,) and isinstance(out.t, np.ndarray)
    np.testing.assert_allclose(out.t, [4.0, np.inf], rtol=1e-6)
    assert list(out.prim) == [0, -1]
    assert out.stats.tests[0] >= 1
    # Any-hit with a range that stops before the first sphere sees nothing.
    short = jaxrt.intersect(tree, [[0, 0, -5]], [[0, 0, 1]], any_hit=True, t_max=3.5)
    assert short.prim[0] == -1
    # Barycentrics of a triangle hit: the ray through 0.2 v1 + 0.3 v2 + 0.5 v0.
    tri = jaxrt.Scene.build(triangles=[[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], lights=[[0, 0, 9]])
    for accel in ("kd", "none"):
        hit = jaxrt.intersect(jaxrt.build(tri, accel), [[0.2, 0.3, 1.0]], [[0, 0, -1]])
        np.testing.assert_allclose([hit.u[0], hit.v[0], hit.t[0]], [0.2, 0.3, 1.0], rtol=1e-6)


@pytest.mark.parametrize("width", [1, 64])
def test_each_ray_keeps_its_place_and_its_range_whatever_the_count(width):
    """intersect deals packets to the devices in turn and pads the last ones: every ray's
    hit, range and counters come back at its own index, for counts that end mid-packet and
    mid-round (each ray meets the sphere at its own t; every third has a range too short)."""
    scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 9]])
    tree = jaxrt.build(scene, "kd")
    for n in (3, 130):
        r = np.linspace(0.0, 0.95, n)
        a = np.arange(n) * 2.4
        o = np.stack([r * np.cos(a), r * np.sin(a), np.full(n, -5.0)], axis=1)
        d = np.tile([0.0, 0.0, 1.0], (n, 1))
        want = 5.0 - np.sqrt(1.0 - r**2)
        short = np.arange(n) % 3 == 2
        t_max = np.where(short, want - 0.1, np.inf)
        hits = jaxrt.intersect(tree, o, d, t_max=t_max, packet_width=width)
        assert hits.t.shape == hits.prim.shape == hits.stats.tests.shape == (n,)
        np.testing.assert_allclose(hits.t[~short], want[~short], rtol=1e-5)
        assert np.all(np.isinf(hits.t[short])) and np.all(hits.prim[short] == -1)
        assert np.all(hits.prim[~short] == 0) and np.all(hits.stats.tests[~short] >= 1)
        assert hits.steps.shape == (-(-n // width),)


def test_intersect_without_stats_finds_the_same_hits():
    """stats=False compiles the counters out: the same t, prim, u and v, and no counters."""
    scene = jaxrt.scenes.get("balls", size_factor=1)
    rng = np.random.default_rng(5)
    o = rng.uniform(-2, 2, (300, 3))
    d = rng.normal(size=(300, 3))
    for accel in ("kd", "none"):
        tree = jaxrt.build(scene, accel)
        for kw in (dict(), dict(packet_width=64), dict(any_hit=True, t_max=1.5)):
            on = jaxrt.intersect(tree, o, d, **kw)
            off = jaxrt.intersect(tree, o, d, stats=False, **kw)
            assert on.stats is not None and off.stats is None
            assert np.any(on.prim >= 0) and np.array_equal(on.prim, off.prim)
            for f in ("t", "u", "v"):
                np.testing.assert_array_equal(getattr(off, f), getattr(on, f))


def test_intersect_refuses_bad_rays_with_a_scene_error():
    scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 9]])
    tree = jaxrt.build(scene, "kd")
    one, up = [[0, 0, -5]], [[0, 0, 1]]
    with pytest.raises(jaxrt.SceneError, match="differ in shape"):
        jaxrt.intersect(tree, one, [[0, 0, 1], [0, 0, 1]])
    with pytest.raises(jaxrt.SceneError, match="finite"):
        jaxrt.intersect(tree, [[np.nan, 0, -5]], up)
    with pytest.raises(jaxrt.SceneError, match="finite"):  # finite in float64 only
        jaxrt.intersect(tree, one, [[0, 0, 1e39]])
    with pytest.raises(jaxrt.SceneError, match="t_max"):
        jaxrt.intersect(tree, one * 2, up * 2, t_max=[1.0, 2.0, 3.0])
    with pytest.raises(jaxrt.SceneError, match="packet_width"):
        jaxrt.intersect(tree, one, up, packet_width=0)
    # A ray without a direction is no ray; integer arrays are rays like any other.
    assert jaxrt.intersect(tree, one, [[0, 0, 0]]).prim[0] == -1
    # (t to float32 rounding: the rays are traced in units of the scene's size, 2 sqrt 3)
    assert jaxrt.intersect(tree, np.asarray(one), np.asarray(up)).t[0] == pytest.approx(4, 1e-6)


def test_renders_with_none_bsp_and_kd_agree():
    scene = jaxrt.scenes.get("balls", size_factor=1).replace(
        camera=jaxrt.scenes.get("balls", size_factor=1).camera.with_resolution(33, 33)
    )
    results = {a: jaxrt.render(scene, accel=a, stats=True) for a in ("none", "bsp", "kd")}
    images = {a: r.image for a, r in results.items()}
    # Statistics tell the trees from brute force: nodes visited, and fewer tests per ray.
    none, kd = results["none"].stats.primary.totals, results["kd"].stats.primary.totals
    assert none.interior == 0 and kd.interior > 0
    assert kd.tests < none.tests and none.tests == none.rays * 128
    np.testing.assert_allclose(images["bsp"], images["none"], atol=1e-5)
    np.testing.assert_allclose(images["kd"], images["none"], atol=1e-5)
    # Packets or single rays for the secondary rays: the same picture.
    other = jaxrt.render(scene, accel="kd", reflection_packets=True, shadow_packets=False).image
    np.testing.assert_allclose(other, images["none"], atol=1e-5)
    assert images["kd"].std() > 0.01  # a real picture, not a blank


def test_run_time_any_hit_and_counters_off_match_the_specialised_loops():
    """The renderer's one per-ray executable takes closest-hit or any-hit at run time; it must
    answer exactly as the loops specialised for each, and leaving the counters out must not
    change a hit."""
    import functools

    import jax
    import jax.numpy as jnp

    from jaxrt.traverse import Rays, trace, trace_rays

    scene = jaxrt.scenes.get("balls", size_factor=1)
    accel = jaxrt.build(scene, "kd")
    o, d = make_rays(scene, accel, 7)
    # In the accel's frame, where the traversal works (jaxrt.intersect puts them there).
    o, d = (o - accel.origin) / accel.scale, d / accel.scale
    col = lambda a: jnp.asarray(np.asarray(a, np.float32)[:, None])  # noqa: E731
    statics = dict(slots=128, stack=accel.config.stack, triangles=False, spheres=True)
    dynamic = jax.jit(lambda tree, rows, rays, flag: trace_rays(tree, rows, rays, flag, **statics))
    for any_hit, t_max in ((False, np.inf), (True, 1.5)):
        rays = Rays(
            *(col(o[:, k]) for k in range(3)),
            *(col(d[:, k]) for k in range(3)),
            col(np.zeros(len(o))),
            col(np.full(len(o), t_max)),
        )
        args = (accel.tree, accel.prims.rows, rays)
        want = trace(*args, any_hit=any_hit, **statics)
        got = dynamic(*args, jnp.asarray(any_hit))
        bare = jax.jit(functools.partial(trace, any_hit=any_hit, counters=False, **statics))(*args)
        assert bare.stats is None
        for r in (got, bare):
            np.testing.assert_array_equal(r.t, want.t)
            np.testing.assert_array_equal(r.prim, want.prim)
        for a, b in zip(got.stats, want.stats, strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(got.steps, want.steps)
        assert (np.asarray(want.prim) >= 0).any() and (np.asarray(want.prim) < 0).any()
