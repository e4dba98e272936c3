"""Does the picture depend on where the scene sits? ``python -m benchmarks.robustness``.

Each of the paper's scenes is rendered (KD, depth 3, shadows) as generated, then moved by 10,
100 and 1000 times its extent (its box's longest side, along (1, 1, 1)) and scaled by 1/1000
and by 1000 about the origin. Shading has no distance falloff, so every copy should render
the original's picture; the table gives the share of pixels that differ from it by more than
0.05 in any channel (and by more than 1e-3). ``--size`` sets the image side (256), ``--scenes``
the scenes, ``--quick`` runs ships at 32x32, ``--out DIR`` writes ``robustness.{md,json}``.

The copies are made here in float64 (the scene's own precision), so the benchmark measures any
version of jaxrt: run it with another checkout's ``src`` first on ``PYTHONPATH`` for a before.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from . import common

MOVES = (10, 100, 1000)
SCALES = (1e-3, 1e3)


def moved(scene, offset):
    """``scene`` moved by ``offset`` (3,): primitives, lights and camera, in float64."""
    v = np.asarray(offset, np.float64)
    cam = scene.camera
    return dataclasses.replace(
        scene,
        tri_vertices=scene.tri_vertices + v[None, :, None],
        sph_center=scene.sph_center + v[:, None],
        light_position=scene.light_position + v[:, None],
        camera=dataclasses.replace(cam, eye=cam.eye + v, at=cam.at + v),
    )


def scaled(scene, factor: float):
    """``scene`` scaled by ``factor`` about the origin (the camera's near plane too)."""
    cam = scene.camera
    return dataclasses.replace(
        scene,
        tri_vertices=scene.tri_vertices * factor,
        sph_center=scene.sph_center * factor,
        sph_radius=scene.sph_radius * factor,
        light_position=scene.light_position * factor,
        camera=dataclasses.replace(
            cam, eye=cam.eye * factor, at=cam.at * factor, hither=cam.hither * factor
        ),
    )


def copies(scene) -> dict:
    """The moved and scaled copies of ``scene`` by label."""
    lo, hi = scene.bounds()
    extent = float(np.max(hi - lo))
    way = np.ones(3) / np.sqrt(3.0)
    out = {f"moved {k}x its extent": moved(scene, way * k * extent) for k in MOVES}
    for factor in SCALES:
        out[f"scaled {factor:g}x"] = scaled(scene, factor)
    return out


def measure(name: str, size: int) -> dict:
    """The share of pixels off in each copy of scene ``name`` at ``size`` x ``size``."""
    import warnings

    import jaxrt

    def picture(s):
        return jaxrt.render(s, accel="kd", width=size, height=size, progress=False).image

    scene = common.get_scene(name)
    reference = picture(scene)
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the precision warning of far copies, where it fires
        for label, copy in copies(scene).items():
            diff = np.abs(picture(copy) - reference).max(axis=-1)
            rows[label] = dict(
                off_005=float((diff > 0.05).mean()),
                off_0001=float((diff > 1e-3).mean()),
                max=float(diff.max()),
            )
    return dict(scene=name, size=size, primitives=int(scene.num_primitives), copies=rows)


def markdown(results: list[dict]) -> str:
    labels = list(results[0]["copies"])
    rows = [
        [r["scene"], *(f"{100 * r['copies'][k]['off_005']:.3g} %" for k in labels)] for r in results
    ]
    rows += [
        [f"{r['scene']} (> 1e-3)", *(f"{100 * r['copies'][k]['off_0001']:.3g} %" for k in labels)]
        for r in results
    ]
    return common.md_table(["scene (pixels off by > 0.05)", *labels], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--scenes", default="ships,tree,balls")
    ap.add_argument("--quick", action="store_true", help="ships at 32x32")
    ap.add_argument("--out", default=None, help="write robustness.{md,json} here")
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.scenes = 32, "ships"
    results = [measure(name, args.size) for name in args.scenes.split(",")]
    text = "\n".join(common.header_lines(common.machine_info())) + "\n\n" + markdown(results)
    print(text)
    if args.out:
        common.write_outputs(args.out, "robustness", text, dict(results=results))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
