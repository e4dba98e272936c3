"""SPD "balls" (Eric Haines' sphereflake), generated level by level with NumPy.

It reproduces the ``balls`` program of Eric Haines' Standard Procedural Databases (SPD, public
domain): a root sphere of radius 0.5 at the origin, and for every sphere nine children of a
third of its radius that touch it, placed along nine canonical directions turned by the
minimal-arc rotation from +Z onto the parent's direction. SPD writes the spheres in pre-order
(a sphere, then its children 0..8 depth first); this module reproduces that order exactly, so
``sphereflake_spheres(1)[:3]`` equals the first lines of the real generator's output.

Instead of recursing sphere by sphere, one whole depth level is made at once: the rotations of
all its spheres are built together (batched Rodrigues), and each sphere's pre-order position is
computed from its parent's: child ``k`` of a sphere at pre-order index ``p`` on depth ``n`` sits
at ``p + 1 + k * size(SF - n)``, where ``size(d) = (9^(d+1) - 1) / 8`` is the number of spheres
in a subtree of depth ``d``. Size factor 6 (597 871 spheres) takes well under a second.

The paper renders at 1024x1024; the camera here keeps SPD's 512x512 (see
:func:`jaxrt.scenes.paper_resolution`).
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Float

from .. import _memory
from ..scene import Camera, Materials, Scene
from ._size import check_size_factor

__all__ = [
    "balls",
    "sphereflake_spheres",
    "sphereflake_count",
    "canonical_directions",
    "MAX_SIZE_FACTOR",
    "DEFAULT_SIZE_FACTOR",
]

DEFAULT_SIZE_FACTOR = 6
#: Size factor 7 already has 5.4 million spheres; 8 would need ~48 million.
MAX_SIZE_FACTOR = 7

BACKGROUND = (0.078, 0.361, 0.753)  # SPD's "UNC sky blue"
LIGHTS = np.array([[4.0, 3.0, 2.0], [1.0, -4.0, 4.0], [-3.0, 1.0, 5.0]])
FLOOR = np.array(
    [[12.0, 12.0, -0.5], [-12.0, 12.0, -0.5], [-12.0, -12.0, -0.5], [12.0, -12.0, -0.5]]
)


def _rotate(v: np.ndarray, axis: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of vectors ``v`` (..., 3) about unit ``axis`` (..., 3), broadcasting."""
    kxv = np.cross(axis, v)
    kdv = (axis * v).sum(axis=-1, keepdims=True)
    return v * cos + kxv * sin + axis * kdv * (1.0 - cos)


def canonical_directions() -> Float[np.ndarray, "9 3"]:
    """SPD's nine child directions relative to +Z ("objset"), in output order."""
    d = 1.0 / math.sqrt(2.0)
    triple = np.array([[d, d, 0.0], [d, 0.0, -d], [0.0, d, -d]])
    axis = np.array([1.0, -1.0, 0.0]) / math.sqrt(2.0)
    angle = math.asin(2.0 / math.sqrt(6.0))
    triple = _rotate(triple, axis, math.cos(angle), math.sin(angle))
    out = []
    for deg in (0.0, 120.0, 240.0):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out.append(triple @ rz.T)
    return np.concatenate(out, axis=0)


def _turn_z_onto(directions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Apply, for every unit direction D (N, 3), the minimal-arc rotation taking +Z onto D to
    each of ``vectors`` (9, 3). Returns (N, 9, 3).

    SPD's special cases: identity when D.z >= 0.9999, a half turn about Y when D.z <= -0.9999.
    """
    dz = directions[:, 2]
    axis = np.stack([-directions[:, 1], directions[:, 0], np.zeros_like(dz)], axis=1)  # Z x D
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    up = dz >= 0.9999
    down = dz <= -0.9999
    general = ~(up | down)
    axis = np.where(general[:, None], axis / np.where(norm == 0, 1.0, norm), [[0.0, 1.0, 0.0]])
    angle = np.where(general, np.arccos(np.clip(dz, -1.0, 1.0)), np.where(down, np.pi, 0.0))
    cos = np.cos(angle)[:, None, None]
    sin = np.sin(angle)[:, None, None]
    return _rotate(vectors[None, :, :], axis[:, None, :], cos, sin)


def sphereflake_count(size_factor: int) -> int:
    """Number of spheres of a sphereflake: (9^(SF+1) - 1) / 8."""
    return (9 ** (size_factor + 1) - 1) // 8


def sphereflake_spheres(size_factor: int = DEFAULT_SIZE_FACTOR) -> Float[np.ndarray, "K 4"]:
    """The sphereflake's spheres as (K, 4) rows (cx, cy, cz, r), in SPD's pre-order.

    Raises:
        SceneError: a size factor out of 0..7, or one whose generation would not fit the
            machine's memory (:func:`jaxrt._memory.sphereflake_bytes`, checked before anything
            is allocated).
    """
    sf = check_size_factor("balls", size_factor, MAX_SIZE_FACTOR)
    _memory.check(
        _memory.sphereflake_bytes(sphereflake_count(sf)),
        f"balls at size factor {sf} ({sphereflake_count(sf):,} spheres)",
        "choose a smaller size factor",
    )
    objset = canonical_directions()
    out = np.empty((sphereflake_count(sf), 4))
    centre = np.zeros((1, 3))
    direction = np.array([[0.0, 0.0, 1.0]])
    radius = 0.5
    pre = np.zeros(1, np.int64)  # pre-order index of every sphere of the current level
    out[0] = (0.0, 0.0, 0.0, radius)
    for level in range(1, sf + 1):
        dist = radius * (1.0 + 1.0 / 3.0)
        child_dir = _turn_z_onto(direction, objset)  # (N, 9, 3)
        centre = (centre[:, None, :] + dist * child_dir).reshape(-1, 3)
        # The child direction is (child centre - parent centre) / dist, i.e. the rotated vector.
        direction = child_dir.reshape(-1, 3)
        radius = radius / 3.0
        stride = sphereflake_count(sf - level)
        pre = (pre[:, None] + 1 + stride * np.arange(9)[None, :]).reshape(-1)
        out[pre, :3] = centre
        out[pre, 3] = radius
    return out


def balls(size_factor: int = DEFAULT_SIZE_FACTOR) -> Scene:
    """SPD's sphereflake: (9^(SF+1)-1)/8 spheres above a 24x24 floor quad (2 triangles).

    Arguments:
        size_factor: recursion depth, 0..7. The paper's scene is 6 (597 871 spheres).

    Returns:
        The scene with SPD's 3 lights (default intensity sqrt(3)/6 each), view (512x512,
        45 degrees), sky-blue background and its two materials: 0 = the beige matte floor,
        1 = the reflective spheres (Kd 0.5, Ks 0.5, Phong exponent 3.0827).

    Raises:
        SceneError: as :func:`sphereflake_spheres` (the size factor, the memory estimate).
    """
    spheres = sphereflake_spheres(size_factor)
    floor = np.stack([FLOOR[[0, 1, 2]], FLOOR[[0, 2, 3]]])
    materials = Materials.concat(
        [
            Materials.single(
                color=(1.0, 0.75, 0.33), kd=0.8, ks=0.0, shine=100000.0, transmittance=0.0, ior=1.0
            ),
            Materials.single(
                color=(1.0, 0.9, 0.7), kd=0.5, ks=0.5, shine=3.0827, transmittance=0.0, ior=1.0
            ),
        ]
    )
    camera = Camera(
        eye=[2.1, 1.3, 1.7],
        at=[0.0, 0.0, 0.0],
        up=[0.0, 0.0, 1.0],
        fov=45.0,
        width=512,
        height=512,
        hither=0.01,
    )
    return Scene.build(
        triangles=floor,
        triangle_material=np.zeros(2, np.int32),
        spheres=spheres,
        sphere_material=np.ones(spheres.shape[0], np.int32),
        materials=materials,
        lights=LIGHTS,
        background=BACKGROUND,
        camera=camera,
        name="balls",
    )
