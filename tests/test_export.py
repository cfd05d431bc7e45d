"""Exported programs (``_export``): a fit's programs written by one process and read by
another give that process's fit exactly, are never reused for a problem of another
structure, and a damaged file costs a new export, never a wrong result."""

from __future__ import annotations

import dataclasses
import enum
import functools
import warnings

import jax
import numpy as np
import optimistix as optx
import pytest

import diffshade as ds
from diffshade import _engine, _export, _params, _report, _xla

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
    """How often the separable solves (the lean one, and the general one) are traced
    (their bodies run only while tracing)."""
    count = [0]
    for name in ("separable_solve", "lean_solve"):
        original = getattr(_engine, name)

        def counted(*args, original=original, **kw):
            count[0] += 1
            return original(*args, **kw)

        monkeypatch.setattr(_engine, name, counted)
    return count


@pytest.fixture
def problems(monkeypatch):
    """The problems that the fits' separable solves (lean or general) are called with."""
    seen = []
    for name in ("_solve_lean", "_solve_separable"):
        original = getattr(_engine, name)

        def recorded(problem, *args, original=original):
            seen.append(problem)
            return original(problem, *args)

        monkeypatch.setattr(_engine, name, recorded)
    return seen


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
    assert names == ["solve_lean", "summarize_lean"]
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
    assert names.count("solve_lean") == 3
    assert names.count("solve_separable") == 0  # the lean solve took each
    assert names.count("summarize_lean") == 2  # the problem's structure: Blinn's or Phong's
    for got in (blinn, phong):
        assert got.status == "successful"
        np.testing.assert_allclose(got.values, [0.5, 0.4, 0.3, 0.9, 0.8, 0.7, 25], rtol=1e-7)
    assert few.status == "nonlinear_max_steps_reached" and few.steps == 2


@pytest.mark.parametrize("damage", ["truncated", "one byte changed", "another key's file"])
def test_a_damaged_file_is_exported_anew(folder, traces, damage):
    first = fit()
    solve = next(folder.glob("solve_lean-*"))
    data = solve.read_bytes()
    if damage == "truncated":  # as a full disk might leave it
        solve.write_bytes(data[: len(data) // 2])
    elif damage == "one byte changed":  # in the middle of the serialized program
        k = len(data) // 2
        solve.write_bytes(data[:k] + bytes([data[k] ^ 1]) + data[k + 1 :])
    else:  # a valid file of the Phong problem, under this problem's name
        fit("phong")
        phong = next(p for p in folder.glob("solve_lean-*") if p != solve)
        solve.write_bytes(phong.read_bytes())
    _export._RUNS.clear()
    before = traces[0]
    again = fit()
    assert traces[0] == before + 1  # traced and exported again
    same(again, first)
    _export._RUNS.clear()
    same(fit(), first)  # and read back whole
    assert traces[0] == before + 1


def test_programs_of_the_same_arguments_are_told_apart_by_name(folder, problems):
    fit()
    # Off the truth (shininess 20, not 25): there the sum of squares is the residuals'
    # rounding, whose bits depend on the code XLA generates for each program.
    theta, problem = jax.numpy.asarray([0.5, 0.4, 0.3, 0.9, 0.8, 0.7, 20.0]), problems[-1]
    rss = _engine._rss_jit(theta, problem)
    summary = _report._summarize(theta, problem)
    assert np.shape(rss) == () and isinstance(summary, _report.Summary)
    np.testing.assert_allclose(summary.rss, rss, rtol=1e-12)


def test_under_an_outer_transform_the_program_is_traced_in_it(folder, problems):
    fit()  # the programs of this structure read back or exported: in _RUNS
    problem = problems[-1]
    thetas = jax.numpy.asarray([[0.5, 0.4, 0.3, 0.9, 0.8, 0.7, s] for s in (20.0, 25.0)])
    batched = jax.vmap(lambda th: _engine._rss_jit(th, problem))(thetas)
    each = [_engine._rss_jit(th, problem) for th in thetas]
    # At the truth the sum of squares is the residuals' rounding (about 1e-30), whose bits
    # depend on the code generated: the program traced under vmap compiles with XLA's
    # defaults, the exported one with ``_xla.FIT_OPTIONS``. 1e-24 is far below any misfit.
    np.testing.assert_allclose(batched, each, rtol=1e-12, atol=1e-24)
    assert float(each[1]) < 1e-20 < float(each[0])  # the truth, and another shininess


def test_a_solver_that_cannot_be_keyed_runs_jitted(folder):
    r = fit(solver=ds.make_solver("adam"), max_steps=5)  # optax: closures
    assert r.steps > 0 and np.all(np.isfinite(r.values))
    assert not list(folder.glob("solve_separable-*"))
    assert list(folder.glob("summarize-*"))  # its arguments hold no solver


def test_an_unwritable_folder_leaves_the_fit_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setattr(_export, "_RUNS", {})
    (tmp_path / "file").write_text("")
    _export.enable(tmp_path / "file" / "exported")  # cannot be made
    assert _export.folder() is None
    _export.enable(None)
    assert fit().status == "successful"


@pytest.fixture
def jax_cache():
    """JAX's compilation cache settings put back after the test (the suite's own)."""
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    before = {n: getattr(jax.config, n) for n in names}
    yield
    for n, v in before.items():
        jax.config.update(n, v)
    _export.enable(None)


def test_enable_cache_keeps_compiled_code_and_exports_in_one_folder(
    tmp_path, monkeypatch, jax_cache
):
    monkeypatch.setattr(_export, "_RUNS", {})
    monkeypatch.setattr(_export, "_NOT_EXPORTED", set())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    where = ds.enable_cache(tmp_path / "c")
    assert where == tmp_path / "c"
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0  # every program
    assert _export.folder() == tmp_path / "c" / "exported"
    r = fit()
    kept = sorted(p.name.split("-")[0] for p in (tmp_path / "c" / "exported").iterdir())
    assert kept == ["solve_lean", "summarize_lean"] and r.status == "successful"
    # Without a folder: the commands' ($DIFFSHADE_CACHE, else under $XDG_CACHE_HOME).
    monkeypatch.setenv("DIFFSHADE_CACHE", str(tmp_path / "d"))
    assert ds.enable_cache() == tmp_path / "d" and _export.folder() == tmp_path / "d" / "exported"
    monkeypatch.delenv("DIFFSHADE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert ds.enable_cache() == tmp_path / "x" / "diffshade" / "jax"


def test_enable_cache_in_a_folder_that_cannot_be_made_warns_and_changes_nothing(
    tmp_path, jax_cache
):
    (tmp_path / "file").write_text("")
    dir_before = jax.config.jax_compilation_cache_dir
    with pytest.warns(UserWarning, match="cannot make the folder .*file"):
        assert ds.enable_cache(tmp_path / "file" / "c") is None
    assert jax.config.jax_compilation_cache_dir == dir_before and _export.folder() is None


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


class Kind(enum.IntEnum):
    A = 1


def impostor(y):
    return y


impostor.__module__ = "diffshade._export"  # claims a keyed package, not found there


def test_static_fields_and_kinds_of_value_are_told_apart():
    # A NumPy value in a static field is a constant of the program: by value.
    with warnings.catch_warnings():  # equinox warns of arrays in static fields
        warnings.simplefilter("ignore", UserWarning)
        a, b, c = (ds.Viewport(np.int64(w), np.int64(h)) for w, h in [(40, 40), (20, 80), (40, 40)])
    assert described(a) != described(b)
    assert described(a) == described(c)
    # A NamedTuple is not the tuple of its values; an enum is not its value.
    param = _params.Param("material.diffuse", 3, "color")
    assert described(param) != described(("material.diffuse", 3, "color"))
    precision = jax.lax.Precision.HIGHEST
    assert described(precision) != described(precision.value)
    # JAX settings that change tracing are in the key.
    before = _export._key("program", (1,))
    with jax.numpy_rank_promotion("raise"):
        assert _export._key("program", (1,)) != before
    assert _export._key("other program", (1,)) != before


@pytest.mark.parametrize(
    "value",
    [lambda y: y, object(), functools.partial(np.add, 1), Foreign(), foreign, impostor, Kind.A],
    ids=["lambda", "object", "partial", "class", "function", "impostor", "enum"],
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


def test_without_a_folder_each_structure_is_traced_once(traces):
    # The programs run jitted on the arguments' arrays, one per structure of the rest:
    # a fit of a structure seen before is not traced again, and a static argument of
    # another value (a step limit) or a scene's switch gets a program of its own.
    fit()
    before = traces[0]
    again = fit()
    assert traces[0] == before
    few = fit(max_steps=3)
    assert traces[0] == before + 1
    assert few.status == "nonlinear_max_steps_reached" and few.steps == 3
    fit(max_steps=3)
    assert traces[0] == before + 1
    phong = fit("phong")
    for got in (again, phong):
        assert got.status == "successful"
        np.testing.assert_allclose(got.values, [0.5, 0.4, 0.3, 0.9, 0.8, 0.7, 25], rtol=1e-7)


def test_a_problems_split_is_shared_by_its_programs_while_it_lives(problems):
    import gc  # noqa: PLC0415

    fit()
    problem = problems[-1]
    # The solve split the problem once; the summary found that split by the problem.
    ref, split = _export._SPLITS[id(problem), None]
    assert _export._split(problem) is split
    assert len(split.arrays) == len(jax.tree.leaves(problem))
    # Once the problem is gone, so is its split: a loop of fits keeps none of them.
    del problem, split
    problems.clear()
    gc.collect()
    assert ref() is None
    assert all(entry[0] is not ref for entry in _export._SPLITS.values())


TRACED = []


def scaled(x, k):
    TRACED.append(k)  # runs only while tracing
    return x * k


def test_a_program_keeps_its_latest_structures_only():
    # Each structure of the non-array arguments (here a static factor) gets its own
    # jitted program; the least recently used go beyond MAX_STRUCTURES, and a program
    # used again moves to the back (so k = 0's, used between all others, is traced once).
    program = _export.exportable(scaled)
    x = np.arange(3.0)
    n = _export.MAX_STRUCTURES
    TRACED.clear()
    for k in range(n + 5):
        np.testing.assert_array_equal(program(x, k), x * k)
        program(x, 0)
    assert TRACED == list(range(n + 5))
    assert len(program.runs) == n
    assert sorted(s[1].others[0] for s in program.runs) == [0, *range(6, n + 5)]


def test_a_problem_of_a_structure_seen_is_not_described_again(folder, monkeypatch):
    # A fit's problem is new each time, but its key's description follows from its
    # structure and its arrays' shapes and dtypes: made once per structure.
    described = []
    original = _export.describe

    def counted(x, out, static=False):
        if type(x).__name__ == "_Problem":
            described.append(x)
        return original(x, out, static)

    monkeypatch.setattr(_export, "describe", counted)
    monkeypatch.setattr(_export, "_DESCRIPTIONS", {})  # none from the other tests
    first = fit()
    assert len(described) == 1  # the solve's call; the summary's finds it on the split
    same(fit(), first)
    assert len(described) == 1
    phong = fit("phong")  # another structure: described, and its own program
    assert len(described) == 2
    # A smaller sphere: the same structure (its radius is an array), other shapes (fewer
    # pixels covered): described, and its own program.
    small = ds.lecture_scene(geometry=ds.Sphere(radius=0.8), viewport=V, material=TRUTH)
    smaller = ds.fit((with_material(small, START), np.asarray(ds.render(small))), FREE)
    assert len(described) == 3
    for got in (phong, smaller):
        np.testing.assert_allclose(got.values, [0.5, 0.4, 0.3, 0.9, 0.8, 0.7, 25], rtol=1e-7)
    assert smaller.residuals < first.residuals


def with_material(scene, material):
    return dataclasses.replace(scene, material=material)


def divided(x, k):
    return x / k


def first_of(x, s):
    return x * next(iter(s))


def times_radius(x, g):
    return x * g.radius


@pytest.mark.parametrize("kept", [False, True], ids=["jitted", "exported"])
def test_equal_values_that_trace_apart_are_other_structures(kept, request):
    # 1, 1.0 and True, 0.0 and -0.0, {2} and {2.0} compare (and hash) equal but trace
    # to other programs: as arguments, inside sets, and in a module's static field
    # (GlutSphere.radius), with and without exported programs (whose keys they are).
    if kept:
        request.getfixturevalue("folder")
    xi = np.arange(3, dtype=np.int32)
    scaled_by = _export.exportable(scaled)
    TRACED.clear()
    assert [scaled_by(xi, k).dtype.kind for k in (2, 2.0, True)] == ["i", "f", "i"]
    assert TRACED == [2, 2.0, True]
    by = _export.exportable(divided)
    assert [float(by(np.ones(1), k)[0]) for k in (0.0, -0.0)] == [np.inf, -np.inf]
    of = _export.exportable(first_of)
    assert [of(xi, s).dtype.kind for s in (frozenset({2}), frozenset({2.0}))] == ["i", "f"]
    radius = _export.exportable(times_radius)
    from diffshade._mesh import GlutSphere  # noqa: PLC0415

    got = [radius(xi, GlutSphere(radius=r)) for r in (2, 2.0)]
    assert [g.dtype.kind for g in got] == ["i", "f"]


def test_the_fit_programs_compile_with_their_options_and_without_where_unknown(monkeypatch):
    """``_xla.jit`` (every program that ``exportable`` makes) passes ``FIT_OPTIONS`` to
    XLA, which knows them; an option that this XLA does not know is found at the first
    compilation, which is then done without the options, for the rest of the process."""
    monkeypatch.setattr(_xla, "_options_known", [True])
    x = jax.numpy.arange(3.0)
    np.testing.assert_array_equal(_xla.jit(lambda v: 2 * v + 1)(x), [1.0, 3.0, 5.0])
    assert _xla._options_known == [True]  # compiled with FIT_OPTIONS
    monkeypatch.setattr(_xla, "FIT_OPTIONS", {"xla_cpu_no_such_option_at_all": True})
    with pytest.raises(jax.errors.JaxRuntimeError, match="No such compile option"):
        jax.jit(lambda v: 3 * v, compiler_options=_xla.FIT_OPTIONS)(x)  # as XLA says it
    np.testing.assert_array_equal(_xla.jit(lambda v: 3 * v)(x), [0.0, 3.0, 6.0])
    assert _xla._options_known == [False]
    np.testing.assert_array_equal(_xla.jit(lambda v: v - 1)(x), [-1.0, 0.0, 1.0])
