"""Pinhole camera rays, generated inside jit for tiles of pixels.

The image is cut into square tiles of ``TILE x TILE`` pixels; one tile is one ray packet.
Tiles are visited in Morton (Z-curve) order so that neighbouring packets, which share most of
the tree nodes they visit, are traced together.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .scene import Camera

__all__ = ["TILE", "camera_basis", "tile_order", "primary_rays", "pixel_rays"]

TILE = 8


def camera_basis(camera: Camera, width: int, height: int) -> np.ndarray:
    """The camera as a (4, 3) float32 array: eye, forward, right step, down step.

    A pixel (i, j), column i and row j from the top, has the direction
    ``forward + (i - (W-1)/2) * right + (j - (H-1)/2) * down``. As NFF defines the angle,
    ``fov`` spans the centres of the first and last pixel of the larger image dimension.
    """
    forward = camera.at - camera.eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, camera.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    n = max(width, height)
    step = 2.0 * math.tan(math.radians(camera.fov) / 2.0) / max(n - 1, 1)
    return np.stack([camera.eye, forward, right * step, -up * step]).astype(np.float32)


def pixel_rays(camera: Camera, width: int, height: int, px=None, py=None):
    """The camera rays of pixels on the host, as :func:`camera_basis` defines them: origins
    and unit directions, (N, 3) float64 each, for pixels (``px``, ``py``) (default: every
    pixel, row after row)."""
    eye, fwd, right, down = camera_basis(camera, width, height).astype(np.float64)
    if px is None:
        py, px = np.divmod(np.arange(width * height), width)
    fx = np.asarray(px) - (width - 1) / 2.0
    fy = np.asarray(py) - (height - 1) / 2.0
    d = fwd[None] + fx[:, None] * right[None] + fy[:, None] * down[None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape), d


def _morton(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    def spread(v):
        v = v.astype(np.uint64) & 0xFFFF
        v = (v | (v << 8)) & 0x00FF00FF
        v = (v | (v << 4)) & 0x0F0F0F0F
        v = (v | (v << 2)) & 0x33333333
        v = (v | (v << 1)) & 0x55555555
        return v

    return spread(x) | (spread(y) << np.uint64(1))


def tile_order(width: int, height: int, band_rows: int | None = None) -> np.ndarray:
    """Tile coordinates (K, 2) as (tx, ty) covering a width x height image, in Morton order;
    with ``band_rows``, band after band of that many rows of tiles, top to bottom, each in
    Morton order (so that the image's scanlines are done in order, a band at a time)."""
    tw, th = -(-width // TILE), -(-height // TILE)
    ty, tx = np.mgrid[0:th, 0:tw]
    tx, ty = tx.ravel(), ty.ravel()
    key = _morton(tx, ty)
    if band_rows is not None:
        key = key | (ty // max(1, int(band_rows))).astype(np.uint64) << np.uint64(40)
    order = np.argsort(key, kind="stable")
    return np.stack([tx[order], ty[order]], axis=1).astype(np.int32)


def primary_rays(basis, tiles, width, height):
    """Camera rays for tiles, (P, TILE*TILE) per field.

    Arguments:
        basis: :func:`camera_basis`, (4, 3). tiles: (P, 2) int tile coordinates, (-1, -1) for
        padding. width, height: image size (scalars).

    Returns:
        (ox, oy, oz, dx, dy, dz, valid, px, py): origins (P, 1), shared by each packet; unit
        directions (P, TILE*TILE); lanes outside the image or in padding tiles have ``valid``
        False; px, py are the pixel coordinates.
    """
    lane = jnp.arange(TILE * TILE, dtype=jnp.int32)
    px = tiles[:, :1] * TILE + lane[None, :] % TILE
    py = tiles[:, 1:2] * TILE + lane[None, :] // TILE
    valid = (tiles[:, :1] >= 0) & (px < width) & (py < height)
    fx = px.astype(jnp.float32) - (width - 1) / 2.0
    fy = py.astype(jnp.float32) - (height - 1) / 2.0
    eye, fwd, right, down = basis[0], basis[1], basis[2], basis[3]
    d = [fwd[k] + fx * right[k] + fy * down[k] for k in range(3)]
    inv_len = 1.0 / jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    o = [jnp.broadcast_to(eye[k], (px.shape[0], 1)) for k in range(3)]
    return (*o, d[0] * inv_len, d[1] * inv_len, d[2] * inv_len, valid, px, py)
