"""Checks for whoever writes an accelerator: its hits against brute force, and its leaks.

The project's rule is that every tree returns the hits brute force returns. A builder written
elsewhere (docs/builders.md) is held to it by :func:`check_accel`, which the suite also runs on
every built-in builder. :func:`edge_rays` and :func:`leaks` hold a tracer to the watertight
rule: no ray aimed at a vertex or an edge of a closed mesh slips through it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

__all__ = [
    "AccelCheck",
    "check_accel",
    "probe_rays",
    "EdgeRays",
    "CASES",
    "edge_rays",
    "leaks",
    "LEAK_TOLERANCE",
]


class AccelCheck(NamedTuple):
    """What :func:`check_accel` compared.

    Attributes:
        rays: rays traced.
        hits: rays that brute force found a hit for.
        occluders: any-hit queries (with each ray's range cut short) that brute force found
            occluded.
    """

    rays: int
    hits: int
    occluders: int


def probe_rays(scene, count: int = 4096, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rays that find an accelerator's holes: (origins, directions), each (count, 3).

    A quarter each: from outside the scene box at points on primitives (their box centres),
    at primitives' box corners (near edges and vertices), from inside the box in random
    directions, and from one primitive's centre to another's."""
    from .builders._level import Prepared

    rng = np.random.default_rng(seed)
    prep = Prepared(scene)
    lo, hi = np.asarray(prep.lo, np.float64), np.asarray(prep.hi, np.float64)
    centre, size = (lo + hi) / 2, float(np.max(hi - lo)) or 1.0
    n = max(int(scene.num_primitives), 1)
    p_lo, p_hi = prep.prim_lo.T, prep.prim_hi.T
    mid = (p_lo + p_hi) / 2 if scene.num_primitives else np.zeros((1, 3))
    q = count // 4
    # From a sphere around the scene towards primitives' centres and corners.
    away = rng.normal(size=(2 * q, 3))
    away *= size / np.linalg.norm(away, axis=1, keepdims=True)
    pick = rng.integers(0, n, 2 * q)
    corner = np.where(rng.random((q, 3)) < 0.5, p_lo[pick[q:]], p_hi[pick[q:]])
    targets = np.concatenate([mid[pick[:q]], corner])
    o1 = centre + away
    # From inside the box in any direction; from a primitive to another.
    o2 = lo + rng.random((q, 3)) * (hi - lo)
    d2 = rng.normal(size=(q, 3))
    rest = count - 3 * q
    o3 = mid[rng.integers(0, n, rest)]
    d3 = mid[rng.integers(0, n, rest)] - o3
    o = np.concatenate([o1, o2, o3])
    d = np.concatenate([targets - o1, d2, d3])
    d[np.linalg.norm(d, axis=1) == 0] = (0.0, 0.0, 1.0)
    return o.astype(np.float32), d.astype(np.float32)


def check_accel(accel, scene, rays=None, *, count: int = 4096, seed: int = 0) -> AccelCheck:
    """Trace rays through ``accel`` and through brute force (``accel="none"``) and require the
    same answers: the same hit or miss and the same distance for the closest hit (and the same
    primitive, wherever brute force's nearest primitive is the only one at that distance), and
    the same occluded-or-not for any-hit queries whose range ends halfway to the closest hit
    and just past it.

    Arguments:
        accel: an :class:`~jaxrt.Accel` of ``scene`` (any builder's, see :func:`jaxrt.build`).
        scene: the scene it was built for.
        rays: (origins, directions), each (N, 3); default :func:`probe_rays`.
        count, seed: the default rays' number and seed.

    Returns:
        :class:`AccelCheck`, what was compared.

    Raises:
        AssertionError: naming how many rays disagree, and the first of them.

    Example:
        >>> import jaxrt
        >>> from jaxrt.testing import check_accel
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> check_accel(jaxrt.build(scene, "kd"), scene, count=256).rays
        256
    """
    from .accel import build, intersect

    o, d = probe_rays(scene, count, seed) if rays is None else rays
    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    oracle = build(scene, "none")
    got = intersect(accel, o, d, stats=False)
    want = intersect(oracle, o, d, stats=False)
    g_t, g_p = np.asarray(got.t, np.float64), np.asarray(got.prim)
    w_t, w_p = np.asarray(want.t, np.float64), np.asarray(want.prim)
    hit = w_p >= 0
    _agree("hit or miss", (g_p >= 0) == hit, o, d)
    # The closest hit: at brute force's distance, and the primitive it names really is hit
    # there (tested alone), so that a tie between two primitives at one distance passes and
    # a wrong id does not. Distances agree to float32 rounding of the two programs.
    tol = 1e-5 * np.maximum(np.abs(w_t), 1.0)
    near = lambda t: np.abs(np.where(hit, t, 0.0) - np.where(hit, w_t, 0.0)) <= tol  # noqa: E731
    _agree("closest distance", near(g_t), o, d)
    _agree("closest primitive", near(_distance(oracle, np.where(hit, g_p, 0), o, d)), o, d)
    # Any hit: short of the closest hit (nothing in range) and just past it (occluded).
    occluded = 0
    for factor in (0.5, 1.0 + 1e-3):
        t_max = np.where(hit, w_t * np.float32(factor), np.float32(1e30)).astype(np.float32)
        a = intersect(accel, o, d, any_hit=True, t_max=t_max, stats=False)
        b = intersect(oracle, o, d, any_hit=True, t_max=t_max, stats=False)
        a_hit, b_hit = np.asarray(a.prim) >= 0, np.asarray(b.prim) >= 0
        _agree(f"any hit before {factor} of the closest", a_hit == b_hit, o, d)
        occluded += int(b_hit.sum())
    return AccelCheck(int(o.shape[0]), int(hit.sum()), occluded)


def _distance(accel, prim, o, d) -> np.ndarray:
    """The distance at which each ray meets primitive ``prim`` (inf: it misses it); the rays
    put in the accel's frame first, as :func:`jaxrt.intersect` puts them."""
    import jax.numpy as jnp

    from .primitives import ROW

    rows = np.asarray(accel.prims.rows)[prim]
    cols = [jnp.asarray(rows[:, k]) for k in range(ROW)]
    o = ((o.astype(np.float64) - accel.origin) / accel.scale).astype(np.float32)
    d = (d.astype(np.float64) / accel.scale).astype(np.float32)
    ray = [jnp.asarray(a[:, k]) for a in (o, d) for k in range(3)]
    return np.asarray(_hit_distance()(cols, ray), np.float64)


@functools.cache
def _hit_distance():
    """The jitted test of each ray against its own primitive row: (columns, ray) -> t."""
    import jax
    import jax.numpy as jnp

    from .primitives import hit_row

    return jax.jit(lambda cols, ray: hit_row(cols, *ray, 0.0, jnp.inf)[0])


def _agree(what: str, same: np.ndarray, o: np.ndarray, d: np.ndarray) -> None:
    """Raise AssertionError where ``same`` is False, with the count and the first ray."""
    if same.all():
        return
    i = int(np.argmin(same))
    raise AssertionError(
        f"{what}: {int((~same).sum())} of {same.size} rays disagree with brute force "
        f"(the first: origin {o[i].tolist()}, direction {d[i].tolist()})"
    )


#: The kinds of :class:`EdgeRays`, by their ``case`` number.
CASES = ("inside", "outside", "grazing")
_INSIDE, _OUTSIDE, _GRAZING = range(3)

#: :func:`edge_rays` keeps a ray only where it crosses every face at its target at a cosine of
#: at least this much (about 1.1 degrees). Then the ray's rounding to float32 cannot carry it
#: past the mesh: on a curved mesh of radius R, a ray that enters at angle a dips only about
#: R a^2 / 2 below the surface before it leaves again, which at a = 1e-3 is of the order of
#: float32's rounding (rays aimed at an icosphere's edges at 1e-3 missed it in float64 too) ...
CROSS_COS = 0.02
#: ... and calls an outside ray grazing below this cosine (about 5.7 degrees off the surface).
GRAZING_COS = 0.1
#: :func:`edge_rays`' random points of an edge lie at least this fraction of it from its ends.
EDGE_END = 0.02
#: A ray leaks if it hits nothing by ``1 + LEAK_TOLERANCE`` times its length (its target).
LEAK_TOLERANCE = 1e-3


class EdgeRays(NamedTuple):
    """Rays aimed at the vertices and edges of a closed mesh (:func:`edge_rays`).

    Every ray reaches its target at t = 1 and crosses the mesh there, into it or out of it,
    at a cosine of at least :data:`CROSS_COS` to every face that meets there: a tracer that
    finds no hit by t = 1 (:data:`LEAK_TOLERANCE`) let it slip through.

    Attributes:
        origins, directions: (N, 3) float32 values (as float64 arrays); the target is their sum.
        case: (N,) int8 index into :data:`CASES`: from inside the mesh, from outside, or from
            outside nearly along the surface (below :data:`GRAZING_COS`).
        at_vertex: (N,) whether the target is a vertex (else a float32 point of an edge).
    """

    origins: np.ndarray
    directions: np.ndarray
    case: np.ndarray
    at_vertex: np.ndarray


def edge_rays(mesh, *, inside=None, per_edge: int = 3, seed: int = 0, tries: int = 8) -> EdgeRays:
    """Rays at the vertices and at float32 points of the edges of a closed mesh, from inside,
    from outside and grazing, each kept only where it crosses every face at its target.

    Arguments:
        mesh: a closed ``trimesh.Trimesh`` wound counter-clockwise seen from outside.
        inside: ``f(targets (K, 3)) -> (K, 3)`` points inside the mesh to cast the inside rays
            from (default its centroid: right for meshes star-shaped about it).
        per_edge: points per edge (its midpoint and random ones).
        seed: the random choices' seed. tries: directions tried per target and case.

    Returns:
        :class:`EdgeRays`, in the order inside, outside, grazing.

    Example:
        >>> import trimesh
        >>> from jaxrt.testing import edge_rays
        >>> rays = edge_rays(trimesh.creation.icosphere(1), per_edge=1)
        >>> bool((rays.case == 0).any() and (rays.case == 2).any())
        True
    """
    rng = np.random.default_rng(seed)
    t = _targets(mesh, per_edge, rng)
    rays = []
    # From inside: out through the target.
    start = (
        np.broadcast_to(np.asarray(mesh.centroid), t.points.shape)
        if inside is None
        else np.asarray(inside(t.points), np.float64)
    )
    d = t.points - start
    keep = t.min_cos(d / np.linalg.norm(d, axis=1, keepdims=True)) >= CROSS_COS
    rays.append((start[keep], _INSIDE, keep))
    # From outside, steeply and grazing: in through the target, from outside the mesh.
    far = 2.0 * float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
    for case in (_OUTSIDE, _GRAZING):
        u, found = _entering(t, case == _GRAZING, rng, tries)
        rays.append((t.points[found] - far * u[found], case, found))
    o = np.concatenate([r[0] for r in rays]).astype(np.float32)
    # Directions from the float32 origins to the targets, rounded once.
    target = np.concatenate([t.points[r[2]] for r in rays])
    d = (target - o).astype(np.float32)
    case = np.concatenate([np.full(len(r[0]), r[1], np.int8) for r in rays])
    at_vertex = np.concatenate([t.at_vertex[r[2]] for r in rays])
    return EdgeRays(o.astype(np.float64), d.astype(np.float64), case, at_vertex)


class _Targets(NamedTuple):
    """:func:`edge_rays`' targets: points (K, 3), the faces that meet at each (K, F; -1
    pads), their outward normals (K, F, 3; zeros for padding), the normals' mean (K, 3), and
    whether each is a vertex (K,)."""

    points: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    mean: np.ndarray
    at_vertex: np.ndarray

    def min_cos(self, u, sign: float = 1.0) -> np.ndarray:
        """The smallest cosine of the unit directions ``sign * u`` (K, 3) to the faces at
        each target."""
        cos = sign * np.einsum("kj,kfj->kf", u, self.normals)
        return np.min(np.where(self.faces >= 0, cos, np.inf), axis=1)


def _targets(mesh, per_edge: int, rng) -> _Targets:
    """Every vertex, and ``per_edge`` float32 points of every edge (its midpoint, and random
    ones at least :data:`EDGE_END` from its ends: a point nearer a vertex is crossed as the
    vertex is, with every face of its fan at it, not only the edge's two)."""
    vertices = np.asarray(mesh.vertices, np.float64)
    edges = np.asarray(mesh.edges_unique)
    random = rng.uniform(EDGE_END, 1.0 - EDGE_END, (per_edge - 1, len(edges)))
    fraction = np.concatenate([np.full((1, len(edges)), 0.5), random]).reshape(-1, 1)
    a = np.tile(vertices[edges[:, 0]], (per_edge, 1))
    b = np.tile(vertices[edges[:, 1]], (per_edge, 1))
    on_edges = (a + fraction * (b - a)).astype(np.float32)
    points = np.concatenate([vertices.astype(np.float32), on_edges]).astype(np.float64)
    faces = _pad(np.asarray(mesh.vertex_faces), np.tile(_edge_faces(mesh), (per_edge, 1)))
    normals = np.asarray(mesh.face_normals, np.float64)[np.maximum(faces, 0)]
    normals *= (faces >= 0)[..., None]
    mean = normals.sum(axis=1)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    at_vertex = np.arange(len(points)) < len(vertices)
    return _Targets(points, faces, normals, mean, at_vertex)


def _entering(t: _Targets, grazing: bool, rng, tries: int):
    """Unit directions into the mesh at each target, steep (every face at a cosine of at least
    :data:`GRAZING_COS`) or grazing (below it, and at least :data:`CROSS_COS`): (u (K, 3),
    found (K,)), ``tries`` random directions tried per target."""
    k = len(t.points)
    u = np.zeros_like(t.points)
    found = np.zeros(k, bool)
    for _ in range(tries):
        if not grazing:
            cand = -(t.mean + rng.normal(size=t.points.shape) * 0.6)
        else:
            tangent = rng.normal(size=t.points.shape)
            tangent -= np.sum(tangent * t.mean, axis=1, keepdims=True) * t.mean
            tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
            angle = 10.0 ** rng.uniform(np.log10(CROSS_COS), np.log10(GRAZING_COS), (k, 1))
            cand = np.cos(angle) * tangent - np.sin(angle) * t.mean
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        c = t.min_cos(cand, -1.0)
        ok = ~found & (c >= CROSS_COS) & ((c < GRAZING_COS) == grazing)
        u[ok] = cand[ok]
        found |= ok
    return u, found


def _edge_faces(mesh) -> np.ndarray:
    """The two faces of each of a closed mesh's unique edges, (E, 2)."""
    inverse = np.asarray(mesh.edges_unique_inverse)
    owner = np.asarray(mesh.edges_face)
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=len(mesh.edges_unique))
    if not np.all(counts == 2):
        raise ValueError("edge_rays needs a closed mesh: every edge in exactly two faces")
    return owner[order].reshape(-1, 2)


def _pad(vertex_faces, edge_faces: np.ndarray) -> np.ndarray:
    """The faces at each target, padded with -1 to one width: (K, F)."""
    vf = np.asarray(vertex_faces)
    width = max(vf.shape[1], edge_faces.shape[1])
    out = np.full((len(vf) + len(edge_faces), width), -1, np.int64)
    out[: len(vf), : vf.shape[1]] = vf
    out[len(vf) :, : edge_faces.shape[1]] = edge_faces
    return out


def leaks(accel, rays: EdgeRays, *, any_hit: bool = False, packet_width=None) -> np.ndarray:
    """Which of :func:`edge_rays`' rays slip through ``accel``'s mesh: (N,) bool, True where
    the closest hit (or, with ``any_hit``, any hit) is missing by t = 1 + :data:`LEAK_TOLERANCE`.

    Arguments:
        accel: a :class:`~jaxrt.Accel` of a scene holding the mesh (``jaxrt.build``).
        rays: the rays; any_hit: ask for any hit in the range instead of the closest;
        packet_width: as :func:`jaxrt.intersect` takes it (default: its own choice).
    """
    from .accel import intersect

    reach = 1.0 + LEAK_TOLERANCE
    kw = {} if packet_width is None else {"packet_width": packet_width}
    if any_hit:
        t_max = np.full(len(rays.origins), reach)
        got = intersect(
            accel, rays.origins, rays.directions, any_hit=True, t_max=t_max, stats=False, **kw
        )
        return np.asarray(got.prim) < 0
    got = intersect(accel, rays.origins, rays.directions, stats=False, **kw)
    return ~(np.asarray(got.t) <= reach)
