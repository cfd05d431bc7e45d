"""Misuse: outputs never lost or mixed, options validated, one-line errors, strict JSON,
and no information never reported as success. Commands run in-process
(``diffshade.cli.main``, ``data_synth.__main__.main``) unless a second process is the
point of the test."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import data_synth
import diffshade as ds
from data_synth.__main__ import main as synth_main
from diffshade.cli import main as cli_main

from .helpers import synth_dataset

REPO = Path(__file__).resolve().parent.parent


def strict_loads(text: str):
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # One structure (one batch to compile): what these tests check is the files.
    return synth_dataset(tmp_path_factory.mktemp("safety") / "D", 3, 16, preset="lecture")


# ------------------------------------------------------------ fit-batch --out


@pytest.mark.parametrize("name", ["manifest", "notes"])
def test_fit_batch_never_touches_a_file_that_is_not_its_output(dataset, tmp_path, capsys, name):
    target = dataset / "manifest.json" if name == "manifest" else tmp_path / "notes.json"
    if name == "notes":
        target.write_text(json.dumps({"a": 1, "b": [1, 2]}, indent=2))
    before = target.read_bytes()
    code = cli_main(["fit-batch", "--dataset", str(dataset), "--out", str(target)])
    line = one_line(capsys.readouterr().err)
    assert code == 2 and "not a fit-batch output" in line and str(target) in line
    assert target.read_bytes() == before
    assert len(data_synth.load(dataset)) == 3  # the dataset still loads


def test_fit_batch_resumes_only_its_own_run(dataset, tmp_path, capsys):
    out = tmp_path / "fits.jsonl"
    assert cli_main(["fit-batch", "--dataset", str(dataset), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    head = strict_loads(lines[0])
    assert head["format"] == "diffshade/fit-batch/1" and len(lines) == 4
    assert head["free"] == ["material.diffuse", "material.specular", "material.shininess"]
    capsys.readouterr()
    # Another --free: refused, file unchanged.
    before = out.read_bytes()
    code = cli_main(
        ["fit-batch", "--dataset", str(dataset), "--out", str(out), "--free", "material.diffuse"]
    )
    line = one_line(capsys.readouterr().err)
    assert code == 2 and "written by another run" in line and "free" in line
    assert out.read_bytes() == before
    # Another dataset (its manifest differs): refused, file unchanged.
    other = tmp_path / "E"
    assert (
        synth_main(["--n", "3", "--seed", "1", "--out", str(other), "--size", "16", "--quiet"]) == 0
    )
    code = cli_main(["fit-batch", "--dataset", str(other), "--out", str(out)])
    line = one_line(capsys.readouterr().err)
    assert code == 2 and "dataset_manifest_sha256" in line
    assert out.read_bytes() == before
    # The same run: an interrupted last line is cut and that item redone; nothing else.
    out.write_bytes(before[: before.rstrip(b"\n").rfind(b"\n") + 1] + b'{"id": "s0000')
    assert cli_main(["fit-batch", "--dataset", str(dataset), "--out", str(out)]) == 0
    again = out.read_text().splitlines()
    assert len(again) == 4 and again[:3] == lines[:3]
    assert sorted(strict_loads(x)["id"] for x in again[1:]) == ["s000000", "s000001", "s000002"]


def test_a_second_run_on_a_locked_output_exits_2(dataset, tmp_path):
    out = tmp_path / "fits.jsonl"
    with open(out, "ab") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "diffshade",
                "fit-batch",
                "--dataset",
                str(dataset),
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=300,
        )
    assert r.returncode == 2 and "in use" in one_line(r.stderr)
    assert out.read_bytes() == b""


def test_data_synth_locks_its_folder(tmp_path):
    root = tmp_path / "D"
    root.mkdir()
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "data_synth",
                "--n",
                "2",
                "--seed",
                "1",
                "--out",
                str(root),
                "--quiet",
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=300,
        )
    finally:
        os.close(fd)
    assert r.returncode == 2 and "in use" in one_line(r.stderr)
    assert list(root.iterdir()) == []


def test_two_data_synth_runs_with_different_seeds_never_both_succeed(tmp_path):
    root = tmp_path / "D"
    cmd = [
        sys.executable,
        "-m",
        "data_synth",
        "--n",
        "6",
        "--out",
        str(root),
        "--size",
        "16",
        "--quiet",
        "--seed",
    ]
    procs = [
        subprocess.Popen(
            [*cmd, s], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for s in ("1", "2")
    ]
    codes = [p.wait(timeout=300) for p in procs]
    assert sorted(codes)[0] == 0 and sorted(codes)[1] in (1, 2), codes
    winner = codes.index(0) + 1
    assert data_synth.load(root).settings["seed"] == winner


def test_data_synth_folder_errors_are_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert synth_main(["--n", "1", "--seed", "0", "--out", str(blocker / "D"), "--quiet"]) == 1
    assert "cannot create the folder" in one_line(capsys.readouterr().err)
    root = tmp_path / "D"
    assert (
        synth_main(["--n", "1", "--seed", "0", "--out", str(root), "--size", "8", "--quiet"]) == 0
    )
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["settings"] = [1, 2]
    (root / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    code = synth_main(["--n", "1", "--seed", "0", "--out", str(root), "--size", "8", "--resume"])
    assert code == 1 and "'settings' must be an object" in one_line(capsys.readouterr().err)


# ------------------------------------------------------------------ options


@pytest.mark.parametrize(
    "args, option",
    [
        (["fit", "--free", "material.diffuse", "s.json", "i.exr", "--noise", "-1"], "--noise"),
        (["fit", "--free", "material.diffuse", "s.json", "i.exr", "--noise", "0"], "--noise"),
        (["fit", "--free", "material.diffuse", "s.json", "i.exr", "--noise", "nan"], "--noise"),
        (
            ["fit", "--free", "material.diffuse", "s.json", "i.exr", "--max-steps", "0"],
            "--max-steps",
        ),
        (
            ["fit", "--free", "material.diffuse", "s.json", "i.exr", "--max-steps", "-5"],
            "--max-steps",
        ),
        (["fit-batch", "--dataset", "D", "--chunk", "-1"], "--chunk"),
        (["fit-batch", "--dataset", "D", "--chunk", "0"], "--chunk"),
        (["fit-batch", "--dataset", "D", "--starts", "0"], "--starts"),
        (["fit-batch", "--dataset", "D", "--starts", "-3"], "--starts"),
    ],
)
def test_bad_options_are_refused_where_parsed(args, option, capsys):
    assert cli_main(args) == 2
    line = one_line(capsys.readouterr().err)
    assert option in line and "expected" in line


def test_the_python_api_validates_the_same_options():
    s = ds.Scene(viewport=ds.Viewport(8, 8), channels="mono")
    image = np.zeros((8, 8, 1))
    for kw, field in [
        ({"noise": -1.0}, "noise"),
        ({"noise": 0.0}, "noise"),
        ({"noise": float("nan")}, "noise"),
        ({"max_steps": 0}, "max_steps"),
    ]:
        with pytest.raises(ValueError, match=field):
            ds.fit((s, image), "material.diffuse", **kw)
    with pytest.raises(ValueError, match="starts"):
        ds.fit_batch([(s, image[None])], "material.diffuse", starts=0)
    with pytest.raises(ValueError, match="empty"):
        ds.fit_batch([(s, image[:0][None][:0])], "material.diffuse")
    with pytest.raises(ValueError, match="views"):
        ds.fit(None, "material.diffuse")
    with pytest.raises(ValueError, match="coarse_to_fine"):
        ds.fit((s, image), "material.diffuse", coarse_to_fine=-1)
    with pytest.raises(ValueError, match="separable"):
        ds.fit((s, image), "material.diffuse", separable="maybe")
    with pytest.raises(ValueError, match="image path"):
        ds.read_image(None)
    with pytest.raises(ValueError, match="image path"):
        ds.write_image(None, image)


# ---------------------------------------------------- no information, exit status


@pytest.mark.parametrize("kind", ["nan", "inf", "saturated", "zero_weight"])
def test_no_usable_pixel_is_not_success(kind):
    s = ds.Scene(viewport=ds.Viewport(12, 12), channels="mono", material=ds.Material(diffuse=0.8))
    value = {"nan": np.nan, "inf": np.inf, "saturated": 1.0, "zero_weight": 0.3}[kind]
    image = np.full((12, 12, 1), value)
    weight = np.zeros((12, 12)) if kind == "zero_weight" else None
    r = ds.fit(ds.View(s, image, weight), "material.diffuse")
    assert r.status == "no_information" and not r.converged and r.misfit is None
    assert r.params["material.diffuse"] == pytest.approx(0.8)  # the start, kept
    assert "no pixel carries information" in r.report[0]
    strict_loads(json.dumps(r.to_json(), allow_nan=False))


def test_fit_exit_statuses_and_strict_json(tmp_path, capsys):
    s = ds.Scene(viewport=ds.Viewport(12, 12), channels="mono")
    ds.save_scene(s, tmp_path / "s.json")
    ds.write_image(tmp_path / "ok.exr", np.asarray(ds.render(s)))
    ds.write_image(tmp_path / "sat.exr", np.ones((12, 12, 1)))
    args = ["fit", "--free", "material.diffuse", str(tmp_path / "s.json"), "--json"]
    assert cli_main([*args[:-1], str(tmp_path / "ok.exr"), "--json"]) == 0
    assert strict_loads(capsys.readouterr().out)["status"] == "successful"
    assert cli_main([*args[:-1], str(tmp_path / "sat.exr"), "--json"]) == 1
    out = strict_loads(capsys.readouterr().out)
    assert out["status"] == "no_information" and out["rms"] is None and out["misfit"] is None


# ------------------------------------------------------------ one-line errors


def test_python_api_bad_input_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="scene: expected a file path"):
        ds.load_scene(None)
    with pytest.raises(ValueError, match="ds.load_scene"):
        ds.render("x.json")
    with pytest.raises(ValueError, match="nested too deeply"):
        ds.load_scene('{"a": ' + "[" * 100000 + "]" * 100000 + "}")
    with pytest.raises(ValueError, match="digits is too large"):
        ds.load_scene('{"material": {"shininess": ' + "9" * 400 + "}}")
    with pytest.raises(ValueError, match="too large"):
        ds.load_scene('{"material": {"shininess": 1e999}}')
    junk = tmp_path / "junk.stl"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match="not a mesh file that trimesh can read"):
        ds.render(ds.Scene(viewport=ds.Viewport(8, 8), geometry=ds.Mesh(path=str(junk))))


@pytest.mark.parametrize(
    "text, expected",
    [
        ('{"material": {"diffuse": [0.5, null, 0.5]}}', "got [0.5, null, 0.5]"),
        ('{"material": {"shininess": "25"}}', 'got "25"'),
        ('{"material": {"shininess": 25, "shininess": 30}}', "duplicate key 'shininess'"),
        ('{"material": {"shininess": NaN}}', "NaN is not a JSON number"),
        ('{"lights": [{"position": [0, 0, "1", 0]}]}', "lights[0].position"),
    ],
)
def test_scene_values_of_the_wrong_type_are_named(text, expected):
    with pytest.raises(ValueError) as e:
        ds.load_scene(text)
    assert expected in str(e.value)


def test_file_errors_name_the_file(tmp_path, capsys):
    bad = tmp_path / "latin1.json"
    bad.write_bytes(b'{"material": {"diffuse": 0.5}} \xe9')
    with pytest.raises(ValueError, match="latin1.json: not UTF-8"):
        ds.load_scene(bad)
    assert cli_main(["render", "/dev/zero", "-o", str(tmp_path / "x.exr")]) == 2
    assert "too large for a scene file" in one_line(capsys.readouterr().err)
    s = ds.Scene(viewport=ds.Viewport(8, 8))
    with pytest.raises(FileNotFoundError, match="output folder .* does not exist"):
        ds.write_image(tmp_path / "missing" / "x.exr", np.zeros((8, 8, 3)))
    with pytest.raises(ValueError, match="float32's range"):
        ds.write_image(tmp_path / "big.exr", np.full((8, 8, 3), 1e39))
    assert not (tmp_path / "big.exr").exists()
    good = tmp_path / "good.exr"
    ds.write_image(good, np.asarray(ds.render(s)))
    cut = tmp_path / "cut.exr"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ds.ImageFileError) as e:
        ds.read_image(cut)
    message = str(e.value)
    assert "\n" not in message
    parts = message.split("; ")
    assert len(parts) == len(set(parts)), message


# ------------------------------------------------------------ the data's floor


def test_standard_errors_respect_a_float32_renders_precision(tmp_path):
    """The issue's case: a float32 render written as EXR and fitted in float64. The
    residuals (about 1e-8) are the render's rounding, not noise: the standard errors use
    the floor of the data (a float32 render's error), so the truth lies within 3 of them
    (the residual-based errors put the specular 80 sigma away)."""
    import jax.numpy as jnp

    truth = ds.Scene(
        viewport=ds.Viewport(96, 96),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(diffuse=(0.5, 0.4, 0.3), specular=(0.9, 0.9, 0.9), shininess=25.0),
    )
    path = tmp_path / "f32.exr"
    ds.write_image(path, np.asarray(ds.render(ds.cast(truth, jnp.float32))))
    start = ds.Scene(
        viewport=ds.Viewport(96, 96),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(diffuse=0.6, specular=0.6, shininess=15.0),
    )
    free = "material.diffuse,material.specular,material.shininess"
    r = ds.fit((start, ds.read_image(path)), free)
    assert r.status == "successful" and r.noise_source == "the data's floor"
    want = np.concatenate([[0.5, 0.4, 0.3], [0.9] * 3, [25.0]])
    z = np.abs(r.values - want) / r.errors
    assert np.all(z < 3), z


def test_a_start_on_a_flat_region_does_not_end_confidently_wrong():
    """The issue's case: the lecture's smooth-shaded sphere (its highlight vertices
    saturate, so the clamp breaks the closed form) from shininess 1e30 (the highlight a
    single point, the gradient in shininess 0). The scan restart finds the highlight,
    and its result, though the closed form does not hold there, is finished by the
    plain solve: the fit recovers the truth instead of stopping with a wrong diffuse."""
    view = ds.Viewport(96, 96)
    image = np.asarray(ds.render(ds.lecture_scene(viewport=view)))
    start = ds.lecture_scene(
        viewport=view, material=ds.Material(diffuse=0.5, specular=1.0, shininess=1e30)
    )
    r = ds.fit((start, image), "material.diffuse,material.specular,material.shininess")
    assert r.status == "successful" and r.misfit is False
    assert r.params["material.shininess"] == pytest.approx(25.0, rel=1e-6)
    assert np.allclose(r.params["material.diffuse"], 0.5, rtol=1e-6)


# ------------------------------------------------------------------ memory


@pytest.fixture
def small_limit():
    ds.set_max_memory("300M")
    yield
    ds.set_max_memory(None)


def test_work_over_the_memory_limit_is_refused_before_it_starts(small_limit, tmp_path):
    big = ds.Scene(viewport=ds.Viewport(8192, 8192))
    with pytest.raises(ds.MemoryLimitError, match=r"8192x8192 render: needs about .* 300.0 MiB"):
        ds.render(big)
    ds.render(ds.Scene(viewport=ds.Viewport(64, 64)))  # small work still runs
    s = ds.Scene(viewport=ds.Viewport(1024, 1024))
    image = np.zeros((1024, 1024, 3))
    ds.set_max_memory("500M")
    with pytest.raises(ds.MemoryLimitError, match="a fit of .* residuals"):
        ds.fit((s, image), "material.diffuse,material.specular,material.shininess")
    with pytest.raises(ValueError, match="max_memory: expected a size"):
        ds.set_max_memory("lots")


def test_the_commands_take_max_memory(tmp_path, capsys):
    ds.save_scene(ds.Scene(viewport=ds.Viewport(8192, 8192)), tmp_path / "big.json")
    code = cli_main(
        [
            "render",
            str(tmp_path / "big.json"),
            "-o",
            str(tmp_path / "x.exr"),
            "--max-memory",
            "300M",
        ]
    )
    assert code == 2 and "memory limit of 300.0 MiB" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "x.exr").exists()
    ds.set_max_memory(None)
    assert cli_main(["render", "x.json", "-o", "y.exr", "--max-memory", "0.1K"]) == 2
    assert "--max-memory" in one_line(capsys.readouterr().err)
    code = synth_main(
        [
            "--n",
            "1",
            "--seed",
            "0",
            "--out",
            str(tmp_path / "D"),
            "--size",
            "4096",
            "--max-memory",
            "300M",
            "--quiet",
        ]
    )
    assert code == 2 and "memory limit" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "D").exists()
    ds.set_max_memory(None)


@pytest.mark.parametrize("case", ["sphere", "mesh", "perspective"])
def test_a_render_over_the_limit_is_made_in_bands_that_fit(case):
    """Bands of rows, each the camera cut to its rows: the same pixels are covered, and
    the image equals the whole render to rounding. Measured here (120x97 in 30-row
    bands): 2.7e-14 on the sphere; 7.2e-7 on the lecture's mesh, whose rasterizer's
    weights carry float32-level rounding. Bounds: 1e-12 and 5e-6 (about 7x the
    measured)."""
    from diffshade import _memory, _render

    kw = dict(
        viewport=ds.Viewport(120, 97),
        geometry=ds.GlutSphere(1.0, 20, 16) if case == "mesh" else ds.Sphere(),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(specular=0.5, shininess=20.0),
    )
    if case == "perspective":
        kw["projection"] = ds.Perspective(40.0, 1.2, 1.0, 10.0)
        kw["modelview"] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -4], [0, 0, 0, 1]]
    scene = ds.Scene(**kw)
    whole = np.asarray(ds.render(scene))
    per_row = _memory.render_bytes(1, 120, 8) - _memory.render_bytes(0, 120, 8)
    ds.set_max_memory(_memory.render_bytes(0, 120, 8) + 120 * 97 * 4 * 8 + 30 * per_row)
    try:
        rows = _render._band_rows(scene, 8)
        assert rows is not None and 1 <= rows < 97
        banded = np.asarray(ds.render(scene))
    finally:
        ds.set_max_memory(None)
    covered = np.asarray(ds.fragments(scene).covered).reshape(97, 120)
    assert covered.sum() > 1000  # the scene shows its geometry
    np.testing.assert_array_equal(banded.sum(-1) > 0, whole.sum(-1) > 0)
    np.testing.assert_allclose(banded, whole, rtol=0, atol=5e-6 if case == "mesh" else 1e-12)
