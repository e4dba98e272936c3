"""The paper's Table 2 on this machine: build, compile, render and total times of BSP, KD, BVH
and brute force on ships, tree and balls, with ray counts, traversal statistics, tree statistics and
an Embree yardstick.

Usage::

    python -m benchmarks.table2 [--scenes ships tree balls] [--size 1024] [--repeats 3]
        [--quick] [--out DIR] [--no-embree] [--none-fraction F] [--max-render-seconds S]
        [--no-cache-probe] [--cache-dir DIR] [--builds-only]

What is measured (see ``benchmarks/common.py`` for the timing rules):

* build: median over ``repeats`` of ``jaxrt.build(scene, accel)`` (its ``build_seconds``);
* compile: the first render's ``timings["compile"]`` in this process (cold), plus a cold and a
  warm persistent-cache figure, each from a fresh subprocess sharing one temporary
  ``jax_compilation_cache_dir`` (the subprocess stops the render right after compiling);
* render: median of ``repeats`` renders' ``timings["execute"]`` after the compiling one (fewer
  repeats when one render takes more than ``--max-render-seconds / repeats``; the JSON records
  how many);
* total = build + render, as in the paper (compile not included; it is listed separately);
* no tree: brute force on a smaller image of the same camera (a uniform subsample of the pixels,
  ``--none-fraction`` of them), execute time scaled by the pixel ratio;
* rays per kind, Mrays/s (all rays / execute), mean interior nodes, leaves, primitive tests and
  loop iterations per ray of each kind, tree statistics;
* Embree: see ``benchmarks/embree.py``.

Outputs: DIR/table2.md, DIR/table2.json, DIR/render_times.png. Default DIR: bench_out.

``--builds-only`` times the builds instead: ``jaxrt.builders.build_bsp``, ``build_kd`` and
``build_bvh`` on the whole scene alone, and ``jaxrt.build`` (builder and freeze, the build
column above), each build in a fresh process, medians of ``--repeats`` rounds in which the
builders take turns; beside the paper's build times, with each tree's statistics:
DIR/builds.md and DIR/builds.json.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from jaxrt import COUNTERS

from . import common
from .common import PAPER_NONE_TEXT, PAPER_TABLE2, fmt_ratio, fmt_s, md_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

ACCELS = ("bsp", "kd", "bvh")
#: Column headings of the traversal counters (jaxrt.COUNTERS) where the name alone is terse.
COUNTER_LABELS = {"interior": "interior nodes", "tests": "primitive tests"}


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=None, choices=["ships", "tree", "balls"])
    ap.add_argument("--size", type=int, default=None, help="image width = height (1024)")
    ap.add_argument("--repeats", type=int, default=None, help="builds and steady renders (3)")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: balls at size factor 1, 32x32, 1 repeat, no compile probe; "
        "Embree on tree at size factor 1",
    )
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--no-embree", action="store_true")
    ap.add_argument(
        "--none-fraction",
        type=float,
        default=None,
        help="pixel fraction for brute force (default: from --none-budget)",
    )
    ap.add_argument(
        "--none-budget",
        type=float,
        default=6e7,
        help="default brute-force subsample: about budget/primitives pixels "
        "(at least 8x8); 6e7 keeps each scene near a minute here",
    )
    ap.add_argument(
        "--max-render-seconds",
        type=float,
        default=150.0,
        help="time allowed for the steady-state repeats of one (scene, accel)",
    )
    ap.add_argument(
        "--no-cache-probe",
        action="store_true",
        help="skip the subprocess cold/warm persistent-cache compile figures",
    )
    ap.add_argument(
        "--cache-dir",
        default=None,
        help="enable JAX's persistent cache in this process too (compile figures "
        "are then warm when the cache already holds them)",
    )
    ap.add_argument("--max-depth", type=int, default=3)
    ap.add_argument("--builds-only", action="store_true", help="time the builders alone")
    args = ap.parse_args(argv)
    q = args.quick
    args.scenes = args.scenes or (["balls"] if q else ["ships", "tree", "balls"])
    args.size = args.size or (32 if q else 1024)
    args.repeats = args.repeats if args.repeats is not None else (1 if q else 3)
    if q and args.none_fraction is None:
        args.none_fraction = 0.25
    args.size_factor = 1 if q else None
    if q:
        args.no_cache_probe = True
    return args


def run_scene(name, args, log) -> dict:
    sf = args.size_factor if name != "ships" else None
    scene = common.get_scene(name, sf)
    W = H = args.size
    rec = dict(
        scene=name,
        size_factor=sf,
        triangles=scene.num_triangles,
        spheres=scene.num_spheres,
        lights=scene.num_lights,
        primitives=scene.num_primitives,
        width=W,
        height=H,
        max_depth=args.max_depth,
        shadows=True,
        accels={},
    )
    trees = {}
    for accel in ACCELS:
        times, tree = common.build_times(scene, accel, args.repeats)
        trees[accel] = tree
        log(f"  {name} {accel}: build {common.median(times):.3f} s (median of {len(times)})")
        r = common.timed_render(
            scene,
            tree,
            W,
            H,
            repeats=args.repeats,
            max_seconds=args.max_render_seconds,
            max_depth=args.max_depth,
        )
        r["build_times"] = times
        r["build"] = common.median(times)
        r["total"] = r["build"] + r["execute"]
        r["tree"] = common.tree_summary(tree.stats)
        rec["accels"][accel] = r
        log(
            f"  {name} {accel}: compile {r['compile']:.1f} s, execute {r['execute']:.2f} s "
            f"(median of {r['repeats']}), {r['mrays_per_s']:.3f} Mrays/s"
        )
    fraction = args.none_fraction or min(1.0, args.none_budget / (scene.num_primitives * W * H))
    r = common.brute_force(scene, W, H, fraction, max_depth=args.max_depth)
    r["build"] = 0.0
    r["total"] = r["execute"]
    rec["accels"]["none"] = r
    log(
        f"  {name} none: {r['sub_width']}x{r['sub_height']} pixels, execute "
        f"{r['sub_execute']:.2f} s -> extrapolated {fmt_s(r['execute'])}"
    )
    if not args.no_cache_probe:
        log(f"  {name}: persistent-cache compile probe (2 subprocesses)")
        rec["compile_probe"] = common.compile_probe(
            name, sf, W, H, list(ACCELS), max_depth=args.max_depth
        )
    # Embree sees triangles only: run it where they are most of the scene (tree, ships).
    mostly_triangles = scene.num_triangles >= 0.5 * scene.num_primitives
    if mostly_triangles and not args.no_embree and args.embree_ok and not args.quick:
        log(f"  {name}: Embree comparison")
        rec["embree"] = _embree(scene, W, H, args, trees.get("kd"))
    rec["paper"] = PAPER_TABLE2.get(name)
    return rec


def _embree(scene, W, H, args, tree=None):
    from . import embree

    try:
        return embree.compare(scene, W, H, repeats=args.repeats, tree=tree)
    except Exception as e:  # a yardstick failing must not lose the run
        return dict(error=f"{type(e).__name__}: {e}")


def markdown(data) -> str:
    info = data["machine"]
    a = data["args"]
    out = ["# Table 2 on this machine", ""] + common.header_lines(info) + [""]
    out.append(
        f"Images {a['size']}x{a['size']}, {a['max_depth']} reflection levels, shadow rays. "
        f"Build: median of {a['repeats']} `jaxrt.build`. Render: median of the steady-state "
        "renders' `execute` (after the compiling render; repeats per row below). "
        "Total = build + render (compile excluded, as the paper has no compile). "
        "No tree: brute force on a smaller image of the same camera "
        f"({_none_size(data)}; a uniform subsample of the pixel directions), execute "
        "time scaled by the pixel ratio."
    )
    out.append("")
    rows = []
    for s in data["scenes"]:
        A = s["accels"]
        p = s.get("paper") or {}
        label = s["scene"] + (f" (SF {s['size_factor']})" if s["size_factor"] else "")
        ours = [A[acc][what] for what in ("build", "execute", "total") for acc in ACCELS]
        ours.append(A["none"]["execute"])
        # The paper has BSP and KD only.
        paper = [
            p.get(f"{what}_{acc}") if acc != "bvh" else None
            for what in ("build", "render", "total")
            for acc in ACCELS
        ]
        paper.append(p.get("none"))
        n = 3 * len(ACCELS)
        rows.append(
            [f"{label}: ours", *(fmt_s(x) for x in ours[:n]), fmt_s(ours[n]) + " (extrap.)"]
        )
        if p:
            rows.append(
                [
                    f"{label}: paper",
                    *(fmt_s(x) if x is not None else "-" for x in paper[:n]),
                    PAPER_NONE_TEXT.get(s["scene"], fmt_s(paper[n])),
                ]
            )
            rows.append(
                [
                    f"{label}: ours/paper",
                    *(
                        fmt_ratio(x, y) if y is not None else "-"
                        for x, y in zip(ours, paper, strict=True)
                    ),
                ]
            )
    heads = [f"{what} {acc.upper()}" for what in ("build", "render", "total") for acc in ACCELS]
    out.append(md_table(["scene", *heads, "no tree"], rows))
    out += ["", "## Compile and execute (seconds)", ""]
    rows = []
    for s in data["scenes"]:
        probe = s.get("compile_probe") or {}
        for acc in (*ACCELS, "none"):
            r = s["accels"][acc]
            pr = probe.get(acc, {})
            size = f"{r.get('sub_width', r['width'])}x{r.get('sub_height', r['height'])}"
            rows.append(
                [
                    s["scene"],
                    acc,
                    size,
                    fmt_s(r["compile"]),
                    fmt_s(pr.get("cold_subprocess")),
                    fmt_s(pr.get("warm_cache")),
                    fmt_s(r["first_execute"]),
                    fmt_s(r.get("sub_execute", r["execute"])),
                    r["repeats"] or "1 (first)",
                    f"{r['mrays_per_s']:.3f}",
                ]
            )
    out.append(
        md_table(
            [
                "scene",
                "accel",
                "image",
                "compile (cold, in process)",
                "compile (cold, subprocess)",
                "compile (warm persistent cache)",
                "first execute",
                "steady execute (median)",
                "repeats",
                "Mrays/s",
            ],
            rows,
            ["---", "---", "---"] + ["---:"] * 7,
        )
    )
    out += [
        "",
        "Warm cache: a fresh process whose `jax_compilation_cache_dir` already holds the "
        "executable (the render's compile interval still includes tracing and lowering). "
        "Brute force rows: image = the subsample actually rendered, execute not "
        "extrapolated here.",
        "",
    ]
    out += ["## Rays cast per kind and throughput", ""]
    kinds = ["primary"] + [f"reflection{k}" for k in range(1, a["max_depth"] + 1)] + ["shadow"]
    rows = []
    for s in data["scenes"]:
        for acc in (*ACCELS, "none"):
            r = s["accels"][acc]
            pk = r["per_kind"]
            note = f" (of {r['sub_width']}x{r['sub_height']})" if acc == "none" else ""
            rows.append(
                [
                    s["scene"],
                    acc + note,
                    *(pk.get(k, {}).get("rays", 0) for k in kinds),
                    r.get("sub_rays", r["rays"]),
                    f"{r['mrays_per_s']:.3f}",
                ]
            )
    out.append(
        md_table(
            ["scene", "accel", *kinds, "all rays", "Mrays/s"],
            rows,
            ["---", "---"] + ["---:"] * (len(kinds) + 2),
        )
    )
    out += ["", "## Traversal statistics: mean per ray of each kind", ""]
    rows = []
    for s in data["scenes"]:
        for acc in (*ACCELS, "none"):
            for k in kinds:
                d = s["accels"][acc]["per_kind"].get(k)
                if not d or not d["rays"]:
                    continue
                rows.append(
                    [
                        s["scene"],
                        acc,
                        k,
                        d["rays"],
                        *(f"{d[f'mean_{c}']:.1f}" for c in COUNTERS),
                    ]
                )
    out.append(
        md_table(
            [
                "scene",
                "accel",
                "ray kind",
                "rays",
                *(COUNTER_LABELS.get(c, c) for c in COUNTERS),
            ],
            rows,
            ["---", "---", "---"] + ["---:"] * (1 + len(COUNTERS)),
        )
    )
    out += [
        "",
        "Shadow: one ray per light facing the surface, from every hit of every level; "
        "counters summed over lights and levels. Brute force: tests = padded primitive "
        "table rows per live ray.",
        "",
    ]
    out += ["## Tree statistics", ""]
    rows = []
    for s in data["scenes"]:
        for acc in ACCELS:
            t = s["accels"][acc]["tree"]
            rows.append(
                [
                    s["scene"],
                    s["primitives"],
                    acc,
                    t["nodes"],
                    t["leaves"],
                    t["empty_leaves"],
                    t["depth"],
                    f"{t['references_per_primitive']:.2f}",
                    f"{t['sah_cost']:.1f}",
                    fmt_s(s["accels"][acc]["build"], 3),
                ]
            )
    out.append(
        md_table(
            [
                "scene",
                "prims",
                "tree",
                "nodes",
                "leaves",
                "empty leaves",
                "depth",
                "refs/prim",
                "SAH cost",
                "build s",
            ],
            rows,
            ["---", "---:", "---"] + ["---:"] * 7,
        )
    )
    em = [(s["scene"], s["embree"]) for s in data["scenes"] if "embree" in s]
    out += ["", "## Embree yardstick (embreex) on the same rays", ""]
    if not em:
        out.append(data.get("embree_note", "Not run."))
    if em:
        from .embree import markdown

        out.append(markdown(em))
        out += [
            "",
            "Primary: every pixel, tile order; jaxrt = `jaxrt.intersect(kd, ..., "
            "packet_width=64)` (host arrays in and out, compile excluded). Shadow: from each "
            "light to Embree's primary hit points facing it, t_max = 0.9999 x distance, "
            "any-hit; jaxrt `any_hit=True, packet_width=64`. Medians of "
            f"{a['repeats']} runs. Ships: its triangles only (spheres dropped on both sides).",
        ]
    return "\n".join(out)


def _none_size(data):
    parts = []
    for s in data["scenes"]:
        r = s["accels"]["none"]
        parts.append(
            f"{s['scene']}: {r['sub_width']}x{r['sub_height']}, fraction {r['fraction']:.3g}"
        )
    return "; ".join(parts) or "?"


def plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [s["scene"] for s in data["scenes"]]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    w = 0.2
    bars = [(acc, acc.upper()) for acc in ACCELS] + [("none", "no tree (extrapolated)")]
    for i, (acc, label) in enumerate(bars):
        vals = [s["accels"][acc]["execute"] for s in data["scenes"]]
        ax.bar(x + (i - 1.5) * w, vals, w, label=label, hatch="//" if acc == "none" else None)
    for i, key in enumerate(["render_bsp", "render_kd", None, "none"]):
        if key is None:  # (the paper has no BVH)
            continue
        pv = [(s.get("paper") or {}).get(key) for s in data["scenes"]]
        ax.scatter(
            x + (i - 1.5) * w,
            [v if v else np.nan for v in pv],
            marker="_",
            s=300,
            color="k",
            zorder=3,
            label="paper" if i == 0 else None,
        )
    ax.set_yscale("log")
    ax.set_xticks(x, names)
    ax.set_ylabel("render time, s (log)")
    a = data["args"]
    ax.set_title(f"jaxrt render time, {a['size']}x{a['size']}, depth {a['max_depth']}, shadows")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


#: The builders of ``--builds-only``, by accelerator.
BUILDERS = ("bsp", "kd", "bvh")


def build_worker(name: str, size_factor, kind: str, freeze: bool) -> float:
    """One build in this process, as ``--builds-only`` times it: the builder alone
    (``jaxrt.builders``), or ``jaxrt.build``'s ``build_seconds`` (builder and freeze)."""
    import jaxrt

    scene = common.get_scene(name, size_factor)
    if freeze:
        return jaxrt.build(scene, kind).stats.build_seconds
    build = _builder(kind)
    t0 = time.perf_counter()
    build(scene)
    return time.perf_counter() - t0


def _builder(kind: str):
    """``jaxrt.builders.build_<kind>``."""
    from jaxrt import builders

    return getattr(builders, f"build_{kind}")


def _fresh_build(name: str, size_factor, kind: str, freeze: bool) -> float:
    """:func:`build_worker` in a fresh Python process: the build's first touch of its memory
    counted, as in a render's own process (a second build in one process reuses the pages
    the first one freed, up to 1.4x faster here)."""
    code = (
        "import sys; from benchmarks.table2 import build_worker; "
        f"print(build_worker({name!r}, {size_factor!r}, {kind!r}, {freeze!r}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return float(out.stdout.split()[-1])


def builds(args) -> dict:
    """``--builds-only``: each builder on each scene, each build in a fresh process, the
    builders taking turns in each of ``args.repeats`` rounds; timed alone and with the freeze
    (``jaxrt.build``), medians."""
    rows, recs = [], []
    for name in args.scenes:
        sf = args.size_factor if name != "ships" else None
        times = {(k, f): [] for k in BUILDERS for f in (False, True)}
        for _ in range(args.repeats):
            for kind in BUILDERS:
                for freeze in (False, True):
                    times[kind, freeze].append(_fresh_build(name, sf, kind, freeze))
        scene = common.get_scene(name, sf)
        for kind in BUILDERS:
            tree = _builder(kind)(scene)
            st = common.tree_summary(tree.stats)
            alone, frozen = times[kind, False], times[kind, True]
            paper = PAPER_TABLE2.get(name, {}).get(f"build_{kind}") if sf is None else None
            recs.append(
                dict(
                    scene=name, size_factor=sf, accel=kind, times=alone, with_freeze=frozen, tree=st
                )
            )
            rows.append(
                [name, tree.stats.primitives, kind.upper(), fmt_s(common.median(alone))]
                + [fmt_s(common.median(frozen)), fmt_s(paper) if paper else "", st["nodes"]]
                + [st["leaves"], st["empty_leaves"], st["depth"]]
                + [f"{st['references_per_primitive']:.2f}", f"{st['sah_cost']:.1f}"]
            )
            print(
                f"  {name} {kind}: builder {common.median(alone):.3f} s, "
                f"with freeze {common.median(frozen):.3f} s",
                file=sys.stderr,
            )
    head = ["scene", "prims", "tree", "builder s", "with freeze s", "paper s", "nodes", "leaves"]
    head += ["empty", "depth", "refs/prim", "SAH cost"]
    info = common.machine_info()
    md = "\n".join(
        [
            "# Builds (`jaxrt.builders` alone, and `jaxrt.build` with the freeze)",
            "",
            *common.header_lines(info),
            "",
            f"Medians of {args.repeats} rounds; in each round every builder once alone and once "
            "through `jaxrt.build` (its `build_seconds`: builder and freeze), each build in a "
            "fresh process.",
            "",
            md_table(head, rows),
            "",
        ]
    )
    data = dict(machine=info, repeats=args.repeats, builds=recs)
    common.write_outputs(args.out, "builds", md, data)
    print(md)
    return data


def main(argv=None) -> dict:
    args = parse(argv)
    if args.builds_only:
        return builds(args)
    if args.cache_dir:
        common.enable_persistent_cache(args.cache_dir)
    from . import embree

    args.embree_ok = embree.available()
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    info = common.machine_info()
    t0 = time.perf_counter()
    # The output folder is left out of the record (a path of the machine it ran on).
    data = dict(machine=info, args={k: v for k, v in vars(args).items() if k != "out"}, scenes=[])
    if args.no_embree:
        data["embree_note"] = "Skipped (--no-embree)."
    elif not args.embree_ok:
        data["embree_note"] = "Skipped: embreex is not installed (pip install -e .[bench])."
    for name in args.scenes:
        log(f"scene {name}")
        data["scenes"].append(run_scene(name, args, log))
    if args.quick and args.embree_ok and not args.no_embree:
        log("Embree comparison (quick: tree at size factor 1)")
        sc = common.get_scene("tree", 1)
        data["quick_embree"] = _embree(sc, args.size, args.size, args)
    data["wall_seconds"] = time.perf_counter() - t0
    md = markdown(data)
    if "quick_embree" in data:
        md += "\n\n" + _quick_embree_md(data["quick_embree"])
    common.write_outputs(args.out, "table2", md, data)
    plot(data, os.path.join(args.out, "render_times.png"))
    print(md)
    return data


def _quick_embree_md(e):
    if "error" in e:
        return f"Embree (quick, tree SF 1): error {e['error']}"
    rows = [
        [
            k,
            d["count"],
            f"{d['embree_1t_mrays']:.3f}",
            f"{d['embree_2t_mrays']:.3f}",
            f"{d['jaxrt_mrays']:.4f}",
            d["hit_miss_disagree"],
            d["prim_disagree"],
        ]
        for k, d in e["rays"].items()
    ]
    return "Embree (quick, tree SF 1):\n\n" + md_table(
        ["rays", "count", "Embree 1t", "Embree 2t", "jaxrt", "hit/miss disagree", "prim disagree"],
        rows,
    )


if __name__ == "__main__":
    main()
