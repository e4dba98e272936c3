"""Speed-up from one device to two, and from one process to two (``jaxrt.processes``).

Each configuration renders in fresh processes: build (KD), compile, then ``--runs`` timed
renders at ``--size`` (default 1024x1024), depth 3, shadows; compile kept apart. The
configurations, all on this machine:

* ``1 device, 1 core``: one process, ``JAXRT_CPU_DEVICES=1``, pinned to one core: the baseline;
* ``1 device, 2 cores``: the same, not pinned (XLA spreads a device's work over its pool);
* ``2 devices``: one process, ``JAXRT_CPU_DEVICES=2`` (jaxrt's default on 2 cores);
* ``2 processes``: a jax.distributed job on 127.0.0.1, one device and one core each; the
  time is process 0's (its share, the gathers, and its wait for the other's share).

Configurations alternate within each round (``--rounds``), so the machine's drift from hour
to hour falls on all alike; medians over every run. A benchmark measures; it never passes or
fails on a time.

    python -m benchmarks.scale_out [--scenes tree,balls] [--runs 2] [--rounds 1] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from . import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_FRAME = """
import json, sys, jaxrt
from jaxrt import processes
scene_name, runs, size, address, n, i = sys.argv[1:7]
if int(n) > 1:
    processes.initialize(address, int(n), int(i))
scene = jaxrt.scenes.get(scene_name)
acc = jaxrt.build(scene, "kd")
job = jaxrt.prepare_render(scene, accel=acc, width=int(size), height=int(size), progress=False)
c = job.compile()
runs = [job.run().timings["execute"] for _ in range(int(runs))]
if processes.index() == 0:
    print(json.dumps(dict(build=acc.stats.build_seconds, compile=c, execute=runs)))
"""

CONFIGS = {
    "1 device, 1 core": dict(devices=1, processes=1, pinned=True),
    "1 device, 2 cores": dict(devices=1, processes=1, pinned=False),
    "2 devices": dict(devices=2, processes=1, pinned=False),
    "2 processes": dict(devices=1, processes=2, pinned=True),
}


def run_config(config: dict, scene: str, runs: int, size: int) -> dict:
    from jaxrt.processes import free_port

    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "JAXRT_"))}
    env.update(
        JAXRT_CACHE_DIR="", TF_CPP_MIN_LOG_LEVEL="2", JAXRT_CPU_DEVICES=str(config["devices"])
    )
    n = config["processes"]
    cores = sorted(os.sched_getaffinity(0))
    address = f"127.0.0.1:{free_port()}"
    procs = []
    for i in range(n):
        mine = (cores[i % len(cores)],) if config["pinned"] else tuple(cores)
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    _FRAME,
                    scene,
                    str(runs),
                    str(size),
                    address,
                    str(n),
                    str(i),
                ],
                cwd=ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                preexec_fn=lambda m=mine: os.sched_setaffinity(0, m),
            )
        )
    outs = [p.communicate(timeout=3600) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        if p.returncode != 0:
            raise RuntimeError(f"{scene} {config} failed:\n{err[-3000:]}")
    return json.loads([ln for ln in outs[0][0].splitlines() if ln.startswith("{")][-1])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="tree,balls")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--out", default="bench_out")
    args = ap.parse_args(argv)
    scenes = args.scenes.split(",")
    got = {s: {c: [] for c in CONFIGS} for s in scenes}
    info = common.machine_info()
    for r in range(args.rounds):
        for s in scenes:
            order = list(CONFIGS) if r % 2 == 0 else list(reversed(CONFIGS))
            for name in order:
                res = run_config(CONFIGS[name], s, args.runs, args.size)
                got[s][name].append(res)
                print(
                    f"{s} {name}: compile {res['compile']:.2f} s, execute "
                    + ", ".join(f"{x:.2f}" for x in res["execute"]),
                    flush=True,
                )
    rows = []
    for s in scenes:
        base = common.median([x for res in got[s]["1 device, 1 core"] for x in res["execute"]])
        for name in CONFIGS:
            ex = common.median([x for res in got[s][name] for x in res["execute"]])
            comp = common.median([res["compile"] for res in got[s][name]])
            rows.append([s, name, f"{ex:.2f}", f"{base / ex:.2f}x", f"{comp:.2f}"])
    md = "\n".join(
        [
            f"# Scale-out: 1 -> 2 devices, 1 -> 2 processes ({args.size}x{args.size}, KD)",
            "",
            *common.header_lines(info),
            "",
            f"Median of {args.runs} renders x {args.rounds} rounds per configuration "
            "(execute; compile apart: for 2 processes it includes waiting for the slower "
            "process's compile).",
            "",
            common.md_table(["scene", "configuration", "execute s", "speed-up", "compile s"], rows),
            "",
        ]
    )
    data = dict(machine=info, args=vars(args), results=got)
    common.write_outputs(args.out, "scale_out", md, data)
    print(md)
    return data


if __name__ == "__main__":
    main()
