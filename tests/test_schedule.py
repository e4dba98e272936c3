"""The scheduler: options checked by name, each pass's packet width chosen from what its rays
measure (with the thresholds moved to force each side), the measures themselves on tiles whose
answers are known, and the choices reported with their reasons."""

import dataclasses

import numpy as np
import pytest

import jaxrt
from jaxrt import Materials, Scene, SceneError
from jaxrt.renderer import schedule
from jaxrt.renderer.probes import Coherence, coherence_program
from jaxrt.renderer.schedule import Choice, describe, fixed_options, summarize

SIZE = 48  # 6 x 6 tiles


def _quad(z, half):
    a, b, c, d = [-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]
    return [[a, b, c], [a, c, d]]


@pytest.fixture(scope="module")
def mirror_floor():
    """A mirror floor under a ball, two lights: camera, reflected and shadow rays all."""
    mats = Materials.concat(
        [Materials.single((1, 1, 1), kd=0.3, ks=0.6), Materials.single((1, 0.5, 0.2), kd=0.9)]
    )
    return Scene.build(
        triangles=_quad(0.0, 10),
        spheres=[[0, 0, 1, 1]],
        sphere_material=[1],
        materials=mats,
        lights=[[0, -4, 10], [6, 0, 5]],
        camera=jaxrt.Camera(
            eye=[0, -6, 4], at=[0, 0, 0.5], up=(0, 0, 1), fov=50.0, width=SIZE, height=SIZE
        ),
    )


def test_a_misspelt_option_is_refused_with_the_closest_name(mirror_floor):
    with pytest.raises(SceneError, match="did you mean 'camera_packets'"):
        jaxrt.prepare_render(mirror_floor, camera_packet=True)
    with pytest.raises(SceneError, match="unknown render option 'colour'"):
        jaxrt.render(mirror_floor, colour=1)
    with pytest.raises(SceneError, match="shadow_packets must be True, False or None"):
        jaxrt.prepare_render(mirror_floor, shadow_packets="yes")
    with pytest.raises(SceneError, match="slots must be a positive integer"):
        jaxrt.prepare_render(mirror_floor, slots=0)


def test_an_options_object_and_changes_by_name_combine(mirror_floor):
    opts = jaxrt.RenderOptions(width=16, height=8, max_depth=1, progress=False)
    job = jaxrt.prepare_render(mirror_floor, opts, max_depth=2)
    assert (job.width, job.height, job.options.max_depth) == (16, 8, 2)
    assert opts.max_depth == 1  # the caller's options are left alone
    with pytest.raises(SceneError, match="options must be a RenderOptions"):
        jaxrt.prepare_render(mirror_floor, {"width": 16})


def test_below_the_packet_size_every_pass_goes_one_by_one_without_a_probe(mirror_floor):
    job = jaxrt.prepare_render(mirror_floor, progress=False)
    s = job.schedule
    assert s.camera.width == s.reflection.width == s.shadow.width == 1
    result = job.run()
    assert set(job._programs.probes) == {None}
    assert set(job._programs.camera) == {1}
    chosen = {c.name: c for c in result.schedule}
    assert not any(c.value for c in result.schedule)
    assert "packets from 262144 pixels" in chosen["camera_packets"].why
    assert len(describe(result.schedule).splitlines()) == 4


KINDS = ("camera", "reflection", "shadow")
PACKETS = dict(CAMERA_EDGES=1.0, REFLECTION_EDGES=1.0, SHADOW_EDGES=1.0)
ONE_BY_ONE = {name: -1.0 for name in PACKETS}


def _render(scene, monkeypatch, thresholds=None):
    """A default render, big enough for packets, with the rules' thresholds set."""
    monkeypatch.setattr(schedule, "CAMERA_PACKETS_FROM", SIZE * SIZE)
    for name, value in (thresholds or {}).items():
        monkeypatch.setattr(schedule, name, value)
    return jaxrt.render(scene, accel="kd", stats=True, progress=False)


def _fixed(scene, **options):
    return jaxrt.render(scene, accel="kd", stats=True, progress=False, **options)


def _same(a, b, rows=None, camera_loops=True):
    """Two renders' pictures and per-ray statistics, bit for bit (only the pixels ``rows``
    marks, if given), and their rays and loop iterations per kind (for the camera pass, its
    rays only where not ``camera_loops``)."""
    keep = slice(None) if rows is None else rows
    np.testing.assert_array_equal(a.image[keep], b.image[keep])
    kinds = (a.stats.primary, *a.stats.reflections, *a.stats.shadow_per_light)
    others = (b.stats.primary, *b.stats.reflections, *b.stats.shadow_per_light)
    for i, (got, want) in enumerate(zip(kinds, others, strict=True)):
        if rows is None:
            n = 2 if camera_loops or i else 1
            assert got.packets[:n] == want.packets[:n]
        for x, y in zip(got.counters, want.counters, strict=True):
            np.testing.assert_array_equal(x[keep], y[keep])


def _sampled_pixels(width, height):
    """(H, W): the pixels of the camera probe's tiles (each device's rows 0, 16, 32...)."""
    from jaxrt import devices
    from jaxrt.renderer.chunks import local_chunk, pixel_rows, plan_chunks
    from jaxrt.renderer.probes import PROBE_EVERY

    n = devices.count()
    (chunk,) = plan_chunks(width, height, 16384, n)
    local = local_chunk(chunk, 0, 1, n)
    row = pixel_rows([local], width, height) // 64  # each pixel's row of the chunk
    per_device = local.shape[0] // n  # device d holds rows [d, d + 1) * per_device
    return (row % per_device) % PROBE_EVERY == 0


@pytest.mark.parametrize(
    "on", [("camera", "reflection", "shadow"), ("camera", "reflection"), ("camera", "shadow")]
)
def test_a_measure_under_its_threshold_sends_its_pass_in_packets(mirror_floor, monkeypatch, on):
    """Camera rays (measured on a sample of tiles traced first one by one, their hits kept),
    the camera hits' reflected and shadow rays: each in packets where its threshold lets it,
    one by one where not; outside the sample's tiles the picture and statistics are those of
    the same options fixed by hand, and the sample's tiles went one by one."""
    thresholds = {f"{k.upper()}_EDGES": 1.0 if k in on else -1.0 for k in KINDS}
    result = _render(mirror_floor, monkeypatch, thresholds)
    chosen = {c.name: c for c in result.schedule}
    fixed = {f"{k}_packets": k in on for k in KINDS}
    for name, value in fixed.items():
        assert chosen[name].value == value, chosen[name]
        assert "neighbouring rays hit different primitives" in chosen[name].why
    by_hand = _fixed(mirror_floor, **fixed)
    sample = _sampled_pixels(SIZE, SIZE)
    assert 0 < sample.sum() < SIZE * SIZE / 8
    _same(result, by_hand, rows=~sample)
    np.testing.assert_allclose(result.image, by_hand.image, atol=1e-6)
    # The sample's tiles went one by one: a packet per ray of work, not one per tile.
    tiles = sample.sum() // 64
    got, want = result.stats.primary.packets.packets, by_hand.stats.primary.packets.packets
    assert want < got <= want - tiles + sample.sum()


def test_over_the_thresholds_every_pass_goes_one_by_one(mirror_floor, monkeypatch):
    """Over every threshold: camera rays (the sample first, then the rest), reflected and
    shadow rays one by one; the picture and every ray's statistics are the one-by-one
    render's."""
    result = _render(mirror_floor, monkeypatch, ONE_BY_ONE)
    chosen = {c.name: c.value for c in result.schedule}
    assert not any(chosen[k] for k in ("camera_packets", "reflection_packets", "shadow_packets"))
    fixed = _fixed(
        mirror_floor, camera_packets=False, reflection_packets=False, shadow_packets=False
    )
    _same(result, fixed, camera_loops=False)


def test_the_camera_goes_one_by_one_where_few_tiles_hit(mirror_floor, monkeypatch):
    """Camera rays that all hit one primitive go in packets while enough tiles have a hit
    and one by one once too few have."""

    monkeypatch.setattr(schedule, "CAMERA_BUSY", 0.25)
    s = dataclasses.replace(
        jaxrt.prepare_render(mirror_floor, progress=False).schedule,
        camera=schedule.Mode(None, "chosen per chunk"),
    )
    few = Coherence(tiles=100, edges=0.0, spread=0.0, rays=6400, busy=20, total=100)
    assert not s.decide("camera_packets", few).value
    assert "0.20 of the tiles with a hit" in s.decide("camera_packets", few).why
    assert s.decide("camera_packets", few._replace(busy=30)).value
    assert not s.decide("camera_packets", few._replace(busy=30, edges=50.0)).value


def test_fanning_reflections_go_one_by_one(mirror_floor):

    s = dataclasses.replace(
        jaxrt.prepare_render(mirror_floor, progress=False).schedule,
        reflection=schedule.Mode(None, "chosen per chunk"),
    )
    side_by_side = Coherence(tiles=100, edges=1.0, spread=0.01, rays=6400, busy=100, total=100)
    assert s.decide("reflection_packets", side_by_side).value
    fanning = side_by_side._replace(spread=schedule.REFLECTION_SPREAD * 1.5)
    assert not s.decide("reflection_packets", fanning).value
    assert "a spread up to" in s.decide("reflection_packets", fanning).why


def test_fixed_options_run_no_probe(mirror_floor, monkeypatch):
    monkeypatch.setattr(schedule, "CAMERA_PACKETS_FROM", SIZE * SIZE)
    kw = dict(camera_packets=True, reflection_packets=False, shadow_packets=True)
    job = jaxrt.prepare_render(mirror_floor, progress=False, **kw)
    result = job.run()
    assert set(job._programs.probes) == {None}
    assert {c.name: (c.value, c.why) for c in result.schedule if c.name != "compaction"} == {
        "camera_packets": (True, "given"),
        "reflection_packets": (False, "given"),
        "shadow_packets": (True, "given"),
    }


def _measure(prim, mask, d, every=1):
    """The coherence program on a (P, 64) chunk split over the devices."""
    from jaxrt import devices

    n = devices.count()
    rows = prim.shape[0]
    reps = -(-n // rows) if rows < n else 1
    prim, mask = np.tile(prim, (reps, 1)), np.tile(mask, (reps, 1))
    d = tuple(np.tile(a, (reps, 1)) for a in d)
    pad = (-prim.shape[0]) % n
    if pad:
        prim = np.concatenate([prim, np.full((pad, 64), -1, np.int32)])
        mask = np.concatenate([mask, np.zeros((pad, 64), bool)])
        d = tuple(np.concatenate([a, np.zeros((pad, 64), np.float32)]) for a in d)
    d = tuple(a.astype(np.float32) for a in d)
    args = devices.split((prim.astype(np.int32), (mask, ~mask), d))
    got, other = Coherence.of(coherence_program(every, n)(*args))
    assert other.rays == mask.size - got.rays  # each mask measured apart
    return got, reps


def test_coherence_of_tiles_with_known_answers():
    x, y = np.meshgrid(np.arange(8), np.arange(8))
    x, y = x.reshape(-1), y.reshape(-1)
    one = np.full(64, 5)
    checker = (x + y) % 2
    halves = (x >= 4).astype(int) + 1
    prim = np.stack([one, checker, halves, one])
    mask = np.ones((4, 64), bool)
    mask[3] = False  # a tile with no ray: not measured
    up = (np.zeros((4, 64)), np.zeros((4, 64)), np.ones((4, 64)))
    got, reps = _measure(prim, mask, up)
    assert got.tiles == 3 * reps and got.rays == 3 * 64 * reps
    assert (got.busy, got.total) == (3 * reps, 4 * reps)  # the tile with no ray has no hit
    # one primitive: 0; a checkerboard: every pair differs; halves: 8 of 112 pairs
    np.testing.assert_allclose(got.edge_share, (0 + 1 + 8 / 112) / 3, rtol=1e-6)
    assert got.spread == pytest.approx(0.0, abs=1e-6)
    # Half the rays along x, half along y: |mean direction| = 1 / sqrt(2).
    fan = (
        np.tile((x < 4).astype(float), (4, 1)),
        np.tile((x >= 4).astype(float), (4, 1)),
        np.zeros((4, 64)),
    )
    got, _ = _measure(prim, mask, fan)
    assert got.spread == pytest.approx(1 - 2**-0.5, rel=1e-5)
    # A miss beside a hit counts as a different primitive.
    prim[0, x >= 4] = -1
    got, _ = _measure(prim[:1], mask[:1], up)
    assert got.edge_share == pytest.approx(8 / 112)
    assert got.busy_share == 1.0
    # A tile of misses has no work for a packet.
    prim[1] = -1
    got, _ = _measure(prim[:2], mask[:2], up)
    assert got.busy_share == 0.5


def test_a_frame_of_several_chunks_reports_each_choice_once():
    given = Choice("camera_packets", True, "given")
    chunks = [
        [given, Choice("reflection_packets", False, "a"), Choice("shadow_packets", True, "b")],
        [
            given,
            Choice("reflection_packets", True, "c"),
            Choice("shadow_packets", True, "d"),
            Choice("compaction", True, "level 2"),
        ],
    ]
    s = schedule.Schedule(
        schedule.Mode(64, "given"), schedule.Mode(None, ""), schedule.Mode(None, ""), True, "k"
    )
    out = {c.name: c for c in summarize(s, chunks)}
    assert out["camera_packets"] == given
    assert out["shadow_packets"] == Choice("shadow_packets", True, "b")
    assert out["reflection_packets"].value  # one of two: the tie goes to packets
    assert "packets in 1 of 2 chunks" in out["reflection_packets"].why
    assert "moved in 1 of 2 chunks" in out["compaction"].why


def test_the_chosen_options_render_the_same_frame_again(mirror_floor, monkeypatch):
    first = _render(mirror_floor, monkeypatch, PACKETS)
    options = fixed_options(first.schedule)
    assert options == {
        "camera_packets": True,
        "reflection_packets": True,
        "shadow_packets": True,
        "compaction": True,  # compiled from CAMERA_PACKETS_FROM on, the floor reflecting
    }
    again = jaxrt.render(mirror_floor, accel="kd", stats=True, progress=False, **options)
    _same(first, again, rows=~_sampled_pixels(SIZE, SIZE))  # the probe's tiles went one by one
    np.testing.assert_allclose(first.image, again.image, atol=1e-6)
    assert all(c.why == "given" for c in again.schedule[:3])
