"""Writing and reading rendered images: linear float EXR, or sRGB-encoded 8-bit PNG.

Writes are atomic: the image goes to a temporary file in the target's directory and is then
renamed over the target, so a failure never leaves a half-written file behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneError, SceneFileError
from ._atomic import write_atomically

__all__ = ["write_image", "read_image", "srgb_encode", "srgb_decode"]

_FORMATS = (".exr", ".png")


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) of linear values, clamped to [0, 1]."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """The inverse of :func:`srgb_encode`, for values in [0, 1]."""
    x = np.asarray(encoded, np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in _FORMATS:
        raise SceneError(
            f"cannot write image {str(path)!r}: unknown format {suffix or '(none)'!r}; "
            f"use .exr (linear float) or .png (sRGB 8-bit)"
        )
    return suffix


def write_image(path, image) -> None:
    """Write an (H, W, 3) linear float image.

    Arguments:
        path: ``.exr`` (32-bit float, ZIP compressed, linear, values kept as they are) or
            ``.png`` (8-bit, sRGB-encoded after clamping to [0, 1]).
        image: the pixels, rows top to bottom, shape (H, W, 3).

    Raises:
        SceneError: another extension, a wrong shape, NaN or infinite pixels, or the file
            cannot be written (then no file, not even a partial one, is left behind).
    """
    path = Path(path)
    suffix = _suffix(path)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise SceneError(f"an image must have shape (H, W, 3), got {img.shape}")
    try:
        img = img.astype(np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"an image must hold numbers, got dtype {img.dtype}") from None
    if not np.isfinite(img).all():
        raise SceneError("the image contains NaN or infinite values")

    def write(tmp):
        if suffix == ".exr":
            _write_exr(tmp, np.ascontiguousarray(img.astype(np.float32)))
        else:
            _write_png(tmp, img)

    write_atomically(path, write)


def _write_exr(tmp: str, img: np.ndarray) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": img}).write(tmp)


def _write_png(tmp: str, img: np.ndarray) -> None:
    from PIL import Image

    data = np.round(srgb_encode(img) * 255.0).astype(np.uint8)
    with open(tmp, "wb") as fh:
        Image.fromarray(data, "RGB").save(fh, format="PNG")


def read_image(path) -> np.ndarray:
    """Read an image written by :func:`write_image` (or any RGB EXR/PNG).

    Returns:
        Linear float32 pixels, (H, W, 3): EXR values as stored; PNG values sRGB-decoded.

    Raises:
        SceneFileError: the file is missing or unreadable; SceneError: unknown extension.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _FORMATS:
        raise SceneError(f"cannot read image {str(path)!r}: unknown format {suffix or '(none)'!r}")
    if not path.is_file():
        raise SceneFileError(path, None, "no such file")
    try:
        if suffix == ".exr":
            return _read_exr(path)
        from PIL import Image

        with Image.open(path) as im:
            data = np.asarray(im.convert("RGB"), np.float64) / 255.0
        return srgb_decode(data).astype(np.float32)
    except SceneFileError:
        raise
    except Exception as exc:
        raise SceneFileError(path, None, f"cannot read image: {exc}") from None


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    channels = OpenEXR.File(str(path)).channels()
    if "RGB" in channels:
        px = channels["RGB"].pixels
    elif "RGBA" in channels:
        px = channels["RGBA"].pixels[..., :3]
    elif all(c in channels for c in "RGB"):
        px = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    else:
        raise SceneFileError(path, None, f"no RGB channels (has {sorted(channels)})")
    return np.ascontiguousarray(px, np.float32)
