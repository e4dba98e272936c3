"""No ray slips through a closed mesh: rays aimed at vertices and at float32 points of edges
(jaxrt.testing.edge_rays), from inside, from outside and grazing, through every accelerator,
closest hit and any hit, one by one and in packets. The benchmark (benchmarks.watertight)
runs about 10^6 such rays; this is a sample of a few thousand per mesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxrt
from jaxrt.testing import CASES, LEAK_TOLERANCE, edge_rays, leaks

MODES = [("kd", 1), ("kd", 64), ("bsp", 1), ("bsp", 64), ("none", None)]


def torus_core(p):
    """The nearest points of the torus's core circle (radius 1): inside its tube."""
    radial = p[:, :2] / np.linalg.norm(p[:, :2], axis=1, keepdims=True)
    return np.concatenate([radial, np.zeros((len(p), 1))], axis=1)


def file_mesh(tmp_path):
    """A noisy icosphere written to an OBJ file and loaded back with jaxrt.load."""
    ico = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(3)
    v = ico.vertices * (1 + 0.05 * rng.standard_normal((len(ico.vertices), 1)))
    path = tmp_path / "noisy.obj"
    trimesh.Trimesh(v, ico.faces, process=False).export(path)
    tri = np.asarray(jaxrt.load(path).tri_vertices).transpose(2, 0, 1)
    return trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3))


MESHES = {
    "icosphere": lambda tmp: (trimesh.creation.icosphere(2), None),
    "cube": lambda tmp: (trimesh.creation.box().subdivide().subdivide(), None),
    # The cone's side is a fan of 64 thin triangles about its apex.
    "cone": lambda tmp: (trimesh.creation.cone(0.5, 1.0, sections=64), None),
    "torus": lambda tmp: (trimesh.creation.torus(1.0, 0.3, 32, 16), torus_core),
    "file": lambda tmp: (file_mesh(tmp), None),
}


@pytest.fixture(scope="module", params=list(MESHES))
def mesh_case(request, tmp_path_factory):
    mesh, inside = MESHES[request.param](tmp_path_factory.mktemp("mesh"))
    assert mesh.is_watertight and mesh.volume > 0
    rays = edge_rays(mesh, inside=inside, per_edge=2, seed=1)
    scene = jaxrt.Scene.build(triangles=mesh.triangles, lights=[[0.0, 0.0, 9.0]])
    return request.param, scene, rays


def test_edge_rays_cover_every_case_and_reach_their_targets(mesh_case):
    name, scene, rays = mesh_case
    counts = np.bincount(rays.case, minlength=len(CASES))
    assert np.all(counts > 150), (name, counts)
    assert 0 < rays.at_vertex.sum() < len(rays.case)
    # Their targets are on the mesh's edges: the float64 distance from each to the nearest.
    tri = scene.tri_vertices.transpose(2, 0, 1)
    a, b = tri.reshape(-1, 3), np.roll(tri, -1, axis=1).reshape(-1, 3)
    p = (rays.origins + rays.directions)[::7]
    f = np.clip(
        np.einsum("pek,ek->pe", p[:, None] - a[None], b - a) / np.sum((b - a) ** 2, 1), 0, 1
    )
    dist = np.linalg.norm(a[None] + f[..., None] * (b - a)[None] - p[:, None], axis=2).min(axis=1)
    assert np.max(dist) < 1e-6


@pytest.mark.parametrize(("accel", "width"), MODES)
@pytest.mark.parametrize("any_hit", [False, True], ids=["closest", "any"])
def test_no_ray_slips_through_a_closed_mesh(mesh_case, accel, width, any_hit):
    name, scene, rays = mesh_case
    tree = jaxrt.build(scene, accel)
    leak = leaks(tree, rays, any_hit=any_hit, packet_width=width)
    per_case = {c: int(leak[rays.case == k].sum()) for k, c in enumerate(CASES)}
    assert not leak.any(), (name, per_case, np.flatnonzero(leak)[:5])


def test_a_hit_past_the_target_counts_as_a_leak(mesh_case):
    """The leak test itself: the same rays made 2 % shorter must hit nothing short of their
    (moved) target for the rays from outside (they stop short of the surface), and rays
    past the mesh, aimed through it, are not leaks."""
    name, scene, rays = mesh_case
    tree = jaxrt.build(scene, "kd")
    outside = rays.case != CASES.index("inside")
    short = rays._replace(directions=rays.directions * 0.98)
    leak = leaks(tree, short, any_hit=True)
    # From outside, a hit before 0.98 (+ tolerance) of the way is only another part of the
    # mesh in front (the torus's far side, the cube's other faces): most rays have none.
    assert leak[outside].mean() > 0.5, name
    assert LEAK_TOLERANCE < 0.02
