"""Tessellation of curved NFF primitives into triangles (vectorised NumPy).

Cones and cylinders (NFF ``c``) become open tubes of triangles with true cone normals at the
corners; spheres can become icosahedra (20 triangles). Both work on many primitives at once.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

__all__ = ["cones", "icospheres", "ICOSAHEDRON_VERTICES", "ICOSAHEDRON_FACES"]


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to each unit row of ``axis`` (K, 3) and to each other."""
    helper = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(axis, u)
    return u, v


def cones(
    base: Float[np.ndarray, "K 3"],
    base_radius: Float[np.ndarray, " K"],
    apex: Float[np.ndarray, "K 3"],
    apex_radius: Float[np.ndarray, " K"],
    segments: int = 12,
) -> tuple[Float[np.ndarray, "N 3 3"], Float[np.ndarray, "N 3 3"]]:
    """Tessellate K uncapped cones (or cylinders) into ``2 * segments`` triangles each.

    Arguments:
        base, apex: end centres, (K, 3); they must differ.
        base_radius, apex_radius: end radii, (K,). Their absolute values are used.
        segments: quads around the axis (each split into 2 triangles), at least 3.

    Returns:
        (triangles, normals), each (K * 2 * segments, 3, 3) as [triangle, corner, axis]; the
        triangles of cone k are rows ``k*2*segments .. (k+1)*2*segments - 1``. Normals are the
        true cone surface normals at the corners, pointing outwards.
    """
    if segments < 3:
        raise ValueError("a cone needs at least 3 segments")
    base = np.asarray(base, np.float64).reshape(-1, 3)
    apex = np.asarray(apex, np.float64).reshape(-1, 3)
    rb = np.abs(np.asarray(base_radius, np.float64).reshape(-1))
    ra = np.abs(np.asarray(apex_radius, np.float64).reshape(-1))
    axis = apex - base
    length = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = axis / length
    u, v = _frame(axis)
    angle = 2 * np.pi * np.arange(segments) / segments
    ring = (
        np.cos(angle)[None, :, None] * u[:, None, :] + np.sin(angle)[None, :, None] * v[:, None, :]
    )  # K,S,3
    pb = base[:, None, :] + rb[:, None, None] * ring
    pa = apex[:, None, :] + ra[:, None, None] * ring
    # Surface normal of a cone: the radial direction tilted by the slope (rb - ra) / length.
    slope = ((rb - ra) / length[:, 0])[:, None, None]
    normal = ring + slope * axis[:, None, :]
    normal /= np.linalg.norm(normal, axis=2, keepdims=True)
    nxt = np.roll(np.arange(segments), -1)
    # Quad (b_i, b_i+1, a_i+1, a_i), counter-clockwise seen from outside, as 2 triangles.
    tri = np.stack(
        [
            np.stack([pb, pb[:, nxt], pa[:, nxt]], axis=2),
            np.stack([pb, pa[:, nxt], pa], axis=2),
        ],
        axis=2,
    )  # K, S, 2, 3 corners, 3
    nrm = np.stack(
        [
            np.stack([normal, normal[:, nxt], normal[:, nxt]], axis=2),
            np.stack([normal, normal[:, nxt], normal], axis=2),
        ],
        axis=2,
    )
    k = base.shape[0]
    return tri.reshape(k * segments * 2, 3, 3), nrm.reshape(k * segments * 2, 3, 3)


_PHI = (1 + 5**0.5) / 2
ICOSAHEDRON_VERTICES = np.array(
    [
        [-1, _PHI, 0],
        [1, _PHI, 0],
        [-1, -_PHI, 0],
        [1, -_PHI, 0],
        [0, -1, _PHI],
        [0, 1, _PHI],
        [0, -1, -_PHI],
        [0, 1, -_PHI],
        [_PHI, 0, -1],
        [_PHI, 0, 1],
        [-_PHI, 0, -1],
        [-_PHI, 0, 1],
    ],
    np.float64,
) / np.sqrt(1 + _PHI**2)
ICOSAHEDRON_FACES = np.array(
    [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ],
    np.int64,
)


def icospheres(
    center: Float[np.ndarray, "K 3"], radius: Float[np.ndarray, " K"]
) -> tuple[Float[np.ndarray, "N 3 3"], Float[np.ndarray, "N 3 3"]]:
    """Tessellate K spheres into icosahedra inscribed in them (20 triangles each).

    Returns:
        (triangles, normals), each (K * 20, 3, 3); the normals are the sphere's normals at the
        corners, so smooth shading makes the icosahedron look round.
    """
    center = np.asarray(center, np.float64).reshape(-1, 3)
    radius = np.asarray(radius, np.float64).reshape(-1)
    unit = ICOSAHEDRON_VERTICES[ICOSAHEDRON_FACES]  # 20, 3, 3
    tri = center[:, None, None, :] + radius[:, None, None, None] * unit[None]
    nrm = np.broadcast_to(unit[None], tri.shape)
    k = center.shape[0]
    return tri.reshape(k * 20, 3, 3), np.ascontiguousarray(nrm).reshape(k * 20, 3, 3)
