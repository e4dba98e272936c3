"""Loading triangle meshes (OBJ, PLY, STL, glTF/GLB, OFF, ...) through trimesh."""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import SceneError, SceneFileError
from ..scene import Camera, Materials, Scene, default_light_for, face_normals, framing_camera
from ._files import check_file, read_file

__all__ = ["load_mesh", "MESH_COLOR", "MESH_KD", "MESH_BACKGROUND", "MESH_LIGHT_INTENSITY"]

MESH_COLOR = (0.9, 0.9, 0.9)
MESH_KD = 0.8
MESH_BACKGROUND = (0.1, 0.1, 0.1)
MESH_LIGHT_INTENSITY = 1.0
_REASON_CHARS = 200  # trimesh's exception messages are cut to this many characters

# Exceptions that say more about trimesh's code than about the file: an internal error on input
# it did not expect (also ValueErrors whose message comes from Python, not from trimesh).
_INTERNAL = (
    NameError,
    AttributeError,
    TypeError,
    KeyError,
    IndexError,
    AssertionError,
    ZeroDivisionError,
    RecursionError,
)
_PYTHON_MESSAGES = re.compile(
    r"values to unpack|could not convert|invalid literal|cannot reshape|setting an array element"
)
_DECODERS = {"charset_normalizer", "chardet"}  # what trimesh imports to guess text encodings


def load_mesh(path, *, max_bytes: int | None = None) -> Scene:
    """Read a triangle mesh file into a :class:`~jaxrt.scene.Scene`.

    Every format trimesh reads is accepted; a file holding a scene graph (glTF/GLB with several
    nodes) is flattened into one mesh with its transforms applied (``force='mesh'``).

    The scene gets:

    * flat-shaded triangles (trimesh does not say whether normals came from the file or were
      computed, so none are trusted), all with one material: grey-white ``MESH_COLOR``
      (0.9, 0.9, 0.9), Kd 0.8, Ks 0, Shine 1, T 0, ior 1;
    * a camera from :func:`~jaxrt.scene.framing_camera`;
    * one light from :func:`~jaxrt.scene.default_light_for` with intensity 1.0 on every channel
      (brighter than SPD's ``default_light_intensity(1) = 0.5``, so a lone mesh is well lit);
    * a dark grey background (0.1, 0.1, 0.1).

    The format comes from the extension. Only regular files are read, the mesh file and the
    files it refers to (materials, textures, glTF buffers) alike, each at most ``max_bytes``.

    Arguments:
        path: the mesh file.
        max_bytes: the largest file read, in bytes; default ``$JAXRT_MAX_FILE_BYTES`` or else
            2 GiB.

    Raises:
        SceneFileError: the file is missing, not a regular file, too large, not a mesh format,
            corrupt or has no triangles. Whatever trimesh raises becomes a SceneFileError
            ``path: could not be read as FORMAT: reason``; where the reason is an exception
            that says more about trimesh than about the file (a missing optional module, an
            internal error), its class is named too.
    """
    path = Path(path)
    mesh = _read_trimesh(path, max_bytes)
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise SceneFileError(path, None, "the file's faces refer to missing vertices")
    tri = np.ascontiguousarray(vertices[faces].transpose(1, 2, 0))  # corner, axis, T
    return _mesh_scene(path, tri)


def _read_trimesh(path: Path, max_bytes: int | None):
    """The one ``trimesh.Trimesh`` of a mesh file (a scene graph's meshes joined), with at least
    one face; whatever trimesh raises becomes a SceneFileError (see :func:`load_mesh`)."""
    import trimesh

    data = read_file(path, max_bytes)
    file_type = trimesh.util.split_extension(path.name, special=["tar.gz", "tar.bz2"]).lower()
    if not path.suffix or not file_type:
        raise SceneFileError(path, None, "no extension: cannot tell the mesh format")
    try:
        mesh = trimesh.load(
            io.BytesIO(data),
            file_type=file_type,
            resolver=_resolver(path, max_bytes),
            force="mesh",
        )
        if isinstance(mesh, trimesh.Scene):  # an empty scene stays a Scene
            geoms = [g for g in mesh.dump() if isinstance(g, trimesh.Trimesh)]
            mesh = trimesh.util.concatenate(geoms) if geoms else None
    except SceneFileError:  # a file the mesh refers to (see _resolver)
        raise
    except Exception as exc:  # trimesh raises many types for corrupt input
        raise SceneFileError(path, None, _reason(file_type, exc, data)) from None
    del data
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneFileError(path, None, "the file holds no triangles")
    return mesh


def _mesh_scene(path: Path, tri: np.ndarray) -> Scene:
    """The scene of a mesh file's (3, 3, T) triangles: flat shaded, one material, a framing
    camera and one default light (see :func:`load_mesh`); a SceneError about them becomes a
    SceneFileError of ``path``."""
    count = tri.shape[2]
    normals = np.broadcast_to(face_normals(tri)[None], tri.shape).copy()
    try:
        scene = Scene(
            tri_vertices=tri,
            tri_normals=normals,
            tri_smooth=np.zeros(count, bool),
            tri_material=np.zeros(count, np.int32),
            sph_center=np.zeros((3, 0)),
            sph_radius=np.zeros(0),
            sph_material=np.zeros(0, np.int32),
            materials=Materials.single(color=MESH_COLOR, kd=MESH_KD),
            light_position=np.zeros((3, 0)),
            light_color=np.zeros((3, 0)),
            background=MESH_BACKGROUND,
            camera=Camera(eye=[0.0, 0.0, 1.0], at=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]),
            name=path.stem,
        )
        scene = scene.replace(camera=framing_camera(scene))
        scene = scene.replace(
            light_position=default_light_for(scene).T,
            light_color=np.full((3, 1), MESH_LIGHT_INTENSITY),
        )
    except SceneError as exc:
        raise SceneFileError(path, None, str(exc)) from None
    return scene


def _reason(file_type: str, exc: Exception, data: bytes) -> str:
    """Why trimesh could not read ``data`` as ``file_type`` (it raised ``exc``): one line.

    trimesh's own messages are kept; where its exception says more about trimesh than about
    the file (an optional module it would have used, an internal error), the real reason is
    found where it can be (text that is not UTF-8, glTF that is not JSON), and otherwise the
    exception's class and message are given, cut to 200 characters.
    """
    fmt = file_type.upper()
    message = " ".join(str(exc).split())
    if len(message) > _REASON_CHARS:
        message = f"{message[:_REASON_CHARS]}... ({len(message)} characters)"
    name = type(exc).__name__
    if isinstance(exc, MemoryError):
        return f"could not be read as {fmt}: not enough memory ({name})"
    if file_type == "gltf":  # trimesh hides a JSON error behind a missing 'model.gltf'
        try:
            json.loads(data)
        except ValueError as bad:  # JSONDecodeError and UnicodeDecodeError
            return f"could not be read as {fmt}: not JSON ({' '.join(str(bad).split())[:200]})"
    if isinstance(exc, FileNotFoundError):  # trimesh's resolver: a file the mesh refers to
        return f"could not be read as {fmt}: it refers to a missing file ({message})"
    if isinstance(exc, ImportError):
        module = exc.name or "?"
        if module in _DECODERS:  # trimesh guesses the encoding of text that is not UTF-8
            what = "neither a binary STL nor UTF-8 text" if fmt == "STL" else "not UTF-8 text"
            return (
                f"could not be read as {fmt}: {what} (to try other encodings trimesh "
                f"needs the optional module '{module}')"
            )
        return (
            f"could not be read as {fmt}: trimesh needs the optional module '{module}' "
            f"for this file ({name}: {message})"
        )
    if isinstance(exc, _INTERNAL) or _PYTHON_MESSAGES.search(message) or not message:
        return f"could not be read as {fmt} ({name}: {message or 'no message'})"
    return f"could not be read as {fmt}: {message}"


def _resolver(path: Path, max_bytes: int | None):
    """trimesh's resolver for the files a mesh refers to (OBJ materials, textures, glTF
    buffers), beside ``path``: each is checked like the mesh itself (a regular file, within
    ``max_bytes``) before trimesh reads it."""
    from trimesh.resolvers import FilePathResolver

    class CheckedResolver(FilePathResolver):
        def get(self, name: str):
            for candidate in (name.strip(), name.strip().lstrip("/"), os.path.split(name)[-1]):
                target = os.path.join(self.parent, candidate)
                if candidate and os.path.exists(target):
                    check_file(target, max_bytes)
                    break
            return super().get(name)

    return CheckedResolver(str(path.absolute()))
