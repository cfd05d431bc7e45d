"""The model-selection and identifiability experiments run end to end (``--quick``) and
write well-formed results: CSV columns, JSON keys, readable PNGs, finite numbers.

Each script runs in a subprocess (its own JAX process, as a user runs it), into a
temporary folder; the plot step alone (``--plot-only``) redraws from the data.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tests.experiment_runs import check_png, finite, import_script, read_csv, run_script


def _meta(path: Path) -> dict:
    meta = json.loads(path.read_text())
    for key in ("hardware", "versions", "timing_s", "findings", "settings"):
        assert key in meta, key
    for key in ("python", "jax", "diffshade"):
        assert meta["versions"][key]
    assert meta["hardware"]["cpu_count"] >= 1 and meta["hardware"]["cpu_model"]
    return meta


def test_model_selection_quick(quick_experiments):
    ms = import_script("model_selection")
    run = quick_experiments["model_selection"]
    r, out, data = run.result(), run.out, run.out.parent / "ms_data"
    assert "chose the generating model" in r.stdout

    columns, rows = read_csv(out / "selection.csv")
    assert columns == ms.COLUMNS
    assert len(rows) == 4 and (data / "manifest.json").exists()
    assert sorted(int(row["true_index"]) for row in rows) == [0, 1, 2, 3]
    for row in rows:
        assert row["true_model"] == ms.MODELS[int(row["true_index"])]
        assert row["chosen_model"] == ms.MODELS[int(row["chosen_index"])]
        assert row["correct"] == str(int(row["true_index"] == row["chosen_index"]))
        assert row["cone"] == ("true" if "spot" in row["true_model"] else "hypothesized")
        assert float(row["spot_cutoff"]) in ms.CUTOFFS
        for i in range(4):
            assert finite(row[f"chi2_m{i}"]) > 0 and finite(row[f"score_m{i}"])
            assert int(row[f"k_m{i}"]) == (6, 10, 12, 13)[i]
        # every candidate but the largest scored: its chi2 only falls as terms are added,
        # up to the true model (the spot candidate on a made-up cone is worse, not better)
        true = int(row["true_index"])
        chi2 = [float(row[f"chi2_m{i}"]) for i in range(4)]
        assert all(chi2[i] > chi2[true] for i in range(true))
        assert finite(row["select_s"]) > 0 and finite(row["compile_s"]) >= 0
        assert (row["reason"] == "") == (row["correct"] == "1")

    columns, errors = read_csv(out / "param_errors.csv")
    assert columns == ms.ERROR_COLUMNS and errors
    for e in errors:
        assert finite(e["rel_error"]) >= 0 and finite(e["truth"]) > 0
        assert int(e["fitted_index"]) >= int(e["true_index"])

    meta = _meta(out / "model_selection.json")
    for key in (
        "question",
        "models",
        "accuracy",
        "accuracy_per_model_bic",
        "confusion_bic",
        "confusion_aic",
        "failures",
        "param_error",
    ):
        assert key in meta, key
    assert meta["settings"]["n"] == 4 and meta["settings"]["quick"] is True
    conf = np.array(meta["confusion_bic"])
    assert conf.shape == (4, 4) and conf.sum() == 4
    assert meta["accuracy"] == np.trace(conf) / 4
    # The finding itself: the full run chose the generating model in 480 of 480 samples;
    # of the quick run's 4 at least 3 (one miss allowed for the quick run's noise draw).
    assert np.trace(conf) >= 3, meta["failures"]
    assert len(meta["failures"]) == 4 - np.trace(conf)
    findings = (out / "findings.md").read_text()
    assert findings.strip() == meta["findings"] and "chose the generating model" in findings
    for name in ("confusion.png", "param_error.png"):
        check_png(out / name, (300, 500))

    for name in ("confusion.png", "param_error.png"):
        (out / name).unlink()
    run_script("model_selection.py", out, "--plot-only", quick=False)
    for name in ("confusion.png", "param_error.png"):
        check_png(out / name, (300, 500))


def test_identifiability_quick(quick_experiments):
    idf = import_script("identifiability")
    run = quick_experiments["identifiability"]
    r, tmp_path = run.result(), run.out
    assert "Smallest number of views" in r.stdout

    columns, params = read_csv(tmp_path / "parameters.csv")
    assert columns == idf.PARAM_COLUMNS
    counts = (1, 2, 3)
    assert len(params) == 2 * len(counts) * len(idf.NOISES) * len(idf.FREE)
    for p in params:
        assert p["parameter"] in idf.FREE and int(p["views"]) in counts
        assert float(p["noise"]) in idf.NOISES
        assert finite(p["truth"]) > 0 and finite(p["fit_rel_error"]) >= 0
        assert p["rel_stderr"] == "" or float(p["rel_stderr"]) > 0  # "": infinite
    # One image leaves k_l, k_q to ds.fit's verdict "undetermined" at sigma 0.01;
    # three distances pin them better than one (relative stderr falls).
    att = "lights[0].linear_attenuation"
    by = {(p["sweep"], int(p["views"]), float(p["noise"]), p["parameter"]): p for p in params}
    assert by["distances", 1, 0.01, att]["undetermined"] == "1"
    assert float(by["distances", 3, 0.01, att]["rel_stderr"]) < float(
        by["distances", 1, 0.01, att]["rel_stderr"]
    )

    columns, fits = read_csv(tmp_path / "fits.csv")
    assert columns == idf.FIT_COLUMNS
    assert len(fits) == 2 * 2 * len(counts) * len(idf.NOISES)
    for f in fits:
        assert f["at"] in ("truth", "noisy") and int(f["rank"]) <= 12
        assert finite(f["condition_number"]) >= 1
        json.loads(f["undetermined"])

    columns, ambig = read_csv(tmp_path / "ambiguities.csv")
    assert columns == idf.AMBIGUITY_COLUMNS and len(ambig) == 2 * 2
    for a in ambig:
        assert json.loads(a["undetermined"]), a  # never determined
        assert int(a["rank"]) < int(a["parameters"])
    albedo = [a for a in ambig if a["case"] == "light color vs albedo"]
    assert all("only their product" in a["report"] for a in albedo)

    columns, calib = read_csv(tmp_path / "calibration.csv")
    assert columns == idf.CALIBRATION_COLUMNS and len(calib) == 2 * len(idf.FREE)
    columns, smallest = read_csv(tmp_path / "smallest_views.csv")
    assert columns == idf.SMALLEST_COLUMNS and len(smallest) == 2 * len(idf.FREE)
    for row in smallest:
        for s in idf.NOISES:
            assert row[f"noise_{s:g}"] in ("1", "2", "3", ">3")

    meta = _meta(tmp_path / "identifiability.json")
    for key in ("question", "smallest_views", "single_image", "ambiguities", "calibration"):
        assert key in meta, key
    assert meta["settings"]["seed"] == 1 and meta["settings"]["quick"] is True
    findings = (tmp_path / "findings.md").read_text()
    assert findings.strip() == meta["findings"] and "| parameter | sweep |" in findings
    for name in ("identifiability.png", "parameters.png"):
        check_png(tmp_path / name, (300, 600))

    for name in ("identifiability.png", "parameters.png"):
        (tmp_path / name).unlink()
    run_script("identifiability.py", tmp_path, "--plot-only", quick=False)
    for name in ("identifiability.png", "parameters.png"):
        check_png(tmp_path / name, (300, 600))
