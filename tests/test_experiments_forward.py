"""The forward-model experiment scripts run end to end (``--quick``) and write well-formed
results: CSV columns and rows, JSON keys, readable PNGs, finite numbers.

Each script runs in a subprocess (its own JAX process, as a user runs it). The lecture
example needs Mesa and freeglut; without them it is skipped, except under CI (``CI=true``),
where a missing Mesa is a failure.
"""

from __future__ import annotations

import json
import os

from tests.gl import reference  # before anything imports OpenGL

# isort: split
import numpy as np
import pytest

import diffshade as ds
from tests.experiment_runs import check_png, finite, import_script, read_csv, run_script


def _need_glut() -> None:
    """The lecture's program runs under freeglut and Xvfb (GLX), not the headless GL."""
    ok, why = reference.glut_available()
    if not ok:
        if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
            pytest.fail(f"CI is set but freeglut or Xvfb is missing: {why}")
        pytest.skip(f"needs freeglut and Xvfb: {why}")


def test_forward_accuracy_quick(tmp_path):
    r = run_script("forward_accuracy.py", tmp_path, "--seed", "1")
    fa = import_script("forward_accuracy")

    columns, rows = read_csv(tmp_path / "forward_accuracy.csv")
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
            assert finite(row[c]) >= 0, (c, row)
        assert finite(row["shade_ms"]) > 0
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
    check_png(tmp_path / "forward_accuracy.png", (400, 600))

    # The plot step alone redraws from the CSV.
    (tmp_path / "forward_accuracy.png").unlink()
    run_script("forward_accuracy.py", tmp_path, "--plot-only")
    check_png(tmp_path / "forward_accuracy.png", (400, 600))


def test_lecture_example_quick(tmp_path):
    _need_glut()
    r = run_script("lecture_example.py", tmp_path)
    le = import_script("lecture_example")
    clicks = le.QUICK_CLICKS
    assert "GL_COLOR_MATERIAL" in r.stdout

    columns, rows = read_csv(tmp_path / "lecture_example.csv")
    assert columns == le.COLUMNS
    assert len(rows) == len(clicks) + 1
    for k, row in enumerate(rows):
        assert int(row["frame"]) == k and row["clicks"] == clicks[:k]
        for c in le.COLUMNS[2:]:
            finite(row[c])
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
            assert check_png(raw / f"{who}_{k}.png", (500, 500)).shape == (500, 500, 3)
    sheet = check_png(tmp_path / "lecture_example.png", (300, 400))
    assert sheet.shape[0] > sheet.shape[1]  # one row per frame (plus the 'spec' row)
    assert (tmp_path / "lecture_example.png").stat().st_size < 500_000
