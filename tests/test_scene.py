"""GL defaults, validation of bad input, and the JSON schema."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffshade as ds


def arr(x):
    return np.asarray(x, dtype=float).tolist()


def test_gl_defaults():
    """A scene built with no arguments equals OpenGL's documented defaults (GL 2.1, 6.9-6.11)."""
    s = ds.Scene()
    m = s.material
    assert arr(m.ambient) == [0.2, 0.2, 0.2, 1.0]
    assert arr(m.diffuse) == [0.8, 0.8, 0.8, 1.0]
    assert arr(m.specular) == [0.0, 0.0, 0.0, 1.0]
    assert arr(m.emission) == [0.0, 0.0, 0.0, 1.0]
    assert float(m.shininess) == 0.0
    assert arr(s.light_model.ambient) == [0.2, 0.2, 0.2, 1.0]
    assert s.light_model.local_viewer is False and s.light_model.two_side is False
    assert s.light_model.color_control == "single_color"
    assert s.lights == ()
    assert (s.viewport.width, s.viewport.height) == (500, 500)
    assert arr(s.modelview) == np.eye(4).tolist()
    assert arr(s.clear_color) == [0.0, 0.0, 0.0, 0.0]
    assert isinstance(s.projection, ds.Ortho)
    p = s.projection
    assert [float(getattr(p, k)) for k in p.keys] == [-1.5, 1.5, -1.5, 1.5, -10.0, 10.0]
    assert isinstance(s.geometry, ds.Sphere) and float(s.geometry.radius) == 1.0
    assert (s.shade_model, s.specular_model, s.channels, s.clamp, s.normalize) == (
        "smooth",
        "blinn",
        "rgb",
        True,
        False,
    )
    assert s.back_material is None


def test_light_i_takes_gl_lighti_defaults():
    s = ds.Scene(lights=[ds.Light(), ds.Light(), ds.Light()])
    for i, light in enumerate(s.lights):
        assert arr(light.position) == [0.0, 0.0, 1.0, 0.0]
        assert arr(light.ambient) == [0.0, 0.0, 0.0, 1.0]
        white = [1.0, 1.0, 1.0, 1.0] if i == 0 else [0.0, 0.0, 0.0, 1.0]
        assert arr(light.diffuse) == white and arr(light.specular) == white
        assert arr(light.spot_direction) == [0.0, 0.0, -1.0]
        assert float(light.spot_exponent) == 0.0 and light.spot_cutoff == 180.0
        assert [float(getattr(light, k)) for k in light.attenuations] == [1.0, 0.0, 0.0]
        assert light.positional is False


def test_lecture_reshape_widens_by_aspect():
    wide = ds.Scene(viewport=ds.Viewport(1000, 500)).projection
    assert [float(wide.left), float(wide.right), float(wide.bottom), float(wide.top)] == [
        -3.0,
        3.0,
        -1.5,
        1.5,
    ]
    tall = ds.Scene(viewport=ds.Viewport(250, 500)).projection
    assert [float(tall.bottom), float(tall.top)] == [-3.0, 3.0]


def test_colors_take_three_or_four_numbers_or_one():
    assert arr(ds.Material(diffuse=(0.1, 0.2, 0.3)).diffuse) == pytest.approx([0.1, 0.2, 0.3, 1])
    assert arr(ds.Scene(material=ds.Material(diffuse=0.5)).material.diffuse) == [0.5, 0.5, 0.5, 1]
    mono = ds.Scene(channels="mono", material=ds.Material(diffuse=0.5))
    assert mono.material.diffuse.shape == () and float(mono.material.ambient) == pytest.approx(0.2)
    assert mono.shape == (500, 500, 1)
    with pytest.raises(ValueError, match=r"material.diffuse: a mono scene"):
        ds.Scene(channels="mono", material=ds.Material(diffuse=(0.1, 0.2, 0.3)))


def test_negative_colors_are_legal():
    s = ds.Scene(lights=[ds.Light(diffuse=(-1, 0, 0))], material=ds.Material(diffuse=(-0.5, 0, 0)))
    assert float(s.lights[0].diffuse[0]) == -1.0


@pytest.mark.parametrize(
    "build,match",
    [
        (lambda: ds.Material(diffuse=(1, 2)), r"Material.diffuse takes 3 or 4 numbers"),
        (lambda: ds.Material(diffuse=(1, 2, 3, 4, 5)), r"Material.diffuse takes 3 or 4"),
        (lambda: ds.Material(diffuse=(np.nan, 0, 0)), r"Material.diffuse must be finite"),
        (lambda: ds.Material(specular=(np.inf, 0, 0)), r"Material.specular must be finite"),
        (lambda: ds.Material(shininess=-1.0), r"Material.shininess must be >= 0"),
        (lambda: ds.Material(shininess=np.nan), r"Material.shininess must be finite"),
        (lambda: ds.Material(shininess="shiny"), r"Material.shininess must be numeric"),
        (lambda: ds.Light(spot_cutoff=95.0), r"spot_cutoff must be in \[0, 90\] or exactly 180"),
        (lambda: ds.Light(spot_cutoff=-1.0), r"spot_cutoff must be in \[0, 90\]"),
        (lambda: ds.Light(spot_exponent=-2.0), r"Light.spot_exponent must be >= 0"),
        (lambda: ds.Light(linear_attenuation=-0.1), r"Light.linear_attenuation must be >= 0"),
        (lambda: ds.Light(constant_attenuation=0.0), r"are all 0"),
        (lambda: ds.Light(position=(1, 2, 3)), r"Light.position takes 4 numbers"),
        (lambda: ds.Light(position=(0, 0, 0, 0)), r"directional light .* nonzero direction"),
        (lambda: ds.Light(position=(1, 0, np.inf, 1)), r"Light.position must be finite"),
        (
            lambda: ds.Light(spot_direction=(0, 0, 0), spot_cutoff=30.0),
            r"spot_direction must be nonzero",
        ),
        (lambda: ds.Viewport(0, 10), r"Viewport.width must be an integer in \[1, 16384\]"),
        (lambda: ds.Viewport(10, 2.5), r"Viewport.height must be an integer"),
        (lambda: ds.Ortho(1, 1, -1, 1, -1, 1), r"Ortho.left and Ortho.right must differ"),
        (lambda: ds.Frustum(-1, 1, -1, 1, 0.0, 10), r"Frustum.near must be > 0"),
        (lambda: ds.Perspective(190.0, 1.0, 1.0, 10.0), r"Perspective.fovy must be in \(0, 180\)"),
        (lambda: ds.Sphere(radius=0.0), r"Sphere.radius must be > 0"),
        (lambda: ds.Scene(shade_model="gouraud"), r"Scene.shade_model must be one of 'smooth'"),
        (lambda: ds.Scene(channels="rgba"), r"Scene.channels must be one of"),
        (lambda: ds.Scene(clamp=1), r"Scene.clamp must be one of False, True"),
        (lambda: ds.Scene(normalize="yes"), r"Scene.normalize must be one of"),
        (lambda: ds.Scene(modelview=np.eye(3)), r"Scene.modelview takes a 4x4"),
        (lambda: ds.Scene(modelview=np.diag([1, 1, 0, 1.0])), r"must be invertible"),
        (lambda: ds.Scene(modelview=np.full((4, 4), np.nan)), r"Scene.modelview must be finite"),
        (lambda: ds.Scene(material="red"), r"Scene.material must be a Material"),
        (
            lambda: ds.LightModel(color_control="separate"),
            r"LightModel.color_control must be one of",
        ),
    ],
)
def test_bad_input_names_the_field(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_large_shininess_is_accepted():
    assert float(ds.Material(shininess=1e4).shininess) == 1e4


def test_near_greater_than_far_is_legal_for_ortho():
    ds.Scene(projection=ds.Ortho(-1, 1, -1, 1, 10, -10))


LECTURE_JSON = {
    "viewport": {"width": 500, "height": 500},
    "clear_color": [0, 0, 0, 0],
    "projection": {
        "type": "ortho",
        "left": -1.5,
        "right": 1.5,
        "bottom": -1.5,
        "top": 1.5,
        "near": -10,
        "far": 10,
    },
    "modelview": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "shade_model": "phong",
    "specular_model": "blinn",
    "channels": "rgb",
    "clamp": True,
    "light_model": {
        "ambient": [0.2, 0.2, 0.2, 1],
        "local_viewer": False,
        "two_side": False,
        "color_control": "single_color",
    },
    "lights": [
        {
            "position": [1, 1, 1, 0],
            "ambient": [0, 0, 0, 1],
            "diffuse": [1, 1, 1, 1],
            "specular": [1, 1, 1, 1],
            "spot_direction": [0, 0, -1],
            "spot_exponent": 0,
            "spot_cutoff": 180,
            "constant_attenuation": 1,
            "linear_attenuation": 0,
            "quadratic_attenuation": 0,
        }
    ],
    "material": {
        "ambient": [0.2, 0.2, 0.2, 1],
        "diffuse": [0.5, 0.5, 0.5, 1],
        "specular": [1, 1, 1, 1],
        "emission": [0, 0, 0, 1],
        "shininess": 25,
    },
    "geometry": {"type": "sphere", "radius": 1.0},
}


def test_issue_example_json_loads():
    s = ds.load_scene(LECTURE_JSON)
    assert float(s.material.shininess) == 25.0 and s.shade_model == "phong"
    assert arr(s.lights[0].position) == [1, 1, 1, 0]


def test_empty_json_is_the_gl_default_scene():
    assert ds.scene_to_dict(ds.load_scene({})) == ds.scene_to_dict(ds.Scene())


@pytest.mark.parametrize("channels", ["rgb", "mono"])
def test_json_round_trip(tmp_path, channels):
    s = ds.Scene(
        channels=channels,
        viewport=ds.Viewport(64, 48),
        projection=ds.Perspective(40.0, 4 / 3, 1.0, 20.0),
        modelview=[[1, 0, 0, 0.1], [0, 1, 0, -0.2], [0, 0, 1, -5], [0, 0, 0, 1]],
        lights=[
            ds.Light(
                position=(1, 2, 3, 1), spot_cutoff=30.0, spot_exponent=2.0, linear_attenuation=0.1
            ),
            ds.Light(position=(0, 1, 0, 0), diffuse=0.5),
        ],
        material=ds.Material(diffuse=0.3, shininess=12.0),
        back_material=ds.Material(diffuse=0.7),
        light_model=ds.LightModel(two_side=True, local_viewer=True),
        normalize="rescale",
    )
    path = tmp_path / "scene.json"
    ds.save_scene(s, path)
    d = json.loads(path.read_text())
    again = ds.load_scene(path)
    assert ds.scene_to_dict(again) == ds.scene_to_dict(s) == d
    if channels == "mono":
        assert d["material"]["diffuse"] == pytest.approx(0.3)


@pytest.mark.parametrize(
    "d,match",
    [
        (
            {"material": {"shinyness": 3}},
            r"material: unknown key 'shinyness' \(did you mean 'shininess'\?\); "
            r"allowed keys: ambient, diffuse, emission, shininess, specular",
        ),
        (
            {"lights": [{"positon": [0, 0, 1, 0]}]},
            r"lights\[0\]: unknown key 'positon' \(did you mean 'position'\?\)",
        ),
        ({"colour": 1}, r"scene: unknown key 'colour'"),
        ({"lights": [{}, {"spot_cutoff": 120}]}, r"lights\[1\]: Light.spot_cutoff must be in"),
        (
            {"projection": {"type": "fisheye"}},
            r"projection.type must be one of ortho, frustum, perspective",
        ),
        ({"projection": {"type": "perspective", "fov": 40}}, r"projection: unknown key 'fov'"),
        ({"geometry": {"type": "cube"}}, r"geometry.type must be one of"),
        ({"viewport": {"width": -3}}, r"viewport: Viewport.width must be an integer"),
        ({"lights": {"position": [0, 0, 1, 0]}}, r"lights: expected a list"),
        ({"material": {"diffuse": "red"}}, r'material.diffuse: expected a number .*got "red"'),
        (
            {"material": {"diffuse": [1, "a", 0]}},
            r'material.diffuse: expected a number or a list of numbers, got \[1, "a", 0\]',
        ),
    ],
)
def test_bad_json(d, match):
    with pytest.raises(ValueError, match=match):
        ds.load_scene(d)


def test_bad_json_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene file not found"):
        ds.load_scene(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        ds.load_scene(bad)


def test_cast_changes_every_float_leaf():
    import jax.numpy as jnp

    s = ds.cast(ds.lecture_scene(), jnp.float32)
    assert s.dtype == jnp.float32 and ds.render(s).dtype == jnp.float32


def test_fitted_values_go_into_the_scene_keeping_alpha_and_w():
    """A fit's values in its scene (``inject_values``, the report's fast path): RGB and
    xyz replaced, alpha and w kept, a gray 0-d color made RGBA, scalars replaced, every
    floating leaf in the asked dtype; and the same scene as the traced ``inject``."""
    import equinox as eqx
    import jax.numpy as jnp

    from diffshade._params import inject, inject_values, resolve

    s = ds.Scene(
        lights=[ds.Light(position=(1.0, 2.0, 3.0, 0.0))],
        material=ds.Material(diffuse=(0.1, 0.2, 0.3, 0.7), shininess=5.0),
    )
    s = eqx.tree_at(lambda t: t.material.ambient, s, jnp.asarray(0.25))  # a gray 0-d color
    free = "material.diffuse,material.ambient,lights[0].position,material.shininess"
    params = resolve(s, free)
    values = np.array([0.5, 0.6, 0.7, 0.1, 0.2, 0.3, -1.0, -2.0, -3.0, 40.0])
    got = inject_values(s, params, values, jnp.float32)
    assert arr(got.material.diffuse) == pytest.approx([0.5, 0.6, 0.7, 0.7])
    assert arr(got.material.ambient) == pytest.approx([0.1, 0.2, 0.3, 1.0])
    assert arr(got.lights[0].position) == [-1.0, -2.0, -3.0, 0.0]
    assert float(got.material.shininess) == 40.0
    assert arr(got.material.specular) == arr(s.material.specular)  # not free: unchanged
    floating = [x for x in jax_leaves(got) if np.issubdtype(x.dtype, np.floating)]
    assert floating and all(x.dtype == np.float32 for x in floating)
    same = inject(ds.cast(s, jnp.float32), params, jnp.asarray(values, jnp.float32))
    for a, b in zip(jax_leaves(got), jax_leaves(same), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_host_edits_keep_a_committed_device():
    """Colors and parameters edited on the host (``on_host``, a color's alpha) go back
    where a committed leaf was, as ``jnp`` would have left them; uncommitted leaves stay
    uncommitted."""
    import jax
    import jax.numpy as jnp

    from diffshade import _params

    device = jax.devices()[-1]
    committed = jax.device_put(jnp.asarray([0.2, 0.3, 0.4]), device)
    m = ds.Material(diffuse=committed)
    assert m.diffuse.committed and m.diffuse.devices() == {device}
    s = ds.Scene(material=m)
    p = _params.param(s, "material.diffuse")
    got = _params.get(s, p)
    assert got.committed and got.devices() == {device}
    np.testing.assert_array_equal(np.asarray(got), [0.2, 0.3, 0.4])
    put = _params.put(s, p, np.array([0.5, 0.6, 0.7]))
    assert put.material.diffuse.committed and put.material.diffuse.devices() == {device}
    np.testing.assert_array_equal(np.asarray(put.material.diffuse), [0.5, 0.6, 0.7, 1.0])
    plain = ds.Material(diffuse=(0.2, 0.3, 0.4))
    assert not plain.diffuse.committed
