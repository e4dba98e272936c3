"""Ray-primitive intersection (jitted), and the packed primitive table it reads.

Every primitive is one row of a float32 table of :data:`ROW` columns, gathered as a whole (a
tree of one kind gathers only the columns its test reads instead: :func:`narrow_rows`):

* triangle: ``v0 (3), v1 (3), v2 (3), 0, 0, kind = 0``: the corners themselves, so that
  triangles that share a corner read the same float32 numbers for it (the watertight test's
  premise, see :func:`hit_row`)
* sphere:   ``centre (3), radius, radius^2, 0, 0, 0, 0, 0, 0, kind = 1``
* padding:  ``kind = 2``, never hit.

The tests take their operands as separate x, y, z arrays that broadcast against each other
(rays on one axis, primitives on another), never as ``(..., 3)`` arrays: on XLA-CPU reductions
over a minor axis of size 3 cost ~70x.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float

from ._padding import bucket_size
from .devices import host_empty, host_full

__all__ = [
    "ROW",
    "PrimTable",
    "pack_primitives",
    "hit_row",
    "HitPrims",
    "Surface",
    "surface_at",
    "surface_of",
    "front_side",
    "brute_force",
    "BRUTE_FORCE_BLOCK",
]

ROW = 12
KIND_TRIANGLE, KIND_SPHERE, KIND_PAD = 0.0, 1.0, 2.0

#: The bits of a float32 that :func:`_split` keeps in the high half: sign, exponent and the top
#: 11 of the 23 stored significand bits (12 significant bits with the implicit one).
_HIGH_BITS = -(1 << 12)

#: A triangle whose smallest height is at most this fraction of its longest edge has no surface
#: at float32's resolution (2**-24 relative): it is never hit (see :func:`pack_primitives`).
FLAT = 1e-10

#: Primitives tested per iteration of :func:`brute_force` (tables are padded to a multiple).
BRUTE_FORCE_BLOCK = 128


class PrimTable(NamedTuple):
    """The scene's primitives on the device, padded to a bucket size.

    Arguments:
        rows: (P, ROW) float32 rows, layout above.
        normals: (3 corners, 3 axes, P) float32 per-corner shading normals (triangles).
        material: (P,) int32 material index.
    """

    rows: Float[Array, "P 12"]
    normals: Float[Array, "3 3 P"]
    material: Array

    def at(self, prim) -> HitPrims:
        """The table's entries of primitives ``prim`` ((N,) ids; -1 or any id out of range
        reads a valid row whose values do not matter)."""
        pid = jnp.clip(prim, 0, self.rows.shape[0] - 1)
        # Gathered column-major, so that shading reads each column contiguously (from (N, 12)
        # rows its kernels read with a stride: a 1024x1024 level's shading 1.4-1.6x longer).
        normals = self.normals[:, :, pid].reshape(9, -1)
        return HitPrims(jnp.transpose(self.rows)[:, pid], normals, self.material[pid])


class HitPrims(NamedTuple):
    """A :class:`PrimTable`'s entries at ray hits, one per ray (:meth:`PrimTable.at`): what
    :func:`surface_of` reads. Shading from these instead of the table makes the shading
    programs independent of the scene's size: a scene of another size bucket recompiles
    only the traversal and this gather.

    Arguments:
        rows: (ROW, N) the hit primitives' rows, as columns.
        normals: (9, N) their corner normals, corner c's axis k in row 3 c + k.
        material: (N,) int32 their material index.
    """

    rows: Float[Array, "12 N"]
    normals: Float[Array, "9 N"]
    material: Array


def pack_primitives(scene, minimum: int = BRUTE_FORCE_BLOCK) -> PrimTable:
    """Pack a :class:`~jaxrt.scene.Scene`'s triangles and spheres into a :class:`PrimTable`
    of a power-of-two number of rows, at least ``minimum`` (brute force tests every row, so
    it keeps the smallest; a tree only gathers the rows it names, so it may pad further)."""
    t, s = scene.num_triangles, scene.num_spheres
    n = bucket_size(t + s, minimum)
    # float32 rows, the values computed in float64 and rounded once as they are stored.
    # (in host buffers that CPU devices take without a copy: see host_empty)
    rows = host_full((n, ROW), 0.0, np.float32)
    rows[:, 11] = KIND_PAD
    v = scene.tri_vertices
    rows[:t, 0:3] = v[0].T
    rows[:t, 3:6] = v[1].T
    rows[:t, 6:9] = v[2].T
    # A triangle with no surface (collinear corners, or a sliver thinner than float32 can
    # place: height below FLAT times its longest edge) is never hit: its corners become one
    # point, where every edge function is exactly 0 (whatever the ray's rounding; its id
    # stays the scene's). Rounded as they are, its float32 corners would make a sliver that
    # rays through its corners could hit.
    e1, e2 = (v[1] - v[0]).T, (v[2] - v[0]).T
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest = np.max([np.sum(e * e, axis=1) for e in (e1, e2, e2 - e1)], axis=0)
    flat = area2 <= FLAT * longest
    rows[:t, 3:9][flat] = np.tile(rows[:t, 0:3][flat], 2)
    rows[:t, 11] = KIND_TRIANGLE
    rows[t : t + s, 0:3] = scene.sph_center.T
    rows[t : t + s, 3] = scene.sph_radius
    rows[t : t + s, 4] = scene.sph_radius**2
    rows[t : t + s, 11] = KIND_SPHERE
    normals = host_full((3, 3, n), 0.0, np.float32)
    normals[:, :, :t] = scene.tri_normals
    material = host_full(n, 0, np.int32)
    material[:t] = scene.tri_material
    material[t : t + s] = scene.sph_material
    # jax.device_put, not jnp.asarray: the latter compiles a small program per new shape.
    return PrimTable(*jax.device_put((rows, normals, material)))


#: The columns of a row that a tree of one kind keeps for its traversal (:func:`narrow_rows`):
#: a triangle's test reads its corners ``v0, v1, v2``, a sphere's ``centre, radius^2``.
NARROW_COLUMNS = {"triangles": tuple(range(9)), "spheres": (0, 1, 2, 4)}


def narrow_rows(rows: np.ndarray, kind: str) -> np.ndarray:
    """The columns of ``rows`` (P, ROW) that the test of ``kind`` ("triangles" or "spheres")
    reads, (P, C): gathering 4 floats per sphere instead of 12 made a spheres-only loop step
    about 9 % cheaper."""
    rows = np.asarray(rows)
    columns = list(NARROW_COLUMNS[kind])
    return np.take(rows, columns, axis=1, out=host_empty((rows.shape[0], len(columns)), rows.dtype))


def row_columns(row, *, triangles=True, spheres=True, keep=()):
    """The ROW columns of gathered rows ``row`` (..., C), as :func:`hit_row` takes them: all
    of them for full rows, or from :func:`narrow_rows` of the one kind that ``triangles`` /
    ``spheres`` names (absent columns are zeros, the kind a constant). ``keep``: trailing
    axes to keep (index ``row[..., k]`` as ``row[..., k : k + 1]`` when True)."""
    take = (lambda k: row[..., k : k + 1]) if keep else (lambda k: row[..., k])
    if row.shape[-1] == ROW:
        return [take(k) for k in range(ROW)]
    kind = "triangles" if triangles else "spheres"
    assert triangles != spheres and row.shape[-1] == len(NARROW_COLUMNS[kind])
    zero = jnp.zeros_like(take(0))
    cols = [zero] * ROW
    for j, k in enumerate(NARROW_COLUMNS[kind]):
        cols[k] = take(j)
    cols[11] = zero + (KIND_TRIANGLE if triangles else KIND_SPHERE)
    return cols


def _cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


def _split(x):
    """``x = hi + lo`` exactly, each with at most 12 significant bits: ``hi`` is ``x`` with the
    low 12 bits of its significand cleared (two operations where Veltkamp's split takes four)."""
    bits = lax.bitcast_convert_type(x, jnp.int32)
    hi = lax.bitcast_convert_type(bits & jnp.int32(_HIGH_BITS), jnp.float32)
    return hi, x - hi


def _product_error(a, b, p):
    """``a * b - p`` exactly, for ``p`` the float32 product of ``a`` and ``b`` (Dekker's
    error-free product: every operation below is exact; needs no FMA)."""
    (ah, al), (bh, bl) = _split(a), _split(b)
    return al * bl - (((p - ah * bh) - al * bh) - ah * bl)


def _edge(px, py, qx, qy):
    """The edge function ``qx py - qy px`` of the projected corners p, q, with its exact sign.

    Rounding never flips the sign of the difference of two rounded products, it can only make
    it zero; where it is zero the products rounded to the same float, and the exact value is
    the difference of their rounding errors (computed exactly, so that its sign is exact and
    the edge q -> p gives exactly the negated value: a neighbour decides the other way).

    Each product must be rounded on its own: XLA-CPU lets LLVM fuse a product into the
    subtraction that reads it (an FMA, rounded once), which would break both properties. LLVM
    fuses only a product read once; ``a`` and ``b`` are read twice (here and by the error),
    so they stay whole (``tests/test_intersect.py`` checks the values against NumPy's)."""
    a, b = qx * py, qy * px
    e = a - b
    return jnp.where(e == 0.0, _product_error(qx, py, a) - _product_error(qy, px, b), e)


def _ray_frame(dx, dy, dz):
    """The watertight test's frame of a ray: its axes permuted so that the largest component
    of the direction is the third (``perm``), and the shear ``(sx, sy, sz)`` that maps the
    direction to +z (Woop, Benthin and Wald 2013)."""
    ax, ay, az = jnp.abs(dx), jnp.abs(dy), jnp.abs(dz)
    along_x = (ax >= ay) & (ax >= az)
    along_y = ~along_x & (ay >= az)

    def perm(x, y, z):
        # Largest along x: (y, z, x); along y: (z, x, y); along z: as it is.
        return (
            jnp.where(along_x, y, jnp.where(along_y, z, x)),
            jnp.where(along_x, z, jnp.where(along_y, x, y)),
            jnp.where(along_x, x, jnp.where(along_y, y, z)),
        )

    px, py, pz = perm(dx, dy, dz)
    sz = 1.0 / jnp.where(pz == 0.0, 1.0, pz)
    return perm, (px * sz, py * sz, sz)


def hit_row(row, ox, oy, oz, dx, dy, dz, tmin, tmax, *, triangles=True, spheres=True):
    """Intersect rays with primitives given as row columns; everything broadcasts.

    Triangles take the watertight test of Woop, Benthin and Wald ("Watertight ray/triangle
    intersection", 2013): the corners are moved into the ray's frame, where the ray runs
    along +z from the origin, and the three 2D edge functions decide, with their exact signs
    (:func:`_edge`). Triangles that share an edge compute the same edge function from the
    same float32 corners, negated, so a ray through a shared edge or corner is never missed
    by all the triangles there (a ray exactly along an edge hits both of its triangles).

    Arguments:
        row: a sequence of ROW arrays (the columns of gathered rows), each broadcastable.
        ox..dz: ray origins and directions (directions need not be unit length).
        tmin, tmax: the accepted parametric range; a hit needs tmin < t < tmax.
        triangles, spheres: False leaves that kind's test out (static).

    Returns:
        (t, u, v): t of the nearest hit inside the range, or +inf; for triangles the
        barycentric coordinates of v1 and v2 at the hit (0 for spheres).
    """
    kind = row[11]
    sx, sy, sz = ox - row[0], oy - row[1], oz - row[2]  # the origin seen from v0 (centre)
    t = jnp.inf
    if triangles:
        # Corners relative to the origin, in the ray's frame: sheared so the ray is +z.
        perm, (kx, ky, kz) = _ray_frame(dx, dy, dz)
        corners = []
        for c in range(3):
            x, y, z = perm(row[3 * c] - ox, row[3 * c + 1] - oy, row[3 * c + 2] - oz)
            corners.append((x - kx * z, y - ky * z, z))
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = corners
        # Edge functions: the origin's side of each edge, and the scaled barycentrics.
        eu = _edge(bx, by, cx, cy)
        ev = _edge(cx, cy, ax, ay)
        ew = _edge(ax, ay, bx, by)
        lo = jnp.minimum(jnp.minimum(eu, ev), ew)
        hi = jnp.maximum(jnp.maximum(eu, ev), ew)
        outside = (lo < 0) & (hi > 0)
        det = eu + ev + ew
        inv = 1.0 / jnp.where(det == 0.0, 1.0, det)
        # t from the corners' depths along the ray, (eu az + ev bz + ew cz) kz / det.
        t_tri = (eu * az + ev * bz + ew * cz) * (kz * inv)
        ok_tri = ~outside & (det != 0.0) & (t_tri > tmin) & (t_tri < tmax)
        u, v = ev * inv, ew * inv
        t = jnp.where((kind == KIND_TRIANGLE) & ok_tri, t_tri, t)
    if spheres:
        # In the form that keeps precision for small spheres far from the origin: the
        # discriminant from the perpendicular offset of the centre to the ray's line.
        a = dx * dx + dy * dy + dz * dz
        inv_a = 1.0 / a
        b = -(sx * dx + sy * dy + sz * dz) * inv_a  # t of the closest approach
        lx, ly, lz = sx + b * dx, sy + b * dy, sz + b * dz
        h = row[4] - (lx * lx + ly * ly + lz * lz)
        half = jnp.sqrt(jnp.maximum(h, 0.0) * inv_a)
        t0, t1 = b - half, b + half
        t_sph = jnp.where(t0 > tmin, t0, t1)
        ok_sph = (h >= 0.0) & (t_sph > tmin) & (t_sph < tmax)
        t = jnp.where((kind == KIND_SPHERE) & ok_sph, t_sph, t)
    if not triangles:
        zero = jnp.zeros_like(t)
        return t, zero, zero
    is_tri = kind == KIND_TRIANGLE
    return t, jnp.where(is_tri, u, 0.0), jnp.where(is_tri, v, 0.0)


class Surface(NamedTuple):
    """What :func:`surface_at` finds at ray hits; every field has the rays' shape.

    ``px, py, pz``: the hit point (reprojected onto the sphere for spheres); ``gx, gy, gz``:
    the unit geometric normal and ``nx, ny, nz`` the unit shading normal, both turned to face
    the incoming ray; ``material``: the material index; ``u, v``: triangle barycentrics.
    """

    px: Array
    py: Array
    pz: Array
    gx: Array
    gy: Array
    gz: Array
    nx: Array
    ny: Array
    nz: Array
    material: Array
    u: Array
    v: Array


def surface_at(prims: PrimTable, prim, ox, oy, oz, dx, dy, dz, t) -> Surface:
    """Hit point and normals of rays at their hits (one primitive per ray).

    Arguments:
        prims: the primitive table; prim: (N,) primitive id (-1 for a miss, any value works).
        ox..dz, t: the rays and their hit distances, (N,).

    Returns:
        A :class:`Surface` of (N,) arrays.
    """
    return surface_of(prims.at(prim), ox, oy, oz, dx, dy, dz, t)


def surface_of(hit: HitPrims, ox, oy, oz, dx, dy, dz, t) -> Surface:
    """:func:`surface_at` from the hit primitives' entries (:meth:`PrimTable.at`)."""
    cols = [hit.rows[k] for k in range(ROW)]
    is_sph = cols[11] == KIND_SPHERE
    _, u, v = hit_row(cols, ox, oy, oz, dx, dy, dz, -jnp.inf, jnp.inf)
    tt = jnp.where(jnp.isfinite(t), t, 0.0)
    hx, hy, hz = ox + tt * dx, oy + tt * dy, oz + tt * dz
    gx, gy, gz = _outward(cols, is_sph, hx, hy, hz)
    gl = jnp.sqrt(gx * gx + gy * gy + gz * gz)
    gl = jnp.where(gl > 0, gl, 1.0)
    gx, gy, gz = gx / gl, gy / gl, gz / gl
    # Sphere hits are reprojected onto the surface: centre + r * n.
    r = cols[3]
    px = jnp.where(is_sph, cols[0] + r * gx, hx)
    py = jnp.where(is_sph, cols[1] + r * gy, hy)
    pz = jnp.where(is_sph, cols[2] + r * gz, hz)
    # Shading normal: interpolated corner normals for triangles.
    w0 = 1.0 - u - v
    nrm = [hit.normals[k] for k in range(9)]  # corner c, axis k: 3 c + k
    sn = [w0 * nrm[k] + u * nrm[3 + k] + v * nrm[6 + k] for k in range(3)]
    sx_ = jnp.where(is_sph, gx, sn[0])
    sy_ = jnp.where(is_sph, gy, sn[1])
    sz_ = jnp.where(is_sph, gz, sn[2])
    sl = jnp.sqrt(sx_ * sx_ + sy_ * sy_ + sz_ * sz_)
    bad = ~(sl > 0)
    sx_, sy_, sz_ = (
        jnp.where(bad, gx, sx_ / sl),
        jnp.where(bad, gy, sy_ / sl),
        jnp.where(bad, gz, sz_ / sl),
    )
    # Face both normals towards the incoming ray (triangles are two-sided).
    gflip = jnp.where(gx * dx + gy * dy + gz * dz > 0, -1.0, 1.0)
    gx, gy, gz = gx * gflip, gy * gflip, gz * gflip
    sflip = jnp.where(sx_ * gx + sy_ * gy + sz_ * gz < 0, -1.0, 1.0)
    return Surface(
        px=px,
        py=py,
        pz=pz,
        gx=gx,
        gy=gy,
        gz=gz,
        nx=sx_ * sflip,
        ny=sy_ * sflip,
        nz=sz_ * sflip,
        material=hit.material,
        u=u,
        v=v,
    )


def _outward(cols, is_sph, px, py, pz):
    """The outward geometric normal at points ``p`` of the primitives whose row columns are
    ``cols``, not normalised: ``(v1 - v0) x (v2 - v0)`` for triangles, ``p - centre`` for
    spheres."""
    e1 = [cols[3 + k] - cols[k] for k in range(3)]
    e2 = [cols[6 + k] - cols[k] for k in range(3)]
    tri = _cross(*e1, *e2)
    return tuple(jnp.where(is_sph, c - cols[k], tri[k]) for k, c in enumerate((px, py, pz)))


def front_side(hit: HitPrims, px, py, pz, dx, dy, dz):
    """Whether rays of direction ``d`` meet their hit primitives (at points ``p``) from the
    outside: against the outward geometric normal, which for a sphere points away from its
    centre and for a triangle is ``(v1 - v0) x (v2 - v0)`` (a closed mesh wound
    counter-clockwise seen from outside). :class:`Surface`'s normals face the ray and so no
    longer tell; refraction needs the side to choose the ratio of indices."""
    cols = [hit.rows[k] for k in range(ROW)]
    gx, gy, gz = _outward(cols, cols[11] == KIND_SPHERE, px, py, pz)
    return gx * dx + gy * dy + gz * dz < 0.0


@functools.partial(jax.jit, static_argnames=("any_hit", "block"))
def brute_force(
    rows,
    ox,
    oy,
    oz,
    dx,
    dy,
    dz,
    tmin,
    tmax,
    *,
    any_hit: bool = False,
    block: int = BRUTE_FORCE_BLOCK,
):
    """Test every ray against every primitive: the oracle, and the paper's "no tree".

    Arguments:
        rows: (P, ROW) primitive rows with P a multiple of ``block`` (buckets are).
        ox..tmax: (N,) rays. any_hit: accept any hit (the result's t is then some hit's t).

    Returns:
        (t, prim): (N,) nearest (or any) hit distance, +inf on a miss, and its primitive id,
        -1 on a miss.
    """
    num = rows.shape[0]
    block = min(block, num)
    ray = [c[:, None] for c in (ox, oy, oz, dx, dy, dz)]

    def body(b, carry):
        best, prim = carry
        chunk = lax.dynamic_slice_in_dim(rows, b * block, block, axis=0)
        cols = [chunk[None, :, k] for k in range(ROW)]
        t, _, _ = hit_row(cols, *ray, tmin[:, None], best[:, None])
        tb = jnp.min(t, axis=1)
        ids = b * block + jnp.arange(block, dtype=jnp.int32)[None, :]
        pb = jnp.min(jnp.where(t == tb[:, None], ids, jnp.iinfo(jnp.int32).max), axis=1)
        better = tb < best
        return jnp.where(better, tb, best), jnp.where(better, pb, prim)

    best, prim = lax.fori_loop(
        0, num // block, body, (tmax.astype(jnp.float32), jnp.full(ox.shape, -1, jnp.int32))
    )
    return jnp.where(prim >= 0, best, jnp.inf), prim
