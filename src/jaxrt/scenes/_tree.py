"""SPD "tree" (Aono & Kunii's botanical tree), generated level by level with NumPy.

It reproduces the ``tree`` program of Eric Haines' Standard Procedural Databases (SPD, public
domain), after Aono & Kunii's tree model (IEEE CG&A, May 1984). Every branch is a cone (base
radius 0.15 * 0.67^depth, apex radius 0.67 times that) with a sphere on its apex. A branch's
frame is a 4x4 matrix in SPD's row-vector convention (``p' = p . M``, translation in row 3);
child ``i`` has the frame ``Branch_i . M_parent`` where
``Branch_i = Rx(angle_i) . Rz(div_i) . S(c_i) . T(0,0,1)`` with (angle, divergence, contraction)
= (40, 90, 0.65) and (25, 230, 0.70) degrees. SPD writes the branches in pre-order (branch,
then child 0's subtree, then child 1's); here all branches of one depth are made at once and
placed by their pre-order index ``p_child = p_parent + 1 + i * (2^(SF - depth + 1) - 1)``.

Tessellation (our choice). The paper's Table 1 lists 180 182 triangles and no spheres for the
tree, which is 2 (the ground quad) + 4 095 x 44: 44 triangles per cone + sphere pair at size
factor 11. SPD's own tessellator cannot give 44 (its ``-t N`` makes 8N triangles per cone and
12 N^2 per sphere: 20, 64, 132, ... per pair), so the paper's mesh is unknown. We use a
12-segment uncapped cone (24 triangles, true cone normals) plus an icosahedron inscribed in the
sphere (20 triangles, sphere normals), both smooth-shaded. This matches the paper's triangle
count, not necessarily the paper's geometry.

With ``tessellate=False`` the spheres stay true spheres; the cones are still 12-segment tubes,
because the scene model has no cone primitive.

The paper renders at 1024x1024; the camera here keeps SPD's 512x512 (see
:func:`jaxrt.scenes.paper_resolution`).
"""

from __future__ import annotations

import math

import numpy as np

from .. import _memory
from .. import tessellate as tess
from ..scene import Camera, Materials, Scene, face_normals
from ._size import check_size_factor

__all__ = [
    "tree",
    "tree_branches",
    "branch_count",
    "MAX_SIZE_FACTOR",
    "DEFAULT_SIZE_FACTOR",
    "CONE_SEGMENTS",
    "TRIANGLES_PER_BRANCH",
]

DEFAULT_SIZE_FACTOR = 11
#: 2^17 - 1 branches (5.8 million triangles) is plenty; larger trees would need gigabytes.
MAX_SIZE_FACTOR = 16
CONE_SEGMENTS = 12
TRIANGLES_PER_BRANCH = 2 * CONE_SEGMENTS + 20

BACKGROUND = (0.078, 0.361, 0.753)
LIGHTS = np.array(
    [
        [-5.0, 5.0, 50.0],
        [30.0, -30.0, 30.0],
        [-40.0, -30.0, 20.0],
        [10.0, 30.0, 40.0],
        [-30.0, 40.0, 10.0],
        [50.0, 25.0, 20.0],
        [-10.0, -60.0, 30.0],
    ]
)
GROUND = np.array([[50.0, 50.0, 0.0], [-50.0, 50.0, 0.0], [-50.0, -50.0, 0.0], [50.0, -50.0, 0.0]])

_WIDTH_HEIGHT = 0.15
_BR_DIAMETER = 0.67
_BRANCHES = ((40.0, 90.0, 0.65), (25.0, 140.0 + 90.0, 0.70))  # (angle, divergence, contraction)


def _branch_matrix(angle: float, divergence: float, contraction: float) -> np.ndarray:
    """Rx(angle) . Rz(divergence) . S(contraction) . T(0, 0, 1), row-vector convention."""
    a, d = math.radians(angle), math.radians(divergence)
    ca, sa, cd, sd = math.cos(a), math.sin(a), math.cos(d), math.sin(d)
    # Row-vector matrices are the transposes of the column-vector ones.
    rx = np.array([[1, 0, 0, 0], [0, ca, sa, 0], [0, -sa, ca, 0], [0, 0, 0, 1]], np.float64)
    rz = np.array([[cd, sd, 0, 0], [-sd, cd, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
    s = np.diag([contraction, contraction, contraction, 1.0])
    t = np.eye(4)
    t[3, :3] = (0.0, 0.0, 1.0)
    return rx @ rz @ s @ t


def branch_count(size_factor: int) -> int:
    """Number of branches (= cones = spheres) of a tree: 2^(SF+1) - 1."""
    return 2 ** (size_factor + 1) - 1


def tree_branches(size_factor: int = DEFAULT_SIZE_FACTOR) -> dict[str, np.ndarray]:
    """The untessellated branches in SPD's pre-order.

    Returns:
        A dict with ``base`` (K, 3), ``base_radius`` (K,), ``apex`` (K, 3) and ``apex_radius``
        (K,). Branch k is SPD's cone k (``c base base_radius apex apex_radius``) and its sphere
        k (``s apex apex_radius``).
    """
    sf = check_size_factor("tree", size_factor, MAX_SIZE_FACTOR)
    k = branch_count(sf)
    base = np.empty((k, 3))
    apex = np.empty((k, 3))
    base_radius = np.empty(k)
    branch = np.stack([_branch_matrix(*b) for b in _BRANCHES])  # (2, 4, 4)
    frames = np.eye(4)[None]  # (N, 4, 4) frames of the current depth
    pre = np.zeros(1, np.int64)
    scale = 1.0
    for depth in range(sf + 1):
        if depth:
            # Child frame = Branch_i . M_parent, for every parent and i = 0, 1 (parent-major).
            frames = np.einsum("cij,njk->ncik", branch, frames).reshape(-1, 4, 4)
            stride = branch_count(sf - depth)
            pre = (pre[:, None] + 1 + stride * np.arange(2)[None, :]).reshape(-1)
        base[pre] = frames[:, 3, :3]  # (0, 0, 0, 1) . M
        apex[pre] = frames[:, 2, :3] + frames[:, 3, :3]  # (0, 0, 1, 1) . M
        base_radius[pre] = _WIDTH_HEIGHT * scale
        scale *= _BR_DIAMETER
    return {
        "base": base,
        "base_radius": base_radius,
        "apex": apex,
        "apex_radius": base_radius * _BR_DIAMETER,
    }


def _materials() -> Materials:
    """0 = green matte ground, 1 = brown matte tree, both as SPD writes them (ior 0, T 0)."""
    return Materials.concat(
        [
            Materials.single(
                color=(0.2, 0.7, 0.2), kd=1.0, ks=0.0, shine=100000.0, transmittance=0.0, ior=0.0
            ),
            Materials.single(
                color=(0.55, 0.4, 0.2), kd=1.0, ks=0.0, shine=100000.0, transmittance=0.0, ior=0.0
            ),
        ]
    )


def _camera() -> Camera:
    """SPD's view of the tree, at SPD's 512x512."""
    return Camera(
        eye=[4.5, 0.4, 2.0],
        at=[0.0, 0.0, 1.5],
        up=[0.0, 0.0, 1.0],
        fov=45.0,
        width=512,
        height=512,
        hither=1.0,
    )


def tree(size_factor: int = DEFAULT_SIZE_FACTOR, *, tessellate: bool = True) -> Scene:
    """SPD's tree on a 100x100 ground quad, with its 7 lights, view and materials.

    Arguments:
        size_factor: recursion depth, 0..16; the paper's scene is 11 (4 095 branches).
        tessellate: True (the paper's setting): every branch becomes 44 smooth triangles
            (12-segment cone + icosahedron), 180 182 triangles at size factor 11 and no
            spheres. False: the spheres stay spheres and the cones are 12-segment tubes.

    Returns:
        The scene. Triangles 0 and 1 are the ground (flat), then branch by branch in pre-order
        the cone's 24 triangles and, if tessellated, the sphere's 20. Materials: 0 = green
        matte ground, 1 = brown matte tree (both as SPD writes them, ior 0, T 0).

    Raises:
        SceneError: a size factor out of 0..16, or one whose generation would not fit the
            machine's memory (:func:`jaxrt._memory.tree_scene_bytes`, checked before anything
            is allocated).
    """
    sf = check_size_factor("tree", size_factor, MAX_SIZE_FACTOR)
    _memory.check(
        _memory.tree_scene_bytes(branch_count(sf)),
        f"tree at size factor {sf} ({branch_count(sf):,} branches)",
        "choose a smaller size factor",
    )
    b = tree_branches(sf)
    k = b["base"].shape[0]
    cone_t, cone_n = tess.cones(
        b["base"], b["base_radius"], b["apex"], b["apex_radius"], CONE_SEGMENTS
    )
    cone_t = cone_t.reshape(k, 2 * CONE_SEGMENTS, 3, 3)
    cone_n = cone_n.reshape(k, 2 * CONE_SEGMENTS, 3, 3)
    if tessellate:
        sph_t, sph_n = tess.icospheres(b["apex"], b["apex_radius"])
        branch_t = np.concatenate([cone_t, sph_t.reshape(k, 20, 3, 3)], axis=1).reshape(-1, 3, 3)
        branch_n = np.concatenate([cone_n, sph_n.reshape(k, 20, 3, 3)], axis=1).reshape(-1, 3, 3)
        spheres = None
    else:
        branch_t, branch_n = cone_t.reshape(-1, 3, 3), cone_n.reshape(-1, 3, 3)
        spheres = np.concatenate([b["apex"], b["apex_radius"][:, None]], axis=1)
    ground = np.stack([GROUND[[0, 1, 2]], GROUND[[0, 2, 3]]])
    ground_n = face_normals(ground.transpose(1, 2, 0)).T  # (2, 3)
    ground_n = np.broadcast_to(ground_n[:, None, :], (2, 3, 3))
    triangles = np.concatenate([ground, branch_t])
    normals = np.concatenate([ground_n, branch_n])
    n_tri = triangles.shape[0]
    tri_material = np.ones(n_tri, np.int32)
    tri_material[:2] = 0
    scene = Scene.build(
        triangles=triangles,
        triangle_normals=normals,
        triangle_material=tri_material,
        spheres=spheres,
        sphere_material=None if spheres is None else np.ones(k, np.int32),
        materials=_materials(),
        lights=LIGHTS,
        background=BACKGROUND,
        camera=_camera(),
        name="tree",
    )
    smooth = np.ones(n_tri, bool)
    smooth[:2] = False  # the ground is a plain NFF polygon
    return scene.replace(tri_smooth=smooth)
