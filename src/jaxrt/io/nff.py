"""Reading and writing NFF, the scene format of Eric Haines' Standard Procedural Databases.

The reader is token based (entities may spread over lines, as some SPD output does) but keeps
the line of every token for error messages: any malformed input raises
:class:`~jaxrt.errors.SceneFileError` with the 1-based line and what was expected.

Supported entities: ``v`` (view block), ``b``, ``l x y z [r g b]``, ``f``, ``c`` (tessellated
into smooth-shaded triangles), ``s``, ``p N`` (any polygon, concave ones included, triangulated
with ear clipping) and ``pp N`` (smooth patches). ``#`` starts a comment running to the end of
the line.

Conventions where the NFF text leaves room:

* Lights without a colour get :func:`jaxrt.scene.default_light_intensity` ``(L)`` on every
  channel, L being the number of lights in the file (SPD's ``sqrt(L) / (2 L)``).
* Objects before the first ``f`` get a default material: white, Kd 1, Ks 0, Shine 1, T 0,
  ior 1. Every ``f`` line makes one new material.
* A negative sphere radius (NFF: "inside only") is read as its absolute value. A cone whose two
  radii are both negative ("inside only") gets inward normals and inward-facing triangles.
* A file with no ``v`` block gets :func:`jaxrt.scene.framing_camera`; a file with no lights gets
  one light from :func:`jaxrt.scene.default_light_for` with intensity
  ``default_light_intensity(1)``.

The writer prints every float in shortest round-trip form (``repr``), so ``parse_nff(format_nff(
scene))`` reproduces the scene's geometry, camera, lights and per-primitive materials exactly.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ..errors import MAX_IMAGE_SIDE, SceneError, SceneFileError
from ..errors import QUOTE_CHARS as _QUOTE_CHARS
from ..errors import quote_token as _quote
from ..scene import (
    MAX_COORDINATE,
    Camera,
    Materials,
    Scene,
    default_light_for,
    default_light_intensity,
    face_normals,
    framing_camera,
    range_message,
    sphere_range_message,
)
from ..tessellate import cones
from ._atomic import write_atomically
from ._files import read_file

__all__ = ["load_nff", "parse_nff", "save_nff", "format_nff"]

_KEYWORDS = ("v", "b", "l", "f", "c", "s", "p", "pp")
_COMMENT = re.compile(r"#[^\n]*")
_DEFAULT_MATERIAL = (1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0)  # r g b Kd Ks Shine T ior


def load_nff(path, *, cone_segments: int = 12, max_bytes: int | None = None) -> Scene:
    """Read an NFF file.

    Only a regular file is read (a FIFO, device or directory is refused without opening it), as
    UTF-8 (a leading byte-order mark is skipped; undecodable bytes become U+FFFD and are then
    reported as bad tokens).

    Arguments:
        path: the ``.nff`` file.
        cone_segments: quads around the axis of each tessellated cone (``2 * cone_segments``
            triangles per ``c``).
        max_bytes: the largest file read, in bytes; default ``$JAXRT_MAX_FILE_BYTES`` or else
            2 GiB (``jaxrt.io._files.DEFAULT_MAX_FILE_BYTES``).

    Returns:
        The :class:`~jaxrt.scene.Scene`, named after the file's stem.

    Raises:
        SceneFileError: the file is missing, not a regular file, larger than ``max_bytes``,
            unreadable or malformed (with the line number).
    """
    path = Path(path)
    text = read_file(path, max_bytes).decode("utf-8", errors="replace")
    return parse_nff(text, path=str(path), cone_segments=cone_segments, name=path.stem)


def parse_nff(
    text: str, path: str = "<string>", *, cone_segments: int = 12, name: str | None = None
) -> Scene:
    """Parse NFF text into a :class:`~jaxrt.scene.Scene`.

    Arguments:
        text: the file contents.
        path: the name used in error messages.
        cone_segments: see :func:`load_nff`.
        name: the scene name (default: the stem of ``path``).

    Raises:
        SceneFileError: malformed input, with the 1-based line of the offending token.
    """
    if int(cone_segments) < 3:
        raise SceneError(f"cone_segments must be at least 3, got {cone_segments}")
    if name is None:
        name = Path(path).stem if path != "<string>" else "scene"
    return _Parser(text, str(path), cone_segments).parse(name)


class _Parser:
    def __init__(self, text: str, path: str, cone_segments: int):
        if text.startswith("\ufeff"):  # a UTF-8 byte-order mark (Windows editors write one)
            text = text[1:]
        if "\r" in text:
            text = text.replace("\r\n", "\n").replace("\r", "\n")
        if "#" in text:
            text = _COMMENT.sub("", text)
        self.text = text
        self.tokens = text.split()
        self.path = path
        self.cone_segments = int(cone_segments)
        self._line_ends = None
        # Accumulators.
        self.camera_args = None
        self.view_token = None
        self.background = (0.0, 0.0, 0.0)
        self.lights: list[tuple[float, ...]] = []
        self.light_rgb: list[tuple[float, float, float] | None] = []
        self.materials: list[tuple[float, ...]] = []
        self.current = -1
        # Triangle chunks: (vertices (n,3,3), normals (n,3,3) or None for flat, material).
        self.tri_chunks: list[tuple[np.ndarray, np.ndarray | None, int]] = []
        self.sph_chunks: list[tuple[np.ndarray, int]] = []  # ((n,4), material)

    # Errors and line numbers ------------------------------------------------------------
    def line_of(self, index: int) -> int:
        """1-based line of token ``index`` (or of the last token if index is past the end)."""
        if not self.tokens:
            return 1
        index = min(index, len(self.tokens) - 1)
        if self._line_ends is None:
            counts = np.fromiter((len(ln.split()) for ln in self.text.split("\n")), np.int64)
            self._line_ends = np.cumsum(counts)
        return int(np.searchsorted(self._line_ends, index, side="right")) + 1

    def error(self, index: int, message: str) -> SceneFileError:
        """The error at token ``index``. A message that quotes that token whole, when it is long
        or not printable, gets the short form of :func:`_quote` instead (a safety net: messages
        should quote with :meth:`quote`)."""
        if index < len(self.tokens):
            tok = self.tokens[index]
            if (len(tok) > _QUOTE_CHARS or not tok.isprintable()) and f"'{tok}'" in message:
                message = message.replace(f"'{tok}'", _quote(tok))
            elif len(tok) > _QUOTE_CHARS and tok in message:
                message = message.replace(tok, _quote(tok))
        return SceneFileError(self.path, self.line_of(index), message)

    def quote(self, index: int) -> str:
        """Token ``index`` quoted for an error message (see :func:`_quote`)."""
        return _quote(self.tokens[index])

    # Token readers ------------------------------------------------------------------------
    def numbers(self, i: int, n: int, after: str, context: str | None = None) -> list[float]:
        """Read ``n`` finite numbers starting at token ``i``."""
        toks = self.tokens
        out = []
        for k in range(i, i + n):
            if k >= len(toks):
                where = f" in {context}" if context else ""
                raise self.error(
                    k,
                    f"unexpected end of file{where}: expected {n} numbers "
                    f"after '{after}', got {k - i}",
                )
            try:
                x = float(toks[k])
            except ValueError:
                raise self.error(
                    k, f"expected {n} numbers after '{after}', got {self.quote(k)}"
                ) from None
            if not math.isfinite(x):
                raise self.error(k, f"non-finite number {self.quote(k)} after '{after}'")
            out.append(x)
        return out

    def keyword(self, i: int, word: str, block: str) -> None:
        toks = self.tokens
        if i >= len(toks):
            raise self.error(i, f"unexpected end of file in {block}: expected '{word}'")
        if toks[i] != word:
            raise self.error(i, f"expected '{word}' in {block}, got {self.quote(i)}")

    def material(self) -> int:
        if self.current < 0:
            self.materials.append(_DEFAULT_MATERIAL)
            self.current = len(self.materials) - 1
        return self.current

    # Main loop ------------------------------------------------------------------------------
    def parse(self, name: str) -> Scene:
        toks = self.tokens
        n = len(toks)
        i = 0
        handlers = {
            "v": self.view,
            "b": self.background_,
            "l": self.light,
            "f": self.material_,
            "c": self.cone,
            "s": self.sphere,
            "p": self.polygon,
            "pp": self.patch,
        }
        while i < n:
            tok = toks[i]
            handler = handlers.get(tok)
            if handler is None:
                if _is_number(tok):
                    raise self.error(
                        i,
                        f"unexpected number {self.quote(i)}: "
                        f"expected an entity ({', '.join(_KEYWORDS)})",
                    )
                raise self.error(i, f"unknown entity {self.quote(i)}")
            i = handler(i)
        return self.finish(name)

    def view(self, i: int) -> int:
        if self.camera_args is not None:
            raise self.error(
                i, f"second 'v' block (the first is on line {self.line_of(self.view_token)})"
            )
        start = i
        self.view_token = i
        block = "view block"
        i += 1
        values = {}
        for word, count in (
            ("from", 3),
            ("at", 3),
            ("up", 3),
            ("angle", 1),
            ("hither", 1),
            ("resolution", 2),
        ):
            self.keyword(i, word, block)
            values[word] = self.numbers(i + 1, count, word, block)
            if word == "resolution":
                for k, r in enumerate(values[word]):
                    if r <= 0 or r != int(r):
                        raise self.error(
                            i + 1 + k,
                            f"resolution must be positive integers, got {self.quote(i + 1 + k)}",
                        )
                    if r > MAX_IMAGE_SIDE:
                        raise self.error(
                            i + 1 + k,
                            f"resolution must be at most {MAX_IMAGE_SIDE} pixels per side, "
                            f"got {self.quote(i + 1 + k)}",
                        )
            if word == "angle" and not 0.0 < values[word][0] < 180.0:
                raise self.error(
                    i + 1, f"angle must lie in (0, 180) degrees, got {self.quote(i + 1)}"
                )
            if word in ("from", "at"):
                self.check_range(i + 1, values[word], "position", f"view '{word}' coordinate")
            i += 1 + count
        self.camera_args = dict(
            eye=values["from"],
            at=values["at"],
            up=values["up"],
            fov=values["angle"][0],
            hither=values["hither"][0],
            width=int(values["resolution"][0]),
            height=int(values["resolution"][1]),
        )
        try:
            Camera(**self.camera_args)
        except SceneError as exc:
            raise self.error(start, f"invalid view: {exc}") from None
        return i

    def background_(self, i: int) -> int:
        self.background = tuple(self.numbers(i + 1, 3, "b"))
        self.check_range(i + 1, self.background, "colour", "background colour")
        return i + 4

    def light(self, i: int) -> int:
        pos = self.numbers(i + 1, 3, "l")
        self.check_range(i + 1, pos, "position", "light position coordinate")
        i += 4
        rgb = None
        if i < len(self.tokens) and _is_number(self.tokens[i]):
            rgb = tuple(self.numbers(i, 3, "l x y z"))
            self.check_range(i, rgb, "colour", "light colour")
            i += 3
        self.lights.append(tuple(pos))
        self.light_rgb.append(rgb)
        return i

    def material_(self, i: int) -> int:
        vals = self.numbers(i + 1, 8, "f")
        for k, what in enumerate(("colour (red)", "colour (green)", "colour (blue)", "Kd", "Ks")):
            self.check_range(i + 1 + k, vals[k : k + 1], "colour", f"material {what}")
        self.check_range(i + 6, vals[5:6], "shine", "material Shine")
        self.check_range(i + 7, vals[6:7], "colour", "material T")
        if vals[6] > 0.0:  # the index of refraction matters only where the material transmits
            self.check_range(i + 8, vals[7:8], "ior", "material index of refraction")
        self.materials.append(tuple(vals))
        self.current = len(self.materials) - 1
        return i + 9

    def check_range(self, i: int, values, kind: str, what: str) -> None:
        """Refuse the first of ``values`` (read from tokens ``i, i + 1, ...``) outside the
        supported range of ``kind`` (see :mod:`jaxrt.scene`), at its token's line."""
        for k, x in enumerate(values):
            msg = range_message(what, x, kind)
            if msg is not None:
                raise self.error(i + k, msg)

    def cone(self, i: int) -> int:
        vals = self.numbers(i + 1, 8, "c", "cone")
        base, rb, apex, ra = np.array(vals[:3]), vals[3], np.array(vals[4:7]), vals[7]
        for first, what in ((0, "cone base"), (4, "cone apex")):  # the end discs lie in balls
            found = sphere_range_message(vals[first : first + 3], vals[first + 3], what)
            if found is not None:
                raise self.error(i + 1 + first + found[0], found[1])
        if np.array_equal(base, apex):
            raise self.error(i, "degenerate cone: base and apex coincide")
        try:
            tri, nrm = cones(base[None], [rb], apex[None], [ra], segments=self.cone_segments)
        except ValueError as exc:
            raise self.error(i, f"cannot tessellate cone: {exc}") from None
        if rb < 0 and ra < 0:  # inside only: face inwards
            tri = tri[:, [0, 2, 1]]
            nrm = -nrm[:, [0, 2, 1]]
        self.tri_chunks.append((tri, nrm, self.material()))
        return i + 9

    def sphere(self, i: int) -> int:
        toks = self.tokens
        n = len(toks)
        j = i
        while j + 4 < n and toks[j] == "s":
            j += 5
        count = (j - i) // 5
        if count > 1:  # fast path: a run of spheres, converted at once
            nums = toks[i:j]
            del nums[::5]
            try:
                arr = np.fromiter(map(float, nums), np.float64, len(nums)).reshape(count, 4)
            except ValueError:
                arr = None
            if (
                arr is not None
                and np.isfinite(arr).all()
                and (arr[:, 3] != 0).all()
                and (np.abs(arr[:, :3]).max(axis=1) + np.abs(arr[:, 3]) <= MAX_COORDINATE).all()
            ):
                arr[:, 3] = np.abs(arr[:, 3])
                self.sph_chunks.append((arr, self.material()))
                return j
        # Slow path, sphere by sphere, with precise error messages.
        rows = []
        for k in range(max(count, 1)):
            at = i + 5 * k
            vals = self.numbers(at + 1, 4, "s", "sphere")
            if vals[3] == 0.0:
                raise self.error(at + 4, "sphere radius must not be zero")
            found = sphere_range_message(vals[:3], vals[3])
            if found is not None:
                raise self.error(at + 1 + found[0], found[1])
            vals[3] = abs(vals[3])
            rows.append(vals)
        self.sph_chunks.append((np.array(rows), self.material()))
        return i + 5 * len(rows)

    def count(self, i: int, kw: str) -> int:
        toks = self.tokens
        if i >= len(toks):
            raise self.error(i, f"unexpected end of file: expected a vertex count after '{kw}'")
        try:
            n = int(toks[i])
        except ValueError:
            raise self.error(
                i, f"expected a vertex count after '{kw}', got {self.quote(i)}"
            ) from None
        if n < 3:
            raise self.error(i, f"a polygon needs at least 3 vertices, got {n}")
        return n

    def vertices(self, i: int, count: int, width: int, what: str) -> np.ndarray:
        """Read ``count`` vertices of ``width`` numbers each from token ``i``."""
        toks = self.tokens
        end = i + count * width
        if end <= len(toks):
            try:
                arr = np.array([float(t) for t in toks[i:end]])
                if np.isfinite(arr).all():
                    arr = arr.reshape(count, width)
                    if np.abs(arr[:, :3]).max() <= MAX_COORDINATE:  # positions; then normals
                        return arr
            except ValueError:
                pass
        for v in range(count):  # find the exact problem
            k0 = i + v * width
            for k in range(k0, k0 + width):
                if k >= len(toks):
                    raise self.error(
                        k, f"unexpected end of file in {what}: expected {count} vertices, got {v}"
                    )
                try:
                    x = float(toks[k])
                except ValueError:
                    raise self.error(
                        k,
                        f"expected {width} numbers for vertex {v + 1} of {what} "
                        f"({count} vertices), got '{toks[k]}'",
                    ) from None
                if not math.isfinite(x):
                    raise self.error(k, f"non-finite number '{toks[k]}' in {what}")
                if k - k0 < 3:  # a position (patches go on with a normal)
                    msg = range_message(f"{what} vertex {v + 1} coordinate", x, "coordinate")
                    if msg is not None:
                        raise self.error(k, msg)
        raise AssertionError("unreachable")  # pragma: no cover

    def _run(self, i: int, kw: str, stride: int) -> int:
        """End token of a run of ``kw 3`` triangles starting at ``i`` (each ``stride`` tokens)."""
        toks = self.tokens
        n = len(toks)
        j = i
        while j + stride <= n and toks[j] == kw and toks[j + 1] == "3":
            j += stride
        return j

    def _batch(self, i: int, j: int, stride: int) -> np.ndarray | None:
        nums = self.tokens[i:j]
        del nums[::stride]
        del nums[:: stride - 1]
        try:
            arr = np.fromiter(map(float, nums), np.float64, len(nums))
        except ValueError:
            return None
        # Out of range (normals of patches too, the slow path tells which): the slow path.
        return arr if np.isfinite(arr).all() and np.abs(arr).max() <= MAX_COORDINATE else None

    def polygon(self, i: int) -> int:
        j = self._run(i, "p", 11)
        if (j - i) // 11 > 1:
            arr = self._batch(i, j, 11)
            if arr is not None:
                self.tri_chunks.append((arr.reshape(-1, 3, 3), None, self.material()))
                return j
            while i < j:  # one of them is malformed: find it the slow way
                i = self._polygon(i)
            return i
        return self._polygon(i)

    def _polygon(self, i: int) -> int:
        n = self.count(i + 1, "p")
        pts = self.vertices(i + 2, n, 3, "polygon")
        tri = pts[None] if n == 3 else pts[_triangulate(pts)]
        self.tri_chunks.append((tri, None, self.material()))
        return i + 2 + 3 * n

    def patch(self, i: int) -> int:
        j = self._run(i, "pp", 20)
        if (j - i) // 20 > 1:
            arr = self._batch(i, j, 20)
            if arr is not None:
                arr = arr.reshape(-1, 3, 6)
                self.tri_chunks.append((arr[:, :, :3], arr[:, :, 3:], self.material()))
                return j
            while i < j:  # one of them is malformed: find it the slow way
                i = self._patch(i)
            return i
        return self._patch(i)

    def _patch(self, i: int) -> int:
        n = self.count(i + 1, "pp")
        data = self.vertices(i + 2, n, 6, "polygonal patch")
        idx = np.arange(3)[None] if n == 3 else _triangulate(data[:, :3])
        self.tri_chunks.append((data[idx, :3], data[idx, 3:], self.material()))
        return i + 2 + 6 * n

    # Assembly -------------------------------------------------------------------------------
    def finish(self, name: str) -> Scene:
        chunks = self.tri_chunks
        if chunks:
            tri = np.concatenate([c[0] for c in chunks]).transpose(1, 2, 0)
            smooth = np.concatenate([np.full(len(c[0]), c[1] is not None) for c in chunks])
            tri_mat = np.concatenate([np.full(len(c[0]), c[2], np.int32) for c in chunks])
            nrm = np.empty_like(tri)
            if (~smooth).any():
                flat = face_normals(np.ascontiguousarray(tri[:, :, ~smooth]))
                nrm[:, :, ~smooth] = flat[None]
            if smooth.any():
                given = np.concatenate([c[1] for c in chunks if c[1] is not None]).transpose(
                    1, 2, 0
                )
                nrm[:, :, smooth] = _unit_normals(given, np.ascontiguousarray(tri[:, :, smooth]))
        else:
            tri = nrm = np.zeros((3, 3, 0))
            smooth = np.zeros(0, bool)
            tri_mat = np.zeros(0, np.int32)
        if self.sph_chunks:
            sph = np.concatenate([c[0] for c in self.sph_chunks])
            sph_mat = np.concatenate([np.full(len(c[0]), c[1], np.int32) for c in self.sph_chunks])
        else:
            sph = np.zeros((0, 4))
            sph_mat = np.zeros(0, np.int32)
        mats = np.array(self.materials or [_DEFAULT_MATERIAL], np.float64).reshape(-1, 8)
        materials = Materials(
            mats[:, :3].T, mats[:, 3], mats[:, 4], mats[:, 5], mats[:, 6], mats[:, 7]
        )
        num_lights = len(self.lights)
        fallback = default_light_intensity(num_lights)
        light_pos = np.array(self.lights, np.float64).reshape(-1, 3)
        light_col = np.array(
            [rgb if rgb is not None else (fallback,) * 3 for rgb in self.light_rgb], np.float64
        ).reshape(-1, 3)
        placeholder = Camera(eye=[0.0, 0.0, 1.0], at=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
        try:
            scene = Scene(
                tri_vertices=np.ascontiguousarray(tri),
                tri_normals=np.ascontiguousarray(nrm),
                tri_smooth=smooth,
                tri_material=tri_mat,
                sph_center=np.ascontiguousarray(sph[:, :3].T),
                sph_radius=sph[:, 3].copy(),
                sph_material=sph_mat,
                materials=materials,
                light_position=np.ascontiguousarray(light_pos.T),
                light_color=np.ascontiguousarray(light_col.T),
                background=self.background,
                camera=Camera(**self.camera_args) if self.camera_args else placeholder,
                name=name,
            )
            if self.camera_args is None:
                scene = scene.replace(camera=framing_camera(scene))
            if num_lights == 0:
                scene = scene.replace(
                    light_position=default_light_for(scene).T,
                    light_color=np.full((3, 1), default_light_intensity(1)),
                )
        except SceneError as exc:
            raise SceneFileError(self.path, None, str(exc)) from None
        scene.check_precision()  # a SceneRangeWarning where float32 cannot resolve it
        return scene


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _unit_normals(given: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Normalise per-corner normals (corner, axis, T); keep ones already unit bit-for-bit.

    Zero normals are replaced by the triangle's geometric normal.
    """
    length = np.sqrt((given * given).sum(axis=1, keepdims=True))
    zero = length == 0
    scale = np.where(np.abs(length - 1.0) <= 1e-12, 1.0, np.where(zero, 1.0, length))
    out = given / scale
    if zero.any():
        flat = np.broadcast_to(face_normals(tri)[None], out.shape)
        out = np.where(zero, flat, out)
    return out


def _triangulate(pts: np.ndarray) -> np.ndarray:
    """Triangle corner indices (K, 3) of a planar polygon (N, 3), N >= 3, any shape.

    The polygon is projected onto the coordinate plane its normal (Newell's method) is most
    aligned with and triangulated by ear clipping (mapbox_earcut); each triangle is wound to
    agree with the polygon's normal. A degenerate polygon falls back to a fan.
    """
    import mapbox_earcut

    n = len(pts)
    nxt = np.roll(pts, -1, axis=0)
    normal = np.array(
        [
            ((pts[:, 1] - nxt[:, 1]) * (pts[:, 2] + nxt[:, 2])).sum(),
            ((pts[:, 2] - nxt[:, 2]) * (pts[:, 0] + nxt[:, 0])).sum(),
            ((pts[:, 0] - nxt[:, 0]) * (pts[:, 1] + nxt[:, 1])).sum(),
        ]
    )
    fan = np.stack([np.zeros(n - 2, np.int64), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    if not np.any(normal):
        return fan
    drop = int(np.argmax(np.abs(normal)))
    keep = [a for a in range(3) if a != drop]
    flat2d = np.ascontiguousarray(pts[:, keep], dtype=np.float64)
    idx = mapbox_earcut.triangulate_float64(flat2d, np.array([n], np.uint32))
    idx = np.asarray(idx, np.int64).reshape(-1, 3)
    if idx.size == 0:
        return fan
    t = pts[idx]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    flip = cross @ normal < 0
    idx[flip] = idx[flip][:, [0, 2, 1]]
    return idx


# Writing --------------------------------------------------------------------------------------


def format_nff(scene: Scene) -> str:
    """The NFF text of a scene; floats are written in shortest round-trip form.

    Layout: the ``v`` block, ``b``, one ``l x y z r g b`` per light, then the triangles
    (``p 3`` for flat ones, ``pp 3`` with normals for smooth ones) and the spheres (``s``), with
    an ``f`` line before each run of primitives that share a material. Triangles come before
    spheres, so primitive ids survive a round trip.
    """
    cam = scene.camera
    out = [
        "v\n",
        "from %r %r %r\n" % tuple(cam.eye.tolist()),
        "at %r %r %r\n" % tuple(cam.at.tolist()),
        "up %r %r %r\n" % tuple(cam.up.tolist()),
        "angle %r\n" % float(cam.fov),
        "hither %r\n" % float(cam.hither),
        "resolution %d %d\n" % (cam.width, cam.height),
        "b %r %r %r\n" % tuple(scene.background.tolist()),
    ]
    if scene.num_lights:
        rows = np.concatenate([scene.light_position, scene.light_color]).T
        out.append(("l %r %r %r %r %r %r\n" * len(rows)) % tuple(rows.ravel().tolist()))
    m = scene.materials
    mat_rows = np.concatenate(
        [m.color, m.kd[None], m.ks[None], m.shine[None], m.transmittance[None], m.ior[None]]
    ).T
    current = [-1]

    def material_line(k: int) -> None:
        if k != current[0]:
            out.append("f %r %r %r %r %r %r %r %r\n" % tuple(mat_rows[k].tolist()))
            current[0] = k

    t = scene.num_triangles
    if t:
        verts = scene.tri_vertices.transpose(2, 0, 1)  # T, corner, axis
        norms = scene.tri_normals.transpose(2, 0, 1)
        key = scene.tri_material.astype(np.int64) * 2 + scene.tri_smooth
        for a, b in _runs(key):
            material_line(int(scene.tri_material[a]))
            count = b - a
            if scene.tri_smooth[a]:
                rows = np.concatenate([verts[a:b], norms[a:b]], axis=2)
                out.append(
                    ("pp 3\n" + "%r %r %r %r %r %r\n" * 3) * count % tuple(rows.ravel().tolist())
                )
            else:
                out.append(
                    ("p 3\n" + "%r %r %r\n" * 3) * count % tuple(verts[a:b].ravel().tolist())
                )
    if scene.num_spheres:
        rows = np.concatenate([scene.sph_center, scene.sph_radius[None]]).T
        for a, b in _runs(scene.sph_material):
            material_line(int(scene.sph_material[a]))
            out.append(("s %r %r %r %r\n" * (b - a)) % tuple(rows[a:b].ravel().tolist()))
    return "".join(out)


def _runs(values: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges of the runs of equal consecutive values."""
    values = np.asarray(values)
    if values.size == 0:
        return []
    cuts = np.flatnonzero(values[1:] != values[:-1]) + 1
    edges = np.concatenate([[0], cuts, [values.size]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def save_nff(scene: Scene, path) -> None:
    """Write a scene as NFF (see :func:`format_nff`), atomically (temporary file, then rename)."""
    path = Path(path)
    text = format_nff(scene)

    def write(tmp):
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            fh.write(text)

    write_atomically(path, write)
