"""Whitted's model as device programs: what a level's hits spawn (a reflected ray where the
surface is specular, a refracted ray where it transmits, one shadow ray per light that faces
the point) and how the level's colour is made from them (Lambert + Phong from each light that
reaches the point, ambient, the background on a miss, weighted by the product of the Ks and
T of the bounces that led to it).

The driver (:mod:`jaxrt.renderer.driver`) runs these per level of the recursion, between the
traversal passes (:mod:`jaxrt.renderer.programs`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..primitives import HitPrims, front_side, surface_of
from ..shade import (
    LightTable,
    ShadingPoint,
    TransmissionTable,
    direct_light,
    offset_scale,
    reflect,
    sample_light,
    shading_point,
    transmit,
)
from ..traverse import Counters, Rays
from ._state import (
    BOUNCE_SPEC,
    HIT_SPEC,
    KIND_SPEC,
    NEXT_SPEC,
    PASS_SPEC,
    POINT_SPEC,
    RAYS_SPEC,
    REP,
    SPLIT,
    SPLIT3,
    Bounce,
    KindOut,
    Next,
    Pass,
    Sky,
    Surfaces,
)
from .compile import program


@functools.cache
def shade_program(n_devices: int):
    """A level's hits ready for shading, and the reflected rays of the next level:
    (surfaces, bounce, pass, its :class:`HitPrims`) -> (point, :class:`Next`, the level's
    :class:`KindOut`, how many reflected rays are cast (1,) per device)."""

    def body(surfaces: Surfaces, b: Bounce, r: Pass, at: HitPrims):
        shape = r.t.shape
        hit = b.active & (r.prim >= 0)
        flat = lambda a: a.reshape(-1)  # noqa: E731
        surf = surface_of(at, *map(flat, b.o), *map(flat, b.d), flat(r.t))
        surf = jax.tree.map(lambda a: a.reshape(shape), surf)
        point = shading_point(surf, r.t, b.d, surfaces.materials, hit, surfaces.scene_size)
        # Reflected rays where the surface is specular.
        active = hit & (point.material.ks > 0.0)
        weight = b.weight * jnp.where(active, point.material.ks, 0.0)
        d = reflect(*b.d, surf.nx, surf.ny, surf.nz)
        nxt = Next(d, active, weight, jnp.where(active, 0.0, jnp.inf))
        kind = KindOut(r.stats, b.active.astype(jnp.int32), r.packets)
        return point, nxt, kind, jnp.sum(active.astype(jnp.int32))[None]

    outs = (POINT_SPEC, NEXT_SPEC, KIND_SPEC, SPLIT)
    return program(body, (REP, BOUNCE_SPEC, PASS_SPEC, HIT_SPEC), outs)


@functools.cache
def refract_program(n_devices: int):
    """The refracted rays of a level's hits, for a scene in which some material transmits
    (scenes without never run it): (transmission table, surfaces, bounce, pass, its
    :class:`HitPrims`, point, reflected :class:`Next`) -> (the reflected rays again, now with
    the weight of total internal reflection added, the refracted rays' origins and their
    :class:`Next`, how many reflected and refracted rays are cast (2,) per device).

    Where the light is totally reflected, the transmitted weight goes down the mirror ray
    (made a ray where the surface had no Ks)."""

    def body(table: TransmissionTable, surfaces: Surfaces, b: Bounce, r: Pass, at, point, nxt):
        shape = r.t.shape
        flat = lambda a: a.reshape(-1)  # noqa: E731
        s = point.surface
        front = front_side(at, *map(flat, (s.px, s.py, s.pz)), *map(flat, b.d)).reshape(shape)
        out = transmit(point, b.d, front, table, r.t, surfaces.scene_size)
        # Total internal reflection: the transmitted weight joins the reflected ray.
        tir = b.active & out.total
        active = nxt.active | tir
        weight = nxt.weight + jnp.where(tir, b.weight * out.weight, 0.0)
        mirror = Next(nxt.d, active, weight, jnp.where(active, 0.0, jnp.inf))
        cast_t = b.active & out.refracts
        weight_t = jnp.where(cast_t, b.weight * out.weight, 0.0)
        refracted = Next(out.direction, cast_t, weight_t, jnp.where(cast_t, 0.0, jnp.inf))
        count = lambda a: jnp.sum(a.astype(jnp.int32))  # noqa: E731
        return mirror, out.origin, refracted, jnp.stack([count(active), count(cast_t)])

    ins = (REP, REP, BOUNCE_SPEC, PASS_SPEC, HIT_SPEC, POINT_SPEC, NEXT_SPEC)
    return program(body, ins, (NEXT_SPEC, (SPLIT,) * 3, NEXT_SPEC, SPLIT))


@functools.cache
def shadow_program(per_ray: bool, n_devices: int):
    """Shadow rays between light ``i`` and the points that it faces: (lights, point, i) ->
    rays, any hit before the far end counting. Traced per ray, a ray starts at the point (its
    origin pushed off the surface) and ends at the light: an occluder near the point is met
    first (fewer loop iterations than from the light); the layout of reflected rays, so that
    one traversal executable serves both. In packets, from the light (one origin per packet,
    as camera rays) to the point, stopping just short of it."""

    def body(lights: LightTable, point: ShadingPoint, i):
        lp, lc = lights.position[:, i], lights.color[:, i]
        light = sample_light(point, lp, lc)
        shape = point.hit.shape
        tmin = jnp.where(light.facing, 0.0, jnp.inf)
        if per_ray:
            d = tuple(jnp.broadcast_to(lp[k], shape) - point.origin[k] for k in range(3))
            return Rays(*point.origin, *d, tmin, jnp.ones(shape, jnp.float32))
        at_light = [jnp.broadcast_to(lp[k], (shape[0], 1)) for k in range(3)]
        d = tuple(point.origin[k] - lp[k] for k in range(3))
        return Rays(*at_light, *d, tmin, jnp.full(shape, 1.0 - 1e-6, jnp.float32))

    return program(body, (REP, POINT_SPEC, REP), RAYS_SPEC)


@functools.cache
def glass_shadow_program(n_devices: int):
    """Shadow rays that met a transmissive surface, sent on past it
    (``RenderOptions.transmissive_shadows``): (transmission table, surfaces, the primitives'
    materials, rays, their pass, the light they carry, the passes' sum so far, last) -> (the
    rays' new near ends, the light they carry now, the passes' sum, how many rays go on (1,)
    per device).

    A ray that met a surface with ``T > 0`` carries ``T`` times its light on from just past
    the hit (the secondary-ray offset, :func:`~jaxrt.shade.offset_scale`); one that met an
    opaque surface carries none; one that met nothing is done. On the ``last`` pass a
    transmissive surface blocks too (more than the option allows)."""

    def body(
        table: TransmissionTable,
        surfaces: Surfaces,
        materials,
        rays: Rays,
        r: Pass,
        light,
        acc: Pass,
        last,
    ):
        shape = r.t.shape
        hit = r.prim >= 0
        # Only the hit primitives' materials (not the whole entries that shading gathers).
        material = materials[jnp.clip(r.prim, 0, materials.shape[0] - 1)]
        t_mat = table.transmittance[material]
        glass = hit & (t_mat > 0.0) & ~last
        light = jnp.where(hit, jnp.where(glass, light * t_mat, 0.0), light)
        # Just past the hit: the offset of secondary rays there, in units of the ray's length.
        d = [jnp.broadcast_to(c, shape) for c in (rays.dx, rays.dy, rays.dz)]
        length = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        t = jnp.where(hit, r.t, 0.0)
        p = [
            jnp.broadcast_to(o, shape) + t * c
            for o, c in zip((rays.ox, rays.oy, rays.oz), d, strict=True)
        ]
        eps = offset_scale(*p, t * length, surfaces.scene_size) / jnp.maximum(length, 1e-30)
        tmin = jnp.where(glass, t + eps, jnp.inf)
        summed = Pass(
            r.t,
            r.prim,
            None
            if r.stats is None
            else Counters(*(a + b for a, b in zip(acc.stats, r.stats, strict=True))),
            acc.packets + r.packets,
        )
        return tmin, light, summed, jnp.sum(glass.astype(jnp.int32))[None]

    ins = (REP, REP, REP, RAYS_SPEC, PASS_SPEC, SPLIT, PASS_SPEC, REP)
    return program(body, ins, (SPLIT, SPLIT, PASS_SPEC, SPLIT))


@functools.cache
def light_program(shadows: bool, n_devices: int, through_glass: bool = False):
    """Light ``i``'s direct light added at the points, and its shadow rays' statistics added
    to the light's: (lights, point, i, direct, [shadow pass, statistics[, the light the
    shadow rays carry]]) -> direct[, stats]. ``through_glass``: the shadow rays carry the
    light left after transmissive surfaces (:func:`glass_shadow_program`), and the pass
    holds the sum of their passes."""

    def body(lights: LightTable, point: ShadingPoint, i, direct, *shadow):
        lp, lc = lights.position[:, i], lights.color[:, i]
        light = sample_light(point, lp, lc)
        visible = light.facing
        carried = None
        if shadows and through_glass:
            r, acc, carried = shadow
        elif shadows:
            r, acc = shadow
            visible = light.facing & (r.prim < 0)
        contrib = direct_light(point, light, lc, visible)
        if carried is not None:
            contrib = tuple(c * carried for c in contrib)
        direct = jnp.stack([a + b for a, b in zip(direct, contrib, strict=True)])
        if not shadows:
            return direct
        counted = None if r.stats is None else zip(acc.stats, r.stats, strict=True)
        acc = KindOut(
            None if counted is None else Counters(*(a + c for a, c in counted)),
            acc.rays + light.facing.astype(jnp.int32),
            acc.packets + r.packets,
        )
        return direct, acc

    ins = (REP, POINT_SPEC, REP, SPLIT3) + ((PASS_SPEC, KIND_SPEC) if shadows else ())
    ins += (SPLIT,) if shadows and through_glass else ()
    outs = (SPLIT3, KIND_SPEC) if shadows else SPLIT3
    return program(body, ins, outs)


@functools.cache
def composite_program(n_devices: int):
    """A level's local colour (direct light plus ambient, or the background on a miss),
    weighted by its reflection weight, added to the pixels: (sky, point, bounce, direct,
    color) -> color."""

    def body(sky: Sky, point: ShadingPoint, b: Bounce, direct, color):
        mat = point.material
        out = []
        for k in range(3):
            local = jnp.where(
                point.hit, direct[k] + sky.ambient * mat.kd * mat.color[k], sky.background[k]
            )
            out.append(color[k] + jnp.where(b.active, b.weight * local, 0.0))
        return jnp.stack(out)

    return program(body, (REP, POINT_SPEC, BOUNCE_SPEC, SPLIT3, SPLIT3), SPLIT3)
