"""The exceptions jaxrt raises for bad input.

Every problem with user input (a malformed file, an unknown scene name, non-finite
coordinates, a bad option) raises a subclass of :class:`JaxrtError`, so callers and the command
line can catch one type. :class:`SceneFileError` carries the file and line number.
"""

from __future__ import annotations

__all__ = [
    "JaxrtError",
    "SceneError",
    "SceneFileError",
    "MAX_IMAGE_SIDE",
    "QUOTE_CHARS",
    "quote_token",
]

#: The largest image width or height, in pixels, that jaxrt accepts (an NFF ``resolution``,
#: ``render(width=, height=)``, ``jaxrt render --size``). Larger sides are refused with a
#: :class:`SceneError` before anything is allocated; renders below it are still checked
#: against the machine's memory (see :func:`jaxrt.prepare_render`).
MAX_IMAGE_SIDE = 65536


class JaxrtError(Exception):
    """Base class of every error jaxrt raises for bad input."""


class SceneError(JaxrtError, ValueError):
    """A scene, option or argument that cannot be used (NaN coordinates, negative size, ...)."""


class SceneFileError(SceneError):
    """A scene file that cannot be read.

    Arguments:
        path: the file.
        line: the 1-based line number where the problem was found, or None if it concerns
            the whole file (missing, unreadable, unknown format).
        message: what was expected or what went wrong.

    ``str(error)`` is ``"path:line: message"``, the form compilers use.
    """

    def __init__(self, path, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


#: Error messages quote at most this many characters of a token from the input.
QUOTE_CHARS = 40


def quote_token(tok: str) -> str:
    """A token as error messages quote it: ``'tok'``, cut to its first 40 characters and
    followed by ``... (N characters)`` when longer; characters that are not printable (control
    characters, a stray byte-order mark) are shown as escapes."""
    shown = "".join(c if c.isprintable() else ascii(c)[1:-1] for c in tok[:QUOTE_CHARS])
    if len(tok) <= QUOTE_CHARS:
        return f"'{shown}'"
    return f"'{shown}...' ({len(tok)} characters)"
