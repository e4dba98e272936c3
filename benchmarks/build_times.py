"""Build times and tree statistics of the BSP and KD builders on the paper's scenes.

Usage: ``python -m benchmarks.build_times [--repeats 3] [--scenes balls tree ships]``

Prints a markdown table: the median build time over the repeats and the statistics of the last
build (nodes, leaves, empty leaves, depth, references per primitive, SAH cost with C_T = 15 and
C_I = 20), next to the paper's build times (Table 2).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

from jaxrt.builders import build_bsp, build_kd

from . import common

PAPER_BUILD = {
    ("ships", "bsp"): 0.01,
    ("ships", "kd"): 0.01,
    ("tree", "bsp"): 0.97,
    ("tree", "kd"): 2.22,
    ("balls", "bsp"): 0.70,
    ("balls", "kd"): 4.58,
}
SCENE_LABEL = {"balls": "balls (SF6)", "tree": "tree (SF11)", "ships": "ships"}


def load(name: str):
    import jaxrt.scenes as scenes

    return scenes.get(name)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", nargs="+", default=["balls", "tree", "ships"])
    ap.add_argument("--builders", nargs="+", default=["bsp", "kd"], choices=["bsp", "kd"])
    args = ap.parse_args(argv)
    builders = {"bsp": build_bsp, "kd": build_kd}
    info = common.git_commit()
    print(
        f"<!-- {platform.processor() or platform.machine()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {info['commit']}"
        f"{' (dirty)' if info['dirty'] else ''}, median of {args.repeats} -->"
    )
    print(
        "| scene | prims | tree | build s (median) | paper s | nodes | leaves | empty | depth "
        "| refs/prim | SAH cost |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.scenes:
        scene = load(name)
        for kind in args.builders:
            times, tree = [], None
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                tree = builders[kind](scene)
                times.append(time.perf_counter() - t0)
            s = tree.stats
            print(
                f"| {SCENE_LABEL.get(name, name)} | {s.primitives} | {kind.upper()} "
                f"| {statistics.median(times):.2f} "
                f"| {PAPER_BUILD.get((name, kind), float('nan')):.2f} "
                f"| {s.nodes} | {s.leaves} | {s.empty_leaves} | {s.depth} "
                f"| {s.references_per_primitive:.2f} | {s.sah_cost:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
