"""The built-in scenes: counts, SPD regression values, geometry, registry and NFF round trips."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrt import scenes
from jaxrt.errors import SceneError
from jaxrt.scenes._balls import canonical_directions, sphereflake_count
from jaxrt.scenes._tree import TRIANGLES_PER_BRANCH, branch_count

# --- balls ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sf", [0, 1, 2, 3])
def test_balls_counts(sf):
    scene = scenes.balls(sf)
    assert scene.num_spheres == (9 ** (sf + 1) - 1) // 8 == sphereflake_count(sf)
    assert scene.num_triangles == 2
    assert scene.num_lights == 3


def test_balls_full_size():
    scene = scenes.balls(6)
    assert scene.num_spheres == 597871
    assert (scene.num_triangles, scene.num_lights) == (2, 3)
    assert np.isclose(scene.sph_radius.min(), 0.5 / 3**6)
    lo = (scene.sph_center - scene.sph_radius).min(axis=1)
    hi = (scene.sph_center + scene.sph_radius).max(axis=1)
    np.testing.assert_allclose(lo, [-0.942, -0.942, -0.5], atol=1e-3)
    np.testing.assert_allclose(hi, [0.955, 0.955, 0.8348], atol=1e-3)


def test_canonical_directions_match_spec():
    expected = np.array(
        [
            [0.408248, 0.408248, 0.816497],
            [0.965926, 0.258819, 0],
            [0.258819, 0.965926, 0],
            [-0.557678, 0.149429, 0.816497],
            [-0.707107, 0.707107, 0],
            [-0.965926, -0.258819, 0],
            [0.149429, -0.557678, 0.816497],
            [-0.258819, -0.965926, 0],
            [0.707107, -0.707107, 0],
        ]
    )
    np.testing.assert_allclose(canonical_directions(), expected, atol=1e-6)


def test_sphereflake_spd_sample_values():
    s1 = scenes.sphereflake_spheres(1)
    np.testing.assert_allclose(s1[0], [0, 0, 0, 0.5], atol=1e-5)
    np.testing.assert_allclose(s1[1], [0.272166, 0.272166, 0.544331, 0.166667], atol=1e-5)
    np.testing.assert_allclose(s1[2], [0.643951, 0.172546, 1.11022e-16, 0.166667], atol=1e-5)
    s2 = scenes.sphereflake_spheres(2)
    np.testing.assert_allclose(s2[1], [0.272166, 0.272166, 0.544331, 0.166667], atol=1e-5)
    np.testing.assert_allclose(s2[2], [0.420314, 0.420314, 0.618405, 0.0555556], atol=1e-5)
    # In pre-order the root's second child follows the first child's 9 children.
    np.testing.assert_allclose(s2[11], [0.643951, 0.172546, 1.11022e-16, 0.166667], atol=1e-5)


def test_sphereflake_is_preorder_of_smaller_flakes():
    # The spheres of depth <= 2 of a SF-3 flake, in order, are the SF-2 flake.
    s2, s3 = scenes.sphereflake_spheres(2), scenes.sphereflake_spheres(3)
    keep = s3[:, 3] > 0.5 / 27 * 1.5
    np.testing.assert_allclose(s3[keep], s2, atol=1e-12)


def _preorder_parents(sf: int) -> np.ndarray:
    """Parent index of every sphere of a pre-order 9-ary tree of depth sf (-1 for the root)."""
    parent = np.full(sphereflake_count(sf), -1)

    def walk(i, d, p):
        parent[i] = p
        nxt = i + 1
        for _ in range(9 if d > 0 else 0):
            walk(nxt, d - 1, i)
            nxt += sphereflake_count(d - 1)

    walk(0, sf, -1)
    return parent


@pytest.mark.parametrize("sf", [1, 2, 3])
def test_sphereflake_children_touch_parent(sf):
    s = scenes.sphereflake_spheres(sf)
    parent = _preorder_parents(sf)
    child = np.arange(1, s.shape[0])
    p = parent[child]
    np.testing.assert_allclose(s[child, 3], s[p, 3] / 3, rtol=1e-12)
    dist = np.linalg.norm(s[child, :3] - s[p, :3], axis=1)
    np.testing.assert_allclose(dist, s[p, 3] + s[child, 3], rtol=1e-9)


def test_balls_scene_setup():
    scene = scenes.balls(1)
    np.testing.assert_allclose(scene.tri_vertices[:, 2, :], -0.5)
    np.testing.assert_allclose(scene.tri_normals[:, 2, :], 1.0)  # floor faces +Z
    np.testing.assert_allclose(scene.light_position.T, [[4, 3, 2], [1, -4, 4], [-3, 1, 5]])
    np.testing.assert_allclose(scene.light_color, np.sqrt(3) / 6)
    np.testing.assert_allclose(scene.background, [0.078, 0.361, 0.753])
    assert (scene.camera.width, scene.camera.height) == (512, 512)
    np.testing.assert_allclose(scene.camera.eye, [2.1, 1.3, 1.7])
    m = scene.materials
    assert m.ks[scene.sph_material[0]] == 0.5 and m.ks[scene.tri_material[0]] == 0.0


# --- tree ----------------------------------------------------------------------------------


@pytest.mark.parametrize("sf", [1, 2, 3])
def test_tree_counts(sf):
    k = 2 ** (sf + 1) - 1
    assert branch_count(sf) == k
    b = scenes.tree_branches(sf)
    assert all(v.shape[0] == k for v in b.values())
    scene = scenes.tree(sf)
    assert scene.num_triangles == 44 * k + 2 and scene.num_spheres == 0 and scene.num_lights == 7
    flat = scenes.tree(sf, tessellate=False)
    assert flat.num_triangles == 24 * k + 2 and flat.num_spheres == k


def test_tree_full_size():
    scene = scenes.tree(11)
    assert (scene.num_triangles, scene.num_spheres, scene.num_lights) == (180182, 0, 7)
    b = scenes.tree_branches(11)
    lo = (b["apex"] - b["apex_radius"][:, None]).min(axis=0)
    hi = (b["apex"] + b["apex_radius"][:, None]).max(axis=0)
    np.testing.assert_allclose(lo, [-1.39, -0.89, 0.90], atol=0.006)
    np.testing.assert_allclose(hi, [1.36, 1.16, 3.14], atol=0.006)


def test_tree_spd_sample_values():
    b = scenes.tree_branches(11)
    np.testing.assert_allclose(b["base"][0], [0, 0, 0], atol=1e-5)
    np.testing.assert_allclose(b["base_radius"][0], 0.15, atol=1e-5)
    np.testing.assert_allclose(b["apex"][0], [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(b["apex_radius"][0], 0.1005, atol=1e-5)
    # The second cone: c 0 0 1 0.1005 0.417812 -2.55836e-17 1.49793 0.067335
    np.testing.assert_allclose(b["base"][1], [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(b["base_radius"][1], 0.1005, atol=1e-5)
    np.testing.assert_allclose(b["apex"][1], [0.417812, -2.55836e-17, 1.49793], atol=1e-5)
    np.testing.assert_allclose(b["apex_radius"][1], 0.067335, atol=1e-5)
    # Spheres sit on the apexes: in the untessellated scene, sphere k is at apex k.
    flat = scenes.tree(2, tessellate=False)
    np.testing.assert_allclose(flat.sph_center[:, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(flat.sph_radius[0], 0.1005, atol=1e-12)


def test_tree_branches_connect_in_preorder():
    b = scenes.tree_branches(3)
    # Child 0 of branch 0 is branch 1 and starts at its apex; child 1 follows child 0's subtree.
    np.testing.assert_allclose(b["base"][1], b["apex"][0])
    np.testing.assert_allclose(b["base"][1 + branch_count(2)], b["apex"][0])
    # Every base is some earlier branch's apex.
    for k in range(1, len(b["base"])):
        assert np.min(np.linalg.norm(b["apex"][:k] - b["base"][k], axis=1)) < 1e-12


def test_tree_tessellation_on_surfaces():
    sf = 3
    b = scenes.tree_branches(sf)
    scene = scenes.tree(sf)
    k = b["base"].shape[0]
    v = scene.tri_vertices[:, :, 2:].transpose(2, 0, 1).reshape(k, TRIANGLES_PER_BRANCH, 3, 3)
    cone, sph = v[:, :24], v[:, 24:]
    base, apex = b["base"][:, None, None], b["apex"][:, None, None]
    axis = apex - base
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = axis / length
    s = ((cone - base) * axis).sum(-1) / length[..., 0]
    radial = np.linalg.norm(cone - base - s[..., None] * length * axis, axis=-1)
    rb, ra = b["base_radius"][:, None, None], b["apex_radius"][:, None, None]
    assert np.all((np.abs(s) < 1e-9) | (np.abs(s - 1) < 1e-9))
    np.testing.assert_allclose(radial, rb + s * (ra - rb), atol=1e-9)
    dist = np.linalg.norm(sph - apex, axis=-1)
    np.testing.assert_allclose(dist, np.broadcast_to(ra, dist.shape), atol=1e-9)
    assert scene.tri_smooth[2:].all() and not scene.tri_smooth[:2].any()
    np.testing.assert_allclose(np.linalg.norm(scene.tri_normals, axis=1), 1.0, atol=1e-9)


def test_tree_scene_setup():
    scene = scenes.tree(1)
    np.testing.assert_allclose(scene.tri_vertices[:, :, :2].transpose(2, 0, 1)[..., 2], 0.0)
    assert scene.materials.ks.max() == 0.0
    np.testing.assert_allclose(scene.light_color, np.sqrt(7) / 14)
    np.testing.assert_allclose(scene.camera.eye, [4.5, 0.4, 2.0])
    np.testing.assert_allclose(scene.camera.at, [0.0, 0.0, 1.5])


# --- ships ---------------------------------------------------------------------------------


def test_ships_counts_and_materials():
    scene = scenes.ships()
    assert (scene.num_triangles, scene.num_spheres, scene.num_lights) == (1004, 13, 2)
    assert (scene.materials.ks > 0).sum() >= 3
    assert np.any(scene.materials.ks[scene.sph_material] > 0.5)  # mirror spheres
    assert (scene.camera.width, scene.camera.height) == (1024, 1024)
    assert 0.8 <= scene.light_color.sum(axis=1).mean() <= 1.2
    assert np.all(np.isfinite(scene.tri_normals))
    # No degenerate triangles.
    v = scene.tri_vertices
    area = np.linalg.norm(np.cross((v[1] - v[0]).T, (v[2] - v[0]).T), axis=1)
    assert area.min() > 1e-6


def test_ships_is_deterministic():
    a, b = scenes.ships(), scenes.ships()
    np.testing.assert_array_equal(a.tri_vertices, b.tri_vertices)
    np.testing.assert_array_equal(a.sph_center, b.sph_center)


def test_ships_in_view():
    scene = scenes.ships()
    cam = scene.camera
    f = cam.at - cam.eye
    f /= np.linalg.norm(f)
    # Everything but the sea lies in front of the camera, within the field of view.
    pts = np.concatenate(
        [scene.tri_vertices[:, :, 2:].transpose(0, 2, 1).reshape(-1, 3), scene.sph_center.T]
    )
    d = pts - cam.eye
    depth = d @ f
    assert depth.min() > 0
    cos = depth / np.linalg.norm(d, axis=1)
    assert np.degrees(np.arccos(cos.min())) < cam.fov / 2 * np.sqrt(2)


# --- registry and table --------------------------------------------------------------------


def test_registry_names_and_get():
    assert set(scenes.names()) == {"ships", "tree", "balls", "glass", "default"}
    assert scenes.get("balls", size_factor=1).num_spheres == 10
    assert scenes.get("tree", size_factor=1).num_triangles == 3 * 44 + 2
    assert scenes.get("ships").num_spheres == 13
    glass = scenes.get("glass")
    assert glass.num_spheres == 14 and glass.num_triangles == 1004
    assert glass.materials.transmittance[glass.sph_material[-1]] == 0.9
    d = scenes.get("default")
    assert d.name == "default" and d.num_spheres == 91 and d.num_triangles == 2
    assert (d.camera.width, d.camera.height) == (256, 256)


@pytest.mark.parametrize(
    "name,kwargs",
    [
        ("nope", {}),
        ("ships", {"size_factor": 1}),
        ("default", {"size_factor": 2}),
        ("balls", {"size_factor": -1}),
        ("balls", {"size_factor": 100}),
        ("tree", {"size_factor": 1000}),
        ("tree", {"size_factor": 2.5}),
        ("balls", {"size_factor": True}),
    ],
)
def test_registry_errors(name, kwargs):
    with pytest.raises(SceneError) as info:
        scenes.get(name, **kwargs)
    if name == "nope":
        for known in scenes.names():
            assert known in str(info.value)


def test_generators_reject_bad_size_factors():
    with pytest.raises(SceneError):
        scenes.balls(-1)
    with pytest.raises(SceneError):
        scenes.tree(99)


def test_paper_resolution():
    for name in ("ships", "tree", "balls"):
        assert scenes.paper_resolution(name) == (1024, 1024)
    with pytest.raises(SceneError):
        scenes.paper_resolution("nope")


def test_table1():
    rows = scenes.table1()
    assert [r["scene"] for r in rows] == ["ships", "tree", "balls"]
    got = {r["scene"]: (r["triangles"], r["spheres"], r["lights"]) for r in rows}
    assert got == {"ships": (1004, 13, 2), "tree": (180182, 0, 7), "balls": (2, 597871, 3)}
    assert all(r["match"] for r in rows)
    text = scenes.format_table1(rows)
    assert text.count("\n") == 4 and "597871" in text and "180182" in text


# --- NFF round trip ------------------------------------------------------------------------


def _resolved_materials(scene, kind):
    ids = scene.tri_material if kind == "tri" else scene.sph_material
    m = scene.materials
    return np.concatenate(
        [
            m.color[:, ids],
            m.kd[None, ids],
            m.ks[None, ids],
            m.shine[None, ids],
            m.transmittance[None, ids],
            m.ior[None, ids],
        ]
    )


@pytest.mark.parametrize(
    "make",
    [scenes.ships, lambda: scenes.balls(2), lambda: scenes.tree(1)],
    ids=["ships", "balls2", "tree1"],
)
def test_nff_round_trip(make, tmp_path):
    io = pytest.importorskip("jaxrt.io")
    scene = make()
    path = tmp_path / f"{scene.name}.nff"
    io.save_nff(scene, path)
    back = io.load_nff(path)
    assert (back.num_triangles, back.num_spheres, back.num_lights) == (
        scene.num_triangles,
        scene.num_spheres,
        scene.num_lights,
    )
    for field in (
        "tri_vertices",
        "tri_normals",
        "sph_center",
        "sph_radius",
        "light_position",
        "light_color",
        "background",
    ):
        np.testing.assert_allclose(
            getattr(back, field), getattr(scene, field), rtol=1e-12, atol=1e-12, err_msg=field
        )
    np.testing.assert_array_equal(back.tri_smooth, scene.tri_smooth)
    for kind in ("tri", "sph"):
        np.testing.assert_allclose(
            _resolved_materials(back, kind), _resolved_materials(scene, kind)
        )
    for field in ("eye", "at", "up", "fov", "width", "height", "hither"):
        np.testing.assert_allclose(getattr(back.camera, field), getattr(scene.camera, field))
