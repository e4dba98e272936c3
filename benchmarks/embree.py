"""Embree (via embreex) as a yardstick: the same primary and shadow rays through Embree and
through ``jaxrt.intersect`` with the KD tree, throughput and agreement.

Run it as ``python -m benchmarks.embree [--scenes ships tree] [--size 1024] [--repeats 5]
[--out DIR]`` (``pip install ".[bench]"`` for embreex); ``--quick`` is a small smoke run (the
tree at size factor 1, 32x32, one repeat).

* Triangles only: embreex is given the scene's triangles (ships: its 1004 triangles, its 13
  spheres are dropped, on both sides); jaxrt's KD tree is built on the same triangle-only scene,
  so primitive ids agree (jaxrt numbers triangles first, in scene order, as the Embree mesh does).
* Primary rays: one per pixel of the W x H camera, directions normalised, in 8x8 tile order
  (``jaxrt.camera.tile_order``, lanes row by row inside a tile) so that every 64 consecutive
  rays are one tile; jaxrt traces them with ``packet_width=64``; Embree gets the same array.
* Shadow rays: for every primary hit (Embree's hits) and every light on the side of the
  surface's geometric normal facing the eye, a ray from the light towards the hit point with
  ``t_max = distance * (1 - 1e-4)`` (just short of the point), any-hit; grouped light by light,
  each group in the primaries' tile order (packets mostly share their origin); jaxrt uses
  ``any_hit=True, packet_width=64``, Embree ``query="OCCLUDED"``.
* Per ray: the same primary rays in row order and the same shadow rays, traced by jaxrt one
  by one (``packet_width=1``, the mode the renderer uses for secondary rays), against the same
  Embree times; and the same segments from the point (pushed 1e-4 of the scene's extent off
  the surface, towards the eye) to the light, as the renderer traces shadow rays one by one,
  through both (Embree timed again on those rays).
* Timing: median wall time of ``repeats`` calls of ``EmbreeScene.run`` (closest hit, default
  output = primitive ids; occlusion flags for shadows), with 1 thread and with 2 Python threads
  each running half of the rays (``run`` is a serial loop that releases the GIL). The
  baseline, "Embree on this machine", is in each round the faster of the two: two threads
  are not always faster here (they share two cores with everything else), and a baseline
  that is slower than one thread would flatter jaxrt. jaxrt: median
  wall time of ``jaxrt.intersect(..., stats=False)`` after one warm-up call (which compiles),
  host arrays in and out included. Without its per-ray counters, which Embree does not keep
  (with them the tree's rays one by one took 1.10x (camera) to 1.22x (shadow) as long,
  2026-12-18; before that date this benchmark timed jaxrt with its counters). The three are
  timed in turn, round after round (the order rotated), and the *paired* ratio is the
  median of each round's ratio (Embree's faster time over jaxrt's), printed with the lowest
  and highest round: this machine's speed drifts by 1.3x from one minute to the next,
  jaxrt's loop more than Embree's, so ratios of medians taken apart mislead.
* Agreement: rays where the two disagree on hit/miss (occluded or not) and, for primary rays
  hit by both, on the primitive id. Ties at shared edges and grazing hits explain a few.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from . import common
from .common import median


def available() -> bool:
    try:
        from embreex import mesh_construction, rtcore_scene  # noqa: F401
    except Exception:
        return False
    return True


def triangles_only(scene):
    """The scene without its spheres (Embree is given triangles only)."""
    if scene.num_spheres == 0:
        return scene
    return scene.replace(
        sph_center=np.zeros((3, 0)), sph_radius=np.zeros(0), sph_material=np.zeros(0, np.int32)
    )


def embree_scene(scene):
    from embreex import mesh_construction, rtcore_scene

    es = rtcore_scene.EmbreeScene()
    verts = np.ascontiguousarray(scene.tri_vertices.transpose(2, 0, 1), dtype=np.float32)
    mesh = mesh_construction.TriangleMesh(es, verts)
    return es, mesh


def primary_rays(scene, width, height):
    """Camera rays in 8x8 tile order: origins (N, 3), unit directions (N, 3), pixel ids (N,)."""
    from jaxrt.camera import TILE, pixel_rays, tile_order

    tiles = tile_order(width, height)
    lane = np.arange(TILE * TILE)
    px = (tiles[:, :1] * TILE + lane[None] % TILE).ravel()
    py = (tiles[:, 1:2] * TILE + lane[None] // TILE).ravel()
    ok = (px < width) & (py < height)
    px, py = px[ok], py[ok]
    o, d = pixel_rays(scene.camera, width, height, px, py)
    return (
        np.ascontiguousarray(o, np.float32),
        np.ascontiguousarray(d, np.float32),
        py * width + px,
    )


def run_embree(es, o, d, *, dists=None, query="INTERSECT", threads=1, output=None):
    """One ``EmbreeScene.run`` over all rays, split into ``threads`` contiguous parts."""
    kw = dict(query=query)
    if output is not None:
        kw["output"] = output
    if threads <= 1:
        return es.run(o, d, dists=dists, **kw) if dists is not None else es.run(o, d, **kw)
    parts = np.array_split(np.arange(o.shape[0]), threads)

    def job(idx):
        oo, dd = np.ascontiguousarray(o[idx]), np.ascontiguousarray(d[idx])
        if dists is not None:
            return es.run(oo, dd, dists=np.ascontiguousarray(dists[idx]), **kw)
        return es.run(oo, dd, **kw)

    with ThreadPoolExecutor(threads) as ex:
        res = list(ex.map(job, parts))
    return np.concatenate(res)


def _no_counters() -> dict:
    """``stats=False`` for ``jaxrt.intersect`` where it takes it (a jaxrt before 2026-12-18
    has none, and is timed with its counters)."""
    import inspect

    import jaxrt

    return {"stats": False} if "stats" in inspect.signature(jaxrt.intersect).parameters else {}


_MODE = "jaxrt.intersect (no counters where it can), "


class _Timed(NamedTuple):
    seconds: float  # the median
    times: list
    result: object  # the last call's


def _in_turn(repeats, **calls) -> dict[str, _Timed]:
    """Each call timed ``repeats`` times, the calls in turn round after round (the order
    rotated each round), so that their times and ratios come from the same minutes."""
    names = list(calls)
    times = {k: [] for k in names}
    last = {}
    for r in range(max(1, repeats)):
        for k in names[r % len(names) :] + names[: r % len(names)]:
            t0 = time.perf_counter()
            last[k] = calls[k]()
            times[k].append(time.perf_counter() - t0)
    return {k: _Timed(median(times[k]), times[k], last[k]) for k in names}


def _speeds(count, t: dict[str, _Timed]) -> dict:
    """jaxrt's timing (``t["jaxrt"]``) against Embree's 1- and 2-thread ones (timed in turn
    with it): seconds, Mrays/s, and the ratios. "Embree on this machine" is, round by round,
    the faster of its two runs; the reported ratio is the median of the rounds' ratios of
    that time to jaxrt's (paired), with the lowest and highest round beside it. The ratios
    against 1 and 2 threads alone are kept too."""
    e1, e2, jx = (t[k].seconds for k in ("embree_1t", "embree_2t", "jaxrt"))
    ones, twos, ours = (t[k].times for k in ("embree_1t", "embree_2t", "jaxrt"))
    best = [min(a, b) for a, b in zip(ones, twos, strict=True)]
    rounds = [b / j for b, j in zip(best, ours, strict=True)]

    def paired(k):
        return median([a / b for a, b in zip(t[k].times, ours, strict=True)])

    return dict(
        embree_1t_s=e1,
        embree_2t_s=e2,
        embree_best_s=median(best),
        jaxrt_s=jx,
        embree_1t_mrays=count / e1 / 1e6,
        embree_2t_mrays=count / e2 / 1e6,
        embree_best_mrays=count / median(best) / 1e6,
        embree_2t_faster_rounds=sum(b < a for a, b in zip(ones, twos, strict=True)),
        jaxrt_mrays=count / jx / 1e6,
        jaxrt_over_embree_1t=e1 / jx,
        jaxrt_over_embree_2t=e2 / jx,
        paired_over_embree_1t=paired("embree_1t"),
        paired_over_embree_2t=paired("embree_2t"),
        paired_over_embree=median(rounds),
        paired_spread=[min(rounds), max(rounds)],
        times={k: v.times for k, v in t.items()},
    )


def _beside_embree(es, o, d, repeats, jaxrt_call, *, dists=None, query="INTERSECT"):
    """Embree's query on these rays with 1 and 2 threads, and ``jaxrt_call``, timed in turn."""
    kw = dict(dists=dists, query=query)
    return _in_turn(
        repeats,
        embree_1t=lambda: run_embree(es, o, d, threads=1, **kw),
        embree_2t=lambda: run_embree(es, o, d, threads=2, **kw),
        jaxrt=jaxrt_call,
    )


def compare(scene, width, height, *, repeats=3, tree=None) -> dict:
    """Embree vs jaxrt.intersect (KD) on the scene's primary and shadow rays (see module doc)."""
    import jaxrt

    quiet = _no_counters()  # looked up once, not inside the timed calls
    tri_scene = triangles_only(scene)
    t0 = time.perf_counter()
    es, _mesh = embree_scene(tri_scene)
    o, d, pix = primary_rays(tri_scene, width, height)
    # Embree builds its BVH lazily on the first query: time a first call separately.
    first = run_embree(es, o[:1], d[:1])
    embree_build = time.perf_counter() - t0
    if tree is None or scene.num_spheres:
        tree = jaxrt.build(tri_scene, "kd")
    out = dict(
        triangles=tri_scene.num_triangles,
        spheres_dropped=scene.num_spheres,
        width=width,
        height=height,
        embree_setup_seconds=embree_build,
        kd_build_seconds=float(tree.stats.build_seconds),
        rays={},
    )
    del first

    # ---- primary
    n = o.shape[0]
    jaxrt.intersect(tree, o, d, packet_width=64, **quiet)  # compile
    t = _beside_embree(
        es, o, d, repeats, lambda: jaxrt.intersect(tree, o, d, packet_width=64, **quiet)
    )
    eprim, eprim2, jres = (t[k].result for k in ("embree_1t", "embree_2t", "jaxrt"))
    eprim = np.asarray(eprim).astype(np.int64)
    jprim = np.asarray(jres.prim).astype(np.int64)
    ehit, jhit = eprim >= 0, jprim >= 0
    both = ehit & jhit
    out["rays"]["primary"] = dict(
        count=int(n),
        embree_hits=int(ehit.sum()),
        jaxrt_hits=int(jhit.sum()),
        **_speeds(n, t),
        hit_miss_disagree=int((ehit != jhit).sum()),
        prim_disagree=int((both & (eprim != jprim)).sum()),
        threads_agree=int((np.asarray(eprim2) == eprim).sum()),
        jaxrt_mode=_MODE + "KD, packet_width=64, tile order",
    )
    # The same rays one by one (packet_width=1), in row order (the order of the image).
    rows = np.argsort(pix, kind="stable")
    o_r, d_r = np.ascontiguousarray(o[rows]), np.ascontiguousarray(d[rows])
    jaxrt.intersect(tree, o_r, d_r, packet_width=1, **quiet)  # compile
    t = _beside_embree(
        es, o_r, d_r, repeats, lambda: jaxrt.intersect(tree, o_r, d_r, packet_width=1, **quiet)
    )
    rres = t["jaxrt"].result
    rprim = np.asarray(rres.prim).astype(np.int64)
    ehit_r, rhit = ehit[rows], rprim >= 0
    out["rays"]["primary per ray"] = dict(
        out["rays"]["primary"],
        jaxrt_hits=int(rhit.sum()),
        **_speeds(n, t),
        hit_miss_disagree=int((ehit_r != rhit).sum()),
        prim_disagree=int((ehit_r & rhit & (eprim[rows] != rprim)).sum()),
        jaxrt_mode=_MODE + "KD, packet_width=1, row order",
    )

    # ---- shadow rays from the lights to Embree's primary hit points
    full = es.run(o, d, output=1)
    hit = full["primID"] >= 0
    t_hit = full["tfar"].astype(np.float64)
    p = o[hit].astype(np.float64) + t_hit[hit, None] * d[hit].astype(np.float64)
    ng = full["Ng"][hit].astype(np.float64)
    ng *= -np.sign(np.sum(ng * d[hit], axis=1, keepdims=True))  # face the eye
    so, sd, sm = [], [], []
    for L in tri_scene.light_position.T:
        v = p - L[None]  # light -> point
        dist = np.linalg.norm(v, axis=1)
        facing = np.sum(ng * -v, axis=1) > 0
        facing &= dist > 0
        so.append(np.broadcast_to(L, (int(facing.sum()), 3)))
        sd.append(v[facing] / dist[facing, None])
        sm.append(dist[facing] * (1 - 1e-4))
    so = np.ascontiguousarray(np.concatenate(so), np.float32)
    sd = np.ascontiguousarray(np.concatenate(sd), np.float32)
    sm = np.ascontiguousarray(np.concatenate(sm), np.float32)
    ns = so.shape[0]
    if ns:
        occluded = dict(dists=sm, query="OCCLUDED")
        kw = dict(any_hit=True, t_max=sm, packet_width=64, **quiet)
        jaxrt.intersect(tree, so, sd, **kw)
        t = _beside_embree(
            es, so, sd, repeats, lambda: jaxrt.intersect(tree, so, sd, **kw), **occluded
        )
        eocc, sres = t["embree_1t"].result, t["jaxrt"].result
        eo = np.asarray(eocc) >= 0
        jo = np.asarray(sres.prim) >= 0
        out["rays"]["shadow"] = dict(
            count=int(ns),
            lights=int(tri_scene.num_lights),
            embree_occluded=int(eo.sum()),
            jaxrt_occluded=int(jo.sum()),
            **_speeds(ns, t),
            hit_miss_disagree=int((eo != jo).sum()),
            prim_disagree=None,
            jaxrt_mode=_MODE + "KD, any_hit, packet_width=64, per light in tile order",
        )
        kw1 = dict(any_hit=True, t_max=sm, packet_width=1, **quiet)
        jaxrt.intersect(tree, so, sd, **kw1)
        t = _beside_embree(
            es, so, sd, repeats, lambda: jaxrt.intersect(tree, so, sd, **kw1), **occluded
        )
        rres = t["jaxrt"].result
        ro = np.asarray(rres.prim) >= 0
        out["rays"]["shadow per ray"] = dict(
            out["rays"]["shadow"],
            jaxrt_occluded=int(ro.sum()),
            **_speeds(ns, t),
            hit_miss_disagree=int((eo != ro).sum()),
            jaxrt_mode=_MODE + "KD, any_hit, packet_width=1, same order",
        )
        # The same segments the other way, as the renderer traces them one by one: from the
        # point (pushed off the surface towards the eye) to the light.
        extent = float(
            np.max(
                tri_scene.tri_vertices.max(axis=(0, 2)) - tri_scene.tri_vertices.min(axis=(0, 2))
            )
        )
        po, pd, pm = [], [], []
        for L in tri_scene.light_position.T:
            v = p - L[None]
            dist = np.linalg.norm(v, axis=1)
            facing = (np.sum(ng * -v, axis=1) > 0) & (dist > 0)
            start = p[facing] + ng[facing] * (1e-4 * extent)
            w = L[None] - start
            length = np.linalg.norm(w, axis=1)
            po.append(start)
            pd.append(w / length[:, None])
            pm.append(length * (1 - 1e-4))
        po, pd, pm = (np.ascontiguousarray(np.concatenate(a), np.float32) for a in (po, pd, pm))
        kwp = dict(any_hit=True, t_max=pm, packet_width=1, **quiet)
        jaxrt.intersect(tree, po, pd, **kwp)
        t = _beside_embree(
            es,
            po,
            pd,
            repeats,
            lambda: jaxrt.intersect(tree, po, pd, **kwp),
            dists=pm,
            query="OCCLUDED",
        )
        focc, fres = t["embree_1t"].result, t["jaxrt"].result
        fe, fj = np.asarray(focc) >= 0, np.asarray(fres.prim) >= 0
        out["rays"]["shadow per ray, from the point"] = dict(
            out["rays"]["shadow"],
            embree_occluded=int(fe.sum()),
            jaxrt_occluded=int(fj.sum()),
            **_speeds(ns, t),
            hit_miss_disagree=int((fe != fj).sum()),
            jaxrt_mode=_MODE + "KD, any_hit, packet_width=1, from the point",
        )
    return out


def markdown(results) -> str:
    """The comparison as a markdown table; ``results`` is a list of (scene name, compare())."""
    from .common import md_table

    rows = []
    for name, e in results:
        if "error" in e:
            rows.append([name, "error: " + e["error"], *[""] * 9])
            continue
        label = name + (f" ({e['triangles']} triangles only)" if e["spheres_dropped"] else "")
        for kind, d in e["rays"].items():
            rows.append(
                [
                    label,
                    kind,
                    d["count"],
                    f"{d['embree_1t_mrays']:.2f}",
                    f"{d['embree_2t_mrays']:.2f}",
                    _best(d, "embree_best_mrays", "{:.2f}"),
                    f"{d['jaxrt_mrays']:.3f}",
                    _best(d, "paired_over_embree", "**{:.3f}x**"),
                    _spread(d),
                    d["hit_miss_disagree"],
                    "—" if d["prim_disagree"] is None else d["prim_disagree"],
                ]
            )
    return md_table(
        [
            "scene",
            "rays",
            "count",
            "Embree 1 thread Mrays/s",
            "Embree 2 threads Mrays/s",
            "Embree, the faster Mrays/s",
            "jaxrt KD Mrays/s",
            "jaxrt / Embree (paired, median)",
            "rounds' range",
            "hit/miss disagree",
            "prim id disagree",
        ],
        rows,
        ["---", "---"] + ["---:"] * 9,
    )


def _best(d: dict, key: str, fmt: str) -> str:
    """A figure against the faster Embree (results from before 2026-12-25 have none)."""
    return "—" if d.get(key) is None else fmt.format(d[key])


def _spread(d: dict) -> str:
    """The lowest and highest round's ratio against the faster Embree."""
    v = d.get("paired_spread")
    return "—" if v is None else f"{v[0]:.3f}-{v[1]:.3f}"


def main(argv=None) -> int:
    """``python -m benchmarks.embree [--scenes ships tree] [--size 1024] [--repeats 3]``:
    the Embree comparison of :mod:`benchmarks.table2` on its own."""
    import argparse

    import jaxrt

    ap = argparse.ArgumentParser(description="Embree vs jaxrt.intersect on the paper's scenes")
    ap.add_argument("--scenes", nargs="+", default=["ships", "tree"])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds (at least 5)")
    ap.add_argument("--out", default=None, help="write embree.json here")
    ap.add_argument("--quick", action="store_true", help="tree at size factor 1, 32x32")
    args = ap.parse_args(argv)
    sf = 1 if args.quick else None
    if args.quick:
        args.scenes, args.size, args.repeats = ["tree"], 32, 1
    if not available():
        print("embreex is not installed (pip install '.[bench]')")
        return 1
    results = {
        name: compare(
            jaxrt.scenes.get(name, size_factor=None if name == "ships" else sf),
            args.size,
            args.size,
            repeats=args.repeats,
        )
        for name in args.scenes
    }
    print(markdown(list(results.items())))
    if args.out:
        common.write_outputs(args.out, "embree", markdown(list(results.items())), results)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
