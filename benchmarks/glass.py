"""What glass costs: ``python -m benchmarks.glass``.

Renders the ``glass`` scene (the ships with a glass ball, T 0.9, ior 1.5) with the KD tree at
1024x1024, depth 3, shadows, beside two references: the same scene with the ball's T set to 0
(the same geometry, an opaque mirror ball of Ks 0.1: no refraction program is compiled) and
the ships scene without the ball. The three are timed in interleaved rounds (ships, T = 0,
glass, ships, ...) in one process, after each is compiled in that order: the ships compile
every program a frame without glass runs, so the T = 0 scene's compile shows what it adds
(nothing but lookups: the same programs) and the glass scene's what refraction adds. Compile
time stays apart from the medians of the execute times. One more render of each counts the
statistics: the rays per ray kind and level. A fourth row renders the glass scene with
``transmissive_shadows=2`` (shadow rays through the ball, attenuated by T at each surface).

``--size`` sets the image side (1024), ``--rounds`` the rounds (5), ``--quick`` renders
64x64 in 2 rounds, ``--out DIR`` writes ``glass.{md,json}``. ``--programs`` times instead
one frame of the glass scene and of its T = 0 copy program by program (each call waited for,
so the frame runs slower than unobserved): seconds and calls per compiled program, by stage
(``full``: the whole chunk, ``compact``: the compact chunk), to see where glass's time goes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from . import common


def variants() -> dict:
    """The scenes and their render options: the ships without the ball, the glass scene
    with T = 0, the glass scene, and the glass scene with shadows through glass."""
    import jaxrt
    from jaxrt.scene import Materials

    glass = jaxrt.scenes.get("glass")
    m = glass.materials
    opaque = Materials(m.color, m.kd, m.ks, m.shine, np.zeros_like(m.transmittance), m.ior)
    return {
        "ships": (jaxrt.scenes.get("ships"), {}),
        "glass, T = 0": (glass.replace(materials=opaque), {}),
        "glass": (glass, {}),
        "glass, transmissive shadows 2": (glass, {"transmissive_shadows": 2}),
    }


def measure(size: int, rounds: int) -> list[dict]:
    import jaxrt

    scenes = variants()
    kw = dict(accel="kd", width=size, height=size, progress=False)
    jobs, out = {}, {}
    for name, (scene, options) in scenes.items():
        start = time.perf_counter()
        jobs[name] = jaxrt.prepare_render(scene, **kw, **options)
        prepare = time.perf_counter() - start
        compile_s = jobs[name].compile()
        out[name] = dict(
            scene=name,
            build=jobs[name].timings["build"],
            prepare=prepare,
            compile=compile_s,
            executes=[],
        )
    for _ in range(rounds):  # interleaved: every variant sees the same machine drift
        for name, job in jobs.items():
            result = job.run()
            out[name]["executes"].append(result.timings["execute"])
            out[name]["rays"] = result.rays
    for name, (scene, options) in scenes.items():
        counted = jaxrt.render(scene, stats=True, **kw, **options)
        out[name]["per_kind"] = {
            kind: st.totals.rays for kind, st in counted.stats.kinds(per_light=False).items()
        }
        out[name]["shadow_at_refractions"] = [
            s.totals.rays for s in counted.stats.refraction_shadow
        ]
        out[name]["execute"] = common.median(out[name]["executes"])
        out[name]["total"] = out[name]["build"] + out[name]["execute"]
    base = out["glass, T = 0"]["execute"]
    for row in out.values():
        row["over_t0"] = row["execute"] / base if base else None
    return list(out.values())


def _timed(fn, name: str, seconds: dict, calls: dict):
    """``fn`` that waits for its outputs and adds its wall time to ``seconds[name]``."""
    import jax

    def call(*args):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - start
        calls[name] = calls.get(name, 0) + 1
        return out

    return call


def _observed(programs, seconds: dict, calls: dict):
    """A render's :class:`~jaxrt.renderer.stages.Programs` with every stage's programs and
    passes timed (:func:`_timed`)."""

    def stage(st, tag):
        fields = {}
        for key, value in st._asdict().items():
            if isinstance(value, dict):
                value = {w: _timed(p, f"{tag}.{key}{w}", seconds, calls) for w, p in value.items()}
            elif value is not None:
                value = _timed(value, f"{tag}.{key}", seconds, calls)
            fields[key] = value
        return type(st)(**fields)

    compact = programs.compact
    if compact is not None:
        compact = compact._replace(
            stage=stage(compact.stage, "compact"),
            **{
                k: _timed(getattr(compact, k), f"compact.{k}", seconds, calls)
                for k in ("compact", "merge_color", "merge_kind")
            },
        )
    camera = {w: _timed(p, f"camera{w}", seconds, calls) for w, p in programs.camera.items()}
    return programs._replace(full=stage(programs.full, "full"), compact=compact, camera=camera)


def programs_table(size: int) -> tuple[str, dict]:
    """One observed frame each of the T = 0 and the glass scene: seconds per program."""
    import jaxrt

    out, jobs = {}, {}
    for name in ("glass, T = 0", "glass"):
        scene, options = variants()[name]
        jobs[name] = jaxrt.prepare_render(scene, width=size, height=size, progress=False, **options)
        jobs[name].compile()
        jobs[name].run()
        jobs[name]._programs = _observed(jobs[name]._programs, {}, {})
    # Observed twice in turn, the second time kept: the first observed frame of a process
    # read up to 0.6 s slower in its full chunk's shading, whichever scene it was.
    for _ in range(2):
        for name, job in jobs.items():
            seconds, calls = {}, {}
            job._programs = _observed(job._programs, seconds, calls)
            start = time.perf_counter()
            job.run()
            out[name] = dict(frame=time.perf_counter() - start, seconds=seconds, calls=calls)
    names = sorted(set(out["glass"]["seconds"]) | set(out["glass, T = 0"]["seconds"]))
    rows = []
    for n in names:
        cells = []
        for scene in out.values():
            s, c = scene["seconds"].get(n), scene["calls"].get(n)
            cells.append("-" if s is None else f"{s:.3f} s ({c})")
        rows.append([n, *cells])
    rows.append(["frame (observed)", *(f"{v['frame']:.3f} s" for v in out.values())])
    head = ["program", *(f"{k}: s (calls)" for k in out)]
    return common.md_table(head, rows), out


def markdown(rows: list[dict], size: int, rounds: int) -> str:
    head = ["scene", "build s", "compile s (in order)", "execute s (median)", "x T = 0", "rays"]
    table = [
        [
            r["scene"],
            common.fmt_s(r["build"], 3),
            common.fmt_s(r["compile"]),
            common.fmt_s(r["execute"], 3),
            f"{r['over_t0']:.2f}x",
            f"{r['rays']:,}",
        ]
        for r in rows
    ]
    kinds = list(dict.fromkeys(k for r in rows for k in r["per_kind"]))
    per_kind = [[k, *(f"{r['per_kind'].get(k, 0):,}" for r in rows)] for k in kinds]
    per_kind.append(
        ["shadow at refraction hits", *(f"{sum(r['shadow_at_refractions']):,}" for r in rows)]
    )
    return "\n\n".join(
        [
            f"{size}x{size}, KD, depth 3, shadows; {rounds} interleaved rounds, medians",
            common.md_table(head, table),
            "Rays per kind (one counting render each):",
            common.md_table(["ray kind", *(r["scene"] for r in rows)], per_kind),
        ]
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="64x64, 2 rounds")
    ap.add_argument("--out", default=None, help="write glass.{md,json} here")
    ap.add_argument("--programs", action="store_true", help="one frame, program by program")
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.rounds = 64, 2
    info = common.machine_info()
    if args.programs:
        table, data = programs_table(args.size)
        text = "\n".join(common.header_lines(info)) + "\n\n" + table
        print(text)
        if args.out:
            common.write_outputs(args.out, "glass-programs", text, dict(size=args.size, **data))
        return 0
    rows = measure(args.size, args.rounds)
    text = "\n".join(common.header_lines(info)) + "\n\n" + markdown(rows, args.size, args.rounds)
    print(text)
    if args.out:
        data = dict(machine=info, size=args.size, rounds=args.rounds, results=rows)
        common.write_outputs(args.out, "glass", text, data)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
