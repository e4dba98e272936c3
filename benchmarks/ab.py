"""Two jaxrt versions side by side: paired ratios that tell a few per cent apart.

Run it as ``python -m benchmarks.ab --before <worktree of the parent commit>/src`` (the
current checkout's ``src`` is ``--after``); ``--quick`` is a small smoke run.

This machine's speed drifts by up to 1.5x from one minute to the next, and the same program
timed in two processes has differed by 1.4x; two versions timed in turn inside one process,
on the same inputs, are what tells a few per cent apart. ``--before`` and ``--after`` name
two ``src`` folders (a ``git worktree`` of the commit before a change, and this checkout's by
default); each one's ``jaxrt`` package is copied under a name of its own and imported beside
the other.

What is timed, per scene (``--what``, any of):

* ``build``: ``jaxrt.build(scene, accel)``, the whole call (freeze included);
* ``intersect``: ``jaxrt.intersect`` of the camera rays in row order, one by one
  (``packet_width=1``, ``stats=False``), and of shadow rays from the camera hits to the
  first light (any hit), after a call that compiles;
* ``frame``: a ``prepare_render`` job's ``run()`` at ``--size`` (its ``execute``; compiled
  before the rounds, so compile time stays out);
* ``total``: the paper's total, ``jaxrt.build`` (wall) plus the frame's ``execute``, the tree
  built afresh every round (its programs compiled before the rounds, so that compile stays
  out): the speed-up of Table 2's totals.

``--fresh`` times whole frames in fresh processes instead (build, compile and ``--runs``
renders per process, the versions in the order before, after, after, before per scene), for
what one process hides: the compile, the build's wall time, memory layout from a cold start.

Each round times every version once, the order swapped every round. Reported: the medians,
their ratio, and the *paired* ratio (the median of the rounds' after / before ratios, with
its quartiles), and whether the two versions gave the same result (the tree's arrays, the
hits, the image). A benchmark measures; it never passes or fails on a time.

    git worktree add ../prev HEAD~1
    python -m benchmarks.ab --before ../prev/src --scenes balls --what build --rounds 20
    python -m benchmarks.ab --before ../prev/src --fresh --scenes ships,tree,balls
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from . import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LABELS = ("before", "after")
WHAT = ("build", "intersect", "frame", "total")


def load_versions(srcs: dict[str, str], into: str) -> dict:
    """Import each ``src``'s jaxrt as a package of its own name (``jaxrt_before``, ...),
    copied under ``into``."""
    sys.path.insert(0, into)
    mods = {}
    for label, src in srcs.items():
        name = f"jaxrt_{label}"
        shutil.copytree(os.path.join(src, "jaxrt"), os.path.join(into, name))
        mods[label] = importlib.import_module(name)
    return mods


class Case(NamedTuple):
    """A measure: ``call(label)`` runs it on one version; ``same(before, after)`` compares
    what the two returned; ``seconds(result)``, if given, is the figure (a frame's own
    execute time) instead of the call's wall time."""

    name: str
    call: Callable[[str], object]
    same: Callable[[object, object], bool]
    seconds: Callable[[object], float] | None = None


def _tree_hash(acc) -> str:
    h = hashlib.sha1()
    a = acc.arrays
    for x in (a.axis, a.split, a.child, a.count, a.leaf_prims):
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _same_hits(a, b) -> bool:
    return np.array_equal(a.t, b.t) and np.array_equal(a.prim, b.prim)


def _size_factor(scene_name: str, size_factor: int | None) -> int | None:
    return None if scene_name == "ships" else size_factor


def _cases(mods, scene_name: str, what: list[str], size: int, accel: str, sf=None) -> list[Case]:
    from .common import make_rays

    sf = _size_factor(scene_name, sf)
    scenes = {k: m.scenes.get(scene_name, size_factor=sf) for k, m in mods.items()}
    trees = {k: m.build(scenes[k], accel) for k, m in mods.items()}
    cases = []
    if "build" in what:
        cases.append(
            Case(
                "build",
                lambda k: mods[k].build(scenes[k], accel),
                lambda a, b: _tree_hash(a) == _tree_hash(b),
            )
        )
    if "intersect" in what:
        for kind in ("camera", "shadow"):
            o, d, kw = make_rays(scenes["after"], trees["after"], size, kind, 0)

            def call(k, o=o, d=d, kw=kw):
                return mods[k].intersect(trees[k], o, d, packet_width=1, stats=False, **kw)

            for k in mods:
                call(k)  # compile
            cases.append(Case(f"intersect {kind} rays one by one", call, _same_hits))
    if "frame" in what:
        jobs = {
            k: m.prepare_render(scenes[k], accel=trees[k], width=size, height=size, progress=False)
            for k, m in mods.items()
        }
        for job in jobs.values():
            job.compile()
        cases.append(
            Case(
                f"frame {size}x{size} (execute)",
                lambda k: jobs[k].run(),
                lambda a, b: np.array_equal(a.image, b.image),
                lambda result: float(result.timings["execute"]),
            )
        )
    if "total" in what:
        cases.append(_total_case(mods, scenes, accel, size))
    return cases


def _total_case(mods, scenes, accel: str, size: int) -> Case:
    """Build plus a frame's execute, the tree built afresh each call (see ``total``)."""

    def call(k):
        t0 = time.perf_counter()
        tree = mods[k].build(scenes[k], accel)
        built = time.perf_counter() - t0
        job = mods[k].prepare_render(scenes[k], accel=tree, width=size, height=size, progress=False)
        job.compile()  # the same shapes as the warm-up's: found compiled
        return built, job.run()

    for k in mods:
        call(k)  # compile
    return Case(
        f"total {size}x{size} (build + execute)",
        call,
        lambda a, b: np.array_equal(a[1].image, b[1].image),
        lambda out: out[0] + float(out[1].timings["execute"]),
    )


def run_case(case: Case, rounds: int) -> dict:
    times = {k: [] for k in LABELS}
    last = {}
    for r in range(rounds):
        for k in LABELS if r % 2 == 0 else LABELS[::-1]:
            t0 = time.perf_counter()
            last[k] = case.call(k)
            wall = time.perf_counter() - t0
            times[k].append(case.seconds(last[k]) if case.seconds else wall)
    ratios = [a / b for b, a in zip(times["before"], times["after"], strict=True)]
    med = {k: common.median(v) for k, v in times.items()}
    return dict(
        case=case.name,
        rounds=rounds,
        before=med["before"],
        after=med["after"],
        ratio_of_medians=med["after"] / med["before"],
        paired=common.median(ratios),
        paired_q1=float(np.quantile(ratios, 0.25)),
        paired_q3=float(np.quantile(ratios, 0.75)),
        same=bool(case.same(last["before"], last["after"])),
        times=times,
    )


def markdown(results: dict, shown: dict, args) -> str:
    rows = []
    for scene, rs in results.items():
        for r in rs:
            rows.append(
                [
                    scene,
                    r["case"],
                    common.fmt_s(r["before"], 3),
                    common.fmt_s(r["after"], 3),
                    f"{r['ratio_of_medians']:.3f}x",
                    f"**{r['paired']:.3f}x** ({r['paired_q1']:.3f}-{r['paired_q3']:.3f})",
                    r["rounds"],
                    "yes" if r["same"] else "**no**",
                ]
            )
    return "\n".join(
        [
            *common.header_lines(common.machine_info()),
            "",
            f"before: {shown['before']}, after: {shown['after']}; {args.accel.upper()}, "
            f"rays and frames at {args.size}x{args.size}, in one process, alternating.",
            "",
            common.md_table(
                [
                    "scene",
                    "measure",
                    "before s",
                    "after s",
                    "after/before (medians)",
                    "paired (quartiles)",
                    "rounds",
                    "same result",
                ],
                rows,
                ["---", "---"] + ["---:"] * 6,
            ),
        ]
    )


_FRAME = """
import json, sys, time, jaxrt
sf = int(sys.argv[5])
scene = jaxrt.scenes.get(sys.argv[1], size_factor=None if sf < 0 else sf)
t0 = time.perf_counter()
acc = jaxrt.build(scene, sys.argv[3])
build = time.perf_counter() - t0  # the whole of jaxrt.build, whatever each version counts
size = int(sys.argv[4])
job = jaxrt.prepare_render(scene, accel=acc, width=size, height=size, progress=False)
c = job.compile()
runs = [job.run().timings["execute"] for _ in range(int(sys.argv[2]))]
print(json.dumps(dict(build=build, compile=c, execute=runs)))
"""


def fresh_frame(src: str, scene: str, args) -> dict:
    """One fresh process of ``src``'s jaxrt: build, compile, ``args.runs`` renders."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "JAXRT_"))}
    env.update(PYTHONPATH=src, JAXRT_CACHE_DIR="")
    sf = _size_factor(scene, args.size_factor)
    argv = [sys.executable, "-c", _FRAME, scene, str(args.runs), args.accel, str(args.size)]
    argv.append(str(-1 if sf is None else sf))
    p = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        raise RuntimeError(f"{scene} with {src} failed:\n{p.stderr[-3000:]}")
    return json.loads([ln for ln in p.stdout.splitlines() if ln.startswith("{")][-1])


def fresh(srcs: dict, shown: dict, args) -> dict:
    """``--fresh``: frames in fresh processes, before/after then after/before per scene."""
    out: dict = {}
    for scene in args.scenes.split(","):
        for order in (LABELS, LABELS[::-1]):
            for label in order:
                r = fresh_frame(srcs[label], scene, args)
                out.setdefault(scene, {}).setdefault(label, []).append(r)
                print(scene, label, r, file=sys.stderr, flush=True)
    med, f = common.median, common.fmt_s
    rows = []
    for scene, d in out.items():
        ex = {k: med([x for r in v for x in r["execute"]]) for k, v in d.items()}
        cc = {k: med([r["compile"] for r in v]) for k, v in d.items()}
        bb = {k: med([r["build"] for r in v]) for k, v in d.items()}
        rows.append(
            [scene, f(ex["before"]), f(ex["after"]), common.fmt_ratio(ex["after"], ex["before"])]
            + [f(cc["before"]), f(cc["after"]), f(bb["before"]), f(bb["after"])]
        )
    head = [f"{args.size}x{args.size} {args.accel.upper()}", "execute before", "after"]
    head += ["after/before", "compile before", "after", "build before", "after"]
    md = "\n".join(
        [
            *common.header_lines(common.machine_info()),
            "",
            f"before: {shown['before']}, after: {shown['after']}; fresh processes, "
            f"medians of {args.runs} renders x 2 processes per version.",
            "",
            common.md_table(head, rows),
        ]
    )
    data = dict(srcs=shown, accel=args.accel, size=args.size, results=out)
    common.write_outputs(args.out, "frames" if args.accel == "kd" else "frames-bsp", md, data)
    print(md)
    return out


def main(argv=None) -> dict:
    from .common import src_commit

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", required=True, help="src of the version to compare against")
    p.add_argument("--after", default=os.path.join(ROOT, "src"))
    p.add_argument("--scenes", default=None, help="default balls,tree (--fresh: ships,tree,balls)")
    p.add_argument("--what", default="build,intersect", help=f"any of {','.join(WHAT)}")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--size", type=int, default=None, help="image side (1024; --quick 32)")
    p.add_argument("--fresh", action="store_true", help="frames in fresh processes")
    p.add_argument("--runs", type=int, default=2, help="--fresh: renders per process")
    p.add_argument("--size-factor", type=int, default=None, help="SPD size factor (balls, tree)")
    p.add_argument("--quick", action="store_true", help="smoke run: ships, 32x32, 2 rounds")
    p.add_argument("--accel", default="kd", choices=("kd", "bsp", "bvh"))
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = p.parse_args(argv)
    if args.quick:
        args.scenes = args.scenes or "ships"
        args.rounds, args.runs = min(args.rounds, 2), 1
    args.scenes = args.scenes or ("ships,tree,balls" if args.fresh else "balls,tree")
    args.size = args.size or (32 if args.quick else 1024)
    what = args.what.split(",")
    unknown = sorted(set(what) - set(WHAT))
    if unknown:
        p.error(f"unknown --what {', '.join(unknown)} (choose from {', '.join(WHAT)})")
    srcs = {"before": os.path.abspath(args.before), "after": os.path.abspath(args.after)}
    shown = {k: f"src at commit {src_commit(v) or 'unknown'}" for k, v in srcs.items()}
    if args.fresh:
        return fresh(srcs, shown, args)
    results = {}
    with tempfile.TemporaryDirectory(prefix="jaxrt-ab-") as tmp:
        mods = load_versions(srcs, tmp)
        for scene in args.scenes.split(","):
            results[scene] = []
            for case in _cases(mods, scene, what, args.size, args.accel, args.size_factor):
                r = run_case(case, max(1, args.rounds))
                results[scene].append(r)
                print(scene, {k: v for k, v in r.items() if k != "times"}, file=sys.stderr)
    md = markdown(results, shown, args)
    common.write_outputs(
        args.out,
        "ab",
        md,
        dict(srcs=shown, accel=args.accel, size=args.size, results=results),
    )
    print(md)
    return results


if __name__ == "__main__":
    main()
