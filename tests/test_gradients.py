"""Gradient checks in float64: every differentiable leaf, forward and reverse mode, against
central differences at many random points; finite gradients at every kink of the model.

JAX compiles once per static configuration, so random points are vmapped under one
compile rather than parametrized into hundreds of compiles.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from jax.test_util import check_grads

import diffshade as ds
from tests.helpers import LIGHT_KINDS, SPECULAR_MODELS, central_difference

jax.config.update("jax_enable_x64", True)

N_POINTS = 64  # random parameter points per configuration


def lighting_params(scene: ds.Scene):
    """The lighting leaves (material, lights, light model) as one flat vector, and back."""
    part = (scene.material, scene.lights, scene.light_model)
    params, static = eqx.partition(part, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)

    def build(x):
        m, lights, lm = eqx.combine(unravel(x), static)
        return eqx.tree_at(lambda s: (s.material, s.lights, s.light_model), scene, (m, lights, lm))

    return flat, build


def leaf_names(scene: ds.Scene) -> list[str]:
    part = (scene.material, scene.lights, scene.light_model)
    params, _ = eqx.partition(part, eqx.is_inexact_array)
    names = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        key = jax.tree_util.keystr(path)
        names += [key] if np.ndim(leaf) == 0 else [f"{key}[{k}]" for k in range(np.size(leaf))]
    return names


def expected_dead(name: str, light: ds.Light) -> bool:
    """Leaves whose gradient is zero by the model: alpha, a position's w, a spot's
    parameters without a cone, attenuation of a directional light."""
    if name.endswith("[3]") and any(c in name for c in ("ambient", "diffuse", "specular", "emiss")):
        return True
    if name.endswith("position[3]"):  # w: divided out for a positional light
        return not light.positional
    if not light.spotlight and ("spot_direction" in name or "spot_exponent" in name):
        return True
    return not light.positional and "attenuation" in name


def base_scene(kind: str, specular_model: str, **kw) -> ds.Scene:
    light = ds.Light(
        diffuse=(0.9, 0.7, 0.5),
        specular=(1.0, 0.9, 0.8),
        ambient=(0.1, 0.2, 0.3),
        **LIGHT_KINDS[kind],
    )
    m = ds.Material(
        ambient=(0.3, 0.2, 0.1),
        diffuse=(0.5, 0.4, 0.6),
        specular=(0.7, 0.5, 0.3),
        emission=(0.05, 0.02, 0.01),
        shininess=12.0,
    )
    return ds.Scene(
        lights=[light],
        material=m,
        specular_model=specular_model,
        clamp=False,
        light_model=ds.LightModel(ambient=(0.2, 0.1, 0.3), local_viewer=kind == "spot"),
        **kw,
    )


def random_params(rng, x0: np.ndarray, scene: ds.Scene, n: int) -> np.ndarray:
    """Random points of the parameter space inside the valid ranges: colors in
    (0.05, 1.5), shininess in (0.5, 80), attenuation in (0.05, 0.6), spot exponent in
    (0.5, 6); light positions (not w) and spot directions moved by up to 0.2."""
    xs = np.repeat(x0[None], n, axis=0)
    for j, name in enumerate(leaf_names(scene)):
        if "shininess" in name:
            xs[:, j] = rng.uniform(0.5, 80.0, n)
        elif "attenuation" in name:
            xs[:, j] = rng.uniform(0.05, 0.6, n)
        elif "spot_exponent" in name:
            xs[:, j] = rng.uniform(0.5, 6.0, n)
        elif "position" in name or "spot_direction" in name:
            if not name.endswith("position[3]"):
                xs[:, j] += rng.uniform(-0.2, 0.2, n)
        else:
            xs[:, j] = rng.uniform(0.05, 1.5, n)
    return xs


NORMALS = np.array([[0.1, 0.2, 0.95], [-0.3, 0.4, 0.85], [0.35, -0.1, 0.9]])
NORMALS = NORMALS / np.linalg.norm(NORMALS, axis=1, keepdims=True)
POINTS = NORMALS + np.array([0.0, 0.0, -3.0])  # on a unit sphere in front of the eye


def away_from_kinks(scene: ds.Scene, P, n, margin=0.05) -> bool:
    """n.L, n.H (or R.V) and the spot cosine all at least `margin` from their kinks."""
    light = scene.lights[0]
    pos = np.asarray(light.position)
    L = pos[:3] / pos[3] - P if light.positional else np.broadcast_to(pos[:3], P.shape)
    L = L / np.linalg.norm(L, axis=-1, keepdims=True)
    V = (
        -P / np.linalg.norm(P, axis=-1, keepdims=True)
        if scene.light_model.local_viewer
        else np.array([0, 0, 1.0])
    )
    if np.any(np.sum(n * L, -1) < margin):
        return False
    H = L + V
    H = H / np.linalg.norm(H, axis=-1, keepdims=True)
    if np.any(np.sum(n * H, -1) < margin):
        return False
    R = -L + 2 * np.sum(L * n, -1, keepdims=True) * n
    if scene.specular_model == "phong" and np.any(np.sum(R * V, -1) < margin):
        return False
    if light.spotlight:
        S = np.asarray(light.spot_direction)
        c = -(L @ (S / np.linalg.norm(S)))
        if np.any(np.abs(c - np.cos(np.radians(light.spot_cutoff))) < margin) or np.any(c < margin):
            return False
    return True


@pytest.mark.parametrize("specular_model", SPECULAR_MODELS)
@pytest.mark.parametrize("kind", sorted(LIGHT_KINDS))
def test_lighting_gradients_random_points(kind, specular_model):
    scene = base_scene(kind, specular_model)
    x0, build = lighting_params(scene)

    def f(x):
        return ds.lighting(build(x), POINTS, NORMALS).reshape(-1)

    rng = np.random.default_rng([sorted(LIGHT_KINDS).index(kind), len(specular_model)])
    xs = random_params(rng, np.asarray(x0), scene, 4 * N_POINTS)
    xs = np.array([x for x in xs if away_from_kinks(build(jnp.asarray(x)), POINTS, NORMALS)])
    assert len(xs) >= N_POINTS // 2, "too few random points away from the kinks"
    xs = jnp.asarray(xs[:N_POINTS])
    jf, jr, fd = jax.jit(  # one program for the three
        jax.vmap(lambda x: (jax.jacfwd(f)(x), jax.jacrev(f)(x), central_difference(f, x, 1e-6)))
    )(xs)
    np.testing.assert_allclose(jf, jr, rtol=1e-11, atol=1e-12)
    scale = np.maximum(1.0, np.abs(np.asarray(jf)))
    err = np.abs(np.asarray(jf) - np.asarray(fd)) / scale
    assert err.max() < 1e-6, (
        f"forward-mode Jacobian vs central differences: max error {err.max():.2e}"
    )
    # Every leaf the model lets matter has a nonzero gradient somewhere, and no other.
    names = leaf_names(scene)
    dead = {names[j] for j in range(len(names)) if np.all(np.asarray(jf)[:, :, j] == 0)}
    assert dead == {nm for nm in names if expected_dead(nm, scene.lights[0])}
    # JAX's own checker (check_grads) is not run here: forward mode against reverse mode
    # (1e-11) and against central differences (1e-6) at every point is what it checks,
    # at fewer points and a looser tolerance; its programs were a fifth of the suite's
    # gradient-test compile time. The image, mesh and footprint gradient tests run it.


@pytest.mark.parametrize("kind", sorted(LIGHT_KINDS))
def test_image_gradients_away_from_kinks(kind):
    """Gradients of a small rendered image, over the pixels whose lighting is away from
    the kinks (a whole image straddles the terminator somewhere)."""
    mv = np.eye(4)
    mv[2, 3] = -3.0  # in front of the eye, for the local viewer
    scene = base_scene(kind, "blinn", viewport=ds.Viewport(14, 14), modelview=mv)
    x0, build = lighting_params(scene)
    fr = ds.fragments(scene)
    P = np.stack([np.asarray(c) for c in fr.position], -1)
    n = np.stack([np.asarray(c) for c in fr.normal], -1)
    keep = np.array(
        [
            bool(c) and away_from_kinks(scene, P[i : i + 1], n[i : i + 1], 0.05)
            for i, c in enumerate(np.asarray(fr.covered))
        ]
    )
    assert keep.sum() >= 20
    idx = np.flatnonzero(keep)

    def f(x):
        return ds.shade(build(x), fr).reshape(-1, 3)[idx].reshape(-1)

    rng = np.random.default_rng(7)
    xs = random_params(rng, np.asarray(x0), scene, 8)
    fixed = [j for j, nm in enumerate(leaf_names(scene)) if "position" in nm or "spot_dir" in nm]
    xs[:, fixed] = np.asarray(x0)[fixed]  # keep the pixels' kink-free selection valid
    f = jax.jit(f)  # check_grads's evaluations and derivatives as programs, not op by op
    for x in jnp.asarray(xs[:4]):
        check_grads(f, (x,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_gradient_wrt_every_scene_leaf_is_finite():
    """Camera, geometry and modelview leaves get zero gradients (the geometry stage is not
    differentiated), never NaN; lighting leaves get nonzero ones."""
    scene = ds.Scene(
        viewport=ds.Viewport(12, 12),
        lights=[
            ds.Light(
                position=(1, 1, 1, 1),
                linear_attenuation=0.1,
                spot_cutoff=60.0,
                spot_direction=(-1, -1, -1),
            )
        ],
        material=ds.Material(specular=(1, 1, 1), shininess=5.0),
        projection=ds.Perspective(50.0, 1.0, 1.0, 10.0),
        modelview=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -4], [0, 0, 0, 1]],
    )

    def loss(s):
        return jnp.sum(ds.render(s) ** 2)

    for g in (eqx.filter_grad(loss)(scene),):
        leaves = jax.tree.leaves(eqx.filter(g, eqx.is_inexact_array))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in leaves)
        assert float(jnp.abs(g.material.diffuse).sum()) > 0
        assert float(jnp.abs(g.projection.fovy)) == 0 and float(jnp.abs(g.modelview).sum()) == 0
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    jf = jax.jacfwd(lambda x: ds.render(eqx.combine(unravel(x), static)).reshape(-1))(flat)
    assert np.all(np.isfinite(np.asarray(jf)))


# ----------------------------------------------------------------------------- kinks


def kink_cases():
    """(name, scene, points, normals) at the kinks of the model."""
    s45 = (1.0, 0.0, -1.0)  # n.H = 0 exactly (products of 1s); with 2^-0.5 rounding left 1e-17
    mat = lambda s: ds.Material(specular=(1, 1, 1), diffuse=(0.5, 0.5, 0.5), shininess=s)  # noqa: E731
    cases = []
    for s in (0.0, 0.5, 1.0, 25.0):
        # n.L = 0 exactly: light perpendicular to the normal
        cases.append(
            (
                f"n.L=0,s={s}",
                ds.Scene(lights=[ds.Light(position=(1, 0, 0, 0))], material=mat(s)),
                [0, 0, 0],
                [0, 0, 1],
            )
        )
        # n.H = 0 with n.L > 0: L = x, V = z, H = (x + z)/sqrt2, n = x - z (not unit)
        cases.append(
            (
                f"n.H=0,s={s}",
                ds.Scene(lights=[ds.Light(position=(1, 0, 0, 0))], material=mat(s)),
                [0, 0, 0],
                s45,
            )
        )
        # R.V = 0 for the mirror model: L = n = x, so R = x, perpendicular to V = z
        cases.append(
            (
                f"R.V=0,s={s}",
                ds.Scene(
                    lights=[ds.Light(position=(1, 0, 0, 0))],
                    material=mat(s),
                    specular_model="phong",
                ),
                [0, 0, 0],
                [1, 0, 0],
            )
        )
        # grazing light
        cases.append(
            (
                f"grazing,s={s}",
                ds.Scene(lights=[ds.Light(position=(1, 0, 1e-9, 0))], material=mat(s)),
                [0, 0, 0],
                [0, 0, 1],
            )
        )
        # light exactly at the point: zero-length L, zero distance
        cases.append(
            (
                f"light-at-point,s={s}",
                ds.Scene(
                    lights=[ds.Light(position=(0, 0, 0, 1), linear_attenuation=1.0)],
                    material=mat(s),
                ),
                [0, 0, 0],
                [0, 0, 1],
            )
        )
        # L + V = 0: zero-length half vector (light straight behind, normal facing it)
        cases.append(
            (
                f"H=0,s={s}",
                ds.Scene(lights=[ds.Light(position=(0, 0, -1, 0))], material=mat(s)),
                [0, 0, 0],
                [0, 0, -1],
            )
        )
        # zero normal
        cases.append(
            (
                f"n=0,s={s}",
                ds.Scene(
                    lights=[ds.Light(position=(1, 1, 1, 0))],
                    material=mat(s),
                    specular_model="phong",
                ),
                [0, 0, 0],
                [0, 0, 0],
            )
        )
        # local viewer with the point at the eye
        cases.append(
            (
                f"P=eye,s={s}",
                ds.Scene(
                    lights=[ds.Light(position=(0, 0, 1, 0))],
                    material=mat(s),
                    light_model=ds.LightModel(local_viewer=True),
                ),
                [0, 0, 0],
                [0, 0, 1],
            )
        )
    for e in (0.0, 0.5, 2.0):
        # exactly on the spot cone (cutoff 90), and inside with -L.S = 0 base
        cases.append(
            (
                f"cone-edge,e={e}",
                ds.Scene(
                    lights=[
                        ds.Light(
                            position=(0, 0, 0, 1),
                            spot_direction=(1, 0, 0),
                            spot_cutoff=90.0,
                            spot_exponent=e,
                        )
                    ],
                    material=mat(1.0),
                ),
                [0, 0, -1],
                [0, 0, 1],
            )
        )
        cases.append(
            (
                f"cone-axis,e={e}",
                ds.Scene(
                    lights=[
                        ds.Light(
                            position=(0, 0, 2, 1),
                            spot_direction=(0, 0, -1),
                            spot_cutoff=0.0,
                            spot_exponent=e,
                        )
                    ],
                    material=mat(1.0),
                ),
                [0, 0, 0],
                [0, 0, 1],
            )
        )
    return cases


CASES = kink_cases()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_gradients_finite_at_kinks(case):
    _, scene, P, n = case
    x0, build = lighting_params(scene)
    P, n = np.asarray([P], float), np.asarray([n], float)

    def f(x):
        return ds.lighting(build(x), P, n).reshape(-1)

    value = f(x0)
    jf, jr = jax.jacfwd(f)(x0), jax.jacrev(f)(x0)
    assert np.all(np.isfinite(np.asarray(value)))
    assert np.all(np.isfinite(np.asarray(jf))), "forward mode"
    assert np.all(np.isfinite(np.asarray(jr))), "reverse mode"
    np.testing.assert_allclose(jf, jr, atol=1e-12)
    # Also with respect to the points and normals themselves.
    gp = jax.jacfwd(lambda p: ds.lighting(scene, p, n).reshape(-1))(jnp.asarray(P))
    gn = jax.jacrev(lambda m: ds.lighting(scene, P, m).reshape(-1))(jnp.asarray(n))
    assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gn)))


def test_gradients_finite_at_the_silhouette():
    """Pixel centers exactly on the silhouette (normal perpendicular to the view)."""
    scene = ds.Scene(
        viewport=ds.Viewport(2, 1),
        geometry=ds.Sphere(0.5),
        projection=ds.Ortho(-1, 1, -1, 1, -10, 10),
        lights=[ds.Light(position=(0, 0, 1, 0))],
        material=ds.Material(specular=(1, 1, 1), shininess=0.5),
    )
    fr = ds.fragments(scene)
    assert np.all(np.asarray(fr.covered))
    np.testing.assert_allclose(np.abs(np.asarray(fr.normal.x)), 1.0)
    params, static = eqx.partition(scene, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    f = lambda x: ds.render(eqx.combine(unravel(x), static)).reshape(-1)  # noqa: E731
    assert np.all(np.isfinite(np.asarray(jax.jacfwd(f)(flat))))
    assert np.all(np.isfinite(np.asarray(jax.jacrev(f)(flat))))
