"""Padding sizes: arrays are padded to power-of-two buckets so that scenes of similar size
share one compiled program."""

from __future__ import annotations

__all__ = ["bucket_size", "fine_bucket_size"]


def bucket_size(n: int, minimum: int = 16) -> int:
    """The padded size for ``n`` entries: the next power of two, at least ``minimum``."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


#: Above this many entries :func:`fine_bucket_size` pads by less than a power of two.
FINE_FROM = 1 << 16


def fine_bucket_size(n: int, minimum: int = 16) -> int:
    """The padded size for ``n`` rays: :func:`bucket_size` up to :data:`FINE_FROM`, then the
    next multiple of an eighth of the power of two at or below ``n`` (at most 12.5 % padding,
    eight sizes per octave). Every padded ray costs the work done on all rays before and after
    the traversal: the tree's 4.4 M shadow rays padded to 8.4 M took a fifth more time."""
    if n <= FINE_FROM:
        return bucket_size(n, minimum)
    step = 1 << (int(n).bit_length() - 4)
    return -(-int(n) // step) * step
