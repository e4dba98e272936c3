"""Where a frame's time goes, program by program (``python -m benchmarks.frame_profile``).

A render runs a chain of compiled programs per chunk: the camera rays (``primary``), the
traversals (``trace_primary``, ``trace_reflected``, ``trace_shadow``; ``outside_*`` where
the tree leaves a few primitives outside), and the shading programs (``hit``, ``shade``,
``shadow``, ``light``, ``composite``). This benchmark renders each scene once as usual
(``execute``), then once more with every program call waited for and timed, and prints each
program's seconds, calls and share of the timed run.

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


def profile(scene_name: str, size: int, accel: str = "kd") -> dict:
    """One scene's frame: build, compile and execute seconds, and per program the seconds
    and calls of a run with every call waited for."""
    import jax

    import jaxrt

    scene = common.get_scene(scene_name)
    t0 = time.perf_counter()
    tree = jaxrt.build(scene, accel)
    build = time.perf_counter() - t0
    job = jaxrt.prepare_render(scene, accel=tree, width=size, height=size, progress=False)
    compile_s = job.compile()
    execute = job.run().timings["execute"]

    seconds, calls = collections.Counter(), collections.Counter()

    def timed(name, fn):
        def call(*args):
            start = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            seconds[name] += time.perf_counter() - start
            calls[name] += 1
            return out

        return call

    programs = job._programs
    job._programs = programs._replace(
        **{
            name: timed(name, fn)
            for name in programs._fields
            if (fn := getattr(programs, name)) is not None
        }
    )
    try:
        waited = job.run().timings["execute"]
    finally:
        job._programs = programs
    total = sum(seconds.values())
    rows = [
        dict(program=name, seconds=s, calls=calls[name], share=s / total if total else 0.0)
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
                ["program", "seconds", "calls", "share"],
                [
                    [p["program"], f"{p['seconds']:.3f}", p["calls"], f"{100 * p['share']:.0f} %"]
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
    ap.add_argument("--quick", action="store_true", help="balls at 32x32 (a smoke test)")
    ap.add_argument("--cache-dir", default=None, help="a persistent compile cache to use")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = ap.parse_args(argv)
    if args.cache_dir:
        common.enable_persistent_cache(args.cache_dir)
    scenes, size = args.scenes.split(","), args.size
    if args.quick:
        scenes, size = ["balls"], 32
    results = [profile(name, size, args.accel) for name in scenes]
    md = "\n".join([*common.header_lines(common.machine_info()), markdown(results)])
    common.write_outputs(args.out, "frame-profile", md, dict(args=vars(args), scenes=results))
    print(md)
    return results


if __name__ == "__main__":
    main()
