"""Whitted shading at ray hits: Lambert diffuse, Phong highlight, reflected and refracted
rays, and the material, transmission and light tables the shading reads.

All functions work on structure-of-arrays inputs inside jit (any common shape).

Self-intersection: secondary rays start from the hit point moved off the surface along the
geometric normal (turned towards the incoming ray) by :func:`offset_scale` (about 3e-5 of the
point's magnitude plus the ray's length), far above float32 rounding (~1e-7 relative) and far
below the smallest sphere of the sphereflake (radius 6.9e-4 at size factor 6).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._padding import bucket_size
from .primitives import Surface

__all__ = [
    "OFFSET",
    "MaterialTable",
    "TransmissionTable",
    "Transmitted",
    "LightTable",
    "ShadingPoint",
    "LightSample",
    "OFFSET_FLOOR",
    "offset_scale",
    "reflect",
    "refract",
    "transmit",
    "shading_point",
    "sample_light",
    "direct_light",
]

OFFSET = 3e-5


class MaterialTable(NamedTuple):
    """Materials as device columns, padded to a bucket size so that scenes with similar
    material counts share a compiled render; indexed by :attr:`Surface.material`.

    :meth:`at` gives the same table of the materials' values at hit points.
    """

    color: Float[Array, "3 M"]
    kd: Float[Array, " M"]
    ks: Float[Array, " M"]
    shine: Float[Array, " M"]

    @classmethod
    def from_materials(cls, materials) -> MaterialTable:
        """From a :class:`~jaxrt.scene.Materials`."""
        size = bucket_size(materials.count, 8)

        def column(a, rows=()):
            out = np.zeros((*rows, size), np.float32)
            out[..., : materials.count] = a
            return jax.device_put(out)  # (jnp.asarray would compile a program per shape)

        return cls(
            color=column(materials.color, (3,)),
            kd=column(materials.kd),
            ks=column(materials.ks),
            shine=column(materials.shine),
        )

    def at(self, index) -> MaterialTable:
        """The materials' values at hits: every field gets ``index``'s shape (colour: 3 x)."""
        return MaterialTable(
            color=self.color[:, index],
            kd=self.kd[index],
            ks=self.ks[index],
            shine=self.shine[index],
        )


class TransmissionTable(NamedTuple):
    """The materials' NFF transmittance ``T`` and index of refraction, as device columns
    padded as :class:`MaterialTable`'s. A render makes one only for a scene in which some
    material transmits (:meth:`from_materials` gives None otherwise), so that a scene without
    glass runs exactly the programs it ran before refraction existed."""

    transmittance: Float[Array, " M"]
    ior: Float[Array, " M"]

    @classmethod
    def from_materials(cls, materials) -> TransmissionTable | None:
        """From a :class:`~jaxrt.scene.Materials`; None when no material has ``T > 0``."""
        if not np.any(materials.transmittance > 0.0):
            return None
        size = bucket_size(materials.count, 8)
        t = np.zeros(size, np.float32)
        ior = np.ones(size, np.float32)
        t[: materials.count] = materials.transmittance
        ior[: materials.count] = materials.ior
        return cls(*jax.device_put((t, ior)))


#: Light tables hold at least this many lights (the SPD scenes have 1 to 7).
LIGHT_BUCKET = 8


class LightTable(NamedTuple):
    """Point lights as device columns, padded to a power of two and at least
    :data:`LIGHT_BUCKET` (so that scenes with up to that many lights share their compiled
    shadow and light programs); padding lights have zero intensity and so light nothing and
    cast no shadow rays."""

    position: Float[Array, "3 L"]
    color: Float[Array, "3 L"]

    @classmethod
    def from_scene(cls, scene, origin=(0.0, 0.0, 0.0), scale: float = 1.0) -> LightTable:
        """From a :class:`~jaxrt.scene.Scene`'s lights, placed in the frame of ``origin`` (3,)
        and ``scale`` (the accel's, :attr:`jaxrt.Accel.origin`): ``(x - origin) / scale``, in
        float64."""
        size = bucket_size(scene.num_lights, LIGHT_BUCKET)
        pos = np.zeros((3, size), np.float32)
        col = np.zeros((3, size), np.float32)
        pos[:, : scene.num_lights] = (scene.light_position - np.reshape(origin, (3, 1))) / scale
        col[:, : scene.num_lights] = scene.light_color
        return cls(*jax.device_put((pos, col)))

    @property
    def count(self) -> int:
        """Lights in the table, padding included."""
        return self.position.shape[1]


class ShadingPoint(NamedTuple):
    """A ray's hit, ready for shading: see :func:`shading_point`."""

    surface: Surface
    origin: tuple  # (x, y, z): the hit point pushed off the surface (secondary rays)
    view: tuple  # (x, y, z): unit direction towards the viewer
    material: MaterialTable  # the material's values at the hit
    hit: Array  # bool: the ray hit something


class LightSample(NamedTuple):
    """One light seen from shading points: see :func:`sample_light`."""

    direction: tuple  # (x, y, z): unit direction from the point to the light
    ndotl: Array  # shading normal . direction
    facing: Array  # bool: the light faces the surface and has some intensity


#: The offset's floor, as a fraction of the scene's size (its box's diagonal): it only matters
#: for hit points near the origin reached by very short rays.
OFFSET_FLOOR = 1e-3


def offset_scale(px, py, pz, t, size):
    """The distance a secondary ray's origin is pushed off the surface at a hit point:
    ``OFFSET * (OFFSET_FLOOR * size + max|p| + t)``, with ``size`` the scene's size.

    Every term scales with the scene, so a scene scaled by any factor renders the same picture
    (an absolute floor of 1, used before, made scenes much smaller than 1 lose contact shadows).
    """
    m = jnp.maximum(jnp.maximum(jnp.abs(px), jnp.abs(py)), jnp.abs(pz))
    return OFFSET * (OFFSET_FLOOR * size + m + jnp.where(jnp.isfinite(t), t, 0.0))


def reflect(dx, dy, dz, nx, ny, nz):
    """Mirror direction d - 2 (d.n) n."""
    k = 2.0 * (dx * nx + dy * ny + dz * nz)
    return dx - k * nx, dy - k * ny, dz - k * nz


def refract(dx, dy, dz, nx, ny, nz, eta):
    """Snell's law: the direction of a ray of unit direction ``d`` transmitted through a
    surface of unit normal ``n`` facing it (``d . n <= 0``), with ``eta`` the ratio of the
    indices (the side it comes from over the side it enters); (direction (x, y, z), total
    internal reflection: where no ray is transmitted and the direction is meaningless).

    With ``c = -d . n``: ``t = eta d + (eta c - sqrt(k)) n``, ``k = 1 - eta^2 (1 - c^2)``,
    a unit vector; ``k < 0`` is total internal reflection."""
    c = -(dx * nx + dy * ny + dz * nz)
    k = 1.0 - eta * eta * (1.0 - c * c)
    tir = k < 0.0
    m = eta * c - jnp.sqrt(jnp.maximum(k, 0.0))
    return (eta * dx + m * nx, eta * dy + m * ny, eta * dz + m * nz), tir


class Transmitted(NamedTuple):
    """What a hit transmits: see :func:`transmit`."""

    origin: tuple  # (x, y, z): the hit point pushed off the surface to the far side
    direction: tuple  # (x, y, z): the refracted unit direction
    weight: Array  # the material's T where some light is transmitted, else 0
    refracts: Array  # bool: a refracted ray leaves the hit
    total: Array  # bool: T > 0 but the light is totally reflected (it joins the mirror ray)


def transmit(point: ShadingPoint, direction, front, table: TransmissionTable, t, size):
    """The refracted rays at shading points (Whitted's transmitted ray).

    Arguments:
        point: the hits, from :func:`shading_point`. direction: the incoming unit
            directions (x, y, z). front: bool, the ray comes from the outside
            (:func:`~jaxrt.primitives.front_side`): it enters, and the ratio of indices is
            ``1 / ior``; from inside it leaves, and the ratio is ``ior``.
        table: the :class:`TransmissionTable`. t: the hits' distances. size: the scene's
            size (:func:`offset_scale`).

    Returns:
        A :class:`Transmitted`. Its origin is the hit point moved off the surface by the
        same distance as ``point.origin``, to the side the ray goes on to.
    """
    s = point.surface
    transmittance = table.transmittance[s.material]
    ior = table.ior[s.material]
    glass = point.hit & (transmittance > 0.0)
    eta = jnp.where(front, 1.0 / jnp.where(ior > 0.0, ior, 1.0), ior)
    d, tir = refract(*direction, s.nx, s.ny, s.nz, eta)
    inv = 1.0 / jnp.maximum(jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-30)
    d = tuple(c * inv for c in d)
    refracts = glass & ~tir
    eps = offset_scale(s.px, s.py, s.pz, t, size)
    origin = (s.px - eps * s.gx, s.py - eps * s.gy, s.pz - eps * s.gz)
    weight = jnp.where(glass, transmittance, 0.0)
    return Transmitted(origin, d, weight, refracts, glass & tir)


def shading_point(
    surface: Surface, t, direction, materials: MaterialTable, hit, size
) -> ShadingPoint:
    """Everything shading needs at hits: the surface, its offset origin (``size``: the scene's
    size, for :func:`offset_scale`), the view direction (the reversed ray ``direction``, a unit
    (x, y, z)) and the material's values."""
    s = surface
    eps = offset_scale(s.px, s.py, s.pz, t, size)
    origin = (s.px + eps * s.gx, s.py + eps * s.gy, s.pz + eps * s.gz)
    view = tuple(-c for c in direction)
    return ShadingPoint(s, origin, view, materials.at(s.material), hit)


def sample_light(point: ShadingPoint, light_pos, light_rgb) -> LightSample:
    """Where a point light is, seen from shading points, and whether it can light them.

    Arguments:
        point: the shading points. light_pos: (3,) position; light_rgb: (3,) intensity.

    Returns:
        A :class:`LightSample`; a light behind the surface (seen from the incoming side),
        behind the shading normal, or of zero intensity is not ``facing``.
    """
    s = point.surface
    lx, ly, lz = light_pos[0] - s.px, light_pos[1] - s.py, light_pos[2] - s.pz
    inv = 1.0 / jnp.maximum(jnp.sqrt(lx * lx + ly * ly + lz * lz), 1e-30)
    lx, ly, lz = lx * inv, ly * inv, lz * inv
    facing = point.hit & (s.gx * lx + s.gy * ly + s.gz * lz > 0.0)
    ndotl = s.nx * lx + s.ny * ly + s.nz * lz
    facing = facing & (ndotl > 0.0) & (jnp.max(light_rgb) > 0.0)
    return LightSample((lx, ly, lz), ndotl, facing)


def direct_light(point: ShadingPoint, light: LightSample, light_rgb, visible):
    """Lambert ``Kd * colour * I * N.L`` plus Phong ``Ks * I * max(0, R.V)^shine`` where the
    light is ``visible`` (bool); returns the (r, g, b) contribution."""
    s, mat = point.surface, point.material
    lx, ly, lz = light.direction
    diffuse = mat.kd * light.ndotl
    # Phong: the light's mirror direction about the shading normal, against the view.
    rx, ry, rz = reflect(-lx, -ly, -lz, s.nx, s.ny, s.nz)
    v = point.view
    rdotv = jnp.maximum(rx * v[0] + ry * v[1] + rz * v[2], 0.0)
    # rdotv ** shine as 2 ** (shine log2 rdotv): XLA-CPU's pow costs 3x as much (12 against
    # 4 ns a point), and the result differs by a few float32 ulps at most.
    lg = jnp.log2(jnp.maximum(rdotv, 1e-30))
    spec = mat.ks * jnp.where(rdotv > 0, jnp.exp2(mat.shine * lg), 0.0)
    w = jnp.where(visible, 1.0, 0.0)
    return tuple(w * light_rgb[k] * (diffuse * mat.color[k] + spec) for k in range(3))
