"""Pixel footprints (``samples_per_pixel``), edge exclusion and the channel rules for
targets that diffshade did not render.

The oracles: the exact area of a disc inside each pixel (numerical quadrature of the
chord, not diffshade's sampling), the projected area of a mesh's front faces (computed
here from the vertices), scikit-image's box filter over a point-sampled render (itself
pixel-exact against Mesa), central differences, and Mitsuba 3.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import integrate
from skimage.transform import downscale_local_mean

import diffshade as ds
from diffshade._edges import edge_pixels
from diffshade._scene import with_samples
from tests import mitsuba_ref
from tests.helpers import LIGHT_KINDS

jax.config.update("jax_enable_x64", True)

ZERO = (0.0, 0.0, 0.0, 1.0)
ORTHO = ds.Ortho(-1.5, 1.5, -1.5, 1.5, -10.0, 10.0)


def lambert(size=128, samples=1, diffuse=0.5, **kw):
    """The unit sphere under one directional light, no ambient, no specular."""
    return ds.Scene(
        viewport=ds.Viewport(size, size),
        projection=ORTHO,
        lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
        light_model=ds.LightModel(ambient=ZERO),
        material=ds.Material(ambient=ZERO, diffuse=(diffuse,) * 3 + (1.0,), specular=ZERO),
        clamp=False,
        samples_per_pixel=samples,
        **kw,
    )


def disc_area_in_pixels(
    size: int, extent: float = 1.5, radius: float = 1.0, centre: tuple = (0.0, 0.0)
) -> np.ndarray:
    """The exact area of the disc (a sphere's silhouette under glOrtho) inside each pixel
    of a ``size x size`` view of ``[-extent, extent]^2``, by quadrature of the chord
    length (row 0 at the top); ``centre`` in pixels from the view's centre."""
    r = radius * size / (2 * extent)  # in pixels
    cx, cy = size / 2 + centre[0], size / 2 + centre[1]
    area = np.zeros((size, size))
    for row in range(size):
        y0, y1 = (size - 1 - row) - cy, (size - row) - cy
        for col in range(size):
            x0, x1 = col - cx, col + 1 - cx
            near = math.hypot(max(0, x0, -x1), max(0, y0, -y1))
            far = math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))
            if near >= r:
                continue
            if far <= r:
                area[row, col] = 1.0
                continue

            def chord(x, y0=y0, y1=y1):
                h = math.sqrt(max(r * r - x * x, 0.0))
                return max(0.0, min(y1, h) - max(y0, -h))

            area[row, col] = integrate.quad(chord, x0, x1, epsabs=1e-12, limit=200)[0]
    return area


@pytest.fixture(scope="module")
def exact_area():
    return disc_area_in_pixels(128)


def test_sphere_coverage_with_256_samples_is_the_exact_area(exact_area):
    """16 x 16 samples: total coverage within 0.5 pixel of the disc's area (measured
    0.14) and every edge pixel within 0.05 of the disc's area inside it (measured
    0.021)."""
    cov = np.asarray(ds.fragments(lambert(samples=256)).coverage).reshape(128, 128)
    assert abs(cov.sum() - math.pi * (128 / 3) ** 2) < 0.5
    assert abs(exact_area.sum() - math.pi * (128 / 3) ** 2) < 1e-6  # the oracle itself
    edge = (exact_area > 0) & (exact_area < 1)
    assert edge.sum() > 300
    assert np.max(np.abs(cov - exact_area)[edge]) < 0.05
    np.testing.assert_array_equal(cov[~edge], exact_area[~edge])


def test_exclude_edges_is_exactly_the_pixels_the_silhouette_crosses(exact_area):
    """The exact test marks a pixel when the disc's area inside it is strictly between
    0 and 1; pixels the circle only touches at a point are the only ties allowed."""
    got = edge_pixels(lambert()).reshape(128, 128)
    want = (exact_area > 1e-12) & (exact_area < 1 - 1e-12)
    assert np.array_equal(got, want), (np.sum(got & ~want), np.sum(want & ~got))


def test_exclude_edges_finds_a_silhouette_that_crosses_no_corner():
    """A disc of radius 0.53 pixel centred in a pixel pokes into its four neighbours
    through their edges without reaching a corner (0.71 pixel away): those pixels are
    edge pixels too (a test of the corners alone misses them). One of radius 0.3 pixel
    touches no edge of its pixel at all (only the inside does)."""
    size, extent = 16, 1.5
    px = 2 * extent / size
    mv = np.eye(4)
    mv[:2, 3] = px / 2  # the centre of pixel (row 7, col 8)
    for radius, count in ((0.53, 5), (0.3, 1)):
        scene = ds.Scene(
            viewport=ds.Viewport(size, size),
            projection=ds.Ortho(-extent, extent, -extent, extent, -10.0, 10.0),
            modelview=mv,
            geometry=ds.Sphere(radius * px),
        )
        area = disc_area_in_pixels(size, extent, radius * px, centre=(0.5, 0.5))
        want = (area > 1e-12) & (area < 1 - 1e-12)
        assert want.sum() == count
        np.testing.assert_array_equal(edge_pixels(scene).reshape(size, size), want)


@pytest.mark.optimized  # it runs more than it compiles
@pytest.mark.parametrize(
    "projection, modelview",
    [
        (ORTHO, np.eye(4)),
        (
            ds.Perspective(30.0, 1.2, 1.0, 20.0),
            [[1, 0, 0, 0.3], [0, 1.3, 0, 0.1], [0, 0, 1, -6.0], [0, 0, 0, 1]],
        ),
    ],
    ids=["ortho", "perspective-ellipsoid"],
)
def test_edge_pixels_contain_every_partly_covered_pixel(projection, modelview):
    """Under perspective and a non-uniform scale too: every pixel whose 32 x 32 samples
    are partly covered is an edge pixel, and an edge pixel not found so is within a
    sliver of the silhouette (its coverage by 32 x 32 samples is 0 or 1, measured 8
    such pixels of 250)."""
    scene = ds.Scene(viewport=ds.Viewport(96, 80), projection=projection, modelview=modelview)
    edges = edge_pixels(scene)
    cov = np.asarray(ds.fragments(with_samples(scene, 1024)).coverage)
    mixed = (cov > 0) & (cov < 1)
    assert mixed.sum() > 200
    assert not np.any(mixed & ~edges)
    assert np.sum(edges & ~mixed) <= 0.05 * mixed.sum()


def test_mesh_coverage_with_256_samples_is_the_projected_area():
    """A glut sphere under glOrtho on 128 x 128: the front faces' projected area (from
    the vertices, in pixels) against the summed coverage of 16 x 16 samples: within 0.5
    pixel (measured -0.19). A regular grid's error on a polygon's straight edges does
    not shrink with the size as it does on a smooth curve: measured -0.34 at 64 x 64 and
    +0.61 at 96 x 96 (0.05 and 0.16 with 32 x 32 samples)."""
    size = 128
    mesh_geo = ds.GlutSphere(1.0, 20, 16)
    scene = ds.Scene(viewport=ds.Viewport(size, size), projection=ORTHO, geometry=mesh_geo)
    cov = np.asarray(ds.fragments(with_samples(scene, 256)).coverage)
    mesh = mesh_geo.mesh()
    xy = (np.asarray(mesh.vertices)[:, :2] + 1.5) * size / 3.0
    a, b, c = (xy[np.asarray(mesh.triangles)[:, k]] for k in range(3))
    signed = ((b - a)[:, 0] * (c - a)[:, 1] - (c - a)[:, 0] * (b - a)[:, 1]) / 2
    area = signed[signed > 0].sum()
    assert abs(cov.sum() - area) < 0.5, (cov.sum(), area)


SCENES = {
    "sphere-ortho": dict(),
    "sphere-perspective": dict(
        projection=ds.Perspective(40.0, 1.0, 1.0, 10.0),
        modelview=[[1, 0, 0, 0.2], [0, 1, 0, 0], [0, 0, 1, -4.0], [0, 0, 0, 1]],
    ),
    "mesh-smooth": dict(geometry=ds.GlutSphere(1.0, 12, 8), shade_model="smooth"),
    "mesh-flat": dict(geometry=ds.GlutSphere(1.0, 12, 8), shade_model="flat"),
    "mesh-phong": dict(geometry=ds.GlutSphere(1.0, 12, 8), shade_model="phong"),
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_footprints_are_the_box_filter_of_a_finer_render(name):
    """A 3 x 3 footprint render equals scikit-image's 3 x 3 box filter of the point-
    sampled render at three times the size (the clear color where samples miss), to
    float64 rounding: the footprint is the box filter the docs say, with the same
    sample points."""
    kw = dict(
        lights=(ds.Light(position=(1.0, 2.0, 3.0, 1.0), specular=(1, 1, 1, 1)),),
        material=ds.Material(specular=(0.6, 0.6, 0.6, 1.0), shininess=12.0),
        clear_color=(0.1, 0.2, 0.3, 1.0),
    )
    kw.update(SCENES[name])
    scene = ds.Scene(viewport=ds.Viewport(20, 16), samples_per_pixel=9, **kw)
    fine = ds.Scene(viewport=ds.Viewport(60, 48), **kw)
    want = downscale_local_mean(np.asarray(ds.render(fine)), (3, 3, 1))
    got = np.asarray(ds.render(scene))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.any((got != got[0, 0]).any(-1))  # something is drawn


def test_one_sample_is_the_point_sampled_render_and_json_is_unchanged():
    """``samples_per_pixel`` 1 is the default and renders bit for bit as the scene
    without it; its JSON carries the key only when it is not 1; other values are
    errors naming the field."""
    a = np.asarray(ds.render(lambert(32)))
    b = np.asarray(ds.render(ds.Scene(**{**_fields(lambert(32)), "samples_per_pixel": 1})))
    assert a.tobytes() == b.tobytes()
    assert "samples_per_pixel" not in ds.scene_to_dict(lambert(32))
    d = ds.scene_to_dict(lambert(32, samples=16))
    assert d["samples_per_pixel"] == 16
    assert ds.scene_from_dict(json.loads(json.dumps(d))).samples_per_pixel == 16
    for bad in (0, 8, -4, 2.0, True, 2048):
        with pytest.raises(ValueError, match="samples_per_pixel must be a square number"):
            lambert(8, samples=bad)


def _fields(scene):
    return {k: getattr(scene, k) for k in ds.Scene.keys if k != "samples_per_pixel"}


@pytest.mark.parametrize("kind", sorted(LIGHT_KINDS))
def test_footprint_gradients_match_central_differences(kind):
    """Every material and light leaf, forward and reverse mode, float64, on a 2 x 2
    footprint render of a small sphere (its edge pixels mix covered and missed
    samples)."""
    mv = np.eye(4)
    mv[2, 3] = -3.0
    light = ds.Light(diffuse=(0.9, 0.7, 0.5), specular=(1.0, 0.9, 0.8), **LIGHT_KINDS[kind])
    scene = ds.Scene(
        viewport=ds.Viewport(10, 10),
        modelview=mv,
        lights=[light],
        material=ds.Material(specular=(0.7, 0.5, 0.3), shininess=12.0),
        clamp=False,
        light_model=ds.LightModel(local_viewer=kind == "spot"),
        samples_per_pixel=4,
    )
    import equinox as eqx
    from jax.flatten_util import ravel_pytree

    part = (scene.material, scene.lights, scene.light_model)
    params, static = eqx.partition(part, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    frags = ds.fragments(scene)

    def f(x):
        m, lights, lm = eqx.combine(unravel(x), static)
        s = eqx.tree_at(lambda s: (s.material, s.lights, s.light_model), scene, (m, lights, lm))
        return ds.shade(s, frags).reshape(-1)

    f = jax.jit(f)  # check_grads's evaluations and derivatives as programs, not op by op
    check_grads(f, (flat,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)
    assert float(jnp.abs(jax.jacfwd(f)(flat)).sum()) > 0


# ------------------------------------------------------- targets from another renderer

needs_mitsuba = pytest.mark.skipif(not mitsuba_ref.available(), reason="mitsuba not installed")
RHO = 0.6


@pytest.fixture(scope="module")
def antialiased():
    """Mitsuba 3: a diffuse sphere (reflectance 0.6, irradiance 1), box filter, 64
    jittered stratified samples per pixel, 128 x 128."""
    image = mitsuba_ref.render(
        {"type": "diffuse", "reflectance": {"type": "rgb", "value": RHO}},
        size=128,
        samples=64,
        jitter=True,
    )
    return image.astype(np.float32)


def _diffuse(result):
    return float(np.mean(result.params["material.diffuse"]))


@needs_mitsuba
def test_antialiased_target_fits_with_footprints_and_with_edges_left_out(antialiased):
    """The truth is rho E / pi. Point sampling misses by -3.9e-3 (measured; the edge
    pixels' partial coverage reads as darker shading); 64 samples per pixel recover it
    within 3e-4 (measured -4.4e-5), and leaving out the edge pixels within 5e-4
    (measured -1.9e-4)."""
    truth = RHO / math.pi
    start = dict(diffuse=0.3)
    point = ds.fit((lambert(**start), antialiased), "material.diffuse")
    assert _diffuse(point) / truth - 1 < -2e-3
    boxed = ds.fit((lambert(samples=64, **start), antialiased), "material.diffuse")
    assert boxed.status == "successful"
    assert abs(_diffuse(boxed) / truth - 1) < 3e-4
    edges = ds.fit((lambert(**start), antialiased), "material.diffuse", exclude_edges=True)
    assert abs(_diffuse(edges) / truth - 1) < 5e-4
    centre_covered = np.asarray(ds.fragments(lambert()).covered)
    left_out = int(np.sum(edge_pixels(lambert()) & centre_covered))
    assert left_out > 100 and point.residuals - edges.residuals == 3 * left_out


@needs_mitsuba
def test_select_model_on_an_antialiased_target_chooses_no_specular(antialiased):
    """With footprints that match the target's filter there is nothing for a specular
    term to explain (point sampling adds one: specular 0.0057 at shininess 2.4)."""
    scene = lambert(samples=64, diffuse=0.3)
    scene = eqx_material(scene, specular=(0.3, 0.3, 0.3, 1.0), shininess=20.0)
    choice = ds.select_model((scene, antialiased), starts={})
    assert "specular" not in choice.name, choice.report


def eqx_material(scene, **changes):
    import equinox as eqx

    m = scene.material
    new = ds.Material(
        ambient=m.ambient,
        diffuse=m.diffuse,
        specular=changes.get("specular", m.specular),
        emission=m.emission,
        shininess=changes.get("shininess", m.shininess),
    )
    return eqx.tree_at(lambda s: s.material, scene, new)


# ---------------------------------------------------------------------------- channels


def mono(size=32, diffuse=0.5):
    return ds.Scene(
        viewport=ds.Viewport(size, size),
        lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
        light_model=ds.LightModel(ambient=ZERO),
        material=ds.Material(ambient=ZERO, diffuse=(diffuse,) * 3 + (1.0,)),
        channels="mono",
    )


def test_mono_scene_with_a_colored_target_is_an_error_naming_the_options():
    rgb = np.asarray(ds.render(ds.Scene(**{**_fields(mono()), "channels": "rgb"})))
    colored = rgb * np.array([1.0, 0.8, 0.6])
    with pytest.raises(ValueError, match=r"channels differ.*'rgb'.*luminance"):
        ds.fit((mono(diffuse=0.3), colored), "material.diffuse")
    # Rec. 709 luminance of the colored target: diffuse 0.5 x the weighted sum.
    y = ds.fit((mono(diffuse=0.3), colored), "material.diffuse", luminance=True)
    want = 0.5 * (0.2126 * 1.0 + 0.7152 * 0.8 + 0.0722 * 0.6)
    assert abs(float(np.ravel(y.params["material.diffuse"])[0]) - want) < 1e-6
    # A gray RGB target (8-bit, as read from a PNG) is accepted for a mono scene.
    gray = np.round(rgb * 255) / 255
    r = ds.fit((mono(diffuse=0.3), gray.astype(np.float32)), "material.diffuse")
    assert abs(float(np.ravel(r.params["material.diffuse"])[0]) - 0.5) < 1e-3
    with pytest.raises(ValueError, match="luminance=True .* mono scene"):
        ds.fit((ds.Scene(**{**_fields(mono()), "channels": "rgb"}), rgb), "material.diffuse",
               luminance=True)  # fmt: skip


def test_fit_batch_takes_the_same_edge_and_channel_options():
    """fit_batch leaves out the same edge pixels and fits the same luminance as ds.fit:
    two colored targets (the hand-computed Rec. 709 luminance of each), edges out."""
    rgb = np.asarray(ds.render(ds.Scene(**{**_fields(mono()), "channels": "rgb"})))
    tints = np.array([[1.0, 0.8, 0.6], [0.2, 0.9, 0.4]])
    images = np.stack([rgb * t for t in tints])
    with pytest.raises(ValueError, match=r"channels differ.*luminance"):
        ds.fit_batch([(mono(diffuse=0.3), images)], "material.diffuse")
    batch = ds.fit_batch(
        [(mono(diffuse=0.3), images)], "material.diffuse", luminance=True, exclude_edges=True
    )
    for i, t in enumerate(tints):
        one = ds.fit((mono(diffuse=0.3), images[i]), "material.diffuse", luminance=True,
                     exclude_edges=True)  # fmt: skip
        want = 0.5 * float(np.dot([0.2126, 0.7152, 0.0722], t))
        assert abs(batch.values[i, 0] - want) < 1e-6
        covered = np.asarray(ds.fragments(mono()).covered)
        kept = int(np.sum(covered & ~edge_pixels(mono())))
        assert batch.results[i].residuals == one.residuals == kept < int(covered.sum())
    with pytest.raises(ValueError, match="exclude_edges: expected True or False"):
        ds.fit_batch([(mono(), images)], "material.diffuse", exclude_edges="yes")


def test_rgb_scene_with_a_one_channel_target_needs_gray_colors():
    target = np.asarray(ds.render(mono()))  # (H, W, 1)
    gray = ds.Scene(**{**_fields(mono(diffuse=0.3)), "channels": "rgb"})
    r = ds.fit((gray, target), "material.diffuse")
    np.testing.assert_allclose(r.params["material.diffuse"], [0.5] * 3, atol=1e-6)
    colored = ds.Scene(
        **{
            **_fields(mono()),
            "channels": "rgb",
            "material": ds.Material(ambient=ZERO, diffuse=(0.5, 0.4, 0.3, 1.0)),
        }
    )
    with pytest.raises(ValueError, match="one-channel target for an RGB scene whose colors"):
        ds.fit((colored, target[..., 0]), "material.diffuse")


@pytest.mark.parametrize("separable", [True, False])
def test_fit_with_footprints_over_a_clear_color_recovers_the_render(separable):
    """A 3 x 3 footprint render over a gray clear color (edge pixels mix it in, and
    no fitted color scales it): fitted back to 1e-8 by the closed-form colors and by
    the plain solve."""
    truth = dict(diffuse=(0.5, 0.4, 0.3, 1.0), specular=(0.4, 0.4, 0.4, 1.0), shininess=15.0)
    kw = dict(
        viewport=ds.Viewport(24, 24),
        lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
        clear_color=(0.3, 0.3, 0.3, 1.0),
        samples_per_pixel=9,
    )
    image = np.asarray(ds.render(ds.Scene(material=ds.Material(**truth), **kw)))
    start = ds.Scene(
        material=ds.Material(diffuse=(0.2,) * 3, specular=(0.2,) * 3, shininess=10.0), **kw
    )
    r = ds.fit((start, image), "material.diffuse,material.specular,material.shininess",
               separable=separable)  # fmt: skip
    np.testing.assert_allclose(r.params["material.diffuse"], truth["diffuse"][:3], atol=1e-8)
    np.testing.assert_allclose(r.params["material.shininess"], 15.0, atol=1e-6)
    if separable:  # the clear color's part is in the closed form's fixed rest
        assert r.method == "separable", r.method
