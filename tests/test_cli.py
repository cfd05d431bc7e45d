"""The command line: demo, render, errors."""

from __future__ import annotations

import json

import numpy as np

import diffshade as ds
from diffshade.cli import main as cli_main
from tests.helpers import run_cli


def run(*args, cwd):
    return run_cli(*args, cwd=cwd, timeout=300)


def test_demo_renders_the_lecture_sphere_and_fits_it_back(tmp_path, monkeypatch, capsys):
    """In-process, through the command's entry point, in ``tmp_path`` (where it writes)."""
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert cli_main(["demo"]) == 0
    stdout = capsys.readouterr().out
    assert "glutSolidSphere(1.0, 20, 16)" in stdout and "rendered:" in stdout
    assert "from a perturbed start: successful" in stdout and "recovered" in stdout
    # solved per vertex (the image is linear in the clamped vertex colors): few steps
    steps = int(stdout.split("from a perturbed start: successful, ")[1].split(" steps")[0])
    assert steps <= 15, stdout
    img = ds.read_image(tmp_path / "lecture_sphere.png")
    assert img.shape == (500, 500, 3)
    scene = ds.read_image_scene(tmp_path / "lecture_sphere.exr")
    assert scene.geometry == ds.GlutSphere(1.0, 20, 16) and scene.shade_model == "smooth"
    want = ds.to_8bit(np.asarray(ds.render(scene)))  # the demo renders in float64 too
    np.testing.assert_array_equal(np.round(img * 255).astype(np.uint8), want)
    sheet = ds.read_image(tmp_path / "lecture_fit.png")
    assert sheet.shape == (500, 1500, 3)
    assert sheet[:, 1000:].max() < 0.05  # |fit - target| x 10^4 stays dark: a close fit
    # the recovered values as printed
    line = next(x for x in stdout.splitlines() if x.strip().startswith("material.shininess"))
    assert line.split()[-2] == "25"


def test_render_command(tmp_path):
    scene = {
        "viewport": {"width": 40, "height": 30},
        "lights": [{"position": [1, 1, 1, 0]}],
        "material": {"specular": [1, 1, 1], "shininess": 20},
    }
    (tmp_path / "s.json").write_text(json.dumps(scene))
    r = run("render", "s.json", "-o", "out.exr", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "40x30" in r.stdout and "ms" in r.stdout
    np.testing.assert_allclose(
        ds.read_image(tmp_path / "out.exr"),
        np.asarray(ds.render(ds.cast(ds.load_scene(scene), np.float32))),
        atol=1e-6,
    )


def test_render_errors_are_one_line_and_exit_2(tmp_path, capsys):
    """In-process, through the command's entry point (the exit status is main's return
    value; test_render_command runs the real process)."""
    (tmp_path / "bad.json").write_text(json.dumps({"material": {"shinyness": 3}}))
    out = str(tmp_path / "x.png")
    assert cli_main(["render", str(tmp_path / "bad.json"), "-o", out]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'shininess'" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert cli_main(["render", str(tmp_path / "missing.json"), "-o", out]) == 2
    assert "scene file not found" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
