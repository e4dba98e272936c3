"""Design choices of the traversal, measured side by side in one run.

    python -m benchmarks.variants [--size 1024] [--repeats 5] [--quick] [--out DIR]

1. **Devices**: primary rays of the tree scene (render with max_depth=0, no shadows) with one
   CPU device spanning both cores, one device pinned to one core, and one device per core
   (jaxrt's default). Each variant runs in its own process, because the device count and the
   CPU affinity must be fixed before JAX starts.
2. **Secondary rays per ray or in packets**: the full Whitted render (KD tree) of ships, the
   sphereflake (balls) and the tree with reflected and shadow rays traced one by one
   (``shadow_packets=False, reflection_packets=False``), the camera hits' reflected rays in
   8x8 packets (``reflection_packets=True``), or their shadow rays in 8x8 packets
   (``shadow_packets=True``); the reflections' own rays go one by one in every mode. (By
   default shadow rays go in packets when the image has at least 1024 pixels per primitive,
   and reflected rays too where few of those are spheres: the ships at 1024x1024.)

Times are medians of ``--repeats`` steady-state runs (compile excluded and reported apart).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from . import common

_CHILD = r"""
import json, os, sys
mode = sys.argv[1]
if mode == "pinned":
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
os.environ["JAXRT_CPU_DEVICES"] = "1" if mode in ("one", "pinned") else ""
import jaxrt
size, repeats, factor = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
scene = jaxrt.scenes.get("tree", size_factor=factor)
tree = jaxrt.build(scene, "kd")
times, compile_s = [], None
for i in range(repeats + 1):
    r = jaxrt.render(scene, accel=tree, width=size, height=size, max_depth=0, shadows=False,
                     progress=False)
    if i == 0:
        compile_s = r.timings["compile"]
    else:
        times.append(r.timings["execute"])
print(json.dumps({"times": times, "compile": compile_s, "rays": r.rays,
                  "devices": jaxrt.devices.count()}))
"""


def devices_variants(size: int, repeats: int, factor: int) -> list[dict]:
    rows = []
    for mode, label in (
        ("one", "1 device, both cores"),
        ("pinned", "1 device, pinned to 1 core"),
        ("default", "1 device per core (default)"),
    ):
        env = dict(os.environ)
        env.pop("JAXRT_CPU_DEVICES", None)
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, mode, str(size), str(repeats), str(factor)],
            capture_output=True,
            text=True,
            env=env,
            check=True,
        )
        data = json.loads(out.stdout.strip().splitlines()[-1])
        med = statistics.median(data["times"])
        rows.append(
            dict(
                variant=label,
                devices=data["devices"],
                seconds=med,
                mrays_per_s=data["rays"] / med / 1e6,
                compile=data["compile"],
                runs=data["times"],
            )
        )
    return rows


#: Secondary-ray modes measured by :func:`packet_variants`: label -> render() keywords.
PACKET_MODES = {
    "per ray": {"shadow_packets": False, "reflection_packets": False},
    "reflections in 8x8 packets": {"reflection_packets": True, "shadow_packets": False},
    "shadows in 8x8 packets": {"shadow_packets": True, "reflection_packets": False},
}


def packet_variants(size: int, repeats: int, scenes) -> list[dict]:
    """Full Whitted renders with secondary rays per ray or in packets, for each (scene name,
    size factor or None) of ``scenes``."""
    import jaxrt

    rows = []
    for name, factor in scenes:
        scene = jaxrt.scenes.get(name, size_factor=factor)
        tree = jaxrt.build(scene, "kd")
        for label, kwargs in PACKET_MODES.items():
            times = []
            for i in range(repeats + 1):
                r = jaxrt.render(
                    scene, accel=tree, width=size, height=size, progress=False, **kwargs
                )
                if i:
                    times.append(r.timings["execute"])
            # Ray counts from one more render that counts them (the timed ones do not).
            st = jaxrt.render(
                scene, accel=tree, width=size, height=size, progress=False, stats=True, **kwargs
            ).stats
            refl = sum(k.totals.rays for k in st.reflections)
            med = statistics.median(times)
            rows.append(
                dict(
                    scene=name + (f" SF{factor}" if factor is not None else ""),
                    mode=label,
                    seconds=med,
                    reflection_rays=refl,
                    shadow_rays=st.shadow.totals.rays,
                    all_rays=r.rays,
                    mrays_per_s=r.rays / med / 1e6,
                    compile=r.timings["compile"],
                    runs=times,
                )
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Measure the traversal's design choices.")
    p.add_argument("--size", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="tiny sizes, one repeat")
    p.add_argument("--out", default=None, help="folder for variants.md and variants.json")
    args = p.parse_args(argv)
    size, repeats, tree_sf, balls_sf = args.size, args.repeats, 11, 6
    if args.quick:
        size, repeats, tree_sf, balls_sf = 32, 1, 3, 2
    machine = common.machine_info()  # provenance, taken before the measurements
    dev = devices_variants(size, repeats, tree_sf)
    scenes = [("ships", None), ("balls", balls_sf), ("tree", tree_sf)]
    if args.quick:  # one scene with reflections and shadows: three compiles, not nine
        scenes = [("balls", balls_sf)]
    refl = packet_variants(size, repeats, scenes)
    lines = [
        f"### Devices: tree (SF {tree_sf}) primary rays, {size}x{size}, median of {repeats}",
        "",
        "| variant | devices | render s | Mrays/s | compile s |",
        "|---|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['variant']} | {r['devices']} | {r['seconds']:.3f} | {r['mrays_per_s']:.2f} | "
        f"{r['compile']:.1f} |"
        for r in dev
    ]
    lines += [
        "",
        f"### Secondary rays per ray or in packets: full render (KD), {size}x{size}, "
        f"median of {repeats}",
        "",
        "| scene | secondary rays traced | render s | reflection rays | shadow rays | all rays "
        "| Mrays/s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['scene']} | {r['mode']} | {r['seconds']:.2f} | {r['reflection_rays']:,} | "
        f"{r['shadow_rays']:,} | {r['all_rays']:,} | {r['mrays_per_s']:.2f} |"
        for r in refl
    ]
    text = "\n".join(lines)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        common.write_outputs(
            out, "variants", text, {"machine": machine, "devices": dev, "secondary": refl}
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
