"""Build time, render time and peak memory against primitive count: balls at size factors 2..7
and tree at size factors 5, 7, 9, 11, for BSP, KD and brute force.

Usage::

    python -m benchmarks.scaling [--quick] [--out DIR] [--size 256] [--repeats 1]
        [--balls 2 3 4 5 6 7] [--tree 5 7 9 11] [--none-budget PAIRS] [--cache-dir DIR]

* Every (scene, size factor, accel) point runs in a fresh process (``python -m
  benchmarks.scaling --point NAME SF ACCEL --point-out FILE ...``), so that its peak resident
  set size (``getrusage(RUSAGE_SELF).ru_maxrss`` at its end: scene, build, all its renders and
  the JAX runtime) is its own; a point that fails (a memory refusal, a kill) is recorded with
  its error and the sweep goes on.
* Images are ``--size`` x ``--size`` (default 256x256, smaller than the paper's 1024 so that the
  sweep stays short), 3 reflection levels, shadow rays.
* build: one ``jaxrt.build`` per point (its ``build_seconds``); render: median of ``--repeats``
  renders' ``timings["execute"]`` after the compiling render (``--repeats 0``: the compiling
  render's own execute); compile listed apart.
* brute force: the full image when (primitives x pixels) is at most ``--none-budget``
  (default 4e8 ray-primitive pairs per primary ray pass), else a smaller image of the same
  camera holding about budget/primitives pixels (a uniform subsample of the directions), its
  execute time scaled by the pixel ratio (marked "extrap."). Its peak memory is that of the
  subsample's process, not extrapolated (brute force holds no per-pixel state beyond the
  image's, so the full image would add the render's per-pixel buffers only).

Outputs: DIR/scaling.md, DIR/scaling.json, DIR/scaling.png (log-log: build time, render time,
peak memory). Default DIR: bench_out.

Three more measurements, each instead of the sweep (``--quick``: balls at size factor 1, 32x32):

* ``--big scene [--scene balls] [--size-factor 7] [--accel kd] [--steps render] [--size 1024]``:
  one big scene in this process, step by step (generate, build, render at ``--size``, no
  statistics), with after each step its seconds, this process's peak and current resident set
  size and what ``jaxrt._memory`` estimated for it (the figures behind those estimates). Run it
  in a fresh process: a peak means something only there. DIR/big-scene.{md,json}.
* ``--big frame [--scene balls] [--size 4096]``: a big frame's memory, each way in a fresh
  process: written to an EXR as it renders (``PreparedRender.run(output=...)``) or kept whole
  and then written; resident memory sampled every 50 ms from /proc, the two files compared
  pixel for pixel. DIR/big-frame.{md,json}.
* ``--scale-out [--scenes tree,balls] [--runs 2] [--rounds 1] [--size 1024]``: the speed-up
  from one device to two and from one process to two (a ``jax.distributed`` job on 127.0.0.1),
  each configuration in fresh processes (1 device pinned to 1 core; 1 device on 2 cores; 2
  devices; 2 processes of 1 device and 1 core), alternating within each round.
  DIR/scale-out.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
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
        help="enable JAX's persistent compilation cache (in every point's process)",
    )
    ap.add_argument(
        "--point",
        nargs=3,
        metavar=("NAME", "SF", "ACCEL"),
        default=None,
        help="internal: measure one point in this process, write JSON to --point-out",
    )
    ap.add_argument("--point-out", default=None)
    ap.add_argument(
        "--big", choices=("scene", "frame"), default=None, help="one big scene or frame"
    )
    ap.add_argument("--scale-out", action="store_true", help="1 -> 2 devices, 1 -> 2 processes")
    ap.add_argument("--scene", default="balls", help="--big: the scene")
    ap.add_argument("--scenes", default="tree,balls", help="--scale-out: the scenes")
    ap.add_argument("--size-factor", type=int, default=None, help="--big: SPD size factor")
    ap.add_argument("--accel", default="kd", choices=("kd", "bsp", "none"), help="--big scene")
    ap.add_argument("--steps", default="render", choices=("scene", "build", "render"))
    ap.add_argument("--runs", type=int, default=2, help="--scale-out: renders per process")
    ap.add_argument("--rounds", type=int, default=1, help="--scale-out: rounds")
    args = ap.parse_args(argv)
    q = args.quick
    if args.big or args.scale_out:
        default = 4096 if args.big == "frame" else 1024
        args.size = args.size or (32 if q else default)
        if args.size_factor is None and args.scene != "ships":
            args.size_factor = 1 if q else (7 if args.big == "scene" else None)
        if q:
            args.scenes, args.runs, args.rounds = "balls", 1, 1
        return args
    args.size = args.size or (32 if q else 256)
    args.repeats = args.repeats if args.repeats is not None else (0 if q else 1)
    if args.balls is None:
        args.balls = [1, 2] if q else [2, 3, 4, 5, 6, 7]
    if args.tree is None:
        args.tree = [] if q else [5, 7, 9, 11]
    return args


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ACCELS = ("bsp", "kd", "none")


def measure(name, sf, accel, args) -> dict:
    """One point, in this process: generate the scene, build ``accel`` and render; the record
    carries ``peak_rss`` (bytes, this process's peak so far) and ``scene_peak_rss`` (after the
    scene's generation)."""
    t0 = time.perf_counter()
    scene = common.get_scene(name, sf)
    scene_seconds = time.perf_counter() - t0
    scene_rss = _peak_rss()
    W = H = args.size
    n = scene.num_primitives
    if accel != "none":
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
    else:
        fraction = min(1.0, args.none_budget / max(1, n * W * H))
        if fraction >= 1.0:
            r = common.timed_render(
                scene, "none", W, H, repeats=min(args.repeats, 1), max_depth=args.max_depth
            )
            r.update(
                extrapolated=False,
                fraction=1.0,
                sub_width=W,
                sub_height=H,
                sub_execute=r["execute"],
            )
        else:
            r = common.brute_force(scene, W, H, fraction, max_depth=args.max_depth, repeats=0)
            r["extrapolated"] = r["fraction"] < 1.0
        r["build"] = 0.0
    r.update(
        primitives=n,
        triangles=scene.num_triangles,
        spheres=scene.num_spheres,
        scene_seconds=scene_seconds,
        scene_peak_rss=scene_rss,
        peak_rss=_peak_rss(),
    )
    return r


def _peak_rss() -> int:
    """This process's peak resident set size in bytes (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _point_argv(name, sf, accel, args, out) -> list[str]:
    argv = [sys.executable, "-m", "benchmarks.scaling", "--point", name, str(sf), accel]
    argv += ["--point-out", out, "--size", str(args.size), "--repeats", str(args.repeats)]
    argv += ["--none-budget", repr(args.none_budget), "--max-depth", str(args.max_depth)]
    argv += ["--max-render-seconds", repr(args.max_render_seconds)]
    if args.cache_dir:
        argv += ["--cache-dir", args.cache_dir]
    return argv


def run_in_child(name, sf, accel, args) -> dict:
    """:func:`measure` in a fresh process; a failure is returned as ``{"error": ...}``."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "point.json")
        t0 = time.perf_counter()
        p = subprocess.run(
            _point_argv(name, sf, accel, args, out), cwd=ROOT, capture_output=True, text=True
        )
        wall = time.perf_counter() - t0
        if os.path.exists(out):
            with open(out) as f:
                r = json.load(f)
        else:
            tail = (p.stderr or "").strip().splitlines()[-3:]
            r = {"error": f"exit status {p.returncode}: " + " / ".join(tail)}
    r["process_seconds"] = wall
    return r


def point_main(args) -> int:
    """``--point``: measure one point and write it as JSON (an error as ``{"error": ...}``)."""
    import jaxrt

    name, sf, accel = args.point
    if args.cache_dir:
        common.enable_persistent_cache(args.cache_dir)
    try:
        r = measure(name, int(sf), accel, args)
        status = 0
    except jaxrt.errors.JaxrtError as exc:
        r, status = {"error": str(exc), "peak_rss": _peak_rss()}, 3
    with open(args.point_out, "w") as f:
        json.dump(r, f, default=common._json_default)
    return status


def run_point(name, sf, args, log) -> dict:
    rec = dict(scene=name, size_factor=sf, width=args.size, height=args.size, accels={})
    for accel in ACCELS:
        r = run_in_child(name, sf, accel, args)
        rec["accels"][accel] = r
        if "error" in r:
            log(f"  {name} SF{sf} {accel}: failed: {r['error']}")
            continue
        for k in ("primitives", "triangles", "spheres"):
            rec[k] = r[k]
        mem = r["peak_rss"] / common.GIB
        if accel == "none":
            log(
                f"  {name} SF{sf} none: {r['sub_width']}x{r['sub_height']}, execute "
                f"{r['sub_execute']:.3f} s -> {fmt_s(r['execute'])}, peak RSS {mem:.2f} GiB"
            )
        else:
            log(
                f"  {name} SF{sf} ({r['primitives']} prims) {accel}: build {r['build']:.3f} s, "
                f"compile {r['compile']:.1f} s, execute {r['execute']:.3f} s, "
                f"peak RSS {mem:.2f} GiB"
            )
    return rec


def _get(p, accel, key, digits=3):
    r = p["accels"][accel]
    return "failed" if "error" in r else fmt_s(r[key], digits)


def _gib(p, accel):
    r = p["accels"][accel]
    return "failed" if "error" in r else f"{r['peak_rss'] / common.GIB:.2f}"


def markdown(data) -> str:
    a = data["args"]
    out = ["# Build time, render time and peak memory against primitive count", ""]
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
        "pixel ratio (extrap.). Peak RSS: each point's own fresh process (scene, build, its "
        "renders, the JAX runtime), in GiB; for no tree, that of the rendered (subsample) image."
    )
    if "wall_seconds" in data:
        out.append(f"Sweep wall time: {data['wall_seconds']:.0f} s.")
    out.append("")
    rows = []
    for p in data["points"]:
        A = p["accels"]
        nr = A["none"]
        if "error" in nr:
            none_txt = "failed"
        else:
            none_txt = fmt_s(nr["execute"]) + (
                f" (extrap. from {nr['sub_width']}x{nr['sub_height']})"
                if nr.get("extrapolated")
                else ""
            )
        rows.append(
            [
                p["scene"],
                p["size_factor"],
                p.get("primitives", "?"),
                _get(p, "bsp", "build"),
                _get(p, "kd", "build"),
                _get(p, "bsp", "execute"),
                _get(p, "kd", "execute"),
                none_txt,
                _get(p, "bsp", "compile", 1),
                _get(p, "kd", "compile", 1),
                _gib(p, "bsp"),
                _gib(p, "kd"),
                _gib(p, "none"),
                A["kd"].get("rays", "—"),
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
                "peak RSS BSP GiB",
                "peak RSS KD GiB",
                "peak RSS no tree GiB",
                "rays",
            ],
            rows,
            ["---"] + ["---:"] * 13,
        )
    )
    errors = [
        f"* {p['scene']} SF{p['size_factor']} {acc}: {r['error']}"
        for p in data["points"]
        for acc, r in p["accels"].items()
        if "error" in r
    ]
    if errors:
        out += ["", "Failed points:", ""] + errors
    out += ["", "## Trees", ""]
    rows = []
    for p in data["points"]:
        for acc in ("bsp", "kd"):
            r = p["accels"][acc]
            if "error" in r:
                continue
            t, pk = r["tree"], r["per_kind"]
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


#: The plot's panels: (title, the value of a point's accel record, the accels drawn, y label).
PANELS = (
    ("build time", lambda r: max(r["build"], 1e-5), ("bsp", "kd"), "seconds"),
    ("render time, {size}^2 px", lambda r: r["execute"], ACCELS, "seconds"),
    ("peak memory (RSS)", lambda r: r["peak_rss"] / common.GIB, ACCELS, "GiB"),
)


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(14, 4.5))
    colors = {"bsp": "tab:blue", "kd": "tab:orange", "none": "tab:gray"}
    marks = {"balls": "o", "tree": "s"}
    for name in sorted({p["scene"] for p in data["points"]}):
        pts = [p for p in data["points"] if p["scene"] == name and "primitives" in p]
        pts.sort(key=lambda p: p["primitives"])
        for ax, (_, value, accels, _) in zip(axes, PANELS, strict=True):
            for acc in accels:
                ok = [p for p in pts if "error" not in p["accels"][acc]]
                ax.plot(
                    [p["primitives"] for p in ok],
                    [value(p["accels"][acc]) for p in ok],
                    marker=marks.get(name, "^"),
                    color=colors[acc],
                    ls="-" if name == "balls" else "--",
                    label=f"{name} {'no tree' if acc == 'none' else acc.upper()}",
                )
                ext = [p for p in ok if acc == "none" and p["accels"]["none"].get("extrapolated")]
                if ext:
                    ax.scatter(
                        [p["primitives"] for p in ext],
                        [value(p["accels"]["none"]) for p in ext],
                        s=80,
                        facecolors="none",
                        edgecolors="k",
                        zorder=3,
                    )
    for ax, (title, _, _, unit) in zip(axes, PANELS, strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("primitives")
        ax.set_ylabel(unit)
        ax.set_title(title.format(size=data["args"]["size"]))
        ax.legend(fontsize=7)
    axes[1].text(
        0.02,
        0.02,
        "circled: no tree, extrapolated from a subsample",
        transform=axes[1].transAxes,
        fontsize=7,
    )
    axes[2].text(
        0.02,
        0.02,
        "circled: no tree, the subsample render's memory",
        transform=axes[2].transAxes,
        fontsize=7,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _current_rss() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def big_scene(args) -> dict:
    """``--big scene``: generate, build and render one big scene in this process."""
    import dataclasses

    import numpy as np

    import jaxrt
    from jaxrt import _memory

    gib = common.GIB
    rec = dict(machine=common.machine_info(), args=_record(args), steps={})
    rows = []

    def step(name, seconds, estimate=None, **extra):
        cur, peak = _current_rss(), _peak_rss()
        rec["steps"][name] = dict(
            seconds=seconds, peak_rss=peak, current_rss=cur, estimate=estimate, **extra
        )
        rows.append(
            [name, f"{seconds:.2f}", f"{peak / gib:.2f}", f"{cur / gib:.2f}" if cur else ""]
            + [f"{estimate / gib:.2f}" if estimate else ""]
        )
        print(f"{name}: {seconds:.2f} s, peak RSS {peak / gib:.2f} GiB", file=sys.stderr)

    t = time.perf_counter()
    scene = jaxrt.scenes.get(args.scene, size_factor=args.size_factor)
    n = scene.num_primitives
    est = _memory.sphereflake_bytes(scene.num_spheres) if args.scene == "balls" else None
    step("scene", time.perf_counter() - t, est, primitives=n)
    if args.steps != "scene":
        scene_bytes = sum(
            a.nbytes
            for a in (getattr(scene, f.name) for f in dataclasses.fields(scene))
            if isinstance(a, np.ndarray)
        )
        t = time.perf_counter()
        tree = jaxrt.build(scene, args.accel)
        step(
            "build",
            time.perf_counter() - t,
            _memory.build_bytes(args.accel, n, scene_bytes),
            build_seconds=float(tree.stats.build_seconds),
            scene_bytes=scene_bytes,
            tree=common.tree_summary(tree.stats),
        )
    if args.steps == "render":
        t = time.perf_counter()
        r = jaxrt.render(scene, accel=tree, width=args.size, height=args.size, progress=False)
        step("render", time.perf_counter() - t, timings=r.timings, rays=r.rays)
    md = "\n".join(
        [
            f"# One big scene: {args.scene} at size factor {args.size_factor}, "
            f"{args.accel.upper()}, {args.size}x{args.size}",
            "",
            *common.header_lines(rec["machine"]),
            "",
            f"{n:,} primitives.",
            "",
            md_table(["step", "seconds", "peak RSS GiB", "current GiB", "estimate GiB"], rows),
            "",
        ]
    )
    common.write_outputs(args.out, "big-scene", md, rec)
    print(md)
    return rec


_BIG_FRAME = """
import json, os, sys, threading, time, jaxrt
mode, name, sf, size, path = sys.argv[1:6]
sf, size = int(sf), int(size)
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
peak, done = [0], []
def watch():
    while not done:
        peak[0] = max(peak[0], rss()); time.sleep(0.05)
scene = jaxrt.scenes.get(name, size_factor=None if sf < 0 else sf)
job = jaxrt.prepare_render(scene, accel="kd", width=size, height=size, progress=False)
job.compile()
before = rss()
threading.Thread(target=watch, daemon=True).start()
if mode == "stream":
    r = job.run(output=path)
else:
    r = job.run()
    jaxrt.write_image(path, r.image)
done.append(1)
print(json.dumps(dict(timings=r.timings, rays=r.rays, rss_before=before, rss_peak=peak[0])))
"""


def _sf_arg(args) -> str:
    return str(-1 if args.size_factor is None else args.size_factor)


def big_frame(args) -> dict:
    """``--big frame``: one frame streamed to an EXR and one kept whole, a process each."""
    import tempfile

    import numpy as np

    import jaxrt

    info = common.machine_info()
    got, files = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("stream", "frame"):
            files[mode] = os.path.join(tmp, f"{mode}.exr")
            argv = [sys.executable, "-c", _BIG_FRAME, mode, args.scene, _sf_arg(args)]
            p = subprocess.run(
                [*argv, str(args.size), files[mode]], capture_output=True, text=True, timeout=7200
            )
            if p.returncode != 0:
                raise RuntimeError(f"{mode} failed:\n{p.stderr[-3000:]}")
            got[mode] = json.loads(p.stdout.strip().splitlines()[-1])
            print(mode, got[mode], file=sys.stderr, flush=True)
        same = bool(
            np.array_equal(jaxrt.read_image(files["stream"]), jaxrt.read_image(files["frame"]))
        )
    gib = common.GIB
    rows = [
        [mode, f"{g['rss_before'] / gib:.2f}", f"{g['rss_peak'] / gib:.2f}"]
        + [f"{(g['rss_peak'] - g['rss_before']) / gib:.2f}", f"{g['timings']['compile']:.2f}"]
        + [f"{g['timings']['execute']:.1f}"]
        for mode, g in got.items()
    ]
    head = ["way", "RSS before render GiB", "peak GiB", "render adds GiB", "compile s"]
    md = "\n".join(
        [
            f"# A big frame's memory: {args.scene} {args.size}x{args.size}, KD",
            "",
            *common.header_lines(info),
            "",
            f"{got['stream']['rays']:,} rays. The two files are the same picture, bit for bit: "
            f"{same}.",
            "",
            md_table([*head, "execute s"], rows),
            "",
        ]
    )
    data = dict(machine=info, args=_record(args), results=got, same=same)
    common.write_outputs(args.out, "big-frame", md, data)
    print(md)
    return data


_SCALE_OUT_FRAME = """
import json, sys, jaxrt
from jaxrt import processes
name, sf, runs, size, address, n, i = sys.argv[1:8]
if int(n) > 1:
    processes.initialize(address, int(n), int(i))
scene = jaxrt.scenes.get(name, size_factor=None if int(sf) < 0 else int(sf))
acc = jaxrt.build(scene, "kd")
job = jaxrt.prepare_render(scene, accel=acc, width=int(size), height=int(size), progress=False)
c = job.compile()
runs = [job.run().timings["execute"] for _ in range(int(runs))]
if processes.index() == 0:
    print(json.dumps(dict(build=acc.stats.build_seconds, compile=c, execute=runs)))
"""

SCALE_OUT_CONFIGS = {
    "1 device, 1 core": dict(devices=1, processes=1, pinned=True),
    "1 device, 2 cores": dict(devices=1, processes=1, pinned=False),
    "2 devices": dict(devices=2, processes=1, pinned=False),
    "2 processes": dict(devices=1, processes=2, pinned=True),
}


def _scale_out_run(config: dict, scene: str, args) -> dict:
    from jaxrt.processes import free_port

    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "JAXRT_"))}
    env.update(
        JAXRT_CACHE_DIR="", TF_CPP_MIN_LOG_LEVEL="2", JAXRT_CPU_DEVICES=str(config["devices"])
    )
    n = config["processes"]
    cores = sorted(os.sched_getaffinity(0))
    address = f"127.0.0.1:{free_port()}"
    sf = _sf_arg(args) if scene != "ships" else "-1"
    procs = []
    for i in range(n):
        mine = (cores[i % len(cores)],) if config["pinned"] else tuple(cores)
        argv = [sys.executable, "-c", _SCALE_OUT_FRAME, scene, sf, str(args.runs), str(args.size)]
        procs.append(
            subprocess.Popen(
                [*argv, address, str(n), str(i)],
                cwd=ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                preexec_fn=lambda m=mine: os.sched_setaffinity(0, m),
            )
        )
    outs = [p.communicate(timeout=3600) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        if p.returncode != 0:
            raise RuntimeError(f"{scene} {config} failed:\n{err[-3000:]}")
    return json.loads([ln for ln in outs[0][0].splitlines() if ln.startswith("{")][-1])


def scale_out(args) -> dict:
    """``--scale-out``: each configuration of :data:`SCALE_OUT_CONFIGS` in fresh processes."""
    scenes = args.scenes.split(",")
    got = {s: {c: [] for c in SCALE_OUT_CONFIGS} for s in scenes}
    info = common.machine_info()
    for r in range(args.rounds):
        for s in scenes:
            order = list(SCALE_OUT_CONFIGS) if r % 2 == 0 else list(reversed(SCALE_OUT_CONFIGS))
            for name in order:
                res = _scale_out_run(SCALE_OUT_CONFIGS[name], s, args)
                got[s][name].append(res)
                print(f"{s} {name}: {res}", file=sys.stderr, flush=True)
    rows = []
    for s in scenes:
        base = common.median([x for res in got[s]["1 device, 1 core"] for x in res["execute"]])
        for name in SCALE_OUT_CONFIGS:
            ex = common.median([x for res in got[s][name] for x in res["execute"]])
            comp = common.median([res["compile"] for res in got[s][name]])
            rows.append([s, name, f"{ex:.2f}", f"{base / ex:.2f}x", f"{comp:.2f}"])
    md = "\n".join(
        [
            f"# Scale-out: 1 -> 2 devices, 1 -> 2 processes ({args.size}x{args.size}, KD)",
            "",
            *common.header_lines(info),
            "",
            f"Median of {args.runs} renders x {args.rounds} rounds per configuration "
            "(execute; compile apart: for 2 processes it includes waiting for the slower "
            "process's compile).",
            "",
            md_table(["scene", "configuration", "execute s", "speed-up", "compile s"], rows),
            "",
        ]
    )
    data = dict(machine=info, args=_record(args), results=got)
    common.write_outputs(args.out, "scale-out", md, data)
    print(md)
    return data


def _record(args) -> dict:
    # The output folder is left out of the record (a path of the machine it ran on).
    return {k: v for k, v in vars(args).items() if k != "out"}


def main(argv=None) -> dict:
    args = parse(argv)
    if args.point:
        sys.exit(point_main(args))
    if args.big == "scene":
        return big_scene(args)
    if args.big == "frame":
        return big_frame(args)
    if args.scale_out:
        return scale_out(args)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    # The output folder is left out of the record (a path of the machine it ran on).
    record = {k: v for k, v in vars(args).items() if k != "out"}
    data = dict(machine=common.machine_info(), args=record, points=[])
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
