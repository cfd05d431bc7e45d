"""The presets: what each sample draws, from which small set of static structures.

A sample is one or more views (scenes) drawn from a NumPy generator. Renders of one
static structure (number of lights, directional or positional, spot cutoff,
geometry, shade model, projection type, viewport) share one compilation, so every
preset draws its structure from a short list, and cameras and geometries from a
fixed set (their fragments are rasterized once per run and reused).

- ``general``: a mix of everything. Geometry: the analytic sphere, freeglut's sphere
  (20, 16) with smooth or flat shading, or an icosphere (3 subdivisions) with phong
  shading; camera: the lecture's ortho or a perspective (fovy 30) at distance 5;
  lights: one directional, one positional (attenuated, at distance 2, 4 or 8), one
  spotlight (cutoff 20 or 35), two (directional + positional) or three (+ a spot
  with cutoff 30). 4 x 2 x 6 = 48 structures at most.
- ``lecture``: the lecture's scene family: light 0 directional at (1, 1, 1, 0) with
  GL's default colors, the analytic sphere, the lecture's ortho, a random material.
  One structure.
- ``attenuation``: one positional light (kc = 1, random kl and kq) and three views of
  the same material, with the light at distances d, 2d and 4d along one direction.
  One structure.
- ``nested``: for model selection; sample k's generating model is
  ``MODELS[k % 4]``, each present term visibly matters (see ``_checks``). One
  positional light always; spot cutoff 180, 20 or 30: three structures.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

import diffshade as ds

from ._checks import visibility_problems
from ._draw import (
    ball_point,
    cap_direction,
    gray,
    log_uniform,
    nice,
    point,
    rgb,
    uniform,
    unit,
)

MAX_REDRAWS = 1000


class Context(NamedTuple):
    """What a preset may use besides its generator: the image size and the (cached)
    geometry stage."""

    size: int
    fragments: Callable[[ds.Scene], Any]


class Draw(NamedTuple):
    """One sample: its views, and for ``nested`` the generating model and the
    parameters that model has."""

    scenes: tuple[ds.Scene, ...]
    model: str | None = None
    model_params: tuple[str, ...] | None = None


class Preset(NamedTuple):
    name: str
    draw: Callable[[np.random.Generator, int, Context], Draw]
    summary: str


# ------------------------------------------------------------------ scene pieces


class Camera(NamedTuple):
    projection: Callable[[int], Any]  # size -> projection
    distance: float  # of the sphere's center from the eye, along -z

    def center(self) -> np.ndarray:
        return np.array([0.0, 0.0, -self.distance])

    def modelview(self) -> np.ndarray:
        m = np.eye(4)
        m[2, 3] = -self.distance
        return m


CAMERAS = {
    "ortho": Camera(lambda size: ds.lecture_ortho(size, size), 0.0),
    "perspective": Camera(lambda size: ds.Perspective(30.0, 1.0, 1.0, 20.0), 5.0),
}

GEOMETRIES = {  # name -> (geometry, shade model); built when used (no JAX work at import)
    "sphere": (lambda: ds.Sphere(1.0), "smooth"),
    "glut_sphere": (lambda: ds.GlutSphere(1.0, 20, 16), "smooth"),
    "glut_sphere_flat": (lambda: ds.GlutSphere(1.0, 20, 16), "flat"),
    "icosphere": (lambda: ds.Icosphere(1.0, 3), "phong"),
}


def build_scene(
    ctx: Context,
    lights: list[ds.Light],
    material: ds.Material,
    *,
    camera: str = "ortho",
    geometry: str = "sphere",
    global_ambient: tuple[float, float, float] = (0.2, 0.2, 0.2),
) -> ds.Scene:
    """A float32 scene of ``ctx.size`` squared pixels from named camera and geometry."""
    cam = CAMERAS[camera]
    geom, shade_model = GEOMETRIES[geometry]
    scene = ds.Scene(
        viewport=ds.Viewport(ctx.size, ctx.size),
        projection=cam.projection(ctx.size),
        modelview=cam.modelview(),
        lights=lights,
        material=material,
        light_model=ds.LightModel(ambient=global_ambient),
        geometry=geom(),
        shade_model=shade_model,
    )
    return ds.cast(scene, jnp.float32)


def random_material(rng: np.random.Generator, *, rgb_specular: bool, emission: bool) -> ds.Material:
    """Diffuse RGB in [0.05, 0.95), specular in [0, 1) (gray or RGB), shininess
    log-uniform in [1, 1000), ambient RGB in [0, 0.5), emission 0 or (one in four)
    RGB in [0, 0.2)."""
    diffuse = rgb(rng, 0.05, 0.95)
    specular = rgb(rng, 0.0, 1.0) if rgb_specular else gray(uniform(rng, 0.0, 1.0))
    shininess = log_uniform(rng, 1.0, 1000.0)
    ambient = rgb(rng, 0.0, 0.5)
    glow = emission and rng.uniform() < 0.25
    return ds.Material(
        ambient=ambient,
        diffuse=diffuse,
        specular=specular,
        emission=rgb(rng, 0.0, 0.2) if glow else (0.0, 0.0, 0.0),
        shininess=shininess,
    )


def attenuation_at(d: float, kl: float, kq: float) -> float:
    """The attenuation factor at distance ``d`` with kc = 1."""
    return 1.0 / (1.0 + kl * d + kq * d * d)


def directional_light(direction: np.ndarray, intensity: float, **kw: Any) -> ds.Light:
    return ds.Light(
        position=(*unit(direction), 0.0), diffuse=gray(intensity), specular=gray(intensity), **kw
    )


def positional_light(
    position: np.ndarray, intensity: float, kl: float, kq: float, **kw: Any
) -> ds.Light:
    return ds.Light(
        position=(*point(position), 1.0),
        diffuse=gray(intensity),
        specular=gray(intensity),
        constant_attenuation=1.0,
        linear_attenuation=kl,
        quadratic_attenuation=kq,
        **kw,
    )


def _attenuated(rng: np.random.Generator, center: np.ndarray, distance: float, scale: float):
    """A positional light at ``distance`` from ``center`` (within 60 degrees of +z), with
    kl log-uniform in [0.02, 0.5) and kq in [0.005, 0.2), and an intensity that gives
    ``scale`` times a random [0.6, 1) at the center: (position, intensity, kl, kq)."""
    position = center + distance * cap_direction(rng, 60.0)
    kl = log_uniform(rng, 0.02, 0.5)
    kq = log_uniform(rng, 0.005, 0.2)
    intensity = nice(scale * uniform(rng, 0.6, 1.0) / attenuation_at(distance, kl, kq))
    return position, intensity, kl, kq


def _spot(rng: np.random.Generator, center: np.ndarray, cutoff: float, scale: float) -> ds.Light:
    """A spotlight 3 or 5 from ``center``, aimed within 0.7 of it."""
    distance = float(rng.choice([3.0, 5.0]))
    position, intensity, kl, kq = _attenuated(rng, center, distance, scale)
    target = center + ball_point(rng, 0.7)
    return positional_light(
        position,
        intensity,
        kl,
        kq,
        spot_direction=unit(target - np.asarray(point(position))),
        spot_cutoff=cutoff,
        spot_exponent=uniform(rng, 0.0, 10.0),
    )


# ----------------------------------------------------------------------- general

LIGHT_SETUPS = ("directional", "positional", "spot20", "spot35", "two", "three")


def _general_lights(rng: np.random.Generator, setup: str, center: np.ndarray) -> list[ds.Light]:
    if setup == "directional":
        ambient = gray(uniform(rng, 0.0, 0.2)) if rng.uniform() < 0.25 else (0.0, 0.0, 0.0)
        light = directional_light(cap_direction(rng, 70.0), uniform(rng, 0.6, 1.0), ambient=ambient)
        return [light]
    if setup == "positional":
        distance = float(rng.choice([2.0, 4.0, 8.0]))
        return [positional_light(*_attenuated(rng, center, distance, 1.0))]
    if setup in ("spot20", "spot35"):
        return [_spot(rng, center, float(setup[4:]), 1.0)]
    lights = [directional_light(cap_direction(rng, 70.0), uniform(rng, 0.4, 0.7))]
    distance = float(rng.choice([2.0, 4.0, 8.0]))
    lights.append(positional_light(*_attenuated(rng, center, distance, 0.5)))
    if setup == "three":
        lights.append(_spot(rng, center, 30.0, 0.5))
    return lights


def draw_general(rng: np.random.Generator, index: int, ctx: Context) -> Draw:
    """Geometry, camera and light setup uniformly from their lists, then the numbers."""
    geometry = str(rng.choice(list(GEOMETRIES)))
    camera = str(rng.choice(list(CAMERAS)))
    setup = str(rng.choice(LIGHT_SETUPS))
    center = CAMERAS[camera].center()
    material = random_material(rng, rgb_specular=True, emission=True)
    lights = _general_lights(rng, setup, center)
    ambient = gray(uniform(rng, 0.0, 0.3))
    scene = build_scene(
        ctx, lights, material, camera=camera, geometry=geometry, global_ambient=ambient
    )
    return Draw((scene,))


# ----------------------------------------------------------------------- lecture


def draw_lecture(rng: np.random.Generator, index: int, ctx: Context) -> Draw:
    """Light 0 at (1, 1, 1, 0) with GL's default colors; a random material (gray
    specular, no emission); global ambient 0.2."""
    material = random_material(rng, rgb_specular=False, emission=False)
    scene = build_scene(ctx, [ds.Light(position=(1.0, 1.0, 1.0, 0.0))], material)
    return Draw((scene,))


# ------------------------------------------------------------------- attenuation

ATTENUATION_DISTANCES = (1.0, 2.0, 4.0)


def draw_attenuation(rng: np.random.Generator, index: int, ctx: Context) -> Draw:
    """One material and light; the light at d, 2d, 4d (d in [2, 3)) along one direction
    within 50 degrees of +z. kc = 1, kl log-uniform in [0.02, 0.5), kq in [0.005, 0.2);
    the light's intensity 1 / att(d), the same in every view, so the nearest view's
    center gets unit irradiance."""
    material = random_material(rng, rgb_specular=False, emission=False)
    direction = cap_direction(rng, 50.0)
    d = uniform(rng, 2.0, 3.0)
    kl = log_uniform(rng, 0.02, 0.5)
    kq = log_uniform(rng, 0.005, 0.2)
    intensity = nice(1.0 / attenuation_at(d, kl, kq))
    scenes = tuple(
        build_scene(ctx, [positional_light(f * d * direction, intensity, kl, kq)], material)
        for f in ATTENUATION_DISTANCES
    )
    return Draw(scenes)


# ------------------------------------------------------------------------ nested

MODELS = (
    "ambient+diffuse",
    "ambient+diffuse+specular",
    "ambient+diffuse+specular+attenuation",
    "ambient+diffuse+specular+attenuation+spot",
)
MODEL_PARAMS = {
    "ambient": ("material.ambient",),
    "diffuse": ("material.diffuse",),
    "specular": ("material.specular", "material.shininess"),
    "attenuation": ("lights[0].linear_attenuation", "lights[0].quadratic_attenuation"),
    "spot": ("lights[0].spot_exponent",),
}
NESTED_CUTOFFS = (20.0, 30.0)


def model_terms(model: str) -> tuple[str, ...]:
    """The terms of a nested model beyond ambient and diffuse."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    return tuple(model.split("+")[2:])


def model_params(model: str) -> tuple[str, ...]:
    """The fit parameter names of a nested model (the light's colors stay fixed)."""
    return tuple(p for term in model.split("+") for p in MODEL_PARAMS[term])


def _nested_scene(rng: np.random.Generator, terms: tuple[str, ...], ctx: Context) -> ds.Scene:
    """One candidate: a white positional light 2 to 4 from the center, within 45 degrees
    of +z; diffuse RGB in [0.2, 0.8), ambient in [0.05, 0.4), no emission; specular RGB in
    [0.2, 1) and shininess log-uniform in [1, 1000) where present (else specular 0);
    kl log-uniform in [0.05, 0.5) and kq in [0.02, 0.2) where present (else 0); a spot
    of cutoff 20 or 30 aimed within 1.2 of the center, exponent in [0.5, 8)."""
    direction = cap_direction(rng, 45.0)
    position = uniform(rng, 2.0, 4.0) * direction
    material = ds.Material(
        ambient=rgb(rng, 0.05, 0.4),
        diffuse=rgb(rng, 0.2, 0.8),
        specular=rgb(rng, 0.2, 1.0) if "specular" in terms else (0.0, 0.0, 0.0),
        emission=(0.0, 0.0, 0.0),
        shininess=log_uniform(rng, 1.0, 1000.0),
    )
    kl, kq = 0.0, 0.0
    if "attenuation" in terms:
        kl, kq = log_uniform(rng, 0.05, 0.5), log_uniform(rng, 0.02, 0.2)
    spot: dict[str, Any] = {}
    if "spot" in terms:
        target = ball_point(rng, 1.2)
        spot = dict(
            spot_direction=unit(target - np.asarray(point(position))),
            spot_cutoff=float(rng.choice(NESTED_CUTOFFS)),
            spot_exponent=uniform(rng, 0.5, 8.0),
        )
    light = positional_light(position, 1.0, kl, kq, **spot)
    return build_scene(ctx, [light], material)


def draw_nested(rng: np.random.Generator, index: int, ctx: Context) -> Draw:
    """Model ``MODELS[index % 4]``; candidates are redrawn (from the same generator)
    until every present term passes its visibility check."""
    model = MODELS[index % len(MODELS)]
    terms = model_terms(model)
    for _ in range(MAX_REDRAWS):
        scene = _nested_scene(rng, terms, ctx)
        if not visibility_problems(scene, ctx.fragments(scene), terms):
            return Draw((scene,), model, model_params(model))
    raise RuntimeError(f"nested: no visible {model!r} sample in {MAX_REDRAWS} draws")


PRESETS = {
    p.name: p
    for p in (
        Preset("general", draw_general, "a mix of geometries, cameras, lights and materials"),
        Preset("lecture", draw_lecture, "the lecture's sphere and light, random materials"),
        Preset("attenuation", draw_attenuation, "one positional light at 3 distances"),
        Preset("nested", draw_nested, "nested lighting models for model selection"),
    )
}
