"""Shared pieces of the benchmarks: machine facts, the paper's figures, timed renders,
brute force on a pixel subsample, the persistent-cache compile probe, output helpers.

Timing rules used everywhere:

* ``compile`` is the render's own ``timings["compile"]`` (jit lowering + XLA compilation), kept
  apart from ``execute`` (tracing and shading). The render caches its compiled function per
  (shapes, settings) inside the process, so only the first render of a shape compiles.
* steady-state render time = the median of ``repeats`` further renders' ``timings["execute"]``
  (after the compiling one); ``first_execute`` is the compiling render's own execute time.
* "no tree" (brute force) renders a smaller image of the same camera: ``camera_basis`` keeps the
  field of view for any image size, so the pixels of a w x h image are a uniform subsample of
  the directions of the W x H one. Its execute time is scaled by (W*H)/(w*h).

A benchmark measures; it never passes or fails on a time.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

# Compile figures are cold unless a benchmark chooses a cache folder (--cache-dir, the compile
# probe): jaxrt's default persistent cache would otherwise make them depend on earlier runs.
os.environ.setdefault("JAXRT_CACHE_DIR", "")

# The paper's Table 2 (seconds). Hardware not stated, circa 2008-2010.
PAPER_TABLE2 = {
    "ships": dict(
        build_bsp=0.01,
        build_kd=0.01,
        render_bsp=4.58,
        render_kd=3.85,
        total_bsp=4.59,
        total_kd=3.86,
        none=120.35,
    ),
    "tree": dict(
        build_bsp=0.97,
        build_kd=2.22,
        render_bsp=1.32,
        render_kd=0.82,
        total_bsp=2.29,
        total_kd=3.04,
        none=13 * 3600 + 46 * 60,
    ),
    "balls": dict(
        build_bsp=0.70,
        build_kd=4.58,
        render_bsp=94.42,
        render_kd=12.13,
        total_bsp=95.12,
        total_kd=16.71,
        none=19 * 3600 + 52 * 60,
    ),
}
PAPER_NONE_TEXT = {"ships": "120.35 s", "tree": "13 h 46 min", "balls": "19 h 52 min"}


def git_commit() -> dict:
    """The jaxrt checkout's commit, and whether its working tree had changes (``dirty``)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*args):
        out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=30)
        return out.stdout.strip() if out.returncode == 0 else None

    try:
        commit = git("rev-parse", "HEAD")
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        commit = status = None
    return dict(commit=commit, dirty=bool(status) if status is not None else None)


def machine_info() -> dict:
    """Provenance of a measurement: CPU model, cores available to this process, versions, the
    git commit measured, date (UTC), load."""
    import jax

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    import jaxrt

    return dict(
        cpu=model,
        cores=cores,
        jax=jax.__version__,
        jaxrt=jaxrt.__version__,
        jax_devices=len(jax.devices()),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        load_average_at_start=load,
        **git_commit(),
    )


def header_lines(info: dict) -> list[str]:
    load = info.get("load_average_at_start")
    load_txt = ", ".join(f"{x:.2f}" for x in load) if load else "n/a"
    return [
        f"Machine: {info['cpu']}, {info['cores']} cores available "
        f"({info['jax_devices']} JAX CPU devices), jax {info['jax']}, jaxrt {info['jaxrt']}, "
        f"Python {info['python']}, {info['date']}, commit {info.get('commit') or 'unknown'}"
        f"{' (with uncommitted changes)' if info.get('dirty') else ''}.",
        f"Load average at start: {load_txt}. Other work shares this CPU, so timings are noisy "
        "(expect +-20 % or worse).",
    ]


def enable_persistent_cache(path: str) -> None:
    """Keep compiled programs in ``path`` (``jaxrt.compile_cache``; must run before any
    compile). Without it a benchmark compiles cold: see ``JAXRT_CACHE_DIR`` below."""
    import jax

    import jaxrt

    jaxrt.compile_cache(path)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def get_scene(name: str, size_factor=None):
    import jaxrt

    return jaxrt.scenes.get(name, size_factor=size_factor)


def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def ray_summary(result) -> dict:
    """Per ray kind: rays cast and mean traversal counters per ray (totals / rays)."""
    out = {}
    for kind, st in result.stats.kinds(per_light=False).items():
        totals = st.totals
        d = {"rays": totals.rays}
        for c, mean in totals.per_ray().items():
            d[f"total_{c}"] = getattr(totals, c)
            d[f"mean_{c}"] = mean
        out[kind] = d
    return out


def tree_summary(stats) -> dict:
    keys = (
        "kind",
        "nodes",
        "leaves",
        "empty_leaves",
        "depth",
        "references",
        "primitives",
        "sah_cost",
        "build_seconds",
        "references_per_primitive",
    )
    return {
        k: (
            getattr(stats, k)
            if not isinstance(getattr(stats, k), float)
            else float(getattr(stats, k))
        )
        for k in keys
        if hasattr(stats, k)
    }


def timed_render(
    scene,
    accel,
    width,
    height,
    *,
    repeats=3,
    max_seconds=None,
    max_depth=3,
    shadows=True,
    chunk_tiles=16384,
) -> dict:
    """One compiling render, then up to ``repeats`` timed renders (steady state), all without
    statistics (the default), then one render with ``stats=True`` for the per-kind figures
    (its compile and execute recorded apart as ``stats_compile``/``stats_execute``). Brute
    force counts its statistics outside its loop at no cost, so its timed renders count them
    and no extra render is made.

    ``max_seconds``: cap on the time spent on the extra renders: the number of repeats is cut
    to ``max(1, floor(max_seconds / first_execute))`` (recorded as ``repeats``), so very slow
    cases are not repeated three times. ``repeats=0`` uses the compiling render's own execute.
    """
    import jaxrt

    kw = dict(
        width=width,
        height=height,
        max_depth=max_depth,
        shadows=shadows,
        chunk_tiles=chunk_tiles,
        progress=False,
    )
    brute = accel == "none" or getattr(accel, "kind", None) == "none"
    if brute:
        kw["stats"] = True
    first = jaxrt.render(scene, accel=accel, **kw)
    t = first.timings
    n = repeats
    if max_seconds is not None and n > 1 and t["execute"] > 0:
        n = max(1, min(n, int(max_seconds // t["execute"])))
    executes, last = [], first
    for _ in range(n):
        last = jaxrt.render(scene, accel=accel, **kw)
        executes.append(last.timings["execute"])
    execute = median(executes) if executes else t["execute"]
    rays = last.rays
    # The statistics come from one more render that counts them (the timed ones do not: a
    # default render leaves the counters out of its compiled loop).
    counted = last if brute else jaxrt.render(scene, accel=accel, stats=True, **kw)
    return dict(
        width=width,
        height=height,
        compile=t["compile"],
        first_execute=t["execute"],
        executes=executes,
        repeats=n,
        execute=execute,
        rays=rays,
        mrays_per_s=rays / execute / 1e6 if execute > 0 else None,
        per_kind=ray_summary(counted),
        stats_compile=None if brute else counted.timings["compile"],
        stats_execute=None if brute else counted.timings["execute"],
        tree=tree_summary(last.tree_stats),
        build_in_render=t["build"],
    )


def subsample_size(width: int, height: int, fraction: float) -> tuple[int, int]:
    """An image of the same aspect with about ``fraction`` of the pixels (at least 8 x 8)."""
    s = math.sqrt(fraction)
    return max(8, min(width, round(width * s))), max(8, min(height, round(height * s)))


def brute_force(scene, width, height, fraction, *, max_depth=3, shadows=True, repeats=1) -> dict:
    """Brute force (accel="none") on a uniform pixel subsample, extrapolated to W x H."""
    w, h = subsample_size(width, height, fraction)
    r = timed_render(scene, "none", w, h, repeats=repeats, max_depth=max_depth, shadows=shadows)
    scale = (width * height) / (w * h)
    r.update(
        sub_width=w,
        sub_height=h,
        fraction=1.0 / scale,
        scale=scale,
        sub_execute=r["execute"],
        execute=r["execute"] * scale,
        sub_rays=r["rays"],
        rays_extrapolated=int(round(r["rays"] * scale)),
    )
    r["width"], r["height"] = width, height
    return r


def build_times(scene, accel, repeats) -> tuple[list[float], object]:
    """``jaxrt.build`` repeated; returns the build seconds and the last tree."""
    import jaxrt

    times, tree = [], None
    for _ in range(max(1, repeats)):
        tree = jaxrt.build(scene, accel)
        times.append(float(tree.stats.build_seconds))
    return times, tree


# ---- persistent-cache compile probe ---------------------------------------------------------


def _probe(name, size_factor, width, height, accels, max_depth, shadows, cache_dir) -> dict:
    """In a fresh process: build, then time the render's compile alone
    (``jaxrt.prepare_render(...).compile()``, the interval of ``timings["compile"]``)."""
    enable_persistent_cache(cache_dir)
    import jaxrt

    scene = get_scene(name, size_factor)
    out = {}
    for accel in accels:
        tree = jaxrt.build(scene, accel)
        job = jaxrt.prepare_render(
            scene,
            accel=tree,
            width=width,
            height=height,
            max_depth=max_depth,
            shadows=shadows,
            progress=False,
        )
        out[accel] = dict(compile=job.compile(), method="prepare_render().compile()")
    return out


def compile_probe(
    name, size_factor, width, height, accels, *, max_depth=3, shadows=True, timeout=900
) -> dict:
    """Cold and warm persistent-cache compile times, each in a fresh subprocess.

    Runs the probe twice with the same empty ``jax_compilation_cache_dir`` (a temp dir): the
    first run compiles cold and fills the cache, the second finds it (warm; lowering still
    runs, XLA compilation is read back from disk).
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="jaxrt-cc-") as cache:
        runs = []
        for _ in range(2):
            cmd = [
                sys.executable,
                "-m",
                "benchmarks.common",
                "probe",
                name,
                "none" if size_factor is None else str(size_factor),
                str(width),
                str(height),
                ",".join(accels),
                str(max_depth),
                str(int(bool(shadows))),
                cache,
            ]
            t0 = time.perf_counter()
            p = subprocess.run(
                cmd,
                capture_output=True,
                text=True,
                timeout=timeout,
                cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
            )
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                return dict(error=p.stderr[-2000:])
            line = [ln for ln in p.stdout.splitlines() if ln.startswith("{")][-1]
            runs.append((json.loads(line), wall))
    (cold, cold_wall), (warm, warm_wall) = runs
    return {
        a: dict(
            cold_subprocess=cold[a]["compile"],
            warm_cache=warm[a]["compile"],
            method=warm[a]["method"],
        )
        for a in accels
    } | dict(process_wall_cold=cold_wall, process_wall_warm=warm_wall)


# ---- output helpers -------------------------------------------------------------------------

GIB = 1024**3


def fmt_s(x, digits=2) -> str:
    """Seconds as text: '4.58', '2 min 03 s', '13 h 46 min'."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if x >= 3600:
        h = int(x // 3600)
        return f"{h} h {int(round((x - 3600 * h) / 60)):02d} min"
    if x >= 120:
        m = int(x // 60)
        return f"{m} min {int(round(x - 60 * m)):02d} s"
    if x < 0.01 and x > 0:
        return f"{x:.4f}"
    return f"{x:.{digits}f}"


def fmt_ratio(a, b) -> str:
    if a is None or b is None or b == 0:
        return "—"
    r = a / b
    return f"{r:.3g}x"


def md_table(header: list[str], rows: list[list], align=None) -> str:
    align = align or ["---"] + ["---:"] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_outputs(out_dir, stem, markdown: str, data: dict) -> None:
    """Write ``stem.md`` and ``stem.json``; the JSON always carries ``machine`` (provenance:
    :func:`machine_info`)."""
    data = data if "machine" in data else {"machine": machine_info(), **data}
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{stem}.md"), "w") as f:
        f.write(markdown + "\n")
    with open(os.path.join(out_dir, f"{stem}.json"), "w") as f:
        json.dump(data, f, indent=1, default=_json_default)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    if len(sys.argv) == 10 and sys.argv[1] == "probe":
        _, _, nm, sf, w, h, acc, depth, sh, cache = sys.argv
        res = _probe(
            nm,
            None if sf == "none" else int(sf),
            int(w),
            int(h),
            acc.split(","),
            int(depth),
            bool(int(sh)),
            cache,
        )
        print(json.dumps(res))
    else:
        sys.exit("usage: python -m benchmarks.common probe NAME SF W H ACCELS DEPTH SHADOWS CACHE")


def src_commit(src: str) -> str | None:
    """The commit of the checkout that holds ``src`` (the one measured), '+' if modified."""

    def git(*args):
        p = subprocess.run(["git", *args], cwd=src, capture_output=True, text=True, timeout=30)
        return p.stdout.strip() if p.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", ".")
    return None if commit is None else commit + ("+" if dirty else "")


def make_rays(scene, tree, size: int, kind: str, light: int):
    """(origins, directions, intersect keywords) of ``kind`` ("camera": every pixel in row
    order, or "shadow": from ``tree``'s camera hits, pushed 1e-2 towards the camera, to light
    ``light``, any hit, just short of it)."""
    import numpy as np

    import jaxrt

    from .embree import primary_rays

    o, d, pix = primary_rays(scene, size, size)
    order = np.argsort(pix, kind="stable")
    o, d = o[order], d[order]
    if kind == "camera":
        return o, d, {}
    h = jaxrt.intersect(tree, o, d)
    hit = h.prim >= 0
    p = o[hit].astype(np.float64) + h.t[hit, None] * d[hit].astype(np.float64)
    back = o[hit] - p
    back /= np.linalg.norm(back, axis=1, keepdims=True)
    q = p + 1e-2 * back
    target = np.asarray(scene.light_position, np.float64).T[light]
    kw = dict(any_hit=True, t_max=1.0 - 1e-4)
    return q.astype(np.float32), (target[None] - q).astype(np.float32), kw
