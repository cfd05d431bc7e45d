"""Targets on the command line: straight alpha, mesh paths relative to the scene file,
masks and weights, and the images ``diffshade fit`` writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh
from PIL import Image

import diffshade as ds
from diffshade._io import read_image_alpha
from diffshade.cli import main

SCENE = {
    "viewport": {"width": 48, "height": 48},
    "lights": [{"position": [1, 1, 1, 0]}],
    "material": {"diffuse": [0.5, 0.5, 0.5, 1]},
}
FREE = "material.diffuse"


def with_diffuse(scene: ds.Scene, rgb) -> ds.Scene:
    d = ds.scene_to_dict(scene)
    d["material"]["diffuse"] = [*map(float, rgb), 1.0]
    return ds.cast(ds.scene_from_dict(d), scene.dtype)


def render(rgb) -> np.ndarray:
    return np.array(ds.render(with_diffuse(ds.load_scene(SCENE), rgb)))


def two_halves() -> np.ndarray:
    """Diffuse (0.3, 0.6, 0.4) left of the middle column, (0.7, 0.2, 0.5) right of it:
    no single diffuse color explains both, so what is fitted depends on the weights."""
    image = render((0.7, 0.2, 0.5))
    image[:, :24] = render((0.3, 0.6, 0.4))[:, :24]
    return image


def left_half(channels: int = 3) -> np.ndarray:
    m = np.zeros((48, 48, channels))
    m[:, :24] = 1.0
    return m


def fit_json(capsys, *args) -> tuple[int, dict]:
    status = main(["fit", "--free", FREE, *map(str, args), "--json"])
    return status, json.loads(capsys.readouterr().out)


def python_fit(views) -> ds.FitResult:
    """``ds.fit`` as ``diffshade fit`` calls it by default."""
    return ds.fit(views, FREE, ds.make_solver("lm"), separable="auto", max_steps=256)


def png_bytes(path) -> np.ndarray:
    """The values a PNG stores, read by Pillow (not by OpenImageIO)."""
    with Image.open(path) as im:
        return np.asarray(im)


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(SCENE))
    return path


# ------------------------------------------------------------------------ alpha


def test_rgba_png_stores_straight_alpha(tmp_path):
    ds.write_image(tmp_path / "a.png", np.full((2, 3, 4), [0.8, 0.8, 0.8, 0.25]))
    assert png_bytes(tmp_path / "a.png").tolist() == [[[204, 204, 204, 64]] * 3] * 2
    back, alpha = read_image_alpha(tmp_path / "a.png")
    np.testing.assert_array_equal(back[0, 0], np.float32([204, 204, 204, 64]) / np.float32(255))
    np.testing.assert_array_equal(alpha, back[..., 3])
    # EXR keeps the values as given too
    rgba = np.full((2, 3, 4), [0.8, 0.1, 0.3, 0.25])
    ds.write_image(tmp_path / "a.exr", rgba)
    back, alpha = read_image_alpha(tmp_path / "a.exr")
    np.testing.assert_array_equal(back, rgba.astype(np.float32))
    np.testing.assert_array_equal(alpha, np.float32(0.25))
    # no alpha: None
    ds.write_image(tmp_path / "c.png", np.full((2, 3, 3), 0.5))
    assert read_image_alpha(tmp_path / "c.png")[1] is None


def test_a_png_written_elsewhere_reads_as_stored(tmp_path):
    stored = np.zeros((4, 5, 4), np.uint8)
    stored[..., :3] = [200, 100, 50]
    stored[..., 3] = [[0, 1, 128, 254, 255]]
    Image.fromarray(stored, "RGBA").save(tmp_path / "p.png")
    back = ds.read_image(tmp_path / "p.png")
    np.testing.assert_array_equal(np.round(back * 255).astype(np.uint8), stored)


# ------------------------------------------------------------------ mesh paths


def test_mesh_paths_are_relative_to_the_scene_file(tmp_path, monkeypatch):
    folder, elsewhere = tmp_path / "A", tmp_path / "B"
    folder.mkdir()
    elsewhere.mkdir()
    trimesh.creation.icosphere(2).export(folder / "m.obj")
    d = {**SCENE, "geometry": {"type": "mesh", "path": "m.obj"}, "shade_model": "smooth"}
    (folder / "s.json").write_text(json.dumps(d))
    monkeypatch.chdir(folder)
    here = ds.load_scene("s.json")
    want = np.asarray(ds.render(here))
    assert want.max() > 0.3  # the mesh is drawn
    monkeypatch.chdir(elsewhere)
    there = ds.load_scene(folder / "s.json")
    np.testing.assert_array_equal(np.asarray(ds.render(there)), want)
    # The path is kept as written: saved scenes hold no folder of this machine.
    assert ds.scene_to_dict(there)["geometry"] == {"type": "mesh", "path": "m.obj"}
    ds.save_scene(there, elsewhere / "saved.json")
    assert '"path": "m.obj"' in (elsewhere / "saved.json").read_text()
    assert str(folder) not in (elsewhere / "saved.json").read_text()
    # A dict or a JSON string: the current folder.
    with pytest.raises(ValueError, match=r"Mesh.path: no such file: m.obj"):
        ds.load_scene(d)
    with pytest.raises(ValueError, match=r"Mesh.path: no such file: m.obj"):
        ds.load_scene(json.dumps(d))
    # and a saved file beside no mesh names where it looked
    with pytest.raises(ValueError, match=r"no such file: m.obj \(looked for .*B.m.obj\)"):
        ds.load_scene(elsewhere / "saved.json")
    # A dataset's scene with its truth set keeps the folder too.
    import data_synth

    truth = data_synth.with_truth(there, {"material.diffuse": [0.3, 0.3, 0.3]})
    assert truth.geometry.file == folder / "m.obj"
    assert 0.1 < float(np.asarray(ds.render(truth)).max()) < want.max()
    # An absolute path stays as it is, whatever the base.
    absolute = ds.Mesh(str(folder / "m.obj"), base=str(elsewhere))
    assert absolute.file == folder / "m.obj"
    # The render command and an EXR header resolve against their files too.
    assert main(["render", str(folder / "s.json"), "-o", str(folder / "m.exr")]) == 0
    np.testing.assert_allclose(ds.read_image(folder / "m.exr"), want, atol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(ds.render(ds.read_image_scene(folder / "m.exr"))), want
    )


# ------------------------------------------------------------- masks and weights


def test_mask_changes_the_fit_as_a_python_weight_does(tmp_path, scene_file, capsys):
    target = two_halves()
    ds.write_image(tmp_path / "t.exr", target)
    ds.write_image(tmp_path / "m.png", left_half())
    status, out = fit_json(capsys, scene_file, tmp_path / "t.exr", "--mask", tmp_path / "m.png")
    assert status == 0 and out["written"] == []
    scene, image = ds.load_scene(scene_file), ds.read_image(tmp_path / "t.exr")
    want = python_fit(ds.View(scene, image, weight=left_half(1)[..., 0]))
    np.testing.assert_allclose(out["params"][FREE], want.params[FREE], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out["params"][FREE], (0.3, 0.6, 0.4), atol=1e-6)
    _, unmasked = fit_json(capsys, scene_file, tmp_path / "t.exr")
    assert np.max(np.abs(np.subtract(unmasked["params"][FREE], (0.3, 0.6, 0.4)))) > 0.05


def test_masks_per_view_and_a_weight_for_all_multiply(tmp_path, scene_file, capsys):
    target = two_halves()
    ds.write_image(tmp_path / "t.exr", target)
    ds.write_image(tmp_path / "m0.png", left_half())
    ds.write_image(tmp_path / "m1.png", 1.0 - left_half())
    weight = np.broadcast_to(np.linspace(0.5, 2.0, 48)[:, None, None], (48, 48, 3)).copy()
    weight[..., 1] *= 3.0  # one weight per color channel
    ds.write_image(tmp_path / "w.exr", weight)
    status, out = fit_json(
        capsys,
        *(scene_file, tmp_path / "t.exr", scene_file, tmp_path / "t.exr"),
        *("--mask", tmp_path / "m0.png", "--mask", tmp_path / "m1.png"),
        *("--weight", tmp_path / "w.exr"),
    )
    assert status in (0, 1)  # two halves that one color cannot explain: a misfit, maybe
    scene, image = ds.load_scene(scene_file), ds.read_image(tmp_path / "t.exr")
    w = ds.read_image(tmp_path / "w.exr").astype(np.float64)
    views = [
        ds.View(scene, image, weight=left_half() * w),
        ds.View(scene, image, weight=(1.0 - left_half()) * w),
    ]
    want = python_fit(views)
    np.testing.assert_allclose(out["params"][FREE], want.params[FREE], rtol=1e-9, atol=1e-12)
    assert out["status"] == want.status


def test_mask_alpha_uses_each_targets_alpha(tmp_path, scene_file, capsys):
    rgba = np.concatenate([two_halves(), left_half(1)], axis=-1)
    ds.write_image(tmp_path / "t.png", rgba)
    ds.write_image(tmp_path / "m.png", left_half())
    _, by_alpha = fit_json(capsys, scene_file, tmp_path / "t.png", "--mask", "alpha")
    _, by_file = fit_json(capsys, scene_file, tmp_path / "t.png", "--mask", tmp_path / "m.png")
    assert by_alpha["params"] == by_file["params"]
    ds.write_image(tmp_path / "opaque.png", two_halves())
    assert (
        main(
            [
                "fit",
                "--free",
                FREE,
                str(scene_file),
                str(tmp_path / "opaque.png"),
                "--mask",
                "alpha",
            ]
        )
        == 2
    )
    assert "--mask alpha: " in capsys.readouterr().err


def test_a_straight_alpha_target_fits_as_the_opaque_one(tmp_path, scene_file, capsys):
    rgb = render((0.3, 0.6, 0.4))
    ds.write_image(tmp_path / "opaque.png", rgb)
    ds.write_image(
        tmp_path / "half.png", np.concatenate([rgb, np.full((48, 48, 1), 128 / 255)], -1)
    )
    stored = png_bytes(tmp_path / "half.png")
    np.testing.assert_array_equal(stored[..., :3], png_bytes(tmp_path / "opaque.png"))
    assert np.all(stored[..., 3] == 128)
    _, opaque = fit_json(capsys, scene_file, tmp_path / "opaque.png")
    _, half = fit_json(capsys, scene_file, tmp_path / "half.png")
    assert half["params"] == opaque["params"]
    np.testing.assert_allclose(half["params"][FREE], (0.3, 0.6, 0.4), atol=2e-3)


# ---------------------------------------------------------------------- outputs


def test_written_fit_residual_and_sheet(tmp_path, scene_file, capsys):
    target = two_halves()
    ds.write_image(tmp_path / "t.exr", target)
    names = [tmp_path / n for n in ("fit.exr", "res.exr", "sheet.png")]
    status, out = fit_json(
        capsys,
        *(scene_file, tmp_path / "t.exr"),
        *("--write-fit", names[0], "--write-residual", names[1], "--sheet", names[2]),
    )
    assert out["written"] == [str(n) for n in names]
    scene = ds.load_scene(scene_file)
    fitted = np.asarray(ds.render(with_diffuse(scene, out["params"][FREE])))
    fit = ds.read_image(names[0])
    np.testing.assert_allclose(fit, fitted, rtol=0, atol=1e-6)
    assert ds.scene_to_dict(ds.read_image_scene(names[0]))["material"]["diffuse"][:3] == (
        pytest.approx(out["params"][FREE], rel=1e-12)
    )
    residual = ds.read_image(names[1])
    t = ds.read_image(tmp_path / "t.exr")
    np.testing.assert_allclose(residual, fit - t, rtol=0, atol=1e-6)
    assert residual.min() < -0.01 and residual.max() > 0.01  # the sign is kept
    sheet = ds.read_image(names[2])
    assert sheet.shape == (48, 3 * 48, 3)
    scale = out["sheet_scale"]
    assert 0.1 < np.abs(residual).max() * scale <= 1.0 and np.log10(scale) % 1 == 0
    np.testing.assert_array_equal(ds.to_8bit(sheet[:, :48]), ds.to_8bit(t))
    np.testing.assert_array_equal(ds.to_8bit(sheet[:, 48:96]), ds.to_8bit(fitted))
    diff = ds.to_8bit(sheet[:, 96:]).astype(int) - ds.to_8bit(np.abs(fitted - target) * scale)
    assert np.abs(diff).max() <= 1  # float32 rounding can move a value across a step


def test_outputs_of_several_views_are_numbered(tmp_path, scene_file, monkeypatch, capsys):
    ds.write_image(tmp_path / "t.png", render((0.3, 0.6, 0.4)))
    monkeypatch.chdir(tmp_path)  # in-process, through the command's entry point
    capsys.readouterr()
    code = main(
        [
            *("fit", "--free", FREE, "s.json", "t.png", "s.json", "t.png"),
            *("--write-fit", "fit.exr", "--sheet", "sheet.png"),
        ]
    )
    stdout = capsys.readouterr().out
    assert code == 0
    for name in ("fit-0.exr", "fit-1.exr", "sheet-0.png", "sheet-1.png"):
        assert f"wrote {name}: " in stdout
        assert (tmp_path / name).is_file()
    assert "target | fit | |fit - target| x " in stdout
    assert not (tmp_path / "fit.exr").exists()


# ----------------------------------------------------------------- usage errors


def test_usage_errors_are_one_line_and_come_before_the_fit(tmp_path, scene_file, capsys):
    ds.write_image(tmp_path / "t.exr", render((0.3, 0.6, 0.4)))
    ds.write_image(tmp_path / "small.png", np.ones((24, 32, 3)))
    ds.write_image(tmp_path / "w4.exr", np.ones((48, 48, 4)))
    ds.write_image(tmp_path / "neg.exr", -np.ones((48, 48, 1)))
    view = [str(scene_file), str(tmp_path / "t.exr")]
    cases = [
        (
            [*view * 3, "--mask", "alpha", "--mask", "alpha"],
            "--mask: given 2 times for 3 views; give it once (for every view) or 3 times",
        ),
        ([*view, "--write-fit", str(tmp_path / "f.tif")], "the output must end in .exr or .png"),
        ([*view, "--sheet", str(tmp_path / "no" / "s.png")], "does not exist"),
        (
            [
                *view,
                "--write-fit",
                str(tmp_path / "x.exr"),
                "--write-residual",
                str(tmp_path / "x.exr"),
            ],
            "is also written by --write-fit",
        ),
        ([*view, "--write-fit", view[1]], "t.exr is an input; it would be overwritten"),
        (
            [*view, "--mask", str(tmp_path / "small.png")],
            f"--mask {tmp_path / 'small.png'}: 32x24 pixels, but view 0's viewport is 48x48",
        ),
        ([*view, "--weight", str(tmp_path / "w4.exr")], "4 channels; expected 1 or 3"),
        ([*view, "--weight", str(tmp_path / "neg.exr")], "2304 values are negative"),
    ]
    for args, message in cases:
        assert main(["fit", "--free", FREE, *args]) == 2, message
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "fitting" not in err, err
    assert sorted(os.listdir(tmp_path)) == ["neg.exr", "s.json", "small.png", "t.exr", "w4.exr"]


# ------------------------------------------------------------ edges and luminance


def test_exclude_edges_and_luminance_reach_ds_fit(tmp_path, capsys, scene_file):
    """``--exclude-edges`` fits exactly as ``ds.fit(exclude_edges=True)``; ``--luminance``
    fits a mono scene to a colored target's Rec. 709 luminance, and without it the
    colored target is a one-line usage error naming both choices."""
    target = two_halves()
    ds.write_image(tmp_path / "t.exr", target)
    status, out = fit_json(capsys, scene_file, tmp_path / "t.exr", "--exclude-edges")
    assert status == 0
    want = ds.fit(
        (ds.load_scene(scene_file), ds.read_image(tmp_path / "t.exr")),
        FREE,
        ds.make_solver("lm"),
        exclude_edges=True,
    )
    np.testing.assert_allclose(out["params"][FREE], want.params[FREE], rtol=1e-9)
    plain = python_fit((ds.load_scene(scene_file), ds.read_image(tmp_path / "t.exr")))
    assert not np.allclose(out["params"][FREE], plain.params[FREE], rtol=1e-6)
    mono = tmp_path / "mono.json"
    mono.write_text(json.dumps({**SCENE, "channels": "mono", "material": {"diffuse": 0.5}}))
    assert main(["fit", "--free", FREE, str(mono), str(tmp_path / "t.exr")]) == 2
    err = capsys.readouterr().err
    error = err.splitlines()[-1]  # after the progress line, one line
    assert error.startswith("diffshade fit: error:") and "Traceback" not in err
    assert "channels differ" in error and "--luminance" in error
    status, out = fit_json(capsys, mono, tmp_path / "t.exr", "--luminance")
    want = ds.fit(
        (ds.load_scene(mono), ds.read_image(tmp_path / "t.exr")),
        FREE,
        ds.make_solver("lm"),
        luminance=True,
    )
    np.testing.assert_allclose(out["params"][FREE], want.params[FREE], rtol=1e-9)
