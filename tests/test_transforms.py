"""jit, vmap and grad agree with eager evaluation."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds


def scene():
    return ds.Scene(
        viewport=ds.Viewport(20, 16),
        lights=[
            ds.Light(position=(1, 1, 1, 0)),
            ds.Light(
                position=(-1, 2, 2, 1),
                diffuse=(0.4, 0.5, 0.6),
                specular=(1, 1, 1),
                quadratic_attenuation=0.1,
                spot_cutoff=45.0,
                spot_direction=(0.3, -0.6, -0.6),
                spot_exponent=2.0,
            ),
        ],
        material=ds.Material(diffuse=(0.6, 0.3, 0.2), specular=(1, 1, 1), shininess=30.0),
    )


def loss(s):
    return jnp.sum(ds.render(s) ** 2)


def test_jit_matches_eager():
    s = scene()
    jitted = np.asarray(ds.render(s))
    with jax.disable_jit():
        eager = np.asarray(ds.render(s))
    np.testing.assert_allclose(jitted, eager, rtol=1e-13, atol=1e-14)


def test_grad_under_jit_matches_eager():
    s = scene()
    g_jit = eqx.filter_jit(eqx.filter_grad(loss))(s)
    with jax.disable_jit():
        g_eager = eqx.filter_grad(loss)(s)
    for a, b in zip(jax.tree.leaves(g_jit), jax.tree.leaves(g_eager), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


def test_vmap_matches_a_loop():
    s = scene()
    diffuse = jnp.array([[0.1, 0.2, 0.3, 1.0], [0.9, 0.5, 0.1, 1.0], [0.4, 0.4, 0.4, 1.0]])
    shin = jnp.array([1.0, 10.0, 100.0])

    def one(d, sh):
        return ds.render(
            eqx.tree_at(lambda t: (t.material.diffuse, t.material.shininess), s, (d, sh))
        )

    batched = jax.vmap(one)(diffuse, shin)
    for i in range(3):
        np.testing.assert_allclose(batched[i], one(diffuse[i], shin[i]), rtol=1e-13, atol=1e-14)


def test_jvp_matches_grad():
    s = scene()
    tangent = jax.tree.map(jnp.ones_like, eqx.filter(s.material, eqx.is_inexact_array))

    def f(m):
        return loss(eqx.tree_at(lambda t: t.material, s, m))

    _, jvp = eqx.filter_jvp(f, (s.material,), (tangent,))
    g = eqx.filter_grad(f)(s.material)
    dot = sum(
        jnp.sum(a * b) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(tangent), strict=True)
    )
    np.testing.assert_allclose(jvp, dot, rtol=1e-11)
