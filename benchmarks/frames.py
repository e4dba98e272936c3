"""Full frames of two jaxrt versions, interleaved in one run (A B, then B A, per scene).

Absolute times on these machines drift by up to 1.5x from hour to hour, so a change is judged
against the commit before it measured in the same minutes: give that commit's ``src`` (a
``git worktree``) as ``--before``. Each run is a fresh process: build (``--accel``, kd by
default, or bsp), compile, then ``--runs`` timed renders at 1024x1024, depth 3, shadows,
compile kept apart; the build is the wall time of the whole ``jaxrt.build`` call (freeze
included, whatever each version's ``build_seconds`` counts). Medians over all runs of both
rounds. A benchmark measures; it never passes or fails on a time.

    git worktree add /tmp/prev HEAD~1
    python -m benchmarks.frames --before /tmp/prev/src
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
import json, sys, time, jaxrt
scene = jaxrt.scenes.get(sys.argv[1])
t0 = time.perf_counter()
acc = jaxrt.build(scene, sys.argv[3])
build = time.perf_counter() - t0  # the whole of jaxrt.build, whatever each version counts
job = jaxrt.prepare_render(scene, accel=acc, width=1024, height=1024, progress=False)
c = job.compile()
runs = [job.run().timings["execute"] for _ in range(int(sys.argv[2]))]
print(json.dumps(dict(build=build, compile=c, execute=runs)))
"""


def _shown(src: str) -> str:
    """``src`` as the results record it: its commit (no paths of this machine)."""
    from .startup import src_commit

    return f"src at commit {src_commit(src) or 'unknown'}"


def frame(src: str, scene: str, runs: int, accel: str = "kd") -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "JAXRT_"))}
    env.update(PYTHONPATH=src, JAXRT_CACHE_DIR="")
    p = subprocess.run(
        [sys.executable, "-c", _FRAME, scene, str(runs), accel],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    if p.returncode != 0:
        raise RuntimeError(f"{scene} with {src} failed:\n{p.stderr[-3000:]}")
    return json.loads([ln for ln in p.stdout.splitlines() if ln.startswith("{")][-1])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", required=True, help="src of the version to compare against")
    p.add_argument("--after", default=os.path.join(ROOT, "src"))
    p.add_argument("--scenes", default="ships,tree,balls")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--accel", default="kd", choices=("kd", "bsp"))
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = p.parse_args(argv)
    srcs = {"before": os.path.abspath(args.before), "after": os.path.abspath(args.after)}
    out: dict = {}
    for scene in args.scenes.split(","):
        for order in (("before", "after"), ("after", "before")):
            for label in order:
                r = frame(srcs[label], scene, args.runs, args.accel)
                out.setdefault(scene, {}).setdefault(label, []).append(r)
                print(scene, label, r, file=sys.stderr, flush=True)
    med = common.median
    rows = []
    for scene, d in out.items():
        ex = {k: med([x for r in v for x in r["execute"]]) for k, v in d.items()}
        cc = {k: med([r["compile"] for r in v]) for k, v in d.items()}
        bb = {k: med([r["build"] for r in v]) for k, v in d.items()}
        rows.append(
            [
                scene,
                common.fmt_s(ex["before"]),
                common.fmt_s(ex["after"]),
                common.fmt_ratio(ex["after"], ex["before"]),
                common.fmt_s(cc["before"]),
                common.fmt_s(cc["after"]),
                common.fmt_s(bb["before"]),
                common.fmt_s(bb["after"]),
            ]
        )
    md = "\n".join(
        [
            *common.header_lines(common.machine_info()),
            "",
            f"before: {_shown(srcs['before'])}, after: {_shown(srcs['after'])}",
            "",
            common.md_table(
                [
                    f"1024x1024 {args.accel.upper()}",
                    "execute before",
                    "after",
                    "after/before",
                    "compile before",
                    "after",
                    "build before",
                    "after",
                ],
                rows,
            ),
        ]
    )
    shown = {k: _shown(v) for k, v in srcs.items()}
    name = "frames" if args.accel == "kd" else f"frames-{args.accel}"
    common.write_outputs(args.out, name, md, dict(srcs=shown, accel=args.accel, results=out))
    print(md)
    return out


if __name__ == "__main__":
    main()
