"""Do the render defaults hold on any scene? ``python -m benchmarks.defaults``.

Renders each scene of a spread (the paper's three and generated scenes of other kinds: a few
large spheres, thousands of small ones, a dense triangle mesh, a mixed scene, one where most
pixels see the background, a closed room where every ray hits, a shell of mirror spheres) with
the default options and with every fixed combination of ``camera_packets``,
``reflection_packets``, ``shadow_packets`` and ``compaction`` (combinations that trace the same
way, e.g. reflection packets in a scene with no mirror, are rendered once). KD, depth 3,
shadows, compile excluded: each option set is compiled once, then timed in ``--rounds``
interleaved rounds in a rotating order (the machine's speed drifts); then the defaults and the
three fastest fixed sets are timed again in ``--finals`` short rounds, and the defaults' median
is compared with the fastest of those (also as the median of per-round ratios, "paired").
With ``--total``, each round compiles every option set afresh (from the persistent cache that
the first compile filled) and times compile plus execute, what a user's render of a small
image costs. The table also gives
what the scheduler chose on each scene (``result.schedule``).

    python -m benchmarks.defaults                        # 1024x1024, every scene
    python -m benchmarks.defaults --size 256 --scenes shell,room --rounds 5
    python -m benchmarks.defaults --size 256 --total --cache-dir DIR   # compile + execute
    python -m benchmarks.defaults --quick                # 64x64, two small scenes (a smoke test)

A benchmark measures; it never passes or fails on a time.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from benchmarks.common import (
    enable_persistent_cache,
    get_scene,
    header_lines,
    machine_info,
    md_table,
    median,
    write_outputs,
)

OPTIONS = ("camera_packets", "reflection_packets", "shadow_packets", "compaction")


def _materials(rows):
    import jaxrt

    return jaxrt.Materials.concat([jaxrt.Materials.single(*r) for r in rows])


def _camera(eye, at, fov=40.0):
    import jaxrt

    return jaxrt.Camera(eye=eye, at=at, up=(0, 0, 1), fov=fov, width=1024, height=1024)


def _floor(half, z=0.0):
    a, b, c, d = [-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]
    return [[a, b, c], [a, c, d]]


def few_spheres():
    """Five large spheres, two of them mirrors, on a floor; two lights."""
    import jaxrt

    spheres = [[-3, 0, 1.5, 1.5], [0, 2, 1.2, 1.2], [3, 0, 1.5, 1.5], [0, -2.5, 1, 1], [1, 4, 2, 2]]
    mats = _materials([((0.8, 0.3, 0.2), 0.7, 0.3, 20.0), ((0.9, 0.9, 0.9), 0.1, 0.9, 80.0)])
    return jaxrt.Scene.build(
        triangles=_floor(20),
        spheres=spheres,
        sphere_material=[0, 1, 0, 1, 0],
        materials=mats,
        lights=[[10, -10, 20], [-10, -5, 15]],
        background=(0.2, 0.3, 0.5),
        camera=_camera([0, -14, 6], [0, 0, 1]),
        name="few_spheres",
    )


def many_spheres(n=3000, seed=1):
    """Thousands of small spheres in a box, a third of them reflective; three lights."""
    import jaxrt

    rng = np.random.default_rng(seed)
    centres = rng.uniform([-5, -5, 0.2], [5, 5, 6], (n, 3))
    radii = rng.uniform(0.05, 0.2, (n, 1))
    mats = _materials([((0.7, 0.7, 0.2), 0.8, 0.0, 1.0), ((0.6, 0.6, 0.9), 0.4, 0.5, 40.0)])
    return jaxrt.Scene.build(
        triangles=_floor(30),
        spheres=np.hstack([centres, radii]),
        sphere_material=(np.arange(n) % 3 == 0).astype(int),
        materials=mats,
        lights=[[10, -10, 20], [-10, -5, 15], [0, 10, 25]],
        background=(0.1, 0.1, 0.2),
        camera=_camera([0, -16, 8], [0, 0, 3]),
        name="many_spheres",
    )


def _sombrero(n):
    """An (n x n) grid height field z = 2 sin(r) / r over [-12, 12]^2, as triangles."""
    x = np.linspace(-12, 12, n)
    gx, gy = np.meshgrid(x, x, indexing="ij")
    r = np.hypot(gx, gy)
    gz = 2.0 * np.sinc(r / np.pi)
    p = np.stack([gx, gy, gz], axis=-1)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, c], -2), np.stack([a, c, d], -2)])
    return tris.reshape(-1, 3, 3)


def mesh(n=128):
    """One dense triangle mesh, no mirror: a sombrero height field of 2 (n-1)^2 triangles."""
    import jaxrt

    return jaxrt.Scene.build(
        triangles=_sombrero(n),
        materials=_materials([((0.8, 0.5, 0.3), 0.9, 0.0, 1.0)]),
        lights=[[20, -20, 30], [-20, -10, 25]],
        background=(0.1, 0.2, 0.4),
        camera=_camera([0, -26, 14], [0, 0, 0]),
        name="mesh",
    )


def mixed():
    """A trimesh icosphere (20,480 triangles) and a torus beside spheres on a mirror floor."""
    import trimesh

    import jaxrt

    ico = trimesh.creation.icosphere(subdivisions=5, radius=2.0)
    torus = trimesh.creation.torus(major_radius=1.5, minor_radius=0.5)
    tris = [ico.triangles + [0, 0, 2], torus.triangles + [4, 1, 0.5], np.array(_floor(15))]
    tris = np.concatenate(tris)
    floor = len(tris) - 2
    mats = _materials([((0.8, 0.6, 0.4), 0.8, 0.1, 10.0), ((0.9, 0.9, 0.9), 0.2, 0.7, 60.0)])
    rng = np.random.default_rng(2)
    spheres = np.hstack([rng.uniform([-6, -6, 0.5], [6, 6, 3], (40, 3)), np.full((40, 1), 0.4)])
    return jaxrt.Scene.build(
        triangles=tris,
        triangle_material=(np.arange(len(tris)) >= floor).astype(int),
        spheres=spheres,
        materials=mats,
        lights=[[10, -10, 20], [-10, -5, 15]],
        background=(0.3, 0.3, 0.3),
        camera=_camera([0, -15, 7], [0, 0, 1.5]),
        name="mixed",
    )


def sparse():
    """A small mirror ball and a cube far away: nine pixels in ten see the background."""
    import trimesh

    import jaxrt

    cube = trimesh.creation.box(extents=(1, 1, 1)).triangles + [1.2, 0, 0]
    mats = _materials([((0.9, 0.4, 0.4), 0.6, 0.4, 30.0)])
    return jaxrt.Scene.build(
        triangles=cube,
        spheres=[[-0.8, 0, 0, 0.6]],
        materials=mats,
        lights=[[5, -5, 8]],
        background=(0.05, 0.05, 0.1),
        camera=_camera([0, -12, 2], [0, 0, 0], fov=30.0),
        name="sparse",
    )


def room():
    """A closed room (a box seen from inside, mirror walls facing each other) with a table of
    boxes and balls: every ray hits something."""
    import trimesh

    import jaxrt

    walls = trimesh.creation.box(extents=(10, 10, 6)).triangles[:, ::-1] + [0, 0, 3]
    boxes = [
        trimesh.creation.box(extents=(1, 1, h)).triangles + [x, y, h / 2]
        for x, y, h in [(-2, -1, 1.0), (1.5, 1, 2.0), (0, 2.5, 0.6)]
    ]
    tris = np.concatenate([walls, *boxes])
    mat = np.zeros(len(tris), int)
    mat[[0, 1, 2, 3]] = 1  # two facing walls are mirrors
    spheres = [[0, -1, 0.8, 0.8], [2.5, -2, 0.5, 0.5], [-3, 2, 1, 1]]
    mats = _materials([((0.8, 0.8, 0.7), 0.9, 0.0, 1.0), ((0.9, 0.9, 0.9), 0.1, 0.8, 80.0)])
    return jaxrt.Scene.build(
        triangles=tris,
        triangle_material=mat,
        spheres=spheres,
        sphere_material=[1, 0, 0],
        materials=mats,
        lights=[[0, 0, 5.5], [3, 3, 5]],
        camera=_camera([-4.5, -4.5, 2.5], [0, 0, 1], fov=60.0),
        name="room",
    )


def shell(n=2881):
    """Mirror spheres on a spherical shell (golden-angle spiral), seen from outside."""
    import jaxrt

    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - z * z)
    centres = 5.0 * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    spheres = np.hstack([centres, np.full((n, 1), 0.17)])
    mats = _materials([((0.8, 0.7, 0.5), 0.5, 0.5, 30.0)])
    return jaxrt.Scene.build(
        spheres=spheres,
        materials=mats,
        lights=[[20, -20, 30], [-15, -10, 5]],
        background=(0.2, 0.2, 0.3),
        camera=_camera([0, -14, 3], [0, 0, 0]),
        name="shell",
    )


GENERATED = {
    "few_spheres": few_spheres,
    "many_spheres": many_spheres,
    "mesh": mesh,
    "mixed": mixed,
    "sparse": sparse,
    "room": room,
    "shell": shell,
}
SCENES = ("ships", "tree", "balls", *GENERATED)


def make_scene(name: str):
    """A scene of the spread by name (the paper's at their default size factors)."""
    return GENERATED[name]() if name in GENERATED else get_scene(name)


def option_sets(scene, max_depth: int) -> list[dict]:
    """Every fixed combination of the four options that traces differently on ``scene``: no
    mirror makes reflection packets and compaction moot, one level below the camera hits
    makes compaction moot."""
    mirrors = bool(np.any(scene.materials.ks > 0)) and max_depth > 0
    seen, sets = set(), []
    for combo in itertools.product((False, True), repeat=4):
        kw = dict(zip(OPTIONS, combo, strict=True))
        if not mirrors:
            kw["reflection_packets"] = kw["compaction"] = False
        if max_depth < 2:
            kw["compaction"] = False
        key = tuple(kw.values())
        if key not in seen:
            seen.add(key)
            sets.append(kw)
    return sets


def _label(kw) -> str:
    """An option set as four letters: C camera, R reflection, S shadow packets, K compaction
    (``-``: off)."""
    if kw is None:
        return "defaults"
    return "".join("CRSK"[i] if kw.get(o) else "-" for i, o in enumerate(OPTIONS))


def forget_compiled() -> None:
    """Drop every program this process compiled (jaxrt's and JAX's caches), so that the next
    render traces, lowers and compiles again, as a fresh process would: with the persistent
    cache on, its compiles load from the cache."""
    import jax

    from jaxrt.renderer import compile as compiling
    from jaxrt.renderer import integrator, probes, programs

    compiling.COMPILED.clear()
    for module in (programs, integrator, probes):
        for name in dir(module):
            if name.endswith("_program"):
                getattr(module, name).cache_clear()
    jax.clear_caches()


def _timed_rounds(jobs, indices, rounds, run) -> dict[int, list[float]]:
    """``rounds`` rounds timing each job of ``indices`` once, in a rotating order."""
    times = {i: [] for i in indices}
    for r in range(rounds):
        shift = r % len(indices)
        for i in indices[shift:] + indices[:shift]:
            times[i].append(run(jobs, i))
    return times


def measure(
    name: str, size: int, rounds: int, max_depth: int = 3, total: bool = False, finals: int = 8
) -> dict:
    """One scene: every option set compiled once, then ``rounds`` interleaved timed rounds of
    each one's execute time (``total``: its compile from the warm persistent cache plus its
    execute, every program compiled afresh each round); then ``finals`` rounds of the defaults
    and the three fastest fixed sets alone, which give the reported ratio (shorter rounds:
    the machine's speed drifts less within one)."""
    import jaxrt

    scene = make_scene(name)
    acc = jaxrt.build(scene, "kd")
    sets = [None, *option_sets(scene, max_depth)]
    base = dict(accel=acc, width=size, height=size, max_depth=max_depth, progress=False)

    def job(i):
        return jaxrt.prepare_render(scene, **base, **(sets[i] or {}))

    def run(jobs, i):
        if not total:
            return jobs[i].run().timings["execute"]
        forget_compiled()
        fresh = job(i)
        fresh.compile()
        t = fresh.run().timings
        return t["compile"] + t["execute"]

    jobs = [job(i) for i in range(len(sets))]
    compile_s = [j.compile() for j in jobs]
    first = jobs[0].run()  # the defaults' schedule, and a warm-up of every program
    for j in jobs[1:]:
        j.run()
    times = _timed_rounds(jobs, list(range(len(jobs))), rounds, run)
    medians = [median(times[i]) for i in range(len(jobs))]
    fastest = sorted(range(1, len(jobs)), key=lambda i: medians[i])[:3]
    final = _timed_rounds(jobs, [0, *fastest], finals, run) if finals else times
    best = min(fastest, key=lambda i: median(final[i]))
    # Paired: each round's defaults against that round's fastest fixed set.
    paired = median([d / b for d, b in zip(final[0], final[best], strict=True)])
    return dict(
        scene=name,
        primitives=int(scene.num_primitives),
        size=size,
        rays=first.rays,
        labels=[_label(kw) for kw in sets],
        compile=compile_s,
        times=[times[i] for i in range(len(jobs))],
        medians=medians,
        finals={_label(sets[i]): final[i] for i in final},
        best=_label(sets[best]),
        ratio=median(final[0]) / median(final[best]),
        paired=paired,
        total=total,
        schedule=[c._asdict() for c in first.schedule],
    )


def _table(results: list[dict]) -> str:
    rows = []
    for r in results:
        chose = _label(
            {c["name"].replace("compaction", "compaction"): c["value"] for c in r["schedule"]}
        )
        rows.append(
            [
                r["scene"],
                r["primitives"],
                f"{median(r['finals']['defaults']):.3f}",
                r["best"],
                f"{median(r['finals'][r['best']]):.3f}",
                f"{r['ratio']:.3f}",
                f"{r['paired']:.3f}",
                chose,
            ]
        )
    head = [
        "scene",
        "primitives",
        "defaults (s)",
        "fastest fixed",
        "its time (s)",
        "ratio",
        "paired",
        "chose",
    ]
    return md_table(head, rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=1024)
    p.add_argument("--scenes", default=None, help=f"comma-separated, of {', '.join(SCENES)}")
    p.add_argument("--rounds", type=int, default=3, help="rounds of every option set")
    p.add_argument("--finals", type=int, default=8, help="rounds of the defaults and the 3 fastest")
    p.add_argument(
        "--total",
        action="store_true",
        help="time compile (from a warm persistent cache: give --cache-dir) plus execute",
    )
    p.add_argument("--quick", action="store_true", help="64x64, two scenes, one round")
    p.add_argument("--out", default=None, help="write defaults.md and defaults.json here")
    p.add_argument(
        "--cache-dir", default=None, help="a persistent compile cache (reruns compile less)"
    )
    args = p.parse_args(argv)
    if args.cache_dir:
        enable_persistent_cache(args.cache_dir)
    names = args.scenes.split(",") if args.scenes else list(SCENES)
    if args.quick:
        args.size, args.rounds, args.finals = 64, 1, 1
        names = names if args.scenes else ["sparse", "few_spheres"]
    unknown = sorted(set(names) - set(SCENES))
    if unknown:
        p.error(f"unknown scenes {unknown}; choose from {', '.join(SCENES)}")
    info = machine_info()
    results = []
    for name in names:
        start = time.perf_counter()
        results.append(measure(name, args.size, args.rounds, total=args.total, finals=args.finals))
        r = results[-1]
        print(
            f"{name}: defaults / fastest ({r['best']}) = {r['ratio']:.3f} "
            f"[{time.perf_counter() - start:.0f} s]",
            flush=True,
        )
    what = (
        "compile from the warm persistent cache plus execute"
        if args.total
        else "execute times; compile excluded"
    )
    legend = (
        "Option sets: C camera, R reflection, S shadow packets, K compaction ('-': off). "
        f"Medians of {what} over the final rounds of the defaults and the three fastest sets."
    )
    text = "\n".join([*header_lines(info), "", legend, "", _table(results)])
    print(text)
    if args.out:
        write_outputs(args.out, "defaults", text, dict(machine=info, results=results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
