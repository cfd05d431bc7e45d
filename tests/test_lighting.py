"""Closed-form cases of the lighting equation, computed by hand from the lecture's formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest

import diffshade as ds
from tests.helpers import unit

BLACK = (0.0, 0.0, 0.0, 1.0)


def scene(lights, material=None, **kw):
    """A scene with no ambient anywhere unless asked, so one term is seen alone."""
    material = material or ds.Material(ambient=BLACK, diffuse=BLACK)
    kw.setdefault("light_model", ds.LightModel(ambient=BLACK))
    return ds.Scene(lights=lights, material=material, **kw)


def shade(s, P, n, **kw):
    return np.asarray(ds.lighting(s, np.asarray(P, float), np.asarray(n, float), **kw))


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 89.0, 90.0, 120.0, 180.0])
def test_lambert(theta):
    t = math.radians(theta)
    light = ds.Light(position=(math.sin(t), 0.0, math.cos(t), 0.0), diffuse=(1.0, 0.5, 0.25))
    s = scene([light], ds.Material(ambient=BLACK, diffuse=(0.5, 0.4, 0.3)))
    got = shade(s, [0, 0, 0], [0, 0, 1])
    want = np.array([0.5, 0.2, 0.075]) * max(math.cos(t), 0.0)
    np.testing.assert_allclose(got, want, atol=1e-15)


def test_lambert_uses_the_cosine_not_the_raw_dot():
    # |L| must not matter: the light's xyz is a direction, normalized.
    s1 = scene([ds.Light(position=(0, 3, 4, 0))], ds.Material(ambient=BLACK, diffuse=(1, 1, 1)))
    np.testing.assert_allclose(shade(s1, [0, 0, 0], [0, 0, 1]), [0.8] * 3, rtol=1e-14)


@pytest.mark.parametrize("theta,s", [(30.0, 10.0), (60.0, 25.0), (10.0, 200.0)])
def test_half_vector(theta, s):
    """n = z, L at angle theta, V = z: H bisects them, so n.H = cos(theta / 2)."""
    t = math.radians(theta)
    light = ds.Light(position=(math.sin(t), 0, math.cos(t), 0))
    m = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(1, 0.5, 0.2), shininess=s)
    got = shade(scene([light], m), [0, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(got, np.array([1, 0.5, 0.2]) * math.cos(t / 2) ** s, rtol=1e-12)


@pytest.mark.parametrize("theta,s", [(30.0, 10.0), (20.0, 3.0)])
def test_mirror_vector(theta, s):
    """The lecture's Phong model: R = -L + 2 (L.n) n, so with n = V = z, R.V = cos(theta)."""
    t = math.radians(theta)
    light = ds.Light(position=(math.sin(t), 0, math.cos(t), 0))
    m = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(1, 1, 1), shininess=s)
    got = shade(scene([light], m, specular_model="phong"), [0, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(got, [math.cos(t) ** s] * 3, rtol=1e-12)
    assert math.cos(math.radians(30.0)) ** 10 == pytest.approx(0.2373, abs=1e-4)


def test_mirror_vector_general():
    """A tilted, unnormalized normal and a local viewer against the lecture's formula
    r = -s + 2 (s.m) / |m|^2 m, cos(phi) = r.v / (|r| |v|)."""
    P = np.array([0.3, -0.2, -2.0])
    m_ = np.array([0.2, 0.3, 1.5])  # not unit: the formula divides by |m|^2
    lp = np.array([2.0, 1.0, 1.0])
    s_ = unit(*(lp - P))
    v = unit(*(-P))
    r = -s_ + 2 * (s_ @ m_) / (m_ @ m_) * m_
    cos_phi = r @ v / (np.linalg.norm(r) * np.linalg.norm(v))
    light = ds.Light(position=(*lp, 1.0))
    mat = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(1, 1, 1), shininess=7.0)
    lm = ds.LightModel(ambient=BLACK, local_viewer=True)
    got = shade(scene([light], mat, specular_model="phong", light_model=lm), P, m_)
    np.testing.assert_allclose(got, [cos_phi**7] * 3, rtol=1e-12)


def test_local_viewer_changes_the_half_vector():
    P = np.array([0.5, 0.0, -2.0])
    L = unit(1, 0, 1)
    mat = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(1, 1, 1), shininess=20.0)
    light = ds.Light(position=(*L, 0.0))
    n = np.array([0.0, 0.0, 1.0])
    for local, V in ((False, np.array([0, 0, 1.0])), (True, unit(*(-P)))):
        lm = ds.LightModel(ambient=BLACK, local_viewer=local)
        got = shade(scene([light], mat, light_model=lm), P, n)
        H = unit(*(L + V))
        np.testing.assert_allclose(got, [(n @ H) ** 20] * 3, rtol=1e-12)
    infinite = shade(scene([light], mat), P, n)
    local = shade(
        scene([light], mat, light_model=ds.LightModel(ambient=BLACK, local_viewer=True)), P, n
    )
    assert abs(infinite[0] - local[0]) > 1e-3


def test_monochrome_and_color_models():
    light = ds.Light(
        position=(0.2, 0.4, 1, 0),
        diffuse=(0.9, 0.6, 0.3),
        specular=(1, 0.8, 0.5),
        ambient=(0.1, 0.2, 0.3),
    )
    mat = ds.Material(
        ambient=(0.3, 0.2, 0.1),
        diffuse=(0.4, 0.5, 0.6),
        specular=(0.7, 0.2, 0.9),
        emission=(0.05, 0.0, 0.1),
        shininess=12.0,
    )
    lm = ds.LightModel(ambient=(0.2, 0.1, 0.3))
    P, n = [0, 0, 0], unit(0.1, 0.2, 1)
    color = shade(ds.Scene(lights=[light], material=mat, light_model=lm, clamp=False), P, n)
    # Each channel is the monochrome model with that channel's coefficients.
    for c in range(3):

        def pick(v, c=c):
            return v[c]

        mono_light = ds.Light(
            position=(0.2, 0.4, 1, 0),
            diffuse=pick(light.diffuse),
            specular=pick(light.specular),
            ambient=pick(light.ambient),
        )
        mono_mat = ds.Material(
            **{k: pick(getattr(mat, k)) for k in mat.colors}, shininess=mat.shininess
        )
        mono = ds.Scene(
            lights=[mono_light],
            material=mono_mat,
            channels="mono",
            clamp=False,
            light_model=ds.LightModel(ambient=pick(lm.ambient)),
        )
        got = shade(mono, P, n)
        assert got.shape == (1,)
        np.testing.assert_allclose(got[0], color[c], rtol=1e-13)
    # And by hand, the lecture's monochrome formula for the red channel.
    L = unit(0.2, 0.4, 1)
    H = unit(*(L + [0, 0, 1]))
    want = 0.05 + 0.3 * 0.2 + 0.3 * 0.1 + 0.4 * 0.9 * (n @ L) + 0.7 * 1.0 * (n @ H) ** 12
    np.testing.assert_allclose(color[0], want, rtol=1e-13)


@pytest.mark.parametrize(
    "d,kc,kl,kq", [(2.0, 1.0, 0.0, 0.0), (2.0, 1.0, 0.5, 0.25), (3.0, 0.0, 0.0, 1.0)]
)
def test_attenuation(d, kc, kl, kq):
    mat = ds.Material(ambient=(0.5, 0.5, 0.5), diffuse=(1, 1, 1))
    light = ds.Light(
        position=(0, 0, d, 1),
        ambient=(0.2, 0.2, 0.2),
        constant_attenuation=kc,
        linear_attenuation=kl,
        quadratic_attenuation=kq,
    )
    got = shade(scene([light], mat, clamp=False), [0, 0, 0], [0, 0, 1])
    att = 1 / (kc + kl * d + kq * d * d)
    np.testing.assert_allclose(got, [att * (0.5 * 0.2 + 1.0)] * 3, rtol=1e-13)
    # The w of a position is divided out: (0, 0, 2d, 2) is the same point.
    light2 = ds.Light(
        position=(0, 0, 2 * d, 2),
        ambient=(0.2, 0.2, 0.2),
        constant_attenuation=kc,
        linear_attenuation=kl,
        quadratic_attenuation=kq,
    )
    np.testing.assert_allclose(
        shade(scene([light2], mat, clamp=False), [0, 0, 0], [0, 0, 1]), got, rtol=1e-13
    )


def test_directional_lights_are_not_attenuated():
    light = ds.Light(position=(0, 0, 1, 0), linear_attenuation=5.0, quadratic_attenuation=2.0)
    got = shade(scene([light], ds.Material(ambient=BLACK, diffuse=(1, 1, 1))), [0, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(got, [1, 1, 1])


def spot_scene(cutoff, exponent, **kw):
    light = ds.Light(
        position=(0, 0, 5, 1),
        spot_direction=(0, 0, -2),
        spot_cutoff=cutoff,
        spot_exponent=exponent,
        **kw,
    )
    return scene([light], ds.Material(ambient=BLACK, diffuse=(1, 1, 1)), clamp=False)


def test_spot_inside_and_outside():
    s = spot_scene(30.0, 2.0)
    for x in (0.0, 1.0, 2.5, 2.8, 2.9, 4.0):
        P = np.array([x, 0.0, 0.0])
        L = unit(*(np.array([0, 0, 5.0]) - P))
        cos_a = -L @ np.array([0, 0, -1.0])
        inside = cos_a >= math.cos(math.radians(30))
        want = cos_a**2 * L[2] if inside else 0.0
        np.testing.assert_allclose(shade(s, P, [0, 0, 1]), [want] * 3, rtol=1e-13, atol=1e-15)
    # 5 tan(30 deg) = 2.887: the edge lies between 2.8 and 2.9.
    assert shade(s, [2.8, 0, 0], [0, 0, 1])[0] > 0 and shade(s, [2.9, 0, 0], [0, 0, 1])[0] == 0


def test_spot_at_the_cone_edge():
    """Cutoff 90 with the point exactly on the cone: inside (>=), so 0 ** e, with 0 ** 0 = 1."""
    for e, want in ((0.0, 1.0), (2.0, 0.0)):
        light = ds.Light(
            position=(0, 0, 0, 1),
            spot_direction=(1, 0, 0),
            spot_cutoff=90.0,
            spot_exponent=e,
            ambient=(1, 1, 1),
        )
        s = scene([light], ds.Material(ambient=(1, 1, 1), diffuse=BLACK), clamp=False)
        np.testing.assert_allclose(shade(s, [0, 0, -1], [0, 0, 1]), [want] * 3)
        np.testing.assert_allclose(shade(s, [-0.01, 0, -1], [0, 0, 1]), [0.0] * 3)


def test_spot_applies_to_directional_lights():
    light = ds.Light(
        position=(0, 0, 1, 0), spot_direction=(0, 0, -1), spot_cutoff=45.0, spot_exponent=4.0
    )
    s = scene([light], ds.Material(ambient=BLACK, diffuse=(1, 1, 1)))
    np.testing.assert_allclose(shade(s, [0, 0, 0], [0, 0, 1]), [1, 1, 1])
    light2 = ds.Light(position=(0, 0, 1, 0), spot_direction=(0, 1, -1), spot_cutoff=30.0)
    np.testing.assert_allclose(shade(scene([light2], s.material), [0, 0, 0], [0, 0, 1]), [0, 0, 0])


def test_clamp():
    light = ds.Light(position=(0, 0, 1, 0), diffuse=(2.0, -1.0, 0.5))
    m = ds.Material(ambient=BLACK, diffuse=(1, 1, 1))
    np.testing.assert_allclose(shade(scene([light], m), [0, 0, 0], [0, 0, 1]), [1, 0, 0.5])
    np.testing.assert_allclose(
        shade(scene([light], m, clamp=False), [0, 0, 0], [0, 0, 1]), [2, -1, 0.5]
    )


def test_separate_specular_color():
    """primary = -0.5 (a negative light, legal in GL), secondary = 0.8."""
    light = ds.Light(position=(0, 0, 1, 0), diffuse=(-0.5, -0.5, -0.5), specular=(0.8, 0.8, 0.8))
    m = ds.Material(ambient=BLACK, diffuse=(1, 1, 1), specular=(1, 1, 1), shininess=1.0)
    single = shade(scene([light], m), [0, 0, 0], [0, 0, 1])
    lm = ds.LightModel(ambient=BLACK, color_control="separate_specular_color")
    separate = shade(scene([light], m, light_model=lm), [0, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(single, [0.3] * 3, rtol=1e-13)
    np.testing.assert_allclose(separate, [0.8] * 3, rtol=1e-13)


def test_shininess_zero_gives_full_specular_where_lit():
    """0 ** 0 = 1: any lit point gets s_m * s_l, even where n.H is 0; unlit points get none."""
    m = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(0.6, 0.6, 0.6), shininess=0.0)
    light = ds.Light(position=(1, 0, 0.01, 0))
    s = scene([light], m)
    np.testing.assert_allclose(shade(s, [0, 0, 0], [0, 0, 1]), [0.6] * 3)
    np.testing.assert_allclose(shade(s, [0, 0, 0], [0, 0, -1]), [0.0] * 3)
    behind = scene([ds.Light(position=(0, 0, -1, 0))], m)
    np.testing.assert_allclose(shade(behind, [0, 0, 0], [0, 0, 1]), [0.0] * 3)


def test_no_highlight_on_the_unlit_side():
    """f_i: with n.L < 0 there is no specular, even where n.H > 0."""
    m = ds.Material(ambient=BLACK, diffuse=BLACK, specular=(1, 1, 1), shininess=1.0)
    light = ds.Light(position=(1, 0, -0.2, 0))  # n.L < 0, but n.H > 0 with V = z
    np.testing.assert_allclose(shade(scene([light], m), [0, 0, 0], [0, 0, 1]), [0, 0, 0])


def test_emission_and_ambient_without_lights():
    m = ds.Material(ambient=(0.5, 0.25, 1.0), emission=(0.1, 0.2, 0.3))
    s = ds.Scene(material=m, light_model=ds.LightModel(ambient=(0.2, 0.4, 0.1)))
    np.testing.assert_allclose(
        shade(s, [0, 0, 0], [0, 0, 1]), [0.1 + 0.1, 0.2 + 0.1, 0.3 + 0.1], rtol=1e-13
    )


def test_terms_add_up_to_the_unclamped_color():
    lights = [
        ds.Light(position=(0.3, 0.5, 1, 0)),
        ds.Light(
            position=(1, 2, 3, 1),
            diffuse=(2, 1, 0.5),
            specular=(1, 1, 1),
            ambient=(0.3, 0.3, 0.3),
            linear_attenuation=0.2,
        ),
    ]
    m = ds.Material(
        diffuse=(0.6, 0.5, 0.4), specular=(1, 1, 1), shininess=8.0, emission=(0.1, 0, 0)
    )
    s = ds.Scene(lights=lights, material=m)
    P, n = (
        np.array([[0.1, 0.2, 0.9], [0.5, -0.3, 0.7]]),
        np.array([[0.1, 0.2, 0.97], [0.5, -0.3, 0.8]]),
    )
    color, t = ds.lighting(s, P, n, terms=True)
    total = t.emission_ambient + sum(t.diffuse) + sum(t.specular)
    unclamped = ds.lighting(ds.Scene(lights=lights, material=m, clamp=False), P, n)
    np.testing.assert_allclose(total, unclamped, rtol=1e-13)
    np.testing.assert_allclose(color, np.clip(unclamped, 0, 1), rtol=1e-13)
    assert len(t.diffuse) == len(t.specular) == 2
    assert np.all(np.asarray(t.diffuse[1]) > 0)
