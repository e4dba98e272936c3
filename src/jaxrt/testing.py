"""Checks for whoever writes an accelerator: its hits against brute force.

The project's rule is that every tree returns the hits brute force returns. A builder written
elsewhere (docs/builders.md) is held to it by :func:`check_accel`, which the suite also runs on
every built-in builder.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

__all__ = ["AccelCheck", "check_accel", "probe_rays"]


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
    moved about the accel's origin first, as :func:`jaxrt.intersect` moves them."""
    import jax.numpy as jnp

    from .primitives import ROW

    rows = np.asarray(accel.prims.rows)[prim]
    cols = [jnp.asarray(rows[:, k]) for k in range(ROW)]
    o = (o.astype(np.float64) - accel.origin).astype(np.float32)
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
