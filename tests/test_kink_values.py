"""Gradient values at the kinks of the lighting model, in float64.

At a kink a function has two one-sided derivatives, and the code documents which one
it returns. Each case below sits exactly on a kink, and for every output and every
lighting leaf (and the point and normal, for ``ds.lighting``) the derivative is
compared with the forward difference ``(f(x + h) - f(x)) / h`` and the backward
difference ``(f(x) - f(x - h)) / h``, whichever have their step on the side of the
kink whose branch the documented convention follows (the test says which):

- a step that crosses no kink (the leaf does not move it, or moves it towards that
  side): both differences must agree with the derivative;
- a step that crosses to the other side: the derivative must equal the difference of
  the step that stays;
- steps that leave that side both ways (along the edge of a spot cone, which is
  convex): the derivative must equal central differences of that branch just inside.

The conventions:

  ``max(x, 0)`` at 0 (``_safe.positive``): the side x < 0 (derivative 0);
  ``max(x, 0) ** s`` at 0 (``_safe.pow_clamped``): the side x < 0 (derivative 0, where
  the other side's is infinite for s < 1); its derivative with respect to ``s`` at
  ``x = 0`` is 0, although ``0 ** s`` jumps from 1 to 0 as s leaves 0 (``0 ** 0 = 1``);
  ``f_i`` (the highlight is on only where ``n.L > 0``): the side ``n.L < 0``;
  the spot cone includes its edge (``-L.S >= cos(cutoff)``): the inside;
  ``clamp01`` at 1: the inside, ``c < 1`` (derivative 1, never halved).

Forward mode is checked everywhere. Reverse mode, the transpose of the same
linearization (the shading path has no custom derivative rules), is compared with it
where that is cheap to compile: the directional-light cases and GL_SMOOTH.

Each kink is located by a formula written out here (``n.L``, ``n.H``, ``R.V``, the
spot cosine, the unclamped color), not by the implementation. Cases that share a
program (the same static switches) share one compile.
"""

from __future__ import annotations

import functools
import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.flatten_util import ravel_pytree

import diffshade as ds

jax.config.update("jax_enable_x64", True)

H = 1e-7  # the finite-difference step
# |derivative - difference| / max(1, |derivative|). Measured at most 4.2e-7 (the spot
# cases; 2.4e-8 to 1.1e-7 in the others): the truncation error h f''/2 of one-sided
# differences (round-off is about 2e-9).
TOL = 2e-6
AT_KINK = 1e-12  # |kink quantity| at or below this: the case sits on that kink
SIDE_NOISE = 1e-15  # a step's kink quantity this far on the other side is rounding
DELTA, H_IN = 1e-8, 1e-6  # how far inside, and the central differences' step there
BELOW, ABOVE = -1, +1  # the side whose one-sided derivative the convention returns


def normalized(v):
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


# ------------------------------------------------------------------- parameter vectors


class Leaves:
    """The lighting leaves of scenes that share one program, as flat vectors.

    ``x`` is the material's, the lights' and the light model's inexact leaves, then
    (with ``points``) the point and the normal given to ``ds.lighting``."""

    def __init__(self, scenes, points=None, normals=None):
        self.template = scenes[0]
        params, self.static = eqx.partition(self.part(scenes[0]), eqx.is_inexact_array)
        flat, self.unravel = ravel_pytree(params)
        self.k = flat.shape[0]
        self.names = self._names(params)
        rows = []
        for s in scenes:
            p, static = eqx.partition(self.part(s), eqx.is_inexact_array)
            assert eqx.tree_equal(static, self.static), "the cases of a group share a program"
            rows.append(np.asarray(ravel_pytree(p)[0]))
        x = np.stack(rows)
        if points is not None:
            x = np.concatenate([x, np.asarray(points, float), np.asarray(normals, float)], 1)
            self.names += [f"P[{i}]" for i in range(3)] + [f"n[{i}]" for i in range(3)]
        self.x = jnp.asarray(x)

    @staticmethod
    def part(s: ds.Scene):
        return (s.material, s.lights, s.light_model)

    @staticmethod
    def _names(params) -> list[str]:
        names = []
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
            key = jax.tree_util.keystr(path)
            key = key.replace("[0].", "material.", 1) if key.startswith("[0].") else key
            key = re.sub(r"^\[1\]\[(\d+)\]\.", r"light\1.", key).replace("[2].", "light_model.", 1)
            names += [key] if np.ndim(leaf) == 0 else [f"{key}[{i}]" for i in range(leaf.size)]
        return names

    def parts(self, x):
        """(material, light 0, light model, P, n) at ``x``."""
        m, lights, lm = eqx.combine(self.unravel(x[: self.k]), self.static)
        return m, lights[0], lm, x[self.k : self.k + 3], x[self.k + 3 : self.k + 6]

    def lights(self, x):
        return eqx.combine(self.unravel(x[: self.k]), self.static)[1]

    def scene(self, x) -> ds.Scene:
        m, lights, lm = eqx.combine(self.unravel(x[: self.k]), self.static)
        return eqx.tree_at(
            lambda s: (s.material, s.lights, s.light_model), self.template, (m, lights, lm)
        )


def steps(x, h):
    """``x``, then ``x + h e_j`` and ``x - h e_j`` for every leaf j: ``(1 + 2 leaves, leaves)``."""
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    return jnp.concatenate([x[None], x + h * eye, x - h * eye])


def locate(kinks, X, h):
    """The kink quantities at every row of ``X``, and at its steps ``x +- h e_j``
    (``(cases, leaves, K, outputs)`` each)."""
    at = _locator(kinks)
    out = [at(x, jnp.asarray(h)) for x in X]
    return [np.stack([np.asarray(o[k]) for o in out]) for k in range(3)]


@functools.cache
def _locator(kinks):
    """One compile per kink function (the step is an argument)."""

    def at(x, h):
        g = jax.lax.map(kinks, steps(x, h))
        p = x.shape[0]
        return g[0], g[1 : 1 + p], g[1 + p :]

    return jax.jit(at)


def derivatives(f, X, X_in, reverse=True):
    """At every row of ``X``: the value, the forward-mode (and reverse-mode) Jacobian,
    the forward and backward differences; and central differences (step ``H_IN``) at
    the rows of ``X_in``. Each ``(outputs, leaves)``.

    A loop over the cases and ``lax.map`` over the points compile one copy of ``f``
    (a vmap over them compiles a larger program, and compiling is what takes the time
    here); reverse mode costs the most to compile."""

    def at(x, x_in):
        p = x.shape[0]
        here, inside = steps(x, H), steps(x_in, H_IN)
        v = jax.lax.map(f, jnp.concatenate([here, inside[1:]]))
        y, plus, minus = v[0], v[1 : 1 + p], v[1 + p : 1 + 2 * p]
        central = (v[1 + 2 * p : 1 + 3 * p] - v[1 + 3 * p :]) / (2 * H_IN)
        step_up = jnp.diagonal(here[1 : 1 + p] - x)[:, None]  # the steps as rounded
        step_down = jnp.diagonal(x - here[1 + p :])[:, None]
        jf = jax.jacfwd(f)(x)
        return (
            y,
            jf,
            jax.jacrev(f)(x) if reverse else jf,
            ((plus - y) / step_up).T,
            ((y - minus) / step_down).T,
            central.T,
        )

    at = jax.jit(at)
    out = [at(x, x_in) for x, x_in in zip(X, X_in, strict=True)]
    return [np.stack([np.asarray(o[k]) for o in out]) for k in range(6)]


def check(f, X, kinks, sides, *, kinked, zero_by_convention=None, names=None, reverse=True):
    """Assert the derivatives of ``f`` at each row of ``X`` against one-sided differences.

    ``kinks(x)`` gives the kink quantities, ``(K, outputs)``: kink k applies to output i
    where it is 0 at ``x`` (within ``AT_KINK``), and ``sides[k]`` (or ``sides[case][k]``)
    says which side's branch the convention follows there (the kink itself belongs to
    it). A difference is compared where its step ``x +- H e_j`` stays on that side of
    every kink of the output; where neither step does (a step along the cone's edge
    leaves the cone both ways), the derivative is compared with central differences of
    that branch at a point ``DELTA`` inside it. ``kinked[c]``: whether case c shows a
    first-order kink at all (one-sided differences that disagree somewhere).
    ``zero_by_convention[c]``: leaves whose derivative is 0 by a documented convention
    rather than by either difference. ``reverse``: also compare reverse mode with
    forward mode. Returns the largest error and the values.
    """
    X = jnp.asarray(X)
    g, g_up, g_down = locate(kinks, X, H)  # (cases, K, outputs), (cases, leaves, K, outputs)
    n_cases, n_kinks = g.shape[:2]
    sides = np.broadcast_to(np.asarray(sides, float).reshape(-1, n_kinks), (n_cases, n_kinks))
    active = np.abs(g) <= AT_KINK

    def on_side(gs):  # (cases, leaves, K, outputs) -> (cases, outputs, leaves)
        ok = ~active[:, None] | (sides[:, None, :, None] * gs >= -SIDE_NOISE)
        return np.moveaxis(ok.all(2), 1, 2)

    up, down = on_side(g_up), on_side(g_down)
    neither = ~up & ~down
    # Where neither step stays on the convention's side: a point DELTA inside it.
    X_in = np.array(X)
    for c in np.flatnonzero(neither.reshape(n_cases, -1).any(1)):
        i = np.flatnonzero(neither[c].any(1))[0]
        k = np.flatnonzero(active[c, :, i])
        assert len(k) == 1, "a step along more than one kink"
        grad = (g_up[c, :, k[0], i] - g_down[c, :, k[0], i]) / (2 * H)
        X_in[c] += DELTA * sides[c, k[0]] * grad / np.dot(grad, grad)
    y, jf, jr, fp, fm, fc = derivatives(f, X, jnp.asarray(X_in), reverse)
    np.testing.assert_allclose(jf, jr, rtol=1e-12, atol=1e-13, err_msg="forward vs reverse")
    if neither.any():  # the central differences there stay inside
        _, g_up, g_down = locate(kinks, jnp.asarray(X_in), H_IN)
        assert np.all((on_side(g_up) & on_side(g_down))[neither]), "steps leave the branch"
    scale = np.maximum(1.0, np.abs(jf))
    ep, em, ec = (np.abs(jf - d) / scale for d in (fp, fm, fc))
    err = np.where(up & down, np.maximum(ep, em), np.where(up, ep, np.where(down, em, ec)))
    skip = np.zeros_like(err, bool)
    for c, leaves in (zero_by_convention or {}).items():
        for name in leaves:
            j = names.index(name)
            np.testing.assert_array_equal(jf[c, :, j], 0.0, err_msg=f"case {c}: d/d{name}")
            skip[c, :, j] = True
    err = np.where(skip, 0.0, err)
    worst = np.unravel_index(np.argmax(err), err.shape)
    used = {(1, 1): "both", (1, 0): "forward", (0, 1): "backward", (0, 0): "inside central"}
    assert err.max() < TOL, (
        f"case {worst[0]}, output {worst[1]}, leaf {names[worst[2]] if names else worst[2]}: "
        f"derivative {jf[worst]:.9g}, forward difference {fp[worst]:.9g}, backward "
        f"difference {fm[worst]:.9g}, central inside {fc[worst]:.9g} (wanted: "
        f"{used[int(up[worst]), int(down[worst])]})"
    )
    differ = (np.abs(fp - fm) / scale > 1e-3) & ~skip
    np.testing.assert_array_equal(
        differ.reshape(n_cases, -1).any(1), kinked, err_msg="which cases show a kink"
    )
    one_sided = (up != down) | neither
    assert one_sided.reshape(n_cases, -1).any(1).all(), "every case is on a kink"
    return float(err.max()), y


# ------------------------------------------------------- the lighting equation by hand


def hand_color(m, light, lm, n):
    """The unclamped color at normal ``n`` (``(..., 3)``) for one directional light and
    the infinite viewer, Blinn: ``e + a_m a_g + a_m a_l + max(n.L, 0) d_m d_l
    + [n.L > 0] max(n.H, 0) ** s s_m s_l``, RGB."""
    L = normalized(light.position[:3])
    Hv = normalized(L + jnp.array([0.0, 0.0, 1.0]))
    nl = jnp.sum(n * L, -1, keepdims=True)
    nh = jnp.sum(n * Hv, -1, keepdims=True)
    lit = nl > 0
    safe_nh = jnp.where(nh > 0, nh, 1.0)
    highlight = jnp.where(lit & (nh > 0), safe_nh**m.shininess, 0.0)
    rgb = slice(0, 3)
    return (
        m.emission[rgb]
        + m.ambient[rgb] * lm.ambient[rgb]
        + m.ambient[rgb] * light.ambient[rgb]
        + jnp.where(lit, nl, 0.0) * m.diffuse[rgb] * light.diffuse[rgb]
        + highlight * m.specular[rgb] * light.specular[rgb]
    )


def material(s, **kw):
    base = dict(
        ambient=(0.3, 0.2, 0.1),
        diffuse=(0.5, 0.4, 0.6),
        specular=(0.7, 0.5, 0.3),
        emission=(0.05, 0.02, 0.01),
        shininess=s,
    )
    return ds.Material(**{**base, **kw})


def light(position, **kw):
    base = dict(diffuse=(0.9, 0.7, 0.5), specular=(1.0, 0.9, 0.8), ambient=(0.1, 0.2, 0.3))
    return ds.Light(position=position, **{**base, **kw})


def scene(s, position, **kw):
    lm = kw.pop("light_model", ds.LightModel(ambient=(0.2, 0.1, 0.3)))
    more = kw.pop("more_lights", [])
    return ds.Scene(
        lights=[light(position, **kw.pop("light", {})), *more],
        material=kw.pop("material", material(s)),
        light_model=lm,
        clamp=kw.pop("clamp", False),
        **kw,
    )


def lighting_f(leaves: Leaves):
    def f(x):
        _, _, _, P, n = leaves.parts(x)
        return ds.lighting(leaves.scene(x), P[None], n[None]).reshape(-1)

    return f


SHININESS = (0.0, 0.5, 1.0, 25.0)


# ------------------------------------------------------------------- ds.lighting


def test_n_dot_l_n_dot_h_and_the_clamp():
    """n.L = 0 (light along x, normal along z) and n.H = 0 with n.L > 0 (light along x,
    H = (x + z)/sqrt2, normal x - z as given: exact products, so that n.H is exactly 0
    however the sum is rounded or fused), each at shininess 0, 0.5, 1 and 25; and a
    color at the clamp's upper edge. Colors are clamped, below 1 but in the last case.

    At n.L = 0 the diffuse term is max(n.L, 0) and the highlight switches on with
    n.L > 0 (a jump, for every shininess): the derivative is the unlit side's. At
    n.H = 0, max(n.H, 0) ** s: the side n.H < 0 (0), where the lit side's derivative is
    infinite (s = 0.5) or s_m s_l dn.H (s = 1); with s = 0 the highlight is 1 on both
    sides, and with s = 25 both sides' derivatives are 0. With s = 0 at n.H = 0, the
    derivative with respect to s is 0 by convention (0 ** s is 1 at s = 0, 0 beyond).

    The clamp: unclamped colors (1, 0.75, 1.25) at n = L = V = z. Red sits on the
    kink and takes the inside's derivative (1: min(c, 1) at c = 1 is never halved),
    green is inside (1 on both sides), blue clamped (0 on both sides).
    """
    mat = dict(diffuse=(0.4, 0.3, 0.5), specular=(0.4, 0.3, 0.2))
    cases = [(s, (0, 0, 1.0)) for s in SHININESS] + [(s, (1, 0, -1.0)) for s in SHININESS]
    scenes = [
        scene(s, (1.0, 0.0, 0.0, 0.0), material=material(s, **mat), clamp=True) for s, _ in cases
    ]
    clamp = scene(
        3.0,
        (0.0, 0.0, 1.0, 0.0),
        material=ds.Material(
            ambient=(0.25, 0.25, 0.25),
            diffuse=(0.5, 0.5, 0.5),
            specular=(0.0, 0.0, 0.0),
            emission=(0.25, 0.0, 0.5),
            shininess=3.0,
        ),
        light=dict(ambient=(0.5, 0.5, 0.5), diffuse=(1, 1, 1), specular=(1, 1, 1)),
        light_model=ds.LightModel(ambient=(0.5, 0.5, 0.5)),
        clamp=True,
    )
    normals = [n for _, n in cases] + [(0, 0, 1.0)]
    leaves = Leaves([*scenes, clamp], [(0, 0, 0)] * len(normals), normals)
    v = jnp.array([0.0, 0.0, 1.0])

    def kinks(x):
        m, lt, lm, _, n = leaves.parts(x)
        L = normalized(lt.position[:3])
        nl = jnp.dot(n, L)
        nh = jnp.dot(n, normalized(L + v))
        return jnp.stack([jnp.full(3, nl), jnp.full(3, nh), hand_color(m, lt, lm, n) - 1])

    m, lt, lm, _, n = leaves.parts(leaves.x[-1])
    np.testing.assert_array_equal(hand_color(m, lt, lm, n), [1.0, 0.75, 1.25])
    err, y = check(
        lighting_f(leaves),
        leaves.x,
        kinks,
        [BELOW, BELOW, BELOW],
        kinked=[True] * 4 + [False, True, True, False] + [True],
        zero_by_convention={4: ["material.shininess"]},
        names=leaves.names,
    )
    np.testing.assert_array_equal(y[-1], [1.0, 0.75, 1.0])
    assert np.all(y[:-1] < 1)
    assert err < TOL


def test_r_dot_v_at_zero():
    """The mirror model at R.V = 0 with n.L > 0: n = (1, 0, 1) (unnormalized, as
    given), L = V = z, R = 2 (L.n) n / |n|^2 - L = x. max(R.V, 0) ** s takes the side
    R.V < 0; its derivative with respect to s at R.V = 0 is 0 (s = 0: by convention)."""
    scenes = [scene(s, (0.0, 0.0, 1.0, 0.0), specular_model="phong") for s in SHININESS]
    leaves = Leaves(scenes, [(0, 0, 0)] * 4, [(1.0, 0.0, 1.0)] * 4)

    def kinks(x):
        _, lt, _, _, n = leaves.parts(x)
        L = normalized(lt.position[:3])
        R = 2 * jnp.dot(L, n) / jnp.dot(n, n) * n - L
        return jnp.full((1, 3), normalized(R)[2])

    err, _ = check(
        lighting_f(leaves),
        leaves.x,
        kinks,
        [BELOW],
        kinked=[False, True, True, False],
        zero_by_convention={0: ["material.shininess"]},
        names=leaves.names,
    )
    assert err < TOL


CUTOFF = math.degrees(math.acos(0.6))  # 53.13 degrees


def test_spot_cone_edges():
    """Two spots, cutoffs acos(0.6) = 53.13 and 90 degrees, and cases on the edge of one
    of them, well inside the other's cone. The cone includes its edge.

    Light 0 at (0.8, 0, 0.6) pointing along -z lights the origin: -L.S = 0.6 exactly.
    The spot factor jumps from 0.6 ** e (inside) to 0: the derivative is the inside's,
    e 0.6 ** (e - 1) d(-L.S) (and log(0.6) 0.6 ** e with respect to e). Steps along the
    edge leave the cone both ways (it is convex): there the inside's derivative is
    measured just inside.

    Light 1 at the origin pointing along x lights (0, 0, -1): -L.S = 0 = cos(90). The
    spot factor there is 0 ** e: 1 for e = 0 (the inside's derivative), and 0 for
    e > 0, where pow_clamped's derivative at a zero base is 0 (the outside's; the
    inside's is infinite for e = 0.5 and dS for e = 1). The derivative with respect to
    e at a zero base is 0 (e = 0: by convention, 0 ** e jumps).
    """

    def spots(p0, d0, e0, p1, d1, e1):
        return scene(
            10.0,
            p0,
            light=dict(spot_direction=d0, spot_cutoff=CUTOFF, spot_exponent=e0),
            more_lights=[light(p1, spot_direction=d1, spot_cutoff=90.0, spot_exponent=e1)],
        )

    z = (0.0, 0.0, -1.0)
    on_0 = [spots((0.8, 0, 0.6, 1), z, e, (0, 0, 2.0, 1), z, 1.0) for e in (0.0, 0.5, 2.0)]
    on_1 = [spots((0, 0, 1.0, 1), z, 2.0, (0, 0, 0, 1.0), (1, 0, 0), e) for e in SHININESS]
    points = [(0, 0, 0.0)] * 3 + [(0, 0, -1.0)] * 4
    leaves = Leaves(on_0 + on_1, points, [(0, 0, 1.0)] * 7)

    def kinks(x):
        P = leaves.parts(x)[3]
        cosines = []
        for lt, cos_cutoff in zip(leaves.lights(x), (0.6, 0.0), strict=True):
            L = normalized(lt.position[:3] / lt.position[3] - P)
            cosines.append(jnp.full(3, -jnp.dot(L, normalized(lt.spot_direction)) - cos_cutoff))
        return jnp.stack(cosines)

    err, _ = check(
        lighting_f(leaves),
        leaves.x,
        kinks,
        [[ABOVE, ABOVE]] * 4 + [[ABOVE, BELOW]] * 3,
        kinked=[True] * 3 + [True, True, True, False],
        zero_by_convention={3: ["light1.spot_exponent"]},
        names=leaves.names,
        reverse=False,  # the costliest compile here (4 s); see the module docstring
    )
    assert err < TOL


# ------------------------------------------------------------------------ renders

# A material and light whose red channel is exactly 1 before the clamp at every point
# (0.75 + 0.5 (0.25 + 0.25), no red diffuse or specular) and whose green and blue stay
# below 1: red sits at the clamp's kink everywhere, green and blue at n.L = 0 where
# the normal is perpendicular to the light (along x).
RENDER_MATERIAL = dict(
    ambient=(0.5, 0.1, 0.2),
    diffuse=(0.0, 0.5, 0.4),
    specular=(0.0, 0.3, 0.2),
    emission=(0.75, 0.05, 0.1),
)
RENDER_LIGHT = dict(ambient=(0.25, 0.1, 0.2), diffuse=(1, 1, 1), specular=(1, 1, 1))
RENDER_SHININESS = (0.0, 0.5, 25.0)


def render_scenes(geometry, shade_model, projection, size):
    return [
        ds.Scene(
            viewport=ds.Viewport(size, size),
            projection=projection,
            geometry=geometry,
            shade_model=shade_model,
            lights=[ds.Light(position=(1.0, 0.0, 0.0, 0.0), **RENDER_LIGHT)],
            material=ds.Material(shininess=s, **RENDER_MATERIAL),
            light_model=ds.LightModel(ambient=(0.25, 0.2, 0.1)),
            clamp=True,
        )
        for s in RENDER_SHININESS
    ]


def check_render(scenes, samples, reverse=False):
    """Every covered pixel of the scenes (one per shininess), with red at the clamp's
    kink at every point it is lit from, and green and blue at n.L = 0 where the normal
    is perpendicular to the light. ``samples(fragments, covered)``: per covered pixel,
    the normals it is lit with ``(pixels, k, 3)`` (k = 1: per pixel; 3: the triangle's
    vertices) and which of them are used (all; the last one only under GL_FLAT)."""
    leaves = Leaves(scenes)
    fr = ds.fragments(scenes[0])
    covered = np.flatnonzero(np.asarray(fr.covered))
    normals, used = samples(fr, covered)

    def f(x):
        return ds.shade(leaves.scene(x), fr).reshape(-1, 3)[covered].reshape(-1)

    def kinks(x):
        m, lt, lm, _, _ = leaves.parts(x)
        red = hand_color(m, lt, lm, normals)[..., 0] - 1  # (pixels, k)
        nl = normals @ normalized(lt.position[:3])
        g = jnp.stack([red, nl, nl], -1)  # (pixels, k, channel)
        g = jnp.where(used[..., None], g, 1.0)
        return jnp.moveaxis(g, 1, 0).reshape(normals.shape[1], -1)

    g = np.asarray(jax.jit(kinks)(leaves.x[0]))
    assert np.all(g[:, 0::3][np.asarray(used).T] == 0), "red at the clamp's kink everywhere"
    assert (np.abs(g[:, 1::3]) <= AT_KINK).any(0).sum() >= 4, "pixels lit at n.L = 0"
    err, _ = check(
        f,
        leaves.x,
        kinks,
        [BELOW] * normals.shape[1],
        kinked=[True] * 3,
        names=leaves.names,
        reverse=reverse,
    )
    return err


def per_pixel(fr, covered):
    n = np.stack([np.asarray(c)[covered] for c in fr.normal], -1)[:, None]
    return jnp.asarray(n), jnp.ones(n.shape[:2], bool)


def test_analytic_sphere_pixels_at_n_dot_l_zero():
    """glOrtho(-1.125, 0.875, -1, 1) on 8x8 puts pixel column 4 at eye x = 0: the unit
    sphere's normals there are perpendicular to a light along x (the analytic sphere is
    lit per pixel, whatever the shade model)."""
    scenes = render_scenes(ds.Sphere(1.0), "smooth", ds.Ortho(-1.125, 0.875, -1, 1, -10, 10), 8)
    err = check_render(scenes, per_pixel)
    assert err < TOL


@pytest.fixture(scope="module")
def two_triangles(tmp_path_factory):
    """Triangle A (vertex normals (0.6, 0, 0.8), (0.8, 0.6, 0) lit, and (0, 0.6, 0.8),
    the provoking vertex, at n.L = 0) and triangle B (normals (0, 0.28, 0.96),
    (0, 0.6, 0.8), (0, 0, 1): n.L = 0 at every vertex and every pixel)."""
    v = [[-0.9, -0.8, 0], [-0.1, -0.8, 0], [-0.5, 0.8, 0], [0.1, -0.8, 0], [0.9, -0.8, 0]]
    v += [[0.5, 0.8, 0]]
    n = [[0.6, 0, 0.8], [0.8, 0.6, 0], [0, 0.6, 0.8], [0, 0.28, 0.96], [0, 0.6, 0.8], [0, 0, 1]]
    path = tmp_path_factory.mktemp("mesh") / "two.obj"
    trimesh.Trimesh(v, [[0, 1, 2], [3, 4, 5]], vertex_normals=n, process=False).export(path)
    mesh = ds.Mesh(str(path))
    np.testing.assert_array_equal(mesh.mesh().normals, n)
    return mesh


def per_vertex(flat: bool):
    def samples(fr, covered):
        normals = np.asarray(fr.normal.stack(-1))
        vertex = np.stack([np.asarray(v)[covered] for v in fr.vertex], 1)
        used = np.ones(vertex.shape, bool)
        if flat:
            used[:, :2] = False  # GL_FLAT: the provoking (last) vertex only
        return jnp.asarray(normals[vertex]), jnp.asarray(used)

    return samples


@pytest.mark.parametrize("shade_model", ["smooth", "flat", "phong"])
def test_mesh_pixels_at_n_dot_l_zero(two_triangles, shade_model):
    """Pixels lit at a vertex (smooth, flat) or a pixel normal (phong) with n.L = 0,
    and red at the clamp's kink at every vertex (clamped per vertex before GL_SMOOTH
    interpolates: the derivative is the sum of the weights of the vertices inside)."""
    scenes = render_scenes(two_triangles, shade_model, ds.Ortho(-1, 1, -1, 1, -1, 1), 12)
    samples = per_pixel if shade_model == "phong" else per_vertex(shade_model == "flat")
    err = check_render(scenes, samples, reverse=shade_model == "smooth")
    assert err < TOL
