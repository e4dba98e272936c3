"""Time and peak memory of one big scene, step by step, in this fresh process: generate it,
build a tree, render it (the figures behind ``jaxrt._memory``'s estimates).

Usage::

    python -m benchmarks.big_scene [--scene balls] [--size-factor 7] [--accel kd]
        [--steps render] [--size 1024] [--out FILE.json]

``--steps``: ``scene`` (generate only), ``build`` (and build) or ``render`` (and render at
``--size`` x ``--size``, the default 1024, SPD's camera, 3 reflection levels, shadow rays, no
statistics). After each step it prints the seconds, this process's peak resident set size so far
(``getrusage(RUSAGE_SELF).ru_maxrss``) and its current one (``/proc/self/status``), and what
``jaxrt._memory`` estimated for it. Run one per process: a peak is only meaningful fresh.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

from . import common

GIB = common.GIB


def _peak() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _current() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="balls")
    ap.add_argument("--size-factor", type=int, default=7)
    ap.add_argument("--accel", default="kd", choices=("kd", "bsp", "none"))
    ap.add_argument("--steps", default="render", choices=("scene", "build", "render"))
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import dataclasses

    import numpy as np

    import jaxrt
    from jaxrt import _memory

    rec = dict(machine=common.machine_info(), args=vars(args), steps={})

    def step(name, seconds, estimate=None, **extra):
        cur = _current()
        rec["steps"][name] = dict(
            seconds=seconds, peak_rss=_peak(), current_rss=cur, estimate=estimate, **extra
        )
        est = f", estimated {estimate / GIB:.2f} GiB" if estimate else ""
        now = f", current {cur / GIB:.2f} GiB" if cur else ""
        print(f"{name}: {seconds:.2f} s, peak RSS {_peak() / GIB:.2f} GiB{now}{est}", flush=True)

    t = time.perf_counter()
    scene = jaxrt.scenes.get(args.scene, size_factor=args.size_factor)
    n = scene.num_primitives
    estimate = None
    if args.scene == "balls":
        estimate = _memory.sphereflake_bytes(scene.num_spheres)
    step("scene", time.perf_counter() - t, estimate, primitives=n)
    if args.steps == "scene":
        return _write(rec, args)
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
    if args.steps == "build":
        return _write(rec, args)
    t = time.perf_counter()
    r = jaxrt.render(scene, accel=tree, width=args.size, height=args.size, progress=False)
    step("render", time.perf_counter() - t, timings=r.timings, rays=r.rays)
    return _write(rec, args)


def _write(rec, args) -> dict:
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=1, default=common._json_default)
    return rec


if __name__ == "__main__":
    main()
