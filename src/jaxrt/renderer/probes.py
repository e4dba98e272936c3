"""What the scheduler measures of the rays at hand: per 8x8 tile, how often neighbouring rays
hit different primitives, and how far the rays' directions spread.

Both are properties of rays, not of a scene: a tile whose 64 rays hit one primitive walks the
tree as one packet would, whatever the scene holds; a tile whose neighbouring rays hit
different primitives (or some hit and some miss) makes a packet walk the union of their paths.
The measures cost a few passes over a chunk's lanes (no sort, no gather), and come back to the
host at the wait a level has anyway (or, for camera rays, after a probe of a sample of tiles).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..camera import TILE
from ..traverse import Rays
from ._state import RAYS_SPEC, SPLIT
from .compile import program

#: Camera rays are probed on one tile in this many (every device's rows ``0, N, 2N...``):
#: enough tiles to measure (512 per device at 1024x1024), few enough that the probe costs a
#: small share of the pass it decides.
PROBE_EVERY = 16


class Coherence(NamedTuple):
    """The measures of a pass's rays, summed over a chunk's tiles (the host sums the devices').

    Attributes:
        tiles: tiles with at least one pair of neighbouring rays cast.
        edges: the share of neighbouring pairs (across and down) that hit different
            primitives (a miss counts as one more primitive), summed over those tiles.
        spread: ``1 - |sum of directions| / rays`` (0: parallel rays), summed over the tiles
            with a ray.
        rays: the rays measured.
    """

    tiles: float
    edges: float
    spread: float
    rays: float

    @classmethod
    def of(cls, device_rows) -> Coherence:
        """The chunk's measures from the devices' rows, (n_dev, 5)."""
        total = np.asarray(device_rows, np.float64).sum(axis=0)
        return cls(
            float(total[0]), float(total[1]), float(total[3] / max(total[4], 1)), float(total[2])
        )

    @property
    def edge_share(self) -> float:
        """The mean share of neighbouring rays that hit different primitives, per tile."""
        return self.edges / self.tiles if self.tiles else 0.0

    def describe(self) -> str:
        return (
            f"{self.edge_share:.3f} of neighbouring rays hit different primitives, "
            f"directions spread {self.spread:.2g} ({int(self.rays)} rays)"
        )


@functools.cache
def coherence_program(every: int, n_devices: int):
    """The measures of the rays ``mask`` marks (those of every ``every``-th row only):
    (prim, mask, directions) of (P, 64) -> (1, 5) per device: tiles measured, their edge
    shares, rays, spreads summed, tiles with a ray."""

    def body(prim, mask, d):
        rows = prim.shape[0]
        if every > 1:
            mask = mask & (jnp.arange(rows)[:, None] % every == 0)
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
        ]
        return jnp.stack([jnp.asarray(x, jnp.float32) for x in row])[None]

    return program(body, (SPLIT, SPLIT, (SPLIT,) * 3), SPLIT)


@functools.cache
def sample_program(n_devices: int):
    """Rays of every :data:`PROBE_EVERY`-th row of each device's share, the others not cast
    (near end +inf): rays -> rays."""

    def body(rays: Rays):
        rows = rays.tmin.shape[0]
        keep = jnp.arange(rows)[:, None] % PROBE_EVERY == 0
        return rays._replace(tmin=jnp.where(keep, rays.tmin, jnp.inf))

    return program(body, (RAYS_SPEC,), RAYS_SPEC)
