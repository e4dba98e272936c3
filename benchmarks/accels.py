"""BSP, KD and BVH on every scene of the spread: where each tree wins, what explains it, and
whether the SAH cost predicts the work. ``python -m benchmarks.accels``.

Per scene (the paper's three and the generated scenes of ``benchmarks.defaults``) and tree:

* build: median of ``--repeats`` ``jaxrt.build`` (freeze included);
* frame: KD and BVH (and BSP with ``--bsp-frames``) at ``--size``, depth 3, shadows,
  default options, compile excluded, ``--rounds`` interleaved rounds (rotating order),
  medians; the BVH's ratio to KD also as the median of per-round ratios;
* rays one by one: ``jaxrt.intersect`` of the camera rays and of shadow rays from the camera
  hits to light 0 (``benchmarks.common.make_rays``), ``stats=False``, medians of the same
  rounds; and their mean counters per ray;
* depth complexity: the mean number of primitives a camera ray's line crosses (every
  primitive it meets at t > 0, counted by brute force over a sample of the camera rays), the
  variable Vinkler, Havran and Bittner (2016) explain kd-tree against BVH wins by;
* SAH predicted against measured: each tree's SAH cost beside the work of a sample of camera
  rays in the SAH's units (``C_T * interior + C_I * tests`` per ray that enters the root box,
  from :func:`jaxrt.depth_visits.visits_by_depth`), per depth and in total; Pearson's r over
  every level of every tree and scene, and over the trees' totals;
* calibration: the per-ray time of the camera and shadow rays one by one fitted as
  ``a * interior + b * tests + c`` over every scene and tree (least squares); ``C_T / C_I =
  a / b`` is jaxrt's own ratio, and KD and BVH are rebuilt with ``C_T = C_I * a / b`` and
  timed beside the default ones (frames and rays one by one).

Outputs: DIR/accels.md, DIR/accels.json, DIR/accels.png (SAH per depth against measured).

    python -m benchmarks.accels --out DIR                  # 512x512, every scene
    python -m benchmarks.accels --scenes ships,mesh --size 256 --rounds 3
    python -m benchmarks.accels --quick                    # a smoke run: two small scenes

A benchmark measures; it never passes or fails on a time.
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np

from benchmarks.common import header_lines, machine_info, md_table, median, write_outputs
from benchmarks.defaults import SCENES, _timed_rounds, make_scene

TREES = ("bsp", "kd", "bvh")
#: Camera rays walked per scene for the depth complexity and the SAH comparison.
SAMPLE = 4096


@functools.cache
def _crossings_program():
    import jax
    import jax.numpy as jnp
    from jax import lax

    from jaxrt.primitives import BRUTE_FORCE_BLOCK, hit_row, row_columns

    def count(rows, o, d):
        block = BRUTE_FORCE_BLOCK
        ray = [c[:, None] for c in (*o, *d)]

        def body(b, n):
            chunk = lax.dynamic_slice_in_dim(rows, b * block, block, axis=0)
            t, _, _ = hit_row(row_columns(chunk[None]), *ray, 0.0, jnp.inf)
            return n + jnp.sum(jnp.isfinite(t), axis=1)

        return lax.fori_loop(0, rows.shape[0] // block, body, jnp.zeros(o[0].shape, jnp.int32))

    return jax.jit(count)


def depth_complexity(accel, o, d) -> float:
    """Mean primitives a ray's line crosses ahead of its origin (brute force; rays in the
    scene's coordinates, moved into the accel's frame)."""
    import jax.numpy as jnp

    lo = ((o.astype(np.float64) - accel.origin) / accel.scale).astype(np.float32)
    dd = (d / accel.scale).astype(np.float32)
    split = lambda a: tuple(jnp.asarray(a[:, k]) for k in range(3))  # noqa: E731
    n = _crossings_program()(accel.prims.rows, split(lo), split(dd))
    return float(np.mean(np.asarray(n)))


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _frame(scene, accel, size):
    import jaxrt

    return jaxrt.render(scene, accel=accel, width=size, height=size, progress=False, stats=False)


def measure(name: str, args) -> dict:
    import jaxrt
    from jaxrt.depth_visits import visits_by_depth
    from jaxrt.tree_profile import sah_against_measured

    from .common import make_rays

    scene = make_scene(name)
    rec = dict(scene=name, primitives=scene.num_primitives, trees={})
    trees, builds = {}, {}
    for kind in TREES:
        times = []
        for _ in range(args.repeats):
            trees[kind] = jaxrt.build(scene, kind)
            times.append(trees[kind].stats.build_seconds)
        builds[kind] = median(times)
    cam = make_rays(scene, trees["kd"], args.size, "camera", 0)
    shadow = make_rays(scene, trees["kd"], args.size, "shadow", 0) if scene.num_lights else None
    rays = {"camera": cam} | ({"shadow": shadow} if shadow is not None else {})
    pick = np.linspace(0, cam[0].shape[0] - 1, min(SAMPLE, cam[0].shape[0])).astype(np.int64)
    o, d = cam[0][pick], cam[1][pick]
    rec["depth_complexity"] = depth_complexity(trees["kd"], o, d)
    framed = [k for k in TREES if k != "bsp" or args.bsp_frames]
    jobs = {("frame", k): (lambda k=k: _frame(scene, trees[k], args.size)) for k in framed}
    for k in TREES:
        for kind, (ro, rd, kw) in rays.items():
            jobs[(kind, k)] = lambda k=k, ro=ro, rd=rd, kw=kw: jaxrt.intersect(
                trees[k], ro, rd, stats=False, **kw
            )
    for job in jobs.values():  # compile
        job()

    def run(jobs, key):
        return jobs[key]().timings["execute"] if key[0] == "frame" else _timed(jobs[key])

    times = _timed_rounds(jobs, list(jobs), args.rounds, run)
    for k in TREES:
        t = trees[k]
        counters = {}
        for kind, (ro, rd, kw) in rays.items():
            s = jaxrt.intersect(t, ro, rd, **kw).stats
            counters[kind] = {c: float(np.mean(getattr(s, c))) for c in s._fields}
            counters[kind]["rays"] = int(ro.shape[0])
        visits = visits_by_depth(t, o, d)
        sah = sah_against_measured(t, visits)
        rec["trees"][k] = dict(
            build=builds[k],
            nodes=t.stats.nodes,
            depth=t.stats.depth,
            references_per_primitive=t.stats.references_per_primitive,
            sah_cost=t.stats.sah_cost,
            frame=median(times.get(("frame", k), [])),
            frame_times=times.get(("frame", k), []),
            per_ray={kind: median(times[(kind, k)]) / rays[kind][0].shape[0] for kind in rays},
            per_ray_times={kind: times[(kind, k)] for kind in rays},
            counters=counters,
            sah_by_depth=[x._asdict() for x in sah],
            measured_cost=float(sum(x.measured for x in sah)),
        )
    kd, bvh = rec["trees"]["kd"], rec["trees"]["bvh"]
    rec["bvh_over_kd_frame_paired"] = median(
        [b / a for a, b in zip(kd["frame_times"], bvh["frame_times"], strict=True)]
    )
    return rec


def calibrate(records) -> dict:
    """Least squares of the per-ray time of rays one by one on the mean interior visits and
    tests per ray (with a constant), over every scene, tree and ray kind."""
    rows, y = [], []
    for rec in records:
        for t in rec["trees"].values():
            for kind, c in t["counters"].items():
                rows.append([c["interior"], c["tests"], 1.0])
                y.append(t["per_ray"][kind])
    a, b, c = np.linalg.lstsq(np.array(rows), np.array(y), rcond=None)[0]
    fit = np.array(rows) @ np.array([a, b, c])
    return dict(
        per_interior_ns=a * 1e9,
        per_test_ns=b * 1e9,
        per_ray_ns=c * 1e9,
        ratio=a / b if b > 0 else float("nan"),
        r=float(np.corrcoef(fit, y)[0, 1]) if len(y) > 2 else float("nan"),
        points=len(y),
    )


def recalibrated(name: str, args, traversal_cost: float) -> dict:
    """KD and BVH with the default and the calibrated C_T, timed side by side."""
    import jaxrt

    from .common import make_rays

    scene = make_scene(name)
    out = {}
    for kind in ("kd", "bvh"):
        trees = {
            "default": jaxrt.build(scene, kind),
            "calibrated": jaxrt.build(scene, kind, traversal_cost=traversal_cost),
        }
        cam = make_rays(scene, trees["default"], args.size, "camera", 0)
        jobs = {}
        for label, t in trees.items():
            jobs[("frame", label)] = lambda t=t: _frame(scene, t, args.size).timings["execute"]
            jobs[("camera", label)] = lambda t=t, cam=cam: _timed(
                lambda: jaxrt.intersect(t, cam[0], cam[1], stats=False)
            )
        for job in jobs.values():
            job()
        times = _timed_rounds(jobs, list(jobs), args.rounds, lambda jobs, key: jobs[key]())
        out[kind] = {
            label: dict(
                sah_cost=t.stats.sah_cost,
                nodes=t.stats.nodes,
                build=t.stats.build_seconds,
                frame=median(times[("frame", label)]),
                camera_per_ray_ns=median(times[("camera", label)]) / cam[0].shape[0] * 1e9,
            )
            for label, t in trees.items()
        }
        ratios = [
            c / d
            for d, c in zip(
                times[("frame", "default")], times[("frame", "calibrated")], strict=True
            )
        ]
        out[kind]["frame_paired"] = median(ratios)
    return out


def correlations(records) -> dict:
    from jaxrt.tree_profile import pearson

    levels = [
        (x["predicted"], x["measured"])
        for rec in records
        for t in rec["trees"].values()
        for x in t["sah_by_depth"]
    ]
    totals = [(t["sah_cost"], t["measured_cost"]) for rec in records for t in rec["trees"].values()]
    timed = [
        (t["sah_cost"], t["per_ray"]["camera"]) for rec in records for t in rec["trees"].values()
    ]
    within = {
        (rec["scene"], k): pearson(
            [x["predicted"] for x in t["sah_by_depth"]], [x["measured"] for x in t["sah_by_depth"]]
        )
        for rec in records
        for k, t in rec["trees"].items()
    }
    return dict(
        levels=pearson(*zip(*levels, strict=True)) if levels else float("nan"),
        totals=pearson(*zip(*totals, strict=True)) if totals else float("nan"),
        totals_vs_camera_time=pearson(*zip(*timed, strict=True)) if timed else float("nan"),
        within_tree={f"{s} {k}": r for (s, k), r in within.items()},
    )


def markdown(data) -> str:
    out = ["# BSP, KD and BVH across scenes", "", *header_lines(data["machine"]), ""]
    a = data["args"]
    out.append(
        f"{a['size']}x{a['size']}, depth 3, shadows, default options; medians of "
        f"{a['rounds']} interleaved rounds, compile excluded. Rays one by one: the camera "
        "rays and shadow rays to light 0 from the camera hits, `jaxrt.intersect`, "
        "`stats=False`. Depth complexity: primitives a camera ray's line crosses (mean)."
    )
    out += ["", "## Frames and builds", ""]
    rows = []
    for rec in data["scenes"]:
        t = rec["trees"]
        paired = rec["bvh_over_kd_frame_paired"]
        winner = "BVH" if paired < 0.97 else "KD" if paired > 1.03 else "even (within 3 %)"
        rows.append(
            [
                rec["scene"],
                f"{rec['primitives']:,}",
                f"{rec['depth_complexity']:.1f}",
                *(f"{t[k]['build']:.3f}" for k in TREES),
                *(f"{t[k]['frame']:.3f}" if t[k]["frame"] else "-" for k in TREES),
                f"{rec['bvh_over_kd_frame_paired']:.3f}",
                winner,
            ]
        )
    heads = ["scene", "prims", "depth complexity"]
    heads += [f"build {k.upper()} s" for k in TREES] + [f"frame {k.upper()} s" for k in TREES]
    out.append(md_table([*heads, "BVH / KD frame (paired)", "faster"], rows))
    out += ["", "## Rays one by one: ns per ray, and mean counters per ray", ""]
    rows = []
    for rec in data["scenes"]:
        for k in TREES:
            t = rec["trees"][k]
            for kind, c in t["counters"].items():
                rows.append(
                    [
                        rec["scene"],
                        k,
                        kind,
                        f"{t['per_ray'][kind] * 1e9:.0f}",
                        *(f"{c[n]:.1f}" for n in ("interior", "leaves", "tests", "iterations")),
                    ]
                )
    out.append(
        md_table(
            ["scene", "tree", "rays", "ns/ray", "interior", "leaves", "tests", "iterations"],
            rows,
        )
    )
    out += ["", "## SAH cost against the camera rays' work", ""]
    rows = []
    for rec in data["scenes"]:
        for k in TREES:
            t = rec["trees"][k]
            r = data["correlations"]["within_tree"][f"{rec['scene']} {k}"]
            rows.append(
                [
                    rec["scene"],
                    k,
                    f"{t['sah_cost']:.1f}",
                    f"{t['measured_cost']:.1f}",
                    f"{t['measured_cost'] / t['sah_cost']:.2f}" if t["sah_cost"] else "-",
                    f"{r:.2f}",
                ]
            )
    out.append(
        md_table(["scene", "tree", "SAH cost", "measured", "measured / SAH", "r over levels"], rows)
    )
    c = data["correlations"]
    out += [
        "",
        f"Pearson's r, SAH against measured: over every level of every tree and scene "
        f"{c['levels']:.2f}; over the trees' totals {c['totals']:.2f}; the SAH cost against "
        f"the camera rays' time per ray {c['totals_vs_camera_time']:.2f}.",
    ]
    cal = data["calibration"]
    out += [
        "",
        "## Calibration: jaxrt's cost of a traversal step against a primitive test",
        "",
        f"Per-ray time of rays one by one fitted over {cal['points']} (scene, tree, ray kind) "
        f"points: {cal['per_interior_ns']:.2f} ns per interior node visited, "
        f"{cal['per_test_ns']:.2f} ns per primitive test, {cal['per_ray_ns']:.0f} ns per ray "
        f"(r = {cal['r']:.2f}). C_T / C_I = {cal['ratio']:.2f}: with C_I = 20, "
        f"C_T = {20 * cal['ratio']:.1f} (the default is 15).",
        "",
    ]
    rows = []
    for name, kinds in data.get("recalibrated", {}).items():
        for kind, v in kinds.items():
            d, cc = v["default"], v["calibrated"]
            rows.append(
                [
                    name,
                    kind,
                    f"{d['nodes']:,} / {cc['nodes']:,}",
                    f"{d['build']:.3f} / {cc['build']:.3f}",
                    f"{d['camera_per_ray_ns']:.0f} / {cc['camera_per_ray_ns']:.0f}",
                    f"{d['frame']:.3f} / {cc['frame']:.3f}",
                    f"{v['frame_paired']:.3f}",
                ]
            )
    if rows:
        out.append(
            md_table(
                [
                    "scene",
                    "tree",
                    "nodes default / calibrated",
                    "build s",
                    "camera ns/ray",
                    "frame s",
                    "frame calibrated / default (paired)",
                ],
                rows,
            )
        )
    return "\n".join(out)


def plot(data, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    marks = {"bsp": "s", "kd": "o", "bvh": "^"}
    for k in TREES:
        xs, ys = [], []
        for rec in data["scenes"]:
            for x in rec["trees"][k]["sah_by_depth"]:
                if x["predicted"] > 0 and x["measured"] > 0:
                    xs.append(x["predicted"])
                    ys.append(x["measured"])
        ax.scatter(xs, ys, marker=marks[k], s=14, alpha=0.6, label=k.upper())
    lims = [1e-3, 1e4]
    ax.plot(lims, lims, "k--", lw=0.8, label="measured = SAH")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("SAH cost of a depth level (as built)")
    ax.set_ylabel("measured work at that level (camera rays)")
    ax.set_title(f"SAH against measured, every level (r = {data['correlations']['levels']:.2f})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=None, help=f"comma-separated, of {', '.join(SCENES)}")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3, help="builds per tree")
    p.add_argument("--bsp-frames", action="store_true", help="time BSP frames too")
    p.add_argument("--recalibrate", default="tree,balls,mesh", help="scenes to rebuild")
    p.add_argument("--quick", action="store_true", help="64x64, two small scenes, 2 rounds")
    p.add_argument("--out", default="bench_out")
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.rounds, args.repeats = 64, 2, 1
        args.scenes = args.scenes or "ships,few_spheres"
        args.recalibrate = "few_spheres"
    names = args.scenes.split(",") if args.scenes else list(SCENES)
    unknown = sorted(set(names) - set(SCENES))
    if unknown:
        p.error(f"unknown scenes {unknown}; choose from {', '.join(SCENES)}")
    data = dict(machine=machine_info(), args={k: v for k, v in vars(args).items() if k != "out"})
    data["scenes"] = []
    for name in names:
        print(f"scene {name}", flush=True)
        data["scenes"].append(measure(name, args))
    data["correlations"] = correlations(data["scenes"])
    data["calibration"] = cal = calibrate(data["scenes"])
    c_t = 20.0 * cal["ratio"]
    if np.isfinite(c_t) and c_t > 0 and args.recalibrate:
        data["recalibrated"] = {}
        for name in args.recalibrate.split(","):
            print(f"recalibrated {name}: C_T = {c_t:.1f}", flush=True)
            data["recalibrated"][name] = recalibrated(name, args, c_t)
    md = markdown(data)
    write_outputs(args.out, "accels", md, data)
    import os

    plot(data, os.path.join(args.out, "accels.png"))
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
