"""Build and render time against primitive count: balls at size factors 2..6 and tree at
size factors 5, 7, 9, 11, for BSP, KD and brute force.

Usage::

    python -m benchmarks.scaling [--quick] [--out DIR] [--size 256] [--repeats 1]
        [--balls 2 3 4 5 6] [--tree 5 7 9 11] [--none-budget PAIRS] [--cache-dir DIR]

* Images are ``--size`` x ``--size`` (default 256x256, smaller than the paper's 1024 so that the
  sweep stays short), 3 reflection levels, shadow rays.
* build: one ``jaxrt.build`` per point (its ``build_seconds``); render: median of ``--repeats``
  renders' ``timings["execute"]`` after the compiling render (``--repeats 0``: the compiling
  render's own execute); compile listed apart.
* brute force: the full image when (primitives x pixels) is at most ``--none-budget``
  (default 4e8 ray-primitive pairs per primary ray pass), else a smaller image of the same
  camera holding about budget/primitives pixels (a uniform subsample of the directions), its
  execute time scaled by the pixel ratio (marked "extrap.").

Outputs: DIR/scaling.md, DIR/scaling.json, DIR/scaling.png (log-log). Default DIR: bench_out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from . import common
from .common import fmt_s, md_table


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: balls at size factors 1 and 2, 32x32, no steady repeats",
    )
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--balls", type=int, nargs="*", default=None)
    ap.add_argument("--tree", type=int, nargs="*", default=None)
    ap.add_argument("--none-budget", type=float, default=4e8)
    ap.add_argument("--max-depth", type=int, default=3)
    ap.add_argument("--max-render-seconds", type=float, default=60.0)
    ap.add_argument(
        "--cache-dir",
        default=None,
        help="enable JAX's persistent compilation cache in this process",
    )
    args = ap.parse_args(argv)
    q = args.quick
    args.size = args.size or (32 if q else 256)
    args.repeats = args.repeats if args.repeats is not None else (0 if q else 1)
    if args.balls is None:
        args.balls = [1, 2] if q else [2, 3, 4, 5, 6]
    if args.tree is None:
        args.tree = [] if q else [5, 7, 9, 11]
    return args


def run_point(name, sf, args, log) -> dict:
    scene = common.get_scene(name, sf)
    W = H = args.size
    n = scene.num_primitives
    rec = dict(
        scene=name,
        size_factor=sf,
        primitives=n,
        triangles=scene.num_triangles,
        spheres=scene.num_spheres,
        width=W,
        height=H,
        accels={},
    )
    for accel in ("bsp", "kd"):
        times, tree = common.build_times(scene, accel, 1)
        r = common.timed_render(
            scene,
            tree,
            W,
            H,
            repeats=args.repeats,
            max_seconds=args.max_render_seconds,
            max_depth=args.max_depth,
        )
        r["build"] = times[0]
        r["tree"] = common.tree_summary(tree.stats)
        rec["accels"][accel] = r
        log(
            f"  {name} SF{sf} ({n} prims) {accel}: build {times[0]:.3f} s, compile "
            f"{r['compile']:.1f} s, execute {r['execute']:.3f} s"
        )
    fraction = min(1.0, args.none_budget / max(1, n * W * H))
    if fraction >= 1.0:
        r = common.timed_render(
            scene, "none", W, H, repeats=min(args.repeats, 1), max_depth=args.max_depth
        )
        r.update(
            extrapolated=False, fraction=1.0, sub_width=W, sub_height=H, sub_execute=r["execute"]
        )
    else:
        r = common.brute_force(scene, W, H, fraction, max_depth=args.max_depth, repeats=0)
        r["extrapolated"] = r["fraction"] < 1.0
    r["build"] = 0.0
    rec["accels"]["none"] = r
    log(
        f"  {name} SF{sf} none: {r['sub_width']}x{r['sub_height']}, execute "
        f"{r['sub_execute']:.3f} s -> {fmt_s(r['execute'])}"
    )
    return rec


def markdown(data) -> str:
    a = data["args"]
    out = ["# Build and render time against primitive count", ""]
    out += common.header_lines(data["machine"]) + [""]
    out.append(
        f"Images {a['size']}x{a['size']} (not the paper's 1024x1024), {a['max_depth']} "
        "reflection levels, shadow rays. Build: one `jaxrt.build`. Render: "
        + (
            f"median of {a['repeats']} steady-state renders' execute"
            if a["repeats"]
            else "the compiling render's execute"
        )
        + ". No tree: the full image where primitives x pixels <= "
        f"{a['none_budget']:.3g}, else a same-camera subsample (size given) scaled by the "
        "pixel ratio (extrap.)."
    )
    out.append("")
    rows = []
    for p in data["points"]:
        A = p["accels"]
        nr = A["none"]
        none_txt = fmt_s(nr["execute"]) + (
            f" (extrap. from {nr['sub_width']}x{nr['sub_height']})"
            if nr.get("extrapolated")
            else ""
        )
        rows.append(
            [
                p["scene"],
                p["size_factor"],
                p["primitives"],
                fmt_s(A["bsp"]["build"], 3),
                fmt_s(A["kd"]["build"], 3),
                fmt_s(A["bsp"]["execute"], 3),
                fmt_s(A["kd"]["execute"], 3),
                none_txt,
                fmt_s(A["bsp"]["compile"], 1),
                fmt_s(A["kd"]["compile"], 1),
                f"{A['bsp']['mrays_per_s']:.3f}",
                f"{A['kd']['mrays_per_s']:.3f}",
                A["kd"]["rays"],
            ]
        )
    out.append(
        md_table(
            [
                "scene",
                "SF",
                "prims",
                "build BSP s",
                "build KD s",
                "render BSP s",
                "render KD s",
                "render no tree s",
                "compile BSP s",
                "compile KD s",
                "BSP Mrays/s",
                "KD Mrays/s",
                "rays",
            ],
            rows,
            ["---"] + ["---:"] * 12,
        )
    )
    out += ["", "## Trees", ""]
    rows = []
    for p in data["points"]:
        for acc in ("bsp", "kd"):
            t = p["accels"][acc]["tree"]
            pk = p["accels"][acc]["per_kind"]
            rows.append(
                [
                    p["scene"],
                    p["size_factor"],
                    p["primitives"],
                    acc,
                    t["nodes"],
                    t["depth"],
                    f"{t['references_per_primitive']:.2f}",
                    f"{t['sah_cost']:.1f}",
                    f"{pk['primary']['mean_tests']:.1f}",
                    f"{pk['primary']['mean_interior']:.1f}",
                ]
            )
    out.append(
        md_table(
            [
                "scene",
                "SF",
                "prims",
                "tree",
                "nodes",
                "depth",
                "refs/prim",
                "SAH cost",
                "primary tests/ray",
                "primary interior/ray",
            ],
            rows,
            ["---", "---:", "---:", "---"] + ["---:"] * 6,
        )
    )
    return "\n".join(out)


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    colors = {"bsp": "tab:blue", "kd": "tab:orange", "none": "tab:gray"}
    marks = {"balls": "o", "tree": "s"}
    for name in sorted({p["scene"] for p in data["points"]}):
        pts = sorted(
            (p for p in data["points"] if p["scene"] == name), key=lambda p: p["primitives"]
        )
        xs = [p["primitives"] for p in pts]
        for acc in ("bsp", "kd"):
            ax1.plot(
                xs,
                [max(p["accels"][acc]["build"], 1e-5) for p in pts],
                marker=marks[name],
                color=colors[acc],
                label=f"{name} {acc.upper()}",
                ls="-" if name == "balls" else "--",
            )
        for acc in ("bsp", "kd", "none"):
            ax2.plot(
                xs,
                [p["accels"][acc]["execute"] for p in pts],
                marker=marks[name],
                color=colors[acc],
                ls="-" if name == "balls" else "--",
                label=f"{name} {'no tree' if acc == 'none' else acc.upper()}",
            )
            ext = [p for p in pts if acc == "none" and p["accels"]["none"].get("extrapolated")]
            if ext:
                ax2.scatter(
                    [p["primitives"] for p in ext],
                    [p["accels"]["none"]["execute"] for p in ext],
                    s=80,
                    facecolors="none",
                    edgecolors="k",
                    zorder=3,
                )
    for ax, title in ((ax1, "build time"), (ax2, f"render time, {data['args']['size']}^2 px")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("primitives")
        ax.set_ylabel("seconds")
        ax.set_title(title)
        ax.legend(fontsize=7)
    ax2.text(
        0.02,
        0.02,
        "circled: no tree, extrapolated from a subsample",
        transform=ax2.transAxes,
        fontsize=7,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    args = parse(argv)
    if args.cache_dir:
        common.enable_persistent_cache(args.cache_dir)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    data = dict(machine=common.machine_info(), args=vars(args), points=[])
    for name, sfs in (("balls", args.balls), ("tree", args.tree)):
        for sf in sfs:
            data["points"].append(run_point(name, sf, args, log))
    data["wall_seconds"] = time.perf_counter() - t0
    md = markdown(data)
    common.write_outputs(args.out, "scaling", md, data)
    plot(data, os.path.join(args.out, "scaling.png"))
    print(md)
    return data


if __name__ == "__main__":
    main()
