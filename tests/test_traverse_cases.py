"""Hand-picked traversal cases against the float64 oracle (tests/oracle64.py) and by hand:
rays starting inside spheres, on split planes, parallel to them, through shared vertices and
edges, along edges, with a ``t_min``, and with zero directions.

Every call traces at most 512 rays, so the programs compiled for the property tests in
tests/test_traverse.py (512 rays) are reused.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracle64 import all_hits, check_any_hit, check_closest, closest

import jaxrt
from jaxrt.tree import node_boxes

ACCELS = ["kd", "bsp", "none"]


def tent_and_balls():
    """A folded, watertight mesh (a tent of 4 x 2 quads: a ridge along x at z = 1, eaves at
    y = +-1, z = 0) over a floor quad at z = -0.5, and three spheres (ids after the 18
    triangles)."""
    xs = np.linspace(-1.0, 1.0, 5)
    tris = []
    for x0, x1 in zip(xs[:-1], xs[1:], strict=True):
        for y in (-1.0, 1.0):
            a, b, c, d = [x0, y, 0], [x1, y, 0], [x1, 0, 1], [x0, 0, 1]
            tris += [[a, b, c], [a, c, d]]
    f0, f1, f2, f3 = [-2, -2, -0.5], [2, -2, -0.5], [2, 2, -0.5], [-2, 2, -0.5]
    tris += [[f0, f1, f2], [f0, f2, f3]]
    spheres = [[0.0, 0.0, 2.0, 0.5], [1.5, 1.5, 0.0, 0.25], [-1.5, 0.5, 0.5, 0.3]]
    return jaxrt.Scene.build(triangles=tris, spheres=spheres, lights=[[0, 0, 5]])


# The oracle itself ------------------------------------------------------------------------


def test_oracle_matches_hand_values():
    scene = jaxrt.Scene.build(
        triangles=[[[0, 0, 0], [1, 0, 0], [0, 1, 0]]],
        spheres=[[0, 0, 5, 1]],
        lights=[[0, 0, 9]],
    )
    o = np.array(
        [
            [0.2, 0.3, 1.0],  # inside the triangle: t 1, u 0.2, v 0.3
            [0.5, 0.0, 1.0],  # on the triangle's edge: maybe, not sure
            [0.6, 0.6, 1.0],  # outside the triangle: no hit
            [0.0, 0.0, 1.0],  # up the axis into the sphere: t 3 (direction length 1)
            [0.0, 0.0, 5.5],  # inside the sphere: the far root, t 0.5
            [0.0, 1.0, 2.0],  # tangent to the sphere: maybe, not sure
            [0.0, 0.0, 1.0],  # direction of length 2: t 1.5
        ]
    )
    d = np.array([[0, 0, -1], [0, 0, -1], [0, 0, -1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 2]])
    h = all_hits(scene, o, d)
    ref = closest(h)
    np.testing.assert_allclose(ref.t, [1, 1, np.inf, 3, 0.5, 3, 1.5], rtol=1e-12)
    np.testing.assert_array_equal(ref.prim, [0, 0, -1, 1, 1, 1, 1])
    np.testing.assert_allclose([ref.u[0], ref.v[0]], [0.2, 0.3], rtol=1e-12)
    assert list(np.any(h.sure, axis=(1, 2))) == [True, False, False, True, True, False, True]
    # The range: a hit at t_min may be seen, not must; one past t_max is none.
    h2 = all_hits(scene, o[3:4], d[3:4], t_min=3.0, t_max=5.5)
    np.testing.assert_allclose(h2.t[0, 1], [3, 5])
    assert not h2.sure[0, 1, 0] and h2.sure[0, 1, 1]
    assert np.isinf(all_hits(scene, o[3:4], d[3:4], t_max=2.9).t).all()


def test_oracle_check_rejects_wrong_ids_t_and_barycentrics():
    """check_closest catches each deliberate error of a tracer on its own."""
    scene = tent_and_balls()
    rng = np.random.default_rng(5)
    o = np.column_stack([rng.uniform(-1, 1, (256, 2)), np.full(256, 4.0)])
    d = np.tile([0.0, 0.0, -1.0], (256, 1)) + rng.normal(0, 0.1, (256, 3))
    got = jaxrt.intersect(jaxrt.build(scene, "none"), o, d)
    check_closest(scene, o, d, got)
    n = scene.num_primitives
    hit = got.prim >= 0
    for name, bad in [
        ("wrong primitive id", got._replace(prim=np.where(hit, (got.prim + 1) % n, -1))),
        ("t outside", got._replace(t=np.where(hit, got.t * 1.001, np.inf))),
        ("u differs", got._replace(u=np.where(got.prim < 18, got.u + 0.01, 0.0) * hit)),
        ("missed", got._replace(prim=np.full(256, -1), t=np.full(256, np.inf))),
    ]:
        with pytest.raises(AssertionError, match=name):
            check_closest(scene, o, d, bad)


# Rays starting inside spheres -----------------------------------------------------------


@pytest.mark.parametrize("accel", ACCELS)
def test_rays_starting_inside_spheres_find_the_far_side(accel):
    # A: r 1 at the origin; B: r 0.5 nested in A; C: r 0.5 at x 1.2 overlapping A; a floor.
    scene = jaxrt.Scene.build(
        triangles=[[[-3, -3, -2], [3, -3, -2], [0, 3, -2]]],
        spheres=[[0, 0, 0, 1], [0, 0, 0, 0.5], [1.2, 0, 0, 0.5]],
        lights=[[0, 0, 9]],
    )
    tree = jaxrt.build(scene, accel)
    o = [[0, 0, 0.8], [0, 0, 0.8], [1.2, 0, 0], [1.2, 0, 0], [0, 0, 0], [0, 0, -0.7]]
    d = [[0, 0, 1], [0, 0, -1], [-1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -1]]
    got = jaxrt.intersect(tree, o, d)
    # Inside A above B: up leaves A at 0.2; down meets B's top at 0.3. From C's centre: left
    # meets A's surface at x = 1 first (0.2), right leaves C (0.5). From the common centre:
    # B's far side (0.5). Inside A below B: leaves A at 0.3 (z = -1).
    np.testing.assert_allclose(got.t, [0.2, 0.3, 0.2, 0.5, 0.5, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(got.prim, [1, 2, 1, 3, 2, 1])
    # Many random rays from inside every sphere, against the oracle.
    rng = np.random.default_rng(1)
    k = 512
    which = rng.integers(0, 3, k)
    c, r = scene.sph_center[:, which].T, scene.sph_radius[which]
    off = rng.normal(size=(k, 3))
    off *= (rng.uniform(0, 0.95, k) * r / np.linalg.norm(off, axis=1))[:, None]
    o, d = c + off, rng.normal(size=(k, 3))
    d[:64] = -off[:64]  # through the centre
    got = jaxrt.intersect(tree, o, d)
    h, _ = check_closest(scene, o, d, got)
    assert np.all(got.prim >= 0)  # a ray from inside a sphere always leaves it


# Split planes ---------------------------------------------------------------------------


def planes_scene(snap: bool):
    rng = np.random.default_rng(11)
    centres = rng.uniform(-1, 1, (40, 1, 3))
    tris = centres + rng.normal(0, 0.3, (40, 3, 3))
    axis = rng.integers(0, 3, 40)
    tris[np.arange(40), :, axis] = tris[np.arange(40), :1, axis]  # axis-aligned triangles
    if snap:  # on a grid: triangles lie in split planes, and share edges and vertices
        tris = np.round(tris * 4) / 4
    sph = np.concatenate([rng.uniform(-1, 1, (15, 3)), rng.uniform(0.05, 0.4, (15, 1))], 1)
    return jaxrt.Scene.build(triangles=tris, spheres=sph, lights=[[0, 0, 5]])


@pytest.mark.parametrize("snap", [False, True])
@pytest.mark.parametrize("accel", ["kd", "bsp"])
def test_rays_starting_on_split_planes_and_parallel_to_them(accel, snap):
    scene = planes_scene(snap)
    tree = jaxrt.build(scene, accel)
    arrays = tree.arrays
    inner = np.flatnonzero(arrays.axis < 3)
    assert inner.size >= 5
    rng = np.random.default_rng(3)
    k = 512
    node = rng.choice(inner, k)
    axis = arrays.axis[node].astype(int)
    # The tree's coordinates are in the scene's frame (about its centre, in units of its
    # size); the rays are the scene's.
    boxes = node_boxes(arrays)[node] * tree.scale + np.tile(tree.origin, 2)
    # Origins on the node's plane, inside its cell (a few also outside the scene box).
    o = rng.uniform(boxes[:, :3], boxes[:, 3:])
    o[:32] = rng.uniform(-2, 2, (32, 3))
    o[np.arange(k), axis] = arrays.split[node] * tree.scale + tree.origin[axis]
    d = rng.normal(size=(k, 3))
    third = k // 3
    d[np.arange(third), axis[:third]] = 0.0  # parallel to the plane
    perp = np.arange(third, 2 * third)  # perpendicular to it, both ways
    d[perp] = 0.0
    d[perp, axis[perp]] = rng.choice([-1.0, 1.0], third)
    for width in (1, 64):
        got = jaxrt.intersect(tree, o, d, packet_width=width)
        check_closest(scene, o, d, got)
    # Shadow rays from the planes up to a point short of the nearest hit miss, and to a point
    # past it hit.
    near = closest(all_hits(scene, o, d))
    t_max = np.where(np.isfinite(near.t), near.t * rng.choice([0.5, 1.5], k), 3.0)
    for width in (1, 64):
        got = jaxrt.intersect(tree, o, d, any_hit=True, t_max=t_max, packet_width=width)
        check_any_hit(scene, o, d, got, t_max=t_max)


# Shared vertices, edges, rays along edges -----------------------------------------------


@pytest.mark.parametrize("accel", ACCELS)
def test_rays_through_shared_vertices_and_edges_hit_the_mesh(accel):
    scene = tent_and_balls()
    tree = jaxrt.build(scene, accel)
    v = scene.tri_vertices[:, :, :16].transpose(2, 0, 1)  # the tent
    rng = np.random.default_rng(7)
    k = 512
    tri = rng.integers(0, 16, 4 * k)
    corner = rng.integers(0, 3, 4 * k)
    a, b = v[tri, corner], v[tri, (corner + 1) % 3]
    f = np.where(rng.random(4 * k) < 0.5, rng.choice([0.0, 0.5], 4 * k), rng.random(4 * k))
    target = a + f[:, None] * (b - a)  # vertices, edge midpoints, other edge points
    # Only the shared ones (not on the tent's open ends and eaves).
    target = target[(np.abs(target[:, 0]) < 1) & (np.abs(target[:, 1]) < 1)][:k]
    assert len(target) == k
    # From anywhere above or beside the tent: where the ray crosses the roof at the target,
    # it must hit something no farther than
    # the target (t = 1), not fall through to the floor: the watertight test's promise. Where
    # the target is on a fold that the ray only touches (the ridge seen from one side, with the
    # far slope turned away), the float32 ray may pass above it, as geometry allows.
    o = target + rng.normal(size=(k, 3)) * [2, 2, 1] + [0, 0, 2.5]
    d = target - o
    crossing = crosses_roof(target, d, 1e-3)
    assert crossing.sum() > 300
    for width in (1, 64):
        got = jaxrt.intersect(tree, o, d, packet_width=width)
        check_closest(scene, o, d, got)
        late = crossing & ~(got.t <= 1 + 1e-5)
        assert not late.any(), np.flatnonzero(late)
    # Rays along the ridge and the eaves, and along the floor's diagonal edge, lie in their
    # triangles' planes: no triangle there is hit (det = 0) and the rays go on to whatever
    # is beyond (the balls, or nothing).
    o = np.array([[-3, 0, 1], [3, 0, 1], [-3, 1, 0], [-3, -1, 0], [-3, -3, -0.5], [3, 3, -0.5]])
    d = np.array([[1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0], [-1, -1, 0]])
    got = jaxrt.intersect(tree, o, d)
    check_closest(scene, o, d, got)
    np.testing.assert_array_equal(got.prim, -1)


def incidence_at(tris, points, d):
    """The smallest |cos| between each ray and the planes of the triangles it meets at its
    point (those whose plane holds it)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    on = np.abs(np.einsum("tk,ntk->nt", n, points[:, None] - tris[None, :, 0])) < 1e-9
    return np.min(np.where(on, np.abs(dn @ n.T), np.inf), axis=1)


def crosses_roof(points, d, margin):
    """Whether each ray crosses the tent's roof (height 1 - |y|) at its point: just before
    the point it is on one side of the roof and just after on the other, by ``margin`` times
    the step (a ray through the ridge from one side, with the far slope turned away, only
    touches the roof)."""
    step = 1e-3 / np.linalg.norm(d, axis=1, keepdims=True)
    before, after = points - step * d, points + step * d

    def above(p):
        return p[:, 2] - (1 - np.abs(p[:, 1]))

    scale = margin * 1e-3
    return ((above(before) > scale) & (above(after) < -scale)) | (
        (above(before) < -scale) & (above(after) > scale)
    )


@pytest.mark.parametrize("accel", ["kd", "none"])
def test_grazing_rays_through_vertices_match_the_oracle(accel):
    """Rays at 1e-6 to 0.1 of the surface through a vertex or an edge midpoint: float32 t is
    ill-conditioned there (the oracle's tolerance grows as 1 / cos), ids and t still agree."""
    scene = tent_and_balls()
    tree = jaxrt.build(scene, accel)
    v = scene.tri_vertices[:, :, :16].transpose(2, 0, 1)
    rng = np.random.default_rng(9)
    k = 512
    tri = rng.integers(0, 16, k)
    target = np.where(rng.random((k, 1)) < 0.5, v[tri, 0], (v[tri, 0] + v[tri, 1]) / 2)
    n = np.cross(v[tri, 1] - v[tri, 0], v[tri, 2] - v[tri, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    along = rng.normal(size=(k, 3))
    along -= np.sum(along * n, axis=1, keepdims=True) * n
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    cos = 10 ** rng.uniform(-6, -1, (k, 1)) * rng.choice([-1, 1], (k, 1))
    d = along * np.sqrt(1 - cos**2) + cos * n
    o = target - d * rng.uniform(0.3, 3, (k, 1))
    got = jaxrt.intersect(tree, o, target - o)
    check_closest(scene, o, target - o, got)


# Found by test_rays_through_shared_vertices_and_edges_hit_the_mesh: float32 rays through the
# tent's shared edges, at 11 and 5 degrees to the surface, passed between the two triangles
# (both barycentric tests failed by more than the slack of the test before the watertight one)
# and hit the floor, or nothing. The first crosses the roof there; the second comes over the
# ridge from one side, less steep than the far slope, and only touches the roof: a miss there
# is geometry's, and it is checked against brute force only.
LEAKS = [
    ([-2.4452503, -1.5660942, 4.0757217], [2.983043, 2.4905088, -4.0001364]),
    ([-3.3816113, 2.8974645, 3.2301545], [3.4333644, -2.8974645, -2.2301545]),
]


@pytest.mark.parametrize("accel", ["kd", "none"])
def test_grazing_rays_through_shared_edges_hit_the_mesh(accel):
    scene = tent_and_balls()
    o = np.array([r[0] for r in LEAKS], np.float32).astype(np.float64)
    d = np.array([r[1] for r in LEAKS], np.float32).astype(np.float64)
    np.testing.assert_array_equal(crosses_roof(o + d, d, 1e-3), [True, False])
    got = jaxrt.intersect(jaxrt.build(scene, accel), o, d)
    check_closest(scene, o, d, got)
    assert got.t[0] <= 1 + 1e-5, (got.t, got.prim)  # t 1.14 (the floor) before


# t_min ----------------------------------------------------------------------------------


@pytest.mark.parametrize("accel", ACCELS)
def test_t_min_beyond_a_hit_returns_the_next_one(accel):
    # Triangle 0 in the plane x = 6; spheres 1 (centre x = 0) and 2 (x = 3), radius 1.
    scene = jaxrt.Scene.build(
        triangles=[[[6, -2, -2], [6, 2, -2], [6, 0, 3]]],
        spheres=[[0, 0, 0, 1], [3, 0, 0, 1]],
        lights=[[0, 0, 9]],
    )
    tree = jaxrt.build(scene, accel)
    t_min = np.array([0, 4.5, 6.5, 8.5, 10.5, 11.5, -1.0])
    n = len(t_min)
    o, d = np.tile([-5.0, 0, 0], (n, 1)), np.tile([1.0, 0, 0], (n, 1))
    got = jaxrt.intersect(tree, o, d, t_min=t_min)
    np.testing.assert_allclose(got.t, [4, 6, 7, 9, 11, np.inf, 4], rtol=1e-6)
    np.testing.assert_array_equal(got.prim, [1, 1, 2, 2, 0, -1, 1])
    # Any hit inside a window (t_min, t_max): the gap between the spheres holds none.
    lo, hi = np.array([6.2, 6.2, 0.0, 4.5]), np.array([6.8, 7.5, 3.9, 5.9])
    got = jaxrt.intersect(tree, o[:4], d[:4], any_hit=True, t_min=lo, t_max=hi)
    np.testing.assert_array_equal(got.prim, [-1, 2, -1, -1])
    # Random rays with random t_min against the oracle.
    rng = np.random.default_rng(2)
    o = rng.uniform(-6, 8, (512, 3)) * [1, 0.3, 0.3]
    d = rng.normal(size=(512, 3))
    t_min = rng.uniform(0, 6, 512)
    got = jaxrt.intersect(tree, o, d, t_min=t_min)
    check_closest(scene, o, d, got, t_min=t_min)
    assert np.all(got.t[got.prim >= 0] > t_min[got.prim >= 0])


# Zero directions ------------------------------------------------------------------------


@pytest.mark.parametrize("accel", ACCELS)
def test_zero_direction_rays_miss(accel):
    scene = tent_and_balls()
    tree = jaxrt.build(scene, accel)
    rng = np.random.default_rng(4)
    o = rng.uniform(-2, 2, (512, 3))
    o[:8] = scene.sph_center[:, 0]  # inside a sphere
    o[8:16] = [0.25, 0.5, 0.5]  # on the tent
    d = rng.normal(size=(512, 3))
    zero = np.zeros(512, bool)
    zero[::3] = True
    zero[:16] = True
    d[zero] = 0.0
    for width in (1, 64):
        got = jaxrt.intersect(tree, o, d, packet_width=width)
        np.testing.assert_array_equal(got.prim[zero], -1)
        assert np.all(np.isinf(got.t[zero]))
        assert np.all(got.u[zero] == 0) and np.all(got.v[zero] == 0)
        check_closest(scene, o, d, got)  # and the other rays are untouched
        shadow = jaxrt.intersect(tree, o, d, any_hit=True, t_max=10.0, packet_width=width)
        np.testing.assert_array_equal(shadow.prim[zero], -1)
        check_any_hit(scene, o, d, shadow, t_max=10.0)


def test_a_ray_meeting_a_split_where_it_enters_a_node_goes_to_the_side_it_comes_from():
    """Rays one by one walk down a node to the child they are in where they enter it: a ray
    that meets the split plane within a few ulps of that point goes to the child it comes
    from (it then leaves that child by the split face: a step more, never a skipped cell);
    one that met the plane clearly before goes to the far child; a ray parallel to the plane
    goes by its origin's side."""
    import jax.numpy as jnp

    from jaxrt.traverse import _side_points, _treelet
    from jaxrt.tree import LEAF, pack_nodes

    # Split x = 1; children 5 and 6, leaves (rows 1-6 are leaves: one level down only).
    rows = pack_nodes([0] + [LEAF] * 6, [1.0] + [0.0] * 6, [5] + [0] * 6, [0] * 7)
    row = jnp.asarray(rows[:1])
    one = np.float32(1.0)
    near = [np.nextafter(one, np.float32(0)), one, np.nextafter(one, np.float32(2))]

    def child(o, d, t):
        o = [jnp.asarray([c], jnp.float32) for c in o]
        d = [jnp.asarray([c], jnp.float32) for c in d]
        node, levels = _treelet(row, jnp.zeros(1, jnp.int32), _side_points(o, d, np.float32(t)))
        assert int(levels[0]) == 1
        return int(node[0])

    # Moving up x from x = 0, the ray meets the plane at t = 1 (left to right).
    for t in near:
        assert child([0, 0, 0], [1, 0.3, 0], t) == 5
    assert child([0, 0, 0], [1, 0.3, 0], 0.5) == 5
    assert child([0, 0, 0], [1, 0.3, 0], 1.01) == 6
    # Moving down x from x = 2: right to left.
    for t in near:
        assert child([2, 0, 0], [-1, 0.3, 0], t) == 6
    assert child([2, 0, 0], [-1, 0.3, 0], 1.01) == 5
    # Parallel to the plane: the origin's side (on the plane: the left child).
    assert child([1, 0, 0], [0, 1, 0], 3.0) == 5
    assert child([1.001, 0, 0], [0, 1, 0], 3.0) == 6
    assert child([0.999, 0, 0], [0, 1, 0], 3.0) == 5


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_one_row_takes_a_point_down_three_levels_as_node_by_node(seed):
    """An interior node's packed row holds the heads of its children and grandchildren: one
    gather takes a ray down up to three levels (:func:`jaxrt.traverse._treelet`), to the
    node a walk of one level at a time reaches (random trees of up to five levels, random
    points; a leaf's row goes nowhere)."""
    import jax.numpy as jnp

    from jaxrt.traverse import _side_points, _treelet
    from jaxrt.tree import LEAF, pack_nodes

    rng = np.random.default_rng(seed)
    # A random tree breadth first: each node interior with probability 0.7 down to depth 4.
    axis, split, child, depth = [], [], [], [0]
    i = 0
    while i < len(depth):
        inner = depth[i] < 4 and rng.random() < 0.7
        axis.append(int(rng.integers(3)) if inner else LEAF)
        split.append(float(rng.uniform(-1, 1)) if inner else 0.0)
        child.append(len(depth) if inner else 0)
        if inner:
            depth += [depth[i] + 1] * 2
        i += 1
    n = len(axis)
    rows = jnp.asarray(pack_nodes(axis, split, child, [0] * n))
    points = rng.uniform(-1, 1, (64, 3)).astype(np.float32)
    start = rng.integers(n, size=64).astype(np.int32)
    o = [jnp.asarray(points[:, k]) for k in range(3)]
    d = [jnp.zeros(64, jnp.float32)] * 3  # (parallel to every plane: by the point's side)
    q = _side_points(o, d, jnp.zeros(64, jnp.float32))
    got, levels = _treelet(rows[start], jnp.asarray(start), q)
    for k in range(64):
        node, walked = int(start[k]), 0
        while walked < 3 and axis[node] != LEAF:
            node = child[node] + int(points[k, axis[node]] > np.float32(split[node]))
            walked += 1
        assert (int(got[k]), int(levels[k])) == (node, walked)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 5000), st.floats(0.0, 1.0), st.integers(0, 2**31))
def test_prefix_count_counts_the_set_flags_up_to_each_entry(n, share, seed):
    """The loop's queue and refills place rays by this count (blocks of 16, then the blocks'
    totals, recursively): every entry's count, under jit, whatever the length."""
    import jax

    from jaxrt.traverse import prefix_count

    flags = np.random.default_rng(seed).random(n) < share
    got = np.asarray(jax.jit(prefix_count)(flags))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, np.cumsum(flags))
