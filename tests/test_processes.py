"""Several processes rendering one image (jax.distributed on 127.0.0.1): the same picture and
statistics as one process, bit for bit; a process that dies is a one-line error on the others
and leaves no file; the tiles' shares between processes."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxrt
from jaxrt.processes import free_port, share

# The job's scene: a small sphereflake (reflections, shadows from 3 lights), an image whose
# sides are not multiples of the 8x8 tiles.
SCENE = ("balls", 1)
SIZE = (40, 28)
ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="2", JAXRT_CACHE_DIR="")


def _jobs_supported() -> bool:
    import jax

    return hasattr(jax.config, "jax_enable_recoverability")


# Tests that start a job (jax.distributed): a JAX without recoverability is refused.
job = pytest.mark.skipif(
    not _jobs_supported(), reason="this JAX is refused for multi-process jobs (too old)"
)


# The glass variant: the flake's balls (material 1) transmit half their light.
GLASS = """
m = scene.materials
t = np.where(np.arange(m.count) == 1, 0.5, 0.0)
scene = scene.replace(materials=type(m)(m.color, m.kd, m.ks, m.shine, t, np.full(m.count, 1.5)))
"""


def _reference(glass=False, **kw):
    scene = jaxrt.scenes.get(SCENE[0], size_factor=SCENE[1])
    if glass:
        space = {"scene": scene, "np": np}
        exec(GLASS, space)
        scene = space["scene"]
    return jaxrt.render(scene, width=SIZE[0], height=SIZE[1], progress=False, **kw)


@given(n=st.integers(0, 40), processes=st.integers(1, 5))
def test_the_shares_of_the_processes_hold_every_item_once_and_are_as_long(n, processes):
    items = np.arange(2 * n, dtype=np.int32).reshape(n, 2)
    shares = [share(items, p, processes) for p in range(processes)]
    assert len({s.shape for s in shares}) == 1  # equal lengths: the results stack up
    rows = np.concatenate(shares)
    rows = rows[rows[:, 0] >= 0]
    assert sorted(rows[:, 0].tolist()) == items[:, 0].tolist()


def _job_script(out, chunk_tiles, glass=False):
    """A process of a 2-process job rendering the test scene with statistics; process 0
    saves the image and some statistics."""
    return textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import jaxrt
        from jaxrt import processes
        processes.initialize(sys.argv[1], 2, int(sys.argv[2]), timeout=60)
        scene = jaxrt.scenes.get({SCENE[0]!r}, size_factor={SCENE[1]})
        exec({GLASS if glass else ""!r})
        r = jaxrt.render(scene, width={SIZE[0]}, height={SIZE[1]}, stats=True,
                         chunk_tiles={chunk_tiles}, progress=False)
        if processes.index() == 0:
            s = r.stats
            refr = [k.rays for k in s.refractions] or np.zeros(0)
            np.savez({str(out)!r}, image=r.image, rays=r.rays,
                     tests=s.primary.counters.tests, shadow=s.shadow.counters.interior,
                     refl=s.reflections[0].rays, packets=np.array(s.shadow.packets),
                     refr=np.array(refr))
        """
    )


def _start(args, **kw):
    return subprocess.Popen(
        [sys.executable, *args],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@job
@pytest.mark.parametrize("glass", [False, True])
def test_two_processes_render_the_picture_and_statistics_of_one_bit_for_bit(tmp_path, glass):
    """Also with glass, where one process's share of a chunk may refract rays and the
    other's none."""
    out = tmp_path / "job.npz"
    script = tmp_path / "job.py"
    script.write_text(_job_script(out, chunk_tiles=4, glass=glass))  # 6 chunks, 6 gathers
    address = f"127.0.0.1:{free_port()}"
    procs = [_start([str(script), address, str(i)]) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    got = np.load(out)
    ref = _reference(glass, stats=True)
    np.testing.assert_array_equal(got["image"], ref.image)
    refr = [k.rays for k in ref.stats.refractions] or np.zeros(0)
    np.testing.assert_array_equal(got["refr"], np.array(refr))
    assert (got["refr"].sum() > 0) == glass
    assert int(got["rays"]) == ref.rays
    np.testing.assert_array_equal(got["tests"], ref.stats.primary.counters.tests)
    np.testing.assert_array_equal(got["shadow"], ref.stats.shadow.counters.interior)
    np.testing.assert_array_equal(got["refl"], ref.stats.reflections[0].rays)
    assert got["packets"][0] == ref.stats.shadow.packets[0]  # packets traced, summed


@job
def test_render_processes_2_writes_the_image_one_process_renders(tmp_path):
    """Through the BVH, whose loop the job's processes run as one process would."""
    out = tmp_path / "job.exr"
    w, h = SIZE
    cmd = ["-m", "jaxrt", "render", SCENE[0], "--size-factor", str(SCENE[1]), "--accel", "bvh"]
    cmd += ["--size", f"{w}x{h}", "-o", str(out), "--processes", "2", "--no-progress"]
    p = _start(cmd)
    stdout, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "2 processes" in stdout and "[Gloo]" not in stdout
    np.testing.assert_array_equal(jaxrt.read_image(out), _reference(accel="bvh").image)


@job
def test_a_process_that_dies_is_a_one_line_error_on_the_other_and_no_file(tmp_path):
    out = tmp_path / "job.png"
    address = f"127.0.0.1:{free_port()}"
    w, h = SIZE
    render = ["-m", "jaxrt", "render", SCENE[0], "--size-factor", str(SCENE[1])]
    render += ["--size", f"{w}x{h}", "-o", str(out), "--no-progress"]
    render += ["--coordinator", address, "--num-processes", "2", "--process-id", "0"]
    render += ["--process-timeout", "5"]
    # Process 1 joins the job (its devices start with process 0's), then dies without
    # rendering its share.
    dies = (
        "import os, sys; from jaxrt import processes; "
        "processes.initialize(sys.argv[1], 2, 1, timeout=5); os._exit(3)"
    )
    p0 = _start(render)
    p1 = _start(["-c", dies, address])
    _, err = p0.communicate(timeout=300)
    p1.communicate(timeout=60)
    assert p1.returncode == 3
    assert p0.returncode == 2
    lines = [ln for ln in err.splitlines() if ln.startswith("jaxrt:")]
    assert lines == [lines[-1]] and "process 1 of 2 stopped" in lines[0], err
    assert list(tmp_path.iterdir()) == []  # no image, no temporary file


@job
def test_bad_input_in_a_job_of_processes_is_one_line_from_process_0(tmp_path):
    p = _start(["-m", "jaxrt", "render", str(tmp_path / "missing.nff"), "--processes", "2"])
    _, err = p.communicate(timeout=120)
    assert p.returncode == 2
    assert [ln for ln in err.splitlines() if ln.strip()] == [
        f"jaxrt: error: {tmp_path / 'missing.nff'}: no such file"
    ]


def test_processes_and_joining_a_job_are_exclusive(capsys):
    from jaxrt.cli import main

    assert main(["render", "--processes", "2", "--process-id", "0"]) == 2
    assert "give one or the other" in capsys.readouterr().err


@pytest.mark.parametrize(
    "platforms, expected", [("cuda", True), ("tpu,cpu", True), ("cpu", False), ("CPU", False)]
)
def test_no_cpu_device_count_is_forced_where_jax_will_use_an_accelerator(
    monkeypatch, platforms, expected
):
    from jaxrt import devices

    monkeypatch.setenv("JAX_PLATFORMS", platforms)
    assert devices._accelerated() is expected
    if expected:
        monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)
        assert devices.configure() is None
        assert "JAX_NUM_CPU_DEVICES" not in os.environ


def test_a_launched_process_gets_its_share_of_cores_or_one_accelerator():
    from jaxrt.processes import _child_env

    env, cores = _child_env({}, 1, 2, [0, 1, 2, 3], accelerated=False)
    assert cores == (1, 3) and env["JAXRT_CPU_DEVICES"] == "2"
    assert env["TF_CPP_MIN_LOG_LEVEL"] == "2" and "JAX_LOCAL_DEVICE_IDS" not in env
    env, cores = _child_env({}, 2, 3, [0, 1], accelerated=False)
    assert cores == (0, 1)  # fewer cores than processes: they share all
    env, _ = _child_env({"TF_CPP_MIN_LOG_LEVEL": "0"}, 1, 2, [0, 1], accelerated=True)
    assert env["JAX_LOCAL_DEVICE_IDS"] == "1" and "JAXRT_CPU_DEVICES" not in env
    assert env["TF_CPP_MIN_LOG_LEVEL"] == "0"  # the user's own choice stays
    env, _ = _child_env({"CUDA_VISIBLE_DEVICES": "3"}, 1, 2, [0, 1], accelerated=True)
    assert "JAX_LOCAL_DEVICE_IDS" not in env


@job
def test_a_job_ends_cleanly_when_process_0_finishes_first(tmp_path):
    """Process 0 hosts the coordination service: leaving first, it made the others abort on
    their way out (a fatal error, status 134). At exit the processes now wait for each other
    and process 0 leaves last."""
    script = tmp_path / "end.py"
    script.write_text(
        textwrap.dedent(
            """
            import sys, time
            import numpy as np
            from jaxrt import processes
            processes.initialize(sys.argv[1], 2, int(sys.argv[2]), timeout=30)
            processes.gather(np.zeros(1))
            if processes.index() == 1:
                time.sleep(2)  # process 0 reaches its exit first
            """
        )
    )
    address = f"127.0.0.1:{free_port()}"
    procs = [_start([str(script), address, str(i)]) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err


@pytest.mark.skipif(_jobs_supported(), reason="this JAX runs jobs")
def test_a_jax_without_recoverability_is_refused_for_jobs_with_one_line():
    from jaxrt.processes import ProcessError, initialize

    with pytest.raises(ProcessError, match="newer JAX"):
        initialize("127.0.0.1:1", 2, 0)
