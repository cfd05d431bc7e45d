"""Exported programs (``_export``): a fit's programs written by one process and read by
another give that process's fit exactly, are never reused for a problem of another
structure, and a damaged file costs a new export, never a wrong result."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import optimistix as optx
import pytest

import diffshade as ds
from diffshade import _engine, _export

FREE = "material.diffuse,material.specular,material.shininess"
V = ds.Viewport(40, 40)
TRUTH = ds.Material(diffuse=[0.5, 0.4, 0.3], specular=[0.9, 0.8, 0.7], shininess=25.0)
START = ds.Material(diffuse=[0.7, 0.3, 0.5], specular=[0.5, 1.0, 0.9], shininess=40.0)


def scene(material, **kw):
    return ds.lecture_scene(geometry=ds.Sphere(), viewport=V, material=material, **kw)


@functools.cache
def target(specular_model: str = "blinn") -> np.ndarray:
    return np.asarray(ds.render(scene(TRUTH, specular_model=specular_model)))


def fit(specular_model: str = "blinn", **kw):
    start = scene(START, specular_model=specular_model)
    return ds.fit((start, target(specular_model)), FREE, **kw)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """Exports kept in a fresh folder; none kept by the other tests."""
    monkeypatch.setattr(_export, "_RUNS", {})
    monkeypatch.setattr(_export, "_NOT_EXPORTED", set())
    _export.enable(tmp_path / "exported")
    yield tmp_path / "exported"
    _export.enable(None)


@pytest.fixture
def traces(monkeypatch):
    """How often the separable solve is traced (its body runs only while tracing)."""
    count = [0]
    original = _engine.separable_solve

    def counted(*args, **kw):
        count[0] += 1
        return original(*args, **kw)

    monkeypatch.setattr(_engine, "separable_solve", counted)
    return count


def same(a, b):
    """Two fits' values, standard errors, status and steps are the same numbers."""
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.errors, b.errors)
    assert (a.status, a.steps, a.rms) == (b.status, b.steps, b.rms)


def test_a_later_process_runs_the_exported_programs_without_tracing(folder, traces):
    _export.enable(None)
    plain = fit()  # the ordinary jitted programs
    _export.enable(folder)
    first = fit()
    names = sorted(p.name.split("-")[0] for p in folder.iterdir())
    assert names == ["solve_separable", "summarize"]
    # Another process: nothing of this one's exports in memory. (The programs read back
    # are new functions to jit: their compiled code comes from JAX's persistent cache,
    # not from this process's jit caches, which need no clearing.)
    _export._RUNS.clear()
    before = traces[0]
    again = fit()
    assert traces[0] == before  # read back, not traced
    same(again, first)
    # The exported programs compute what the jitted ones do: XLA may fuse the two
    # modules differently, so to rounding, not bit for bit.
    np.testing.assert_allclose(first.values, plain.values, rtol=1e-12)
    np.testing.assert_allclose(first.errors, plain.errors, rtol=1e-9)
    assert first.status == plain.status == "successful"
    np.testing.assert_allclose(first.values[:3], [0.5, 0.4, 0.3], rtol=1e-8)


def test_a_problem_of_another_structure_gets_its_own_program(folder):
    # The Phong and Blinn-Phong problems have arrays of the same shapes: only the scene's
    # static switch tells them apart; a step limit is static too. Each fit must be that
    # of its own problem: the truth recovered, or the limit reached.
    blinn, phong, few = fit("blinn"), fit("phong"), fit("blinn", max_steps=2)
    names = [p.name.split("-")[0] for p in folder.iterdir()]
    assert names.count("solve_separable") == 3
    assert names.count("summarize") == 2  # the problem's structure: Blinn's or Phong's
    for got in (blinn, phong):
        assert got.status == "successful"
        np.testing.assert_allclose(got.values, [0.5, 0.4, 0.3, 0.9, 0.8, 0.7, 25], rtol=1e-7)
    assert few.status == "nonlinear_max_steps_reached" and few.steps == 2


def test_a_damaged_file_is_exported_anew(folder, traces):
    first = fit()
    for path in folder.iterdir():
        path.write_bytes(path.read_bytes()[:100])  # as a full disk might leave it
    _export._RUNS.clear()
    before = traces[0]
    again = fit()
    assert traces[0] == before + 1  # traced and exported again
    same(again, first)
    for path in folder.iterdir():
        jax.export.deserialize(bytearray(path.read_bytes()))  # whole again


def test_an_unwritable_folder_leaves_the_fit_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setattr(_export, "_RUNS", {})
    (tmp_path / "file").write_text("")
    _export.enable(tmp_path / "file" / "exported")  # cannot be made
    assert _export.folder() is None
    _export.enable(None)
    assert fit().status == "successful"


def described(x):
    out: list[str] = []
    _export.describe(x, out)
    return " ".join(out)


def test_descriptions_tell_apart_what_traces_apart():
    f32, f64 = np.float32, np.float64
    cases = [
        1,
        1.0,
        True,
        "1",
        None,
        (1,),
        [1],
        {"a": 1},
        {"b": 1},
        np.zeros(3, f32),
        np.zeros(3, f64),
        np.zeros((3, 1), f32),
        jax.numpy.zeros(3, f32),  # the same as the NumPy array: both traced alike
        jax.numpy.asarray(1.0, f64),
        jax.numpy.asarray(1.0),  # weakly typed, as a Python scalar: another program
        optx.max_norm,
        optx.rms_norm,
        TRUTH,
        START,  # arrays of the same shapes: the same program
        ds.Material(diffuse=[0.5, 0.4, 0.3], specular=[0.9, 0.8, 0.7], shininess=25),  # an array
        ds.default_solver(),
        ds.default_solver(np.float32),
    ]
    texts = [described(x) for x in cases]
    assert texts[9] == texts[12] and texts[17] == texts[18] == texts[19]
    distinct = [t for k, t in enumerate(texts) if k not in (12, 18, 19)]
    assert len(set(distinct)) == len(distinct), texts
    assert described(0.1) != described(0.1 + 2**-56)  # floats by their exact repr


@dataclasses.dataclass(frozen=True)
class Foreign:
    """A class outside the keyed packages: its code could change between processes
    without changing the key."""

    a: int = 1


def foreign(y):
    return y


@pytest.mark.parametrize(
    "value",
    [lambda y: y, object(), functools.partial(np.add, 1), Foreign(), foreign],
    ids=["lambda", "object", "partial", "foreign class", "foreign function"],
)
def test_what_cannot_be_keyed_is_refused(value):
    with pytest.raises(_export._Unkeyable):
        described((1, [value]))


def test_the_source_digest_follows_every_file(tmp_path):
    for name in ("a.py", "b.py"):
        (tmp_path / name).write_text("x = 1\n")
    before = _export.source_digest(tmp_path)
    (tmp_path / "b.py").write_text("x = 2\n")
    assert _export.source_digest(tmp_path) != before
    (tmp_path / "b.py").write_text("x = 1\n")
    assert _export.source_digest(tmp_path) == before
    (tmp_path / "c.py").write_text("")
    assert _export.source_digest(tmp_path) != before


def test_a_change_to_diffshade_is_another_key(folder, traces, monkeypatch):
    fit()
    before = traces[0]
    _export._RUNS.clear()
    _export._environment.cache_clear()
    monkeypatch.setattr(_export, "source_digest", lambda folder: "another source")
    fit()
    assert traces[0] == before + 1  # the programs of the old source are not read back
    _export._environment.cache_clear()
