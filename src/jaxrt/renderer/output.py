"""What a render hands back: :class:`RenderResult`, the chunks' colours put in image order
(or streamed to an EXR file as rows of tiles finish), and the statistics arrays filled chunk
by chunk.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from ..camera import TILE
from ..stats import KindStats, PacketCounts, RenderStats
from ..traverse import COUNTERS, Counters
from ..tree import TreeStats
from ._state import KindOut
from .schedule import Choice


@dataclasses.dataclass
class RenderResult:
    """What :func:`render` returns.

    Attributes:
        image: linear RGB, float32, shape (H, W, 3).
        timings: seconds: ``build`` (tree), ``compile`` (jit lowering and compilation, 0 when the
            compiled function was cached), ``execute`` (tracing and shading), ``total``.
        stats: with ``render(..., stats=True)``, the traversal statistics per ray kind
            (:class:`~jaxrt.stats.RenderStats`: ``primary``, ``reflections[k]``, with glass
            ``refractions[k]`` and ``refraction_shadow[k]``, ``shadow``,
            ``shadow_per_light[i]``, each with (H, W) counter arrays, rays per pixel, totals
            and packet counters); None otherwise.
        tree_stats: the acceleration structure's :class:`~jaxrt.tree.TreeStats`.
        rays: the rays cast (camera, reflected, refracted and shadow rays), with or without
            statistics.
        schedule: how the passes were traced: per kind of pass (camera_packets,
            reflection_packets, shadow_packets, compaction) a
            :class:`~jaxrt.renderer.schedule.Choice` with the value taken and why
            (:func:`~jaxrt.renderer.schedule.describe` prints them).

    In Jupyter a result shows as its image (sRGB).
    """

    image: np.ndarray
    timings: dict
    stats: RenderStats | None
    tree_stats: TreeStats
    rays: int
    schedule: tuple[Choice, ...] = ()

    def _repr_png_(self) -> bytes:
        """The image as PNG bytes (sRGB, 8 bits), for notebooks."""
        import io

        from PIL import Image

        from ..io.image import srgb_encode

        pixels = np.clip(np.round(srgb_encode(self.image) * 255.0), 0, 255).astype(np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(pixels, "RGB").save(buffer, format="PNG")
        return buffer.getvalue()


class HostKind(NamedTuple):
    """Host arrays of one ray kind, filled chunk by chunk in the chunks' layout: counters and
    rays (rows, 64) int32, packet counters (3,) int64. Without statistics: no counters, and
    ``rays`` is only their running total (int64 scalar)."""

    stats: Counters | None
    rays: np.ndarray
    packets: np.ndarray

    @classmethod
    def zeros(cls, shape, counted: bool = True) -> HostKind:
        if not counted:
            return cls(None, np.zeros((), np.int64), np.zeros(3, np.int64))
        return cls(
            Counters(*(np.zeros(shape, np.int32) for _ in COUNTERS)),
            np.zeros(shape, np.int32),
            np.zeros(3, np.int64),
        )

    def store(self, row: int, got: KindOut) -> None:
        """Copy one chunk's rows (and add its packet counters), from ``row`` on."""
        self.packets[...] += np.asarray(got.packets, np.int64).sum(axis=0)
        if self.stats is None:
            self.rays[...] += np.asarray(got.rays).sum(dtype=np.int64)
            return
        for dst, src in zip((*self.stats, self.rays), (*got.stats, got.rays), strict=True):
            src = np.asarray(src)
            dst[row : row + src.shape[0]] = src

    def kind(self, pixels) -> KindStats:
        """The :class:`KindStats` in image layout."""
        return KindStats(
            Counters(*(a.reshape(-1)[pixels] for a in self.stats)),
            self.rays.reshape(-1)[pixels],
            PacketCounts(*(int(x) for x in self.packets)),
        )

    @staticmethod
    def total(kinds: list[HostKind], pixels) -> KindStats:
        """The sum of several kinds (shadow rays: over the lights), in image layout."""

        def add(arrays):
            return functools.reduce(np.add, arrays).reshape(-1)[pixels]

        return KindStats(
            Counters(*(add([k.stats[c] for k in kinds]) for c in range(len(COUNTERS)))),
            add([k.rays for k in kinds]),
            PacketCounts(*(int(x) for x in sum(k.packets for k in kinds))),
        )


def no_rays(height: int, width: int) -> KindStats:
    """The statistics of a ray kind none of which was cast (read-only zero arrays)."""
    zero = np.broadcast_to(np.zeros((), np.int32), (height, width))
    return KindStats(Counters(*(zero for _ in COUNTERS)), zero, PacketCounts(0, 0, 0))


class Pixels:
    """Chunks' colours put in image order: into the whole frame, or (with ``lines``, a
    :class:`~jaxrt.io.image.ScanlineWriter`) into the rows of tiles not yet written, each row
    written to the file and dropped as soon as all its tiles are in; ``discard``: neither
    (another process writes)."""

    def __init__(self, width: int, height: int, lines=None, *, discard: bool = False):
        self.width, self.height, self.lines, self.discard = width, height, lines, discard
        self.tiles_x, self.tiles_y = -(-width // TILE), -(-height // TILE)
        self.frame = None
        if lines is None and not discard:
            self.frame = np.zeros((self.tiles_y, TILE, self.tiles_x, TILE, 3), np.float32)
        self.pending: dict[int, np.ndarray] = {}  # tile row -> its (8, tiles_x, 8, 3) pixels
        self.filled = np.zeros(self.tiles_y, np.int64)  # tiles in, per row of tiles
        self.written = 0  # rows of tiles written

    def add(self, tiles: np.ndarray, color: np.ndarray) -> None:
        """Put the colours ``color`` (3, R, 64) of the tiles ``tiles`` (R, 2; -1: padding)."""
        if self.discard:
            return
        ok = tiles[:, 0] >= 0
        tiles = tiles[ok]
        block = color[:, ok].reshape(3, -1, TILE, TILE).transpose(1, 2, 3, 0)  # (k, y, x, rgb)
        if self.frame is not None:
            self.frame[tiles[:, 1], :, tiles[:, 0]] = block
            return
        for ty in np.unique(tiles[:, 1]):
            here = tiles[:, 1] == ty
            row = self.pending.get(int(ty))
            if row is None:
                row = self.pending[int(ty)] = np.zeros((TILE, self.tiles_x, TILE, 3), np.float32)
            row[:, tiles[here, 0]] = block[here].transpose(1, 0, 2, 3)
            self.filled[ty] += int(np.count_nonzero(here))
        # Write the complete rows of tiles that come next, in order.
        while self.written < self.tiles_y and self.filled[self.written] == self.tiles_x:
            row = self.pending.pop(self.written).reshape(TILE, self.tiles_x * TILE, 3)
            lines = min(TILE, self.height - self.written * TILE)
            self.lines.write(row[:lines, : self.width])
            self.written += 1

    def finish(self) -> np.ndarray | None:
        """The whole image (H, W, 3), or None when it went to a file (every row checked)."""
        if self.frame is not None:
            shape = (self.tiles_y * TILE, self.tiles_x * TILE, 3)
            return np.ascontiguousarray(self.frame.reshape(shape)[: self.height, : self.width])
        if self.lines is not None and self.written != self.tiles_y:
            raise RuntimeError(f"{self.tiles_y - self.written} rows of tiles were never rendered")
        return None
