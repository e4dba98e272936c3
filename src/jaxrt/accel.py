"""Acceleration structures as users see them: ``build`` one, ``intersect`` arbitrary rays, and
:func:`cast`, the one function that traces rays through an :class:`Accel` (a tree or brute
force), used by ``intersect`` and by the renderer alike.

``accel`` names: ``"kd"`` (SAH kd-tree), ``"bsp"`` (midpoint BSP tree), ``"bvh"`` (binned-SAH
bounding volume hierarchy) and ``"none"`` (brute force: every ray against every primitive, the
oracle the trees are tested against).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from . import _memory, devices
from ._kinds import ACCELS
from ._padding import bucket_size, fine_bucket_size
from .errors import SceneError
from .primitives import (
    BRUTE_FORCE_BLOCK,
    PrimTable,
    brute_force,
    hit_row,
    narrow_rows,
    pack_primitives,
    row_columns,
)
from .scene import Scene
from .traverse import Counters, Rays, TraceResult, locate, trace_rays
from .tree import FrozenTree, TreeArrays, TreeStats, freeze, freeze_bvh, stack_depth

__all__ = [
    "ACCELS",
    "Accel",
    "TraceConfig",
    "Hits",
    "build",
    "intersect",
    "cast",
    "locate",
    "outside_pass",
]


#: Trees of scenes up to this many primitives (and nodes, and leaf references) are padded to
#: the same sizes, so that small scenes share their compiled programs: a traversal and the
#: shading of hits compile in about 3 s, while padding costs nothing in the loop (only rows a
#: leaf names are read): ships' 1,017 primitives padded to 65,536 rendered its frame in 3.70 s
#: against 3.72 s padded to 4,096, and take about 10 MB of device memory per tree.
SMALL_SCENE = 1 << 16

#: A scene with at least OUTSIDE_FROM primitives of one kind and at most OUTSIDE_MAX of the
#: other (the sphereflake's two floor triangles) builds its tree over the first kind only:
#: every ray tests the few others by brute force before it walks the tree, whose loop then
#: compiles one ray-primitive test instead of two. 1024x1024, KD (benchmarks/RESULTS.md,
#: "Performance, part 3"): balls 10.84 -> 8.90 s; the ships with their 13 spheres outside
#: (16 tests per ray) 2.73 -> 2.73 s, not worth the two small programs' compile.
OUTSIDE_MAX = 4
OUTSIDE_FROM = 1024


class TraceConfig(NamedTuple):
    """What a traversal needs to know of an :class:`Accel` at compile time (hashable, static).

    Attributes:
        brute_force: no tree: test every ray against every primitive.
        stack: traversal stack entries per packet.
        triangles, spheres: whether the tree (or, for brute force, the scene) has primitives
            of that kind: the traversal leaves out the test of an absent kind.
        outside: the tree leaves out a few primitives of the scene's rarer kind
            (:data:`OUTSIDE_MAX`), which every ray tests first (``FrozenTree.outside``).
        bvh: the tree is a bounding volume hierarchy (:func:`jaxrt.tree.freeze_bvh`),
            walked by its own loop; rays start at its root (no :func:`locate`).
    """

    brute_force: bool
    stack: int
    triangles: bool
    spheres: bool
    outside: bool = False
    bvh: bool = False


@dataclasses.dataclass(frozen=True)
class Accel:
    """A scene ready for ray queries: its packed primitives and, unless brute force, a tree.

    Attributes:
        kind: "kd", "bsp", "bvh" or "none", or the name a builder of one's own gave its tree.
        prims: the primitive table on the device.
        tree: the frozen tree (None for "none").
        arrays: the unpadded NumPy tree (None for "none").
        stats: the tree's figures (:class:`jaxrt.tree.TreeStats`).
        config: the static traversal settings (:class:`TraceConfig`).
        origin, scale: the frame the scene is traced in (:meth:`jaxrt.Scene.frame`): the
            scene box's centre, (3,) float64, and its size. The tree, its boxes and the
            primitive table hold coordinates ``(x - origin) / scale``, computed in float64
            before they become float32; :func:`intersect` and the renderer move and scale rays
            (their directions too, so that t is the caller's), camera and lights the same way.
            A scene far from the origin keeps its detail, and a moved or scaled scene renders
            the same picture.
    """

    kind: str
    prims: PrimTable
    tree: FrozenTree | None
    arrays: TreeArrays | None
    stats: TreeStats
    config: TraceConfig
    origin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def __repr__(self):
        s = self.stats
        return (
            f"Accel({self.kind}: {s.nodes} nodes, {s.leaves} leaves, depth {s.depth}, "
            f"{s.references_per_primitive:.2f} refs/prim, SAH cost {s.sah_cost:.1f}, "
            f"built in {s.build_seconds:.3f} s)"
        )


def build(scene: Scene, accel: str | Callable = "kd", **params) -> Accel:
    """Build an acceleration structure for a scene and freeze it for the device.

    Arguments:
        scene: the scene.
        accel: "kd", "bsp", "bvh" or "none"; or a builder of one's own, any callable
            ``builder(scene, **params)`` that returns a split tree or a bounding volume
            hierarchy as a :class:`~jaxrt.tree.TreeArrays` (the protocol:
            :mod:`jaxrt.builders.protocol` and docs/builders.md), traced like the built-in
            trees.
        **params: builder parameters (see :func:`jaxrt.builders.build_kd`,
            :func:`jaxrt.builders.build_bsp` and :func:`jaxrt.builders.build_bvh`); unknown
            names raise TypeError.

    Returns:
        An :class:`Accel`; ``.stats`` holds node and leaf counts, depth, references per
        primitive, SAH cost and build time. A scene of at least :data:`OUTSIDE_FROM`
        primitives of one kind and at most :data:`OUTSIDE_MAX` of the other gets a tree over
        the first kind only (``.stats`` counts those; ``.tree.outside`` lists the others,
        which every ray tests first).

    Raises:
        SceneError: an unknown ``accel``, or a builder's result that is no split tree
            (:func:`jaxrt.builders.check_split_tree`) or hierarchy
            (:func:`jaxrt.builders.check_bvh`); or, before anything is allocated, a
            scene whose build and render would not fit the machine's memory
            (:func:`jaxrt._memory.build_bytes`: the scene's arrays plus, per primitive, about
            1.0 KB for KD, 0.9 KB for BVH or 0.4 KB for BSP, 0.3 KB per padded row of the
            primitive table and 0.75 GiB for the runtime, margin included); or, before the
            tree is moved to an
            accelerator, a tree and primitive table larger than its memory.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> tree = jaxrt.build(scene, "kd")
        >>> tree.kind
        'kd'
    """
    builder = None
    if callable(accel):
        builder, accel = _checked(accel), None
    elif accel not in ACCELS:
        raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
    _check_memory(scene, accel or "kd")
    # Everything about the scene's centre and in units of its size, in float64.
    origin, scale = scene.frame()
    local = _build_local(scene._local(origin, scale), accel, builder, params)
    return dataclasses.replace(local, origin=origin, scale=scale)


def _build_local(scene: Scene, accel, builder, params) -> Accel:
    """:func:`build` of a scene about the origin (``builder``: a checked builder, when
    ``accel`` is None)."""
    n, tri = scene.num_primitives, scene.num_triangles
    if accel == "none":
        prims = pack_primitives(scene)
        if params:
            raise TypeError(f"accel 'none' takes no parameters, got {sorted(params)}")
        stats = TreeStats(
            kind="none",
            nodes=1,
            leaves=1,
            empty_leaves=int(n == 0),
            depth=0,
            references=n,
            primitives=n,
            sah_cost=20.0 * n,
        )
        return Accel("none", prims, None, None, stats, TraceConfig(True, 0, tri > 0, n > tri))
    if accel is not None:
        from .builders import build_bsp, build_bvh, build_kd

        builder = {"kd": build_kd, "bsp": build_bsp, "bvh": build_bvh}[accel]
    sph = n - tri
    rare = min(tri, sph)
    outside = 0 < rare <= OUTSIDE_MAX and max(tri, sph) >= OUTSIDE_FROM
    # The kinds in the tree: the more common one, or both.
    kinds = (tri > sph, sph > tri) if outside else (tri > 0, n > tri)
    # The primitive table is packed on a thread of its own while the tree builds (the
    # builder leaves a core idle in its first levels and between them): the sphereflake's
    # KD build 2.28-2.43 -> 2.16-2.18 s, the tree's 0.75-0.77 -> 0.72-0.76 s.
    with ThreadPoolExecutor(1, thread_name_prefix="jaxrt-pack") as pool:
        tables = pool.submit(_tables, scene, kinds)
        return _build_tree(scene, accel, builder, params, outside, kinds, tables)


def _checked(builder: Callable) -> Callable:
    """A builder of one's own whose result is checked before it is frozen
    (:func:`~jaxrt.builders.check_split_tree`, or :func:`~jaxrt.builders.check_bvh` for a
    bounding volume hierarchy)."""
    from .builders import check_bvh, check_split_tree

    def build_checked(scene: Scene, **params) -> TreeArrays:
        arrays = builder(scene, **params)
        if isinstance(arrays, TreeArrays) and arrays.bvh:
            check_bvh(arrays, scene.num_primitives, scene.primitive_bounds())
        else:
            check_split_tree(arrays, scene.num_primitives)
        return arrays

    return build_checked


def _tables(scene: Scene, kinds: tuple[bool, bool]):
    """The primitive table of a tree's scene, and for a tree of one kind the columns of the
    rows its test reads (else None)."""
    prims = pack_primitives(scene, SMALL_SCENE)
    if kinds[0] == kinds[1]:
        return prims, None
    return prims, narrow_rows(np.asarray(prims.rows), "triangles" if kinds[0] else "spheres")


def _build_tree(scene: Scene, accel, builder, params, outside, kinds, tables) -> Accel:
    """:func:`build` of a tree: ``kinds`` (triangles, spheres) are in it, ``outside``: the
    rarer kind is left out; ``tables`` is the future of :func:`_tables`; ``accel`` the kind
    (None: the builder's own name for its tree)."""
    n, tri = scene.num_primitives, scene.num_triangles
    sph = n - tri
    rare = min(tri, sph)
    if outside:
        # The rarer kind stays outside the tree: build it over the other kind only
        if sph > tri:
            ids, none = np.arange(tri), np.zeros((3, 3, 0))
            part = scene.replace(
                tri_vertices=none, tri_normals=none, tri_smooth=[], tri_material=[]
            )
            arrays = builder(part, **params)
            # The spheres' ids follow the triangles'
            arrays = dataclasses.replace(arrays, leaf_prims=arrays.leaf_prims + tri)
        else:
            ids = np.arange(tri, n)
            part = scene.replace(sph_center=np.zeros((3, 0)), sph_radius=[], sph_material=[])
            arrays = builder(part, **params)
        config = TraceConfig(False, stack_depth(arrays), *kinds, True, arrays.bvh)
        # Padded to a power of two with the last id again (testing it twice changes nothing),
        # so that such scenes share compiles.
        ids = np.resize(ids, bucket_size(rare, 1))
        ids[rare:] = ids[rare - 1]
        return _frozen_accel(accel, arrays, tables, config, ids)
    arrays = builder(scene, **params)
    config = TraceConfig(False, stack_depth(arrays), *kinds, False, arrays.bvh)
    return _frozen_accel(accel, arrays, tables, config)


def _frozen_accel(accel, arrays: TreeArrays, tables, config: TraceConfig, outside=()):
    """The :class:`Accel` of a built tree: frozen (once it fits the device) with the primitive
    table of ``tables`` (the future of :func:`_tables`) and ``outside``'s ids; named ``accel``
    (None: by the tree's own ``stats.kind``)."""
    prims, narrow = tables.result()
    leaf_rows = _keeps_leaf_rows((config.triangles, config.spheres))
    _check_device_memory(arrays, prims, narrow, leaf_rows)
    start = time.perf_counter()
    tree = (freeze_bvh if arrays.bvh else freeze)(arrays, SMALL_SCENE, outside, narrow, leaf_rows)
    kind = arrays.stats.kind if accel is None else accel
    return Accel(kind, prims, tree, arrays, _frozen_in(arrays.stats, start), config)


def _keeps_leaf_rows(kinds: tuple[bool, bool]) -> bool:
    """Whether a tree of these kinds (triangles, spheres) keeps its rows in leaf order too
    (``FrozenTree.leaf_rows``): a tree of one kind. Rays one by one then read a leaf's
    primitives as consecutive rows, two a step (:data:`jaxrt.traverse.LEAF_ROW_TESTS`), which
    pays on triangle trees and on sphere trees alike, for more memory on the device and a
    slightly longer freeze (docs/performance.md, "Leaf rows")."""
    return kinds[0] != kinds[1]


def _frozen_in(stats: TreeStats, start: float) -> TreeStats:
    """The builder's figures with the freeze (started at ``start``) counted in the build time:
    the nodes' boxes and ropes are part of making the tree (the sphereflake's ropes: ~0.4 s)."""
    return dataclasses.replace(
        stats, build_seconds=stats.build_seconds + time.perf_counter() - start
    )


def _check_memory(scene: Scene, accel: str) -> None:
    """Refuse a build whose :func:`jaxrt._memory.build_bytes` exceeds the machine's memory."""
    scene_bytes = sum(
        a.nbytes
        for a in (getattr(scene, f.name) for f in dataclasses.fields(scene))
        if isinstance(a, np.ndarray)
    )
    n = scene.num_primitives
    advice = "use a smaller scene (a smaller size factor)" + (
        "" if accel == "none" else ', a BSP tree (less memory than KD) or accel="none"'
    )
    _memory.check(
        _memory.build_bytes(accel, n, scene_bytes),
        f"building accel {accel!r} for {n:,} primitives and rendering through it",
        advice,
    )


def _check_device_memory(arrays: TreeArrays, prims: PrimTable, narrow, leaf_rows) -> None:
    """Refuse a frozen tree and primitive table larger than the accelerator's memory (none is
    checked on the CPU, whose arrays :func:`_check_memory` counted)."""
    have = _memory.device_memory()
    if have is None:
        return
    need = _memory.frozen_bytes(
        max(arrays.num_nodes, SMALL_SCENE),
        max(arrays.leaf_prims.shape[0], SMALL_SCENE),
        prims.rows.shape[0],
        0 if narrow is None else narrow.shape[1],
        leaf_columns=narrow.shape[1] + 1 if leaf_rows else 0,
    )
    _memory.check(
        need,
        f"a tree of {arrays.num_nodes:,} nodes and {arrays.leaf_prims.shape[0]:,} references "
        f"with its {prims.rows.shape[0]:,} primitive rows",
        'use a smaller scene, a BSP tree or accel="none", or render on the CPU',
        have=have,
        where="the device's",
    )


def cast(
    tree: FrozenTree | None,
    rows,
    rays: Rays,
    config: TraceConfig,
    *,
    any_hit=False,
    packet_width: int | None = None,
    slots: int = 64,
    counters: bool = True,
    prior=None,
    start=None,
) -> TraceResult:
    """Trace rays through a tree, or brute force when ``config.brute_force``; inside jit.

    Arguments:
        tree: :attr:`Accel.tree` (ignored for brute force); rows: :attr:`Accel.prims` ``.rows``.
        rays: (P, W) per field (origins may be (P, 1), shared per packet).
        config: :attr:`Accel.config` (static).
        any_hit: shadow rays: stop at the first hit inside (tmin, tmax). A Python bool
            specialises the loop; a boolean scalar array chooses at run time (one compiled
            loop for closest-hit and shadow rays). Brute force finds the closest hit either way.
        packet_width: rays traced together; default W (the given packets). Any divisor of
            P * W re-lays the rays, e.g. 1 traces them one by one.
        slots: packets in flight.
        counters: count the per-ray statistics (False: the result's ``stats`` is None).
        prior: with ``config.outside``, what :func:`outside_pass` returned for these rays
            (``rays`` then being the rays it returned); None runs it here.
        start: rays traced one by one start in their origin's leaf: None finds it here
            (:func:`locate`); or those leaves, in the rays' shape (-1: start at the root),
            found once for all the rays from the same points.

    Returns:
        A :class:`~jaxrt.traverse.TraceResult` whose per-ray fields have the rays' (P, W) shape.
        Brute force counts one test per row of the padded primitive table and one iteration
        per block of :data:`~jaxrt.primitives.BRUTE_FORCE_BLOCK` rows; it has no packets
        (``steps`` is empty, ``idle`` 0).
    """
    shape = rays.dx.shape
    width = shape[1] if packet_width is None else packet_width
    if config.brute_force or width != shape[1]:
        rays = Rays(*(jnp.broadcast_to(c, shape) for c in rays))
    if config.brute_force:
        return _cast_brute_force(rows, rays, counters)
    if config.outside and prior is None:
        rays, prior = outside_pass(tree, rows, rays, config)
    if width != shape[1]:
        rays = Rays(*(c.reshape(-1, width) for c in rays))
    if width == 1 and not config.bvh:
        # One by one, rays start in their origin's leaf (given, or found here).
        o = (rays.ox, rays.oy, rays.oz)
        start = locate(tree, *o) if start is None else start.reshape(-1, 1)
    r = trace_rays(
        tree,
        tree.prim_rows if tree.prim_rows.size else rows,  # a tree of one kind: narrow rows
        rays,
        any_hit,
        slots=slots,
        stack=config.stack,
        triangles=config.triangles,
        spheres=config.spheres,
        counters=counters,
        start=start if width == 1 and not config.bvh else None,
        bvh=config.bvh,
    )
    t, prim = r.t.reshape(shape), r.prim.reshape(shape)
    stats = Counters(*(c.reshape(shape) for c in r.stats)) if counters else None
    if config.outside:
        t, prim, stats = _merge_outside(tree, rays, shape, t, prim, stats, prior)
    return r._replace(t=t, prim=prim, stats=stats)


def _cast_brute_force(rows, rays: Rays, counters: bool) -> TraceResult:
    """:func:`cast` by brute force: every ray (P, W) against every row."""
    shape = rays.dx.shape
    flat = Rays(*(jnp.ravel(c) for c in rays))
    t, prim = brute_force(rows, *flat)
    live = (flat.tmin < flat.tmax).astype(jnp.int32)
    n_rows = rows.shape[0]
    zero = jnp.zeros_like(live)
    stats = Counters(
        interior=zero,
        leaves=zero,
        tests=live * n_rows,
        iterations=live * max(n_rows // BRUTE_FORCE_BLOCK, 1),
    )
    return TraceResult(
        t.reshape(shape),
        prim.reshape(shape),
        Counters(*(c.reshape(shape) for c in stats)) if counters else None,
        jnp.zeros((0,), jnp.int32),
        jnp.zeros((), jnp.int32),
    )


def _merge_outside(tree: FrozenTree, rays: Rays, shape, t, prim, stats, prior):
    """The tree's hits (t, prim, and the counters or None, in the rays' ``shape``) merged
    with those of the primitives outside it (``prior``, see :func:`outside_pass`)."""
    # A hit in the tree is nearer than the outside one (its range ended there)
    t_out, p_out = prior
    in_tree = prim >= 0
    t = jnp.where(in_tree, t, t_out)
    prim = jnp.where(in_tree, prim, p_out)
    if stats is not None:  # every ray that was live tested the outside primitives
        live = (rays.tmin < rays.tmax).reshape(shape) | (p_out >= 0)
        stats = stats._replace(tests=stats.tests + live * tree.outside.shape[0])
    return t, prim, stats


def outside_pass(tree: FrozenTree, rows, rays: Rays, config: TraceConfig):
    """Test rays against the primitives outside the tree (``tree.outside``: few, all of the
    kind the tree does not hold), before the tree: returns the rays with their range cut at
    the nearest such hit (the tree then looks for a nearer one only) and ``prior``, the hits
    (t, global primitive id; +inf and -1 on a miss), for :func:`cast` to merge; inside jit."""
    shape = rays.dx.shape
    o = [jnp.broadcast_to(c, shape) for c in (rays.ox, rays.oy, rays.oz)]
    d = (rays.dx, rays.dy, rays.dz)
    best = jnp.full(shape, jnp.inf, jnp.float32)
    prim = jnp.full(shape, -1, jnp.int32)
    for k in range(tree.outside.shape[0]):  # few (OUTSIDE_MAX): unrolled
        pid = tree.outside[k]
        th, _, _ = hit_row(
            row_columns(rows[pid]),
            *o,
            *d,
            rays.tmin,
            rays.tmax,
            triangles=not config.triangles,
            spheres=not config.spheres,
        )
        nearer = th < best
        best = jnp.where(nearer, th, best)
        prim = jnp.where(nearer, pid, prim)
    return rays._replace(tmax=jnp.minimum(rays.tmax, best)), (best, prim)


class Hits(NamedTuple):
    """What :func:`intersect` returns: NumPy arrays, (N,) per ray.

    Attributes:
        t: hit distance, +inf on a miss (in units of the direction's length).
        prim: the global primitive id, -1 on a miss.
        u, v: for triangles, the barycentric weights of the second and third corner at the
            hit; 0 for spheres and misses.
        stats: the per-ray traversal counters (:class:`~jaxrt.traverse.Counters`); None
            when :func:`intersect` was told ``stats=False``.
        steps: per packet, loop iterations from load to finish (empty for brute force).
        idle: slot-iterations without a packet.
    """

    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    stats: Counters | None
    steps: np.ndarray
    idle: int


#: Columns of :func:`intersect`'s per-ray result table (int32; t, u and v as float32 bits),
#: the counters after them: the devices send one table back, not one array per output.
_T, _PRIM, _U, _V, _STATS = 0, 1, 2, 3, 4


def _as_rays(origins, directions, t_min, t_max, width: int, n_dev: int, origin, scale=1.0):
    """:func:`intersect`'s rays as one float32 block (8, n_dev, k, width): field by field
    (:class:`~jaxrt.traverse.Rays` order), device d's packets, where packet j of device d holds
    rays ``(j * n_dev + d) * width ...`` (neighbouring packets go to different devices, which
    balances their work, as :func:`jaxrt.devices.interleave` deals them). Lanes past the last
    ray carry none (tmin = +inf). The rays are put in the accel's frame in float64 first:
    origins ``(o - origin) / scale``, directions ``d / scale`` (t stays the caller's). Returns
    (number of rays, the block).

    One pass per field from the caller's arrays into place (converting, padding and dealing
    in separate steps took the tree's 4.4 M shadow rays 0.19 s, a fifth of their trace).
    """
    origins, directions = (_float_rows(a) for a in (origins, directions))
    if origins.shape != directions.shape:
        raise SceneError(
            f"origins {origins.shape} and directions {directions.shape} differ in shape"
        )
    n = origins.shape[0]
    bounds = [
        _per_ray(t, name, n, fill)
        for t, name, fill in ((t_min, "t_min", 0.0), (t_max, "t_max", np.inf))
    ]
    k = -(-fine_bucket_size(-(-n // width), n_dev) // n_dev)
    block = devices.host_empty((8, n_dev, k, width), np.float32)  # split without a copy
    by_ray = block.transpose(0, 2, 1, 3)  # (8, k, n_dev, width): the rays in their order
    group = n_dev * width  # rays per row of packets (one packet per device)
    full = n // group
    about = [np.float64(x) for x in origin]
    columns = [
        origins[:, c].astype(np.float64) - about[c] if about[c] else origins[:, c] for c in range(3)
    ]
    columns += [directions[:, c] for c in range(3)] + bounds
    fills = (0.0,) * 6 + (np.inf, 0.0)
    scaled = _scaled_copy(scale)  # origins and directions, divided as they are written
    with np.errstate(over="ignore"):  # float64 beyond float32's range: refused below
        for field, (column, fill) in enumerate(zip(columns, fills, strict=True)):
            put = scaled if field < 6 else np.copyto
            put(by_ray[field, :full], column[: full * group].reshape(full, n_dev, width))
            tail = np.full((k - full) * group, fill, np.float32)
            put(tail[: n - full * group], column[full * group :])
            by_ray[field, full:] = tail.reshape(k - full, n_dev, width)
    # Checked in float32, as the rays are traced (a finite float64 may overflow); t is in
    # the caller's units, so the directions must be float32 numbers before the division too.
    if not np.isfinite(block[:6]).all() or (
        scale > 1.0 and np.abs(block[3:6]).max(initial=0.0) > np.finfo(np.float32).max / scale
    ):
        raise SceneError("ray origins and directions must be finite (in float32)")
    # A ray without a direction carries no ray.
    no_dir = (block[3] == 0) & (block[4] == 0) & (block[5] == 0)
    np.copyto(block[6], np.float32(np.inf), where=no_dir)
    return n, block


def _float_rows(a) -> np.ndarray:
    """An (N, 3) array of :func:`_floats`."""
    return _floats(a).reshape(-1, 3)


def _floats(a) -> np.ndarray:
    """``a`` as float32 or float64 (other dtypes become float64), without a copy where it
    already is one."""
    a = np.asarray(a)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


def _scaled_copy(scale: float):
    """``put(dst, src)``: ``src / scale`` written into ``dst`` (float32), computed in float64."""
    if scale == 1.0:
        return lambda dst, src: np.copyto(dst, src, casting="unsafe")
    return lambda dst, src: np.divide(src, scale, out=dst, dtype=np.float64, casting="unsafe")


def _per_ray(t, name: str, n: int, default: float) -> np.ndarray:
    """``t_min`` / ``t_max`` as an (n,) array (a scalar broadcast without a copy)."""
    t = _floats(default if t is None else t)
    if t.ndim > 1 or (t.ndim == 1 and t.shape[0] != n):
        raise SceneError(f"{name} must be a scalar or one value per ray ({n},), got {t.shape}")
    return np.broadcast_to(t, (n,))


def intersect(
    accel: Accel,
    origins,
    directions,
    *,
    any_hit: bool = False,
    t_min=None,
    t_max=None,
    packet_width: int = 1,
    slots: int | None = None,
    stats: bool = True,
) -> Hits:
    """Intersect arbitrary rays with a scene through its acceleration structure.

    Arguments:
        accel: from :func:`build`.
        origins, directions: (N, 3) arrays; directions need not be unit length (t is in units
            of the direction's length). Rays are traced in float32.
        any_hit: shadow-ray mode: stop at the first hit with t_min < t < t_max.
        t_min, t_max: scalars or (N,) arrays; default 0 and +inf.
        packet_width: rays traced together as one packet (1: per ray; 64: for coherent rays
            such as camera rays, given in 8x8 tile order).
        slots: packets in flight (default: 4096 rays' worth).
        stats: count the per-ray statistics; False leaves the counters out of the traversal
            (``stats`` is then None, and ``steps`` and ``idle`` zeros).

    Returns:
        :class:`Hits`: ``t``, ``prim``, ``u``, ``v``, the per-ray ``stats`` (see
        :mod:`jaxrt.traverse`), and per packet ``steps``, and ``idle``.

    Raises:
        SceneError: origins and directions of different shapes, not finite in float32, or
            ``t_min`` / ``t_max`` of another shape than a scalar or (N,); ``packet_width`` < 1.

    Example:
        >>> import numpy as np, jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> hits = jaxrt.intersect(jaxrt.build(scene, "kd"), [[0, 0, -5]], [[0, 0, 1]])
        >>> float(hits.t[0]), int(hits.prim[0])
        (4.0, 0)
    """
    if packet_width < 1:
        raise SceneError("packet_width must be positive")
    n_dev = devices.count()
    n, block = _as_rays(
        origins, directions, t_min, t_max, packet_width, n_dev, accel.origin, accel.scale
    )
    if slots is None:
        slots = max(1, 4096 // packet_width)
    from .cache import ensure_default

    ensure_default()
    fn = _sharded_intersect(n_dev, accel.config, any_hit=any_hit, slots=slots, counters=stats)
    rays = devices.split(Rays(*block))
    results, steps, idle = fn(*devices.replicate((accel.tree, accel.prims.rows)), rays)
    # Each device's rows of packets back in the rays' order, one copy per output.
    table = _dealt_back(results, n_dev)  # (columns, rays)
    column = lambda k: table[k, :n]  # noqa: E731
    as_float = lambda k: column(k).view(np.float32)  # noqa: E731
    return Hits(
        t=as_float(_T),
        prim=column(_PRIM),
        u=as_float(_U),
        v=as_float(_V),
        stats=Counters(*(column(_STATS + k) for k in range(len(Counters._fields))))
        if stats
        else None,
        steps=_dealt_back(steps, n_dev)[: -(-n // packet_width)],
        idle=int(np.sum(np.asarray(idle))),
    )


def _dealt_back(out: jax.Array, n_dev: int) -> np.ndarray:
    """A sharded output (n_dev, ..., k[, W]), device d's packet j being packet j * n_dev + d,
    as NumPy (..., packets * W) in packet order."""
    shape = out.shape[1:] + ((1,) if out.ndim == 2 else ())  # per packet: (n_dev, k)
    lead, (k, w) = shape[:-2], shape[-2:]
    result = np.empty((*lead, k, n_dev, w), out.dtype)
    if result.size == 0:  # (brute force has no packets: its shards name no place)
        return result.reshape(*lead, 0)
    for shard in out.addressable_shards:
        d = shard.index[0].start or 0  # (None where one device holds the whole axis)
        result[..., d, :] = np.asarray(shard.data)[0].reshape(*lead, k, w)
    return result.reshape(*lead, k * n_dev * w)


@functools.cache
def _sharded_intersect(n_dev: int, config: TraceConfig, **statics):
    """:func:`intersect`'s program: :func:`cast` of each device's packets and the hits'
    barycentrics, the per-ray results as one int32 table (columns ``_T`` ...)."""
    i32 = jnp.int32
    bits = lambda x: jax.lax.bitcast_convert_type(x, i32)  # noqa: E731

    def body(tree, rows, rays):
        rays = Rays(*(c[0] for c in rays))
        r = cast(tree, rows, rays, config, **statics)
        u, v = _barycentrics(tree, rows, rays, r.prim, config)
        table = jnp.stack([bits(r.t), r.prim, bits(u), bits(v), *(r.stats or ())])
        return table[None], r.steps[None], r.idle[None]

    rep, split = P(), P(devices.AXIS)
    return jax.jit(
        jax.shard_map(
            body, mesh=devices.mesh(), in_specs=(rep, rep, split), out_specs=split, check_vma=False
        )
    )


def _barycentrics(tree, rows, rays: Rays, prim, config: TraceConfig):
    """u, v of each ray's hit (0 on a miss and for spheres), from one more test per ray
    against its hit triangle's row; inside jit.

    Through a tree of triangles each column is gathered on its own, into the kernel that
    reads it (the rows gathered whole were a buffer of 48 bytes per ray, and the tree's
    camera rays' barycentrics took 1.5-2x as long). Where the only triangles are the few
    outside the tree (the sphereflake's floor), a ray that hit none of them reads row 0 of
    a whole-row gather, which costs little: the sphereflake's shadow call's one-shot kernels
    ~300 -> ~120 ms (1 M rays, both devices; by columns the index did not matter)."""
    outside_triangles = config.outside and not config.triangles
    if not (config.triangles or outside_triangles):
        zero = jnp.zeros(prim.shape, jnp.float32)
        return zero, zero
    if outside_triangles:
        ids = tree.outside
        triangle = functools.reduce(jnp.logical_or, [prim == ids[k] for k in range(ids.shape[0])])
        got = rows[jnp.where(triangle, prim, 0)]
        columns = [got[..., k] for k in range(rows.shape[1])]
    else:
        triangle = prim >= 0  # (a sphere's row gives 0: its kind says so)
        pid = jnp.clip(prim, 0, rows.shape[0] - 1)
        columns = [rows[:, k][pid] for k in range(rows.shape[1])]
    _, u, v = hit_row(columns, *rays[:6], -jnp.inf, jnp.inf)
    return jnp.where(triangle, u, 0.0), jnp.where(triangle, v, 0.0)
