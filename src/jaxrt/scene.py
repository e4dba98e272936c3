"""The scene as plain data: geometry, materials, lights and camera as NumPy arrays.

Everything is stored structure-of-arrays: a coordinate axis is a leading dimension, never a
trailing one, so that the jitted code reads contiguous x, y and z rows (a ``(..., 3)`` layout
costs ~70x on XLA-CPU; see ``docs/design.md``).

Primitive ids are global: triangles first, ``0 .. num_triangles-1``, then spheres,
``num_triangles .. num_triangles+num_spheres-1``. Trees and intersection results use them.

Supported range. Scenes are float64 here, but they are traced and shaded in float32, so every
constructor (:class:`Camera`, :class:`Materials`, :class:`Scene`, hence ``Scene.build`` and the
loaders) refuses values float32 cannot carry through a render, with a :class:`SceneError` that
names the entity (the NFF reader adds the line):

* geometry: every triangle vertex coordinate and every sphere's ``centre +- radius`` within
  ``+-MAX_COORDINATE`` (1e9), light positions and the camera's ``from``/``at`` within
  ``+-MAX_POSITION`` (1e10; framing cameras and default lights of in-range scenes lie within
  it): the range the tests render at its bounds. Inside it a scene may sit anywhere and have
  any size: :func:`jaxrt.build` traces it about its centre, in units of its size
  (:meth:`Scene.frame`, computed in float64), so float32 sees the same numbers wherever it
  sits. Shading normals within ``+-MAX_COORDINATE``; the camera's ``up`` of length within
  [1e-10, 1e10];
* material colour, Kd, Ks, T, light intensities and the background within ``+-MAX_COLOR``
  (1e4): a pixel sums (depth + 1) levels of up to (Ks + T)^level * I * (Kd * colour + Ks)
  over at most 2^level paths, far below float32's 3.4e38 at the default depth 3;
* the index of refraction of a material that transmits (T > 0) within [``MIN_IOR``,
  1 / ``MIN_IOR``] (0.01 .. 100);
* Shine (the Phong exponent) within [0, ``MAX_SHINE``] (1e9: a negative one blows highlights up
  to inf; beyond 1e9 a float32 highlight is one point whatever the exponent); T and ior finite.

Within these bounds a scene renders the same picture at any scale and wherever it sits
(tests/test_scene_range.py checks scales 1e-3 .. 1e6, the bound, and moves of up to 1e5 times
its extent), as long as its details are large against the secondary-ray offset (about 3e-5 of
the distances from its centre and the camera's) and its lights are not so far away that the
shadow rays' 1e-6 relative stop gap hides occluders:
:meth:`Scene.check_precision` warns (:class:`SceneRangeWarning`) about scenes outside that
relative window.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float, Int

from .errors import SceneError

__all__ = [
    "Camera",
    "Materials",
    "Scene",
    "SceneRangeWarning",
    "default_light_intensity",
    "MAX_COORDINATE",
    "MAX_POSITION",
    "MAX_COLOR",
    "MAX_SHINE",
    "MIN_IOR",
    "range_message",
    "sphere_range_message",
]

#: Largest |coordinate| of a triangle vertex or of a sphere's box (centre +- radius).
MAX_COORDINATE = 1e9
#: Largest |coordinate| of a light position or of the camera's ``from`` and ``at``.
MAX_POSITION = 1e10
#: Largest |value| of a material colour, Kd, Ks, a light intensity or the background.
MAX_COLOR = 1e4
#: Largest Phong exponent (Shine); the smallest is 0.
MAX_SHINE = 1e9
#: Smallest index of refraction of a material that transmits (``T > 0``); the largest is its
#: inverse. NFF files write 0 for materials that do not transmit, which is not checked.
MIN_IOR = 1e-2

# kind: (lowest, highest, why); see the module docstring.
_RANGES = {
    "coordinate": (
        -MAX_COORDINATE,
        MAX_COORDINATE,
        f"a scene may sit anywhere within {MAX_COORDINATE:g} of the origin, at any size: "
        "move it nearer the origin, or scale it down",
    ),
    "position": (
        -MAX_POSITION,
        MAX_POSITION,
        f"lights and the camera may sit anywhere within {MAX_POSITION:g} of the origin: move "
        "them nearer",
    ),
    "colour": (
        -MAX_COLOR,
        MAX_COLOR,
        "shading multiplies colours, Kd, Ks and intensities in float32",
    ),
    "shine": (0.0, MAX_SHINE, "the Phong exponent: negative ones blow highlights up to inf"),
    "ior": (
        MIN_IOR,
        1.0 / MIN_IOR,
        "the index of refraction of a material that transmits (T > 0): the ratio of the "
        "speeds of light outside and inside",
    ),
}

# Mirrors of the renderer's constants that the relative window depends on (scene.py is upstream
# of the renderer and does not import it; tests/test_scene_range.py checks that they agree).
_OFFSET = 3e-5  # jaxrt.shade.OFFSET: rays start OFFSET * (FLOOR * size + max|p| + t) off surfaces
_OFFSET_FLOOR = 1e-3  # jaxrt.shade.OFFSET_FLOOR
_SHADOW_GAP = (
    1e-6  # shadow rays stop this fraction of their length short (jaxrt.renderer.integrator)
)
_MAX_OFFSET = 1e-3  # check_precision: largest offset, as a fraction of the scene's size
_MAX_SHADOW_GAP = 1e-2  # check_precision: largest shadow-ray gap, as a fraction of it
_MIN_SIZE = 1e-8  # check_precision: smallest scene size (triangles vanish below ~1e-10)


class SceneRangeWarning(UserWarning):
    """A scene within the supported range whose picture float32 cannot resolve: see
    :meth:`Scene.check_precision`."""


def range_message(what: str, value: float, kind: str) -> str | None:
    """Why ``value`` is outside the supported range of its ``kind``, or None if it is inside.

    Arguments:
        what: the value's name in the message ("sphere radius", "light colour", ...).
        value: the number. kind: "coordinate", "position", "colour" or "shine" (see the module
            docstring).
    """
    lo, hi, why = _RANGES[kind]
    if lo <= value <= hi:
        return None
    return f"{what} {value:g} is outside the supported range [{lo:g}, {hi:g}] ({why})"


def _first_outside(values, kind: str) -> int | None:
    """Flat index of the first value outside the range of ``kind``, or None."""
    lo, hi, _ = _RANGES[kind]
    flat = np.asarray(values, np.float64).reshape(-1)
    bad = (flat < lo) | (flat > hi)
    return int(np.argmax(bad)) if bad.any() else None


def _check_range(what: str, kind: str, entity: str | None = None, **arrays) -> None:
    """Raise a SceneError for the first value outside the range of ``kind``. With ``entity``
    (e.g. "material"), the arrays' last axis indexes entities and the message names the one."""
    for name, value in arrays.items():
        value = np.asarray(value, np.float64)
        k = _first_outside(value, kind)
        if k is None:
            continue
        msg = range_message(name.replace("_", " "), float(value.reshape(-1)[k]), kind)
        if entity is not None:
            count = value.shape[-1]
            msg = f"{entity} {k % count + 1} of {count}: {msg}"
        raise SceneError(f"{what}: {msg}")


def sphere_range_message(center, radius: float, what: str = "sphere") -> tuple[int, str] | None:
    """Why a ball (a sphere, a cone's end disc) reaches outside ``+-MAX_COORDINATE``: (which
    number is to blame: 0-2 a centre coordinate, 3 the radius; the message), or None."""
    center = np.asarray(center, np.float64).reshape(3)
    radius = abs(float(radius))
    msg = range_message(f"{what} radius", radius, "coordinate")
    if msg is not None:
        return 3, msg
    k = _first_outside(center, "coordinate")
    if k is not None:
        return k, range_message(f"{what} centre coordinate", float(center[k]), "coordinate")
    k = int(np.argmax(np.abs(center)))
    reach = abs(float(center[k])) + radius
    if reach > MAX_COORDINATE:
        return 3, range_message(f"{what} |centre| + radius", reach, "coordinate")
    return None


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera, as NFF's ``v`` block describes it.

    Arguments:
        eye: the eye position (NFF ``from``), shape (3,).
        at: the point seen at the image centre, shape (3,).
        up: the up vector; need not be unit nor perpendicular, shape (3,).
        fov: the full field of view in degrees, measured between the centres of the first and
            last pixel rows (NFF ``angle``). It applies to the larger image dimension.
        width, height: the resolution in pixels.
        hither: the near-plane distance, kept for NFF round trips only.
    """

    eye: Float[np.ndarray, 3]
    at: Float[np.ndarray, 3]
    up: Float[np.ndarray, 3]
    fov: float = 45.0
    width: int = 512
    height: int = 512
    hither: float = 1e-3

    def __post_init__(self):
        for name in ("eye", "at", "up"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(3)
            object.__setattr__(self, name, value)
        _check_finite("camera", eye=self.eye, at=self.at, up=self.up, fov=self.fov)
        if not (0.0 < self.fov < 180.0):
            raise SceneError(f"camera field of view must lie in (0, 180) degrees, got {self.fov}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise SceneError(f"camera resolution must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        forward = self.at - self.eye
        if np.linalg.norm(forward) == 0.0:
            raise SceneError("camera 'from' and 'at' coincide")
        for label, value in (("'from'", self.eye), ("'at'", self.at)):
            k = _first_outside(value, "position")
            if k is not None:
                msg = range_message(f"{label} coordinate", float(value[k]), "position")
                raise SceneError(f"camera: {msg}")
        peak = float(np.abs(self.up).max())
        if peak > 0.0:  # (a zero 'up' is parallel to every direction, below)
            length = peak * float(np.linalg.norm(self.up / peak))
            if not 1e-10 <= length <= 1e10:  # camera_basis squares it in float64
                raise SceneError(
                    f"camera: 'up' length {length:g} is outside the supported range [1e-10, 1e+10]"
                )
        if np.linalg.norm(np.cross(forward, self.up)) == 0.0:
            raise SceneError("camera 'up' is parallel to the viewing direction")

    def translated(self, offset) -> Camera:
        """The camera moved by ``offset`` (3,), in float64."""
        return self._local(-np.asarray(offset, np.float64), 1.0)

    def _local(self, origin, scale: float) -> Camera:
        """The camera in the frame :func:`jaxrt.build` traces a scene in: positions
        ``(x - origin) / scale`` in float64 (see :meth:`Scene._local`)."""
        o = np.asarray(origin, np.float64).reshape(3)
        return dataclasses.replace(
            self, eye=(self.eye - o) / scale, at=(self.at - o) / scale, hither=self.hither / scale
        )

    def with_resolution(self, width: int, height: int) -> Camera:
        """Return a copy of this camera with another resolution (same field of view)."""
        return dataclasses.replace(self, width=int(width), height=int(height))


@dataclasses.dataclass(frozen=True)
class Materials:
    """NFF ``f`` materials, one column per material.

    Arguments:
        color: base colour, shape (3, M), rows r, g, b.
        kd: diffuse weight, (M,).
        ks: specular weight; it weights both the Phong highlight and the reflected ray, (M,).
        shine: Phong exponent, (M,).
        transmittance: NFF ``T``, the weight of the refracted ray, (M,).
        ior: index of refraction (read where ``T > 0``: within [MIN_IOR, 1 / MIN_IOR]), (M,).
    """

    color: Float[np.ndarray, "3 M"]
    kd: Float[np.ndarray, " M"]
    ks: Float[np.ndarray, " M"]
    shine: Float[np.ndarray, " M"]
    transmittance: Float[np.ndarray, " M"]
    ior: Float[np.ndarray, " M"]

    def __post_init__(self):
        object.__setattr__(self, "color", np.asarray(self.color, np.float64).reshape(3, -1))
        for name in ("kd", "ks", "shine", "transmittance", "ior"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), np.float64).reshape(-1))
        _check_finite(
            "material",
            color=self.color,
            kd=self.kd,
            ks=self.ks,
            shine=self.shine,
            transmittance=self.transmittance,
            ior=self.ior,
        )
        _check_range("materials", "colour", "material", colour=self.color, Kd=self.kd, Ks=self.ks)
        _check_range("materials", "shine", "material", shine=self.shine)
        _check_range("materials", "colour", "material", T=self.transmittance)
        ior = np.where(self.transmittance > 0.0, self.ior, 1.0)
        _check_range("materials", "ior", "material", ior=ior)

    @property
    def count(self) -> int:
        return self.kd.shape[0]

    @staticmethod
    def single(color=(1.0, 1.0, 1.0), kd=1.0, ks=0.0, shine=1.0, transmittance=0.0, ior=1.0):
        """One material, with NFF's field order as keywords."""
        return Materials(np.reshape(color, (3, 1)), [kd], [ks], [shine], [transmittance], [ior])

    @staticmethod
    def concat(parts: list[Materials]) -> Materials:
        return Materials(
            np.concatenate([m.color for m in parts], axis=1),
            *(
                np.concatenate([getattr(m, f) for m in parts])
                for f in ("kd", "ks", "shine", "transmittance", "ior")
            ),
        )


def default_light_intensity(num_lights: int) -> float:
    """SPD's suggested intensity for a light with no colour: sqrt(L) / (2 L) for L lights."""
    return math.sqrt(num_lights) / (2.0 * num_lights) if num_lights else 0.0


@dataclasses.dataclass(frozen=True)
class Scene:
    """A scene: triangles, spheres, materials, point lights, background and camera.

    Arguments:
        tri_vertices: triangle corners, shape (3, 3, T): [corner, axis, triangle].
        tri_normals: per-corner shading normals, (3, 3, T), unit length. Flat triangles carry
            their geometric normal at every corner, so shading always interpolates.
        tri_smooth: whether a triangle came with vertex normals (NFF ``pp``), (T,).
        tri_material: material index per triangle, (T,).
        sph_center: sphere centres, (3, S).
        sph_radius: sphere radii, (S,), positive.
        sph_material: material index per sphere, (S,).
        materials: the material table.
        light_position: point-light positions, (3, L).
        light_color: light intensities per channel, (3, L). NFF lights without a colour get
            :func:`default_light_intensity` on every channel.
        background: colour of rays that hit nothing, (3,).
        camera: the view.
        name: a label for messages and file names.
    """

    tri_vertices: Float[np.ndarray, "3 3 T"]
    tri_normals: Float[np.ndarray, "3 3 T"]
    tri_smooth: Bool[np.ndarray, " T"]
    tri_material: Int[np.ndarray, " T"]
    sph_center: Float[np.ndarray, "3 S"]
    sph_radius: Float[np.ndarray, " S"]
    sph_material: Int[np.ndarray, " S"]
    materials: Materials
    light_position: Float[np.ndarray, "3 L"]
    light_color: Float[np.ndarray, "3 L"]
    background: Float[np.ndarray, 3]
    camera: Camera
    name: str = "scene"

    def __post_init__(self):
        conv = {
            "tri_vertices": (np.float64, (3, 3, -1)),
            "tri_normals": (np.float64, (3, 3, -1)),
            "tri_smooth": (np.bool_, (-1,)),
            "tri_material": (np.int32, (-1,)),
            "sph_center": (np.float64, (3, -1)),
            "sph_radius": (np.float64, (-1,)),
            "sph_material": (np.int32, (-1,)),
            "light_position": (np.float64, (3, -1)),
            "light_color": (np.float64, (3, -1)),
            "background": (np.float64, (3,)),
        }
        for name, (dtype, shape) in conv.items():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype).reshape(shape))
        _check_finite(
            f"scene {self.name!r}",
            triangle_vertices=self.tri_vertices,
            triangle_normals=self.tri_normals,
            sphere_centers=self.sph_center,
            sphere_radii=self.sph_radius,
            light_positions=self.light_position,
            light_colors=self.light_color,
            background=self.background,
        )
        t, s = self.num_triangles, self.num_spheres
        if (
            self.tri_normals.shape[2] != t
            or self.tri_smooth.shape[0] != t
            or self.tri_material.shape[0] != t
        ):
            raise SceneError("triangle arrays disagree in length")
        if self.sph_radius.shape[0] != s or self.sph_material.shape[0] != s:
            raise SceneError("sphere arrays disagree in length")
        if self.light_color.shape[1] != self.num_lights:
            raise SceneError("light arrays disagree in length")
        if s and np.any(self.sph_radius <= 0):
            raise SceneError("sphere radii must be positive")
        m = self.materials.count
        for kind, ids in (("triangle", self.tri_material), ("sphere", self.sph_material)):
            if ids.size and (ids.min() < 0 or ids.max() >= m):
                raise SceneError(f"{kind} material index out of range (have {m} materials)")
        self._check_ranges()

    def _check_ranges(self) -> None:
        """The supported range (module docstring), entity by entity."""
        what = f"scene {self.name!r}"
        _check_range(
            what,
            "coordinate",
            "triangle",
            vertex_coordinate=self.tri_vertices,
            shading_normal_component=self.tri_normals,
        )
        if self.num_spheres:
            bad = np.abs(self.sph_center).max(axis=0) + self.sph_radius > MAX_COORDINATE
            if bad.any():
                k = int(np.argmax(bad))
                _, msg = sphere_range_message(self.sph_center[:, k], self.sph_radius[k])
                raise SceneError(f"{what}: sphere {k + 1} of {self.num_spheres}: {msg}")
        _check_range(what, "position", "light", position_coordinate=self.light_position)
        _check_range(what, "colour", "light", colour=self.light_color)
        _check_range(what, "colour", background_colour=self.background)

    # Counts ------------------------------------------------------------------------------
    @property
    def num_triangles(self) -> int:
        return self.tri_vertices.shape[2]

    @property
    def num_spheres(self) -> int:
        return self.sph_radius.shape[0]

    @property
    def num_lights(self) -> int:
        return self.light_position.shape[1]

    @property
    def num_primitives(self) -> int:
        return self.num_triangles + self.num_spheres

    # Geometry queries ---------------------------------------------------------------------
    def primitive_bounds(self) -> tuple[Float[np.ndarray, "3 N"], Float[np.ndarray, "3 N"]]:
        """Axis-aligned bounds of every primitive in id order: (lo, hi), each (3, N)."""
        tri_lo = self.tri_vertices.min(axis=0)
        tri_hi = self.tri_vertices.max(axis=0)
        sph_lo = self.sph_center - self.sph_radius
        sph_hi = self.sph_center + self.sph_radius
        return np.concatenate([tri_lo, sph_lo], axis=1), np.concatenate([tri_hi, sph_hi], axis=1)

    def bounds(self) -> tuple[Float[np.ndarray, 3], Float[np.ndarray, 3]]:
        """The scene box (lo, hi), each (3,). An empty scene gives a unit box at the origin."""
        if self.num_primitives == 0:
            return np.full(3, -0.5), np.full(3, 0.5)
        lo, hi = self.primitive_bounds()
        return lo.min(axis=1), hi.max(axis=1)

    def centre(self) -> Float[np.ndarray, 3]:
        """The middle of :meth:`bounds`, in float64: the point :func:`jaxrt.build` puts at the
        origin before anything becomes float32."""
        lo, hi = self.bounds()
        return (lo + hi) / 2.0

    def translated(self, offset) -> Scene:
        """The scene moved by ``offset`` (3,), in float64: primitives, lights and camera."""
        return dataclasses.replace(self, **self._moved(offset))

    def _local(self, origin, scale: float = 1.0) -> Scene:
        """The scene in the frame :func:`jaxrt.build` traces it in: every position
        ``(x - origin) / scale`` and every radius over ``scale``, in float64 (the centre and the
        size of :meth:`frame`). The arrays are moved, not checked again (a checked scene only
        shrinks towards its centre)."""
        local = copy.copy(self)
        for name, value in self._moved(-np.asarray(origin, np.float64), scale).items():
            object.__setattr__(local, name, value)
        return local

    def frame(self) -> tuple[Float[np.ndarray, 3], float]:
        """Where :func:`jaxrt.build` puts the scene before anything becomes float32: (origin,
        scale), its box's centre and its size (1 for a scene of no size). Traced in
        coordinates ``(x - origin) / scale``, a scene moved or scaled by any factor gives the
        same float32 numbers, to the last bit or so, and renders the same picture."""
        size = self.size()
        return self.centre(), (size if 0.0 < size < np.inf else 1.0)

    def _moved(self, offset, scale: float = 1.0) -> dict:
        """The fields that hold positions and lengths, moved by ``offset`` (3,) and then
        divided by ``scale``, in float64."""
        v = np.asarray(offset, np.float64).reshape(3)
        return dict(
            tri_vertices=(self.tri_vertices + v[None, :, None]) / scale,
            sph_center=(self.sph_center + v[:, None]) / scale,
            sph_radius=self.sph_radius / scale,
            light_position=(self.light_position + v[:, None]) / scale,
            camera=self.camera._local(-v, scale),
        )

    def size(self) -> float:
        """The scene's size: the diagonal of :meth:`bounds` (computed without underflow)."""
        lo, hi = self.bounds()
        extent = hi - lo
        peak = float(extent.max())
        return peak * float(np.linalg.norm(extent / peak)) if peak > 0.0 else 0.0

    def check_precision(self, *, stacklevel: int = 2) -> str | None:
        """Warn if float32 cannot resolve this scene's shadows and reflections (the relative
        window of the supported range); return the warning's text, or None if there is none.

        Two figures of the renderer set that window: a secondary ray starts about
        ``3e-5 * (1e-3 size + max|p| + t)`` off the surface (``jaxrt.shade.offset_scale``; p the hit
        point about the scene's centre, where :func:`jaxrt.build` puts the origin, t the ray's
        length), and a shadow ray stops ``1e-6`` of its length short of the point. This warns
        (:class:`SceneRangeWarning`) where the first, taken at the scene box's largest
        coordinate about its centre (or the camera's) and its farthest corner from the camera,
        exceeds
        1/1000 of the scene's size (its box's diagonal), where the second, for the farthest
        light, exceeds 1/100 of it, or where the size is below 1e-8 (float32 squares of edge
        lengths underflow: triangles vanish below about 1e-10). Measured on spheres resting on a
        floor at 48x48: an offset of 4e-4 of the size changes 1 % of the pixels (near the
        contacts), 3.5e-3 of it 5 % (visible speckles); lights 1e5 sizes away lose an eighth of
        the shadows, 1e6 away all of them. Details much smaller than the scene (small spheres in
        a big room) are not looked at.
        """
        lo, hi = self.bounds()
        size = self.size()
        if not size > 0.0:  # a single point
            return None
        corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(3, -1)
        eye = self.camera.eye
        far = float(np.linalg.norm(corners - eye[:, None], axis=0).max())
        # Traced about the scene's centre (jaxrt.build puts it at the origin).
        centre = (lo + hi) / 2.0
        magnitude = max(
            float(np.abs(corners - centre[:, None]).max()), float(np.abs(eye - centre).max())
        )
        offset = _OFFSET * (_OFFSET_FLOOR * size + magnitude + far)
        problems = []
        if size < _MIN_SIZE:
            problems.append(
                f"its size {size:.3g} is below {_MIN_SIZE:g}, where float32 squares of its "
                "lengths underflow (scale the scene up)"
            )
        if offset > _MAX_OFFSET * size:
            problems.append(
                f"secondary rays start {offset:.3g} off surfaces, more than 1/1000 of its size "
                f"{size:.3g} (move the scene nearer the origin, the camera nearer the scene, or "
                "scale the scene up)"
            )
        if self.num_lights:
            lights = self.light_position[:, None, :]
            gap = _SHADOW_GAP * float(np.linalg.norm(corners[:, :, None] - lights, axis=0).max())
            if gap > _MAX_SHADOW_GAP * size:
                problems.append(
                    f"shadow rays stop {gap:.3g} short of the points they test, more than 1/100 "
                    f"of its size {size:.3g} (move the lights nearer)"
                )
        if not problems:
            return None
        message = (
            f"scene {self.name!r}: float32 cannot resolve its shadows and reflections: "
            + "; ".join(problems)
        )
        warnings.warn(message, SceneRangeWarning, stacklevel=stacklevel)
        return message

    def replace(self, **changes) -> Scene:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        return (
            f"Scene({self.name!r}: {self.num_triangles} triangles, {self.num_spheres} spheres, "
            f"{self.num_lights} lights, {self.materials.count} materials, "
            f"{self.camera.width}x{self.camera.height})"
        )

    # Construction -------------------------------------------------------------------------
    @staticmethod
    def build(
        *,
        triangles=None,
        triangle_normals=None,
        triangle_material=None,
        spheres=None,
        sphere_material=None,
        materials: Materials | None = None,
        lights=None,
        light_colors=None,
        background=(0.0, 0.0, 0.0),
        camera: Camera | None = None,
        name: str = "scene",
    ) -> Scene:
        """Make a scene from the natural array-of-structures shapes users have at hand.

        Arguments:
            triangles: (T, 3, 3) corners [triangle, corner, axis], or None.
            triangle_normals: (T, 3, 3) per-corner normals, or None for flat shading.
            triangle_material, sphere_material: material index per primitive (default 0).
            spheres: (S, 4) rows (cx, cy, cz, r), or None.
            materials: the material table (default: one white Lambertian material).
            lights: (L, 3) positions; light_colors: (L, 3), default SPD's intensity.
            background: rgb; camera: the view (default: one that frames the scene).

        Returns:
            The :class:`Scene`, in structure-of-arrays layout.

        Raises:
            SceneError: non-finite values, or values outside the supported range (module
                docstring), naming the entity. A scene float32 cannot resolve gets a
                :class:`SceneRangeWarning` (:meth:`Scene.check_precision`).

        Example:
            >>> s = Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
            >>> s.num_spheres, s.num_lights
            (1, 1)
        """
        tris = _rows_of(triangles, (3, 3))
        sph = _rows_of(spheres, (4,))
        lights = _rows_of(lights, (3,))
        tri_v, tri_n, smooth = _triangle_arrays(tris, triangle_normals)
        if light_colors is None:
            light_colors = np.full((lights.shape[0], 3), default_light_intensity(lights.shape[0]))
        scene = Scene(
            tri_vertices=tri_v,
            tri_normals=tri_n,
            tri_smooth=smooth,
            tri_material=np.zeros(tris.shape[0], np.int32)
            if triangle_material is None
            else triangle_material,
            sph_center=np.ascontiguousarray(sph[:, :3].T),
            sph_radius=sph[:, 3],
            sph_material=np.zeros(sph.shape[0], np.int32)
            if sphere_material is None
            else sphere_material,
            materials=materials or Materials.single(),
            light_position=np.ascontiguousarray(lights.T),
            light_color=np.ascontiguousarray(np.asarray(light_colors, np.float64).reshape(-1, 3).T),
            background=background,
            camera=camera or Camera(eye=[0, 0, 1], at=[0, 0, 0], up=[0, 1, 0]),
            name=name,
        )
        if camera is None:
            scene = scene.replace(camera=framing_camera(scene))
        scene.check_precision(stacklevel=3)
        return scene


def _rows_of(values, shape: tuple[int, ...]) -> np.ndarray:
    """:meth:`Scene.build`'s array-of-structures input as float64 rows of ``shape`` (none for
    None)."""
    if values is None:
        return np.zeros((0, *shape))
    return np.asarray(values, np.float64).reshape(-1, *shape)


class _TriangleArrays(NamedTuple):
    """A scene's triangle fields in (corner, axis, T) layout, as :meth:`Scene.build` makes them."""

    vertices: Float[np.ndarray, "3 3 T"]
    normals: Float[np.ndarray, "3 3 T"]
    smooth: np.ndarray  # (T,) bool: the normals came with the triangles


def _triangle_arrays(tris: Float[np.ndarray, "T 3 3"], triangle_normals) -> _TriangleArrays:
    """The corners of ``tris`` [triangle, corner, axis] transposed, with their normals: the
    given per-corner ones normalised (smooth), or else each face's normal at every corner."""
    tri_v = np.ascontiguousarray(tris.transpose(1, 2, 0))
    if triangle_normals is None:
        n = face_normals(tri_v)
        tri_n = np.broadcast_to(n[None], (3, 3, tris.shape[0])).copy()
        smooth = np.zeros(tris.shape[0], bool)
    else:
        tri_n = normalize_rows(
            np.asarray(triangle_normals, np.float64).reshape(-1, 3, 3).transpose(1, 2, 0)
        )
        smooth = np.ones(tris.shape[0], bool)
    return _TriangleArrays(tri_v, tri_n, smooth)


def face_normals(tri_v: Float[np.ndarray, "3 3 T"]) -> Float[np.ndarray, "3 T"]:
    """Unit geometric normals (v1-v0) x (v2-v0) of triangles in (corner, axis, T) layout.

    Degenerate triangles get the normal (0, 0, 1).
    """
    n = np.cross((tri_v[1] - tri_v[0]).T, (tri_v[2] - tri_v[0]).T).T
    length = np.sqrt((n * n).sum(axis=0))
    bad = length == 0
    n[:, bad] = np.array([[0.0], [0.0], [1.0]])
    length[bad] = 1.0
    return n / length


def normalize_rows(v: np.ndarray) -> np.ndarray:
    """Normalise per-corner vectors in (corner, axis, T) layout to unit length along the axis."""
    length = np.sqrt((v * v).sum(axis=1, keepdims=True))
    return v / np.where(length == 0, 1.0, length)


def framing_camera(scene: Scene, fov: float = 45.0, width: int = 512, height: int = 512) -> Camera:
    """A camera that looks at the scene box from the +x, -y, +z octant and frames all of it."""
    lo, hi = scene.bounds()
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    direction = np.array([1.0, -1.5, 0.8])
    direction /= np.linalg.norm(direction)
    distance = radius / math.sin(math.radians(fov) / 2) * 1.05
    # Z is up in SPD scenes; fall back to +Y if the view is too steep (never with this direction).
    return Camera(
        eye=centre + direction * distance,
        at=centre,
        up=[0, 0, 1],
        fov=fov,
        width=width,
        height=height,
        hither=radius * 1e-3,
    )


def default_light_for(scene: Scene) -> np.ndarray:
    """One light above and behind the camera of a scene, shape (1, 3), for meshes without lights."""
    lo, hi = scene.bounds()
    cam = scene.camera
    size = float(np.linalg.norm(hi - lo))
    up = cam.up / np.linalg.norm(cam.up)
    # Within the supported range: a camera near MAX_POSITION could push it past.
    return np.clip(cam.eye + up * size * 0.5, -MAX_POSITION, MAX_POSITION)[None, :]


def _check_finite(what: str, **arrays) -> None:
    for name, value in arrays.items():
        if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
            raise SceneError(f"{what}: {name.replace('_', ' ')} contain NaN or infinite values")
