"""A frame cut into chunks of 8x8 tiles: the plan (bands of tile rows, each in Morton order),
each process's and device's share of a chunk, and the way back from the chunks' layout to
the image's.
"""

from __future__ import annotations

import jax
import numpy as np

from .. import devices
from .._padding import bucket_size
from ..camera import TILE, tile_order
from ..processes import share
from ._state import PACKET


def plan_chunks(
    width: int, height: int, chunk_tiles: int, n_dev: int, processes: int = 1
) -> list[np.ndarray]:
    """The image's tiles cut into equal chunks, padded with (-1, -1) tiles: bands of whole
    rows of tiles, top to bottom, each in Morton order (one band: the whole image in Morton
    order), so that scanlines are finished in order. A chunk's tiles divide evenly between
    the ``processes`` and each one's ``n_dev`` devices (:func:`local_chunk`)."""
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    unit = n_dev * processes
    per_call = max(min(chunk_tiles, bucket_size(tiles_x * tiles_y, 1)), unit)
    per_call = -(-per_call // unit) * unit
    tiles = tile_order(width, height, band_rows=max(1, per_call // tiles_x))
    n_chunks = -(-tiles.shape[0] // per_call)
    padded = np.full((n_chunks * per_call, 2), -1, np.int32)
    padded[: tiles.shape[0]] = tiles
    return [padded[c * per_call : (c + 1) * per_call] for c in range(n_chunks)]


def local_chunk(chunk: np.ndarray, process: int, processes: int, n_dev: int) -> np.ndarray:
    """Process ``process``'s share of a chunk's tiles (:func:`jaxrt.processes.share`), dealt
    out between its devices in turn (rows in the order a split over the devices wants)."""
    return devices.interleave(share(chunk, process, processes), n_dev)


def merge_shares(tree):
    """Every process's share of a chunk's results (a leading process axis, from
    :func:`jaxrt.processes.gather`) as one chunk's: the shares' rows one after another."""

    def merge(a):
        a = np.asarray(a)
        if a.ndim == 4:  # colours (processes, 3, R, 64)
            return np.moveaxis(a, 0, 1).reshape(a.shape[1], -1, *a.shape[3:])
        return a.reshape(-1, *a.shape[2:])

    return jax.tree.map(merge, tree)


def pixel_rows(chunks: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """For every pixel (H, W), its position in the chunks' layout (row * 64 + lane)."""
    tiles = np.concatenate(chunks)
    lane = np.arange(PACKET)
    px = tiles[:, :1] * TILE + lane[None] % TILE
    py = tiles[:, 1:2] * TILE + lane[None] // TILE
    ok = (tiles[:, :1] >= 0) & (px < width) & (py < height)
    where = np.empty((height, width), np.int64)
    where[py[ok], px[ok]] = np.flatnonzero(ok)
    return where
