"""Resource limits: image sizes and memory, files that are not regular or too large, long tokens,
byte-order marks; through the API and the command line (exit 2, one line, no output file)."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxrt
from jaxrt import _memory
from jaxrt.cli import main
from jaxrt.errors import MAX_IMAGE_SIDE, SceneError, SceneFileError
from jaxrt.io import _files, load, load_mesh, load_nff, parse_nff, read_image
from jaxrt.renderer import driver, memory

VIEW = "v\nfrom 0 0 5\nat 0 0 0\nup 0 1 0\nangle 30\nhither 0.1\nresolution {w} {h}\n"
BALL = "l 0 0 10\nf 1 0 0 1 0 1 0 1\ns 0 0 0 1\n"


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxrt: error: "), err
    assert "Traceback" not in err[0]
    return err[0]


def _cli_fails(tmp_path, capsys, argv) -> str:
    """Run ``jaxrt render ARGV -o out.png``: exit 2, one stderr line, no output file."""
    out = tmp_path / "out.png"
    assert main(["render", *argv, "-o", str(out)]) == 2
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.png")]
    return _one_error_line(capsys)


def _within(seconds, fn, unblock=None):
    """``fn()`` in a thread; fail (not hang) if it is still running after ``seconds``. Returns
    ("ok", value) or ("raised", exception). ``unblock()`` is called on a timeout."""
    box = {}

    def target():
        try:
            box["ok"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["raised"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        if unblock is not None:
            unblock()
        t.join(5)
        pytest.fail(f"still running after {seconds} s (it blocks)")
    return next(iter(box.items()))


@pytest.fixture
def fifo(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("no mkfifo on this platform")
    path = tmp_path / "pipe.nff"
    try:
        os.mkfifo(path)
    except OSError as exc:
        pytest.skip(f"mkfifo failed: {exc}")
    return path


def _open_writer(path):
    """Unblock a reader stuck opening the FIFO (a regression): open and close its write end."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
    except OSError:
        pass


# Image size and memory ----------------------------------------------------------------------


def test_nff_resolution_over_the_limit_names_file_and_line():
    text = VIEW.format(w=100000, h=100000) + BALL
    with pytest.raises(SceneFileError) as err:
        parse_nff(text, path="big.nff")
    assert err.value.line == 7 and err.value.path == "big.nff"
    assert f"at most {MAX_IMAGE_SIDE}" in err.value.message and "'100000'" in err.value.message
    with pytest.raises(SceneFileError) as err:
        parse_nff(VIEW.format(w=64, h="1e300"), path="big.nff")
    assert err.value.line == 7 and "1e300" in err.value.message
    s = parse_nff(VIEW.format(w=MAX_IMAGE_SIDE, h=1) + BALL)  # the limit itself is allowed
    assert (s.camera.width, s.camera.height) == (MAX_IMAGE_SIDE, 1)


def test_render_size_over_the_limit_is_refused():
    scene = parse_nff(VIEW.format(w=64, h=64) + BALL)
    for kw in ({"width": 100000}, {"height": MAX_IMAGE_SIDE + 1}, {"width": 10**400}):
        with pytest.raises(SceneError, match=f"at most {MAX_IMAGE_SIDE}"):
            jaxrt.prepare_render(scene, progress=False, **kw)
    wide = parse_nff(VIEW.format(w=MAX_IMAGE_SIDE, h=2) + BALL)  # aspect 32768:1
    with pytest.raises(SceneError, match="exceeds the limit"):
        jaxrt.prepare_render(wide, height=4, progress=False)
    with pytest.raises(SceneError):  # a camera built with a side over the limit
        cam = jaxrt.Camera(eye=[0, 0, 5], at=[0, 0, 0], up=[0, 1, 0], width=70000, height=10)
        jaxrt.prepare_render(scene.replace(camera=cam), progress=False)


def test_memory_estimate():
    # per pixel: the image twice (3 float32) and 5 int32 statistics for each ray kind: at
    # depth 3 with one light, primary + 3 reflection levels + the light's shadows + their sum
    per_pixel = 24 + 6 * 5 * 4
    px = 16384**2
    est = memory.render_memory(16384, 16384, 3, 1)
    assert per_pixel * px < est < per_pixel * px * 1.05  # chunk buffers and tiles on top
    assert memory.render_memory(16384, 16384, 0, 1) < est  # fewer ray kinds, less memory
    assert memory.render_memory(16384, 16384, 3, 7) > est  # each light's shadow statistics
    # Glass: the refraction levels' statistics and their shadow rays' per light.
    glass = memory.render_memory(16384, 16384, 3, 1, refracts=True)
    kinds = 3 * (2 + 1) + 1  # 3 levels, their shadow rays per light and summed; the light's
    chunks = 4 * 16384 * 64  # two chunks in flight, on the device and on the host
    assert glass - est == (16384 * 16384 + chunks) * kinds * 5 * 4
    assert memory.render_memory(64, 64, 3) < 2**24
    have = _memory.machine_memory()
    assert have is None or have > 2**26


def test_render_over_memory_is_refused_before_allocating(monkeypatch):
    scene = parse_nff(VIEW.format(w=64, h=64) + BALL)
    monkeypatch.setattr(_memory, "machine_memory", lambda: 2**30)

    def no_build(*args, **kwargs):
        raise AssertionError("the accel was built before the memory check")

    monkeypatch.setattr(driver, "_resolve_accel", no_build)
    with pytest.raises(SceneError) as err:  # 2 GiB of per-pixel statistics
        jaxrt.prepare_render(scene, width=4096, height=4096, stats=True, progress=False)
    msg = str(err.value)
    assert "4096x4096" in msg and "GiB" in msg and "1.0 GiB" in msg and "--size" in msg
    # without the patch: no machine has the memory for 65536^2 pixels at depth 50
    monkeypatch.undo()
    with pytest.raises(SceneError, match="needs about"):
        jaxrt.prepare_render(
            scene,
            width=MAX_IMAGE_SIDE,
            height=MAX_IMAGE_SIDE,
            max_depth=50,
            stats=True,
            progress=False,
        )


def test_a_whole_frame_over_memory_is_refused_by_run_but_not_one_written_as_it_goes(
    monkeypatch, tmp_path
):
    scene = parse_nff(VIEW.format(w=64, h=64) + BALL)
    # The frame (two float32 copies, 24 bytes a pixel) of 1024x1024 needs 24 MiB on top of
    # what any render holds (the chunks' buffers, estimated with room for statistics).
    frame = memory.render_memory(1024, 1024, 0, 1, stats=False)
    chunks = memory.render_memory(1024, 1024, 0, 1, stats=False, frame=False)
    assert frame - chunks == 24 * 1024 * 1024
    acc = jaxrt.build(scene, "none")  # (a build's own estimate is checked apart)
    monkeypatch.setattr(_memory, "machine_memory", lambda: chunks + 1)
    job = jaxrt.prepare_render(
        scene, accel=acc, width=1024, height=1024, max_depth=0, shadows=False, progress=False
    )

    def no_compile(*args, **kwargs):
        raise AssertionError("compiled before the memory check")

    monkeypatch.setattr(job, "compile", no_compile)
    with pytest.raises(SceneError, match=r"needs about .*-o FILE\.exr"):
        job.run()
    monkeypatch.undo()
    monkeypatch.setattr(_memory, "machine_memory", lambda: chunks + 1)
    small = jaxrt.prepare_render(scene, accel=acc, width=16, height=16, progress=False)
    assert small.run(output=tmp_path / "small.exr").image is None


def test_cli_resolution_over_the_limit(tmp_path, capsys):
    scene = tmp_path / "s.nff"
    scene.write_text(VIEW.format(w=100000, h=100000) + BALL)
    line = _cli_fails(tmp_path, capsys, [str(scene)])
    assert "s.nff:7:" in line and f"at most {MAX_IMAGE_SIDE}" in line


@pytest.mark.parametrize(
    "size, needle",
    [
        ("1e300", "whole numbers"),
        ("2.5x3", "whole numbers"),
        ("100000", f"at most {MAX_IMAGE_SIDE}"),
        ("64x65537", f"at most {MAX_IMAGE_SIDE}"),
        ("9" * 5000, f"at most {MAX_IMAGE_SIDE}"),
        ("x" * 5000, "expected W or WxH"),
    ],
)
def test_cli_size_must_be_a_sane_integer(tmp_path, capsys, size, needle):
    line = _cli_fails(tmp_path, capsys, ["--size", size])
    assert needle in line and len(line) < 300


def test_cli_size_at_the_limit_is_parsed():
    from jaxrt.cli import _size

    assert _size(str(MAX_IMAGE_SIDE)) == (MAX_IMAGE_SIDE, None)
    assert _size(" 640 x 480 ") == (640, 480) and _size("+7") == (7, None)


def test_cli_refuses_a_render_over_memory(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(_memory, "machine_memory", lambda: 2**30)
    scene = tmp_path / "s.nff"
    scene.write_text(VIEW.format(w=64, h=64) + BALL)
    line = _cli_fails(tmp_path, capsys, [str(scene), "--size", "8192"])
    assert "needs about" in line and "--size" in line


# Files that are not regular, or too large -----------------------------------------------------


def test_fifo_is_refused_without_blocking(fifo):
    kind, value = _within(30, lambda: load(fifo), unblock=lambda: _open_writer(fifo))
    assert kind == "raised" and isinstance(value, SceneFileError), value
    assert "not a regular file" in value.message and "FIFO" in value.message
    kind, value = _within(30, lambda: load_nff(fifo), unblock=lambda: _open_writer(fifo))
    assert kind == "raised" and "not a regular file" in str(value)


def test_fifo_mesh_is_refused_without_blocking(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("no mkfifo on this platform")
    pipe = tmp_path / "pipe.stl"
    os.mkfifo(pipe)
    kind, value = _within(30, lambda: load_mesh(pipe), unblock=lambda: _open_writer(pipe))
    assert kind == "raised" and "not a regular file" in str(value), value


def test_cli_fifo_is_refused_without_blocking(fifo, tmp_path, capsys):
    kind, value = _within(
        120, lambda: _cli_fails(tmp_path, capsys, [str(fifo)]), lambda: _open_writer(fifo)
    )
    assert kind == "ok", value
    assert "pipe.nff: not a regular file" in value


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
@pytest.mark.parametrize("name", ["zero.nff", "zero.obj"])
def test_link_to_an_endless_device_is_refused(tmp_path, name):
    link = tmp_path / name
    os.symlink("/dev/zero", link)
    kind, value = _within(30, lambda: load(link))
    assert kind == "raised" and isinstance(value, SceneFileError), value
    assert "not a regular file but a character device" in value.message


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_cli_link_to_an_endless_device(tmp_path, capsys):
    link = tmp_path / "zero.nff"
    os.symlink("/dev/zero", link)
    assert "not a regular file" in _cli_fails(tmp_path, capsys, [str(link)])


def test_directory_is_refused(tmp_path, capsys):
    (tmp_path / "dir.nff").mkdir()
    for loader in (load, load_nff):
        with pytest.raises(SceneFileError, match="is a directory"):
            loader(tmp_path / "dir.nff")
    assert "is a directory" in _cli_fails(tmp_path, capsys, [str(tmp_path / "dir.nff")])


def test_image_reader_refuses_what_is_not_a_regular_file(tmp_path):
    (tmp_path / "d.png").mkdir()
    with pytest.raises(SceneFileError, match="is a directory"):
        read_image(tmp_path / "d.png")
    jaxrt.write_image(tmp_path / "i.png", np.zeros((4, 4, 3)))
    with pytest.raises(SceneFileError, match="too large"):
        read_image(tmp_path / "i.png", max_bytes=10)


def test_size_limit_keyword_and_environment(tmp_path, monkeypatch):
    path = tmp_path / "s.nff"
    path.write_text(BALL)  # 39 bytes
    size = path.stat().st_size
    with pytest.raises(SceneFileError) as err:
        load(path, max_bytes=size - 1)
    assert "too large" in err.value.message and f"{size} bytes" in err.value.message
    assert "max_bytes=" in err.value.message and "JAXRT_MAX_FILE_BYTES" in err.value.message
    assert load(path, max_bytes=size).num_spheres == 1
    monkeypatch.setenv("JAXRT_MAX_FILE_BYTES", str(size - 1))
    for loader in (load, load_nff):
        with pytest.raises(SceneFileError, match="too large"):
            loader(path)
    assert load(path, max_bytes=10**6).num_spheres == 1  # the keyword wins
    monkeypatch.setenv("JAXRT_MAX_FILE_BYTES", "lots")
    with pytest.raises(SceneError, match="JAXRT_MAX_FILE_BYTES"):
        load(path)
    monkeypatch.delenv("JAXRT_MAX_FILE_BYTES")
    assert _files.max_file_bytes() == _files.DEFAULT_MAX_FILE_BYTES == 2 * 1024**3
    for bad in (0, -1, 1.5, True, "10"):
        with pytest.raises(SceneError, match="max_bytes"):
            load(path, max_bytes=bad)


def test_mesh_size_limit(tmp_path):
    import trimesh

    path = tmp_path / "box.stl"
    trimesh.creation.box().export(path)
    with pytest.raises(SceneFileError, match="too large"):
        load_mesh(path, max_bytes=100)
    with pytest.raises(SceneFileError, match="too large"):
        load(path, max_bytes=100)
    assert load(path, max_bytes=10**6).num_triangles == 12


def test_cli_file_over_the_environment_limit(tmp_path, capsys, monkeypatch):
    scene = tmp_path / "s.nff"
    scene.write_text(BALL)
    monkeypatch.setenv("JAXRT_MAX_FILE_BYTES", "10")
    line = _cli_fails(tmp_path, capsys, [str(scene)])
    assert "too large" in line and "JAXRT_MAX_FILE_BYTES" in line


def test_read_is_bounded_when_the_file_grows(tmp_path, monkeypatch):
    """A file longer than its size at the check (it grew) is read only up to the limit."""
    path = tmp_path / "s.nff"
    path.write_bytes(b"s 0 0 0 1\n" * 1000)
    monkeypatch.setattr(_files, "check_file", lambda p, limit: 10)  # as if 10 bytes long
    got = []

    class Spy:  # the file object read_file reads from, counting what each read returns
        def __init__(self, fh):
            self.fh = fh

        def read(self, n=-1):
            block = self.fh.read(n)
            got.append(len(block))
            return block

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    monkeypatch.setattr(_files, "open", lambda *a, **k: Spy(open(*a, **k)), raising=False)
    with pytest.raises(SceneFileError, match="grew past the limit of 100 bytes"):
        _files.read_file(path, max_bytes=100)
    assert sum(got) == 101  # never more than the limit and one byte
    assert len(_files.read_file(path, max_bytes=20000)) == 10000


# Long tokens, odd characters, byte-order marks -------------------------------------------------


@pytest.mark.parametrize(
    "text, line",
    [
        ("s 0 0 {tok} 1\n", 1),  # numbers()
        ("s 0 0 0 1\n{tok}\n", 2),  # unknown entity
        ("v\nfrom 0 0 5\n{tok} 0 0 0\n", 3),  # keyword()
        ("p {tok}\n", 1),  # vertex count
        ("p 3\n0 0 0\n1 0 0\n0 {tok} 0\n", 4),  # vertices (the error() safety net)
        ("s 0 0 0 1\n1{tok}\n", 2),  # unexpected number ("1e0000...")
    ],
)
def test_a_10_mb_token_is_not_echoed_whole(text, line):
    tok = "e" + "0" * (10 * 1024**2) if "1{tok}" in text else "x" * (10 * 1024**2)
    with pytest.raises(SceneFileError) as err:
        parse_nff(text.format(tok=tok), path="t.nff")
    msg = str(err.value)
    assert err.value.line == line, msg[:300]
    assert len(msg) < 300, msg[:300]
    assert "characters)" in msg and "..." in msg


def test_quote_short_and_long_and_unprintable():
    from jaxrt.io.nff import _quote

    assert _quote("abc") == "'abc'"
    assert _quote("x" * 40) == "'" + "x" * 40 + "'"
    assert _quote("x" * 41) == "'" + "x" * 40 + "...' (41 characters)"
    assert _quote("\x1b[31m") == "'\\x1b[31m'"
    with pytest.raises(SceneFileError) as err:
        parse_nff("s 0 0 \x1b[2J 1\n")
    assert "\x1b" not in str(err.value) and "\\x1b[2J" in str(err.value)


def test_cli_10_mb_token_gives_a_short_line(tmp_path, capsys):
    scene = tmp_path / "s.nff"
    scene.write_text("l 0 0 10\ns 0 0 " + "7" * (10 * 1024**2) + "x 1\n")
    line = _cli_fails(tmp_path, capsys, [str(scene)])
    assert "s.nff:2:" in line and len(line) < 300 and "(10485761 characters)" in line


def test_utf8_byte_order_mark_is_skipped(tmp_path):
    text = VIEW.format(w=32, h=24) + BALL
    plain = parse_nff(text)
    marked = parse_nff("\ufeff" + text)
    assert repr(marked.camera) == repr(plain.camera) and marked.num_spheres == 1
    path = tmp_path / "bom.nff"
    path.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    s = load(path)
    assert s.num_spheres == 1 and (s.camera.width, s.camera.height) == (32, 24)
    path.write_bytes(b"\xef\xbb\xbfs 0 0 0 1\ns 0 0 bad 1\n")
    with pytest.raises(SceneFileError) as err:  # line numbers unchanged
        load(path)
    assert err.value.line == 2
    with pytest.raises(SceneFileError) as err:  # a mark elsewhere is still an error, shown
        parse_nff("s 0 0 0 1\n\ufeffs 1 1 1 1\n")
    assert err.value.line == 2 and "\\ufeff" in err.value.message


def test_cli_reads_a_file_with_a_byte_order_mark(tmp_path, capsys):
    scene = tmp_path / "bom.nff"
    scene.write_bytes(b"\xef\xbb\xbf" + (VIEW.format(w=16, h=16) + BALL).encode())
    assert main(["info", str(scene)]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "16x16" in captured.out


def test_cli_memory_error_and_multi_line_messages_give_one_line(tmp_path, capsys, monkeypatch):
    import jaxrt.cli

    def out_of_memory(args, argv):
        raise MemoryError

    monkeypatch.setattr(jaxrt.cli, "_render", out_of_memory)
    assert "out of memory" in _cli_fails(tmp_path, capsys, [])

    def two_lines(args, argv):
        raise SceneError("first\nsecond")

    monkeypatch.setattr(jaxrt.cli, "_render", two_lines)
    assert _cli_fails(tmp_path, capsys, []).endswith("first second")


@given(st.integers(1, 1 << 40))
def test_fine_buckets_pad_by_at_most_an_eighth_above_the_small_sizes(n):
    from jaxrt._padding import FINE_FROM, bucket_size, fine_bucket_size

    b = fine_bucket_size(n)
    assert b >= n and fine_bucket_size(b) == b  # a bucket is its own bucket
    if n <= FINE_FROM:
        assert b == bucket_size(n)
    else:
        assert b - n < n / 8 and b <= bucket_size(n)
