"""The lean separable solve (``_lean``): its reduced objective's gradient and Hessian
against finite differences of the separable solve's own sum of squares (``_separable``,
written apart: per-channel reductions, not the lean step's sums of products), the
columns it holds fixed against the lighting model evaluated elsewhere, and ``ds.fit``
with it against ``ds.fit`` without it, on scenes with one to three nonlinear
parameters, several views and colored lights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import diffshade as ds
from diffshade import _engine, _lean, _problem, _report, _separable

SPEC = "material.diffuse,material.specular,material.shininess"


def sphere(size=48, shininess=25.0, light=None, **material):
    m = dict(diffuse=(0.6, 0.4, 0.3), specular=(0.7, 0.6, 0.5), shininess=shininess)
    m.update(material)
    return ds.Scene(
        viewport=ds.Viewport(size, size),
        geometry=ds.Sphere(),
        material=ds.Material(**m),
        lights=[light or ds.Light(position=(1.0, 1.0, 1.0, 0.0))],
    )


def spot(exponent, kq=0.0):
    return ds.Light(
        position=(0.3, 0.4, 3.0, 1.0),
        spot_direction=(-0.1, -0.13, -1.0),
        spot_cutoff=40.0,
        spot_exponent=exponent,
        quadratic_attenuation=kq,
    )


def cases():
    """(name, views (start, target), free): each a separable fit with a nonlinear part."""
    white = sphere(shininess=25.0)
    colored = sphere(
        shininess=25.0,
        light=ds.Light(
            position=(1.0, 1.0, 1.0, 0.0), diffuse=(1.0, 0.6, 0.3), specular=(0.9, 1.0, 0.5)
        ),
    )
    colored_start = sphere(
        shininess=40.0,
        light=ds.Light(
            position=(1.0, 1.0, 1.0, 0.0), diffuse=(1.0, 0.6, 0.3), specular=(0.9, 1.0, 0.5)
        ),
        diffuse=(0.5, 0.5, 0.5),
        specular=(0.4, 0.4, 0.4),
    )
    spot_truth = sphere(shininess=20.0, light=spot(6.0, 0.05))
    spot_start = sphere(shininess=30.0, light=spot(3.0, 0.1), diffuse=(0.4, 0.4, 0.4))
    two = [
        (
            sphere(shininess=35.0, light=ds.Light(position=p)),
            np.asarray(ds.render(sphere(light=ds.Light(position=p)))),
        )
        for p in [(1.0, 1.0, 1.0, 0.0), (-1.0, 0.5, 1.0, 0.0)]
    ]
    return [
        (
            "white light",
            [(sphere(shininess=40.0, diffuse=(0.5, 0.5, 0.5)), np.asarray(ds.render(white)))],
            SPEC,
        ),
        ("colored light", [(colored_start, np.asarray(ds.render(colored)))], SPEC),
        (
            "spotlight, attenuation",
            [(spot_start, np.asarray(ds.render(spot_truth)))],
            SPEC + ",lights[0].spot_exponent,lights[0].quadratic_attenuation",
        ),
        ("two views", two, SPEC),
        (
            # No fixed basis: the target less the rest is the one fixed column.
            "specular alone",
            [(sphere(shininess=40.0, specular=(0.4, 0.4, 0.4)), np.asarray(ds.render(white)))],
            "material.specular,material.shininess",
        ),
    ]


CASES = cases()
DEFAULT = [0.6, 0.4, 0.3, 0.7, 0.6, 0.5, 25.0]
TRUTHS = {
    "white light": DEFAULT,
    "colored light": DEFAULT,
    "spotlight, attenuation": [0.6, 0.4, 0.3, 0.7, 0.6, 0.5, 20.0, 6.0, 0.05],
    "two views": DEFAULT,
    "specular alone": [0.7, 0.6, 0.5, 25.0],
}
IDS = [c[0] for c in CASES]


def captured(views, free, monkeypatch):
    """``ds.fit``'s lean solve's arguments for these views (the fit runs)."""
    seen = []
    real = _engine._solve_lean
    monkeypatch.setattr(_engine, "_solve_lean", lambda *a: seen.append(a) or real(*a))
    result = ds.fit(views, free)
    assert seen, "the fit did not take the lean solve"
    return seen[0], result


def _nonlinear_start(problem, u0):
    parts = _separable.split(problem.params, jnp.asarray(u0))
    return jnp.concatenate(
        [parts[k] for k in range(len(problem.params)) if k not in problem.linear]
    )


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_reduced_sum_gradient_and_gauss_newton_matrix_are_the_separable_solves(
    case, monkeypatch
):
    _, views, free = case
    (problem, u0, _, _, shared), _ = captured(views, free, monkeypatch)
    un = _nonlinear_start(problem, u0)

    @jax.jit
    def separable_rss(u):
        r, _ = _separable._separable(u, problem)
        return jnp.sum(r * r)

    @jax.jit
    def lean(u):
        return _lean.reduced(u, (problem, _lean.constants(problem, un, shared)))

    for u in [un, un * 0.8 + 0.05]:
        f, (g, H, theta, rho, *_) = lean(u)
        sqrt_w = np.concatenate([np.broadcast_to(v.sqrt_w, v.target.shape) for v in problem.views])
        np.testing.assert_allclose(
            (sqrt_w * rho).reshape(-1), _separable._separable(u, problem)[0], rtol=1e-9, atol=1e-12
        )
        np.testing.assert_allclose(f, separable_rss(u), rtol=1e-9)
        np.testing.assert_allclose(
            theta, _separable._separable(u, problem)[1], rtol=1e-9, atol=1e-12
        )
        h = 1e-5 * jnp.maximum(jnp.abs(u), 1.0)
        E = jnp.eye(u.shape[0], dtype=u.dtype)
        fd_g = jnp.stack(
            [
                (separable_rss(u + h[a] * E[a]) - separable_rss(u - h[a] * E[a])) / (2 * h[a])
                for a in range(len(u))
            ]
        )
        np.testing.assert_allclose(g, fd_g, rtol=1e-5, atol=1e-7 * float(f + 1))
        # Gauss-Newton's matrix, 2 J^T J, with J by central differences of the separable
        # solve's residuals (the colors solved again at each point).
        resid = jax.jit(lambda x: _separable._separable(x, problem)[0])
        J = jnp.stack(
            [(resid(u + h[a] * E[a]) - resid(u - h[a] * E[a])) / (2 * h[a]) for a in range(len(u))],
            axis=1,
        )
        np.testing.assert_allclose(
            H, 2 * J.T @ J, rtol=1e-6, atol=1e-8 * float(jnp.max(jnp.abs(H)))
        )


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_fixed_columns_do_not_move_and_the_others_do(case, monkeypatch):
    """:func:`_lean.varying_columns` decides from the parameters' names; here the lighting
    model says which columns change when the nonlinear parameters do. Every column that
    moves must be among them (one held fixed that moves would be a wrong solve); the rule
    may count one that does not (the spotlight's zero ambient, in the fixed rest)."""
    _, views, free = case
    (problem, u0, _, _, _), _ = captured(views, free, monkeypatch)
    un = _nonlinear_start(problem, u0)
    a = _lean._columns(un, problem)
    b = _lean._columns(un * 1.3 + 0.02, problem)
    moved = tuple(
        j for j in range(len(a)) if not np.array_equal(np.asarray(a[j]), np.asarray(b[j]))
    )
    assert moved and set(moved) <= set(_lean.varying_columns(problem))
    assert set(_lean.varying_columns(problem)) - set(moved) <= {len(a) - 1}


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_lean_fit_ends_where_the_general_solve_does(case, monkeypatch):
    """Both to the precision float64 reaches on these noise-free targets (the general
    solve: 1e-13; a lean solve whose gradient came from the sums alone stalled at 4e-11
    on the spotlight)."""
    _, views, free = case
    _, lean = captured(views, free, monkeypatch)
    monkeypatch.setattr(_engine, "lean_applies", lambda *a: False)
    general = ds.fit(views, free)
    assert lean.status == general.status == "successful"
    # Both stop where the next step would change the parameters by less than the
    # solver's rtol (1e-10): as close to the truth, by the problem's conditioning.
    for r in (lean, general):
        np.testing.assert_allclose(r.values, TRUTHS[case[0]], rtol=1e-9)
    assert lean.steps <= general.steps + 2


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_at_the_truth_the_lean_step_is_nothing(case, monkeypatch):
    """At the truth of a noise-free target the Gauss-Newton step must vanish to rounding.
    The colors from the sums are off by their rounding there; a gradient taken as if they
    were exact (the envelope theorem's) points off by as much, and the solve stalls short
    of the truth (4e-11 on the spotlight)."""
    _, views, free = case
    (problem, u0, _, _, shared), _ = captured(views, free, monkeypatch)
    truth = jnp.asarray(TRUTHS[case[0]])
    u = _nonlinear_start(problem, truth)
    _, (g, H, *_) = jax.jit(
        lambda x: _lean.reduced(x, (problem, _lean.constants(problem, x, shared)))
    )(u)
    step = jnp.linalg.solve(H, g)
    assert float(jnp.max(jnp.abs(step) / jnp.abs(u))) <= 1e-13


def mono(diffuse, specular, shininess):
    m = ds.Material(diffuse=diffuse, specular=specular, shininess=shininess)
    return ds.lecture_scene(
        channels="mono", geometry=ds.Sphere(), viewport=ds.Viewport(40, 40), material=m
    )


MONO = ("mono", [(mono(0.5, 0.5, 40.0), np.asarray(ds.render(mono(0.6, 0.7, 25.0))))], SPEC)


def dim(**kw):
    """A view whose highlight stays below the clamp, for scenes whose image is not the
    clamped sum pixel by pixel (the lean solve's residuals from the model there)."""

    def scene(shininess):
        m = ds.Material(diffuse=(0.4, 0.3, 0.2), specular=(0.4, 0.35, 0.3), shininess=shininess)
        return ds.Scene(
            viewport=ds.Viewport(40, 40),
            material=m,
            lights=[ds.Light(position=(1.0, 1.0, 1.0, 0.0))],
            **kw,
        )

    return [(scene(40.0), np.asarray(ds.render(scene(25.0))))]


OTHERS = [
    ("mesh, smooth", dim(geometry=ds.GlutSphere(1.0, 20, 16)), SPEC),
    ("footprints", dim(geometry=ds.Sphere(), samples_per_pixel=4), SPEC),
]


@pytest.mark.parametrize(
    "case", [*CASES, MONO, *OTHERS], ids=[*IDS, "mono", *(c[0] for c in OTHERS)]
)
def test_the_summary_from_the_lean_solves_columns_is_the_models_own(case, monkeypatch):
    """At the lean solve's result the report's reductions come from the columns the solve
    holds (``_lean.tangents_at``), not from the lighting model's tangents evaluated
    again: they must be those tangents (forward mode through the whole model,
    ``_problem.tangents``), and the summary the same. The targets get noise but where
    they are saturated (left out, as the clamp acts there), so that the residuals are
    not rounding and the sums they make can be compared."""
    _, views, free = case
    rng = np.random.default_rng(3)
    views = [(s, np.where(t < 1, t + rng.normal(0.0, 2e-3, t.shape), t)) for s, t in views]
    seen = []
    real = _engine._summarize_lean
    monkeypatch.setattr(_engine, "_summarize_lean", lambda *a: seen.append(a) or real(*a))
    r = ds.fit(views, free, separable=True)  # a mesh too (by default, per vertex)
    assert len(seen) == 1 and r.status == "successful" and r.method == "separable"
    theta, problem, at = seen[0]
    mine = _lean.tangents_at(problem, *at)
    model = _problem.tangents(jnp.asarray(theta), problem)
    assert mine.columns == model.columns or problem.views[0].target.shape[-1] == 1
    # The residuals: image less target, both of order 1, summed in another order (a
    # few units in the last place of 1).
    np.testing.assert_allclose(mine.r, model.r, rtol=1e-12, atol=1e-14)
    scale = float(jnp.max(jnp.abs(model.T)))
    np.testing.assert_allclose(mine.T, model.T, rtol=1e-10, atol=1e-12 * scale)
    lean, general = real(theta, problem, at), _report._summarize(theta, problem)
    for name in ("n", "rss", "finite", "moran"):
        np.testing.assert_allclose(getattr(lean, name), getattr(general, name), rtol=1e-10)
    np.testing.assert_allclose(
        lean.R.T @ lean.R, general.R.T @ general.R, rtol=1e-9, atol=1e-12 * scale**2
    )


def test_where_the_clamp_acts_at_the_solution_the_plain_solve_finishes(monkeypatch):
    """A highlight clipped at 1 and kept in the fit: the unclamped image overshoots it, so
    the closed form does not hold there. The lean solve must say so from the clamped sum
    of its unclamped image, as the lighting model's own clamped residuals do, and the fit
    go on with the plain solve, to the same result as without the lean solve."""
    truth = sphere(shininess=25.0, specular=(1.0, 1.0, 1.0), diffuse=(0.7, 0.5, 0.4))
    views = [(sphere(shininess=40.0), np.asarray(ds.render(truth)))]
    assert np.max(views[0][1]) == 1.0  # the clamp acts
    seen = []
    real = _engine._solve_lean
    monkeypatch.setattr(_engine, "_solve_lean", lambda *a: seen.append(a) or real(*a))
    lean = ds.fit(views, SPEC, exclude_saturated=False)
    assert seen and _lean._clamps_the_sum(seen[0][0])
    monkeypatch.setattr(_engine, "lean_applies", lambda *a: False)
    general = ds.fit(views, SPEC, exclude_saturated=False)
    assert lean.method == general.method == "separable, then plain"
    assert lean.status == general.status == "successful"
    np.testing.assert_allclose(lean.values, general.values, rtol=1e-9)


def test_the_bases_share_their_channels_only_under_gray_lights(monkeypatch):
    white = sphere(shininess=40.0, diffuse=(0.5, 0.5, 0.5))
    target = np.asarray(ds.render(sphere()))
    (problem, u0, _, _, shared), _ = captured(
        [(white, np.clip(target, 0, 0.99))], SPEC, monkeypatch
    )
    assert shared
    un = _nonlinear_start(problem, u0)
    one = _lean.reduced(un, (problem, _lean.constants(problem, un, True)))
    per_channel = _lean.reduced(un, (problem, _lean.constants(problem, un, False)))
    for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(per_channel), strict=True):
        x = np.asarray(x)  # a shared basis (N,) against the same one per channel (N, C)
        x = np.broadcast_to(x[:, None], np.shape(y)) if x.ndim < np.ndim(y) else x
        np.testing.assert_allclose(x, y, rtol=1e-10)
    _, views, free = CASES[1]  # a colored light
    (problem, *_), _ = captured(views, free, monkeypatch)
    assert not _lean.shares_channels(problem)


def test_a_lean_solve_that_fails_hands_over_to_the_general_one(monkeypatch):
    """A step limit ends the lean solve as it would the general one (no second solve);
    a failure (here injected: a result that is not finite) hands over to the general
    solve, from the start."""
    views = [(sphere(size=40, shininess=40.0), np.asarray(ds.render(sphere(size=40))))]
    calls = []
    real = _engine._solve_separable
    monkeypatch.setattr(_engine, "_solve_separable", lambda *a: calls.append(a) or real(*a))
    r = ds.fit(views, SPEC, max_steps=2)
    assert calls == [] and r.status == "nonlinear_max_steps_reached" and r.steps == 2
    lean = _engine.lean_solve

    def failing(*args):
        theta, _, steps, valid, rss, at = lean(*args)
        return theta * jnp.nan, optx.RESULTS.nonfinite, steps, valid & False, rss, at

    monkeypatch.setattr(_engine, "lean_solve", failing)
    r = ds.fit(views, SPEC, max_steps=41)  # a new program, traced with the failure
    assert len(calls) == 1 and r.status == "successful"
    np.testing.assert_allclose(r.values, [0.6, 0.4, 0.3, 0.7, 0.6, 0.5, 25.0], rtol=1e-8)


def quadratic(y, args):
    """A convex quadratic with its minimum at ``args``, gradient and Hessian included."""
    A = jnp.array([[3.0, 1.0], [1.0, 2.0]])
    d = y - args
    return d @ A @ d, (2 * A @ d, 2 * A, jnp.zeros(1))


@pytest.mark.parametrize("target", [(0.5, 2.0), (-1.0, 2.0)])
def test_reduced_newton_ends_on_the_minimum_or_exactly_on_the_bound(target):
    sol = optx.minimise(
        quadratic,
        _lean.ReducedGaussNewton(rtol=1e-12, atol=1e-14),
        jnp.array([3.0, 3.0]),
        jnp.asarray(target),
        {"lower": jnp.zeros(2)},
        has_aux=True,
        max_steps=50,
        throw=False,
    )
    assert sol.result == optx.RESULTS.successful
    if target[0] > 0:
        np.testing.assert_allclose(sol.value, target, rtol=1e-12)
    else:
        # On the bound x = 0, the other coordinate minimizes along it: 2 - 1/2.
        assert float(sol.value[0]) == 0.0
        np.testing.assert_allclose(sol.value[1], 1.5, rtol=1e-10)


def test_a_mono_fit_whose_attenuation_moves_the_fixed_rest(monkeypatch):
    """One channel shares its bases trivially, but a light's attenuation changes the fixed
    rest too (the light's parts whose material color is not free: here its ambient times
    the material's), so the target less that rest varies with the nonlinear parameters
    and the bases cannot be taken as shared (``ds.fit`` raised on such a mono scene: the
    solve stacked the shared bases with the per-channel rest)."""

    def scene(diffuse, specular, shininess, emission, attenuation):
        return ds.Scene(
            viewport=ds.Viewport(40, 40),
            geometry=ds.Sphere(),
            channels="mono",
            lights=[
                ds.Light(
                    position=(1.5, 1.5, 2.5, 1.0),
                    ambient=0.3,
                    linear_attenuation=attenuation,
                )
            ],
            material=ds.Material(
                diffuse=diffuse,
                specular=specular,
                shininess=shininess,
                emission=emission,
                ambient=0.2,
            ),
        )

    truth = [0.5, 0.4, 20.0, 0.05, 0.15]
    free = SPEC + ",material.emission,lights[0].linear_attenuation"
    views = [(scene(0.4, 0.5, 30.0, 0.1, 0.1), np.asarray(ds.render(scene(*truth))))]
    (problem, *_, shared), lean = captured(views, free, monkeypatch)
    assert len(problem.linear) in _lean.varying_columns(problem)  # the rest moves
    assert not shared
    monkeypatch.setattr(_engine, "lean_applies", lambda *a: False)
    general = ds.fit(views, free)
    assert lean.status == general.status == "successful"
    for r in (lean, general):
        np.testing.assert_allclose(r.values, truth, rtol=1e-8)
