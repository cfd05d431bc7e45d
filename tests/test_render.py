"""The analytic sphere renderer: coverage, orientation, cameras, modelview, faces."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import diffshade as ds
from experiments import numpy_reference

BLACK = (0.0, 0.0, 0.0, 1.0)


def centers(w, h, left=-1.5, right=1.5, bottom=-1.5, top=1.5):
    """Eye x, y of pixel centers, row 0 at the top (GL samples at +0.5)."""
    x = left + (right - left) * (np.arange(w) + 0.5) / w
    y = top - (top - bottom) * (np.arange(h) + 0.5) / h
    return np.meshgrid(x, y)


def covered(scene):
    return np.asarray(ds.fragments(scene).covered).reshape(
        scene.viewport.height, scene.viewport.width
    )


def test_coverage_is_the_pixel_centers_inside_the_disk():
    s = ds.Scene(viewport=ds.Viewport(97, 61))
    X, Y = centers(97, 61, -1.5 * 97 / 61, 1.5 * 97 / 61)
    want = X**2 + Y**2 <= 1.0
    assert np.array_equal(covered(s), want)


def test_background_is_the_clear_color_and_row_0_is_the_top():
    s = ds.Scene(
        viewport=ds.Viewport(40, 40),
        clear_color=(0.1, 0.2, 0.3, 1.0),
        lights=[ds.Light(position=(0, 1, 0.1, 0))],
    )
    img = np.asarray(ds.render(s))
    mask = covered(s)
    np.testing.assert_allclose(img[~mask], np.broadcast_to([0.1, 0.2, 0.3], img[~mask].shape))
    # Lit from above (+y): the top half of the sphere (low row numbers) is brighter.
    top, bottom = img[:20][mask[:20]].mean(), img[20:][mask[20:]].mean()
    assert top > bottom + 0.2


def test_left_is_left():
    s = ds.Scene(viewport=ds.Viewport(40, 40), lights=[ds.Light(position=(-1, 0, 0.1, 0))])
    img = np.asarray(ds.render(s))[..., 0]
    assert img[20, 10] > img[20, 30] + 0.3


def test_matches_an_independent_numpy_renderer():
    lights = [
        ds.Light(position=(1, 1, 1, 0)),
        ds.Light(
            position=(2, 1, 3, 1),
            diffuse=(0.5, 0.4, 0.3),
            specular=(1, 1, 1),
            linear_attenuation=0.1,
            quadratic_attenuation=0.05,
        ),
    ]
    m = ds.Material(diffuse=(0.5, 0.4, 0.6), specular=(1, 0.9, 0.8), shininess=25.0)
    s = ds.Scene(viewport=ds.Viewport(64, 64), lights=lights, material=m)
    got = np.asarray(ds.render(s))

    def color(c):
        return np.asarray(c, dtype=float)

    ref = numpy_reference.render(
        64,
        64,
        (-1.5, 1.5, -1.5, 1.5),
        1.0,
        {k: color(getattr(s.material, k)) for k in ("ambient", "diffuse", "specular", "emission")}
        | {"shininess": 25.0},
        [
            dict(
                position=color(light.position),
                ambient=color(light.ambient),
                diffuse=color(light.diffuse),
                specular=color(light.specular),
                kc=float(light.constant_attenuation),
                kl=float(light.linear_attenuation),
                kq=float(light.quadratic_attenuation),
            )
            for light in s.lights
        ],
        color(s.light_model.ambient),
    )
    np.testing.assert_allclose(got, ref, atol=1e-12)


def test_perspective_coverage():
    """A sphere of radius r at distance d covers the rays within asin(r / d) of its center."""
    w = h = 64
    fovy, d, r = 30.0, 6.0, 1.0
    mv = np.eye(4)
    mv[:3, 3] = [0.3, -0.2, -d]
    s = ds.Scene(
        viewport=ds.Viewport(w, h), projection=ds.Perspective(fovy, 1.0, 1.0, 20.0), modelview=mv
    )
    t = math.tan(math.radians(fovy / 2))
    X, Y = centers(w, h, -t, t, -t, t)
    rays = np.stack([X, Y, -np.ones_like(X)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    c = mv[:3, 3] / np.linalg.norm(mv[:3, 3])
    dist = np.linalg.norm(mv[:3, 3])
    want = rays @ c >= math.cos(math.asin(r / dist))
    assert np.array_equal(covered(s), want)


def test_frustum_equals_the_matching_perspective():
    t = math.tan(math.radians(20.0))
    mv = np.eye(4)
    mv[2, 3] = -4
    lights = [ds.Light(position=(1, 1, 2, 1))]
    a = ds.Scene(
        viewport=ds.Viewport(32, 32),
        projection=ds.Perspective(40.0, 1.0, 2.0, 9.0),
        modelview=mv,
        lights=lights,
    )
    b = ds.Scene(
        viewport=ds.Viewport(32, 32),
        projection=ds.Frustum(-2 * t, 2 * t, -2 * t, 2 * t, 2.0, 9.0),
        modelview=mv,
        lights=lights,
    )
    np.testing.assert_allclose(ds.render(a), ds.render(b), atol=1e-12)


def test_modelview_translation_and_ellipsoid():
    mv = np.diag([1.2, 0.6, 1.0, 1.0])
    mv[0, 3] = 0.2
    s = ds.Scene(viewport=ds.Viewport(60, 60), modelview=mv)
    X, Y = centers(60, 60)
    want = ((X - 0.2) / 1.2) ** 2 + (Y / 0.6) ** 2 <= 1.0
    assert np.array_equal(covered(s), want)


@pytest.mark.parametrize("normalize,scale", [(False, 0.5), (True, 1.0), ("rescale", 1.0)])
def test_scaled_modelview_and_normalize(normalize, scale):
    """Under glScale(2) normals shrink by 1/2 (inverse transpose), so diffuse halves,
    unless GL_NORMALIZE or GL_RESCALE_NORMAL restores unit length."""
    light = ds.Light(position=(0, 0, 1, 0))
    m = ds.Material(ambient=BLACK, diffuse=(1, 1, 1))
    base = dict(
        viewport=ds.Viewport(33, 33),
        lights=[light],
        material=m,
        light_model=ds.LightModel(ambient=BLACK),
        projection=ds.Ortho(-3, 3, -3, 3, -10, 10),
    )
    big = ds.Scene(modelview=np.diag([2.0, 2.0, 2.0, 1.0]), normalize=normalize, **base)
    ref = ds.Scene(geometry=ds.Sphere(2.0), **base)
    np.testing.assert_allclose(
        np.asarray(ds.render(big)), scale * np.asarray(ds.render(ref)), atol=1e-12
    )


def test_clipped_front_shows_the_back_face_and_two_sided_lighting_flips_it():
    """glOrtho with near = -0.5 clips the cap z > 0.5: those pixels see the inside of the
    far hemisphere, which is back-facing. Lit from the front, it is dark one-sided and
    lit two-sided (its normal is negated)."""
    light = ds.Light(position=(0, 0, 1, 0))
    m = ds.Material(ambient=BLACK, diffuse=(1, 1, 1))
    kw = dict(
        viewport=ds.Viewport(31, 31),
        lights=[light],
        material=m,
        light_model=ds.LightModel(ambient=BLACK),
        projection=ds.Ortho(-1.5, 1.5, -1.5, 1.5, -0.5, 10),
    )
    one = ds.Scene(**kw)
    two = ds.Scene(**(kw | {"light_model": ds.LightModel(ambient=BLACK, two_side=True)}))
    fr = ds.fragments(one)
    back = np.asarray(fr.back).reshape(31, 31)
    X, Y = centers(31, 31)
    want_back = X**2 + Y**2 < 1 - 0.25
    assert np.array_equal(back, want_back)
    a, b = np.asarray(ds.render(one)), np.asarray(ds.render(two))
    assert np.all(a[back] == 0)
    np.testing.assert_allclose(
        b[back][:, 0], np.sqrt(np.clip(1 - X**2 - Y**2, 0, 1))[back], atol=1e-12
    )
    np.testing.assert_allclose(a[~back], b[~back])
    # A back material shows only there.
    bm = ds.Scene(
        **(
            kw
            | {
                "light_model": ds.LightModel(ambient=BLACK, two_side=True),
                "back_material": ds.Material(ambient=BLACK, diffuse=(0, 1, 0)),
            }
        )
    )
    c = np.asarray(ds.render(bm))
    np.testing.assert_allclose(c[back][:, 0], 0.0)
    np.testing.assert_allclose(c[back][:, 1], b[back][:, 1])
    np.testing.assert_allclose(c[~back], b[~back])


def test_mirroring_modelview_flips_facing():
    s = ds.Scene(viewport=ds.Viewport(16, 16), modelview=np.diag([-1.0, 1, 1, 1]))
    fr = ds.fragments(s)
    assert np.all(np.asarray(fr.back)[np.asarray(fr.covered)])


def test_near_greater_than_far_sees_the_far_side():
    """glOrtho(..., 10, -10) inverts depth: GL_LESS keeps the farther surface."""
    s = ds.Scene(viewport=ds.Viewport(16, 16), projection=ds.Ortho(-1.5, 1.5, -1.5, 1.5, 10, -10))
    fr = ds.fragments(s)
    cov = np.asarray(fr.covered)
    assert np.all(np.asarray(fr.position.z)[cov] <= 1e-12)
    assert np.all(np.asarray(fr.back)[cov])


def test_shade_reuses_fragments():
    s1 = ds.lecture_scene(geometry=ds.Sphere(), viewport=ds.Viewport(48, 48))
    s2 = ds.lecture_scene(
        geometry=ds.Sphere(),
        viewport=ds.Viewport(48, 48),
        material=ds.Material(diffuse=(0.9, 0.1, 0.2), specular=(0.3, 0.3, 0.3), shininess=5.0),
    )
    fr = ds.fragments(s1)
    np.testing.assert_allclose(ds.shade(s2, fr), ds.render(s2), atol=1e-14)
    compact = fr.compact()
    assert compact.size == int(np.asarray(fr.covered).sum())
    np.testing.assert_allclose(ds.shade(s2, compact), ds.render(s2), atol=1e-14)


def test_terms_images():
    s = ds.Scene(
        viewport=ds.Viewport(24, 24),
        clamp=False,
        lights=[
            ds.Light(position=(1, 1, 1, 0)),
            ds.Light(position=(-1, 0, 1, 0), diffuse=(0, 0, 1)),
        ],
        material=ds.Material(specular=(1, 1, 1), shininess=10.0),
    )
    img, t = ds.render(s, terms=True)
    np.testing.assert_allclose(
        t.emission_ambient + sum(t.diffuse) + sum(t.specular), img, atol=1e-14
    )
    assert (
        np.asarray(t.diffuse[1])[..., :2].max() == 0 and np.asarray(t.diffuse[1])[..., 2].max() > 0
    )


def test_mono_render_has_one_channel():
    s = ds.Scene(channels="mono", viewport=ds.Viewport(20, 10), lights=[ds.Light()])
    assert ds.render(s).shape == (10, 20, 1)


def test_scenes_that_differ_in_lighting_share_the_compiled_ray_cast():
    """The sphere's geometry stage is compiled without the lights and material (it reads
    neither): another light, a spot cone or another material reuse its program, and the
    stand-in lighting made first inside a transformation does not leak a tracer."""
    import equinox as eqx

    from diffshade import _geometry, _render

    _geometry._plain_lighting.cache_clear()
    s = ds.lecture_scene(geometry=ds.Sphere(), viewport=ds.Viewport(13, 11))
    traced = jax.jit(lambda d: ds.render(eqx.tree_at(lambda t: t.material.diffuse, s, d)))
    np.testing.assert_allclose(traced(s.material.diffuse), ds.render(s), rtol=1e-12)
    a = ds.fragments(s)
    before = len(_render._sphere_fragments.runs)  # one program per rest of the arguments
    lit = eqx.tree_at(
        lambda t: (t.lights, t.material),
        s,
        (
            (ds.Light(position=(0, 0, 3, 1), spot_cutoff=30.0, spot_direction=(0, 0, -1)),),
            ds.Material(specular=(1, 1, 1), shininess=3.0),
        ),
    )
    b = ds.fragments(lit)
    assert len(_render._sphere_fragments.runs) == before
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_mesh_scenes_that_differ_in_lighting_share_the_compiled_mesh_stage():
    """The mesh's geometry stage is compiled without the lights and material too: a
    second light or another material on the same camera reuses its program (each new
    lighting compiled it anew, about 0.5 s)."""
    import equinox as eqx

    from diffshade import _geometry, _render

    s = ds.lecture_scene(geometry=ds.GlutSphere(1.0, 10, 8), viewport=ds.Viewport(15, 13))
    _render._MESH_CACHE.clear()
    a = ds.fragments(s)
    before = _geometry._mesh_stage._cached._cache_size()
    lit = eqx.tree_at(
        lambda t: (t.lights, t.material),
        s,
        (
            (*s.lights, ds.Light(position=(0, 0, 3, 1), spot_cutoff=30.0)),
            ds.Material(specular=(1, 1, 1), shininess=3.0),
        ),
    )
    _render._MESH_CACHE.clear()
    b = ds.fragments(lit)
    assert _geometry._mesh_stage._cached._cache_size() == before
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
