"""One chunk's recursion, level by level, queued from Python: trace the level's rays, shade
the hits, trace each light's shadow rays and add its direct light, composite the level into
the pixels, then trace the reflected rays for the next level.

The one wait per level: after queueing its shadow passes, how many of its hits reflect a ray
(per device). None: the deeper levels are dark and not traced. Few: the reflected rays move
to the compact chunk (:class:`~jaxrt.renderer.stages.CompactStage`), where they and every
deeper level run over fewer lanes; their colour and statistics are added back at the end.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from ..traverse import Rays
from ._state import PACKET, Bounce, ChunkOut, Frame, Pass, Zeros, next_level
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
    flags: tuple  # replicated bools: closest hit, any hit
    light_ids: tuple  # replicated int32 per light


class _Level(NamedTuple):
    """Where the recursion is: the stage its level runs in, the level's rays and hits, the
    chunk's zeros, and (in the compact chunk) each compact lane's place in the full one."""

    stage: Stage
    bounce: Bounce
    hits: Pass
    zeros: Zeros
    lanes: jax.Array | None


def render_chunk(c: Chunks, chunk) -> tuple[ChunkOut, list, list]:
    """Queue one chunk's passes; its :class:`ChunkOut`, the packet counters of its tracing
    passes in order (for the progress bar; None for a pass not needed), and the scheduler's
    choices for it (:class:`~jaxrt.renderer.schedule.Choice`)."""
    pr, f, z = c.programs, c.frame, c.zeros
    closest = c.flags[0]
    choices = []
    bounce, hits = _camera_rays(c, chunk, choices)
    passes, traced = [hits.packets], []
    lights = [z.kind] * (len(c.light_ids) if c.shadows else 0)
    full = None  # the full chunk's colour and light statistics, once compact
    color = z.color
    at = _Level(pr.full, bounce, hits, z, None)
    compacts = c.compact_zeros is not None and c.depth >= 1
    for level in range(c.depth + 1):
        stage = at.stage
        prims = stage.hit(f.prims, at.hits.prim)
        point, nxt, kind, cast_ = stage.shade(f.surfaces, at.bounce, at.hits, prims)
        reflected, reflected_rays = next_level(point, nxt, at.zeros.far)
        traced.append(kind if at.lanes is None else _merge_kind(c, z.kind, kind, at.lanes))
        if level == 0:
            chosen = _camera_hits_widths(c, at, point, nxt, choices)
        in_full = at.lanes is None
        shadow_w = c.schedule.width_at(level, compacts, chosen[1]) if in_full else 1
        reflect_w = c.schedule.width_at(level, compacts, chosen[0]) if in_full else 1
        # The leaves the points' rays start in, where rays one by one leave them (the last
        # level's reflections are not traced).
        from_points = (bool(lights) and shadow_w == 1) or (level < c.depth and reflect_w == 1)
        start = at.zeros.root
        if stage.locate is not None and from_points:
            start = stage.locate(f.tree, point.origin)
        direct = _lights(c, at, point, start, shadow_w, lights, passes)
        color = stage.composite(f.sky, point, at.bounce, direct, color)
        if level == c.depth:
            break
        cast_ = np.asarray(cast_)  # reflected rays cast, per device
        if not cast_.any():  # no reflected ray: the deeper levels are dark
            skipped = c.depth - level
            traced += [z.kind] * skipped
            passes += [None] * (skipped * (1 + len(lights)))
            break
        # The next level: the reflected rays, in the compact chunk (one by one) from the
        # first level whose reflected rays all fit in it.
        trace = stage.reflected.get(reflect_w)
        if in_full and pr.compact is not None and cast_.max() <= c.capacity:
            why = f"level {level + 1}: at most {cast_.max()} rays per device, room for {c.capacity}"
            choices.append(Choice("compaction", True, why))
            cz = c.compact_zeros
            reflected, tmin, start, lanes = pr.compact.compact(reflected, start)
            reflected_rays = Rays(*reflected.o, *reflected.d, tmin, cz.far)
            full = (color, lights)
            color, lights = cz.color, [cz.kind] * len(lights)
            at = _Level(pr.compact.stage, at.bounce, at.hits, cz, lanes)
            trace = at.stage.reflected[1]
        hits = trace(f.tree, f.prims.rows, reflected_rays, closest, start)
        passes.append(hits.packets)
        at = at._replace(bounce=reflected, hits=hits)
    if full is not None:  # the compact levels' colour and shadow statistics, added back
        merge = pr.compact
        color = merge.merge_color(full[0], color, at.lanes)
        lights = [_merge_kind(c, a, b, at.lanes) for a, b in zip(full[1], lights, strict=True)]
    return ChunkOut(color, tuple(traced), tuple(lights)), passes, choices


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


def _merge_kind(c: Chunks, full, compact, lanes):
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
        hits = stage.shadow[width](f.tree, f.prims.rows, shadow_rays, c.flags[1], start)
        passes.append(hits.packets)
        direct, lights[i] = stage.light(f.lights, point, light_id, direct, hits, lights[i])
    return direct
