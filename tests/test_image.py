"""Image output: EXR (exact float32), PNG (sRGB 8-bit), errors and atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxrt.errors import SceneError, SceneFileError
from jaxrt.io import image as image_mod
from jaxrt.io import read_image, write_image
from jaxrt.io.image import srgb_decode, srgb_encode


@pytest.fixture
def img():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, size=(7, 11, 3))
    a[0, 0] = [0.0, 0.5, 1.0]
    return a


def test_exr_round_trip_exact_float32(tmp_path, img):
    hdr = img * 7.5 - 1.0  # EXR keeps values outside [0, 1]
    write_image(tmp_path / "a.exr", hdr)
    back = read_image(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == (7, 11, 3)
    np.testing.assert_array_equal(back, hdr.astype(np.float32))


def test_png_round_trip_within_one_step(tmp_path, img):
    write_image(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert back.dtype == np.float32 and back.shape == (7, 11, 3)
    # within half an 8-bit step (so surely within 1/255) in the sRGB-encoded domain
    assert np.max(np.abs(srgb_encode(back) - srgb_encode(img))) <= 0.5 / 255 + 1e-6
    from PIL import Image

    with Image.open(tmp_path / "a.png") as im:
        assert im.mode == "RGB" and im.size == (11, 7)
        px = np.asarray(im)
    assert tuple(px[0, 0]) == (0, 188, 255)  # sRGB(0.5) = 0.7354 -> 188


def test_png_clamps(tmp_path):
    write_image(tmp_path / "c.png", np.array([[[-1.0, 0.0, 5.0]]]))
    from PIL import Image

    with Image.open(tmp_path / "c.png") as im:
        assert tuple(np.asarray(im)[0, 0]) == (0, 0, 255)


def test_srgb_transfer_function_values():
    np.testing.assert_allclose(
        srgb_encode([0.0, 0.0031308, 0.18, 1.0]),
        [0.0, 0.04045, 0.46135612950044164, 1.0],
        rtol=1e-5,
    )
    assert srgb_encode(0.001) == pytest.approx(0.01292)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0))
def test_srgb_decode_inverts_encode(x):
    assert srgb_decode(srgb_encode(x)) == pytest.approx(x, abs=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("ext", ["exr", "png"])
def test_non_finite_rejected_and_nothing_written(tmp_path, img, bad, ext):
    img[3, 4, 1] = bad
    with pytest.raises(SceneError):
        write_image(tmp_path / f"x.{ext}", img)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("shape", [(4, 4), (4, 4, 4), (0, 3, 3)])
def test_bad_shape_rejected(tmp_path, shape):
    with pytest.raises(SceneError):
        write_image(tmp_path / "x.png", np.zeros(shape))


def test_unknown_extension(tmp_path, img):
    with pytest.raises(SceneError):
        write_image(tmp_path / "x.jpg", img)
    with pytest.raises(SceneError):
        read_image(tmp_path / "x.tiff")


def test_read_missing(tmp_path):
    with pytest.raises(SceneFileError):
        read_image(tmp_path / "none.exr")


@pytest.mark.parametrize("ext, writer", [("exr", "_write_exr"), ("png", "_write_png")])
def test_failed_write_leaves_no_file_and_keeps_old_one(tmp_path, img, monkeypatch, ext, writer):
    target = tmp_path / f"out.{ext}"
    write_image(target, img)
    before = target.read_bytes()
    real = getattr(image_mod, writer)

    def half_then_fail(tmp, *data):
        real(tmp, *data)
        with open(tmp, "r+b") as fh:  # leave a truncated file behind, then fail
            fh.truncate(10)
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(image_mod, writer, half_then_fail)
    with pytest.raises(RuntimeError):
        write_image(target, img * 0.5)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == [target.name]
    with pytest.raises(RuntimeError):
        write_image(tmp_path / f"new.{ext}", img)
    assert sorted(os.listdir(tmp_path)) == [target.name]


def test_write_into_missing_directory(tmp_path, img):
    with pytest.raises(SceneError):
        write_image(tmp_path / "no" / "such" / "dir.png", img)


def test_written_files_get_the_usual_permissions(tmp_path):
    import stat

    import jaxrt
    from jaxrt.io import save_nff

    umask = os.umask(0o022)
    try:
        write_image(tmp_path / "a.png", np.zeros((2, 2, 3)))
        save_nff(jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[0, 0, 5]]), tmp_path / "a.nff")
    finally:
        os.umask(umask)
    for name in ("a.png", "a.nff"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


def test_an_exr_written_in_blocks_of_scanlines_reads_back_whole(tmp_path):
    from jaxrt.io import ScanlineWriter

    img = np.random.default_rng(1).random((21, 13, 3)).astype(np.float32)
    path = tmp_path / "lines.exr"
    with ScanlineWriter(path, 13, 21) as out:
        out.write(img[:8])
        out.write(img[8:16])
        with pytest.raises(ValueError, match="scanlines"):
            out.write(img[16:, :12])  # a wrong width is refused, nothing written
        out.write(img[16:])
        with pytest.raises(ValueError, match="more than"):
            out.write(img[:1])
    np.testing.assert_array_equal(read_image(path), img)
