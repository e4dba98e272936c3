"""The persistent compile cache: jaxrt's compiled programs kept on disk between processes.

Compiling the traversal and shading programs takes seconds; JAX's persistent compilation
cache keeps the compiled executables in a folder, so that a later process rendering a scene
of the same size bucket with the same settings loads them instead.

jaxrt turns the cache on before its first compile in a process, in this order of choice:

1. what :func:`compile_cache` was told in this process (a folder, or ``False``: off);
2. ``JAXRT_CACHE_DIR``: a folder, or the empty string for off;
3. a cache the caller set up for JAX themselves (``jax_compilation_cache_dir``, e.g. through
   ``JAX_COMPILATION_CACHE_DIR``), or JAX's own off switch (``jax_enable_compilation_cache``
   false): left as it is;
4. otherwise ``$XDG_CACHE_HOME/jaxrt/xla`` (default ``~/.cache/jaxrt/xla``).

Turning it on sets JAX's ``jax_compilation_cache_dir`` for the whole process (so the caller's
own jitted functions are cached there too) and ``jax_persistent_cache_min_compile_time_secs``
to 0 (so that the small shading programs are kept as well, not only those that took a second).
The folder may be deleted at any time; it grows by about 1-2 MB per scene size bucket and
setting.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["compile_cache", "default_folder", "ensure_default"]

_settled = False  # compile_cache() was called, or the default applied, in this process


def default_folder() -> Path:
    """``$XDG_CACHE_HOME/jaxrt/xla``, by default ``~/.cache/jaxrt/xla``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxrt" / "xla"


def compile_cache(folder: str | os.PathLike | bool | None = True) -> Path | None:
    """Turn the persistent compile cache on (in a folder) or off, for this process.

    Arguments:
        folder: a directory to keep compiled programs in; ``True`` for the default
            (``JAXRT_CACHE_DIR`` if set and not empty, else :func:`default_folder`);
            ``False`` or ``None`` to turn the cache off.

    Returns:
        The folder in use, or None when the cache is off.

    Example:
        >>> import jaxrt
        >>> jaxrt.compile_cache(False) is None  # compile everything afresh in this process
        True
    """
    global _settled
    if folder is True:
        env = os.environ.get("JAXRT_CACHE_DIR")
        folder = Path(env) if env else default_folder()
    elif folder is False or folder is None:
        folder = None
    else:
        folder = Path(folder)
    _apply(folder)
    _settled = True
    return folder


def ensure_default() -> None:
    """Apply the default choice (see the module docstring) once, before jaxrt's first compile."""
    global _settled
    if _settled:
        return
    _settled = True
    env = os.environ.get("JAXRT_CACHE_DIR")
    if env is not None:
        _apply(Path(env) if env else None)
        return
    import jax

    if jax.config.jax_compilation_cache_dir or not jax.config.jax_enable_compilation_cache:
        return  # the caller's own cache set-up (or their off switch) wins
    _apply(default_folder())


def _apply(folder: Path | None) -> None:
    """Point JAX's persistent cache at ``folder`` (None: off); a failure leaves it off."""
    import jax

    try:
        from jax.experimental.compilation_cache import compilation_cache as cc

        cc.reset_cache()  # JAX decides once per process whether to use a cache: decide anew
    except Exception:
        pass
    try:
        if folder is None:
            jax.config.update("jax_enable_compilation_cache", False)
            return
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except Exception:  # a cache is an optimisation: never fail a render over it
        try:
            jax.config.update("jax_enable_compilation_cache", False)
        except Exception:
            pass
