"""Visibility conditions of the ``nested`` preset, checked on the rendered fragments.

A term of the generating model must matter in the image, or model selection has
nothing to find. For the first light of a scene, over the covered pixels it lights
(``n.L > 0``):

- specular: every specular channel >= :data:`SPECULAR_MIN`, the light within
  :data:`HIGHLIGHT_ANGLE` degrees of the view direction +z (seen from the sphere's
  center), and a specular contribution of at least :data:`SPECULAR_PEAK` at some pixel;
- attenuation: the attenuation factor varies by at least :data:`ATTENUATION_SPREAD`
  (``(max - min) / max``) over the pixels the light reaches (inside the spot cone);
- spot: at least :data:`SPOT_FRACTION` of the lit pixels (and 3 pixels) inside the
  cone, and as many outside.

The factors are evaluated here in float64 NumPy from the fragments' eye-space points
and normals, independently of diffshade's shading code.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

import diffshade as ds

SPECULAR_MIN = 0.2
SPECULAR_PEAK = 0.1
HIGHLIGHT_ANGLE = 45.0
ATTENUATION_SPREAD = 0.1
SPOT_FRACTION = 0.05
SPOT_MIN_PIXELS = 3


class LightField(NamedTuple):
    """Per covered pixel, for one light: lit (n.L > 0), attenuation, spot factor,
    inside the cone, and the Blinn term (n.H)^shininess."""

    lit: np.ndarray
    attenuation: np.ndarray
    spot: np.ndarray
    inside: np.ndarray
    highlight: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def covered_points(frags: ds.Fragments) -> tuple[np.ndarray, np.ndarray]:
    """Eye-space points and unit normals of the covered pixels, ``(n, 3)`` float64."""
    if not isinstance(frags, ds.Fragments):
        raise ValueError("visibility checks need per-pixel Fragments (an analytic sphere)")
    covered = np.asarray(frags.covered)
    P = np.stack([np.asarray(c, dtype=np.float64) for c in frags.position], -1)[covered]
    n = np.stack([np.asarray(c, dtype=np.float64) for c in frags.normal], -1)[covered]
    return P, _unit(n)


def light_field(light: dict, shininess: float, P: np.ndarray, n: np.ndarray) -> LightField:
    """The factors of the lighting equation for ``light`` (its JSON form) at ``P``, ``n``."""
    pos = np.asarray(light["position"], dtype=np.float64)
    if pos[3] == 0:
        L = np.broadcast_to(_unit(pos[:3]), P.shape)
        attenuation = np.ones(len(P))
    else:
        to_light = pos[:3] / pos[3] - P
        d = np.linalg.norm(to_light, axis=-1)
        L = to_light / d[:, None]
        k = (light[name] for name in ds.Light.attenuations)
        kc, kl, kq = (float(x) for x in k)
        attenuation = 1.0 / (kc + kl * d + kq * d * d)
    ndotl = np.sum(n * L, -1)
    cutoff = float(light["spot_cutoff"])
    if cutoff == 180.0:
        inside = np.ones(len(P), dtype=bool)
        spot = np.ones(len(P))
    else:
        S = _unit(np.asarray(light["spot_direction"], dtype=np.float64))
        cos_angle = -(L @ S)
        inside = cos_angle >= math.cos(math.radians(cutoff))
        spot = np.where(inside, np.maximum(cos_angle, 0.0) ** float(light["spot_exponent"]), 0.0)
    H = _unit(L + np.array([0.0, 0.0, 1.0]))
    highlight = np.maximum(np.sum(n * H, -1), 0.0) ** shininess
    return LightField(ndotl > 0, attenuation, spot, inside, highlight)


def _direction_angle(light: dict, center: np.ndarray) -> float:
    """Degrees between +z and the direction from ``center`` to the light."""
    pos = np.asarray(light["position"], dtype=np.float64)
    v = pos[:3] if pos[3] == 0 else pos[:3] / pos[3] - center
    return math.degrees(math.acos(np.clip(v[2] / np.linalg.norm(v), -1.0, 1.0)))


def _specular_problems(d: dict, field: LightField, center: np.ndarray) -> list[str]:
    light, material = d["lights"][0], d["material"]
    s_m = np.asarray(material["specular"][:3], dtype=np.float64)
    s_l = np.asarray(light["specular"][:3], dtype=np.float64)
    problems = []
    if s_m.min() < SPECULAR_MIN:
        problems.append(f"specular {s_m.min():.3g} < {SPECULAR_MIN}")
    angle = _direction_angle(light, center)
    if angle > HIGHLIGHT_ANGLE:
        problems.append(f"light {angle:.1f} deg from the view direction > {HIGHLIGHT_ANGLE}")
    term = field.attenuation * field.spot * field.highlight * np.where(field.lit, 1.0, 0.0)
    peak = float(term.max(initial=0.0) * (s_m * s_l).min())
    if peak < SPECULAR_PEAK:
        problems.append(f"specular peak {peak:.3g} < {SPECULAR_PEAK}")
    return problems


def _attenuation_problems(field: LightField) -> list[str]:
    reached = field.lit & (field.spot > 0)
    if not reached.any():
        return ["the light reaches no covered pixel"]
    att = field.attenuation[reached]
    spread = float((att.max() - att.min()) / att.max())
    if spread < ATTENUATION_SPREAD:
        return [f"attenuation varies by {spread:.3g} < {ATTENUATION_SPREAD}"]
    return []


def _spot_problems(field: LightField) -> list[str]:
    lit = int(field.lit.sum())
    need = max(SPOT_MIN_PIXELS, math.ceil(SPOT_FRACTION * lit))
    inside = int((field.lit & field.inside).sum())
    outside = lit - inside
    if inside < need or outside < need:
        return [f"spot edge: {inside} lit pixels inside the cone, {outside} outside (need {need})"]
    return []


def _absent_problems(d: dict, terms: tuple[str, ...]) -> list[str]:
    light, material = d["lights"][0], d["material"]
    problems = []
    if "specular" not in terms and any(c != 0 for c in material["specular"][:3]):
        problems.append("specular is not 0 in a model without specular")
    if "attenuation" not in terms:
        k = [light[name] for name in ds.Light.attenuations]
        if light["position"][3] != 0 and k != [1.0, 0.0, 0.0]:
            problems.append(f"attenuation {k} in a model without attenuation")
    if "spot" not in terms and light["spot_cutoff"] != 180:
        problems.append("spot cutoff is not 180 in a model without spot")
    return problems


def visibility_problems(scene: ds.Scene, frags: ds.Fragments, terms: tuple[str, ...]) -> list[str]:
    """Why light 0 of ``scene`` fails the conditions of the model whose terms beyond
    ambient+diffuse are ``terms`` (a subset of specular, attenuation, spot); empty if
    it passes."""
    d = ds.scene_to_dict(scene)
    P, n = covered_points(frags)
    center = np.asarray(d["modelview"], dtype=np.float64)[:3, 3]
    field = light_field(d["lights"][0], float(d["material"]["shininess"]), P, n)
    problems = _absent_problems(d, terms)
    if not field.lit.any():
        return [*problems, "no covered pixel is lit"]
    if "specular" in terms:
        problems += _specular_problems(d, field, center)
    if "attenuation" in terms:
        problems += _attenuation_problems(field)
    if "spot" in terms:
        problems += _spot_problems(field)
    return problems
