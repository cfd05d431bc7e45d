"""Meshes lit per vertex, solved per vertex (``diffshade._reduce``): the reduced residuals
against the pixel residuals they stand for, and fits with and without them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
import diffshade._fit as fit_module
from diffshade._fit import _prepare_view
from diffshade._params import initial, resolve
from diffshade._problem import _Problem, _residuals
from diffshade._reduce import _factor
from tests.test_mesh import lit_scene

FREE = ("material.diffuse", "material.specular", "material.shininess")


def lit(shade_model="smooth", geometry=None, **kw):
    """test_mesh's two-light glut sphere (48x48)."""
    return lit_scene(shade_model, geometry, **kw)


MOVED = np.eye(4)
MOVED[2, 3] = -3.0  # 3 units in front of the eye: perspective-correct weights
CLIPPED = ds.Ortho(-1.5, 1.5, -1.5, 1.5, -0.4, 10.0)  # the front cap clipped: insides seen
CASES = {
    "smooth": lit(),
    "flat": lit("flat"),
    "two-sided": lit(
        projection=CLIPPED,
        back_material=ds.Material(diffuse=(0.1, 0.7, 0.2), specular=(0.2, 0.2, 0.2)),
        light_model=ds.LightModel(two_side=True),
    ),
    # pixel centres just outside their triangle: barycentric weights down to -7e-4
    "lecture-128": ds.lecture_scene(viewport=ds.Viewport(128, 128)),
    "frustum": lit(projection=ds.Frustum(-0.5, 0.5, -0.5, 0.5, 1.0, 10.0), modelview=MOVED),
}


def _view(scene, seed=0, weighted=True):
    """The view of a noisy target with random per-channel weights (some zero)."""
    rng = np.random.default_rng(seed)
    shape = (scene.viewport.height, scene.viewport.width, 3)
    image = np.asarray(ds.render(scene)) + rng.normal(0, 0.01, shape)
    weight = rng.uniform(0, 2, shape) * (rng.uniform(size=shape) > 0.1)
    view = ds.View(scene, image, weight if weighted else None)
    v, *_ = _prepare_view(0, view, jnp.float64, exclude_saturated=False, srgb=False)
    return v


@pytest.mark.parametrize("name", list(CASES))
def test_reduced_residuals_have_the_pixels_normal_equations(name):
    """Against the pixel residuals (the full shading stage): the same sum of squares but
    for a constant, the same J^T J and J^T r, at the truth and away from it."""
    scene = CASES[name]
    v = _view(scene)
    assert v.reduced is not None
    free = FREE + (("lights[1].linear_attenuation",) if len(scene.lights) > 1 else ())
    params = resolve(scene, free)
    problem = _Problem(views=(v,), params=params, linear=())
    theta0 = jnp.asarray(initial(scene, params))
    rng = np.random.default_rng(1)
    consts = []
    for theta in (theta0, theta0 * jnp.asarray(rng.uniform(0.6, 1.5, theta0.shape))):
        J, r = jax.jacfwd(lambda t: (_residuals(t, problem),) * 2, has_aux=True)(theta)
        per_vertex = lambda t: (_residuals(t, problem, reduced=True),) * 2  # noqa: E731
        Jr, rr = jax.jacfwd(per_vertex, has_aux=True)(theta)
        assert rr.size < r.size / 10
        scale = float(np.max(np.abs(J.T @ J)))
        np.testing.assert_allclose(Jr.T @ Jr, J.T @ J, atol=1e-10 * scale)
        np.testing.assert_allclose(Jr.T @ rr, J.T @ r, atol=1e-10 * scale)
        consts.append(float(r @ r - rr @ rr))
    assert abs(consts[0] - consts[1]) < 1e-10 * float(r @ r)


def test_views_that_are_not_linear_in_vertex_colors_are_not_reduced():
    """Per-pixel lighting, a separate specular color summed and clamped per pixel, and
    footprints keep the pixel residuals."""
    assert _view(lit("phong")).reduced is None
    separate = lit(light_model=ds.LightModel(color_control="separate_specular_color"))
    assert _view(separate).reduced is None
    assert _view(lit(samples_per_pixel=4)).reduced is None
    # nor a mesh whose visible vertices are many next to its pixels (where the dense
    # per-vertex product would cost more than the pixels' interpolation)
    assert _view(lit(geometry=ds.GlutSphere(1.0, 40, 32))).reduced is None
    # nor a view whose pixels all have weight 0 (an all-NaN target)
    empty = ds.View(lit(), np.full((48, 48, 3), np.nan))
    assert _prepare_view(0, empty, jnp.float64, False, False)[0].reduced is None


def test_the_demo_fit_per_vertex_matches_the_pixel_solve(monkeypatch):
    """The demo's problem (glut sphere, smooth, a highlight that saturates its vertices):
    per vertex it ends where the pixel solve does (1e-9), in at most 15 steps."""
    truth = ds.lecture_scene(viewport=ds.Viewport(128, 128))
    image = np.asarray(ds.render(truth))
    free = ("material.diffuse", "material.specular", "material.shininess")
    material = ds.Material(diffuse=(0.7, 0.35, 0.6), specular=(0.6, 0.8, 1.3), shininess=40.0)
    start = ds.lecture_scene(viewport=ds.Viewport(128, 128), material=material)
    fast = ds.fit((start, image), free)
    assert fast.method == "plain" and fast.status == "successful" and fast.steps <= 15
    monkeypatch.setattr(fit_module, "reduce_view", lambda *a, **k: None)
    pixels = ds.fit((start, image), free, separable=False)
    np.testing.assert_allclose(fast.values, pixels.values, rtol=1e-9)
    np.testing.assert_allclose(fast.errors, pixels.errors, rtol=1e-6)
    np.testing.assert_allclose(fast.values[-1], 25.0, rtol=1e-9)


@pytest.mark.parametrize("rank", [5, 3])
def test_factor_of_a_full_and_a_rank_deficient_normal_matrix(rank):
    """R^T R = G and R^T q = b for b in the range of G, q^T q = b^T G^+ b: through the
    Cholesky factor (rank 5) and the eigendecomposition (rank 3 of 5; one slot unseen)."""
    rng = np.random.default_rng(rank)
    B = np.zeros((8, 6))
    B[:, :5] = rng.normal(size=(8, rank)) @ rng.normal(size=(rank, 5))  # slot 5 unseen
    G = B.T @ B
    b = B.T @ rng.normal(size=8)
    R, solve = _factor(G)
    q = solve(b)
    assert R.shape == (rank, 6) and not R[:, 5].any()
    np.testing.assert_allclose(R.T @ R, G, atol=1e-10)
    np.testing.assert_allclose(R.T @ q, b, atol=1e-10)
    np.testing.assert_allclose(q @ q, b @ np.linalg.pinv(G) @ b, rtol=1e-8)
