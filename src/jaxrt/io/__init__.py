"""Scene and image files: NFF (read and write), triangle meshes via trimesh, EXR and PNG."""

from __future__ import annotations

from pathlib import Path

from ..errors import SceneError, SceneFileError
from ..scene import Scene
from ._files import check_file
from .image import ScanlineWriter, read_image, write_image
from .mesh import load_mesh
from .nff import format_nff, load_nff, parse_nff, save_nff

__all__ = [
    "load",
    "save",
    "load_nff",
    "save_nff",
    "parse_nff",
    "format_nff",
    "load_mesh",
    "write_image",
    "read_image",
    "ScanlineWriter",
    "mesh_extensions",
]


def mesh_extensions() -> set[str]:
    """The file extensions (lower case, without the dot) trimesh can load as meshes."""
    import trimesh

    return {e.lower() for e in trimesh.available_formats()}


def load(path, *, cone_segments: int = 12, max_bytes: int | None = None) -> Scene:
    """Load a scene file, chosen by extension: ``.nff`` or any mesh format trimesh reads.

    Only regular files are read (links are followed): a FIFO, a device, a socket or a directory
    is refused before it is opened. Files larger than ``max_bytes`` are refused too.

    Arguments:
        path: the file (``.nff``, ``.obj``, ``.ply``, ``.stl``, ``.glb``, ``.gltf``, ``.off``...).
        cone_segments: tessellation of NFF cones (see :func:`load_nff`).
        max_bytes: the largest file read, in bytes. Default: the environment variable
            ``JAXRT_MAX_FILE_BYTES`` if set, else 2 GiB.

    Raises:
        SceneFileError: the file is missing, not a regular file, too large, its extension is
            unknown, or it is malformed.
    """
    path = Path(path)
    check_file(path, max_bytes)
    ext = path.suffix.lower().lstrip(".")
    if ext == "nff":
        return load_nff(path, cone_segments=cone_segments, max_bytes=max_bytes)
    double = "".join(path.suffixes[-2:]).lower().lstrip(".")  # tar.gz, tar.bz2
    if ext and (ext in mesh_extensions() or double in mesh_extensions()):
        return load_mesh(path, max_bytes=max_bytes)
    known = ", ".join(sorted({"nff"} | mesh_extensions()))
    raise SceneFileError(
        path,
        None,
        f"unknown scene format {'.' + ext if ext else '(no extension)'!r}; known: {known}",
    )


def save(scene: Scene, path) -> None:
    """Save a scene; only NFF (``.nff``) is written.

    Raises:
        SceneError: another extension, or the file cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() != ".nff":
        raise SceneError(
            f"cannot save a scene as {path.suffix or '(no extension)'!r}: only .nff is supported"
        )
    save_nff(scene, path)
