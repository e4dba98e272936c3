"""Loading triangle meshes (OBJ, PLY, STL, glTF/GLB, OFF, ...) through trimesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneError, SceneFileError
from ..scene import Camera, Materials, Scene, default_light_for, face_normals, framing_camera

__all__ = ["load_mesh", "MESH_COLOR", "MESH_KD", "MESH_BACKGROUND", "MESH_LIGHT_INTENSITY"]

MESH_COLOR = (0.9, 0.9, 0.9)
MESH_KD = 0.8
MESH_BACKGROUND = (0.1, 0.1, 0.1)
MESH_LIGHT_INTENSITY = 1.0


def load_mesh(path) -> Scene:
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

    Raises:
        SceneFileError: the file is missing, not a mesh format, corrupt or has no triangles.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SceneFileError(path, None, "no such file")
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt input
        raise SceneFileError(path, None, f"cannot read mesh: {exc}") from None
    if isinstance(mesh, trimesh.Scene):  # an empty scene stays a Scene
        geoms = [g for g in mesh.dump() if isinstance(g, trimesh.Trimesh)]
        mesh = trimesh.util.concatenate(geoms) if geoms else None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneFileError(path, None, "the file holds no triangles")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    tri = np.ascontiguousarray(vertices[faces].transpose(1, 2, 0))  # corner, axis, T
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
