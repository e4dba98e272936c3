"""The ``jaxrt`` command line: render, export, table1, info.

Errors in the input (a malformed file, an unknown scene, a bad option) print one line,
``jaxrt: error: ...``, and exit with status 2; no output file is left behind.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

from .accel import ACCELS

__all__ = ["main"]

IMAGE_EXTENSIONS = (".png", ".exr")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other input error
        raise _UsageError(message)


class _UsageError(Exception):
    pass


def _size(text: str) -> tuple[int, int | None]:
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:[xX]\s*(-?\d+))?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected W or WxH (e.g. 512 or 640x480), got {text!r}")
    w = int(m.group(1))
    h = int(m.group(2)) if m.group(2) is not None else None
    if w <= 0 or (h is not None and h <= 0):
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return w, h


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
    p = _Parser(prog="jaxrt", description="A Whitted ray tracer in JAX, with BSP and KD trees.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("render", help="render a scene file or a built-in scene to an image")
    r.add_argument(
        "scene",
        nargs="?",
        help="an .nff or mesh file, or a built-in scene name "
        "(ships, tree, balls, default); default: the small built-in 'default'",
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
        "--depth", type=int, default=3, help="reflection levels after the primary hit (default 3)"
    )
    r.add_argument("--no-shadows", action="store_true", help="skip shadow rays")
    r.add_argument("--size-factor", type=int, help="SPD size factor for balls and tree")
    r.add_argument("--ambient", type=float, default=0.0, help="ambient term weight (default 0)")
    r.add_argument("--stats", action="store_true", help="print ray and traversal statistics")
    r.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar (default: on a terminal). Compiled code with a bar is not "
        "kept in the compile cache, so --no-progress makes repeated runs start faster",
    )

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


def _enable_compile_cache() -> None:
    """Keep compiled renderers between runs (JAX's persistent cache): a second ``jaxrt render``
    of a similar scene skips most of the compile. ``JAXRT_CACHE_DIR`` chooses the folder
    (default ``~/.cache/jaxrt/xla``); set it to an empty string to turn the cache off."""
    import jax

    folder = os.environ.get("JAXRT_CACHE_DIR")
    if folder is None:
        folder = str(
            Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxrt" / "xla"
        )
    if folder:
        try:
            jax.config.update("jax_compilation_cache_dir", folder)
        except Exception:  # a cache is an optimisation; never fail a render over it
            pass


def _render(args) -> int:
    from .errors import SceneError
    from .io import write_image
    from .whitted import render

    out = Path(args.output) if args.output else None
    if out is not None and out.suffix.lower() not in IMAGE_EXTENSIONS:
        raise SceneError(f"output must end in .png or .exr, got {str(out)!r}")
    if args.depth < 0:
        raise SceneError(f"--depth must be non-negative, got {args.depth}")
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
    _enable_compile_cache()
    result = render(
        scene,
        accel=args.accel,
        width=width,
        height=height,
        max_depth=args.depth,
        shadows=not args.no_shadows,
        ambient=args.ambient,
        progress=args.progress,
    )
    write_image(out, result.image)
    t = result.timings
    h, w = result.image.shape[:2]
    print(
        f"{out}: {w}x{h}, {args.accel}: build {t['build']:.3f} s, compile {t['compile']:.2f} s, "
        f"render {t['execute']:.2f} s, {result.stats['rays']:,} rays"
    )
    if args.stats:
        from .traverse import COUNTERS

        for kind, d in result.stats["totals"].items():
            n = max(d["rays"], 1)
            per_ray = ", ".join(f"{d[c] / n:6.1f} {c}" for c in COUNTERS)
            print(f"  {kind:12s} {d['rays']:>10,} rays  per ray: {per_ray}")
    return 0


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
    from .errors import JaxrtError

    try:
        args = _build_parser().parse_args(argv)
        if args.command == "render":
            return _render(args)
        if args.command == "export":
            return _export(args)
        if args.command == "table1":
            from .scenes import format_table1

            print(format_table1())
            return 0
        if args.command == "info":
            return _info(args)
    except (JaxrtError, _UsageError, OSError) as e:
        msg = str(e) if not isinstance(e, OSError) else f"{e.filename or ''}: {e.strerror or e}"
        print(f"jaxrt: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxrt: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
