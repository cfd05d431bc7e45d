r"""The OpenGL fixed-function lighting equation (GL 2.1 specification, section 2.14.1).

For a surface point ``P`` with normal ``n``, in eye coordinates::

    color = e_m + a_m * a_g
          + sum_i att_i * spot_i * ( a_m * a_i                               ambient
                                   + max(n.L_i, 0) * d_m * d_i               diffuse (Lambert)
                                   + f_i * max(n.H_i, 0) ** s * s_m * s_i )  specular

    L_i    = normalize(p_i - P) for a positional light at p_i = xyz / w,
             normalize(xyz) for a directional one (w = 0)        GL_POSITION
    att_i  = 1 / (k_c + k_l d + k_q d^2), d = |p_i - P|, for a positional light,
             1 for a directional one                   GL_*_ATTENUATION
    spot_i = 1 without a cone (cutoff 180); 0 outside the cone;
             max(-L_i . S_i, 0) ** e_i inside it (-L_i . S_i >= cos(cutoff))
                                   GL_SPOT_DIRECTION, GL_SPOT_EXPONENT, GL_SPOT_CUTOFF
    f_i    = 1 where n.L_i > 0, else 0 (no highlight on the unlit side)
    H_i    = normalize(L_i + V) (Blinn, OpenGL's), with V = (0, 0, 1) for the
             infinite viewer or normalize(-P) for GL_LIGHT_MODEL_LOCAL_VIEWER.
             The lecture's Phong model uses max(R_i.V, 0) ** s instead, with the
             mirror vector R_i = -L_i + 2 (L_i.n) n / |n|^2.

``e_m, a_m, d_m, s_m, s`` are the material's GL_EMISSION, GL_AMBIENT, GL_DIFFUSE,
GL_SPECULAR and GL_SHININESS; ``a_g`` is GL_LIGHT_MODEL_AMBIENT; ``a_i, d_i, s_i``
are light i's GL_AMBIENT, GL_DIFFUSE and GL_SPECULAR. ``0 ** 0 = 1``. Each color
channel (R, G, B, or the single channel of the monochrome model) is computed
independently. The normal is used as given: it is not renormalized here
(GL_NORMALIZE is the caller's business), as in OpenGL.

With GL_SINGLE_COLOR the result is ``clamp(primary + secondary)``; with
GL_SEPARATE_SPECULAR_COLOR it is ``clamp(clamp(primary) + clamp(secondary))``,
where ``secondary`` is the specular sum and ``primary`` the rest. The clamp to
[0, 1] can be switched off for linear (HDR) work.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._safe import Vec3, dot, normalize, normalize_norm, positive, pow_clamped
from ._scene import Light, LightModel, Material


class Terms(NamedTuple):
    """The lighting equation split into its terms, each of shape ``(*points, channels)``.

    ``emission_ambient`` holds the emission, the global ambient and every light's
    (attenuated, spotted) ambient term; ``diffuse[i]`` and ``specular[i]`` are light
    i's. Their sum is the unclamped color.
    """

    emission_ambient: Array
    diffuse: tuple[Array, ...]
    specular: tuple[Array, ...]
    # The parts of emission_ambient, for fitting (None in images from ``render``):
    emission: Array | None = None
    global_ambient: Array | None = None
    ambient: tuple[Array, ...] | None = None


def channel(c: Array, channels: str) -> Array:
    """A color's lit channels as a trailing axis: RGB of RGBA, or the single value."""
    return c[..., :3] if channels == "rgb" else c[..., None]


def light_vector(light: Light, P: Vec3) -> tuple[Vec3, Array]:
    """Unit vector from ``P`` to the light, and the attenuation factor."""
    x, y, z, w = (light.position[k] for k in range(4))
    if not light.positional:
        return normalize(Vec3(x, y, z)), jnp.ones((), x.dtype)
    L, d = normalize_norm(Vec3(x / w, y / w, z / w) - P)
    den = light.constant_attenuation + light.linear_attenuation * d
    den = den + light.quadratic_attenuation * d * d
    ok = den > 0
    att = jnp.where(ok, 1 / jnp.where(ok, den, 1), 0)
    return L, att


def spot_factor(light: Light, L: Vec3) -> Array | float:
    """``spot_i``: 1 without a cone, else ``max(-L.S, 0) ** e`` inside and 0 outside."""
    if not light.spotlight:
        return 1.0
    S = normalize(Vec3.of(light.spot_direction))
    c = -dot(L, S)
    # Rounded to 15 digits so that 60 and 90 degrees give exactly 0.5 and 0.
    cos_cutoff = float(np.round(np.cos(np.deg2rad(light.spot_cutoff)), 15))
    return jnp.where(c >= cos_cutoff, pow_clamped(c, light.spot_exponent), 0)


def specular_cosine(n: Vec3, L: Vec3, V: Vec3, specular_model: str) -> Array:
    """``n.H`` with Blinn's half vector, or ``R.V`` with the mirror vector."""
    if specular_model == "blinn":
        return dot(n, normalize(L + V))
    nn = dot(n, n)
    ok = nn > 0
    k = jnp.where(ok, 2 * dot(L, n) / jnp.where(ok, nn, 1), 0)
    R = n.scale(k) - L
    return dot(normalize(R), V)


def light_terms(
    P: Vec3,
    n: Vec3,
    material: Material,
    light: Light,
    V: Vec3,
    *,
    specular_model: str,
    channels: str,
) -> tuple[Array, Array, Array]:
    """Light i's ambient, diffuse and specular terms, attenuated and spotted."""
    L, att = light_vector(light, P)
    k = att * spot_factor(light, L)
    ndotl = dot(n, L)
    lit = ndotl > 0
    cos_s = specular_cosine(n, L, V, specular_model)
    highlight = jnp.where(lit, pow_clamped(cos_s, material.shininess), 0)
    assert light.diffuse is not None and light.specular is not None  # filled in by Scene

    def term(scalar: Array | float, m: Array, c: Array) -> Array:
        return jnp.asarray(scalar)[..., None] * (channel(m, channels) * channel(c, channels))

    ambient = term(k, material.ambient, light.ambient)
    diffuse = term(k * positive(ndotl), material.diffuse, light.diffuse)
    specular = term(k * highlight, material.specular, light.specular)
    return ambient, diffuse, specular


def lighting_terms(
    P: Vec3,
    n: Vec3,
    material: Material,
    lights: tuple[Light, ...],
    light_model: LightModel,
    *,
    specular_model: str = "blinn",
    channels: str = "rgb",
) -> Terms:
    """Every term of the lighting equation (module docstring) at points ``P`` with normals ``n``.

    ``P`` and ``n`` hold arrays of one shape (or broadcastable ones); material colors
    are per-scene arrays or per-point arrays with the points' shape in front.
    """
    if light_model.local_viewer:
        V = normalize(-P)
    else:
        zero = jnp.zeros((), P.x.dtype)
        V = Vec3(zero, zero, jnp.ones((), P.x.dtype))
    shape = jnp.broadcast_shapes(P.x.shape, n.x.shape)
    c = 3 if channels == "rgb" else 1
    emission = jnp.broadcast_to(channel(material.emission, channels), (*shape, c))
    global_ambient = channel(material.ambient, channels) * channel(light_model.ambient, channels)
    global_ambient = jnp.broadcast_to(global_ambient, (*shape, c))
    base = emission + global_ambient
    ambient, diffuse, specular = [], [], []
    for light in lights:
        a, d, s = light_terms(
            P, n, material, light, V, specular_model=specular_model, channels=channels
        )
        a = jnp.broadcast_to(a, (*shape, c))  # constant for a directional light without cone
        base = base + a
        ambient.append(a)
        diffuse.append(d)
        specular.append(s)
    return Terms(base, tuple(diffuse), tuple(specular), emission, global_ambient, tuple(ambient))


def vertex_colors(
    terms: Terms, *, clamp: bool = True, color_control: str = "single_color"
) -> tuple[Array, Array | None]:
    """OpenGL's primary and secondary colors, each clamped where GL clamps them.

    With GL_SINGLE_COLOR the secondary color is folded into the primary (returned as
    ``None``); with GL_SEPARATE_SPECULAR_COLOR it holds the specular sum. Under
    Gouraud shading these are what is interpolated, separately.
    """
    primary = terms.emission_ambient + sum(terms.diffuse, jnp.zeros_like(terms.emission_ambient))
    secondary = sum(terms.specular, jnp.zeros_like(primary))
    if color_control == "separate_specular_color":
        return (clamp01(primary), clamp01(secondary)) if clamp else (primary, secondary)
    total = primary + secondary
    return (clamp01(total) if clamp else total), None


def color_sum(primary: Array, secondary: Array | None, *, clamp: bool = True) -> Array:
    """The fragment color: ``primary + secondary``, clamped (GL's color sum, 3.9)."""
    if secondary is None:
        return primary
    total = primary + secondary
    return clamp01(total) if clamp else total


def combine(terms: Terms, *, clamp: bool = True, color_control: str = "single_color") -> Array:
    """The final color from the terms at one point: GL_SINGLE_COLOR gives
    ``clamp(primary + secondary)``, GL_SEPARATE_SPECULAR_COLOR
    ``clamp(clamp(primary) + clamp(secondary))``."""
    primary, secondary = vertex_colors(terms, clamp=clamp, color_control=color_control)
    return color_sum(primary, secondary, clamp=clamp)


def clamp01(c: Array) -> Array:
    """Clamp to [0, 1]; the gradient is 1 inside and 0 outside (never halved)."""
    return jnp.where(c < 0, 0, jnp.where(c > 1, 1, c)).astype(c.dtype)
