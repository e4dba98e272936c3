"""Acceleration structures as users see them: ``build`` a tree, ``intersect`` arbitrary rays.

``accel`` names: ``"kd"`` (SAH kd-tree), ``"bsp"`` (midpoint BSP tree) and ``"none"`` (brute
force: every ray against every primitive, the oracle the trees are tested against).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from . import devices
from .errors import SceneError
from .primitives import PrimTable, pack_primitives, surface_at
from .scene import Scene
from .traverse import Rays, brute_force, trace
from ._padding import bucket_size
from .tree import FrozenTree, TreeArrays, TreeStats, freeze, stack_depth

__all__ = ["ACCELS", "Accel", "build", "intersect"]

ACCELS = ("kd", "bsp", "none")


@dataclasses.dataclass
class Accel:
    """A scene ready for ray queries: its packed primitives and, unless brute force, a tree.

    Attributes:
        kind: "kd", "bsp" or "none".
        prims: the primitive table on the device.
        tree: the frozen tree (None for "none").
        arrays: the unpadded NumPy tree (None for "none").
        stats: the tree's figures (:class:`jaxrt.tree.TreeStats`).
        stack: traversal stack size (static for jit).
        num_primitives: primitives in the scene.
    """

    kind: str
    prims: PrimTable
    tree: FrozenTree | None
    arrays: TreeArrays | None
    stats: TreeStats
    stack: int
    num_primitives: int
    num_triangles: int = 0

    @property
    def kinds_present(self) -> tuple[bool, bool]:
        """Whether the scene has (triangles, spheres): static flags for the traversal."""
        return self.num_triangles > 0, self.num_primitives - self.num_triangles > 0

    def __repr__(self):
        s = self.stats
        return (f"Accel({self.kind}: {s.nodes} nodes, {s.leaves} leaves, depth {s.depth}, "
                f"{s.references_per_primitive:.2f} refs/prim, SAH cost {s.sah_cost:.1f}, "
                f"built in {s.build_seconds:.3f} s)")


def build(scene: Scene, accel: str = "kd", **params) -> Accel:
    """Build an acceleration structure for a scene and freeze it for the device.

    Arguments:
        scene: the scene.
        accel: "kd", "bsp" or "none".
        **params: builder parameters (see :func:`jaxrt.builders.build_kd` and
            :func:`jaxrt.builders.build_bsp`); unknown names raise TypeError.

    Returns:
        An :class:`Accel`; ``.stats`` holds node and leaf counts, depth, references per
        primitive, SAH cost and build time.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1], [3, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> tree = jaxrt.build(scene, "kd")
        >>> tree.kind
        'kd'
    """
    if accel not in ACCELS:
        raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
    prims = pack_primitives(scene)
    n = scene.num_primitives
    if accel == "none":
        if params:
            raise TypeError(f"accel 'none' takes no parameters, got {sorted(params)}")
        stats = TreeStats("none", 1, 1, int(n == 0), 0, n, n, 20.0 * n)
        return Accel("none", prims, None, None, stats, 0, n, scene.num_triangles)
    from .builders import build_bsp, build_kd

    start = time.perf_counter()
    arrays = (build_kd if accel == "kd" else build_bsp)(scene, **params)
    seconds = time.perf_counter() - start
    arrays.stats.build_seconds = seconds
    return Accel(accel, prims, freeze(arrays), arrays, arrays.stats, stack_depth(arrays), n,
                 scene.num_triangles)


def _as_rays(origins, directions, t_min, t_max, width):
    origins = np.asarray(origins, np.float64).reshape(-1, 3)
    directions = np.asarray(directions, np.float64).reshape(-1, 3)
    if origins.shape != directions.shape:
        raise SceneError(f"origins {origins.shape} and directions {directions.shape} differ in shape")
    if not (np.all(np.isfinite(origins)) and np.all(np.isfinite(directions))):
        raise SceneError("ray origins and directions must be finite")
    n = origins.shape[0]
    tmin = np.broadcast_to(np.asarray(0.0 if t_min is None else t_min, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(np.inf if t_max is None else t_max, np.float64), (n,))
    zero_dir = ~np.any(directions != 0, axis=1)
    packets = bucket_size(-(-n // width), devices.count())
    total = packets * width

    def lanes(a, fill):
        out = np.full(total, fill, np.float32)
        out[:n] = a
        return out.reshape(packets, width)

    tmin_eff = np.where(zero_dir, np.inf, tmin)
    return n, Rays(*(lanes(origins[:, k], 0.0) for k in range(3)),
                   *(lanes(directions[:, k], 0.0) for k in range(3)),
                   lanes(tmin_eff, np.inf), lanes(tmax, 0.0))


def intersect(tree: Accel, origins, directions, *, any_hit: bool = False, t_min=None,
              t_max=None, packet_width: int = 1, slots: int | None = None) -> dict:
    """Intersect arbitrary rays with a scene through its acceleration structure.

    Arguments:
        tree: from :func:`build`.
        origins, directions: (N, 3) arrays; directions need not be unit length (t is in units
            of the direction's length).
        any_hit: shadow-ray mode: stop at the first hit with t_min < t < t_max.
        t_min, t_max: scalars or (N,) arrays; default 0 and +inf.
        packet_width: rays traced together as one packet (1: per ray; 64: for coherent rays
            such as camera rays, given in 8x8 tile order).
        slots: packets in flight (default: 4096 rays' worth).

    Returns:
        A dict of NumPy arrays of shape (N,): ``t`` (+inf on a miss), ``prim`` (the global
        primitive id, -1 on a miss), ``u`` and ``v`` (for triangles, the barycentric weights of
        the second and third corner at the hit; 0 for spheres and misses), the per-ray statistics ``interior``, ``leaves``,
        ``tests``, ``iterations`` (see :mod:`jaxrt.traverse`); plus ``steps`` (per packet) and
        ``idle`` (slot-iterations without a packet).

    Example:
        >>> import numpy as np, jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 9]])
        >>> hits = jaxrt.intersect(jaxrt.build(scene, "kd"), [[0, 0, -5]], [[0, 0, 1]])
        >>> float(hits["t"][0]), int(hits["prim"][0])
        (4.0, 0)
    """
    if packet_width < 1:
        raise SceneError("packet_width must be positive")
    n, rays = _as_rays(origins, directions, t_min, t_max, packet_width)
    if tree.kind == "none":
        flat = [jnp.ravel(jnp.asarray(c)) for c in rays]
        t, prim = brute_force(tree.prims.rows, *flat, any_hit=any_hit)
        t, prim = np.asarray(t)[:n], np.asarray(prim)[:n]
        live = np.asarray(flat[6])[:n] < np.asarray(flat[7])[:n]
        tests = np.where(live, tree.num_primitives, 0).astype(np.int32)
        zero = np.zeros(n, np.int32)
        return dict(t=t, prim=prim, **_barycentrics(tree, rays, t, prim, n), interior=zero,
                    leaves=zero, tests=tests,
                    iterations=np.where(live, tree.prims.rows.shape[0] // 128 or 1, 0).astype(np.int32),
                    steps=np.zeros(0, np.int32), idle=0)
    if slots is None:
        slots = max(1, 4096 // packet_width)
    tri, sph = tree.kinds_present
    n_dev = devices.count()
    fn = _sharded_trace(n_dev, any_hit=any_hit, slots=slots, stack=tree.stack, triangles=tri,
                        spheres=sph)
    dealt = devices.split(Rays(*(jnp.asarray(devices.interleave(c, n_dev)) for c in rays)))
    r = jax.device_get(fn(*devices.replicate((tree.tree, tree.prims.rows)), dealt))
    undeal = lambda a: devices.deinterleave(np.asarray(a), n_dev)
    out = {k: undeal(getattr(r, k)).reshape(-1)[:n]
           for k in ("t", "prim", "interior", "leaves", "tests", "iterations")}
    out.update(_barycentrics(tree, rays, out["t"], out["prim"], n))
    out["steps"] = undeal(r.steps)[: -(-n // packet_width)]
    out["idle"] = int(np.sum(r.idle))
    return out


@functools.lru_cache(maxsize=None)
def _sharded_trace(n_dev: int, **statics):
    """:func:`jaxrt.traverse.trace` with the packets split over the devices."""

    def body(tree, rows, rays):
        r = trace(tree, rows, rays, **statics)
        return r._replace(idle=r.idle[None])

    rep, split = P(), P(devices.AXIS)
    return jax.jit(jax.shard_map(body, mesh=devices.mesh(), in_specs=(rep, rep, split),
                                 out_specs=split, check_vma=False))


def _barycentrics(tree, rays, t, prim, n):
    """u, v of each ray's hit (0 on a miss and for spheres), from one more test per ray."""
    flat = [np.asarray(c).reshape(-1)[:n] for c in rays[:6]]
    s = _surface(tree.prims, jnp.asarray(prim), *(jnp.asarray(c) for c in flat),
                 jnp.asarray(np.where(np.isfinite(t), t, 0.0).astype(np.float32)))
    hit = prim >= 0
    return {k: np.where(hit, np.asarray(s[k]), 0.0).astype(np.float32) for k in ("u", "v")}


_surface = jax.jit(surface_at)
