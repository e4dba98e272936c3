"""One chunk's recursion, level by level, queued from Python: trace the level's rays, shade
the hits, trace each light's shadow rays and add its direct light, composite the level into
the pixels, then trace the reflected rays (and, where some material transmits, the refracted
rays) for the next level.

Paths are followed depth first: a level's reflected rays and everything below them, then its
refracted rays and everything below those. A scene without transmission has one path per
pixel, traced exactly as before refraction existed (the same programs in the same order).

The one wait per level: after queueing its shadow passes, how many of its hits reflect (and
refract) a ray, per device. None: that branch's deeper levels are dark and not traced. Few:
the rays move to the compact chunk (:class:`~jaxrt.renderer.stages.CompactStage`), where they
and every deeper level below them run over fewer lanes; their colour and statistics are added
back when their branch ends.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np

from ..traverse import Rays
from ._state import PACKET, Bounce, ChunkOut, Frame, KindOut, Pass, Zeros, next_level
from .probes import Coherence
from .schedule import Choice, Schedule
from .stages import Programs, Stage


class Chunks(NamedTuple):
    """What every chunk's recursion reads: the programs, the schedule, the replicated
    inputs, the full and compact chunks' zeros, and the render's static settings."""

    programs: Programs
    schedule: Schedule
    frame: Frame
    zeros: Zeros
    compact_zeros: Zeros | None
    capacity: int  # the compact chunk's lanes per device
    depth: int
    shadows: bool
    through_glass: int  # transmissive surfaces a shadow ray may pass (0: glass is opaque)
    flags: tuple  # replicated bools: closest hit, any hit
    light_ids: tuple  # replicated int32 per light


class _Level(NamedTuple):
    """Where the recursion is: the stage its level runs in, the level's rays and hits, the
    chunk's zeros, (in the compact chunk) each compact lane's place in the full one, the
    level's number and whether its rays were refracted (their kind: the last bounce's)."""

    stage: Stage
    bounce: Bounce
    hits: Pass
    zeros: Zeros
    lanes: jax.Array | None
    level: int = 0
    refracted: bool = False


@dataclasses.dataclass
class _Sink:
    """Where a branch of paths adds its colour and its shadow rays' statistics: the full
    chunk's, or (for a branch moved to the compact chunk) its own, added back at its end.
    ``lights``: per light, the shadow rays at hits of primary and reflected rays;
    ``refracted``: per refraction level reached, per light, those at refracted rays' hits."""

    zeros: Zeros
    color: jax.Array
    lights: list
    refracted: dict

    @classmethod
    def empty(cls, zeros: Zeros, lights: int) -> _Sink:
        return cls(zeros, zeros.color, [zeros.kind] * lights, {})

    def group(self, level: int, refracted: bool) -> list:
        """The per-light statistics that the shadow rays of a level's hits add to."""
        if not refracted:
            return self.lights
        return self.refracted.setdefault(level, [self.zeros.kind] * len(self.lights))


@dataclasses.dataclass
class _Run:
    """One chunk's recursion: its settings, per level the statistics of the reflected
    (primary at 0) and refracted rays (None until a path reaches it), the packet counters of
    its passes, the scheduler's choices, and the camera hits' chosen packet widths."""

    c: Chunks
    traced: list
    refracted: list
    passes: list
    choices: list
    chosen: tuple = (1, 1)

    def add_kind(self, at: _Level, kind: KindOut) -> None:
        """Add a level's ray-kind statistics into its slot."""
        slots = self.refracted if at.refracted else self.traced
        k = at.level - 1 if at.refracted else at.level
        have = slots[k]
        if at.lanes is not None:  # from the compact chunk
            base = self.c.zeros.kind if have is None else have
            slots[k] = self.c.programs.compact.merge_kind(base, kind, at.lanes)
        else:
            add = self.c.programs.add_kind  # (same shapes: the lanes argument is not read)
            slots[k] = kind if have is None else add(have, kind, self.c.zeros.root)


def render_chunk(c: Chunks, chunk) -> tuple[ChunkOut, list, list]:
    """Queue one chunk's passes; its :class:`ChunkOut`, the packet counters of its tracing
    passes in order (for the progress bar), and the scheduler's choices for it
    (:class:`~jaxrt.renderer.schedule.Choice`)."""
    pr, z = c.programs, c.zeros
    refracts = pr.full.refract is not None
    run = _Run(c, [None] * (c.depth + 1), [None] * (c.depth if refracts else 0), [], [])
    bounce, hits = _camera_rays(c, chunk, run.choices)
    run.passes.append(hits.packets)
    sink = _Sink.empty(z, len(c.light_ids) if c.shadows else 0)
    _path(run, _Level(pr.full, bounce, hits, z, None), sink)
    fill = lambda slots: tuple(z.kind if k is None else k for k in slots)  # noqa: E731
    no_light = [z.kind] * len(sink.lights)
    refracted_shadow = tuple(
        tuple(sink.refracted.get(k + 1, no_light)) for k in range(len(run.refracted))
    )
    out = ChunkOut(
        sink.color, fill(run.traced), tuple(sink.lights), fill(run.refracted), refracted_shadow
    )
    return out, run.passes, run.choices


def _path(run: _Run, at: _Level, sink: _Sink) -> None:
    """Queue one level of a branch (shading, shadow passes, compositing), then its
    reflected and refracted branches down to the render's depth."""
    c = run.c
    f, stage = c.frame, at.stage
    prims = stage.hit(f.prims, at.hits.prim)
    point, nxt, kind, cast_ = stage.shade(f.surfaces, at.bounce, at.hits, prims)
    if stage.refract is not None:
        args = (f.transmission, f.surfaces, at.bounce, at.hits, prims, point, nxt)
        nxt, origin_t, nxt_t, cast_ = stage.refract(*args)
    run.add_kind(at, kind)
    if at.level == 0:
        run.chosen = _camera_hits_widths(c, at, point, nxt, run.choices)
    in_full = at.lanes is None
    compacts = c.compact_zeros is not None and c.depth >= 1
    shadow_w = c.schedule.width_at(at.level, compacts, run.chosen[1]) if in_full else 1
    reflect_w = c.schedule.width_at(at.level, compacts, run.chosen[0]) if in_full else 1
    lights = sink.group(at.level, at.refracted)
    # The leaves the points' rays start in, where rays one by one leave them (the last
    # level's reflections are not traced).
    last = at.level == c.depth
    from_points = (bool(lights) and shadow_w == 1) or (not last and reflect_w == 1)
    start = at.zeros.root
    if stage.locate is not None and from_points:
        start = stage.locate(f.tree, point.origin)
    direct = _lights(c, at, point, start, shadow_w, lights, run.passes)
    sink.color = stage.composite(f.sky, point, at.bounce, direct, sink.color)
    if last:
        return
    cast_ = np.asarray(cast_).reshape(-1, 2 if stage.refract is not None else 1)
    if cast_[:, 0].any():  # else no reflected ray: this branch's deeper levels are dark
        reflected = next_level(point.origin, nxt, at.zeros.far)
        _branch(run, at, sink, reflected, cast_[:, 0], start, reflect_w)
    if stage.refract is not None and cast_[:, 1].any():
        start_t = at.zeros.root
        if stage.locate is not None and reflect_w == 1:
            start_t = stage.locate(f.tree, origin_t)
        refracted = next_level(origin_t, nxt_t, at.zeros.far)
        _branch(run, at, sink, refracted, cast_[:, 1], start_t, reflect_w, True)


def _branch(
    run: _Run, at: _Level, sink: _Sink, rays, cast_, start, width: int, refracted=False
) -> None:
    """Trace the next level's rays of a branch, ``rays`` (their :class:`Bounce` and
    :class:`Rays`) of which each device casts ``cast_``, in packets of ``width``, and follow
    them; in the compact chunk (one by one) from the first level of the branch whose rays all
    fit in it."""
    c = run.c
    pr, f = c.programs, c.frame
    bounce, traced = rays
    stage, zeros, lanes, into = at.stage, at.zeros, at.lanes, sink
    trace = stage.reflected.get(width)
    if lanes is None and pr.compact is not None and cast_.max() <= c.capacity:
        kind = "refracted" if refracted else "reflected"
        why = f"level {at.level + 1} ({kind}): at most {cast_.max()} rays per device, "
        run.choices.append(Choice("compaction", True, why + f"room for {c.capacity}"))
        zeros = c.compact_zeros
        bounce, tmin, start, lanes = pr.compact.compact(bounce, start)
        traced = Rays(*bounce.o, *bounce.d, tmin, zeros.far)
        into = _Sink.empty(zeros, len(sink.lights))
        stage = pr.compact.stage
        trace = stage.reflected[1]
    hits = trace(f.tree, f.prims.rows, traced, c.flags[0], start)
    run.passes.append(hits.packets)
    _path(run, _Level(stage, bounce, hits, zeros, lanes, at.level + 1, refracted), into)
    if into is not sink:  # the compact branch's colour and shadow statistics, added back
        merge = pr.compact
        sink.color = merge.merge_color(sink.color, into.color, lanes)
        lights = zip(sink.lights, into.lights, strict=True)
        sink.lights[:] = [_merge(c, a, b, lanes) for a, b in lights]
        for level, part in into.refracted.items():
            group = sink.group(level, True)
            group[:] = [_merge(c, a, b, lanes) for a, b in zip(group, part, strict=True)]


def _camera_rays(c: Chunks, chunk, choices: list):
    """The chunk's camera pass: (the rays' bounce, their hits). Fixed, or the
    sample's tiles traced first one by one, measured, and the rest traced the way the
    measure chose (:mod:`.probes`; the sample's hits kept beside the rest's)."""
    pr, f = c.programs, c.frame
    closest, root = c.flags[0], c.zeros.root
    mode = c.schedule.camera
    if mode.width is not None:
        choices.append(c.schedule.decide("camera_packets"))
        rays, bounce = pr.primary[mode.width](f.view, chunk)
        return bounce, pr.camera[mode.width](f.tree, f.prims.rows, rays, closest, root)
    p = pr.probes
    rays, bounce = pr.primary[1](f.view, chunk)
    sample = pr.camera[1](f.tree, f.prims.rows, p.sample_own(rays), closest, root)
    (measured,) = Coherence.of(p.camera(sample.prim, (bounce.active,), bounce.d))
    choices.append(c.schedule.decide("camera_packets", measured))
    width = PACKET if choices[-1].value else 1
    if width == PACKET:
        rays, bounce = pr.primary[PACKET](f.view, chunk)
    rest = (p.rest_shared if width == PACKET else p.rest_own)(rays)
    hits = pr.camera[width](f.tree, f.prims.rows, rest, closest, root)
    return bounce, p.select(sample, hits)


def _camera_hits_widths(c: Chunks, at: _Level, point, nxt, choices: list) -> tuple[int, int]:
    """The widths of the camera hits' reflected and shadow rays, fixed or from what the
    hits measure (:mod:`.probes`): the reflecting hits and their reflected directions; every
    hit, whose shadow rays run towards the lights."""
    s = c.schedule
    measured = (None, None)
    if None in (s.reflection.width, s.shadow.width):
        probe = c.programs.probes.hits
        measured = Coherence.of(probe(at.hits.prim, (nxt.active, point.hit), nxt.d))
    choices.append(s.decide("reflection_packets", measured[0]))
    choices.append(s.decide("shadow_packets", measured[1]))
    return tuple(PACKET if ch.value else 1 for ch in choices[-2:])


def _merge(c: Chunks, full, compact, lanes):
    """A ray kind's statistics from the compact chunk added into the full chunk's."""
    return c.programs.compact.merge_kind(full, compact, lanes)


def _lights(c: Chunks, at: _Level, point, start, width: int, lights: list, passes: list):
    """Each light's direct light at the level's hits, its shadow rays (in packets of
    ``width``) traced first; each light's shadow statistics are added into ``lights``."""
    f, stage = c.frame, at.stage
    direct = at.zeros.color
    for i, light_id in enumerate(c.light_ids):
        if not c.shadows:
            direct = stage.light(f.lights, point, light_id, direct)
            continue
        shadow_rays = stage.shadow_rays[width](f.lights, point, light_id)
        if c.through_glass:
            hits, carried = _through_glass(c, at, shadow_rays, width, start, passes)
            args = (f.lights, point, light_id, direct, hits, lights[i], carried)
            direct, lights[i] = stage.light(*args)
            continue
        hits = stage.shadow[width](f.tree, f.prims.rows, shadow_rays, c.flags[1], start)
        passes.append(hits.packets)
        direct, lights[i] = stage.light(f.lights, point, light_id, direct, hits, lights[i])
    return direct


def _through_glass(c: Chunks, at: _Level, rays, width: int, start, passes: list):
    """One light's shadow rays traced to their nearest hit again and again, each time on
    past a transmissive surface, at most ``c.through_glass`` times; (the sum of their passes,
    the light each ray carries to its point)."""
    f, stage = c.frame, at.stage
    carried, summed = at.zeros.one, at.zeros.no_pass()
    for crossing in range(c.through_glass + 1):
        hits = stage.shadow[width](f.tree, f.prims.rows, rays, c.flags[0], start)
        passes.append(hits.packets)
        last = c.flags[crossing == c.through_glass]  # True: no more crossings allowed
        args = (f.transmission, f.surfaces, f.prims.material, rays, hits, carried, summed, last)
        tmin, carried, summed, going = stage.glass_shadow[width](*args)
        if not np.asarray(going).any():
            break
        rays = rays._replace(tmin=tmin)
    return summed, carried
