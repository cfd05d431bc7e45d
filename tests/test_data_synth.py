"""data_synth: determinism, truth round trip, resume, refusal, corruption, noise, nested
conditions and the command line.

Small datasets (a few samples of 32x32) keep this module fast; the process runs with
``jax_enable_x64`` (conftest) while the command line runs without it, and both must
write the same bytes.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import data_synth._generate as generator
import diffshade as ds
from data_synth import DatasetError
from data_synth.__main__ import main as synth_main
from diffshade._progress import Progress

ROOT = Path(__file__).resolve().parents[1]
SIZE = 32
GENERAL = dict(n=6, seed=7, preset="general", size=SIZE, progress=False)


def files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by relative path."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def shade32(scene: ds.Scene, **kw):
    """Render ``scene`` in float32, as the generator does (the geometry stage eagerly)."""
    scene = ds.cast(scene, jnp.float32)
    return ds.shade(scene, ds.fragments(scene), **kw)


def render32(scene: ds.Scene) -> np.ndarray:
    return np.asarray(shade32(scene))


@pytest.fixture(scope="module")
def general(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("general") / "data"
    data_synth.generate(out, **GENERAL)
    return out


@pytest.fixture(scope="module")
def nested(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("nested") / "data"
    data_synth.generate(out, n=8, seed=3, preset="nested", size=SIZE, progress=False)
    return out


# ------------------------------------------------------------------ determinism


def test_same_seed_gives_the_same_bytes(general, tmp_path):
    summary = data_synth.generate(tmp_path / "again", **GENERAL)
    assert (summary.generated, summary.reused) == (6, 0)
    a, b = files(general), files(tmp_path / "again")
    assert sorted(a) == sorted(b)
    assert len(a) == 1 + 6 * 2  # manifest, and per sample an EXR and a scene JSON
    assert all(a[k] == b[k] for k in a)
    other = data_synth.generate(tmp_path / "other", **(GENERAL | dict(n=2, seed=8)))
    assert other.generated == 2
    assert files(tmp_path / "other")["s000000/v0.exr"] != a["s000000/v0.exr"]


def test_manifest_is_relative_and_complete(general):
    text = (general / "manifest.json").read_text()
    assert str(general) not in text and str(ROOT) not in text
    m = json.loads(text)
    assert m["format"] == data_synth.FORMAT and m["complete"] is True
    assert m["settings"] == dict(
        n=6, seed=7, preset="general", noise="none", bits="float", size=SIZE
    )
    assert m["diffshade_version"] == ds.__version__
    assert [s["id"] for s in m["samples"]] == [f"s{k:06d}" for k in range(6)]
    view = m["samples"][0]["views"][0]
    assert view["scene"] == "s000000/v0.json" and view["images"] == {"exr": "s000000/v0.exr"}
    assert set(view["sha256"]) == {"s000000/v0.json", "s000000/v0.exr"}


# --------------------------------------------------------------- truth round trip


def _blank(scene: ds.Scene, truth: dict) -> ds.Scene:
    """``scene`` with every truth parameter replaced by something else."""
    other = {}
    for name, value in truth.items():
        if name.endswith(".position"):
            other[name] = [0.5, -0.5, 3.0]
        elif isinstance(value, list):
            other[name] = [0.3, 0.6, 0.9]
        else:
            other[name] = 2.0
    return data_synth.with_truth(scene, other)


def _check_round_trip(data: data_synth.Dataset) -> None:
    for sample in data:
        for view in sample.views:
            assert data_synth.truth_of(view.scene) == view.truth
            assert sample.truth.items() <= view.truth.items()
            scene = data_synth.with_truth(_blank(view.scene, view.truth), view.truth)
            np.testing.assert_array_equal(render32(scene), view.image)
            header = ds.read_image_scene(view.exr_path)
            assert ds.scene_to_dict(header) == ds.scene_to_dict(view.scene)


def test_truth_re_renders_the_stored_image(general):
    data = data_synth.load(general)
    assert len(data) == 6 and data.settings["preset"] == "general"
    assert all(s.model is None and len(s.views) == 1 for s in data)
    _check_round_trip(data)


def test_attenuation_views_share_all_but_the_light_position(tmp_path):
    data_synth.generate(tmp_path, n=2, seed=1, preset="attenuation", size=SIZE, progress=False)
    data = data_synth.load(tmp_path)
    _check_round_trip(data)
    for sample in data:
        assert len(sample.views) == 3
        assert "lights[0].position" not in sample.truth
        assert sample.truth["lights[0].constant_attenuation"] == 1.0
        assert sample.truth["lights[0].linear_attenuation"] > 0
        assert sample.truth["lights[0].quadratic_attenuation"] > 0
        p = [np.asarray(v.truth["lights[0].position"]) for v in sample.views]
        np.testing.assert_allclose(np.linalg.norm(p[1]) / np.linalg.norm(p[0]), 2, rtol=1e-3)
        np.testing.assert_allclose(np.linalg.norm(p[2]) / np.linalg.norm(p[0]), 4, rtol=1e-3)
        peaks = [_diffuse(v.scene).max() for v in sample.views]  # att(f d - 1) d_m I
        assert peaks[0] > peaks[1] > peaks[2]


def test_with_truth_names_bad_parameters(general):
    scene = data_synth.load(general)[0].views[0].scene
    with pytest.raises(ValueError, match="lights\\[5\\]"):
        data_synth.with_truth(scene, {"lights[5].diffuse": [1, 1, 1]})
    with pytest.raises(ValueError, match="shinyness"):
        data_synth.with_truth(scene, {"material.shinyness": 3.0})


# ----------------------------------------------------------------------- resume


def _truncate(folder: Path, keep: int) -> None:
    path = folder / "manifest.json"
    m = json.loads(path.read_text())
    m["samples"], m["complete"] = m["samples"][:keep], False
    path.write_text(json.dumps(m))


def test_resume_after_a_truncated_manifest_is_byte_identical(general, tmp_path):
    crashed = tmp_path / "crashed"
    shutil.copytree(general, crashed)
    _truncate(crashed, 3)
    (crashed / "s000005" / "v0.exr").unlink()  # the last sample's image is gone
    (crashed / "s000001" / "v0.json").write_text("{}")  # a listed file, damaged
    (crashed / "s000004" / ".v0.abc123.tmp.exr").write_bytes(b"half")  # a killed write
    with pytest.raises(DatasetError, match="incomplete"):
        data_synth.load(crashed)
    with pytest.raises(DatasetError, match="s000001/v0.json: corrupt"):
        data_synth.load(crashed, partial=True)
    summary = data_synth.generate(crashed, **GENERAL, resume=True)
    assert (summary.generated, summary.reused) == (4, 2)
    assert files(crashed) == files(general)


def test_resume_after_a_crash_mid_run(general, tmp_path, monkeypatch):
    make_sample = generator.make_sample

    def crash_at_4(job, index):
        if index == 4:
            raise RuntimeError("simulated crash")
        return make_sample(job, index)

    monkeypatch.setattr(generator, "make_sample", crash_at_4)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="simulated crash"):
        data_synth.generate(out, **GENERAL)
    partial = data_synth.load(out, partial=True)
    assert [s.id for s in partial] == ["s000000", "s000001", "s000002", "s000003"]
    assert not partial.complete
    monkeypatch.setattr(generator, "make_sample", make_sample)
    summary = data_synth.generate(out, **GENERAL, resume=True)
    assert (summary.generated, summary.reused) == (2, 4)
    assert files(out) == files(general)


# ---------------------------------------------------------------------- refusal


def test_refuses_to_overwrite(general, tmp_path):
    before = files(general)
    with pytest.raises(DatasetError, match="--resume") as e:
        data_synth.generate(general, **GENERAL)
    assert "already holds this dataset" in str(e.value)
    for change in (dict(seed=8), dict(preset="lecture"), dict(noise="gaussian:0.1")):
        for resume in (False, True):
            with pytest.raises(DatasetError, match="different dataset") as e:
                data_synth.generate(general, **(GENERAL | change), resume=resume)
            key = next(iter(change))
            assert f"{key} " in str(e.value)
    assert files(general) == before
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        data_synth.generate(tmp_path, **GENERAL, resume=True)
    assert files(tmp_path) == {"notes.txt": b"mine"}


# --------------------------------------------------------------------- corruption


def test_load_names_a_corrupt_or_missing_file(general, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(general, bad)
    exr = bad / "s000002" / "v0.exr"
    data = bytearray(exr.read_bytes())
    data[len(data) // 2] ^= 0x01
    exr.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupt") as e:
        data_synth.load(bad)
    assert str(exr) in str(e.value)
    (bad / "s000003" / "v0.json").unlink()
    shutil.copy(general / "s000002" / "v0.exr", exr)
    with pytest.raises(DatasetError, match="missing") as e:
        data_synth.load(bad)
    assert str(bad / "s000003" / "v0.json") in str(e.value)
    with pytest.raises(DatasetError, match="manifest.json"):
        data_synth.load(tmp_path / "nowhere")


# -------------------------------------------------------------------------- noise


def _lecture(out: Path, noise: str, bits: str | int = "float") -> data_synth.Dataset:
    data_synth.generate(
        out, n=2, seed=5, preset="lecture", noise=noise, bits=bits, size=SIZE, progress=False
    )
    return data_synth.load(out)


def test_gaussian_noise_has_the_asked_sigma(tmp_path):
    data = _lecture(tmp_path, "gaussian:0.05")
    assert data.settings["noise"] == "gaussian:0.05"
    diff = np.concatenate([(v.image - render32(v.scene)).ravel() for s in data for v in s.views])
    assert abs(diff.std() - 0.05) < 0.003 and abs(diff.mean()) < 0.003
    assert (diff < 0).any()  # not clipped: the black background gets noise too


def test_poisson_noise_counts_photons(tmp_path):
    peak = 200.0
    data = _lecture(tmp_path, f"poisson:{peak:g}")
    for sample in data:
        image, clean = sample.views[0].image, render32(sample.views[0].scene)
        counts = image.astype(np.float64) * peak
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)
        assert np.all(image[clean == 0] == 0)
        lit = clean > 0.05
        var = np.mean((image - clean)[lit] ** 2)
        assert abs(var / np.mean(clean[lit] / peak) - 1) < 0.15


def test_8bit_png_is_the_quantized_noisy_image(tmp_path):
    data = _lecture(tmp_path, "gaussian:0.02", bits=8)
    assert data.settings["bits"] == "8"
    for sample in data:
        view = sample.views[0]
        assert view.image_path == view.png_path and view.png_path.suffix == ".png"
        levels = view.image.astype(np.float64) * 255
        np.testing.assert_allclose(levels, np.round(levels), atol=1e-4)
        noisy = ds.read_image(view.exr_path)
        np.testing.assert_array_equal(ds.to_8bit(noisy), np.round(levels).astype(np.uint8))


def test_noise_specs():
    assert data_synth.parse_noise(None).spec == "none"
    assert data_synth.parse_noise("gaussian:1e-2").spec == "gaussian:0.01"
    assert data_synth.parse_noise("poisson:100").spec == "poisson:100.0"
    for bad in ("gauss:1", "gaussian", "gaussian:-1", "poisson:x", "none:3", "poisson:inf"):
        with pytest.raises(ValueError, match="noise"):
            data_synth.parse_noise(bad)
    rng = np.random.default_rng(0)
    image = np.full((4, 4, 3), 0.5, np.float32)
    assert data_synth.add_noise(image, data_synth.parse_noise("none"), rng) is not None
    with pytest.raises(ValueError, match="size"):
        data_synth.make_settings(1, 0, "general", None, "float", 2)
    with pytest.raises(ValueError, match="preset"):
        data_synth.make_settings(1, 0, "lectures", None, "float", 32)
    with pytest.raises(ValueError, match="bits"):
        data_synth.make_settings(1, 0, "general", None, 16, 32)
    with pytest.raises(ValueError, match="seed"):
        data_synth.make_settings(1, -1, "general", None, "float", 32)


# ------------------------------------------------------------------------- nested


def _with_light(scene: ds.Scene, **changes) -> ds.Scene:
    d = ds.scene_to_dict(scene)
    d["lights"][0].update(changes)
    return ds.cast(ds.scene_from_dict(d), jnp.float32)


def _diffuse(scene: ds.Scene) -> np.ndarray:
    _, terms = shade32(scene, terms=True)
    return np.asarray(terms.diffuse[0]).max(-1)


def test_nested_models_and_their_visibility(nested):
    data = data_synth.load(nested)
    assert [s.model for s in data] == [data_synth.MODELS[k % 4] for k in range(8)]
    for sample in data:
        scene, truth, model = sample.views[0].scene, sample.truth, sample.model
        light = ds.scene_to_dict(scene)["lights"][0]
        assert light["position"][3] == 1.0  # one positional light: few compiles
        assert set(sample.model_params) <= set(truth)
        _, terms = shade32(scene, terms=True)
        specular = np.asarray(terms.specular[0])
        if "specular" in model:
            assert min(truth["material.specular"]) >= 0.2
            p = np.asarray(light["position"][:3])
            assert np.degrees(np.arccos(p[2] / np.linalg.norm(p))) <= 45.0 + 1e-6
            assert specular.min(-1).max() >= 0.1 - 1e-4
        else:
            assert truth["material.specular"] == [0.0, 0.0, 0.0] and not specular.any()
        plain = _diffuse(_with_light(scene, linear_attenuation=0.0, quadratic_attenuation=0.0))
        if "attenuation" in model:
            reached = plain > 1e-3
            att = _diffuse(scene)[reached] / plain[reached]
            assert (att.max() - att.min()) / att.max() >= 0.1 - 1e-3
        else:
            assert truth["lights[0].linear_attenuation"] == 0.0
            assert truth["lights[0].quadratic_attenuation"] == 0.0
        if "spot" in model:
            lit = _diffuse(_with_light(scene, spot_cutoff=180.0, spot_exponent=0.0)) > 0
            inside = lit & (_diffuse(scene) > 0)
            need = max(3, 0.05 * lit.sum())
            assert inside.sum() >= need and (lit & ~inside).sum() >= need
        else:
            assert light["spot_cutoff"] == 180.0


# --------------------------------------------------------------------- progress


def test_progress_bar(capsys, tmp_path):
    data_synth.generate(tmp_path, n=1, seed=0, preset="lecture", size=SIZE)
    err = capsys.readouterr().err
    assert err.startswith("samples 1/1 [") and "\r" not in err and err.count("\n") == 1

    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    bar = Progress(4, stream=stream)
    for k in range(1, 5):
        bar.update(k)
    bar.close(4)
    assert stream.getvalue().startswith("\rsamples 1/4 [=======>")
    assert stream.getvalue().endswith("\n")


# ---------------------------------------------------------------- command line


def cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("JAX_ENABLE_X64", None)
    return subprocess.run(
        [sys.executable, "-m", "data_synth", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_command_line(tmp_path, capsys):
    args = ["--n", "2", "--seed", "4", "--preset", "lecture", "--size", "16"]
    args += ["--noise", "gaussian:0.01", "--bits", "8"]
    r = cli(*args, "--out", str(tmp_path / "cli"))
    assert r.returncode == 0, r.stderr
    assert "samples 2/2" in r.stderr and "manifest.json" in r.stdout
    data_synth.generate(
        tmp_path / "api", 2, 4, "lecture", "gaussian:0.01", 8, 16, progress=False
    )  # with jax_enable_x64, in this process: the same bytes
    assert files(tmp_path / "cli") == files(tmp_path / "api")
    # The error paths in-process, through the command's entry point.
    capsys.readouterr()
    assert synth_main([*args, "--out", str(tmp_path / "cli")]) == 1
    err = capsys.readouterr().err
    assert "--resume" in err and "Traceback" not in err
    bad = ["--n", "2", "--seed", "4", "--out", str(tmp_path / "x"), "--noise", "gauss:1"]
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error
        synth_main(bad)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--noise" in err and "gaussian:SIGMA" in err
    assert "Traceback" not in err and not (tmp_path / "x").exists()
