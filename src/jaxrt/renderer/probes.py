"""What the scheduler measures of the rays at hand: per 8x8 tile, how often neighbouring rays
hit different primitives, and how far the rays' directions spread.

Both are properties of rays, not of a scene: a tile whose 64 rays hit one primitive walks the
tree as one packet would, whatever the scene holds; a tile whose neighbouring rays hit
different primitives (or some hit and some miss) makes a packet walk the union of their paths,
and rays that fan out (reflected off a curved surface, or shadow rays from one light towards
points far apart in depth) part early. The measures cost a few passes over a chunk's lanes (no
sort, no gather). A level's hits are measured at the wait the level has anyway; camera rays
are measured on a sample of tiles traced first one by one, whose hits are kept
(:func:`select_program` puts them beside the rest of the pass).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..camera import TILE
from ..traverse import Rays
from ._state import PASS_SPEC, RAYS_SPEC, SPLIT, Pass
from .compile import program

#: Camera rays are probed on one tile in this many (every device's rows ``0, N, 2N...``):
#: enough tiles to measure (512 per device at 1024x1024), few enough that the rest of the pass
#: is traced the way the sample chose. The sample is traced one by one: in packets it would
#: be a few packets per slot, and the pass would last as long as its slowest packets.
PROBE_EVERY = 16

#: A level's hits (whose reflected and shadow rays are measured) on one tile in this many:
#: 2048 tiles per device at 1024x1024, a quarter of the measure's passes over the lanes.
HITS_EVERY = 4


class Coherence(NamedTuple):
    """The measures of a pass's rays, summed over a chunk's tiles (the host sums the devices').

    Attributes:
        tiles: tiles with at least one pair of neighbouring rays cast.
        edges: the share of neighbouring pairs (across and down) that hit different
            primitives (a miss counts as one more primitive), summed over those tiles.
        spread: ``1 - |sum of directions| / rays`` (0: parallel rays), summed over the tiles
            with a ray.
        rays: the rays measured.
        busy: tiles with a ray that hit a primitive (the tiles a pass of packets has work
            in).
        total: the tiles sampled, cast or not.
    """

    tiles: float
    edges: float
    spread: float
    rays: float
    busy: float
    total: float

    @classmethod
    def of(cls, device_rows) -> tuple[Coherence, ...]:
        """The chunk's measures, one per mask, from the devices' rows (n_dev, masks, 7)."""
        totals = np.asarray(device_rows, np.float64).sum(axis=0)
        return tuple(
            cls(float(t[0]), float(t[1]), float(t[3] / max(t[4], 1)), *map(float, t[[2, 5, 6]]))
            for t in totals
        )

    @property
    def edge_share(self) -> float:
        """The mean share of neighbouring rays that hit different primitives, per tile."""
        return self.edges / self.tiles if self.tiles else 0.0

    @property
    def busy_share(self) -> float:
        """The share of the sampled tiles that have a ray hitting a primitive."""
        return self.busy / self.total if self.total else 0.0

    def describe(self, spread: bool = True, busy: bool = True) -> str:
        """The measures in words (with the directions' ``spread``, the ``busy`` tiles)."""
        text = f"{self.edge_share:.3f} of neighbouring rays hit different primitives"
        if busy:
            text += f", {self.busy_share:.2f} of the tiles with a hit"
        if spread:
            text += f", directions spread {self.spread:.2g}"
        return f"{text} ({int(self.rays)} rays)"


@functools.cache
def coherence_program(every: int, n_devices: int):
    """The measures of the rays each mask marks, on every ``every``-th row of a device's share
    only: (prim, masks, directions), each of (P, 64) -> (1, len(masks), 7) per device: per
    mask, tiles measured, their edge shares, rays, spreads summed, tiles with a ray, tiles with
    a ray that hit a primitive, tiles."""

    def body(prim, masks, d):
        prim, d = prim[::every], tuple(a[::every] for a in d)
        return jnp.stack([_measures(prim, m[::every], d) for m in masks])[None]

    return program(body, (SPLIT, SPLIT, (SPLIT,) * 3), SPLIT)


def _measures(prim, mask, d):
    """One mask's measures of a chunk (see :func:`coherence_program`), (7,)."""
    rows = prim.shape[0]
    m = mask.reshape(rows, TILE, TILE)
    p = jnp.where(mask, prim, -1).reshape(rows, TILE, TILE)
    # Neighbouring pairs across (x) and down (y) the tile, both rays cast.
    across = m[:, :, 1:] & m[:, :, :-1]
    down = m[:, 1:, :] & m[:, :-1, :]
    pairs = across.sum((1, 2)) + down.sum((1, 2))
    differ = (across & (p[:, :, 1:] != p[:, :, :-1])).sum((1, 2))
    differ += (down & (p[:, 1:, :] != p[:, :-1, :])).sum((1, 2))
    measured = pairs > 0
    share = jnp.where(measured, differ / jnp.maximum(pairs, 1), 0.0)
    # How parallel each tile's rays run: the length of their mean direction.
    cast = mask.sum(1)
    mean = [jnp.where(mask, a, 0.0).sum(1) / jnp.maximum(cast, 1) for a in d]
    spread = 1.0 - jnp.sqrt(mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2)
    with_ray = cast > 0
    row = [
        measured.sum(),
        share.sum(),
        cast.sum(),
        jnp.where(with_ray, spread, 0.0).sum(),
        with_ray.sum(),
        (p >= 0).any((1, 2)).sum(),
        jnp.asarray(rows),
    ]
    return jnp.stack([jnp.asarray(x, jnp.float32) for x in row])


def _sampled(rows: int):
    """(rows, 1): the rows of the sample, every :data:`PROBE_EVERY`-th of a device's share."""
    return jnp.arange(rows)[:, None] % PROBE_EVERY == 0


@functools.cache
def sample_program(keep: bool, n_devices: int):
    """Rays of the sample's rows only (``keep``), or of every row but those; the others not
    cast (near end +inf): rays -> rays."""

    def body(rays: Rays):
        cast = _sampled(rays.tmin.shape[0])
        return rays._replace(tmin=jnp.where(cast if keep else ~cast, rays.tmin, jnp.inf))

    return program(body, (RAYS_SPEC,), RAYS_SPEC)


@functools.cache
def select_program(n_devices: int):
    """A pass's hits and counters from its sample's (the sample's rows) and the rest's (the
    others); their packet counters added: (sample, rest) -> :class:`Pass`."""

    def body(sample: Pass, rest: Pass):
        rows = sample.t.shape[0]
        pick = functools.partial(jnp.where, _sampled(rows))
        stats = None
        if sample.stats is not None:
            stats = type(sample.stats)(*map(pick, sample.stats, rest.stats))
        return Pass(
            pick(sample.t, rest.t),
            pick(sample.prim, rest.prim),
            stats,
            sample.packets + rest.packets,
        )

    return program(body, (PASS_SPEC, PASS_SPEC), PASS_SPEC)
