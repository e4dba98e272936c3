"""The scheduler: every tunable of a render, and each choice it makes with its reason.

A frame is a recipe of passes (camera rays; per level, each light's shadow rays and the
reflected rays). For each pass the scheduler picks how its rays are traced: in 8x8 packets
(one tree walk per tile, its rays tested together) or one by one (each ray its own walk, lanes
refilled as rays finish), and whether sparse deep levels move to a compact chunk. A choice the
caller fixed (``camera_packets=True`` ...) is kept. Otherwise, from
:data:`CAMERA_PACKETS_FROM` pixels on, each chunk measures its rays (:mod:`.probes`): camera
rays on one tile in 16, traced first one by one (their hits kept), then the camera hits'
reflected rays and shadow rays on one tile in 4 (the choice serves every light). Packets
where neighbouring rays hit the same primitive and run side by side, and (camera rays) where
enough tiles have work (:func:`rule`);
deeper levels follow the camera hits' choice while they are dense (see
:meth:`Schedule.width_at`). What was chosen, and why, is ``result.schedule``
(:class:`Choice` per kind of pass).

The measurements behind each constant are in ``docs/performance.md``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ..scene import Scene
from ._state import PACKET
from .options import RenderOptions

#: Images of at least this many pixels may trace rays in 8x8 packets by default: the one
#: static choice. Below it one traversal program, compiled once, traces every ray of the frame
#: (a packet traversal is a compile of its own, about 2 s cold), and packets' gain is small on
#: few pixels. From it on, each pass whose option is None is traced as its rays say.
CAMERA_PACKETS_FROM = 512 * 512

#: A kind of pass goes in packets where at most this share of neighbouring rays in a tile
#: hit different primitives (a miss counting as one): a packet walks the union of its rays'
#: paths and tests every ray on every leaf of it, which pays while the rays share their way
#: and loses once a tile's rays part for different primitives. Camera rays are measured on
#: the sampled tiles; the camera hits' reflected rays on the reflecting hits, their shadow
#: rays on every hit (points side by side on one surface send rays that run together).
CAMERA_EDGES = 0.045
REFLECTION_EDGES = 0.03
SHADOW_EDGES = 0.03

#: Camera rays go in packets only where at least this share of the tiles has a ray that hits
#: something: a chunk's packet slots hold 64 tiles each over the pass, and with few tiles of
#: work per slot the pass lasts as long as its slowest packets (rays one by one refill their
#: lanes ray by ray and do not wait so).
CAMERA_BUSY = 0.25

#: Reflected rays go in packets only where their directions spread at most this much in a
#: tile (``1 - |mean direction|``): rays that fan out (off small curved mirrors) part in the
#: tree within a few nodes, whatever primitive they left.
REFLECTION_SPREAD = 0.08


class Rule(NamedTuple):
    """When a kind of pass goes in packets: at most ``edges`` of neighbouring rays on
    different primitives, at least ``busy`` of the tiles with a hit, and a spread of the
    directions of at most ``spread``."""

    edges: float
    busy: float = 0.0
    spread: float = float("inf")

    def allows(self, measured) -> bool:
        """Whether rays that measure ``measured`` (a
        :class:`~jaxrt.renderer.probes.Coherence`) go in packets."""
        return (
            measured.edge_share <= self.edges
            and measured.busy_share >= self.busy
            and measured.spread <= self.spread
        )

    def describe(self) -> str:
        """The rule in words."""
        text = f"packets up to {self.edges}"
        if self.busy:
            text += f", from {self.busy} of the tiles with a hit"
        if self.spread != float("inf"):
            text += f", a spread up to {self.spread}"
        return text


def rule(name: str) -> Rule:
    """A kind of pass's rule (the module's thresholds, as they are now)."""
    return {
        "camera_packets": Rule(CAMERA_EDGES, busy=CAMERA_BUSY),
        "reflection_packets": Rule(REFLECTION_EDGES, spread=REFLECTION_SPREAD),
        "shadow_packets": Rule(SHADOW_EDGES),
    }[name]


#: A level whose reflected rays number at most this fraction of a chunk's lanes on every
#: device goes, with every level below it, into a chunk this many times smaller: the shading
#: programs run over every lane of a chunk, cast or not, so a sparse deep level would cost as
#: much shading as the camera rays' level.
COMPACT_FRACTION = 4

#: Rays traced one by one in flight per device, at most (more leave a pass's tail to few busy
#: lanes, fewer pay a loop step's fixed cost over few rays).
PER_RAY_LANES = 2048


def lanes(width: int, rays: int, slots: int) -> int:
    """Rays in flight per device in a traversal of packets of ``width`` rays, for a chunk of
    ``rays`` rays per device: packets of 64 keep ``rays / 64`` within [512, ``slots`` * 64],
    rays one by one ``rays / 16`` within [512, :data:`PER_RAY_LANES`] (and ``slots`` * 64).

    Fewer lanes than that leave a loop step's fixed cost to few rays; more leave the pass's
    tail to few busy slots.
    """
    if width == 1:
        n = min(max(8 * PACKET, rays // 16), PER_RAY_LANES, slots * PACKET)
    else:
        n = min(max(8 * PACKET, rays // 64), slots * PACKET)
    return int(n - n % PACKET)


class Choice(NamedTuple):
    """One choice of the scheduler: what (``name``: camera_packets, reflection_packets,
    shadow_packets, compaction), the value taken, and why."""

    name: str
    value: bool
    why: str


class Mode(NamedTuple):
    """How a kind of pass is traced: ``width`` 64 (8x8 packets) or 1 (one by one), or None:
    chosen per chunk, by tracing a sample of its rays both ways (both programs compiled);
    ``why``, the static reason."""

    width: int | None
    why: str


def _width(packets: bool) -> int:
    return PACKET if packets else 1


@dataclasses.dataclass(frozen=True)
class Schedule:
    """How a frame's passes are traced.

    Attributes:
        camera, reflection, shadow: the :class:`Mode` of the camera rays, of the camera
            hits' reflected rays and of their shadow rays.
        compact: sparse deep levels may move to a compact chunk (:data:`COMPACT_FRACTION`).
        compact_why: the reason.
    """

    camera: Mode
    reflection: Mode
    shadow: Mode
    compact: bool
    compact_why: str

    def widths(self, mode: Mode) -> tuple[int, ...]:
        """The packet widths a kind of pass may take (the programs to compile)."""
        return (PACKET, 1) if mode.width is None else (mode.width,)

    def mode(self, name: str) -> Mode:
        """The :class:`Mode` of a kind of pass by its option's name."""
        return {
            "camera_packets": self.camera,
            "reflection_packets": self.reflection,
            "shadow_packets": self.shadow,
        }[name]

    def decide(self, name: str, measured=None) -> Choice:
        """The choice for one chunk's pass of kind ``name`` ("camera_packets",
        "reflection_packets" or "shadow_packets"): fixed, or from what its rays measure
        (``measured``, a :class:`~jaxrt.renderer.probes.Coherence`; None where the chunk had
        no such rays): packets where neighbouring rays hit the same primitives, up to
        the thresholds above."""
        mode = self.mode(name)
        if mode.width is not None:
            return Choice(name, mode.width == PACKET, mode.why)
        if measured is None:
            return Choice(name, False, "chosen per chunk; no chunk had such rays")
        chosen = rule(name)
        busy = name == "camera_packets"  # the level's hits are all busy
        why = f"{measured.describe(spread=name == 'reflection_packets', busy=busy)}"
        return Choice(name, chosen.allows(measured), f"{why} ({chosen.describe()})")

    def width_at(self, level: int, compacts: bool, chosen: int) -> int:
        """The width of the shadow or reflected rays of level ``level``'s hits in the full
        chunk, where the camera hits' take ``chosen``. The reflections' hits are sparse, so
        their rays go one by one, except where the render compacts (``compacts``): then a
        level still in the full chunk was too dense for the compact one, and is dense enough
        for what the camera hits' took."""
        return chosen if level == 0 or compacts else 1


def plan(options: RenderOptions, scene: Scene) -> Schedule:
    """The schedule of a render of ``scene`` with (checked) ``options``: each option given is
    kept; an option left None is fixed where its passes cannot happen or the image is too
    small for packets (:data:`CAMERA_PACKETS_FROM`), and otherwise chosen per chunk."""
    pixels = options.width * options.height
    big = pixels >= CAMERA_PACKETS_FROM
    size = f"{options.width}x{options.height}"
    small = f"{size}: packets from {CAMERA_PACKETS_FROM} pixels"
    mirrors = bool(np.any(scene.materials.ks > 0))
    lit = options.shadows and scene.num_lights > 0

    def mode(given, possible: bool, none: str) -> Mode:
        if given is not None:
            return Mode(_width(bool(given)), "given")
        if not possible:
            return Mode(1, none)
        return Mode(None if big else 1, "chosen per chunk" if big else small)

    camera = mode(options.camera_packets, True, "")
    reflection = mode(
        options.reflection_packets,
        mirrors and options.max_depth > 0,
        "no reflected rays (no material reflects, or max_depth 0)",
    )
    shadow = mode(options.shadow_packets, lit, "no shadow rays")
    if options.compaction is not None:
        compact, why = bool(options.compaction), "given"
    else:
        compact = big and options.max_depth >= 2 and mirrors
        why = (
            f"{size}, max_depth {options.max_depth}, reflecting materials {mirrors} (compiled "
            f"from {CAMERA_PACKETS_FROM} pixels with two levels below the camera hits; a "
            f"level moves when its reflected rays fit in 1/{COMPACT_FRACTION} of the chunk)"
        )
    return Schedule(camera, reflection, shadow, compact, why)


def summarize(schedule: Schedule, chunks: list[list[Choice]]) -> tuple[Choice, ...]:
    """A frame's choices from each chunk's: per kind of pass, the chunks' common choice with
    the first chunk's reason, or (where chunks chose differently) the majority and the count;
    then compaction (the static choice, and the levels that moved)."""
    out = []
    for name in ("camera_packets", "reflection_packets", "shadow_packets"):
        per = [ch for chunk in chunks for ch in chunk if ch.name == name]
        if not per:  # no chunk got that far (nothing reflects before the first level ends)
            out.append(schedule.decide(name, None) if name != "camera_packets" else None)
            continue
        packets = sum(ch.value for ch in per)
        if packets in (0, len(per)):
            out.append(per[0])
        else:
            why = f"packets in {packets} of {len(per)} chunks; the first chunk: {per[0].why}"
            out.append(Choice(name, 2 * packets >= len(per), why))
    # A chunk's first move (paths through glass may move several subtrees of one chunk).
    moves = ([ch for ch in chunk if ch.name == "compaction"] for chunk in chunks)
    moved = [m[0] for m in moves if m]
    why = schedule.compact_why
    if schedule.compact:
        why += f"; moved in {len(moved)} of {len(chunks)} chunks"
        why += f" (the first: {moved[0].why})" if moved else ""
    out.append(Choice("compaction", schedule.compact, why))
    return tuple(ch for ch in out if ch is not None)


def describe(choices: tuple[Choice, ...]) -> str:
    """The choices, one line each (``jaxrt render --verbose``)."""
    return "\n".join(f"{c.name} = {c.value}: {c.why}" for c in choices)


def fixed_options(choices: tuple[Choice, ...]) -> dict[str, bool]:
    """The options that trace a render again as ``choices`` (a ``RenderResult.schedule``)
    say, with no probe, where every chunk chose alike: the same picture and statistics but
    on the camera probe's tiles, which the probe traced one by one.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
        >>> first = jaxrt.render(scene, width=16, height=16)
        >>> fixed_options(first.schedule)["camera_packets"]
        False
    """
    return {c.name: c.value for c in choices}
