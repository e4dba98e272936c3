"""The one check of an SPD size factor, shared by :func:`jaxrt.scenes.get` and the generators."""

from __future__ import annotations

import numbers

from ..errors import SceneError

__all__ = ["check_size_factor"]


def check_size_factor(scene: str, size_factor, maximum: int) -> int:
    """``size_factor`` as an int in 0..maximum, or a :class:`~jaxrt.errors.SceneError` naming
    the scene."""
    if isinstance(size_factor, bool) or not isinstance(size_factor, numbers.Integral):
        raise SceneError(f"{scene}: size factor must be an integer, got {size_factor!r}")
    sf = int(size_factor)
    if not 0 <= sf <= maximum:
        raise SceneError(f"{scene}: size factor must lie in 0..{maximum}, got {sf}")
    return sf
