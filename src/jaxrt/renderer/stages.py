"""The compiled programs of a frame, stage by stage: the camera rays and their traversal, then,
for each shape of chunk a level runs in (the full chunk, and the compact chunk of sparse deep
levels), the level's programs and one traversal per packet width its passes use.

Every tracing pass has one interface, :class:`TracePass`: rays in, hits and counters out,
whatever its packet width and whether primitives outside the tree are tested first. Which
widths a stage needs comes from the :class:`~jaxrt.renderer.schedule.Schedule`; a program
that two passes share (same code, same shapes) is compiled once (:mod:`.compile`).
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import NamedTuple

import jax
from jax.stages import Compiled

from ..accel import TraceConfig
from ..traverse import Rays
from ._state import KIND_SPEC, PACKET, SPLIT3, Frame, Zeros, next_level
from .compile import finish, prior_like, program_for
from .integrator import (
    composite_program,
    glass_shadow_program,
    light_program,
    refract_program,
    shade_program,
    shadow_program,
)
from .probes import HITS_EVERY, PROBE_EVERY, coherence_program, sample_program, select_program
from .programs import (
    compact_program,
    hit_program,
    locate_program,
    merge_program,
    outside_program,
    primary_program,
    trace_program,
)
from .schedule import Schedule


class TracePass(NamedTuple):
    """One traversal as a pass: the tree walk (``trace``), the test of the primitives outside
    the tree that runs first (``outside``; None: the tree holds every primitive), and the
    rays per packet (``width``: 64, or 1 for rays one by one)."""

    trace: Compiled
    outside: Compiled | None
    width: int

    def __call__(self, tree, rows, rays: Rays, flag, start):
        """The :class:`~jaxrt.renderer._state.Pass` of ``rays``: ``flag`` any-hit or closest
        hit (a replicated bool; packet loops are specialised and ignore it), ``start`` the
        leaves rays one by one start in (-1: the root)."""
        extra = (start,) if self.width == 1 else ()
        if self.outside is not None:
            tmax, prior = self.outside(tree, rows, rays)
            rays = rays._replace(tmax=tmax)
            extra += (prior,)
        return self.trace(tree, rows, rays, flag, *extra)


class Stage(NamedTuple):
    """The programs that run one level of the recursion over chunks of one shape: the hits'
    primitive entries, shading (and the reflected rays), the refracted rays (None: no
    material transmits), the points' leaves (None: no tree, or no rays from the points one by
    one), per packet width the shadow rays' program and the shadow and reflected passes (the
    reflected passes trace refracted rays too), each light's direct light, compositing, and
    per packet width the shadow rays sent on past glass (empty unless the render's
    ``transmissive_shadows`` and a transmissive material ask for it)."""

    hit: Compiled
    shade: Compiled
    refract: Compiled | None
    locate: Compiled | None
    shadow_rays: dict[int, Compiled]
    shadow: dict[int, TracePass]
    reflected: dict[int, TracePass]
    light: Compiled | None
    composite: Compiled
    glass_shadow: dict[int, Compiled]


class CompactStage(NamedTuple):
    """The compact chunk (:data:`~jaxrt.renderer.schedule.COMPACT_FRACTION`): moving a level's
    cast rays into it, its level programs (rays one by one), and adding its colour and
    statistics back into the full chunk's."""

    compact: Compiled
    stage: Stage
    merge_color: Compiled
    merge_kind: Compiled


class Probes(NamedTuple):
    """The scheduler's probes (:mod:`.probes`), None where not needed: the camera rays of
    the sample's tiles (one by one) and of the rest (rays with one origin per packet, and per
    ray), the sample's measure, its hits put beside the rest's, and the measure of a level's
    hits."""

    sample_own: Compiled | None
    rest_shared: Compiled | None
    rest_own: Compiled | None
    camera: Compiled | None
    select: Compiled | None
    hits: Compiled | None


class Programs(NamedTuple):
    """Every compiled program of a render: per packet width the camera rays and their pass,
    the scheduler's probes, the stages, and (None: no material transmits) the sum of two of
    the full chunk's ray-kind statistics, for levels that paths through glass reach twice."""

    primary: dict[int, Compiled]
    camera: dict[int, TracePass]
    probes: Probes
    full: Stage
    compact: CompactStage | None
    add_kind: Compiled | None


class Setup(NamedTuple):
    """What the programs are compiled for: the render's static settings, its first chunk and
    replicated inputs, and the full and compact chunks' zeros (None: no compact chunk)."""

    config: TraceConfig
    depth: int
    shadows: bool
    through_glass: int  # transmissive_shadows where some material transmits, else 0
    stats: bool
    num_lights: int
    n_dev: int
    frame: Frame
    chunk: jax.Array  # the first chunk's tiles on the devices
    flag: jax.Array  # a replicated bool (closest hit)
    light_id: jax.Array | None  # a replicated int32 (light 0; None: no light)
    zeros: Zeros
    compact_zeros: Zeros | None
    capacity: int  # the compact chunk's lanes per device
    lanes: dict[int, int]  # rays in flight per device, per packet width (full chunk)
    compact_lanes: int


class _Queue:
    """Programs queued for compiling in the order of use; :meth:`done` waits for them."""

    def __init__(self, setup: Setup, schedule: Schedule):
        self.setup, self.schedule = setup, schedule

    def tracer(self, width: int, rays, zeros: Zeros, lanes: int | None = None):
        """Queue the traversal of ``rays`` in packets of ``width`` (of a chunk whose zeros
        are ``zeros``), then (when the tree leaves primitives outside) their outside test;
        (the pending pass, the hits' shapes). Rays one by one choose any hit or the closest
        at run time; packets are specialised to the closest hit (shadow rays in packets take
        it too: the first hit before the point shadows it)."""
        s = self.setup
        tree, rows = s.frame.tree, s.frame.prims.rows
        lanes = s.lanes[width] if lanes is None else lanes
        any_hit = None if width == 1 else False
        fn = trace_program(s.config, width, lanes, any_hit, s.stats, s.n_dev)
        extra = (zeros.root,) if width == 1 else ()
        extra += (prior_like(rays),) if s.config.outside else ()
        trace, hits = program_for(fn, tree, rows, rays, s.flag, *extra)
        outside = None
        if s.config.outside:
            outside, _ = program_for(outside_program(s.config, s.n_dev), tree, rows, rays)
        return TracePass(trace, outside, width), hits


def _level_stage(q: _Queue, shaded, widths, zeros: Zeros, lanes=None) -> Stage:
    """Queue the programs of a level after its shading: ``shaded`` is (the hits' gather,
    shading, refraction (None: no material transmits), the point, the level's rays and its
    reflected rays: the last three as shapes); ``widths``, the (reflected, shadow) packet
    widths the level's passes use; ``lanes``: rays in flight one by one (None: the full
    chunk's)."""
    s, n = q.setup, q.setup.n_dev
    hit, shade, refract, point, bounce, reflected_rays = shaded
    reflected_widths, shadow_widths = widths
    locate = None
    if 1 in (*reflected_widths, *shadow_widths) and s.frame.tree is not None and not s.config.bvh:
        locate, _ = program_for(locate_program(n), s.frame.tree, point.origin)
    reflected = {}
    for w in reflected_widths:
        reflected[w], _ = q.tracer(w, reflected_rays, zeros, lanes)
    shadow_rays, shadow, light_args, glass = {}, {}, (), {}
    for w in shadow_widths:
        shadow_rays[w], rays = program_for(
            shadow_program(w == 1, n), s.frame.lights, point, s.light_id
        )
        shadow[w], shits = q.tracer(w, rays, zeros, lanes)
        light_args = light_args or (shits, zeros.kind)
        if s.through_glass:
            f = s.frame
            args = (f.transmission, f.surfaces, f.prims.material, rays, shits, zeros.one)
            glass[w], _ = program_for(glass_shadow_program(n), *args, zeros.no_pass(), s.flag)
    through = bool(s.through_glass and light_args)
    light = None
    if s.num_lights:
        args = (s.frame.lights, point, s.light_id, zeros.color, *light_args)
        args += (zeros.one,) if through else ()
        light, _ = program_for(light_program(s.shadows, n, through), *args)
    composite, _ = program_for(
        composite_program(n), s.frame.sky, point, bounce, zeros.color, zeros.color
    )
    return Stage(
        hit, shade, refract, locate, shadow_rays, shadow, reflected, light, composite, glass
    )


def _shaded(q: _Queue, bounce, hits, zeros: Zeros):
    """Queue the hits' gather, shading and (where some material transmits) refraction of a
    level whose rays are ``bounce`` and hits ``hits`` (shapes); the ``shaded`` of
    :func:`_level_stage`, and the level's statistics."""
    s, n = q.setup, q.setup.n_dev
    f = s.frame
    hit, at = program_for(hit_program(n), f.prims, hits.prim)
    shade, (point, nxt, kind, _) = program_for(shade_program(n), f.surfaces, bounce, hits, at)
    refract = None
    if f.transmission is not None:
        args = (f.transmission, f.surfaces, bounce, hits, at, point, nxt)
        refract, _ = program_for(refract_program(n), *args)
    next_bounce, reflected_rays = next_level(point.origin, nxt, zeros.far)
    return (hit, shade, refract, point, bounce, reflected_rays), next_bounce, kind


def _level_widths(schedule: Schedule, setup: Setup, compacts: bool) -> tuple[tuple, tuple]:
    """The packet widths of the full chunk's reflected and shadow passes, in order of use:
    the camera hits' take those their mode allows, deeper levels the same where the render
    compacts and one by one where it does not."""
    out = []
    for mode, levels in ((schedule.reflection, setup.depth), (schedule.shadow, setup.depth + 1)):
        first = schedule.widths(mode)
        deeper = first if compacts else (1,)
        out.append(tuple(dict.fromkeys(first + deeper * (levels > 1))) if levels else ())
    if not (setup.shadows and setup.num_lights):
        out[1] = ()
    return out[0], out[1]


def _probes(q: _Queue, schedule: Schedule, made: dict, hits, bounce) -> Probes:
    """Queue the probes the schedule's run-time choices need: ``made`` holds the camera
    rays (shapes) per packet width, ``hits`` and ``bounce`` the camera pass's."""
    n = q.setup.n_dev
    out = dict.fromkeys(Probes._fields)
    if schedule.camera.width is None:
        shared, own = made[PACKET][0], made[1][0]
        out["sample_own"], _ = program_for(sample_program(True, n), own)
        out["rest_shared"], _ = program_for(sample_program(False, n), shared)
        out["rest_own"], _ = program_for(sample_program(False, n), own)
        args = (hits.prim, (bounce.active,), bounce.d)
        out["camera"], _ = program_for(coherence_program(PROBE_EVERY, n), *args)
        out["select"], _ = program_for(select_program(n), hits, hits)
    if None in (schedule.reflection.width, schedule.shadow.width):
        args = (hits.prim, (bounce.active, bounce.active), bounce.d)
        out["hits"], _ = program_for(coherence_program(HITS_EVERY, n), *args)
    return Probes(**out)


def compile_programs(setup: Setup, schedule: Schedule) -> Programs:
    """Queue every program of the render (traced here, compiled in worker threads) in the
    order a chunk uses them, and wait for them."""
    q, s = _Queue(setup, schedule), setup
    n = s.n_dev
    compacts = s.compact_zeros is not None and s.depth >= 1
    camera_widths = schedule.widths(schedule.camera)
    primary, made = {}, {}
    for w in camera_widths[::-1]:  # one by one first: the two largest compiles start together
        primary[w], made[w] = program_for(primary_program(w == 1, n), s.frame.view, s.chunk)
    rays, bounce = made[camera_widths[0]]
    widths = _level_widths(schedule, setup, compacts)
    if camera_widths == (PACKET,) and 1 in (*widths[0], *widths[1]):
        # The traversal of rays one by one first: the two largest compiles start together.
        q.tracer(1, Rays(*(rays.dx for _ in Rays._fields)), s.zeros)
    camera = {}
    for w in camera_widths[::-1]:
        camera[w], hits = q.tracer(w, made[w][0], s.zeros)
    probes = _probes(q, schedule, made, hits, bounce)
    shaded, next_bounce, _ = _shaded(q, bounce, hits, s.zeros)
    full = _level_stage(q, shaded, widths, s.zeros)
    compact = _compact_stage(q, next_bounce) if compacts else None
    add_kind = None
    if s.frame.transmission is not None:
        z = s.zeros
        add_kind, _ = program_for(merge_program(KIND_SPEC, n), z.kind, z.kind, z.root)
    pending = Programs(primary, camera, probes, full, compact, add_kind)
    return _resolve(pending)


def _compact_stage(q: _Queue, bounce) -> CompactStage:
    """Queue the compact chunk's programs: ``bounce`` is a full chunk's reflected rays."""
    s, n = q.setup, q.setup.n_dev
    zeros = s.compact_zeros
    compact, (bounce, tmin, _, lanes) = program_for(
        compact_program(s.capacity, n), bounce, s.zeros.root
    )
    rays = Rays(*bounce.o, *bounce.d, tmin, zeros.far)
    _, hits = q.tracer(1, rays, zeros, s.compact_lanes)
    shaded, _, kind = _shaded(q, bounce, hits, zeros)
    shadow = (1,) if s.shadows and s.num_lights else ()
    stage = _level_stage(q, shaded, ((1,), shadow), zeros, s.compact_lanes)
    merge_color, _ = program_for(merge_program(SPLIT3, n), s.zeros.color, zeros.color, lanes)
    merge_kind, _ = program_for(merge_program(KIND_SPEC, n), s.zeros.kind, kind, lanes)
    return CompactStage(compact, stage, merge_color, merge_kind)


def _resolve(pending):
    """``pending`` with each compile's future replaced by its compiled program."""
    if isinstance(pending, Future):
        return finish(pending)
    if isinstance(pending, dict):
        return {k: _resolve(v) for k, v in pending.items()}
    if isinstance(pending, tuple) and hasattr(pending, "_fields"):
        return type(pending)(*(_resolve(v) for v in pending))
    return pending
