"""Time to first picture: what a new user waits for, each figure in fresh processes.

* ``import``: wall clock of ``python -c "import jaxrt"``;
* ``cli cold`` / ``cli warm``: wall clock of ``jaxrt render scenes/shapes.nff --size 128x128
  --no-progress`` with an empty persistent compile cache, then again with the cache it filled;
* ``second scene``: in one process (no persistent cache), after a first render of
  ``shapes.nff``, the compile of a second scene of the same primitive kinds (triangles), one
  within the padded sizes of small scenes and one beyond them (another size bucket);
* ``frame cold`` / ``frame warm``: ``prepare_render(...).compile()`` of a full 1024x1024
  frame (depth 3, shadows) in a fresh process, with an empty cache and with the one it filled
  (``--repeats`` pairs, each with a cache of its own);
* ``frames`` (``--frames``): the steady-state execute time of the paper's three scenes at
  1024x1024 (KD; compile excluded), so that no change trades frame speed away unseen.

``--src`` measures another checkout's ``src`` (e.g. a ``git worktree`` of the commit before a
change) with the same interpreter, so that two versions are compared in one run. Medians of
``--repeats`` runs. A benchmark measures; it never passes or fails on a time.

    python -m benchmarks.startup --src /tmp/prev/src --label before
    python -m benchmarks.startup --label after --frames
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from . import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Second scenes after shapes.nff (57 triangles), triangles only like it: the SPD tree at size
# factor 7 (11,222 triangles: in the padded sizes of small scenes, accel.SMALL_SCENE, since
# they grew from 4,096 to 65,536; before, size factor 3 was the small one) and 11 (180,182:
# beyond them, another bucket of primitives, nodes and leaf references).
SECOND_SCENES = {"small": ("tree", 7), "large": ("tree", 11)}

_COMPILE_SECOND = """
import json, time, jaxrt
first = jaxrt.load("scenes/shapes.nff")
job = jaxrt.prepare_render(first, width=128, height=128, progress=False)
a = job.compile(); job.run()
second = jaxrt.scenes.get({name!r}, size_factor={sf})
acc = jaxrt.build(second, "kd")
job = jaxrt.prepare_render(second, accel=acc, width=128, height=128, progress=False)
print(json.dumps(dict(first=a, second=job.compile(), primitives=second.num_primitives)))
"""

_COMPILE_FRAME = """
import json, jaxrt
scene = jaxrt.scenes.get({name!r})
acc = jaxrt.build(scene, "kd")
job = jaxrt.prepare_render(scene, accel=acc, width=1024, height=1024, progress=False)
print(json.dumps(dict(compile=job.compile())))
"""

_FRAMES = """
import json, jaxrt
out = {{}}
for name in ("ships", "tree", "balls"):
    scene = jaxrt.scenes.get(name)
    acc = jaxrt.build(scene, "kd")
    job = jaxrt.prepare_render(scene, accel=acc, width=1024, height=1024, progress=False)
    c = job.compile()
    runs = [job.run().timings["execute"] for _ in range({repeats})]
    out[name] = dict(build=acc.stats.build_seconds, compile=c, execute=sorted(runs))
print(json.dumps(out))
"""


def _env(src: str, cache: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "JAXRT_"))}
    env["PYTHONPATH"] = src
    env["JAXRT_CACHE_DIR"] = cache or ""
    return env


def _run(args: list[str], src: str, cache: str | None, timeout: int = 1800):
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        env=_env(src, cache),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:3])}... failed:\n{p.stderr[-3000:]}")
    return wall, p.stdout


def _json_line(stdout: str) -> dict:
    return json.loads([ln for ln in stdout.splitlines() if ln.startswith("{")][-1])


def measure(src: str, repeats: int, frames: bool, log) -> dict:
    out: dict = {}
    log("import jaxrt")
    out["import"] = [_run(["-c", "import jaxrt"], src, None)[0] for _ in range(repeats)]
    cold, warm = [], []
    with tempfile.TemporaryDirectory(prefix="jaxrt-startup-") as tmp:
        image = os.path.join(tmp, "shapes.exr")
        cli = ["-m", "jaxrt", "render", "scenes/shapes.nff", "--size", "128x128"]
        cli += ["--no-progress", "-o", image]
        for i in range(repeats):
            log(f"cli cold/warm {i + 1}/{repeats}")
            cache = os.path.join(tmp, f"cache{i}")
            cold.append(_run(cli, src, cache)[0])
            warm.append(_run(cli, src, cache)[0])
        out["cli_cold"], out["cli_warm"] = cold, warm
        for which, (name, sf) in SECOND_SCENES.items():
            log(f"second scene, {which}")
            code = _COMPILE_SECOND.format(name=name, sf=sf)
            runs = [_json_line(_run(["-c", code], src, None)[1]) for _ in range(repeats)]
            out[f"second_{which}"] = runs
        for name in ("tree", "balls"):
            code = _COMPILE_FRAME.format(name=name)
            cold, warm = [], []
            for i in range(repeats):
                log(f"frame compile {name} {i + 1}/{repeats}")
                cache = os.path.join(tmp, f"frame-{name}-{i}")
                cold.append(_json_line(_run(["-c", code], src, cache)[1])["compile"])
                warm.append(_json_line(_run(["-c", code], src, cache)[1])["compile"])
            out[f"frame_cold_{name}"], out[f"frame_warm_{name}"] = cold, warm
    if frames:
        log("frames")
        out["frames"] = _json_line(_run(["-c", _FRAMES.format(repeats=repeats)], src, None)[1])
    return out


def src_commit(src: str) -> str | None:
    """The commit of the checkout that holds ``src`` (the one measured), '+' if modified."""

    def git(*args):
        p = subprocess.run(["git", *args], cwd=src, capture_output=True, text=True, timeout=30)
        return p.stdout.strip() if p.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", ".")
    return None if commit is None else commit + ("+" if dirty else "")


def _runs(x) -> list:
    """A figure's runs (results written before 2026-12-13 hold one number, not a list)."""
    return x if isinstance(x, list) else [x]


def report(label: str, src: str, r: dict) -> str:
    med = common.median
    where = os.path.relpath(src, ROOT) if src.startswith(ROOT) else "another checkout's src"
    lines = [
        f"### {label} (`{where}` at commit {r.get('src_commit') or 'unknown'})",
        "",
        common.md_table(
            ["figure", "median s", "runs"],
            [
                ["`python -c 'import jaxrt'`", common.fmt_s(med(r["import"])), len(r["import"])],
                [
                    "CLI 128x128 shapes.nff, empty cache",
                    common.fmt_s(med(r["cli_cold"])),
                    len(r["cli_cold"]),
                ],
                [
                    "CLI 128x128 shapes.nff, warm cache",
                    common.fmt_s(med(r["cli_warm"])),
                    len(r["cli_warm"]),
                ],
                *(
                    [
                        f"then a second scene in the same process, {r[k][0]['primitives']:,}"
                        " triangles: its compile",
                        common.fmt_s(med([x["second"] for x in r[k]])),
                        len(r[k]),
                    ]
                    for k in ("second_small", "second_large")
                ),
                *(
                    [f"full frame compile, {name}, {how}", common.fmt_s(med(runs)), len(runs)]
                    for name in ("tree", "balls")
                    for how, runs in (
                        ("cold", _runs(r[f"frame_cold_{name}"])),
                        ("warm cache", _runs(r[f"frame_warm_{name}"])),
                    )
                ),
            ],
        ),
    ]
    if "frames" in r:
        rows = [
            [
                name,
                common.fmt_s(f["build"]),
                common.fmt_s(f["compile"]),
                common.fmt_s(med(f["execute"])),
            ]
            for name, f in r["frames"].items()
        ]
        lines += ["", common.md_table(["1024x1024 KD frame", "build", "compile", "execute"], rows)]
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--src", default=os.path.join(ROOT, "src"), help="the jaxrt src to measure")
    p.add_argument("--label", default="this checkout")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--frames", action="store_true", help="also time full frames (minutes)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = p.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    src = os.path.abspath(args.src)
    r = measure(src, args.repeats, args.frames, log)
    r["src_commit"] = src_commit(src)
    md = "\n".join([*common.header_lines(common.machine_info()), "", report(args.label, src, r)])
    stem = "startup-" + "".join(c if c.isalnum() else "-" for c in args.label)
    shown = os.path.relpath(src, ROOT) if src.startswith(ROOT) else "another checkout's src"
    common.write_outputs(args.out, stem, md, dict(label=args.label, src=shown, results=r))
    print(md)
    return r


if __name__ == "__main__":
    main()
