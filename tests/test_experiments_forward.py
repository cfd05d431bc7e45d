"""The forward-model experiment scripts run end to end (``--quick``) and write well-formed
results: CSV columns and rows, JSON keys, readable PNGs, finite numbers.

Each script runs in a subprocess (its own JAX process, as a user runs it). The lecture
example needs Mesa and freeglut; without them it is skipped, except under CI (``CI=true``),
where a missing Mesa is a failure.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

from tests.gl import reference  # before anything imports OpenGL

# isort: split
import numpy as np
import pytest

import diffshade as ds

REPO = Path(__file__).resolve().parent.parent
EXPERIMENTS = REPO / "experiments"


def _run(script: str, out: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)  # the script sets diffshade's own flags
    r = subprocess.run(
        [sys.executable, str(EXPERIMENTS / script), "--quick", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=REPO,
    )
    assert r.returncode == 0, f"{script} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


def _csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def _png(path: Path, min_size: tuple[int, int]) -> np.ndarray:
    assert path.stat().st_size > 0
    img = ds.read_image(path)
    assert img.ndim == 3 and img.shape[0] >= min_size[0] and img.shape[1] >= min_size[1]
    assert np.all(np.isfinite(img)) and float(img.std()) > 0.01  # not a blank canvas
    return img


def _finite(value: str) -> float:
    x = float(value)
    assert math.isfinite(x), value
    return x


def _need_mesa() -> None:
    for ok, why in (reference.glut_available(), reference.gl_available()):
        if not ok:
            if os.environ.get("CI", "").lower() == "true":
                pytest.fail(f"CI=true but Mesa/freeglut is missing: {why}")
            pytest.skip(f"needs Mesa OpenGL and freeglut: {why}")


def test_forward_accuracy_quick(tmp_path):
    r = _run("forward_accuracy.py", tmp_path, "--seed", "1")
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        import forward_accuracy as fa  # noqa: PLC0415
    finally:
        sys.path.remove(str(EXPERIMENTS))

    columns, rows = _csv(tmp_path / "forward_accuracy.csv")
    assert columns == fa.COLUMNS
    n_meshes = len(fa.QUICK_GLUT) + len(fa.QUICK_ICO)
    assert len(rows) == 1 + n_meshes * len(fa.SHADE_MODELS)
    exact, meshes = rows[0], rows[1:]
    assert exact["family"] == "analytic" and float(exact["rms_levels"]) == 0.0
    assert {(m["family"], m["tessellation"], m["shade_model"]) for m in meshes} == {
        (f, t, s) for f, t, _ in fa.geometries(quick=True) for s in fa.SHADE_MODELS
    }
    for row in rows:
        assert int(row["size"]) == 64
        for c in ("rms_levels", "max_levels", "shade_ms", "fragments_ms", "compile_ms"):
            assert _finite(row[c]) >= 0, (c, row)
        assert _finite(row["shade_ms"]) > 0
        assert int(row["repeats"]) >= 5
    for m in meshes:
        rms, mx = float(m["rms_levels"]), float(m["max_levels"])
        assert 0 < rms <= mx <= 255, m
        assert int(m["both_covered_px"]) > 0.8 * int(exact["both_covered_px"])
        assert int(m["coverage_diff_px"]) == int(m["only_exact_px"]) + int(m["only_mesh_px"])

    # Per-pixel shading of the same mesh is closer to the exact sphere than Gouraud, and
    # Gouraud closer than flat (the premise of the whole chart).
    by = {
        (m["family"], m["tessellation"], m["shade_model"]): float(m["rms_levels"]) for m in meshes
    }
    for f, t, _ in fa.geometries(quick=True):
        assert by[f, t, "phong"] < by[f, t, "smooth"] < by[f, t, "flat"], (f, t)

    meta = json.loads((tmp_path / "forward_accuracy.json").read_text())
    for key in ("question", "size", "columns", "definitions", "conclusion", "hardware", "versions"):
        assert key in meta, key
    assert meta["size"] == 64 and meta["seed"] == 1 and meta["quick"] is True
    assert meta["rows"] == len(rows)
    for key in ("python", "jax", "diffshade"):
        assert meta["versions"][key]
    assert meta["hardware"]["cpu_count"] >= 1 and meta["hardware"]["cpu_model"]
    conclusion = (tmp_path / "conclusion.md").read_text().strip()
    assert conclusion == meta["conclusion"] and "RMS" in conclusion
    assert conclusion in r.stdout
    _png(tmp_path / "forward_accuracy.png", (400, 600))

    # The plot step alone redraws from the CSV.
    (tmp_path / "forward_accuracy.png").unlink()
    _run("forward_accuracy.py", tmp_path, "--plot-only")
    _png(tmp_path / "forward_accuracy.png", (400, 600))


def test_lecture_example_quick(tmp_path):
    _need_mesa()
    r = _run("lecture_example.py", tmp_path)
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        import lecture_example as le  # noqa: PLC0415
    finally:
        sys.path.remove(str(EXPERIMENTS))
    clicks = le.QUICK_CLICKS
    assert "GL_COLOR_MATERIAL" in r.stdout

    columns, rows = _csv(tmp_path / "lecture_example.csv")
    assert columns == le.COLUMNS
    assert len(rows) == len(clicks) + 1
    for k, row in enumerate(rows):
        assert int(row["frame"]) == k and row["clicks"] == clicks[:k]
        for c in le.COLUMNS[2:]:
            _finite(row[c])
        diffuse = ds.lecture_diffuse(clicks[:k])
        got = [float(row[f"diffuse_{c}"]) for c in "rgb"]
        gl = [float(row[f"gl_diffuse_{c}"]) for c in "rgb"]
        np.testing.assert_allclose(got, diffuse[:3], atol=1e-5)
        np.testing.assert_allclose(gl, diffuse[:3], atol=1e-5)
        # The parity the lecture example reports: at most one level, same coverage.
        assert int(row["max_level_diff"]) <= 1 and int(row["coverage_diff_px"]) == 0
        assert int(row["px_diff_gt1"]) == 0 and int(row["covered_px"]) > 50_000

    meta = json.loads((tmp_path / "lecture_example.json").read_text())
    for key in (
        "clicks",
        "color_material",
        "color_material_note",
        "frames",
        "frame0_other_reading",
        "hardware",
        "versions",
        "timing_s",
    ):
        assert key in meta, key
    assert meta["clicks"] == clicks and meta["color_material"] == "mesa"
    for key in ("python", "jax", "diffshade", "GL_RENDERER", "GL_VERSION"):
        assert meta["versions"][key], key
    assert meta["hardware"]["cpu_count"] >= 1
    other = meta["frame0_other_reading"]
    assert other["color_material"] == "spec" and other["max_level_diff"] > 50

    raw = tmp_path / "raw"
    for k in range(len(clicks) + 1):
        for who in ("opengl", "diffshade"):
            assert _png(raw / f"{who}_{k}.png", (500, 500)).shape == (500, 500, 3)
    sheet = _png(tmp_path / "lecture_example.png", (300, 400))
    assert sheet.shape[0] > sheet.shape[1]  # one row per frame (plus the 'spec' row)
    assert (tmp_path / "lecture_example.png").stat().st_size < 500_000
