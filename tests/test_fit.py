"""Inverse shading: recovery, uncertainty, identifiability, failures, the command line."""

from __future__ import annotations

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
import pytest
from jax.test_util import check_grads
from scipy import stats

import diffshade as ds
from diffshade import _engine, _export, _fit, _params, _problem, _render, _separable
from diffshade.cli import main as cli_main
from tests.helpers import run_cli

FREE = "material.diffuse,material.specular,material.shininess"
V = ds.Viewport(80, 80)
TRUTH = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 25.0])  # the lecture's material


def lecture(material=None, **kw):
    kw.setdefault("geometry", ds.Sphere())
    kw.setdefault("viewport", V)
    if material is not None:
        kw["material"] = material
    return ds.lecture_scene(**kw)


def start_from(factors, **kw):
    f = np.asarray(factors)
    return lecture(
        ds.Material(
            diffuse=TRUTH[:3] * f[:3], specular=TRUTH[3:6] * f[3:6], shininess=TRUTH[6] * f[6]
        ),
        **kw,
    )


def rel_error(result, truth=TRUTH):
    return float(np.max(np.abs(result.values / truth - 1)))


STARTS = [
    [2.0, 0.5, 1.5, 0.5, 2.0, 0.6, 2.0],
    [0.5, 2.0, 0.7, 1.8, 0.5, 1.4, 0.5],
    [1.3, 1.3, 1.3, 0.7, 0.7, 0.7, 1.6],
    [0.6, 1.9, 1.0, 1.0, 0.55, 2.0, 0.6],
]
SOLVERS = {
    "lm": ds.make_solver("lm"),
    "gn": ds.make_solver("gn"),
    "dogleg": ds.make_solver("dogleg"),
    "bfgs": ds.make_solver("bfgs"),
}


@pytest.fixture(scope="module")
def target():
    return np.asarray(ds.render(lecture()))


@pytest.mark.parametrize("name", list(SOLVERS))
@pytest.mark.parametrize("separable", ["auto", False])
def test_recovers_the_lecture_material(name, separable, target):
    """Noise-free, float64, analytic sphere: relative error <= 1e-6 from starts up to a
    factor 2 away, for each solver, separable (the default) and plain."""
    for factors in STARTS:
        r = ds.fit((start_from(factors), target), FREE, SOLVERS[name], separable=separable)
        assert r.status == "successful", (name, factors, r.status)
        assert rel_error(r) <= 1e-6, (name, factors, r.values)
        assert r.undetermined == []
        assert np.all(np.isfinite(r.errors)) and np.all(r.errors < 1e-6)


def test_free_as_a_function_matches_names(target):
    s = start_from(STARTS[0])
    a = ds.fit((s, target), FREE)
    b = ds.fit(
        (s, target), lambda t: (t.material.diffuse, t.material.specular, t.material.shininess)
    )
    assert a.params.keys() == b.params.keys()
    np.testing.assert_allclose(a.values, b.values)
    assert a.scene.material.shininess == pytest.approx(25.0)


@pytest.fixture(scope="module")
def glut_target():
    s = lecture(geometry=ds.GlutSphere(1.0, 20, 16), viewport=ds.Viewport(128, 128))
    return s, np.asarray(ds.render(s))


def test_recovers_from_a_smooth_shaded_glut_sphere(glut_target):
    s, img = glut_target
    for factors in STARTS[:2]:
        start = ds.lecture_scene(
            geometry=s.geometry,
            viewport=s.viewport,
            material=ds.Material(
                diffuse=TRUTH[:3] * factors[:3],
                specular=TRUTH[3:6] * factors[3:6],
                shininess=TRUTH[6] * factors[6],
            ),
        )
        r = ds.fit((start, img), FREE)
        assert r.status == "successful" and rel_error(r) <= 1e-6, r.values


def test_a_saturated_gouraud_highlight_goes_on_with_the_plain_solve(glut_target, monkeypatch):
    """The lecture's highlight saturates vertices of the glut sphere, so the closed form
    does not hold at the solution: the fit goes on with the plain solve from the separable
    result, without a second separable solve from a shininess scan (it would end at the
    same clamp). By default ("auto") such a mesh is solved per vertex, plainly."""
    s, img = glut_target
    calls = []  # the separable solves, lean or general
    for name in ("_solve_lean", "_solve_separable"):
        real = getattr(_engine, name)
        monkeypatch.setattr(_engine, name, lambda *a, real=real: calls.append(a) or real(*a))
    start = lecture(
        ds.Material(diffuse=(0.7, 0.35, 0.6), specular=(0.6, 0.8, 1.3), shininess=40.0),
        geometry=s.geometry,
        viewport=s.viewport,
    )
    r = ds.fit((start, img), FREE, separable=True)
    assert r.method == "separable, then plain" and len(calls) == 1
    assert r.status == "successful" and rel_error(r) <= 1e-6, r.values
    # "auto" solves a mesh lit per vertex per vertex, with the plain solve.
    auto = ds.fit((start, img), FREE)
    assert auto.method == "plain" and len(calls) == 1
    assert auto.status == "successful" and rel_error(auto) <= 1e-6, auto.values


def test_recovers_from_an_8bit_png(glut_target, tmp_path):
    """The 8-bit image bounds the error by its quantization (measured here: relative error
    1.9e-3 for the shininess, 1e-4 for the diffuse)."""
    s, img = glut_target
    ds.write_image(tmp_path / "t.png", img)
    png = ds.read_image(tmp_path / "t.png")
    start = ds.lecture_scene(
        geometry=s.geometry,
        viewport=s.viewport,
        material=ds.Material(diffuse=0.7, specular=0.6, shininess=40.0),
    )
    r = ds.fit((start, png), FREE)
    assert r.status == "successful"
    assert rel_error(r) <= 5e-3, r.values
    # The residuals are the quantization error (1/255 steps, RMS 1/255/sqrt(12)).
    assert r.noise == pytest.approx(1 / 255 / np.sqrt(12), rel=0.5)


def att_scene(z, kl, kq):
    return ds.Scene(
        viewport=ds.Viewport(64, 64),
        geometry=ds.Sphere(),
        material=ds.Material(diffuse=(0.6, 0.5, 0.4), specular=(0.5, 0.5, 0.5), shininess=20.0),
        lights=[
            ds.Light(position=(0.5, 0.5, z, 1.0), linear_attenuation=kl, quadratic_attenuation=kq)
        ],
    )


ATT = "lights[0].linear_attenuation,lights[0].quadratic_attenuation"


def test_attenuation_from_several_distances():
    views = [
        (att_scene(z, 0.05, 0.2), np.asarray(ds.render(att_scene(z, 0.2, 0.05))))
        for z in (2.0, 4.0, 8.0)
    ]
    r = ds.fit(views, ATT)
    assert r.status == "successful"
    assert r.params[ATT.split(",")[0]] == pytest.approx(0.2, rel=1e-4)
    assert r.params[ATT.split(",")[1]] == pytest.approx(0.05, rel=1e-4)
    assert r.undetermined == []


def test_attenuation_from_one_image_is_not_a_confident_wrong_number():
    img = np.asarray(ds.render(att_scene(3.0, 0.2, 0.05)))
    truth = np.array([0.2, 0.05])
    r = ds.fit((att_scene(3.0, 0.05, 0.2), img), ATT)
    # Noise-free, the single image still pins them: the answer is right, within its error.
    determined = np.isfinite(r.errors)
    assert np.all(np.abs(r.values - truth)[determined] <= 3 * r.errors[determined] + 1e-6)
    # With noise, a single distance determines only a combination: said so, no numbers.
    rng = np.random.default_rng(0)
    noisy = img + rng.normal(0, 0.01, img.shape)
    r = ds.fit((att_scene(3.0, 0.05, 0.2), noisy), ATT)
    assert r.undetermined == [ATT.split(",")] or np.all(r.errors >= 0.2 * truth)
    if r.undetermined:
        assert "single light distance" in r.report[0]
        assert np.all(np.isinf(r.errors))


def test_product_ambiguity_is_named(target):
    r = ds.fit((lecture(), target), "material.diffuse,lights[0].diffuse,material.shininess")
    assert ["material.diffuse", "lights[0].diffuse"] in r.undetermined
    assert any("only their product is determined" in line for line in r.report)
    assert np.all(np.isinf(r.stderr["material.diffuse"]))
    assert r.params["material.shininess"] == pytest.approx(25.0, rel=1e-6)
    assert np.isfinite(r.stderr["material.shininess"])


@pytest.mark.optimized  # it runs more than it compiles
def test_calibration_of_standard_errors():
    """Gaussian noise sigma 0.01 (unclipped), 200 draws: the nominal 95% intervals
    contain the truth between 90% and 99% of the time for each parameter (a binomial
    99% interval is 0.91 to 0.99), and the mean squared error over the mean squared
    standard error is 1 within its sampling interval (200 times it is chi-squared with
    200 degrees of freedom where the errors are right: 0.77 to 1.27 at 99%), so
    standard errors 1.3x too large (ratio 0.59) or too small (1.69) fail."""
    truth_scene = ds.Scene(
        viewport=ds.Viewport(48, 48),
        geometry=ds.Sphere(),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(diffuse=(0.5, 0.4, 0.3), specular=(0.3, 0.3, 0.3), shininess=25.0),
    )
    truth = np.array([0.5, 0.4, 0.3, 0.3, 0.3, 0.3, 25.0])
    clean = np.asarray(ds.render(truth_scene))
    rng = np.random.default_rng(2024)
    inside, sq_error, sq_stderr = [], [], []
    for _ in range(200):
        r = ds.fit((truth_scene, clean + rng.normal(0, 0.01, clean.shape)), FREE)
        assert r.status == "successful"
        inside.append(np.abs(r.values - truth) <= 1.96 * r.errors)
        sq_error.append((r.values - truth) ** 2)
        sq_stderr.append(r.errors**2)
    coverage = np.mean(inside, axis=0)
    assert np.all(coverage >= 0.90) and np.all(coverage <= 0.99), coverage
    ratio = np.mean(sq_error, axis=0) / np.mean(sq_stderr, axis=0)
    low, high = stats.chi2.ppf([0.005, 0.995], 200) / 200
    assert np.all((ratio > low) & (ratio < high)), (ratio, low, high)


@pytest.mark.parametrize(
    "case",
    ["shininess 1e4", "shininess 0.01", "diffuse 0", "light behind", "all saturated", "nan"],
)
def test_pathological_starts_end_with_a_status_and_finite_numbers(case, target):
    m = dict(diffuse=(0.5, 0.5, 0.5), specular=(1, 1, 1), shininess=25.0)
    image = target
    light = ds.Light(position=(1, 1, 1, 0))
    if case == "shininess 1e4":
        m["shininess"] = 1e4
    elif case == "shininess 0.01":
        m["shininess"] = 0.01
    elif case == "diffuse 0":
        m["diffuse"] = (0.0, 0.0, 0.0)
    elif case == "light behind":
        light = ds.Light(position=(0, 0, -1, 0))
        image = np.asarray(ds.render(lecture(lights=[light])))
    elif case == "all saturated":
        image = np.ones_like(target)
    else:
        image = target.copy()
        image[:40] = np.nan
    r = ds.fit((lecture(ds.Material(**m), lights=[light]), image), FREE)
    assert r.status in _fit.STATUS_NAMES
    assert np.all(np.isfinite(r.values)) and not np.any(np.isnan(r.errors))
    assert np.isfinite(r.rms) or r.residuals == 0
    if case in ("light behind", "all saturated"):
        assert r.undetermined  # nothing lit / nothing informative: said so
    if case in ("diffuse 0", "nan"):
        assert rel_error(r) <= 1e-6
    if case == "shininess 1e4":  # the highlight is too small to see: stuck, and says so
        assert rel_error(r) <= 1e-6 or "material.shininess" in sum(r.undetermined, [])


@pytest.mark.parametrize(
    "solver",
    [
        optx.IndirectLevenbergMarquardt(rtol=1e-10, atol=1e-12),
        optx.LBFGS(rtol=1e-10, atol=1e-12),
        optx.NonlinearCG(rtol=1e-10, atol=1e-12),
        optx.OptaxMinimiser(optax.adam(1e-2), rtol=1e-10, atol=1e-12),
    ],
    ids=["indirect-lm", "lbfgs", "nonlinear-cg", "adam"],
)
def test_other_optimistix_solvers_work(solver, target):
    r = ds.fit((start_from(STARTS[2]), target), FREE, solver, max_steps=3000)
    assert r.status in ("successful", "nonlinear_max_steps_reached")
    assert np.all(np.isfinite(r.values))
    # Measured (separable: the colors in closed form, the shininess iterated): 4.0e-13
    # (indirect LM, L-BFGS), 3.7e-11 (nonlinear CG), 1.2e-8 (Adam, 344 steps).
    bound = {"IndirectLevenbergMarquardt": 1e-10, "LBFGS": 1e-10, "NonlinearCG": 1e-9}
    assert rel_error(r) < bound.get(type(solver).__name__, 1e-6)


def test_fits_from_one_camera_share_the_covered_pixels(monkeypatch, target):
    """A second fit from the same camera takes the covered pixels' fragments and
    neighbours from the cache (and fits the same); another radius or modelview is
    another entry, with its own pixels."""
    monkeypatch.setattr(_fit, "_COVERED", {})
    first = ds.fit((lecture(), target), "material.diffuse")
    (key,) = _fit._COVERED
    (frags, nb), _ = _fit._COVERED[key]
    dark = eqx.tree_at(lambda s: s.material.diffuse, lecture(), jnp.asarray([0.3, 0.3, 0.3, 1]))
    darker = np.asarray(ds.render(dark))
    again = ds.fit((lecture(), darker), "material.diffuse")
    assert list(_fit._COVERED) == [key] and _fit._COVERED[key][0][0] is frags
    np.testing.assert_allclose(first.values, 0.5, rtol=1e-9)
    np.testing.assert_allclose(again.values, 0.3, rtol=1e-9)
    smaller, _ = _fit.covered(lecture(geometry=ds.Sphere(0.8)))
    half = np.diag([0.5, 0.5, 0.5, 1.0])
    moved, _ = _fit.covered(
        eqx.tree_at(lambda s: s.modelview, lecture(), half @ lecture().modelview)
    )
    assert len(_fit._COVERED) == 3
    # The disc's pixels under glOrtho(-1.5, 1.5): centres within radius 1, 0.8 and 0.5.
    x = -1.5 + 3 * (np.arange(80) + 0.5) / 80
    r2 = x[:, None] ** 2 + x[None, :] ** 2
    assert [f.size for f in (frags, smaller, moved)] == [
        int(np.sum(r2 <= r * r)) for r in (1, 0.8, 0.5)
    ]
    np.testing.assert_array_equal(np.asarray(nb), _fit.view_neighbours(lecture(), frags))
    # Over the byte budget the least recently used entries go, never the newest.
    _fit.covered(lecture())  # the first camera is now the most recently used
    monkeypatch.setattr(_fit, "_COVERED_BYTES", sum(e[1] for e in _fit._COVERED.values()))
    _fit.covered(lecture(viewport=ds.Viewport(40, 40)))
    assert list(_fit._COVERED)[-2:] == [
        key,
        _render._camera_key(lecture(viewport=ds.Viewport(40, 40))),
    ]
    assert len(_fit._COVERED) == 3  # the oldest (radius 0.8) went


def test_a_scenes_fit_form_is_kept_while_it_lives_and_never_past_a_change(monkeypatch, target):
    """What a fit makes of its start scene (the cast, the camera key, the parameters and
    their starts) is made once while the scene lives, and goes with it; a scene with a
    NumPy leaf (put in with ``eqx.tree_at``, so changeable in place) is read anew each
    fit."""
    import gc  # noqa: PLC0415

    casts = []
    cast = _fit.cast
    monkeypatch.setattr(_fit, "cast", lambda *a: casts.append(1) or cast(*a))
    start = start_from(STARTS[0])
    first = ds.fit((start, target), FREE)
    again = ds.fit((start, target), FREE)
    assert len(casts) == 1
    other = ds.fit((start_from(STARTS[0]), target), FREE)  # equal, but another scene
    assert len(casts) == 2
    for got in (first, again, other):
        np.testing.assert_allclose(got.values, TRUTH, rtol=1e-7)
    kept = [k for k in _fit._SCENES if k[0] == id(start)]
    assert len(kept) == 4  # frozen or not, its fit form, its parameters, their starts
    del start, first, again, other
    gc.collect()
    assert not [k for k in _fit._SCENES if k in kept]
    # A NumPy radius changed in place between two fits: the second covers fewer pixels,
    # as many as a fit from a scene made with the smaller radius.
    radius = np.array(1.0)
    scene = eqx.tree_at(lambda s: s.geometry.radius, lecture(), radius)
    wide = ds.fit((scene, target), "material.diffuse")
    radius[...] = 0.8
    narrow = ds.fit((scene, target), "material.diffuse")
    fresh = ds.fit(
        (eqx.tree_at(lambda s: s.geometry.radius, lecture(), np.array(0.8)), target),
        "material.diffuse",
    )
    assert narrow.residuals == fresh.residuals < wide.residuals
    assert not [k for k in _fit._SCENES if k[0] == id(scene) and k[1] != "frozen"]


def test_targets_on_the_host_or_the_device_fit_alike(monkeypatch, target):
    """Small targets stay host arrays (each program's call transfers them), large ones
    are transferred once (``_fit.HOST_TARGET_BYTES``): the same fit either way."""
    start = start_from(STARTS[1])
    host = ds.fit((start, target), FREE)
    monkeypatch.setattr(_fit, "HOST_TARGET_BYTES", 0)
    device = ds.fit((start, target), FREE)
    np.testing.assert_array_equal(device.values, host.values)
    np.testing.assert_array_equal(device.errors, host.errors)
    assert (device.steps, device.rms) == (host.steps, host.rms)
    np.testing.assert_allclose(host.values, TRUTH, rtol=1e-7)


def test_residual_gradients_in_unconstrained_space(target):
    """check_grads of the residual function (plain and separable) with respect to the
    unconstrained parameters, forward and reverse mode, float64."""
    params = _params.resolve(lecture(), FREE)
    view, *_ = _fit._prepare_view(0, ds.View(lecture(), target), jnp.float64, True, False)
    plain = _fit._Problem(views=(view,), params=params, linear=())
    sep = _fit._Problem(views=(view,), params=params, linear=(0, 1))
    u = _problem._unconstrained(params, jnp.asarray(TRUTH * np.array(STARTS[2])))
    # Compiled: check_grads's evaluations and derivatives each run as one program, not
    # operation by operation (the test: 7.8 s -> 2.3 s).
    check_grads(
        jax.jit(lambda x: _problem._plain_residuals(x, plain)),
        (u,),
        order=1,
        modes=("fwd", "rev"),
        eps=1e-6,
        atol=1e-5,
        rtol=1e-5,
    )
    check_grads(
        jax.jit(lambda x: _separable._separable(x, sep)[0]),
        (u[6:],),
        order=1,
        modes=("fwd", "rev"),
        eps=1e-6,
        atol=1e-5,
        rtol=1e-5,
    )


def test_weights_and_srgb(target):
    w = np.ones(target.shape[:2])
    w[:, :40] = 0.0  # only the right half counts
    r = ds.fit(ds.View(start_from(STARTS[1]), target, w), FREE)
    assert rel_error(r) <= 1e-6 and r.residuals < 3 * 80 * 40
    encoded = np.where(
        target <= 0.0031308, 12.92 * target, 1.055 * np.clip(target, 0, None) ** (1 / 2.4) - 0.055
    )
    np.testing.assert_allclose(ds.srgb_to_linear(encoded), target, atol=1e-12)
    r = ds.fit((start_from(STARTS[1]), encoded), FREE, srgb=True)
    assert rel_error(r) <= 1e-6


def test_bad_fit_input(target):
    s = lecture()
    with pytest.raises(ValueError, match=r"free parameter 'material.shinyness' is not one of"):
        ds.fit((s, target), "material.shinyness")
    with pytest.raises(ValueError, match=r"views\[0\].image: expected shape \(80, 80, 3\)"):
        ds.fit((s, target[:10]), FREE)
    with pytest.raises(ValueError, match="solver must be an optimistix"):
        ds.fit((s, target), FREE, solver="lm")
    with pytest.raises(ValueError, match="separable=True"):
        ds.fit((s, target), "material.diffuse,lights[0].diffuse", separable=True)
    with pytest.raises(ValueError, match="views"):
        ds.fit([], FREE)


def test_fit_command(tmp_path, target, capsys):
    truth = lecture()
    ds.write_image(tmp_path / "t.exr", target, scene=truth)
    d = ds.scene_to_dict(start_from(STARTS[0]))
    (tmp_path / "start.json").write_text(json.dumps(d))
    import os

    env = dict(os.environ, DIFFSHADE_CACHE=str(tmp_path / "cache"))
    r = run_cli("fit", "--free", FREE, "start.json", "t.exr", "--json", cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {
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
    assert out["status"] == "successful" and out["converged"] is True
    np.testing.assert_allclose(out["params"]["material.diffuse"], 0.5, rtol=1e-5)  # float32 EXR
    assert out["params"]["material.shininess"] == pytest.approx(25.0, rel=1e-4)
    assert isinstance(out["params"]["material.shininess"], float)
    # A second process reuses the compiled solve from JAX's persistent cache.
    again = json.loads(
        run_cli(
            "fit", "--free", FREE, "start.json", "t.exr", "--json", cwd=tmp_path, env=env
        ).stdout
    )
    assert any((tmp_path / "cache").iterdir())
    assert again["compile_seconds"] < out["compile_seconds"]
    # ... and the solve and report programs the first exported (``_export``), read back
    # instead of traced: the same programs, the same numbers.
    kept = sorted(p.name.split("-")[0] for p in (tmp_path / "cache" / "exported").iterdir())
    assert kept == ["solve_lean", "summarize_lean"]
    assert (again["params"], again["stderr"]) == (out["params"], out["stderr"])
    # The table and an error, in-process (the command's own entry point: no third and
    # fourth process to start and compile in).
    files = [str(tmp_path / "start.json"), str(tmp_path / "t.exr")]
    capsys.readouterr()
    assert cli_main(["fit", "--free", FREE, *files, "--solver", "gn"]) == 0
    assert _export.folder() is None  # the caller's later fits as they were before
    table = capsys.readouterr()
    assert "material.shininess" in table.out
    assert "status successful" in table.out and "fitting" in table.err
    assert cli_main(["fit", "--free", "material.colour", *files]) == 2
    bad = capsys.readouterr()
    assert "is not one of" in bad.err and "Traceback" not in bad.err


def test_finite_max_is_the_largest_finite_magnitude():
    """The images' largest finite magnitude (their quantization and rounding floor read
    it): a negative value counts by its size, NaN and infinities never do."""
    from diffshade._report import finite_max  # noqa: PLC0415

    cases = [
        ([0.2, -0.7, 0.5], 0.7),
        ([0.2, 0.9, -0.5], 0.9),
        ([np.nan, 0.3, -0.4], 0.4),
        ([np.inf, 0.3], 0.3),
        ([-np.inf, -0.25, np.nan], 0.25),
        ([np.nan, np.inf], 0.0),
        ([], 0.0),
        ([-3.0], 3.0),
    ]
    for values, want in cases:
        for dtype in (np.float32, np.float64):
            a = np.asarray(values, dtype).reshape(-1, 1)
            assert finite_max(a) == pytest.approx(want, rel=1e-7), (values, dtype)
    assert finite_max(np.array([5, 200], np.uint8)) == 200.0
    assert finite_max(np.array([5, -200], np.int16)) == 200.0


def test_float64_asked_for_with_x64_off_is_float32_throughout():
    """With x64 off, a fit asked for in float64 computes in float32 (JAX warns that it
    truncates), its targets too: a product of two colors is undetermined at float32's
    precision. What the fit kept of its start scene is not taken for a float64 fit once
    x64 is on: that fit is the one from a copy of the scene."""
    v = ds.Viewport(32, 32)
    free = "material.diffuse,material.shininess"
    with jax.enable_x64(False), pytest.warns(UserWarning, match="truncated to dtype float32"):
        truth = ds.lecture_scene(geometry=ds.Sphere(), viewport=v)
        image = np.asarray(ds.render(truth)).astype(np.float64)
        pair = ds.fit(
            (truth, image), "material.diffuse,lights[0].diffuse", dtype=jnp.float64, separable=False
        )
        m = ds.Material(diffuse=[0.4, 0.6, 0.5], specular=[0.8] * 3, shininess=20.0)
        kept = ds.lecture_scene(geometry=ds.Sphere(), viewport=v, material=m)
        ds.fit((kept, image), free, dtype=jnp.float64)
        view, *_ = _fit._prepare_view(0, ds.View(kept, image), jnp.float64, True, False)
    # The targets in float32 (their precision sets when a direction counts as singular).
    assert view.target.dtype == view.sqrt_w.dtype == np.float32
    assert pair.undetermined == [["material.diffuse", "lights[0].diffuse"]]
    assert np.all(np.isinf(pair.errors))
    image = np.asarray(ds.render(ds.lecture_scene(geometry=ds.Sphere(), viewport=v)))
    copy = jax.tree.map(lambda x: x, kept)  # the same leaves, another scene
    again, fresh = (ds.fit((s, image), free, dtype=jnp.float64) for s in (kept, copy))
    assert again.rms == fresh.rms
    np.testing.assert_array_equal(again.values, fresh.values)


def test_status_codes_are_those_of_equinox_promotion():
    """``_status.codes`` takes an optimistix or lineax result's own code where RESULTS
    keeps it (no eager promotion in a first fit): the same code, dtype and name as
    equinox's ``promote``, traced as well as concrete."""
    import lineax as lx

    from diffshade import _status

    for enumeration in (optx.RESULTS, lx.RESULTS):
        for name, item in enumeration._name_to_item.items():
            code = _status.codes(item)
            promoted = _status.RESULTS.promote(item)._value
            assert int(code) == int(promoted), name
            assert np.asarray(code).dtype == np.asarray(promoted).dtype
            assert _status.status_name(item) == name
            # Traced: the item's code chosen in the program.
            pick = jax.jit(lambda i, item=item, e=enumeration: _status.codes(type(item)(i, e)))
            assert int(pick(item._value)) == int(promoted)
    assert _status.status_name(_status.RESULTS.no_information) == "no_information"
