"""Images through OpenImageIO: EXR floats with the scene in the header, 8-bit PNG values."""

from __future__ import annotations

import os

import numpy as np
import OpenImageIO as oiio
import pytest

import diffshade as ds


def small_scene():
    return ds.lecture_scene(geometry=ds.Sphere(), viewport=ds.Viewport(32, 24))


def test_exr_round_trip_with_scene(tmp_path):
    s = small_scene()
    img = np.asarray(ds.render(s))
    path = tmp_path / "a.exr"
    ds.write_image(path, img, scene=s)
    back = ds.read_image(path)
    assert back.shape == (24, 32, 3) and back.dtype == np.float32
    np.testing.assert_array_equal(back, img.astype(np.float32))
    assert ds.scene_to_dict(ds.read_image_scene(path)) == ds.scene_to_dict(s)
    inp = oiio.ImageInput.open(str(path))
    try:
        assert inp.spec().getattribute("diffshade:scene") is not None
    finally:
        inp.close()


def test_exr_bytes_are_deterministic(tmp_path):
    img = np.asarray(ds.render(small_scene()))
    ds.write_image(tmp_path / "a.exr", img, scene=small_scene())
    ds.write_image(tmp_path / "b.exr", img, scene=small_scene())
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()


def test_png_holds_framebuffer_values(tmp_path):
    values = np.array([0.0, 0.5 / 255, 1.5 / 255, 0.5, 127.5 / 255, 1.0, 1.2, -0.3])
    img = np.broadcast_to(values[None, :, None], (2, 8, 3)).copy()
    path = tmp_path / "a.png"
    ds.write_image(path, img)
    back = ds.read_image(path)
    want = np.array([0, 1, 2, 128, 128, 255, 255, 0]) / 255  # floor(255 c + 0.5): ties up
    np.testing.assert_allclose(back[0, :, 0], want.astype(np.float32), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(ds.to_8bit(values), [0, 1, 2, 128, 128, 255, 255, 0])


def test_mono_png_and_exr(tmp_path):
    s = ds.Scene(channels="mono", viewport=ds.Viewport(8, 6), lights=[ds.Light()])
    img = np.asarray(ds.render(s))
    for ext in (".png", ".exr"):
        ds.write_image(tmp_path / f"m{ext}", img)
        assert ds.read_image(tmp_path / f"m{ext}").shape == (6, 8, 1)


def test_orientation_survives_the_round_trip(tmp_path):
    img = np.zeros((4, 5, 3))
    img[0, 0] = 1.0  # top-left
    for ext in (".png", ".exr"):
        ds.write_image(tmp_path / f"o{ext}", img)
        back = ds.read_image(tmp_path / f"o{ext}")
        assert back[0, 0, 0] == 1.0 and back[-1, -1, 0] == 0.0


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ds.MissingImageError, match="image file not found"):
        ds.read_image(tmp_path / "nope.png")
    with pytest.raises(ValueError):  # MissingImageError is a ValueError too
        ds.read_image(tmp_path / "nope.exr")
    bad = tmp_path / "bad.png"
    bad.write_text("not a png")
    with pytest.raises(ds.ImageFileError, match=r"bad.png: cannot read image"):
        ds.read_image(bad)


def test_bad_images_are_not_written(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        ds.write_image(tmp_path / "n.exr", np.full((2, 2, 3), np.nan))
    with pytest.raises(ValueError, match=r"shape \(height, width\)"):
        ds.write_image(tmp_path / "s.exr", np.zeros((2, 2, 2)))
    with pytest.raises(ds.ImageFileError, match="unsupported image format .bmp"):
        ds.write_image(tmp_path / "x.bmp", np.zeros((2, 2, 3)))
    assert os.listdir(tmp_path) == []


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    path = tmp_path / "a.exr"
    ds.write_image(path, np.zeros((2, 2, 3)))
    before = path.read_bytes()

    def boom(self, *a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(oiio.ImageOutput, "write_image", boom)
    with pytest.raises(RuntimeError):
        ds.write_image(path, np.ones((2, 2, 3)))
    assert path.read_bytes() == before  # the old file is untouched
    assert sorted(os.listdir(tmp_path)) == ["a.exr"]  # and no temporary is left
