"""Smoke tests of the benchmark entry points (table2, embree, scaling, ab) and each of their
options in --quick mode: they run, write their outputs, and the JSON holds the expected keys
with positive times. No test depends on how fast anything is."""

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
        assert set(s["accels"]) == {"bsp", "kd", "bvh", "none"}
        for acc in ("bsp", "kd", "bvh"):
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
    assert "| scene | build BSP | build KD | build BVH |" in p.stdout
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


def _quick(module, out, *extra, timeout=600):
    cmd = [sys.executable, "-m", module, "--quick", "--out", str(out), *extra]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def test_table2_builds_only(tmp_path):
    _quick("benchmarks.table2", tmp_path, "--builds-only")
    data = json.loads((tmp_path / "builds.json").read_text())
    got = [(b["scene"], b["accel"]) for b in data["builds"]]
    assert got == [("balls", "bsp"), ("balls", "kd"), ("balls", "bvh")]
    for b in data["builds"]:
        assert all(_positive(t) for t in b["times"] + b["with_freeze"]) and b["tree"]["nodes"] >= 1
    assert "| balls |" in (tmp_path / "builds.md").read_text()


def test_accels_quick(tmp_path):
    _quick("benchmarks.accels", tmp_path)
    for name in ("accels.md", "accels.json", "accels.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "accels.json").read_text())
    assert [s["scene"] for s in data["scenes"]] == ["ships", "few_spheres"]
    for s in data["scenes"]:
        assert set(s["trees"]) == {"bsp", "kd", "bvh"} and s["depth_complexity"] > 0
        for kind in ("kd", "bvh"):
            t = s["trees"][kind]
            assert _positive(t["frame"]) and _positive(t["per_ray"]["camera"])
            assert len(t["sah_by_depth"]) == t["depth"] + 1 and t["measured_cost"] > 0
            assert t["counters"]["camera"]["rays"] == 64 * 64
    cal = data["calibration"]
    assert cal["points"] == 12 and set(data["recalibrated"]["few_spheres"]) == {"kd", "bvh"}
    assert -1 <= data["correlations"]["levels"] <= 1
    assert "SAH cost against the camera rays' work" in (tmp_path / "accels.md").read_text()


def test_embree_quick(tmp_path):
    pytest.importorskip("embreex")
    _quick("benchmarks.embree", tmp_path)
    data = json.loads((tmp_path / "embree.json").read_text())
    rays = data["tree"]["rays"]
    assert _positive(rays["primary"]["jaxrt_mrays"]) and _positive(
        rays["primary"]["embree_1t_mrays"]
    )
    for kind in rays.values():  # the baseline is the faster Embree, round by round
        assert kind["embree_best_mrays"] >= max(kind["embree_1t_mrays"], kind["embree_2t_mrays"])
        low, high = kind["paired_spread"]
        assert low <= kind["paired_over_embree"] <= high


def test_robustness_quick(tmp_path):
    _quick("benchmarks.robustness", tmp_path)
    data = json.loads((tmp_path / "robustness.json").read_text())
    (ships,) = data["results"]
    assert ships["scene"] == "ships" and len(ships["copies"]) == 5
    for copy in ships["copies"].values():
        assert 0.0 <= copy["off_005"] <= copy["off_0001"] <= 1.0
    assert "moved 1000x its extent" in (tmp_path / "robustness.md").read_text()


def test_watertight_quick(tmp_path):
    _quick("benchmarks.watertight", tmp_path, "--meshes", "cube,cone (fan)")
    data = json.loads((tmp_path / "watertight.json").read_text())
    assert [r["mesh"] for r in data["results"]] == ["cube", "cone (fan)"]
    for r in data["results"]:
        assert min(r["rays"]) > 100
        assert len(r["jaxrt"]) == 10  # KD and BSP closest / any, one by one / packets; brute force
        assert all(sum(m["leaks"]) == 0 for m in r["jaxrt"].values()), r
    assert "embreex leaks" in (tmp_path / "watertight.md").read_text()


def test_scaling_big_scene(tmp_path):
    _quick("benchmarks.scaling", tmp_path, "--big", "scene")
    data = json.loads((tmp_path / "big-scene.json").read_text())
    assert list(data["steps"]) == ["scene", "build", "render"]
    for step in data["steps"].values():
        assert step["seconds"] >= 0 and step["peak_rss"] > 2**24
    assert data["steps"]["render"]["rays"] >= 32 * 32
    assert data["steps"]["build"]["estimate"] > 0


def test_scaling_big_frame(tmp_path):
    _quick("benchmarks.scaling", tmp_path, "--big", "frame")
    data = json.loads((tmp_path / "big-frame.json").read_text())
    assert data["same"] is True  # streamed and kept: the same picture
    for way in ("stream", "frame"):
        g = data["results"][way]
        assert g["rss_peak"] >= g["rss_before"] > 0 and _positive(g["timings"]["execute"])


def test_scaling_scale_out(tmp_path):
    _quick("benchmarks.scaling", tmp_path, "--scale-out", timeout=900)
    data = json.loads((tmp_path / "scale-out.json").read_text())
    configs = data["results"]["balls"]
    assert list(configs) == ["1 device, 1 core", "1 device, 2 cores", "2 devices", "2 processes"]
    for runs in configs.values():
        assert len(runs) == 1 and all(_positive(x) for x in runs[0]["execute"])


def test_ab_total_is_build_plus_execute(tmp_path):
    """``--what total``: each round builds the tree afresh and renders with it; the figure is
    the build's wall time plus the frame's execute, the same picture from both copies."""
    src = os.path.join(ROOT, "src")
    cmd = [sys.executable, "-m", "benchmarks.ab", "--before", src, "--after", src, "--quick"]
    p = subprocess.run(
        [*cmd, "--what", "total", "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    (case,) = json.loads((tmp_path / "ab.json").read_text())["results"]["ships"]
    assert case["case"] == "total 32x32 (build + execute)" and case["same"] is True
    assert all(_positive(t) for k in ("before", "after") for t in case["times"][k])


def test_ab_fresh_processes(tmp_path):
    src = os.path.join(ROOT, "src")
    _quick("benchmarks.ab", tmp_path, "--fresh", "--before", src, "--after", src)
    data = json.loads((tmp_path / "frames.json").read_text())
    sides = data["results"]["ships"]
    assert set(sides) == {"before", "after"} and all(len(v) == 2 for v in sides.values())
    for v in sides.values():
        assert all(_positive(r["compile"]) and _positive(r["execute"][0]) for r in v)


def test_defaults_quick(tmp_path, cache_dir):
    """benchmarks.defaults: every fixed option set of each scene is timed beside the defaults,
    and the table names the fastest and what the defaults chose."""
    _run("benchmarks.defaults", tmp_path, cache_dir)
    data = json.loads((tmp_path / "defaults.json").read_text())
    assert [r["scene"] for r in data["results"]] == ["sparse", "few_spheres"]
    for r in data["results"]:
        assert r["labels"][0] == "defaults" and len(r["labels"]) == len(set(r["labels"]))
        assert len(r["labels"]) == 1 + 16  # both scenes reflect: every combination differs
        assert all(_positive(t) for times in r["times"] for t in times)
        finals = r["finals"]
        assert r["best"] in finals and len(finals) == 4  # the defaults and the 3 fastest
        best = min(v[0] for k, v in finals.items() if k != "defaults")
        assert r["ratio"] == pytest.approx(finals["defaults"][0] / best)
        assert {c["name"] for c in r["schedule"]} >= {"camera_packets", "compaction"}
    assert "| sparse |" in (tmp_path / "defaults.md").read_text()


def test_defaults_total_quick(tmp_path, cache_dir):
    """--total: every round compiles each option set afresh from the persistent cache."""
    cmd = [sys.executable, "-m", "benchmarks.defaults", "--quick", "--total", "--scenes", "sparse"]
    cmd += ["--out", str(tmp_path), "--cache-dir", cache_dir]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    data = json.loads((tmp_path / "defaults.json").read_text())
    (r,) = data["results"]
    assert r["total"] and r["scene"] == "sparse"
    assert all(_positive(t) for times in r["times"] for t in times)
    assert "compile from the warm persistent cache" in (tmp_path / "defaults.md").read_text()


def test_glass_quick(tmp_path):
    _quick("benchmarks.glass", tmp_path)
    data = json.loads((tmp_path / "glass.json").read_text())
    rows = {r["scene"]: r for r in data["results"]}
    assert set(rows) == {"glass", "glass, T = 0", "ships", "glass, transmissive shadows 2"}
    for r in rows.values():
        assert len(r["executes"]) == 2 and all(_positive(t) for t in r["executes"])
    # Only the glass ball refracts: refraction levels exist there and nowhere else.
    assert rows["glass"]["per_kind"]["refraction1"] > 0
    assert "refraction1" not in rows["glass, T = 0"]["per_kind"]
    assert rows["glass, T = 0"]["per_kind"]["primary"] == rows["glass"]["per_kind"]["primary"]
    assert "| glass, T = 0 |" in (tmp_path / "glass.md").read_text()


def test_glass_programs_quick(tmp_path):
    _quick("benchmarks.glass", tmp_path, "--programs")
    data = json.loads((tmp_path / "glass-programs.json").read_text())
    glass, opaque = data["glass"], data["glass, T = 0"]
    assert "full.refract" in glass["seconds"] and "full.refract" not in opaque["seconds"]
    assert glass["calls"]["full.shade"] > opaque["calls"]["full.shade"]  # more branches
    assert all(_positive(t) for t in glass["seconds"].values())
