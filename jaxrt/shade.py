"""Whitted shading at ray hits: Lambert diffuse, Phong highlight, shadow rays, reflection rays.

All functions work on flat (N,) structure-of-arrays inputs inside jit.

Self-intersection: secondary rays start from the hit point moved off the surface along the
geometric normal (turned towards the incoming ray) by :func:`offset_scale` (about 3e-5 of the
point's magnitude plus the ray's length), far above float32 rounding (~1e-7 relative) and far
below the smallest sphere of the sphereflake (radius 6.9e-4 at size factor 6).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["offset_scale", "local_light", "reflect"]

OFFSET = 3e-5


def offset_scale(px, py, pz, t):
    """The distance a secondary ray's origin is pushed off the surface at a hit point."""
    m = jnp.maximum(jnp.maximum(jnp.abs(px), jnp.abs(py)), jnp.abs(pz))
    return OFFSET * (1.0 + m + jnp.where(jnp.isfinite(t), t, 0.0))


def reflect(dx, dy, dz, nx, ny, nz):
    """Mirror direction d - 2 (d.n) n."""
    k = 2.0 * (dx * nx + dy * ny + dz * nz)
    return dx - k * nx, dy - k * ny, dz - k * nz


def local_light(surf, view, mat, light_pos, light_rgb, visible_fn):
    """Direct light from one point light at hit points.

    Arguments:
        surf: :func:`jaxrt.primitives.surface_at`'s dict plus ``origin`` (the offset points) and
            ``hit`` (bool mask).
        view: unit direction towards the viewer (vx, vy, vz).
        mat: dict of per-hit material values: r, g, b, kd, ks, shine.
        light_pos: (3,) position; light_rgb: (3,) intensity.
        visible_fn: called with (facing mask, dirs from the light to the offset points),
            returns the mask of points the light reaches (shadow rays), or None for no shadows.

    Returns:
        ((r, g, b) contribution, visible mask, shadow-test mask).
    """
    ox, oy, oz = surf["origin"]
    lx, ly, lz = light_pos[0] - surf["px"], light_pos[1] - surf["py"], light_pos[2] - surf["pz"]
    inv = 1.0 / jnp.maximum(jnp.sqrt(lx * lx + ly * ly + lz * lz), 1e-30)
    lx, ly, lz = lx * inv, ly * inv, lz * inv
    # A light behind the surface (seen from the incoming side) cannot light it.
    facing = surf["hit"] & (surf["gx"] * lx + surf["gy"] * ly + surf["gz"] * lz > 0.0)
    ndotl = surf["nx"] * lx + surf["ny"] * ly + surf["nz"] * lz
    facing = facing & (ndotl > 0.0) & (jnp.max(light_rgb) > 0.0)
    if visible_fn is None:
        visible = facing
    else:
        visible = visible_fn(facing, (ox - light_pos[0], oy - light_pos[1], oz - light_pos[2]))
    diffuse = mat["kd"] * ndotl
    # Phong: the light's mirror direction about the shading normal, against the view.
    rx, ry, rz = reflect(-lx, -ly, -lz, surf["nx"], surf["ny"], surf["nz"])
    rdotv = jnp.maximum(rx * view[0] + ry * view[1] + rz * view[2], 0.0)
    spec = mat["ks"] * jnp.where(rdotv > 0, jnp.power(jnp.maximum(rdotv, 1e-30), mat["shine"]), 0.0)
    w = jnp.where(visible, 1.0, 0.0)
    rgb = tuple(w * light_rgb[k] * (diffuse * mat[c] + spec) for k, c in enumerate("rgb"))
    return rgb, visible, facing
