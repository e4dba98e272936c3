"""A big frame's memory: written to an EXR as it renders, or kept whole and then written.

One fresh process per way (``stream``: ``PreparedRender.run(output=...)``; ``frame``:
``run()`` then ``jaxrt.write_image``), KD, depth 3, shadows, no statistics. Reports the
resident memory before the render (scene, tree, compiled programs) and its peak during the
render and the write (sampled every 50 ms from /proc), with the timings (compile apart). The
two files are compared pixel for pixel. A benchmark measures; it never passes or fails.

    python -m benchmarks.big_frame [--scene balls] [--size 4096] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from . import common

_RUN = """
import json, os, sys, threading, time, jaxrt
mode, scene_name, size, path = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
peak, done = [0], []
def watch():
    while not done:
        peak[0] = max(peak[0], rss()); time.sleep(0.05)
scene = jaxrt.scenes.get(scene_name)
job = jaxrt.prepare_render(scene, accel="kd", width=size, height=size, progress=False)
job.compile()
before = rss()
threading.Thread(target=watch, daemon=True).start()
if mode == "stream":
    r = job.run(output=path)
else:
    r = job.run()
    jaxrt.write_image(path, r.image)
done.append(1)
print(json.dumps(dict(timings=r.timings, rays=r.rays, rss_before=before, rss_peak=peak[0])))
"""


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="balls")
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--out", default="bench_out")
    args = ap.parse_args(argv)
    info = common.machine_info()
    got, files = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("stream", "frame"):
            files[mode] = os.path.join(tmp, f"{mode}.exr")
            p = subprocess.run(
                [sys.executable, "-c", _RUN, mode, args.scene, str(args.size), files[mode]],
                capture_output=True,
                text=True,
                timeout=7200,
            )
            if p.returncode != 0:
                raise RuntimeError(f"{mode} failed:\n{p.stderr[-3000:]}")
            got[mode] = json.loads(p.stdout.strip().splitlines()[-1])
            print(mode, got[mode], flush=True)
        import numpy as np

        import jaxrt

        same = bool(
            np.array_equal(jaxrt.read_image(files["stream"]), jaxrt.read_image(files["frame"]))
        )
    gib = 1024**3
    rows = [
        [
            mode,
            f"{g['rss_before'] / gib:.2f}",
            f"{g['rss_peak'] / gib:.2f}",
            f"{(g['rss_peak'] - g['rss_before']) / gib:.2f}",
            f"{g['timings']['compile']:.2f}",
            f"{g['timings']['execute']:.1f}",
        ]
        for mode, g in got.items()
    ]
    md = "\n".join(
        [
            f"# A big frame's memory: {args.scene} {args.size}x{args.size}, KD",
            "",
            *common.header_lines(info),
            "",
            f"{got['stream']['rays']:,} rays. The two files are the same picture, bit for bit: "
            f"{same}.",
            "",
            common.md_table(
                [
                    "way",
                    "RSS before render GiB",
                    "peak GiB",
                    "render adds GiB",
                    "compile s",
                    "execute s",
                ],
                rows,
            ),
            "",
        ]
    )
    data = dict(machine=info, args=vars(args), results=got, same=same)
    common.write_outputs(args.out, "big_frame", md, data)
    print(md)
    return data


if __name__ == "__main__":
    main()
