"""Where a traversal call's time goes, kernel by kernel (``python -m benchmarks.thunk_profile``).

XLA-CPU runs a compiled program as a sequence of *thunks* (one per fusion, gather, scatter,
copy, loop); ``jax.profiler`` records each one it runs. This traces one ``jaxrt.intersect``
call (after one that compiles) and sums the trace's events per thunk name: a per-ray loop
step is the thunks run once per step (the largest call count), a refill those run once per
refill. Read the names against the compiled program (``XLA_FLAGS=--xla_dump_to=DIR``, the
``*after_optimizations.txt`` file) to see what each fusion computes.

* Rays: the scene's camera rays in row order, or shadow rays from jaxrt's camera hits
  (pushed 1e-2 towards the camera) to one light, ``t_max`` just short of it, any hit.
* Times are the profiler's, for both devices together (each thunk's events from every
  device thread); the profiler itself slows the call (compare ``wall`` with ``traced``).

A benchmark measures; it never passes or fails on a time.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import numpy as np

from . import common
from .embree import primary_rays

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Kernels kept in the JSON (the largest first; the call-count sums cover all of them).
KEPT = 100

#: Events of the runtime and of Python, not of the compiled program's kernels.
_NOT_KERNELS = (
    "ThunkExecutor",
    "Threadpool",
    "$",
    "np.",
    "PjitFunction",
    "Common",
    "Wait for",
    "ArrayImpl",
)


def make_rays(scene, tree, size: int, kind: str, light: int):
    """(origins, directions, intersect keywords) of ``kind`` ("camera" or "shadow");
    ``tree``: the scene's accel (shadow rays start at its camera hits)."""
    import jaxrt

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


def kernel_times(trace_dir: str) -> list[dict]:
    """Per thunk name in the newest trace under ``trace_dir``: total ms, calls, us per call."""
    files = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")))
    with gzip.open(files[-1]) as f:
        events = json.load(f)["traceEvents"]
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(_NOT_KERNELS):
            total[e["name"]] += e["dur"]
            calls[e["name"]] += 1
    rows = [
        dict(name=k, ms=v / 1e3, calls=calls[k], us_per_call=v / calls[k])
        for k, v in total.items()
        if not k.startswith("while")  # a loop's event spans its body's
    ]
    return sorted(rows, key=lambda r: -r["ms"])


def measure(scene_name: str, size: int, kind: str, light: int, width: int) -> dict:
    import jax

    import jaxrt

    scene = jaxrt.scenes.get(scene_name)
    tree = jaxrt.build(scene, "kd")
    o, d, kw = make_rays(scene, tree, size, kind, light)
    jaxrt.intersect(tree, o, d, packet_width=width, **kw)  # compile
    t0 = time.perf_counter()
    jaxrt.intersect(tree, o, d, packet_width=width, **kw)
    wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        t0 = time.perf_counter()
        jaxrt.intersect(tree, o, d, packet_width=width, **kw)
        traced = time.perf_counter() - t0
        jax.profiler.stop_trace()
        rows = kernel_times(trace_dir)
    by_calls = collections.Counter()
    for r in rows:
        by_calls[r["calls"]] += r["ms"]
    return dict(
        scene=scene_name,
        size=size,
        rays=kind,
        light=light if kind == "shadow" else None,
        width=width,
        count=len(o),
        wall=wall,
        traced=traced,
        kernels=rows[:KEPT],
        ms_by_calls={str(k): v for k, v in sorted(by_calls.items(), key=lambda x: -x[1])},
    )


def markdown(res: dict, top: int) -> str:
    rays = res["rays"] + (f" to light {res['light']}" if res["rays"] == "shadow" else "")
    lines = [
        f"{res['scene']}, {res['size']}x{res['size']}, KD, {rays}, {res['count']:,} rays, "
        f"packet width {res['width']}: wall {res['wall']:.3f} s untraced, "
        f"{res['traced']:.3f} s traced.",
        "",
        common.md_table(
            ["kernel (thunk)", "ms", "calls", "us per call"],
            [
                [r["name"], f"{r['ms']:.2f}", r["calls"], f"{r['us_per_call']:.2f}"]
                for r in res["kernels"][:top]
            ],
        ),
        "",
        "Kernels by call count (the loop step's run most often, a refill's next): "
        + ", ".join(f"{k} calls {v:.1f} ms" for k, v in list(res["ms_by_calls"].items())[:6])
        + ".",
    ]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="tree")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--rays", choices=("camera", "shadow"), default="shadow")
    ap.add_argument("--light", type=int, default=0, help="shadow rays: which light")
    ap.add_argument("--width", type=int, default=1, help="packet width (1: rays one by one)")
    ap.add_argument("--top", type=int, default=40, help="kernels listed")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = ap.parse_args(argv)
    res = measure(args.scene, args.size, args.rays, args.light, args.width)
    md = "\n".join([*common.header_lines(common.machine_info()), "", markdown(res, args.top)])
    common.write_outputs(args.out, f"thunks-{args.scene}-{args.rays}", md, res)
    print(md)
    return res


if __name__ == "__main__":
    main()
