"""The ``jaxrt`` command line: render, stats, export, table1, info.

Errors in the input (a malformed file, an unknown scene, a bad option) print one line,
``jaxrt: error: ...``, and exit with status 2; no output file is left behind.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
from pathlib import Path

from ._kinds import ACCELS
from .errors import quote_token

__all__ = ["main"]

IMAGE_EXTENSIONS = (".png", ".exr")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other input error
        raise _UsageError(message)


class _UsageError(Exception):
    pass


_SIZE = re.compile(r"\s*([-+]?[0-9]+)\s*(?:[xX]\s*([-+]?[0-9]+))?\s*")
_NUMBER = re.compile(r"\s*[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?\s*")


def _size(text: str) -> tuple[int, int | None]:
    """``W`` or ``WxH``: whole numbers of pixels, 1 to MAX_IMAGE_SIDE each."""
    from .errors import MAX_IMAGE_SIDE

    m = _SIZE.fullmatch(text)
    if not m:
        if all(_NUMBER.fullmatch(part) for part in re.split("[xX]", text, maxsplit=1)):
            raise argparse.ArgumentTypeError(
                f"image size must be whole numbers of pixels (W or WxH, e.g. 512 or 640x480), "
                f"got {quote_token(text)}"
            )
        raise argparse.ArgumentTypeError(
            f"expected W or WxH (e.g. 512 or 640x480), got {quote_token(text)}"
        )
    sides = []
    for group in m.groups():
        if group is None:
            continue
        digits = group.lstrip("+-").lstrip("0")
        if not digits or group.startswith("-"):
            raise argparse.ArgumentTypeError(
                f"image size must be positive, got {quote_token(text)}"
            )
        if len(digits) > len(str(MAX_IMAGE_SIDE)) or int(digits) > MAX_IMAGE_SIDE:
            raise argparse.ArgumentTypeError(
                f"image size must be at most {MAX_IMAGE_SIDE} pixels per side, "
                f"got {quote_token(text)}"
            )
        sides.append(int(digits))
    return sides[0], sides[1] if len(sides) > 1 else None


def _load_scene(spec: str | None, size_factor: int | None):
    """A scene from a file path or a built-in name, and whether it is one of the paper's."""
    from . import scenes
    from .errors import SceneError
    from .io import load

    if spec is None:
        spec = "default"
    if spec in scenes.names():
        return scenes.get(spec, size_factor=size_factor), spec in scenes.PAPER_SCENES
    if size_factor is not None:
        raise SceneError("--size-factor applies to built-in scenes only")
    path = Path(spec)
    if not path.exists() and not path.suffix:
        raise SceneError(
            f"unknown scene {spec!r}: not a file, and not a built-in scene "
            f"(known scenes: {', '.join(scenes.names())})"
        )
    return load(path), False


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxrt", description="A Whitted ray tracer in JAX: BSP, KD and BVH trees.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_render(sub)
    _add_stats(sub)

    e = sub.add_parser("export", help="write a built-in scene (or a loaded file) as NFF")
    e.add_argument("scene")
    e.add_argument("-o", "--output", required=True, help="output .nff file")
    e.add_argument("--size-factor", type=int)

    sub.add_parser("table1", help="print the paper's Table 1 from the generated scenes")

    i = sub.add_parser("info", help="print a scene's counts and, with --accel, its tree's figures")
    i.add_argument("scene")
    i.add_argument("--accel", choices=ACCELS)
    i.add_argument("--size-factor", type=int)
    return p


def _add_render(sub) -> None:
    """The ``render`` subcommand: its scene and image options, then the multi-process ones."""
    r = sub.add_parser("render", help="render a scene file or a built-in scene to an image")
    r.add_argument(
        "scene",
        nargs="?",
        help="an .nff or mesh file, or a built-in scene name "
        "(ships, tree, balls, glass, default); default: the small built-in 'default'",
    )
    r.add_argument(
        "-o",
        "--output",
        help="output image, .png (sRGB) or .exr (linear float); "
        "default: SCENE.png in the current directory",
    )
    r.add_argument("--accel", choices=ACCELS, default="kd")
    r.add_argument(
        "--size",
        type=_size,
        help="image size W or WxH; default: the scene's (1024x1024 for the paper's scenes)",
    )
    r.add_argument(
        "--depth",
        type=int,
        default=3,
        help="bounces (reflected or refracted) after the primary hit (default 3)",
    )
    r.add_argument("--no-shadows", action="store_true", help="skip shadow rays")
    r.add_argument(
        "--transmissive-shadows",
        type=int,
        default=0,
        metavar="N",
        help="shadow rays pass up to N glass surfaces, each letting T of the light through "
        "(default 0: glass casts an opaque shadow)",
    )
    r.add_argument("--size-factor", type=int, help="SPD size factor for balls and tree")
    r.add_argument("--ambient", type=float, default=0.0, help="ambient term weight (default 0)")
    r.add_argument(
        "--stats",
        nargs="?",
        const=True,
        metavar="FILE.exr",
        help="print ray and traversal statistics; with FILE.exr also write the image and every "
        "per-pixel counter as named EXR channels (primary.tests, shadow.light0.rays, ...)",
    )
    r.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar in tiles done (default: on a terminal)",
    )
    r.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="say how each kind of pass was traced (packets or one by one, compaction) and why",
    )
    _add_processes(r)


def _add_processes(r: argparse.ArgumentParser) -> None:
    """``render``'s group of options for a job of several processes (jax.distributed)."""
    j = r.add_argument_group(
        "several processes (jax.distributed): each renders its share of the tiles, process 0 "
        "writes the image"
    )
    j.add_argument(
        "--processes",
        type=int,
        metavar="N",
        help="start N cooperating processes on this machine (127.0.0.1), each with its share "
        "of the cores",
    )
    j.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="join a job whose process 0 listens at HOST:PORT (default: JAX_COORDINATOR_ADDRESS "
        "or a cluster JAX detects)",
    )
    j.add_argument("--num-processes", type=int, metavar="N", help="processes in the job")
    j.add_argument("--process-id", type=int, metavar="I", help="this process's id, 0..N-1")
    j.add_argument(
        "--process-timeout",
        type=int,
        default=None,
        metavar="S",
        help="seconds to wait for the processes to join, and for a silent one before it counts "
        "as dead (default 60)",
    )


def _add_stats(sub) -> None:
    """The ``stats`` subcommand: BSP, KD and BVH side by side on one scene."""
    st = sub.add_parser(
        "stats",
        help="render with BSP, KD and/or BVH and show why one tree beats another: per-ray "
        "statistics, tree figures, a per-depth profile, heatmaps",
    )
    st.add_argument("scene", help="an .nff or mesh file, or a built-in scene name")
    st.add_argument(
        "--accel",
        nargs="+",
        choices=("bsp", "kd", "bvh", "both", "all"),
        default=["all"],
        help="the trees to compare, in order: any of bsp, kd, bvh; both = bsp kd; "
        "all = bsp kd bvh (the default)",
    )
    st.add_argument("--size", type=_size, help="image size W or WxH (default 256)")
    st.add_argument("--size-factor", type=int, help="SPD size factor for balls and tree")
    st.add_argument("--depth", type=int, default=3, help="bounce levels (default 3)")
    st.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        help="folder for the images, heatmaps (PNG; needs matplotlib), depth profile plot and "
        "stats.json",
    )
    st.add_argument("--json", action="store_true", help="print the figures as JSON instead")
    st.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None)


def _render(args, argv: list[str]) -> int:
    from . import processes
    from .errors import SceneError

    timeout = processes.TIMEOUT if args.process_timeout is None else args.process_timeout
    if timeout < 1:
        raise SceneError(f"--process-timeout must be at least 1 second, got {timeout}")
    joined = (args.coordinator, args.num_processes, args.process_id) != (None, None, None)
    if args.processes is not None:
        if joined:
            raise SceneError(
                "--processes starts a job on this machine; --coordinator, --num-processes and "
                "--process-id join one: give one or the other"
            )
        if args.processes < 1:
            raise SceneError(f"--processes must be at least 1, got {args.processes}")
        if args.processes > 1:
            _check_render_args(args)  # a bad option fails here once, not in every process
            return processes.launch(_without_processes(argv), args.processes, timeout=timeout)
    if joined:
        processes.initialize(args.coordinator, args.num_processes, args.process_id, timeout=timeout)
    return _render_here(args)


def _without_processes(argv: list[str]) -> list[str]:
    """``argv`` without its ``--processes N`` (or ``--processes=N``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--processes":
            skip = True
        elif not a.startswith("--processes="):
            out.append(a)
    return out


def _check_render_args(args) -> tuple[Path | None, Path | None]:
    """The output and statistics paths, checked before anything is loaded."""
    from .errors import SceneError

    out = Path(args.output) if args.output else None
    if out is not None and out.suffix.lower() not in IMAGE_EXTENSIONS:
        raise SceneError(f"output must end in .png or .exr, got {str(out)!r}")
    stats_exr = Path(args.stats) if isinstance(args.stats, str) else None
    if stats_exr is not None and stats_exr.suffix.lower() != ".exr":
        raise SceneError(
            f"--stats writes EXR channels: the file must end in .exr, got {args.stats!r}"
        )
    if stats_exr is not None and stats_exr.parent != Path("") and not stats_exr.parent.is_dir():
        raise SceneError(f"output directory {str(stats_exr.parent)!r} does not exist")
    if out is not None and out.parent != Path("") and not out.parent.is_dir():
        raise SceneError(f"output directory {str(out.parent)!r} does not exist")
    if args.depth < 0:
        raise SceneError(f"--depth must be non-negative, got {args.depth}")
    return out, stats_exr


def _render_here(args) -> int:
    """Render in this process (alone, or as one process of a job)."""
    from .errors import SceneError
    from .io import write_image
    from .renderer import prepare_render

    out, stats_exr = _check_render_args(args)
    scene, paper = _load_scene(args.scene, args.size_factor)
    if out is None:
        out = Path(f"{scene.name or 'render'}.png")
    if out.parent != Path("") and not out.parent.is_dir():
        raise SceneError(f"output directory {str(out.parent)!r} does not exist")
    width = height = None
    if args.size is not None:
        width, height = args.size
        if height is None:
            height = width
    elif paper:
        from .scenes import PAPER_RESOLUTION

        width, height = PAPER_RESOLUTION
    job = prepare_render(
        scene,
        accel=args.accel,
        width=width,
        height=height,
        max_depth=args.depth,
        shadows=not args.no_shadows,
        transmissive_shadows=args.transmissive_shadows,
        ambient=args.ambient,
        stats=bool(args.stats),
        progress=args.progress,
    )
    import jax

    first = jax.process_index() == 0  # in a job, process 0 writes and reports
    if out.suffix.lower() == ".exr" and not args.stats:
        result = job.run(output=out)  # written in blocks of scanlines as they finish
    else:
        result = job.run()
        if first:
            write_image(out, result.image)
    if stats_exr is not None and first:
        write_image(stats_exr, result.image, channels=result.stats.channels())
    if not first:
        return 0
    t = result.timings
    job_note = f", {jax.process_count()} processes" if jax.process_count() > 1 else ""
    print(
        f"{out}: {job.width}x{job.height}, {args.accel}{job_note}: build {t['build']:.3f} s, "
        f"compile {t['compile']:.2f} s, render {t['execute']:.2f} s, {result.rays:,} rays"
    )
    if args.verbose:
        from .renderer.schedule import describe

        print("  " + describe(result.schedule).replace("\n", "\n  "))
    if args.stats:
        for kind, st in result.stats.kinds().items():
            totals = st.totals
            per_ray = ", ".join(f"{v:6.1f} {c}" for c, v in totals.per_ray().items())
            print(f"  {kind:18s} {totals.rays:>10,} rays  per ray: {per_ray}")
        if stats_exr is not None:
            print(f"{stats_exr}: RGB and {len(result.stats.channels())} statistics channels")
    return 0


def _stats(args) -> int:
    """``jaxrt stats``: render with each tree, then print (or write) what the statistics say."""
    import json

    from .depth_visits import visits_by_depth
    from .errors import SceneError
    from .renderer import render
    from .renderer.schedule import fixed_options
    from .stats import PER_RAY
    from .tree_profile import (
        depth_profile,
        format_depth_profiles,
        format_sah_against_measured,
        pearson,
        sah_against_measured,
    )

    if args.depth < 0:
        raise SceneError(f"--depth must be non-negative, got {args.depth}")
    folder = Path(args.output) if args.output else None
    if folder is not None and folder.exists() and not folder.is_dir():
        raise SceneError(f"-o must name a folder, got the file {str(folder)!r}")
    named = {"both": ("bsp", "kd"), "all": ("bsp", "kd", "bvh")}
    accels = tuple(dict.fromkeys(a for name in args.accel for a in named.get(name, (name,))))
    scene, _ = _load_scene(args.scene, args.size_factor)
    width, height = args.size if args.size is not None else (256, None)
    height = width if height is None else height
    from .accel import build

    results, trees, report = {}, {}, {"scene": scene.name, "size": [width, height]}
    chosen = {}  # the first tree's schedule, kept for the next: every tree traced alike
    for accel in accels:
        tree = build(scene, accel)
        r = render(
            scene,
            accel=tree,
            width=width,
            height=height,
            max_depth=args.depth,
            stats=True,
            progress=args.progress,
            **chosen,
        )
        chosen = chosen or fixed_options(r.schedule)
        results[accel], trees[accel] = r, tree
        report[accel] = {
            "tree": tree.stats.as_dict(),
            "timings": r.timings,
            "rays": {k: s.totals._asdict() for k, s in r.stats.kinds().items()},
            "per_ray": {
                k: {name: d._asdict() for name, d in s.per_ray().items()}
                for k, s in r.stats.kinds(per_light=False).items()
            },
            "depth_profile": [lv._asdict() for lv in depth_profile(tree.arrays)],
        }
    profiles = {a: depth_profile(trees[a].arrays) for a in accels}
    # The SAH's prediction against the camera rays' work, per depth (a sample of pixels).
    o, d, sample = _sample_camera_rays(scene, width, height)
    sah = {}
    for accel in accels:
        sah[accel] = sah_against_measured(trees[accel], visits_by_depth(trees[accel], o, d))
        report[accel]["sah_against_measured"] = [r._asdict() for r in sah[accel]]
        report[accel]["sah_correlation"] = pearson(
            [r.predicted for r in sah[accel]], [r.measured for r in sah[accel]]
        )
    if args.json:
        print(json.dumps(report, indent=1, default=_json_number))
    else:
        for accel in accels:
            _print_accel_stats(accel, trees[accel], results[accel], PER_RAY)
        print("\nTree profile by depth:")
        print(format_depth_profiles(profiles))
        print(f"\nSAH cost per depth against the work of {sample} camera rays:")
        print(format_sah_against_measured(sah))
    if folder is not None:
        written = _write_stats_files(folder, results, profiles, report)
        if not args.json:
            print(f"\n{folder}: {written} files (images, heatmaps, depth profile, stats.json)")
    return 0


#: Camera rays at most that ``jaxrt stats`` walks for the SAH's prediction per depth.
SAH_SAMPLE = 128 * 128


def _sample_camera_rays(scene, width: int, height: int):
    """Camera rays of a grid of the image's pixels, at most :data:`SAH_SAMPLE`: (origins,
    directions, a description)."""
    import numpy as np

    from .camera import pixel_rays

    step = max(1, int(np.ceil(np.sqrt(width * height / SAH_SAMPLE))))
    py, px = np.mgrid[0:height:step, 0:width:step].reshape(2, -1)
    o, d = pixel_rays(scene.camera, width, height, px, py)
    return o, d, f"{px.size:,} (every {step}th pixel)" if step > 1 else f"{px.size:,}"


def _leave_job_now(status: int) -> None:
    """In a multi-process job, a failed process exits at once: its output flushed, without
    waiting for the others at exit (they see it gone and report it themselves)."""
    from . import processes

    if processes.joined():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)


def _json_number(x):
    import numpy as np

    if isinstance(x, np.integer | np.floating):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")


def _print_accel_stats(accel, tree, result, names) -> None:
    s, t = tree.stats, result.timings
    print(
        f"\n{accel.upper()}: {s.nodes:,} nodes, {s.leaves:,} leaves ({s.empty_leaves:,} empty), "
        f"depth {s.depth}, {s.references_per_primitive:.2f} references per primitive, "
        f"SAH cost {s.sah_cost:.1f}, built in {s.build_seconds:.3f} s; render {t['execute']:.2f} s"
    )
    print(
        f"  {'ray kind':18s} {'rays':>10s}  "
        + "  ".join(f"{n + ' mean/med/p99/max':>28s}" for n in names)
    )
    for kind, st in result.stats.kinds(per_light=False).items():
        per_ray = st.per_ray()
        cells = "  ".join(
            f"{d.mean:7.1f} {d.median:6.1f} {d.p99:6.1f} {d.max:6.0f}".rjust(28)
            for d in (per_ray[n] for n in names)
        )
        print(f"  {kind:18s} {st.totals.rays:>10,}  {cells}")


def _write_stats_files(folder: Path, results, profiles, report) -> int:
    """The rendered images, each counter's heatmaps, side-by-side comparisons on one scale,
    the depth-profile plot and stats.json; returns how many files were written."""
    import json

    from .heatmaps import STATISTICS, compare_heatmaps, save_heatmaps
    from .io import write_image
    from .io._atomic import write_atomically
    from .tree_profile import plot_depth_profiles

    folder.mkdir(parents=True, exist_ok=True)
    files = []
    kinds = tuple(next(iter(results.values())).stats.kinds(per_light=False))
    for accel, r in results.items():
        write_image(folder / f"{accel}.png", r.image)
        files.append(folder / f"{accel}.png")
        files += save_heatmaps(r.stats, folder, accel, kinds=kinds)
    if len(results) > 1:
        for kind in kinds:
            for counter in STATISTICS:
                fig = compare_heatmaps(results, counter=counter, kind=kind)
                files.append(_save_figure(fig, folder / f"compare.{kind}.{counter}.png"))
    files.append(_save_figure(plot_depth_profiles(profiles), folder / "depth_profile.png"))
    text = json.dumps(report, indent=1, default=_json_number)

    def write_json(tmp):
        Path(tmp).write_text(text)

    write_atomically(folder / "stats.json", write_json)
    return len(files) + 1


def _save_figure(fig, path: Path) -> Path:
    from .io._atomic import write_atomically

    write_atomically(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    return path


def _export(args) -> int:
    from .errors import SceneError
    from .io import save_nff

    out = Path(args.output)
    if out.suffix.lower() != ".nff":
        raise SceneError(f"export writes NFF: the output must end in .nff, got {str(out)!r}")
    scene, _ = _load_scene(args.scene, args.size_factor)
    save_nff(scene, out)
    print(
        f"{out}: {scene.num_triangles} triangles, {scene.num_spheres} spheres, "
        f"{scene.num_lights} lights"
    )
    return 0


def _info(args) -> int:
    scene, _ = _load_scene(args.scene, args.size_factor)
    print(repr(scene))
    if args.accel:
        from .accel import build

        print(repr(build(scene, args.accel)))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    with _terminate_as_exit():
        return _main(argv)


@contextlib.contextmanager
def _terminate_as_exit():
    """SIGTERM (how a job's launcher stops its processes) raises SystemExit while the command
    runs, so that a file being written is removed, not left half-written."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str]) -> int:
    from .errors import JaxrtError

    try:
        args = _build_parser().parse_args(argv)
        if args.command == "render":
            return _render(args, argv)
        if args.command == "stats":
            return _stats(args)
        if args.command == "export":
            return _export(args)
        if args.command == "table1":
            from .scenes import format_table1

            print(format_table1())
            return 0
        if args.command == "info":
            return _info(args)
    except (JaxrtError, _UsageError, OSError, MemoryError) as e:
        if isinstance(e, OSError):
            msg = f"{e.filename or ''}: {e.strerror or e}"
        elif isinstance(e, MemoryError):  # the estimate in prepare_render missed it
            msg = "out of memory; try a smaller --size or --depth"
        else:
            msg = str(e)
        print(f"jaxrt: error: {' '.join(msg.split())}", file=sys.stderr)  # always one line
        _leave_job_now(2)
        return 2
    except KeyboardInterrupt:
        print("jaxrt: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
