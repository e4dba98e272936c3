""" "ships": our own substitute for the paper's third test scene.

The paper's Table 1 lists a scene "ships" with 1004 triangles, 13 spheres and 2 lights, but no
public source for it was found (it is neither an SPD nor a BART scene). This scene is **our own
design**; it matches the paper's counts exactly (asserted below) and nothing else is known to
match.

What it contains (Z up, the sea is the plane z = 0):

* the sea: one large quad, 2 triangles, bluish and somewhat reflective (Ks 0.3);
* a three-masted flagship (438 triangles) and two two-masted escorts (282 each). A ship is:
  * a lofted hull: smooth-ish U-shaped sections at several stations from the transom to a
    narrow bow (flagship 11 stations x 11 points, escorts 8 x 9), flat-shaded and polished
    (Ks 0.2), closed by a transom and a bow fan and covered by a deck;
  * a sterncastle (an open box, 10 triangles);
  * per mast: a tapered 8-segment mast (16, ``tessellate.cones``), two 4-segment yards (16),
    two square sails of 3 x 2 quads bulging before the wind (24) and a pennant (2);
  * a 6-segment bowsprit (12) and a curved triangular jib (4);
* 13 spheres: a gilded ball on every masthead (7), two large mirror spheres floating side by
  side in the foreground so that rays bounce between them (reflection levels 2 and 3 are
  exercised, with the reflective sea and hulls), and four orange buoys;
* 2 lights: a warm sun high behind the camera, to its right (intensity ~0.7 per channel), and
  a cool fill light from the left (~0.25); together about 1.

The camera frames the fleet at 1024 x 1024, the paper's resolution. Everything is
deterministic (no randomness).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from .. import tessellate as tess
from ..scene import Camera, Materials, Scene, face_normals

__all__ = ["ships", "NUM_TRIANGLES", "NUM_SPHERES", "NUM_LIGHTS"]

NUM_TRIANGLES = 1004
NUM_SPHERES = 13
NUM_LIGHTS = 2

# Material indices.
SEA, HULL, DECK, SPAR, SAIL, FLAG_RED, FLAG_BLUE, GOLD, CHROME, BUOY = range(10)


def _materials() -> Materials:
    rows = [
        # colour, kd, ks, shine
        ((0.08, 0.28, 0.45), 0.6, 0.3, 80.0),  # sea
        ((0.40, 0.22, 0.10), 0.7, 0.2, 30.0),  # hull, polished dark wood
        ((0.72, 0.58, 0.38), 0.9, 0.0, 10.0),  # deck
        ((0.30, 0.18, 0.08), 0.9, 0.05, 10.0),  # masts and spars
        ((0.96, 0.93, 0.84), 0.9, 0.0, 1.0),  # sails
        ((0.85, 0.10, 0.08), 0.9, 0.0, 1.0),  # flagship pennants
        ((0.10, 0.20, 0.70), 0.9, 0.0, 1.0),  # escort pennants
        ((1.00, 0.80, 0.30), 0.4, 0.6, 80.0),  # gilded mastheads
        ((0.92, 0.92, 0.95), 0.08, 0.9, 300.0),  # mirror spheres
        ((0.95, 0.35, 0.08), 0.7, 0.25, 40.0),  # buoys
    ]
    return Materials.concat(
        [Materials.single(color=c, kd=kd, ks=ks, shine=sh) for c, kd, ks, sh in rows]
    )


class _Parts:
    """Collects triangles (flat or with normals) and spheres with their materials."""

    def __init__(self):
        self.tris, self.normals, self.smooth, self.tri_mat = [], [], [], []
        self.spheres, self.sph_mat = [], []

    def add(self, tris, material, normals=None):
        tris = np.asarray(tris, np.float64).reshape(-1, 3, 3)
        if normals is None:
            n = face_normals(tris.transpose(1, 2, 0)).T
            normals = np.broadcast_to(n[:, None, :], tris.shape)
            smooth = False
        else:
            smooth = True
        self.tris.append(tris)
        self.normals.append(np.asarray(normals, np.float64).reshape(-1, 3, 3))
        self.smooth.append(np.full(tris.shape[0], smooth))
        self.tri_mat.append(np.full(tris.shape[0], material, np.int32))
        return tris.shape[0]

    def quads(self, a, b, c, d, material):
        """Quads (a, b, c, d), counter-clockwise seen from their front, as 2 triangles each."""
        a, b, c, d = (np.asarray(p, np.float64).reshape(-1, 3) for p in (a, b, c, d))
        t = np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1).reshape(-1, 3, 3)
        return self.add(t, material)

    def cone(self, base, rb, apex, ra, segments, material):
        t, n = tess.cones(np.asarray(base)[None], [rb], np.asarray(apex)[None], [ra], segments)
        return self.add(t, material, n)

    def sphere(self, centre, radius, material):
        self.spheres.append([*centre, radius])
        self.sph_mat.append(material)


def _grid_quads(parts: _Parts, grid: np.ndarray, material: int) -> int:
    """Split a (R, C, 3) grid of points into (R-1)(C-1) quads."""
    a, b = grid[:-1, :-1], grid[1:, :-1]
    c, d = grid[1:, 1:], grid[:-1, 1:]
    return parts.quads(
        a.reshape(-1, 3), b.reshape(-1, 3), c.reshape(-1, 3), d.reshape(-1, 3), material
    )


@dataclasses.dataclass(frozen=True)
class _ShipFrame:
    """One ship's placement and hull shape. Ship frame: bow +x, port +y, waterline z = 0; ``t``
    runs along the hull from the transom (0) to the bow (1)."""

    rot: np.ndarray  # (3, 3): ship frame -> world, a turn about z by the heading
    pos: np.ndarray  # (3,): the ship's centre on the waterline
    length: float
    beam: float
    depth: float
    draught: float

    def world(self, p):
        """Ship-frame points -> world points."""
        return np.asarray(p, np.float64) @ self.rot.T + self.pos

    def half_beam(self, t):
        return (
            self.beam / 2 * np.maximum(np.sqrt(np.clip(1 - ((t - 0.4) / 0.6) ** 2, 0, None)), 0.08)
        )

    def deck_z(self, t):
        return self.depth * (1 + 0.3 * (2 * t - 1) ** 2)

    def keel_z(self, t):
        return -self.draught * (0.35 + 0.65 * np.sin(np.pi * (0.1 + 0.8 * t)))


class _Mast(NamedTuple):
    """Where a mast stands: its ship-frame x, the deck height there and its height."""

    x: float
    deck: float
    height: float


def _ship(
    parts: _Parts, *, length, beam, depth, draught, stations, points, masts, position, heading, flag
) -> int:
    """Add one ship; return its triangle count. Ship frame: bow +x, port +y, waterline z = 0."""
    start = sum(t.shape[0] for t in parts.tris)
    h = math.radians(heading)
    rot = np.array(
        [[math.cos(h), -math.sin(h), 0.0], [math.sin(h), math.cos(h), 0.0], [0.0, 0.0, 1.0]]
    )
    pos = np.array([position[0], position[1], 0.0])
    frame = _ShipFrame(rot, pos, length, beam, depth, draught)
    _hull(parts, frame, stations, points)
    _sterncastle(parts, frame)
    # Masts, from aft to fore; the middle (or foremost of two) is the tallest.
    positions = {3: (0.28, 0.52, 0.74), 2: (0.38, 0.66)}[masts]
    heights = {3: (0.72, 0.92, 0.8), 2: (0.9, 0.8)}[masts]
    fore = None
    for tm, hm in zip(positions, heights, strict=True):
        fore = _mast(parts, frame, tm, hm, flag)
    _bowsprit_and_jib(parts, frame, fore)
    return sum(t.shape[0] for t in parts.tris) - start


def _hull(parts: _Parts, f: _ShipFrame, stations: int, points: int) -> None:
    """The lofted hull, closed by a transom and a bow fan and covered by the deck."""
    L = f.length
    # Hull: grid [station, section point] from the transom (t = 0) to the bow (t = 1); section
    # points run from the port deck edge down round the keel to the starboard deck edge.
    t = np.linspace(0.0, 1.0, stations)[:, None]
    a = np.linspace(math.pi / 2, -math.pi / 2, points)[None, :]
    x = np.broadcast_to(-L / 2 + L * t, (stations, points))
    y = f.half_beam(t) * np.sign(a) * np.abs(np.sin(a)) ** 0.6
    z = f.keel_z(t) + (f.deck_z(t) - f.keel_z(t)) * (1 - np.cos(a))
    hull = f.world(np.stack([x, y, z], axis=-1))
    _grid_quads(parts, hull, HULL)
    fan = np.arange(1, points - 1)
    transom = np.stack(
        [np.broadcast_to(hull[0, 0], (points - 2, 3)), hull[0, fan + 1], hull[0, fan]], 1
    )
    bow = np.stack(
        [np.broadcast_to(hull[-1, 0], (points - 2, 3)), hull[-1, fan], hull[-1, fan + 1]], 1
    )
    parts.add(transom, HULL)
    parts.add(bow, HULL)
    parts.quads(hull[:-1, 0], hull[:-1, -1], hull[1:, -1], hull[1:, 0], DECK)


def _sterncastle(parts: _Parts, f: _ShipFrame) -> None:
    """Sterncastle: an open box on the afterdeck (top and four sides)."""
    L = f.length
    t0, t1 = 0.02, 0.2
    zb, zt = float(f.deck_z(t0)) - 0.05 * f.depth, float(f.deck_z(t0)) + 0.45 * f.depth
    w = 0.8 * float(f.half_beam(np.array(0.1)))
    x0, x1 = -L / 2 + t0 * L, -L / 2 + t1 * L
    c = {
        (i, j, k): f.world([(x0, x1)[i], (-w, w)[j], (zb, zt)[k]])
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    }
    parts.quads(c[0, 0, 1], c[1, 0, 1], c[1, 1, 1], c[0, 1, 1], HULL)  # top (+z)
    parts.quads(c[1, 0, 0], c[1, 1, 0], c[1, 1, 1], c[1, 0, 1], HULL)  # front (+x)
    parts.quads(c[0, 1, 0], c[0, 0, 0], c[0, 0, 1], c[0, 1, 1], HULL)  # back (-x)
    parts.quads(c[0, 0, 0], c[1, 0, 0], c[1, 0, 1], c[0, 0, 1], HULL)  # starboard (-y)
    parts.quads(c[1, 1, 0], c[0, 1, 0], c[0, 1, 1], c[1, 1, 1], HULL)  # port (+y)


def _mast(parts: _Parts, f: _ShipFrame, tm: float, hm: float, flag: int) -> _Mast:
    """A mast at ``tm`` along the hull, ``hm`` ship lengths high: the tapered mast, its gilded
    ball and pennant, and two yards with their sails."""
    L = f.length
    hm *= L
    xm = -L / 2 + tm * L
    zd = float(f.deck_z(np.array(tm)))
    top = zd + hm
    parts.cone(
        f.world([xm, 0, zd - 0.1 * f.depth]), 0.014 * L, f.world([xm, 0, top]), 0.008 * L, 8, SPAR
    )
    parts.sphere(f.world([xm, 0, top + 0.018 * L]), 0.02 * L, GOLD)
    # Pennant streaming forward (the wind blows from astern).
    parts.quads(
        f.world([xm, 0, top - 0.01 * L]),
        f.world([xm + 0.1 * L, 0, top - 0.03 * L]),
        f.world([xm + 0.1 * L, 0, top - 0.045 * L]),
        f.world([xm, 0, top - 0.07 * L]),
        flag,
    )
    levels = (zd + 0.12 * hm, zd + 0.5 * hm, zd + 0.84 * hm)
    for k, (z_lo, z_hi) in enumerate(((levels[0], levels[1]), (levels[1] + 0.02 * hm, levels[2]))):
        half = (0.26, 0.19)[k] * L * (hm / (0.92 * L)) ** 0.5
        parts.cone(
            f.world([xm + 0.012 * L, -half, z_hi]),
            0.006 * L,
            f.world([xm + 0.012 * L, half, z_hi]),
            0.006 * L,
            4,
            SPAR,
        )
        _sail(parts, f, xm, half, z_lo, z_hi)
    return _Mast(xm, zd, hm)


def _sail(parts: _Parts, f: _ShipFrame, xm: float, half: float, z_lo: float, z_hi: float) -> None:
    """The sail below a yard of half-width ``half`` at ``z_hi`` on the mast at ``xm``: 4 x 3
    points (across, down), slightly wider at the foot, bulging forward."""
    L = f.length
    u = np.linspace(-1.0, 1.0, 4)[None, :]
    v = np.linspace(0.0, 1.0, 3)[:, None]  # 0 at the yard, 1 at the foot
    width = half * 0.95 * (1 + 0.08 * v)
    sy = u * width
    sz = z_hi - 0.01 * L - v * (z_hi - 0.01 * L - z_lo)
    sx = xm + 0.03 * L + 0.1 * half * np.cos(u * math.pi / 2) * (0.4 + np.sin(v * math.pi))
    sail = f.world(
        np.stack(
            [np.broadcast_to(sx, (3, 4)), np.broadcast_to(sy, (3, 4)), np.broadcast_to(sz, (3, 4))],
            axis=-1,
        )
    )
    _grid_quads(parts, sail, SAIL)


def _bowsprit_and_jib(parts: _Parts, f: _ShipFrame, fore: _Mast) -> None:
    """Bowsprit and a curved jib from its tip to the foremast ``fore``."""
    L = f.length
    xb, zb_ = L / 2 - 0.06 * L, float(f.deck_z(np.array(1.0)))
    tip = np.array([L / 2 + 0.25 * L, 0.0, zb_ + 0.12 * L])
    parts.cone(f.world([xb, 0, zb_ - 0.02 * L]), 0.011 * L, f.world(tip), 0.005 * L, 6, SPAR)
    xm, zd, hm = fore
    A = tip + np.array([-0.01 * L, 0, -0.01 * L])
    B = np.array([xm + 0.02 * L, 0.0, zd + 0.62 * hm])
    C = np.array([xm + 0.06 * L, 0.0, zd + 0.1 * hm])
    bulge = np.array([0.0, 0.03 * L, 0.0])
    ab, bc, ca = (A + B) / 2 + bulge, (B + C) / 2 + bulge, (C + A) / 2 + bulge
    jib = np.array([[A, ab, ca], [ab, B, bc], [ca, bc, C], [ab, bc, ca]])
    parts.add(f.world(jib), SAIL)


def ships() -> Scene:
    """Three sailing ships on a sea: exactly 1004 triangles, 13 spheres and 2 lights.

    Our own design (the paper's scene has no public source); it matches the paper's Table 1
    counts only. See the module docstring for what the triangles and spheres are.
    """
    parts = _Parts()
    r = 400.0
    parts.quads([r, -r, 0], [r, r, 0], [-r, r, 0], [-r, -r, 0], SEA)  # normal +z
    n = _ship(
        parts,
        length=12.0,
        beam=3.2,
        depth=1.2,
        draught=1.0,
        stations=11,
        points=11,
        masts=3,
        position=(0.0, 2.0),
        heading=-25.0,
        flag=FLAG_RED,
    )
    assert n == 438, n
    for pos, hd in (((-15.0, 13.0), -10.0), ((13.0, 16.0), -35.0)):
        n = _ship(
            parts,
            length=8.5,
            beam=2.3,
            depth=0.9,
            draught=0.75,
            stations=8,
            points=9,
            masts=2,
            position=pos,
            heading=hd,
            flag=FLAG_BLUE,
        )
        assert n == 282, n
    # Two mirror spheres side by side in the foreground, floating with their centres 0.6 r up.
    for cx, cy, rad in ((-7.5, -9.0, 2.4), (-2.4, -12.5, 1.6)):
        parts.sphere((cx, cy, 0.6 * rad), rad, CHROME)
    for cx, cy in ((7.0, -7.0), (10.5, -1.0), (-13.0, 1.0), (3.5, -14.0)):
        parts.sphere((cx, cy, 0.25), 0.45, BUOY)

    triangles = np.concatenate(parts.tris)
    normals = np.concatenate(parts.normals)
    smooth = np.concatenate(parts.smooth)
    lights = np.array([[80.0, -90.0, 120.0], [-90.0, -20.0, 45.0]])
    light_colors = np.array([[0.75, 0.72, 0.62], [0.22, 0.25, 0.30]])
    camera = Camera(
        eye=[5.0, -36.0, 10.0],
        at=[-0.5, 4.0, 4.0],
        up=[0.0, 0.0, 1.0],
        fov=45.0,
        width=1024,
        height=1024,
        hither=0.01,
    )
    scene = Scene.build(
        triangles=triangles,
        triangle_normals=normals,
        triangle_material=np.concatenate(parts.tri_mat),
        spheres=np.array(parts.spheres),
        sphere_material=np.array(parts.sph_mat, np.int32),
        materials=_materials(),
        lights=lights,
        light_colors=light_colors,
        background=(0.55, 0.74, 0.93),
        camera=camera,
        name="ships",
    ).replace(tri_smooth=smooth)
    assert (scene.num_triangles, scene.num_spheres, scene.num_lights) == (
        NUM_TRIANGLES,
        NUM_SPHERES,
        NUM_LIGHTS,
    ), scene
    return scene
