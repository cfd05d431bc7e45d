"""Batched and sharded fits: per-item results, failing items, devices, hosts, options."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import diffshade as ds
from diffshade.cli import main as cli_main
from tests.batch_worker import FREE, problem
from tests.helpers import run_cli

WORKER = Path(__file__).with_name("batch_worker.py")
ROOT = Path(__file__).resolve().parents[1]


def run_worker(*args, env_extra=None, timeout=600):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    return subprocess.Popen(
        [sys.executable, str(WORKER), *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def last_json(text):
    return json.loads([line for line in text.splitlines() if line.startswith("{")][-1])


@pytest.fixture(scope="module")
def singles():
    """The same items fitted one by one with ds.fit, in this process."""
    template, images, truth, lights = problem()
    out = []
    for i in range(len(images)):
        light = ds.Light(position=(*lights[i], 0.0))
        scene = ds.Scene(
            viewport=template.viewport,
            geometry=template.geometry,
            lights=[light],
            material=template.material,
        )
        out.append(ds.fit((scene, images[i]), FREE))
    return out, truth


def check_items(values, determined, status, singles):
    fits, truth = singles
    values = np.asarray(values)
    assert np.all(np.isfinite(values))
    for i in range(5):  # ordinary items: as a loop of single fits gives, and the truth
        np.testing.assert_allclose(values[i], fits[i].values, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(values[i], truth[i], rtol=1e-6)
        assert determined[i] and status[i] == "successful"
    for i in (5, 6, 7):  # unlit, all saturated, NaN target: reported, not numbers
        assert not determined[i]
        assert status[i] in ds._fit.STATUS_NAMES


def test_batch_matches_a_loop_of_single_fits(singles):
    template, images, truth, lights = problem()
    r = ds.fit_batch([(template, images)], FREE, overrides={"lights[0].position": lights})
    check_items(r.values, [it["determined"] for it in r.items], r.status, singles)
    assert len(r) == 8 and set(r[0]) >= {
        "params",
        "stderr",
        "status",
        "converged",
        "steps",
        "rms",
        "undetermined",
    }
    assert np.all(np.isinf(r.errors[5]))


def test_sharded_over_two_host_devices(singles):
    p = run_worker(env_extra={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    r = last_json(out)
    assert r["devices"] == 2
    check_items(r["values"], r["determined"], r["status"], singles)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_jax_distributed_processes_agree(singles):
    port = str(free_port())
    procs = [
        run_worker("--process-id", str(k), "--num-processes", "2", "--port", port) for k in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
    results = [last_json(o) for o, _ in outs]
    assert all(r["processes"] == 2 and r["devices"] == 2 for r in results)
    assert results[0]["values"] == results[1]["values"]
    check_items(results[0]["values"], results[0]["determined"], results[0]["status"], singles)


def _bad_start_problem():
    truth = ds.Scene(
        viewport=ds.Viewport(40, 40),
        geometry=ds.Sphere(),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(diffuse=(0.5, 0.4, 0.3), specular=0.6, shininess=25.0),
    )
    img = np.asarray(ds.render(truth))[None]
    bad = ds.Scene(
        viewport=truth.viewport,
        geometry=truth.geometry,
        lights=truth.lights,
        material=ds.Material(diffuse=0.5, specular=0.5, shininess=0.01),
    )
    return bad, img, np.array([0.5, 0.4, 0.3, 0.6, 0.6, 0.6, 25.0])


def test_multi_start_rescues_a_bad_start():
    """The shininess alone from 0.01 (colors known): a single start of Gauss-Newton in
    log space ends singular; of 6 starts one finds the truth and wins. (Where colors
    are free too, the shininess scan rescues such a start without multi-start; so does
    the default bounded solver here.)"""
    bad, img, _ = _bad_start_problem()
    known = ds.Scene(
        viewport=bad.viewport,
        geometry=bad.geometry,
        lights=bad.lights,
        material=ds.Material(diffuse=(0.5, 0.4, 0.3), specular=0.6, shininess=0.01),
    )
    gn = ds.make_solver("gn")
    one = ds.fit_batch([(known, img)], "material.shininess", gn)
    many = ds.fit_batch([(known, img)], "material.shininess", gn, starts=6, seed=1)
    default = ds.fit_batch([(known, img)], "material.shininess")
    assert one.status[0] != "successful"
    np.testing.assert_allclose(many.values[0], [25.0], rtol=1e-6)
    np.testing.assert_allclose(default.values[0], [25.0], rtol=1e-6)
    assert many.start[0] != 0
    assert many.status[0] == "successful"


def test_separable_batch_restarts_from_a_shininess_scan():
    """The same start with the separable solve: the shininess scan restart finds the truth
    (as ds.fit does), and the items' starts factor 30 and 100 off on either side too."""
    bad, img, want = _bad_start_problem()
    overrides = {
        "material.shininess": np.array([[0.01], [25 / 30], [25 / 100], [25 * 30], [25 * 100]]),
    }
    r = ds.fit_batch([(bad, np.repeat(img, 5, axis=0))], FREE, overrides=overrides)
    assert r.status == ["successful"] * 5
    np.testing.assert_allclose(r.values, np.tile(want, (5, 1)), rtol=1e-6)


def test_batch_input_errors():
    template, images, truth, lights = problem()
    with pytest.raises(ValueError, match=r"overrides\['lights\[0\].position'\]: expected shape"):
        ds.fit_batch([(template, images)], FREE, overrides={"lights[0].position": lights[:, :2]})
    with pytest.raises(ValueError, match="leading batch axis"):
        ds.fit_batch([(template, images[0, :, :, 0])], FREE)


def test_separable_and_coarse_to_fine_agree_with_the_plain_solve():
    truth = ds.lecture_scene(
        geometry=ds.Sphere(),
        viewport=ds.Viewport(64, 64),
        material=ds.Material(diffuse=(0.6, 0.4, 0.3), specular=(0.8, 0.7, 0.9), shininess=25.0),
    )
    img = np.asarray(ds.render(truth))
    start = ds.lecture_scene(
        geometry=ds.Sphere(),
        viewport=ds.Viewport(64, 64),
        material=ds.Material(diffuse=(0.9, 0.3, 0.5), specular=(0.5, 1.0, 1.2), shininess=45.0),
    )
    plain = ds.fit((start, img), FREE, separable=False)
    sep = ds.fit((start, img), FREE, separable=True)
    c2f = ds.fit((start, img), FREE, coarse_to_fine=2)
    assert sep.method == "separable" and c2f.method.startswith("coarse-to-fine")
    for r in (sep, c2f):
        assert r.status == "successful"
        np.testing.assert_allclose(r.values, plain.values, rtol=1e-8)


def test_fit_batch_command_writes_json_lines_and_resumes(tmp_path, capsys):
    import data_synth

    data = tmp_path / "data"
    data_synth.generate(data, n=5, seed=3, preset="lecture", size=32, progress=False)
    out = tmp_path / "fits.jsonl"
    cmd = ["fit-batch", "--dataset", str(data), "--out", str(out)]
    env = dict(os.environ, DIFFSHADE_CACHE=str(tmp_path / "cache"))
    r = run_cli(*cmd, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert "fit-batch 5/5" in r.stderr  # the progress bar
    head, *lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert head["format"] == "diffshade/fit-batch/1"  # the run's header, then the items
    assert [line["id"] for line in lines] == [s.id for s in data_synth.load(data)]
    truth = {s.id: s.truth for s in data_synth.load(data)}
    for line in lines:
        assert set(line) >= {
            "id",
            "params",
            "stderr",
            "status",
            "converged",
            "steps",
            "rms",
            "seconds",
            "compile_seconds",
            "undetermined",
        }
        assert line["status"] == "successful"
        np.testing.assert_allclose(
            line["params"]["material.shininess"], truth[line["id"]]["material.shininess"], rtol=1e-4
        )
    # An interrupted run: two results and half a line. The rerun skips the finished items.
    text = out.read_text().splitlines()
    out.write_text("\n".join(text[:3]) + "\n" + text[3][:20])
    # The rerun in-process, through the command's entry point.
    capsys.readouterr()
    assert cli_main(cmd) == 0
    assert "2 already done" in capsys.readouterr().err
    again = [json.loads(line) for line in out.read_text().splitlines()[1:]]
    assert sorted(line["id"] for line in again) == sorted(truth)
    # --exclude-edges reaches the fits (fewer pixels: other standard errors, the same
    # values), and names itself in the header: a run without it may not resume there.
    edges = tmp_path / "edges.jsonl"
    assert cli_main([*cmd[:-1], str(edges), "--exclude-edges"]) == 0
    head_e, *lines_e = [json.loads(line) for line in edges.read_text().splitlines()]
    assert head_e["exclude_edges"] is True and "exclude_edges" not in head
    full = {line["id"]: line for line in lines}
    for line in lines_e:
        err, err_full = line["stderr"]["material.shininess"], full[line["id"]]["stderr"]
        assert line["status"] == "successful"
        assert abs(err / err_full["material.shininess"] - 1) > 1e-4
        np.testing.assert_allclose(
            line["params"]["material.shininess"], truth[line["id"]]["material.shininess"], rtol=1e-4
        )
    capsys.readouterr()
    assert cli_main([*cmd[:-1], str(edges)]) == 2
    assert "exclude_edges True there, None here" in capsys.readouterr().err
    # --luminance too: it needs mono scenes, and these are RGB.
    assert cli_main([*cmd[:-1], str(tmp_path / "lum.jsonl"), "--luminance"]) == 2
    assert "luminance=True fits the luminance of RGB targets" in capsys.readouterr().err
