"""Writing and reading rendered images: linear float EXR, or sRGB-encoded 8-bit PNG.

Writes are atomic: the image goes to a temporary file in the target's directory and is then
renamed over the target, so a failure never leaves a half-written file behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneError, SceneFileError
from ._atomic import write_atomically
from ._files import check_file

__all__ = ["write_image", "read_image", "srgb_encode", "srgb_decode", "ScanlineWriter"]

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


def write_image(path, image, *, channels: dict | None = None) -> None:
    """Write an (H, W, 3) linear float image, with extra named channels in EXR files.

    Arguments:
        path: ``.exr`` (32-bit float, ZIP compressed, linear, values kept as they are) or
            ``.png`` (8-bit, sRGB-encoded after clamping to [0, 1]).
        image: the pixels, rows top to bottom, shape (H, W, 3).
        channels: EXR only: more (H, W) channels by name, written next to R, G, B, e.g. the
            traversal statistics (``RenderStats.channels()``: ``primary.tests``, ...). Integer
            arrays are stored as 32-bit unsigned integers, others as 32-bit floats.

    Raises:
        SceneError: another extension, a wrong shape, NaN or infinite pixels, channels for a
            PNG, or the file cannot be written (then no file, not even a partial one, is left
            behind).

    Example:
        >>> import numpy as np, jaxrt
        >>> jaxrt.write_image("/tmp/jaxrt-doc.exr", np.zeros((2, 2, 3)),
        ...                   channels={"primary.tests": np.ones((2, 2), np.int32)})
        >>> jaxrt.read_image("/tmp/jaxrt-doc.exr", channels=True)["primary.tests"].tolist()
        [[1, 1], [1, 1]]
    """
    path = Path(path)
    suffix = _suffix(path)
    extra = _extra_channels(channels, suffix)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise SceneError(f"an image must have shape (H, W, 3), got {img.shape}")
    try:
        img = img.astype(np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"an image must hold numbers, got dtype {img.dtype}") from None
    if not np.isfinite(img).all():
        raise SceneError("the image contains NaN or infinite values")
    for name, a in extra.items():
        if a.shape != img.shape[:2]:
            raise SceneError(f"channel {name!r} has shape {a.shape}, the image {img.shape[:2]}")

    def write(tmp):
        if suffix == ".exr":
            _write_exr(tmp, np.ascontiguousarray(img.astype(np.float32)), extra)
        else:
            _write_png(tmp, img)

    write_atomically(path, write)


def _extra_channels(channels, suffix: str) -> dict[str, np.ndarray]:
    """Check extra channels: names other than R, G, B; integer arrays as uint32 (non-negative
    counts), the rest as float32."""
    if not channels:
        return {}
    if suffix != ".exr":
        raise SceneError("extra channels can only be written to .exr files")
    out = {}
    for name, value in channels.items():
        if not isinstance(name, str) or not name or name in ("R", "G", "B", "RGB", "A"):
            raise SceneError(f"bad channel name {name!r}")
        a = np.asarray(value)
        if np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
            if a.size and (a.min() < 0 or a.max() > np.iinfo(np.uint32).max):
                raise SceneError(f"channel {name!r} holds integers outside 0..2^32-1")
            a = a.astype(np.uint32)
        else:
            a = a.astype(np.float32)
        out[name] = np.ascontiguousarray(a)
    return out


def _write_exr(tmp: str, img: np.ndarray, extra: dict) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": img, **extra}).write(tmp)


class ScanlineWriter:
    """An EXR image (RGB float32, ZIP-compressed scanlines, like :func:`write_image`'s)
    written top to bottom in blocks of scanlines, so that the whole image is never held.

    A context manager: ``with ScanlineWriter(path, width, height) as out: out.write(rows)``,
    each ``rows`` (h, width, 3) float32 the next h scanlines; the file is complete when every
    scanline is written, closed on leaving. Callers that want no half-written file behind
    write to a temporary file and rename it (as the renderer's ``run(output=)`` does).

    It uses OpenEXR's scanline ``OutputFile``, the one API of its Python binding that writes
    an image in parts (kept for compatibility in OpenEXR 3.3 to 3.5).
    """

    def __init__(self, path, width: int, height: int):
        import OpenEXR

        if not hasattr(OpenEXR, "OutputFile"):
            raise SceneError(
                f"this OpenEXR ({getattr(OpenEXR, '__version__', '?')}) cannot write an image "
                "in blocks of scanlines; render without output= and write_image() instead"
            )
        header = OpenEXR.Header(int(width), int(height))  # R, G, B float; ZIP compression
        self.width, self.height, self.next = int(width), int(height), 0
        self._file = OpenEXR.OutputFile(str(path), header)

    def write(self, rows: np.ndarray) -> None:
        """Write the next ``rows.shape[0]`` scanlines, (h, width, 3)."""
        rows = np.asarray(rows, np.float32)
        if rows.ndim != 3 or rows.shape[1:] != (self.width, 3):
            raise ValueError(f"expected (h, {self.width}, 3) scanlines, got {rows.shape}")
        if self.next + rows.shape[0] > self.height:
            raise ValueError(f"more than the image's {self.height} scanlines")
        planes = {c: np.ascontiguousarray(rows[..., k]).tobytes() for k, c in enumerate("RGB")}
        self._file.writePixels(planes, rows.shape[0])
        self.next += rows.shape[0]

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> ScanlineWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write_png(tmp: str, img: np.ndarray) -> None:
    from PIL import Image

    data = np.round(srgb_encode(img) * 255.0).astype(np.uint8)
    with open(tmp, "wb") as fh:
        Image.fromarray(data, "RGB").save(fh, format="PNG")


def read_image(path, *, channels: bool = False, max_bytes: int | None = None):
    """Read an image written by :func:`write_image` (or any RGB EXR/PNG).

    Arguments:
        path: the ``.exr`` or ``.png`` file; only a regular file is read.
        channels: also return the extra channels (EXR files; see :func:`write_image`).
        max_bytes: the largest file read, in bytes; default ``$JAXRT_MAX_FILE_BYTES`` or else
            2 GiB.

    Returns:
        Linear float32 pixels, (H, W, 3): EXR values as stored; PNG values sRGB-decoded. With
        ``channels=True`` a dict instead: ``"RGB"`` the pixels, and every other channel of the
        file by name, (H, W) (statistics as uint32).

    Raises:
        SceneFileError: the file is missing, not a regular file, too large or unreadable;
            SceneError: unknown extension.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _FORMATS:
        raise SceneError(f"cannot read image {str(path)!r}: unknown format {suffix or '(none)'!r}")
    check_file(path, max_bytes)
    try:
        if suffix == ".exr":
            rgb, extra = _read_exr(path)
        else:
            from PIL import Image

            with Image.open(path) as im:
                data = np.asarray(im.convert("RGB"), np.float64) / 255.0
            rgb, extra = srgb_decode(data).astype(np.float32), {}
        return {"RGB": rgb, **extra} if channels else rgb
    except SceneFileError:
        raise
    except Exception as exc:
        raise SceneFileError(path, None, f"cannot read image: {exc}") from None


def _read_exr(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The RGB pixels and every other channel (R, G, B, A excepted) by name."""
    import OpenEXR

    channels = OpenEXR.File(str(path)).channels()
    extra = {
        name: np.ascontiguousarray(c.pixels)
        for name, c in channels.items()
        if name not in ("RGB", "RGBA", "R", "G", "B", "A")
    }
    if "RGB" in channels:
        px = channels["RGB"].pixels
    elif "RGBA" in channels:
        px = channels["RGBA"].pixels[..., :3]
    elif all(c in channels for c in "RGB"):
        px = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    else:
        raise SceneFileError(path, None, f"no RGB channels (has {sorted(channels)})")
    return np.ascontiguousarray(px, np.float32), extra
