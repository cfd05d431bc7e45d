"""The verdict on a fit: parameters on their bounds, and whether the model explains the
images. Oracles: closed forms (a Lambert target, scipy's chi-squared), Gaussian noise of
known level, targets the model cannot explain (another specular lobe, a varying
shininess, an independent physically-based renderer)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import diffshade as ds
from diffshade import _verdict
from tests import mitsuba_ref

V = ds.Viewport(64, 64)
FREE = "material.diffuse,material.specular,material.shininess"


def scene(viewport=V, specular_model="blinn", light_model=None, **material):
    """The analytic sphere under one directional light, no ambient unless given."""
    material.setdefault("ambient", (0.0, 0.0, 0.0, 1.0))
    return ds.Scene(
        viewport=viewport,
        geometry=ds.Sphere(),
        lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
        light_model=light_model or ds.LightModel(ambient=(0.0, 0.0, 0.0, 1.0)),
        material=ds.Material(**material),
        specular_model=specular_model,
        clamp=False,
    )


GRAY = lambda v: (v, v, v, 1.0)
START = dict(diffuse=GRAY(0.4), specular=GRAY(0.3), shininess=20.0)


# ------------------------------------------------------------------ the statistics


@pytest.mark.parametrize("k, bound", [(50, 0.06), (1000, 4e-3), (17000, 3e-4)])
def test_chi2_tail_matches_scipy(k, bound):
    """Wilson-Hilferty against scipy's exact chi-squared tail, from p = 0.5 to 1e-4:
    the largest relative error measured is 4.4e-2 at k = 50, 2.8e-3 at 1000 and 1.7e-4
    at 17000 (a 64x64 sphere has about 9000 residuals); bounds about 1.4x those."""
    for p in (0.5, 0.1, 0.01, 1e-3, 1e-4):
        x = stats.chi2.isf(p, k)
        assert abs(_verdict.chi2_sf(x, k) / p - 1) < bound, (k, p)


def test_moran_matches_its_definition_with_a_dense_weight_matrix():
    """Moran's I and its normal deviate, from the textbook formulas with an explicit
    0/1 weight matrix over the 4-neighbour pairs of used samples (per channel), on an
    image with holes: the fragment-space sums (gathers over neighbour indices) agree."""
    rng = np.random.default_rng(3)
    h, w, c = 7, 9, 2
    e = rng.normal(size=(h, w, c)) + np.linspace(0, 1, w)[None, :, None]
    e[rng.random((h, w, c)) < 0.25] = np.nan
    used = np.flatnonzero(np.isfinite(e).reshape(-1))
    coords = [np.unravel_index(i, (h, w, c)) for i in used]
    n = len(used)
    W = np.zeros((n, n))
    for a, (ya, xa, ca) in enumerate(coords):
        for b, (yb, xb, cb) in enumerate(coords):
            W[a, b] = ca == cb and abs(ya - yb) + abs(xa - xb) == 1
    z = e.reshape(-1)[used] - e.reshape(-1)[used].mean()
    s0 = W.sum()
    expected = n / s0 * (z @ W @ z) / (z @ z)
    s1 = 0.5 * np.sum((W + W.T) ** 2)
    s2 = np.sum((W.sum(0) + W.sum(1)) ** 2)
    var = (n * n * s1 - n * s2 + 3 * s0**2) / ((n * n - 1) * s0**2) - 1 / (n - 1) ** 2
    p_expected = stats.norm.sf((expected + 1 / (n - 1)) / np.sqrt(var))
    value, p = _verdict.moran([e])
    assert value == pytest.approx(expected, rel=1e-12)
    assert p == pytest.approx(p_expected, rel=1e-9)


@pytest.mark.optimized  # it runs more than it compiles
def test_moran_null_rate_and_power():
    """Independent Gaussian residuals (with holes, as a mask leaves them): the rejection
    rate at 1% over 400 images lies within the binomial band (at most 3%), and the mean
    of I is -1/(n-1) within its standard error; a smooth field is rejected."""
    rng = np.random.default_rng(0)
    ps, values = [], []
    for _ in range(400):
        e = rng.normal(size=(24, 24, 3))
        e[rng.random((24, 24)) < 0.2] = np.nan
        value, p = _verdict.moran([e])
        ps.append(p)
        values.append(value)
    rate = np.mean(np.asarray(ps) < _verdict.ALPHA)
    assert rate <= 0.03, rate
    n = 24 * 24 * 3 * 0.8
    assert abs(np.mean(values) + 1 / (n - 1)) < 4 * np.std(values) / np.sqrt(400)
    y, x = np.mgrid[0:24, 0:24]
    smooth = np.sin(x / 5.0)[..., None] * np.ones(3) + 0.1 * rng.normal(size=(24, 24, 3))
    assert _verdict.moran([smooth])[1] < 1e-6


# ------------------------------------------------------------------------- bounds


def test_a_lambert_target_ends_on_the_specular_bound():
    """The issue's case: a Lambert target (128x128) fitted with diffuse, specular and
    shininess free from specular 0.3 and shininess 20."""
    v = ds.Viewport(128, 128)
    target = np.asarray(ds.render(scene(v, diffuse=GRAY(0.5), specular=GRAY(0.0))))
    r = ds.fit((scene(v, **START), target), FREE)
    assert r.status == "successful" and r.steps <= 30
    assert np.max(r.params["material.specular"]) <= 1e-8
    assert np.allclose(r.params["material.diffuse"], 0.5, rtol=1e-6, atol=0)
    assert r.at_bound == ["material.specular"]
    assert r.undetermined == [["material.shininess"]]
    j = r.to_json()
    assert j["stderr"]["material.shininess"] is None
    assert j["stderr"]["material.specular"] == [None, None, None]
    assert j["misfit"] is False and j["stderr_trustworthy"] is True
    assert any("material.specular is 0 at its bound" in s for s in r.report)


def test_an_absent_ambient_ends_on_its_bound():
    v = ds.Viewport(128, 128)
    target = np.asarray(ds.render(scene(v, diffuse=GRAY(0.5), specular=GRAY(0.0))))
    start = scene(v, ambient=GRAY(0.2), **START)
    r = ds.fit((start, target), "material.ambient," + FREE, noise=None)
    assert r.status == "successful" and r.steps <= 30
    assert np.max(r.params["material.ambient"]) <= 1e-8
    assert np.max(r.params["material.specular"]) <= 1e-8
    assert np.allclose(r.params["material.diffuse"], 0.5, rtol=1e-6, atol=0)
    assert set(r.at_bound) == {"material.ambient", "material.specular"}


def test_absent_attenuation_ends_on_its_bound():
    """A positional light with k_l = k_q = 0 at three distances, k_l and k_q free from
    0.2 and 0.1."""

    def at(z, kl, kq):
        return ds.Scene(
            viewport=V,
            geometry=ds.Sphere(),
            lights=(
                ds.Light(
                    position=(1.0, 1.0, z, 1.0), linear_attenuation=kl, quadratic_attenuation=kq
                ),
            ),
            material=ds.Material(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=20.0),
        )

    views = [(at(z, 0.2, 0.1), np.asarray(ds.render(at(z, 0.0, 0.0)))) for z in (2.0, 4.0, 8.0)]
    free = "lights[0].linear_attenuation,lights[0].quadratic_attenuation"
    r = ds.fit(views, free)
    assert r.status == "successful" and r.steps <= 40
    assert r.params["lights[0].linear_attenuation"] <= 1e-8
    assert r.params["lights[0].quadratic_attenuation"] <= 1e-8
    # Targets brighter than k_c = 1 allows: the unconstrained optimum is negative, so the
    # bound is active: both end exactly on 0, reported as such (and the fit a misfit).
    bright = [(at(z, 0.2, 0.1), 1.1 * np.asarray(ds.render(at(z, 0.0, 0.0)))) for z in (2.0, 4.0)]
    r = ds.fit(bright, free)
    assert r.params["lights[0].linear_attenuation"] == 0.0
    assert r.params["lights[0].quadratic_attenuation"] == 0.0
    assert set(r.at_bound) == {"lights[0].linear_attenuation", "lights[0].quadratic_attenuation"}


# ------------------------------------------------------------------------- misfit


@pytest.mark.optimized  # it runs more than it compiles
def test_noise_alone_is_rarely_a_misfit():
    """diffshade's own render plus Gaussian noise (sigma 0.01), noise not given and
    given: 30 draws, at most 2 misfits each way (expected 0.3 at the 1% level;
    P(3 or more) = 0.3%). The experiment runs 100 draws."""
    truth = scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=25.0)
    image = np.asarray(ds.render(truth))
    rng = np.random.default_rng(1)
    unknown = given = 0
    for _ in range(30):
        noisy = image + rng.normal(0.0, 0.01, image.shape)
        unknown += bool(ds.fit((scene(**START), noisy), FREE).misfit)
        given += bool(ds.fit((scene(**START), noisy), FREE, noise=0.01).misfit)
    assert unknown <= 2 and given <= 2, (unknown, given)


def test_rounding_is_never_a_misfit():
    """An 8-bit target of a noise-free render: residuals at the quantization floor."""
    truth = scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=25.0)
    target = ds.to_8bit(np.asarray(ds.render(truth)))
    r = ds.fit((scene(**START), target), FREE)
    assert r.misfit is False, r.fit_quality


def test_the_mirror_vector_lobe_fitted_with_blinn_is_a_misfit():
    truth = scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=25.0, specular_model="phong")
    r = ds.fit((scene(**START), np.asarray(ds.render(truth))), FREE)
    assert r.misfit is True
    assert r.to_json()["stderr_trustworthy"] is False
    assert any("does not explain" in s for s in r.report)


def test_a_shininess_that_varies_across_the_sphere_is_a_misfit():
    left = np.asarray(ds.render(scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=8.0)))
    right = np.asarray(ds.render(scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=60.0)))
    target = np.concatenate([left[:, :32], right[:, 32:]], axis=1)
    for noise in (None, 1e-3):
        r = ds.fit((scene(**START), target), FREE, noise=noise)
        assert r.misfit is True, (noise, r.fit_quality)


needs_mitsuba = pytest.mark.skipif(not mitsuba_ref.available(), reason="mitsuba not installed")


@needs_mitsuba
def test_mitsuba_lambert_is_explained_and_rough_plastic_is_not():
    """Mitsuba 3 (scalar_rgb, pixel centres): a diffuse BSDF of reflectance 0.6 under
    irradiance 1 is diffshade's Lambert term with diffuse 0.6/pi (to float32
    rounding: no misfit); a rough plastic sphere (a microfacet lobe over a Fresnel-
    weighted base) fitted with Blinn-Phong is a misfit, with and without a noise."""
    rho = 0.6
    diffuse = mitsuba_ref.render({"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}})
    r = ds.fit((scene(**START), diffuse.astype(np.float32)), FREE)
    assert np.allclose(r.params["material.diffuse"], rho / np.pi, rtol=1e-5, atol=0)
    assert r.misfit is False, r.fit_quality
    plastic = mitsuba_ref.render(
        {
            "type": "roughplastic",
            "distribution": "ggx",
            "alpha": 0.15,
            "diffuse_reflectance": {"type": "rgb", "value": 0.4},
        }
    )
    for noise in (None, 1e-3):
        r = ds.fit((scene(**START), plastic.astype(np.float32)), FREE, noise=noise)
        assert r.misfit is True, (noise, r.fit_quality)
        assert r.to_json()["stderr_trustworthy"] is False


def test_fit_and_fit_batch_agree_item_by_item():
    """One engine: ds.fit and ds.fit_batch on the same items (a full model, a Lambert
    target whose specular ends on its bound, a mirror-vector target that misfits, an
    all-NaN target with no information) give the same values (1e-8 relative), statuses,
    undetermined groups, parameters on bounds, verdicts and JSON fields."""
    full = np.asarray(ds.render(scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=25.0)))
    lambert = np.asarray(ds.render(scene(diffuse=GRAY(0.5), specular=GRAY(0.0))))
    mirror = np.asarray(
        ds.render(
            scene(diffuse=GRAY(0.5), specular=GRAY(0.5), shininess=25.0, specular_model="phong")
        )
    )
    empty = np.full_like(full, np.nan)
    images = np.stack([full, lambert, mirror, empty])
    batch = ds.fit_batch([(scene(**START), images)], FREE)
    for i, image in enumerate(images):
        one = ds.fit((scene(**START), image), FREE)
        item = batch[i]
        assert item["status"] == one.status, i
        np.testing.assert_allclose(batch.values[i], one.values, rtol=1e-8, atol=1e-12)
        assert item["undetermined"] == one.undetermined, i
        assert item["at_bound"] == one.at_bound, i
        assert item["misfit"] == one.misfit, i
        assert set(item) >= set(one.to_json()), i
    assert [batch[i]["misfit"] for i in range(4)] == [False, False, True, None]
    assert batch[3]["status"] == "no_information"


def test_select_model_on_a_lambert_image_chooses_no_specular():
    """A term the image lacks: the larger candidates end on its bound, the rounding
    floor ties them, and the smaller model wins; a misfitting candidate (diffuse only,
    no ambient, on an image with ambient) is never chosen over one that explains."""
    v = ds.Viewport(64, 64)
    s = scene(
        v,
        light_model=ds.LightModel(),
        ambient=GRAY(0.2),
        diffuse=GRAY(0.5),
        specular=GRAY(0.0),
        shininess=20.0,
    )
    image = np.asarray(ds.render(s))
    sel = ds.select_model((s, image))
    assert sel.name == "ambient+diffuse", sel.summary()
    assert sel.explained
    cands = {"diffuse": ["material.diffuse"], "both": ["material.ambient", "material.diffuse"]}
    sel = ds.select_model((s, image), cands)
    assert sel.fits["diffuse"].misfit is True and sel.name == "both"


def test_misfit_experiment_quick(tmp_path):
    """``experiments/misfit.py --quick`` (10 draws, 32x32): noise alone raises the flag
    at most twice in each group of 10 fits; every target the model cannot explain is
    flagged noise-free and in every draw at sigma 0.001. At sigma 0.01 a 32x32 image
    hides some of them (measured: the mirror-vector lobe 1 and 4 of 10, GGX 0.3 rough
    plastic 1 and 2): the full run's rates are in ``results/misfit``."""
    import json

    from tests.experiment_runs import run_script

    r = run_script("misfit.py", tmp_path, "--seed", "3")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "misfit.json").read_text())["summary"]
    for key, s in summary.items():
        if s["target"] == "own":
            assert s["misfits"] <= 2, (key, s)
        elif s["sigma"] < 0.01:
            assert s["misfits"] == s["fits"], (key, s)


def test_a_plain_solve_restarts_from_the_scan_where_it_ends_on_a_wrong_bound():
    """From a shininess 30x above the truth the bounded plain solve runs the shininess
    to its bound 0 (the specular then a constant term): measured, shininess 0 and a
    relative error of 29. The shininess scan beats that, and the restart from it
    recovers the truth."""
    truth = np.array([0.5, 0.4, 0.3, 0.4, 0.5, 0.6, 25.0])
    signs = np.array([-1, 1, 1, 1, 1, 1, 1])
    start = truth * 30.0**signs

    def at(v):  # GL's default ambient terms and the clamp, as stability.py's scenes
        return ds.Scene(
            viewport=V,
            geometry=ds.Sphere(),
            lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
            material=ds.Material(
                diffuse=(*v[:3], 1.0), specular=(*v[3:6], 1.0), shininess=float(v[6])
            ),
        )

    image = np.asarray(ds.render(at(truth)))
    r = ds.fit((at(start), image), FREE, separable=False)
    assert r.status == "successful"
    np.testing.assert_allclose(r.values, truth, rtol=1e-6)
    assert r.at_bound == []
