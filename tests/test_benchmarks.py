"""Smoke tests of the benchmark commands in --quick mode: they run, write their outputs, and the
JSON holds the expected keys with positive times. No test depends on how fast anything is."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("matplotlib")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    # Both commands render balls at 32x32: a shared persistent cache saves the second compile.
    return str(tmp_path_factory.mktemp("jax_cache"))


def _run(module, out, cache):
    cmd = [sys.executable, "-m", module, "--quick", "--out", str(out), "--cache-dir", cache]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def _positive(x):
    return isinstance(x, (int, float)) and x > 0


def test_table2_quick(tmp_path, cache_dir):
    p = _run("benchmarks.table2", tmp_path, cache_dir)
    for name in ("table2.md", "table2.json", "render_times.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "table2.json").read_text())
    assert {"machine", "args", "scenes"} <= set(data)
    assert data["machine"]["cores"] >= 1 and data["machine"]["jax"]
    assert data["scenes"], "no scene measured"
    for s in data["scenes"]:
        assert set(s["accels"]) == {"bsp", "kd", "none"}
        for acc in ("bsp", "kd"):
            r = s["accels"][acc]
            assert r["build"] >= 0 and _positive(r["execute"]) and r["compile"] >= 0
            assert r["total"] >= r["execute"]
            assert _positive(r["rays"]) and _positive(r["mrays_per_s"])
            assert {"primary", "shadow"} <= set(r["per_kind"])
            assert r["per_kind"]["primary"]["rays"] == s["width"] * s["height"]
            assert {"nodes", "leaves", "depth", "references_per_primitive", "sah_cost"} <= set(
                r["tree"]
            )
        none = s["accels"]["none"]
        assert _positive(none["execute"]) and 0 < none["fraction"] <= 1
        assert none["execute"] >= none["sub_execute"]
        assert s["paper"]["render_kd"] == 12.13 or s["scene"] != "balls"
    assert "| scene | build BSP" in p.stdout
    if "quick_embree" in data and "error" not in data["quick_embree"]:
        prim = data["quick_embree"]["rays"]["primary"]
        assert _positive(prim["embree_1t_mrays"]) and _positive(prim["jaxrt_mrays"])
        assert prim["hit_miss_disagree"] >= 0


def test_scaling_quick(tmp_path, cache_dir):
    _run("benchmarks.scaling", tmp_path, cache_dir)
    for name in ("scaling.md", "scaling.json", "scaling.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "scaling.json").read_text())
    assert {"machine", "args", "points"} <= set(data)
    assert len(data["points"]) >= 2
    for p in data["points"]:
        assert _positive(p["primitives"])
        for acc in ("bsp", "kd", "none"):
            assert _positive(p["accels"][acc]["execute"]), (p["scene"], acc)
            # each point's own process: at least the interpreter and JAX
            assert p["accels"][acc]["peak_rss"] > 2**24, (p["scene"], acc)
        for acc in ("bsp", "kd"):
            assert p["accels"][acc]["build"] >= 0
    md = (tmp_path / "scaling.md").read_text()
    assert "peak RSS KD GiB" in md and "peak RSS no tree GiB" in md


def test_scaling_plot_has_memory_panel(tmp_path):
    pytest.importorskip("matplotlib")
    sys.path.insert(0, ROOT)
    from benchmarks import scaling

    rec = dict(build=0.1, execute=1.0, peak_rss=2**30, extrapolated=True)
    point = dict(scene="balls", size_factor=1, primitives=12, accels={})
    point["accels"] = {"bsp": dict(rec), "kd": dict(rec), "none": {"error": "refused"}}
    big = dict(point, size_factor=2, primitives=93)
    scaling.plot({"args": {"size": 32}, "points": [point, big]}, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 0
    assert [t for t, *_ in scaling.PANELS] == [
        "build time",
        "render time, {size}^2 px",
        "peak memory (RSS)",
    ]


def test_subsample_keeps_aspect_and_fraction():
    sys.path.insert(0, ROOT)
    from benchmarks.common import fmt_s, subsample_size

    assert subsample_size(1024, 1024, 1 / 1024) == (32, 32)
    assert subsample_size(1024, 512, 0.25) == (512, 256)
    assert subsample_size(16, 16, 1e-9) == (8, 8)
    assert fmt_s(13 * 3600 + 46 * 60) == "13 h 46 min"
    assert fmt_s(4.58) == "4.58"


def test_variants_quick(tmp_path):
    from benchmarks.variants import PACKET_MODES

    cmd = [sys.executable, "-m", "benchmarks.variants", "--quick", "--out", str(tmp_path)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    data = json.loads((tmp_path / "variants.json").read_text())
    assert data["machine"]["commit"] and data["machine"]["date"]  # provenance
    assert [r["devices"] for r in data["devices"]] == [1, 1, len(os.sched_getaffinity(0))]
    assert all(_positive(r["mrays_per_s"]) for r in data["devices"])
    rows = data["secondary"]
    by_scene = {}
    for r in rows:
        by_scene.setdefault(r["scene"], []).append(r)
    assert len(by_scene) == 1  # --quick measures one scene
    for scene_rows in by_scene.values():
        assert {r["mode"] for r in scene_rows} == set(PACKET_MODES)
        # Every mode traces the same rays: only how they are grouped differs.
        assert (
            len({(r["reflection_rays"], r["shadow_rays"], r["all_rays"]) for r in scene_rows}) == 1
        )
        assert scene_rows[0]["shadow_rays"] > 0 and all(_positive(r["seconds"]) for r in scene_rows)
    assert any(r["reflection_rays"] > 0 for r in rows)


def test_lanes_small(tmp_path):
    """The lane figures hold together: utilisation in (0, 1], per ray every packet's steps are
    its ray's live iterations, and wider packets take at least as many steps as a ray's."""
    cmd = [sys.executable, "-m", "benchmarks.lanes", "--scene", "ships", "--size", "32"]
    cmd += ["--widths", "1,64", "--repeats", "1", "--out", str(tmp_path)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = json.loads((tmp_path / "lanes-ships.json").read_text())["rows"]
    assert [(r["rays"], r["width"]) for r in rows] == [
        ("camera", 1),
        ("camera", 64),
        ("shadow", 1),
        ("shadow", 64),
    ]
    for r in rows:
        assert 0 < r["utilisation"] <= 1 and _positive(r["mrays"]) and r["count"] > 0
        if r["width"] == 1:
            assert r["steps_per_packet"] == pytest.approx(r["live_iterations_per_ray"], rel=0.05)
        else:
            assert r["steps_per_packet"] >= r["live_iterations_per_ray"] - 1e-9
    assert (tmp_path / "lanes-ships.md").stat().st_size > 0


def test_frame_profile_quick(tmp_path, cache_dir):
    """Every program a render runs is timed: the traversals and the shading programs appear
    with their calls (balls: camera rays, 3 reflection levels, 3 lights per level), those of
    the compact levels too (quick mode turns them on)."""
    _run("benchmarks.frame_profile", tmp_path, cache_dir)
    data = json.loads((tmp_path / "frame-profile.json").read_text())
    (scene,) = data["scenes"]
    progs = {p["program"]: p for p in scene["programs"]}
    calls = lambda name: progs.get(name, {"calls": 0})["calls"]  # noqa: E731
    assert {"primary", "trace_primary", "hit", "shade", "light", "composite"} <= set(progs)
    assert progs["primary"]["calls"] == 1 and progs["trace_primary"]["calls"] == 1
    # The sphereflake's deep levels fit a compact chunk: moved there once, shaded there
    assert calls("compact") == 1 and calls("compact_shade") >= 1
    full = progs["shade"]["calls"]
    levels = full + calls("compact_shade")
    assert 2 <= levels <= 4 and calls("hit") == full and calls("compact_hit") == levels - full
    assert progs["composite"]["calls"] + calls("compact_composite") == levels
    assert calls("light") == 3 * full and calls("compact_light") == 3 * (levels - full)
    assert calls("trace_shadow") == 3 * full
    assert calls("compact_trace_shadow") == 3 * (levels - full)
    # The compact chunk's reflections: the level moved there and each deeper one
    assert calls("compact_trace_reflected") == levels - full
    assert all(_positive(p["seconds"]) for p in progs.values())
    # Each program's seconds split by level: the camera rays at level 0 only, a level's
    # reflected rays at that level (traced at the end of the one before), shading at each.
    for p in progs.values():
        assert len(p["levels"]) == levels and sum(p["levels"]) == pytest.approx(p["seconds"])
    assert progs["trace_primary"]["levels"][1:] == [0.0] * (levels - 1)
    assert all(x > 0 for x in progs["shade"]["levels"][:full])
    assert all(x > 0 for x in progs["compact_shade"]["levels"][full:])
    assert progs["compact_trace_reflected"]["levels"][:full] == [0.0] * full
    if full > 1:
        assert progs["trace_reflected"]["levels"][0] == 0.0
        assert all(x > 0 for x in progs["trace_reflected"]["levels"][1:full])
    assert sum(p["share"] for p in progs.values()) == pytest.approx(1.0)
    assert _positive(scene["execute"]) and _positive(scene["waited"])
    assert (tmp_path / "frame-profile.md").stat().st_size > 0


def test_thunk_profile_small(tmp_path):
    """The profiler's trace is read back kernel by kernel: the traversal's gathers appear, each
    kernel with its calls, and the loop step's kernels run more often than any refill's."""
    cmd = [sys.executable, "-m", "benchmarks.thunk_profile", "--scene", "ships", "--size", "32"]
    cmd += ["--rays", "shadow", "--out", str(tmp_path)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    data = json.loads((tmp_path / "thunks-ships-shadow.json").read_text())
    kernels = data["kernels"]
    assert kernels and data["count"] > 0 and _positive(data["wall"])
    assert all(k["calls"] >= 1 and k["ms"] >= 0 for k in kernels)
    assert any("gather" in k["name"] for k in kernels)
    # Calls of a loop step's kernels: at least the refill's (a refill comes every few steps).
    scatter = max(k["calls"] for k in kernels if "scatter" in k["name"])
    gather = max(k["calls"] for k in kernels if "gather" in k["name"])
    assert gather >= scatter >= 1
    assert sum(data["ms_by_calls"].values()) >= sum(k["ms"] for k in kernels) * (1 - 1e-9)
    assert (tmp_path / "thunks-ships-shadow.md").stat().st_size > 0


def test_ab_runs_two_copies_in_one_process(tmp_path):
    # The same src twice: both copies import side by side and give the same trees and hits.
    src = os.path.join(ROOT, "src")
    cmd = [sys.executable, "-m", "benchmarks.ab", "--before", src, "--after", src]
    cmd += ["--scenes", "ships", "--what", "build,intersect", "--rounds", "2", "--size", "32"]
    p = subprocess.run(
        [*cmd, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stderr[-3000:]
    data = json.loads((tmp_path / "ab.json").read_text())
    cases = data["results"]["ships"]
    assert [c["case"] for c in cases] == [
        "build",
        "intersect camera rays one by one",
        "intersect shadow rays one by one",
    ]
    for c in cases:
        assert c["same"] is True and c["rounds"] == 2
        assert all(_positive(t) for k in ("before", "after") for t in c["times"][k])
        assert _positive(c["paired"]) and c["paired_q1"] <= c["paired"] <= c["paired_q3"]
    assert "| ships | build |" in (tmp_path / "ab.md").read_text()
