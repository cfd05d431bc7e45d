"""Model selection: the generating model is picked from the nested candidates, on
direct renders and on data_synth's ``nested`` preset; switched-off terms, starts,
scores, ties, failures and bad candidates.

All scenes share one structure (a 32x32 analytic sphere under the lecture's ortho, one
white positional light, spot cutoff 30, 20 or 180), so the fits share compiles.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import NESTED, Candidate, _select, select_model

SIZE = 32
SIGMA = 0.01
MODELS = tuple(NESTED)
LIGHT_AT = 3.0 * np.array([0.3, 0.25, 0.92]) / np.linalg.norm([0.3, 0.25, 0.92])
CONE_TARGET = np.array([0.55, 0.45, 0.3])  # the cone's axis passes here: its edge crosses
AD = ["material.ambient", "material.diffuse"]


def scene(model: str, *, cone: bool = True) -> ds.Scene:
    """A scene of ``model`` (the terms it lacks at their off values; the spot exponent 0
    without spot), its light with a spot cone (cutoff 30) or, without ``cone``, none."""
    terms = model.split("+")
    spot = "spot" in terms
    light = ds.Light(
        position=(*LIGHT_AT, 1.0),
        diffuse=(1.0, 1.0, 1.0),
        specular=(1.0, 1.0, 1.0),
        linear_attenuation=0.3 if "attenuation" in terms else 0.0,
        quadratic_attenuation=0.1 if "attenuation" in terms else 0.0,
        spot_direction=tuple((CONE_TARGET - LIGHT_AT) / np.linalg.norm(CONE_TARGET - LIGHT_AT)),
        spot_cutoff=30.0 if cone else 180.0,
        spot_exponent=3.0 if spot else 0.0,
    )
    material = ds.Material(
        ambient=(0.3, 0.2, 0.1),
        diffuse=(0.6, 0.45, 0.3),
        specular=(0.7, 0.6, 0.5) if "specular" in terms else (0.0, 0.0, 0.0),
        shininess=30.0,
    )
    s = ds.Scene(
        viewport=ds.Viewport(SIZE, SIZE),
        projection=ds.lecture_ortho(SIZE, SIZE),
        modelview=np.eye(4),
        lights=[light],
        material=material,
        light_model=ds.LightModel(ambient=(0.2, 0.2, 0.2)),
        geometry=ds.Sphere(1.0),
        shade_model="smooth",
    )
    return ds.cast(s, jnp.float32)


def image(model: str, seed: int, sigma: float = SIGMA) -> np.ndarray:
    truth = scene(model, cone="spot" in model)
    clean = np.asarray(ds.render(ds.cast(truth, jnp.float64)))
    return (clean + sigma * np.random.default_rng(seed).normal(size=clean.shape)).astype(np.float32)


def test_cone_edge_crosses_the_sphere():
    """The premise of the spot cases: the cone darkens part, not all, of the lit sphere."""
    on = np.asarray(ds.render(ds.cast(scene(MODELS[3]), jnp.float64)))
    off = np.asarray(ds.render(ds.cast(scene(MODELS[3], cone=False), jnp.float64)))
    lit = off.sum(-1) > 0.3  # above the ambient floor
    dark = lit & (on.sum(-1) < off.sum(-1) - 0.1)
    assert 0.1 < dark.sum() / lit.sum() < 0.9


@pytest.mark.parametrize("index", range(4), ids=MODELS)
def test_picks_the_generating_model(index):
    model = MODELS[index]
    sel = select_model((scene(model), image(model, seed=index)), noise=SIGMA, start="defaults")
    assert sel.name == model, sel.summary()
    assert set(sel.scores) == set(MODELS) and not sel.skipped
    assert all(math.isfinite(v) for v in sel.scores.values())
    assert sel.k == {MODELS[0]: 6, MODELS[1]: 10, MODELS[2]: 12, MODELS[3]: 13}
    # the chosen fit explains the image to the noise level, and smaller models do not
    assert sel.rss[model] / SIGMA**2 / sel.n == pytest.approx(1.0, abs=0.15)
    for smaller in MODELS[:index]:
        assert sel.scores[smaller] - sel.scores[model] > 50
    if "attenuation" not in model:  # one image pins the albedo only poorly against k_l, k_q
        np.testing.assert_allclose(sel.fit.params["material.diffuse"], [0.6, 0.45, 0.3], rtol=0.05)
    if "specular" in model:
        assert sel.fit.params["material.shininess"] == pytest.approx(30.0, rel=0.1)
    assert sel.criterion.startswith("BIC = RSS / sigma^2 + k ln n")
    assert sel.report[0].startswith(f"chose {model}")
    assert model in sel.summary()


def test_switched_off_terms_in_the_fitted_scenes():
    sel = select_model((scene(MODELS[1]), image(MODELS[1], seed=1)), noise=SIGMA, start="defaults")
    ad = sel.fits[MODELS[0]].scene
    np.testing.assert_array_equal(np.asarray(ad.material.specular)[:3], 0.0)
    for name in MODELS[:3]:
        light = sel.fits[name].scene.lights[0]
        assert light.spot_cutoff == 180.0
    light = sel.fits[MODELS[1]].scene.lights[0]
    assert float(light.linear_attenuation) == 0 and float(light.quadratic_attenuation) == 0
    assert float(light.constant_attenuation) == 1
    assert sel.fits[MODELS[3]].scene.lights[0].spot_cutoff == 30.0
    assert sel.candidates[MODELS[0]].off == ("specular", "lights[0].attenuation", "lights[0].spot")
    assert sel.candidates[MODELS[3]].off == ()


def test_unknown_noise_profile_likelihood():
    model = MODELS[2]
    sel = select_model((scene(model), image(model, seed=7)), start="defaults")
    assert sel.name == model, sel.summary()
    assert sel.criterion.startswith("BIC = n ln(RSS / n) + k ln n")
    n = sel.n
    for name, s in sel.scores.items():
        assert s == pytest.approx(n * math.log(sel.rss[name] / n) + sel.k[name] * math.log(n))
    assert sel.fit.noise_source == "residuals"


def test_noise_free_images_pick_the_smallest_exact_model():
    """Exact fits tie at the quantization floor; the penalty then decides."""
    model = MODELS[1]
    clean = np.asarray(ds.render(ds.cast(scene(model, cone=False), jnp.float64)))
    sel = select_model((scene(model), clean.astype(np.float32)), start="defaults")
    assert sel.name == model, sel.summary()


def test_nested_dataset(tmp_path):
    """The 95% requirement in small: 20 samples of data_synth's nested preset (5 per
    model) at 32x32, sigma 0.01. The samples' scenes as generated: without a spot cone
    where the model has none, so there the spot candidate is skipped (no effect)."""
    data_synth = pytest.importorskip("data_synth")
    data_synth.generate(
        tmp_path, n=20, seed=3, preset="nested", noise="gaussian:0.01", size=SIZE, progress=False
    )
    right, wrong = 0, []
    for sample in data_synth.load(tmp_path):
        views = [(v.scene, v.image) for v in sample.views]
        sel = select_model(views, noise=0.01, start="defaults")
        if sel.name == sample.model:
            right += 1
        else:
            wrong.append((sample.id, sample.model, sel.name, sel.report))
        if "spot" not in sample.model:
            assert "cutoff 180" in sel.skipped[MODELS[3]]
    assert right >= 18, wrong


# ------------------------------------------------------------------ candidates


def test_plain_lists_infer_the_off_terms():
    s = scene(MODELS[3])
    got = _select.resolve_candidates(
        {"a": AD, "b": [*AD, "material.specular", "material.shininess"]}, s
    )
    assert got["a"] == Candidate(tuple(AD), ("specular",))
    assert got["b"].off == ()
    # a term free in no candidate is known, never switched off
    got = _select.resolve_candidates({"a": AD, "b": [*AD, "lights[0].spot_exponent"]}, s)
    assert got["a"].off == ("lights[0].spot",)
    got = _select.resolve_candidates({"c": "material.diffuse, material.ambient"}, s)
    assert got["c"].free == ("material.diffuse", "material.ambient")


def test_switch_off():
    s = scene(MODELS[3])
    off = _select.switch_off(s, ["lights[0].spot", "lights[0].attenuation", "specular"])
    light = off.lights[0]
    assert light.spot_cutoff == 180.0 and float(light.spot_exponent) == 0.0
    assert light.positional and float(light.linear_attenuation) == 0.0
    np.testing.assert_array_equal(np.asarray(off.material.specular), [0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(off.material.diffuse), np.asarray(s.material.diffuse))
    assert _select.term_of("lights[2].quadratic_attenuation") == "lights[2].attenuation"
    assert _select.term_of("lights[0].diffuse") is None


def test_starts_replace_off_values():
    s = scene(MODELS[0], cone=False)
    free = list(NESTED[MODELS[3]].free)
    started = _select.with_starts(s, free)
    assert float(started.material.shininess) == 30.0  # nonzero: kept
    np.testing.assert_allclose(np.asarray(started.material.specular)[:3], 0.5)
    assert float(started.lights[0].linear_attenuation) == pytest.approx(0.1)
    assert float(started.lights[0].spot_exponent) == 2.0
    np.testing.assert_allclose(np.asarray(started.material.diffuse)[:3], [0.6, 0.45, 0.3])
    default = _select.with_starts(s, free, "defaults")
    np.testing.assert_allclose(np.asarray(default.material.diffuse)[:3], 0.5)
    assert float(default.material.shininess) == 20.0


def test_ties_go_to_fewer_numbers_then_the_earlier_candidate():
    view = (scene(MODELS[0], cone=False), image(MODELS[0], seed=2))
    sel = select_model(view, {"x": AD, "y": AD}, noise=SIGMA)
    assert sel.scores["x"] == sel.scores["y"] and sel.name == "x"
    sel = select_model(view, {"y": AD, "x": AD}, noise=SIGMA)
    assert sel.name == "y"


def test_a_failing_candidate_is_skipped_with_its_reason():
    view = (scene(MODELS[0], cone=False), image(MODELS[0], seed=2))
    # Under separable=True, fit refuses a material color free with its light's color.
    cands = {"good": AD, "bad": [*AD, "lights[0].diffuse"]}
    sel = select_model(view, cands, noise=SIGMA, separable=True)
    assert sel.name == "good" and "bad" not in sel.scores
    assert "ValueError" in sel.skipped["bad"] and "separable=True" in sel.skipped["bad"]
    assert any(r.startswith("skipped bad") for r in sel.report)
    with pytest.raises(RuntimeError, match="no candidate could be scored"):
        select_model(view, {"bad": cands["bad"]}, noise=SIGMA, separable=True)


def test_non_finite_fits_are_skipped(monkeypatch):
    real = _select.fit

    def fake(views, free, **kw):
        f = real(views, free, **kw)
        if "material.specular" in free:
            return dataclasses.replace(f, rms=float("nan"))
        return f

    monkeypatch.setattr(_select, "fit", fake)
    view = (scene(MODELS[0], cone=False), image(MODELS[0], seed=2))
    cands = {k: NESTED[k] for k in MODELS[:2]}
    sel = select_model(view, cands, noise=SIGMA, starts={})
    assert sel.name == MODELS[0] and "non-finite" in sel.skipped[MODELS[1]]


def test_void_candidates_are_skipped():
    directional = eqx.tree_at(
        lambda s: s.lights,
        scene(MODELS[0], cone=False),
        (ds.Light(position=(0.3, 0.3, 1.0, 0.0)),),
    )
    view = (directional, np.zeros((SIZE, SIZE, 3), np.float32))
    with pytest.raises(RuntimeError, match="directional"):
        select_model(view, {"att": [*AD, "lights[0].linear_attenuation"]})


@pytest.mark.parametrize(
    ("candidates", "match"),
    [
        ({}, "non-empty mapping"),
        ([AD], "non-empty mapping"),
        ({"a": []}, r"candidates\['a'\]: no free parameters"),
        ({"a": [1, 2]}, "expected parameter names"),
        ({"a": ["material.difuse"]}, r"candidates\['a'\]: free parameter 'material.difuse'"),
        ({"a": ["lights[3].spot_exponent"]}, "is not one of"),
        ({"": AD}, "non-empty strings"),
        ({"a": Candidate(tuple(AD), ("glow",))}, "'glow' is not a term"),
        ({"a": Candidate(tuple(AD), ("lights[4].spot",))}, "names a light the scene does not"),
        ({"a": Candidate(tuple(AD), ("diffuse",))}, "both switched off and free"),
    ],
)
def test_bad_candidates(candidates, match):
    view = (scene(MODELS[0]), np.zeros((SIZE, SIZE, 3), np.float32))
    with pytest.raises(ValueError, match=match):
        select_model(view, candidates)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(criterion="hqc"), "criterion must be one of bic, aic"),
        (dict(noise=-1.0), "noise must be"),
        (dict(noise=float("nan")), "noise must be"),
        (dict(start="truth"), "start must be"),
        (dict(starts={"material.shine": (1.0,)}), "starts: free parameter"),
        (dict(starts={"material.shininess": (-1.0,)}), "finite numbers >= 0"),
        (dict(free=AD), "come from the candidates"),
    ],
)
def test_bad_options(kwargs, match):
    view = (scene(MODELS[0]), np.zeros((SIZE, SIZE, 3), np.float32))
    with pytest.raises(ValueError, match=match):
        select_model(view, **kwargs)


def test_score_formulas():
    assert _select.score(2.0, 100, 3, noise=0.5) == pytest.approx(8.0 + 3 * math.log(100))
    assert _select.score(2.0, 100, 3, noise=0.5, criterion="aic") == pytest.approx(14.0)
    assert _select.score(2.0, 100, 3) == pytest.approx(100 * math.log(0.02) + 3 * math.log(100))
