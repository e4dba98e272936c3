"""Reading input files safely: regular files only, never more than a size limit.

Scene and mesh files are checked with ``os.stat`` before they are opened: a FIFO (which would
block the reader), a device (``/dev/zero`` never ends), a socket or a directory is refused as
"not a regular file". A file larger than the limit is refused before it is read, and the read
itself is bounded, so a file that grows while it is read cannot exhaust memory either.

The limit is :data:`DEFAULT_MAX_FILE_BYTES` (2 GiB); the environment variable
``JAXRT_MAX_FILE_BYTES`` (a whole number of bytes) replaces it, and the ``max_bytes=`` keyword of
:func:`jaxrt.load`, :func:`~jaxrt.io.load_nff` and :func:`~jaxrt.io.load_mesh` overrides both.
"""

from __future__ import annotations

import os
import stat

import numpy as np

from ..errors import SceneError, SceneFileError

__all__ = [
    "DEFAULT_MAX_FILE_BYTES",
    "MAX_FILE_BYTES_ENV",
    "max_file_bytes",
    "check_file",
    "read_file",
]

DEFAULT_MAX_FILE_BYTES = 2 * 1024**3
MAX_FILE_BYTES_ENV = "JAXRT_MAX_FILE_BYTES"
_BLOCK = 16 * 1024**2  # read size once the file's stated length has been read

_KINDS = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def max_file_bytes(max_bytes: int | None = None) -> int:
    """The size limit in bytes: ``max_bytes`` if given, else ``$JAXRT_MAX_FILE_BYTES``, else
    :data:`DEFAULT_MAX_FILE_BYTES`.

    Raises:
        SceneError: ``max_bytes`` or the environment variable is not a positive whole number.
    """
    if max_bytes is not None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)):
            raise SceneError(f"max_bytes must be a positive integer, got {max_bytes!r}")
        if max_bytes <= 0:
            raise SceneError(f"max_bytes must be positive, got {max_bytes}")
        return int(max_bytes)
    text = os.environ.get(MAX_FILE_BYTES_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_FILE_BYTES
    if not (text.isascii() and text.isdigit() and len(text) <= 30 and int(text) > 0):
        raise SceneError(
            f"{MAX_FILE_BYTES_ENV} must be a positive whole number of bytes, got {text[:40]!r}"
        )
    return int(text)


def _too_large(path, what: str, limit: int) -> SceneFileError:
    return SceneFileError(
        path,
        None,
        f"file too large: {what} the limit of {limit} bytes "
        f"(raise it with max_bytes= or the environment variable {MAX_FILE_BYTES_ENV})",
    )


def _not_regular(path, mode: int) -> SceneFileError:
    if stat.S_ISDIR(mode):
        return SceneFileError(path, None, "is a directory, not a file")
    kind = next((name for test, name in _KINDS if test(mode)), "a special file")
    return SceneFileError(path, None, f"not a regular file but {kind}; only regular files are read")


def _os_error(path, exc: OSError) -> SceneFileError:
    if isinstance(exc, (FileNotFoundError, NotADirectoryError)):
        return SceneFileError(path, None, "no such file")
    return SceneFileError(path, None, f"cannot read file: {exc.strerror or exc}")


def check_file(path, max_bytes: int | None = None) -> int:
    """Check that ``path`` is a regular file (links followed) within the size limit, without
    opening it; return its size.

    Raises:
        SceneFileError: missing, a directory, not a regular file, too large, or unreadable.
    """
    limit = max_file_bytes(max_bytes)
    try:
        st = os.stat(path)
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the name
        if isinstance(exc, ValueError):
            raise SceneFileError(path, None, "no such file") from None
        raise _os_error(path, exc) from None
    if not stat.S_ISREG(st.st_mode):
        raise _not_regular(path, st.st_mode)
    if st.st_size > limit:
        raise _too_large(path, f"{st.st_size} bytes, more than", limit)
    return st.st_size


def read_file(path, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file, at most the size limit (see :func:`max_file_bytes`).

    The file is checked before it is opened (:func:`check_file`), opened without blocking (a
    FIFO swapped in after the check cannot hang the reader), checked again through its
    descriptor, and read in bounded blocks.

    Raises:
        SceneFileError: as :func:`check_file`, or the file grew past the limit while read.
    """
    limit = max_file_bytes(max_bytes)
    size = check_file(path, limit)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except OSError as exc:
        raise _os_error(path, exc) from None
    try:
        with open(fd, "rb", buffering=0, closefd=False) as fh:
            mode = os.fstat(fd).st_mode
            if not stat.S_ISREG(mode):
                raise _not_regular(path, mode)
            chunks = []
            total = 0
            want = min(size, limit) + 1  # all of it in one read, plus one byte to see the end
            while True:
                block = fh.read(want)
                if not block:
                    break
                chunks.append(block)
                total += len(block)
                if total > limit:
                    raise _too_large(path, "it grew past", limit)
                want = min(_BLOCK, limit + 1 - total)
    except OSError as exc:
        raise _os_error(path, exc) from None
    finally:
        os.close(fd)
    return b"".join(chunks)
