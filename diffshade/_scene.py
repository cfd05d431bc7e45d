"""The scene: material, lights, light model, camera and geometry, as immutable pytrees.

Field names and defaults are OpenGL's (the GL 2.1 specification, tables 6.9 to
6.11). Every number that lighting depends on is an array leaf, so it can be
differentiated and fitted; every switch that changes the program (a light's
``w``, the spot cutoff, the shade model, the viewer) is a static field.

Colors take 3 or 4 numbers (RGB, alpha 1 if omitted; alpha is kept but never
lit nor written to images) or one number. A :class:`Scene` brings every color
to its ``channels``: in ``"rgb"`` one number ``g`` means ``(g, g, g, 1)``; in
``"mono"`` a color is one number, and a gray RGB(A) color (OpenGL's defaults
are gray) is taken as its red value.

Values are checked when an object is built: shapes always, finiteness and
ranges when the values are concrete (not while being traced), so scenes can
be rebuilt inside ``jax.jit`` and ``jax.vmap``.
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "Material",
    "Light",
    "LightModel",
    "Viewport",
    "Ortho",
    "Frustum",
    "Perspective",
    "Sphere",
    "Scene",
    "lecture_ortho",
    "lecture_diffuse",
    "lecture_scene",
]

SHADE_MODELS = ("smooth", "flat", "phong")
SPECULAR_MODELS = ("blinn", "phong")
CHANNELS = ("rgb", "mono")
COLOR_CONTROLS = ("single_color", "separate_specular_color")
NORMALIZE = (False, True, "rescale")

Color = Float[Array, " 4"] | Float[Array, ""]
Scalar = Float[Array, ""]


# --------------------------------------------------------------------------- checks


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def on_host(fn: Any, *leaves: Any) -> Any:
    """``fn(xp, *leaves)`` computed with NumPy on the host and put on the device where
    every leaf is concrete (a ``jnp`` operation run eagerly compiles a small program of
    its own, per shape and dtype: 10-40 ms each the first time in a process); with
    ``jnp`` where one is traced."""
    if all(_is_concrete(x) for x in leaves):
        return jax.device_put(fn(np, *(np.asarray(x) for x in leaves)), _placement(*leaves))
    return fn(jnp, *leaves)


def _placement(*leaves: Any) -> Any:
    """The device of the first leaf committed to one (where ``jnp`` would have left the
    result), else None: the default device, uncommitted."""
    for x in leaves:
        if isinstance(x, jax.Array) and x.committed and len(x.devices()) == 1:
            return next(iter(x.devices()))
    return None


def _float(x: Any) -> Any:
    """Convert to a float array; leave floating JAX arrays (and tracers) as they are."""
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
        return x
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return x  # reported by the owner's check, with the field's name
    # On the host, then put on the device: jnp.asarray would compile a conversion per
    # shape where JAX's default float is float32 (x64 off).
    return jax.device_put(a.astype(jax.dtypes.canonicalize_dtype(float)))


def _color(x: Any) -> Any:
    x = _float(x)
    if isinstance(x, jax.Array) and x.shape == (3,):
        return on_host(lambda xp, a: xp.concatenate([a, xp.ones((1,), a.dtype)]), x)
    return x


def _numeric(owner: str, name: str, x: Any) -> None:
    if not isinstance(x, jax.Array) or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{owner}.{name} must be numeric, got {x!r}")


def _finite(owner: str, name: str, x: Array) -> None:
    if _is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{owner}.{name} must be finite, got {np.asarray(x).tolist()}")


def check_color(owner: str, name: str, x: Any) -> None:
    _numeric(owner, name, x)
    if x.shape not in ((), (4,)):
        raise ValueError(
            f"{owner}.{name} takes 3 or 4 numbers (RGB or RGBA) or one number, "
            f"got shape {tuple(x.shape)}"
        )
    _finite(owner, name, x)


def check_scalar(owner: str, name: str, x: Any, minimum: float | None = None) -> None:
    _numeric(owner, name, x)
    if x.shape != ():
        raise ValueError(f"{owner}.{name} takes one number, got shape {tuple(x.shape)}")
    _finite(owner, name, x)
    if minimum is not None and _is_concrete(x) and float(x) < minimum:
        raise ValueError(f"{owner}.{name} must be >= {minimum:g}, got {float(x):g}")


def check_vector(owner: str, name: str, x: Any, n: int) -> None:
    _numeric(owner, name, x)
    if x.shape != (n,):
        raise ValueError(f"{owner}.{name} takes {n} numbers, got shape {tuple(x.shape)}")
    _finite(owner, name, x)


def check_choice(owner: str, name: str, x: Any, allowed: tuple) -> None:
    # `True == 1` in Python: compare types too, so that 1 is not taken for True.
    if not any(x == a and type(x) is type(a) for a in allowed):
        shown = ", ".join(repr(a) for a in allowed)
        raise ValueError(f"{owner}.{name} must be one of {shown}, got {x!r}")


# ------------------------------------------------------------------------- material


class Material(eqx.Module):
    """Surface reflectances (``glMaterial``), OpenGL defaults.

    ``ambient`` (GL_AMBIENT, 0.2), ``diffuse`` (GL_DIFFUSE, 0.8), ``specular``
    (GL_SPECULAR, 0), ``emission`` (GL_EMISSION, 0) and ``shininess``
    (GL_SHININESS, 0). OpenGL allows shininess in [0, 128] and the lecture uses
    up to 200; any finite shininess >= 0 is accepted.
    """

    ambient: Color = eqx.field(converter=_color, default=(0.2, 0.2, 0.2, 1.0))
    diffuse: Color = eqx.field(converter=_color, default=(0.8, 0.8, 0.8, 1.0))
    specular: Color = eqx.field(converter=_color, default=(0.0, 0.0, 0.0, 1.0))
    emission: Color = eqx.field(converter=_color, default=(0.0, 0.0, 0.0, 1.0))
    shininess: Scalar = eqx.field(converter=_float, default=0.0)

    colors: ClassVar[tuple[str, ...]] = ("ambient", "diffuse", "specular", "emission")

    def __check_init__(self) -> None:
        for name in self.colors:
            check_color("Material", name, getattr(self, name))
        check_scalar("Material", "shininess", self.shininess, minimum=0.0)


# --------------------------------------------------------------------------- lights


class Light(eqx.Module):
    """One light source (``glLight``), OpenGL defaults.

    ``position`` (GL_POSITION, default (0, 0, 1, 0)) and ``spot_direction``
    (GL_SPOT_DIRECTION, default (0, 0, -1)) are in eye coordinates, as if given
    under an identity modelview. ``w = 0`` makes a directional light shining
    along ``-xyz``; otherwise the light sits at ``xyz / w``. Whether a light is
    directional is a static switch (:attr:`positional`), so ``w`` is fixed while
    ``xyz`` is a differentiable leaf.

    ``diffuse`` and ``specular`` default to ``None``: a :class:`Scene` fills in
    GL_LIGHTi's defaults, white for light 0 and black for the others.

    ``spot_cutoff`` (GL_SPOT_CUTOFF, degrees) is 180 for no spot or in
    [0, 90]; it is static because the cone edge is a hard edge in OpenGL.
    ``spot_exponent`` (GL_SPOT_EXPONENT) is >= 0. The attenuation coefficients
    (GL_CONSTANT/LINEAR/QUADRATIC_ATTENUATION) are >= 0, not all zero, and act
    on positional lights only.
    """

    ambient: Color
    diffuse: Color | None
    specular: Color | None
    position: Float[Array, " 4"]
    spot_direction: Float[Array, " 3"]
    spot_exponent: Scalar
    constant_attenuation: Scalar
    linear_attenuation: Scalar
    quadratic_attenuation: Scalar
    spot_cutoff: float = eqx.field(static=True)
    positional: bool = eqx.field(static=True)

    keys: ClassVar[tuple[str, ...]] = (
        "position",
        "ambient",
        "diffuse",
        "specular",
        "spot_direction",
        "spot_exponent",
        "spot_cutoff",
        "constant_attenuation",
        "linear_attenuation",
        "quadratic_attenuation",
    )
    colors: ClassVar[tuple[str, ...]] = ("ambient", "diffuse", "specular")
    attenuations: ClassVar[tuple[str, ...]] = (
        "constant_attenuation",
        "linear_attenuation",
        "quadratic_attenuation",
    )

    def __init__(
        self,
        position: ArrayLike = (0.0, 0.0, 1.0, 0.0),
        ambient: ArrayLike = (0.0, 0.0, 0.0, 1.0),
        diffuse: ArrayLike | None = None,
        specular: ArrayLike | None = None,
        spot_direction: ArrayLike = (0.0, 0.0, -1.0),
        spot_exponent: ArrayLike = 0.0,
        spot_cutoff: float = 180.0,
        constant_attenuation: ArrayLike = 1.0,
        linear_attenuation: ArrayLike = 0.0,
        quadratic_attenuation: ArrayLike = 0.0,
        *,
        positional: bool | None = None,
    ):
        self.position = _float(position)
        self.ambient = _color(ambient)
        self.diffuse = None if diffuse is None else _color(diffuse)
        self.specular = None if specular is None else _color(specular)
        self.spot_direction = _float(spot_direction)
        self.spot_exponent = _float(spot_exponent)
        self.constant_attenuation = _float(constant_attenuation)
        self.linear_attenuation = _float(linear_attenuation)
        self.quadratic_attenuation = _float(quadratic_attenuation)
        try:
            self.spot_cutoff = float(spot_cutoff)
        except (TypeError, ValueError):
            raise ValueError(
                f"Light.spot_cutoff must be a number in [0, 90] or 180, got {spot_cutoff!r}"
            ) from None
        check_vector("Light", "position", self.position, 4)
        if positional is None:
            if not _is_concrete(self.position):
                raise ValueError(
                    "Light.position is traced: pass positional=True or False to say "
                    "whether w is nonzero"
                )
            positional = bool(np.asarray(self.position)[3] != 0)
        self.positional = positional

    def __check_init__(self) -> None:
        for name in self.colors:
            value = getattr(self, name)
            if value is not None:
                check_color("Light", name, value)
        check_vector("Light", "spot_direction", self.spot_direction, 3)
        check_scalar("Light", "spot_exponent", self.spot_exponent, minimum=0.0)
        c = self.spot_cutoff
        if not (math.isfinite(c) and (0.0 <= c <= 90.0 or c == 180.0)):
            raise ValueError(f"Light.spot_cutoff must be in [0, 90] or exactly 180, got {c:g}")
        for name in self.attenuations:
            check_scalar("Light", name, getattr(self, name), minimum=0.0)
        if all(_is_concrete(getattr(self, n)) for n in self.attenuations):
            if all(float(getattr(self, n)) == 0.0 for n in self.attenuations):
                raise ValueError(
                    "Light.constant_attenuation, linear_attenuation and quadratic_attenuation "
                    "are all 0: at least one must be > 0"
                )
        if _is_concrete(self.position):
            p = np.asarray(self.position)
            if (p[3] != 0) != self.positional:
                raise ValueError(
                    f"Light.positional={self.positional} contradicts position w = {p[3]:g}"
                )
            if not self.positional and not np.any(p[:3] != 0):
                raise ValueError(
                    "Light.position: a directional light (w = 0) needs a nonzero direction xyz"
                )
        if self.spotlight and _is_concrete(self.spot_direction):
            if not np.any(np.asarray(self.spot_direction) != 0):
                raise ValueError("Light.spot_direction must be nonzero for a spotlight")

    @property
    def spotlight(self) -> bool:
        return self.spot_cutoff != 180.0


class LightModel(eqx.Module):
    """``glLightModel``: global ambient (GL_LIGHT_MODEL_AMBIENT, 0.2), local
    viewer (GL_LIGHT_MODEL_LOCAL_VIEWER), two-sided lighting
    (GL_LIGHT_MODEL_TWO_SIDE) and GL_LIGHT_MODEL_COLOR_CONTROL
    (``"single_color"`` or ``"separate_specular_color"``)."""

    ambient: Color = eqx.field(converter=_color, default=(0.2, 0.2, 0.2, 1.0))
    local_viewer: bool = eqx.field(static=True, default=False)
    two_side: bool = eqx.field(static=True, default=False)
    color_control: str = eqx.field(static=True, default="single_color")

    colors: ClassVar[tuple[str, ...]] = ("ambient",)

    def __check_init__(self) -> None:
        check_color("LightModel", "ambient", self.ambient)
        check_choice("LightModel", "local_viewer", self.local_viewer, (False, True))
        check_choice("LightModel", "two_side", self.two_side, (False, True))
        check_choice("LightModel", "color_control", self.color_control, COLOR_CONTROLS)


# --------------------------------------------------------------------------- camera


class Viewport(eqx.Module):
    """``glViewport(0, 0, width, height)``: the image size in pixels."""

    width: int = eqx.field(static=True, default=500)
    height: int = eqx.field(static=True, default=500)

    def __check_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or not 1 <= v <= 16384:
                raise ValueError(f"Viewport.{name} must be an integer in [1, 16384], got {v!r}")


class _Projection(eqx.Module):
    type: ClassVar[str]
    keys: ClassVar[tuple[str, ...]]

    def matrix(self) -> Float[Array, "4 4"]:
        raise NotImplementedError

    def _check_finite(self) -> None:
        name = type(self).__name__
        for k in self.keys:
            check_scalar(name, k, getattr(self, k))

    def _values(self) -> dict[str, float] | None:
        if not all(_is_concrete(getattr(self, k)) for k in self.keys):
            return None
        return {k: float(getattr(self, k)) for k in self.keys}


class Ortho(_Projection):
    """``glOrtho(left, right, bottom, top, near, far)``; ``near > far`` is legal."""

    left: Scalar = eqx.field(converter=_float)
    right: Scalar = eqx.field(converter=_float)
    bottom: Scalar = eqx.field(converter=_float)
    top: Scalar = eqx.field(converter=_float)
    near: Scalar = eqx.field(converter=_float)
    far: Scalar = eqx.field(converter=_float)

    type: ClassVar[str] = "ortho"
    keys: ClassVar[tuple[str, ...]] = ("left", "right", "bottom", "top", "near", "far")

    def __check_init__(self) -> None:
        self._check_finite()
        v = self._values()
        if v is not None:
            for a, b in (("left", "right"), ("bottom", "top"), ("near", "far")):
                if v[a] == v[b]:
                    raise ValueError(f"Ortho.{a} and Ortho.{b} must differ, both are {v[a]:g}")

    def matrix(self) -> Float[Array, "4 4"]:
        l, r, b, t, n, f = (getattr(self, k) for k in self.keys)
        z = jnp.zeros_like(l)
        o = jnp.ones_like(l)
        return jnp.array(
            [
                [2 / (r - l), z, z, -(r + l) / (r - l)],
                [z, 2 / (t - b), z, -(t + b) / (t - b)],
                [z, z, -2 / (f - n), -(f + n) / (f - n)],
                [z, z, z, o],
            ]
        )


class Frustum(_Projection):
    """``glFrustum(left, right, bottom, top, near, far)`` with ``0 < near``, ``0 < far``."""

    left: Scalar = eqx.field(converter=_float)
    right: Scalar = eqx.field(converter=_float)
    bottom: Scalar = eqx.field(converter=_float)
    top: Scalar = eqx.field(converter=_float)
    near: Scalar = eqx.field(converter=_float)
    far: Scalar = eqx.field(converter=_float)

    type: ClassVar[str] = "frustum"
    keys: ClassVar[tuple[str, ...]] = ("left", "right", "bottom", "top", "near", "far")

    def __check_init__(self) -> None:
        self._check_finite()
        v = self._values()
        if v is not None:
            for k in ("near", "far"):
                if v[k] <= 0:
                    raise ValueError(f"Frustum.{k} must be > 0, got {v[k]:g}")
            for a, b in (("left", "right"), ("bottom", "top"), ("near", "far")):
                if v[a] == v[b]:
                    raise ValueError(f"Frustum.{a} and Frustum.{b} must differ, both are {v[a]:g}")

    def matrix(self) -> Float[Array, "4 4"]:
        l, r, b, t, n, f = (getattr(self, k) for k in self.keys)
        z = jnp.zeros_like(l)
        return jnp.array(
            [
                [2 * n / (r - l), z, (r + l) / (r - l), z],
                [z, 2 * n / (t - b), (t + b) / (t - b), z],
                [z, z, -(f + n) / (f - n), -2 * f * n / (f - n)],
                [z, z, -jnp.ones_like(l), z],
            ]
        )


class Perspective(_Projection):
    """``gluPerspective(fovy, aspect, near, far)``: fovy in degrees in (0, 180)."""

    fovy: Scalar = eqx.field(converter=_float)
    aspect: Scalar = eqx.field(converter=_float)
    near: Scalar = eqx.field(converter=_float)
    far: Scalar = eqx.field(converter=_float)

    type: ClassVar[str] = "perspective"
    keys: ClassVar[tuple[str, ...]] = ("fovy", "aspect", "near", "far")

    def __check_init__(self) -> None:
        self._check_finite()
        v = self._values()
        if v is not None:
            if not 0 < v["fovy"] < 180:
                raise ValueError(f"Perspective.fovy must be in (0, 180) degrees, got {v['fovy']:g}")
            for k in ("aspect", "near", "far"):
                if v[k] <= 0:
                    raise ValueError(f"Perspective.{k} must be > 0, got {v[k]:g}")
            if v["near"] == v["far"]:
                raise ValueError(f"Perspective.near and far must differ, both are {v['near']:g}")

    def matrix(self) -> Float[Array, "4 4"]:
        fovy, aspect, n, f = self.fovy, self.aspect, self.near, self.far
        c = 1 / jnp.tan(jnp.deg2rad(fovy) / 2)
        z = jnp.zeros_like(n)
        return jnp.array(
            [
                [c / aspect, z, z, z],
                [z, c, z, z],
                [z, z, (f + n) / (n - f), 2 * f * n / (n - f)],
                [z, z, -jnp.ones_like(n), z],
            ]
        )


Projection = Ortho | Frustum | Perspective
PROJECTIONS: dict[str, type[_Projection]] = {c.type: c for c in (Ortho, Frustum, Perspective)}


def lecture_ortho(width: int, height: int) -> Ortho:
    """The lecture's ``reshape``: ``glOrtho(-1.5, 1.5, -1.5, 1.5, -10, 10)`` widened
    along the longer side by the aspect ratio."""
    if width <= height:
        a = 1.5 * height / width
        return Ortho(-1.5, 1.5, -a, a, -10.0, 10.0)
    a = 1.5 * width / height
    return Ortho(-a, a, -1.5, 1.5, -10.0, 10.0)


# ------------------------------------------------------------------------- geometry


class Geometry(eqx.Module):
    """Base of the geometry types; ``type`` is the JSON tag."""

    type: ClassVar[str]
    keys: ClassVar[tuple[str, ...]]


class Sphere(Geometry):
    """The exact analytic sphere of ``radius`` about the object-space origin.

    Ray cast per pixel with exact normals (the unit sphere points, like
    ``glutSolidSphere``'s), so it is always lit per pixel, whatever the shade
    model says. The modelview places it.
    """

    radius: Scalar = eqx.field(converter=_float, default=1.0)

    type: ClassVar[str] = "sphere"
    keys: ClassVar[tuple[str, ...]] = ("radius",)

    def __check_init__(self) -> None:
        check_scalar("Sphere", "radius", self.radius)
        if _is_concrete(self.radius) and float(self.radius) <= 0:
            raise ValueError(f"Sphere.radius must be > 0, got {float(self.radius):g}")


GEOMETRIES: dict[str, type[Geometry]] = {"sphere": Sphere}


def register_geometry(cls: type[Geometry]) -> type[Geometry]:
    """Make a geometry type known to :class:`Scene` and the JSON schema by its ``type``."""
    GEOMETRIES[cls.type] = cls
    return cls


# ---------------------------------------------------------------------------- scene


def _to_channels(owner: str, name: str, c: Any, channels: str) -> Any:
    """Bring one color to the scene's channels (see the module docstring)."""
    if c is None or not isinstance(c, jax.Array):
        return c
    if channels == "rgb":
        if c.shape == ():
            return jnp.stack([c, c, c, jnp.ones_like(c)])
        return c
    if c.shape == (4,):
        if _is_concrete(c):
            v = np.asarray(c)
            if not (v[0] == v[1] == v[2]):
                raise ValueError(
                    f"{owner}.{name}: a mono scene takes one number per color, or a gray "
                    f"color (R = G = B); got {v.tolist()}"
                )
        return c[0]
    return c


def _material_to(m: Material, channels: str, owner: str) -> Material:
    return Material(
        **{n: _to_channels(owner, n, getattr(m, n), channels) for n in m.colors},
        shininess=m.shininess,
    )


def _light_to(light: Light, index: int, channels: str) -> Light:
    # Made on the host and put on the device: jnp.ones and jnp.array compile programs.
    white = jax.device_put(np.ones(4, light.ambient.dtype))
    black = jax.device_put(np.array([0.0, 0.0, 0.0, 1.0], light.ambient.dtype))
    owner = f"lights[{index}]"
    default = white if index == 0 else black
    values = {
        n: _to_channels(
            owner, n, default if getattr(light, n) is None else getattr(light, n), channels
        )
        for n in light.colors
    }
    return Light(
        position=light.position,
        spot_direction=light.spot_direction,
        spot_exponent=light.spot_exponent,
        spot_cutoff=light.spot_cutoff,
        constant_attenuation=light.constant_attenuation,
        linear_attenuation=light.linear_attenuation,
        quadratic_attenuation=light.quadratic_attenuation,
        positional=light.positional,
        **values,
    )


class Scene(eqx.Module):
    """Everything that makes an image: camera, geometry, material, lights and switches.

    Defaults: a 500x500 ``viewport``; the lecture's ``glOrtho(-1.5, 1.5, -1.5,
    1.5, -10, 10)`` widened by the aspect ratio; identity ``modelview`` (it
    moves the geometry only; lights are in eye coordinates); black
    ``clear_color``; the unit analytic :class:`Sphere`; OpenGL's default
    material and light model; no lights (as in OpenGL, only emission and
    global ambient remain).

    Switches (static): ``shade_model`` ``"smooth"`` (GL_SMOOTH), ``"flat"``
    (GL_FLAT) or ``"phong"`` (per-pixel); ``specular_model`` ``"blinn"``
    (OpenGL's half vector) or ``"phong"`` (the mirror vector); ``channels``
    ``"rgb"`` or ``"mono"``; ``clamp`` (colors clamped to [0, 1] as OpenGL does);
    ``normalize`` ``False``, ``True`` (GL_NORMALIZE) or ``"rescale"``
    (GL_RESCALE_NORMAL).

    ``samples_per_pixel`` (static): 1 samples each pixel at its centre, as OpenGL does
    without multisampling; ``k * k`` averages a k x k grid of samples over the pixel's
    square (a box filter: the pixel's covered fraction and its mean shading), as
    antialiasing renderers draw. Any square number up to :data:`MAX_SAMPLES_PER_PIXEL`.

    ``back_material`` lights back faces under two-sided lighting
    (``glMaterial(GL_BACK, ...)``); ``None`` uses ``material`` for both sides.
    """

    viewport: Viewport
    projection: Projection
    modelview: Float[Array, "4 4"]
    clear_color: Color
    light_model: LightModel
    lights: tuple[Light, ...]
    material: Material
    back_material: Material | None
    geometry: Geometry
    shade_model: str = eqx.field(static=True)
    specular_model: str = eqx.field(static=True)
    channels: str = eqx.field(static=True)
    clamp: bool = eqx.field(static=True)
    normalize: bool | str = eqx.field(static=True)
    samples_per_pixel: int = eqx.field(static=True)

    # The static switches, as JSON keys and constructor arguments.
    switches: ClassVar[tuple[str, ...]] = (
        "shade_model",
        "specular_model",
        "channels",
        "clamp",
        "normalize",
        "samples_per_pixel",
    )
    keys: ClassVar[tuple[str, ...]] = (
        "viewport",
        "clear_color",
        "projection",
        "modelview",
        *switches,
        "light_model",
        "lights",
        "material",
        "back_material",
        "geometry",
    )

    def __init__(
        self,
        *,
        viewport: Viewport | None = None,
        projection: Projection | None = None,
        modelview: ArrayLike | None = None,
        clear_color: ArrayLike = (0.0, 0.0, 0.0, 0.0),
        light_model: LightModel | None = None,
        lights: tuple[Light, ...] | list[Light] = (),
        material: Material | None = None,
        back_material: Material | None = None,
        geometry: Geometry | None = None,
        shade_model: Literal["smooth", "flat", "phong"] = "smooth",
        specular_model: Literal["blinn", "phong"] = "blinn",
        channels: Literal["rgb", "mono"] = "rgb",
        clamp: bool = True,
        normalize: bool | Literal["rescale"] = False,
        samples_per_pixel: int = 1,
    ):
        check_choice("Scene", "shade_model", shade_model, SHADE_MODELS)
        check_choice("Scene", "specular_model", specular_model, SPECULAR_MODELS)
        check_choice("Scene", "channels", channels, CHANNELS)
        check_choice("Scene", "clamp", clamp, (False, True))
        check_choice("Scene", "normalize", normalize, NORMALIZE)
        self.shade_model = shade_model
        self.specular_model = specular_model
        self.channels = channels
        self.clamp = clamp
        self.normalize = normalize
        self.samples_per_pixel = _samples_per_pixel(samples_per_pixel)
        viewport = Viewport() if viewport is None else viewport
        _expect("viewport", viewport, Viewport)
        self.viewport = viewport
        if projection is None:
            projection = lecture_ortho(viewport.width, viewport.height)
        _expect("projection", projection, (Ortho, Frustum, Perspective))
        self.projection = projection
        self.modelview = _float(np.eye(4) if modelview is None else modelview)
        self.clear_color = _to_channels("Scene", "clear_color", _color(clear_color), channels)
        light_model = LightModel() if light_model is None else light_model
        _expect("light_model", light_model, LightModel)
        self.light_model = LightModel(
            ambient=_to_channels("light_model", "ambient", light_model.ambient, channels),
            local_viewer=light_model.local_viewer,
            two_side=light_model.two_side,
            color_control=light_model.color_control,
        )
        if isinstance(lights, Light):
            lights = (lights,)
        lights = tuple(lights)
        for i, light in enumerate(lights):
            _expect(f"lights[{i}]", light, Light)
        self.lights = tuple(_light_to(light, i, channels) for i, light in enumerate(lights))
        material = Material() if material is None else material
        _expect("material", material, Material)
        self.material = _material_to(material, channels, "material")
        if back_material is not None:
            _expect("back_material", back_material, Material)
            back_material = _material_to(back_material, channels, "back_material")
        self.back_material = back_material
        geometry = Sphere() if geometry is None else geometry
        _expect("geometry", geometry, Geometry)
        self.geometry = geometry

    def __check_init__(self) -> None:
        check_color("Scene", "clear_color", self.clear_color)
        _numeric("Scene", "modelview", self.modelview)
        if self.modelview.shape != (4, 4):
            raise ValueError(
                f"Scene.modelview takes a 4x4 matrix (row-major), got shape "
                f"{tuple(self.modelview.shape)}"
            )
        _finite("Scene", "modelview", self.modelview)
        if _is_concrete(self.modelview):
            m = np.asarray(self.modelview, dtype=float)
            if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
                raise ValueError(
                    f"Scene.modelview must be affine (last row 0 0 0 1), got last row "
                    f"{m[3].tolist()}"
                )
            if abs(np.linalg.det(m[:3, :3])) < 1e-12:
                raise ValueError("Scene.modelview: its upper-left 3x3 part must be invertible")
        if len(self.lights) > 64:
            raise ValueError(f"Scene.lights: at most 64 lights, got {len(self.lights)}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(height, width, channels)`` of the rendered image."""
        return (self.viewport.height, self.viewport.width, 3 if self.channels == "rgb" else 1)

    @property
    def dtype(self) -> Any:
        """The floating dtype that rendering runs in (that of the material)."""
        return jnp.result_type(self.material.diffuse)


MAX_SAMPLES_PER_PIXEL = 1024  # 32 x 32


def _samples_per_pixel(n: Any) -> int:
    k = (
        math.isqrt(n)
        if isinstance(n, int | np.integer) and not isinstance(n, bool) and n > 0
        else 0
    )
    if not k or k * k != n or n > MAX_SAMPLES_PER_PIXEL:
        raise ValueError(
            "Scene.samples_per_pixel must be a square number k*k (1, 4, 9, 16, ..., "
            f"{MAX_SAMPLES_PER_PIXEL}), got {n!r}"
        )
    return int(n)


def _expect(name: str, value: Any, cls: type | tuple[type, ...]) -> None:
    if not isinstance(value, cls):
        names = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        raise ValueError(f"Scene.{name} must be a {names}, got {type(value).__name__}")


def with_samples(scene: Scene, samples_per_pixel: int) -> Scene:
    """``scene`` with another ``samples_per_pixel`` (a static field: no ``tree_at``)."""
    out = copy.copy(scene)
    object.__setattr__(out, "samples_per_pixel", _samples_per_pixel(samples_per_pixel))
    return out


def cast(scene: Scene, dtype: Any) -> Scene:
    """Return ``scene`` with every floating leaf converted to ``dtype`` (leaves already
    in it kept as they are: no conversion dispatched for them)."""

    def conv(x: Any) -> Any:
        if (
            isinstance(x, jax.Array)
            and jnp.issubdtype(x.dtype, jnp.floating)
            and (x.dtype != dtype or x.weak_type)
        ):
            return x.astype(dtype)
        return x

    return jax.tree.map(conv, scene)


def lecture_diffuse(clicks: str = "", color_material: str = "mesa") -> tuple[float, ...]:
    """The diffuse color the lecture's program lights with after mouse ``clicks``.

    Each of ``L``, ``M``, ``R`` (left, middle, right button) adds 0.1 to the red, green
    or blue component of ``diffuseMaterial`` (a float array: the sum is computed in
    double and stored as float, so 0.5, 0.6, 0.70000005, 0.80000007, ...), wrapping to
    0 past 1.0, and ``glColor4fv`` makes it the diffuse color (GL_COLOR_MATERIAL).
    Before any click, Mesa lights with the ``glMaterialfv`` value, 0.5
    (``color_material="mesa"``); the specification says that enabling
    GL_COLOR_MATERIAL makes the diffuse follow the current color, white
    (``color_material="spec"``).
    """
    check_choice("lecture_diffuse", "color_material", color_material, ("mesa", "spec"))
    d = [np.float32(0.5), np.float32(0.5), np.float32(0.5), np.float32(1.0)]
    for k, click in enumerate(clicks):
        if click not in "LMR":
            raise ValueError(
                f"lecture_diffuse: clicks[{k}] must be L, M or R (mouse buttons), got {click!r}"
            )
        i = "LMR".index(click)
        d[i] = np.float32(float(d[i]) + 0.1)
        if d[i] > 1.0:
            d[i] = np.float32(0.0)
    if not clicks and color_material == "spec":
        return (1.0, 1.0, 1.0, 1.0)
    return tuple(float(v) for v in d)


def lecture_scene(clicks: str = "", color_material: str = "mesa", **changes: Any) -> Scene:
    """The lecture's sample program: ``glutSolidSphere(1.0, 20, 16)`` lit by light 0 at
    (1, 1, 1, 0), diffuse 0.5, specular 1, shininess 25, ``glOrtho(-1.5, 1.5, -1.5,
    1.5, -10, 10)`` in a 500x500 window, smooth shading, black background.

    ``clicks`` replays mouse clicks and ``color_material`` picks how the first frame's
    diffuse is read (:func:`lecture_diffuse`). ``changes`` override :class:`Scene`
    arguments, e.g. ``geometry=Sphere()`` for the exact sphere.
    """
    from ._mesh import GlutSphere  # noqa: PLC0415

    kw: dict[str, Any] = dict(
        viewport=Viewport(500, 500),
        lights=(Light(position=(1.0, 1.0, 1.0, 0.0)),),
        material=Material(
            diffuse=lecture_diffuse(clicks, color_material),
            specular=(1.0, 1.0, 1.0, 1.0),
            shininess=25.0,
        ),
        shade_model="smooth",
        geometry=GlutSphere(1.0, 20, 16),
    )
    kw.update(changes)
    return Scene(**kw)
