"""The command line: renders, exports, Table 1, and one-line errors that leave no file behind."""

import subprocess
import sys

import numpy as np
import pytest

import jaxrt
from jaxrt.cli import main


def test_default_render_writes_a_non_empty_image(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["render", "--accel", "kd"]) == 0
    out = tmp_path / "default.png"
    assert out.exists()
    img = jaxrt.read_image(out)
    assert img.shape == (256, 256, 3)
    assert img.std() > 0.02 and img.max() > 0.2  # a lit picture, not a blank
    assert "default.png: 256x256" in capsys.readouterr().out


def test_render_file_to_exr_with_options(tmp_path, capsys):
    scene = tmp_path / "s.nff"
    scene.write_text(
        "v\nfrom 0 0 5\nat 0 0 0\nup 0 1 0\nangle 30\nhither 0.1\nresolution 64 64\n"
        "b 0.1 0.2 0.3\nl 0 0 10\nf 1 0 0 1 0 1 0 1\ns 0 0 0 1\n"
    )
    out = tmp_path / "s.exr"
    assert (
        main(
            [
                "render",
                str(scene),
                "-o",
                str(out),
                "--size",
                "33x33",
                "--depth",
                "1",
                "--no-shadows",
                "--stats",
            ]
        )
        == 0
    )
    img = jaxrt.read_image(out)
    assert img.shape == (33, 33, 3)
    np.testing.assert_allclose(img[0, 0], [0.1, 0.2, 0.3], rtol=1e-6)
    # Centre: Kd * red * the default intensity of one light (sqrt(1) / 2) * N.L (= 1).
    np.testing.assert_allclose(img[16, 16], [0.5, 0, 0], rtol=1e-4, atol=1e-6)
    printed = capsys.readouterr().out
    assert "primary" in printed and "shadow" in printed


def test_export_round_trip_and_table1(tmp_path, capsys):
    out = tmp_path / "flake.nff"
    assert main(["export", "balls", "--size-factor", "1", "-o", str(out)]) == 0
    loaded = jaxrt.load(out)
    ref = jaxrt.scenes.get("balls", size_factor=1)
    np.testing.assert_array_equal(loaded.sph_center, ref.sph_center)
    np.testing.assert_array_equal(loaded.sph_radius, ref.sph_radius)
    assert main(["table1"]) == 0
    table = capsys.readouterr().out
    assert "597871" in table.replace(",", "") and "180182" in table.replace(",", "")


BAD_CASES = {
    "malformed": ("v\nfrom 0 0 5\nat 0 0 0\nup 0 1 0\nangle forty\n", "s.nff:5"),
    "nan": ("l 0 0 10\ns 0 nan 0 1\n", "s.nff:2"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_file_gives_one_line_and_no_output(tmp_path, capsys, case):
    text, where = BAD_CASES[case]
    scene = tmp_path / "s.nff"
    scene.write_text(text)
    out = tmp_path / "out.png"
    assert main(["render", str(scene), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxrt: error: ") and where in err[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["render", "no/such/file.nff"], "no such file"),
        (["render", "nosuchscene"], "known scenes: ships, tree, balls, glass, default"),
        (["render", "--size", "-5"], "must be positive"),
        (["render", "--size", "0x10"], "must be positive"),
        (["render", "-o", "x.jpg"], ".png or .exr"),
        (["render", "ships", "--size-factor", "2"], "no size factor"),
        (["render", "--depth", "-1"], "non-negative"),
        (["export", "ships", "-o", "x.obj"], ".nff"),
    ],
)
def test_bad_arguments_give_one_line(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_python_dash_m_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.nff"
    bad.write_text("s 0 0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "jaxrt", "render", str(bad), "-o", str(tmp_path / "o.png")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
    assert "bad.nff:" in proc.stderr
    assert not (tmp_path / "o.png").exists()


def test_render_verbose_says_how_each_pass_was_traced_and_why(tmp_path, capsys):
    out = tmp_path / "b.png"
    args = ["render", "balls", "--size-factor", "1", "--size", "24", "-o", str(out), "-v"]
    assert main(args) == 0
    text = capsys.readouterr().out
    for name in ("camera_packets", "reflection_packets", "shadow_packets", "compaction"):
        assert f"  {name} = False: " in text
    assert "packets from 262144 pixels" in text
