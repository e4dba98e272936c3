"""Where a frame's time goes, program by program (``python -m benchmarks.frame_profile``).

A render runs a chain of compiled programs per chunk: the camera rays (``primary``), the
traversals (``trace_primary``, ``trace_reflected``, ``trace_shadow``; ``outside_*`` where
the tree leaves a few primitives outside), and the shading programs (``hit``, ``shade``,
``shadow``, ``light``, ``composite``). This benchmark renders each scene once as usual
(``execute``), then once more with every program call waited for and timed, and prints each
program's seconds, calls and share of the timed run, and its seconds at each level (level 0:
the camera rays and all rays from their hits; level k: the k-th reflected rays and all rays
from theirs). The levels that run in a compact chunk (``jaxrt.whitted.COMPACT_FRACTION``) show
as ``compact`` (moving the rays there) and ``compact_*`` (that chunk's programs; its one
traversal split into ``compact_trace_reflected`` and ``compact_trace_shadow``).

Waiting after every call removes the overlap of the two devices' work (one device may start
shading while the other still traces), so the timed run is a little longer than ``execute``
and a program's seconds are an upper bound of what it adds to a frame. Compile time is kept
apart (``compile``). The timed calls reach into the render's compiled programs
(``PreparedRender._programs``); ``tests/test_benchmarks.py`` runs this in ``--quick`` mode so
that a change there is noticed.

A benchmark measures; it never passes or fails on a time.
"""

from __future__ import annotations

import argparse
import collections
import os
import time

from . import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: The programs that trace a level's reflected rays: they run at the end of the level before.
REFLECTED_TRACES = {
    "trace_reflected",
    "outside_reflected",
    "trace_deep_reflected",
    "outside_deep_reflected",
    "compact_trace_reflected",
    "compact_outside_reflected",
}


def profile(scene_name: str, size: int, accel: str = "kd", compaction=None) -> dict:
    """One scene's frame: build, compile and execute seconds, and per program the seconds
    and calls of a run with every call waited for (``compaction``: as ``jaxrt.render``'s)."""
    import jax

    import jaxrt

    scene = common.get_scene(scene_name)
    t0 = time.perf_counter()
    tree = jaxrt.build(scene, accel)
    build = time.perf_counter() - t0
    job = jaxrt.prepare_render(
        scene, accel=tree, width=size, height=size, progress=False, compaction=compaction
    )
    compile_s = job.compile()
    execute = job.run().timings["execute"]

    seconds, calls = collections.Counter(), collections.Counter()
    by_level = collections.defaultdict(collections.Counter)  # program -> level -> seconds
    hits = [0]  # ``hit`` calls so far: each level's shading starts with one
    shaded = [False]  # a level's colour is composited: the next traversal is its reflections

    def timed(name, fn):
        def call(*args):
            label = name
            if name in ("hit", "compact_hit"):
                hits[0] += 1
                shaded[0] = False
            elif name in ("composite", "compact_composite"):
                shaded[0] = True
            elif name in ("compact_trace", "compact_outside"):
                # The compact chunk traces its reflected and its shadow rays with one program
                label += "_reflected" if shaded[0] else "_shadow"
            # Level 0: the camera rays and everything from their hits; level k: the k-th
            # reflected rays (traced at the end of level k - 1) and everything from theirs.
            level = max(hits[0] - 1, 0) + (label in REFLECTED_TRACES)
            start = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            took = time.perf_counter() - start
            seconds[label] += took
            by_level[label][level] += took
            calls[label] += 1
            return out

        return call

    def wrapped(programs, prefix=""):
        return programs._replace(
            **{
                name: timed(prefix + name, fn)
                for name in programs._fields
                if (fn := getattr(programs, name)) is not None and name != "compact"
            }
        )

    programs = job._programs
    job._programs = wrapped(programs)
    if programs.compact is not None:
        # The compact levels' programs (see jaxrt.whitted.COMPACT_FRACTION), named compact_*
        job._programs = job._programs._replace(
            compact=wrapped(programs.compact, "compact_")._replace(
                compact=timed("compact", programs.compact.compact)
            )
        )
    try:
        waited = job.run().timings["execute"]
    finally:
        job._programs = programs
    total = sum(seconds.values())
    levels = 1 + max((max(lv) for lv in by_level.values()), default=0)
    rows = [
        dict(
            program=name,
            seconds=s,
            calls=calls[name],
            share=s / total if total else 0.0,
            levels=[by_level[name][k] for k in range(levels)],
        )
        for name, s in seconds.most_common()
    ]
    return dict(
        scene=scene_name,
        size=size,
        accel=accel,
        build=build,
        compile=compile_s,
        execute=execute,
        waited=waited,
        programs=rows,
    )


def markdown(results) -> str:
    lines = []
    for r in results:
        lines += [
            "",
            f"**{r['scene']}** ({r['size']}x{r['size']}, {r['accel'].upper()}): build "
            f"{r['build']:.2f} s, compile {r['compile']:.2f} s, execute {r['execute']:.2f} s "
            f"({r['waited']:.2f} s with every call waited for)",
            "",
            common.md_table(
                ["program", "seconds", "calls", "share"]
                + [f"level {k}" for k in range(len(r["programs"][0]["levels"]))],
                [
                    [p["program"], f"{p['seconds']:.3f}", p["calls"], f"{100 * p['share']:.0f} %"]
                    + [f"{x:.3f}" for x in p["levels"]]
                    for p in r["programs"]
                ],
            ),
        ]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="ships,tree,balls")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--accel", default="kd", choices=["kd", "bsp"])
    ap.add_argument(
        "--quick", action="store_true", help="balls at 32x32, compact levels on (a smoke test)"
    )
    ap.add_argument("--cache-dir", default=None, help="a persistent compile cache to use")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = ap.parse_args(argv)
    if args.cache_dir:
        common.enable_persistent_cache(args.cache_dir)
    scenes, size, compaction = args.scenes.split(","), args.size, None
    if args.quick:
        scenes, size, compaction = ["balls"], 32, True
    results = [profile(name, size, args.accel, compaction) for name in scenes]
    md = "\n".join([*common.header_lines(common.machine_info()), markdown(results)])
    recorded = {k: v for k, v in vars(args).items() if k not in ("out", "cache_dir")}  # paths
    common.write_outputs(args.out, "frame-profile", md, dict(args=recorded, scenes=results))
    print(md)
    return results


if __name__ == "__main__":
    main()
