"""Padding sizes: arrays are padded to power-of-two buckets so that scenes of similar size
share one compiled program."""

from __future__ import annotations

__all__ = ["bucket_size"]


def bucket_size(n: int, minimum: int = 16) -> int:
    """The padded size for ``n`` entries: the next power of two, at least ``minimum``."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())
