"""NaN-safe primitives for the lighting equation.

Vectors are :class:`Vec3`: three arrays of any one broadcastable shape, one array
per component. Keeping components apart lets XLA fuse the whole lighting
equation into one elementwise loop (a trailing axis of length 3 does not
vectorise on CPU), and lets a light's direction (three scalars) broadcast
against a million fragments without reshaping.

Every function here has finite values and finite gradients, in forward and
reverse mode, everywhere, including at its kinks: zero-length vectors,
``max(x, 0)`` at ``x = 0``, and ``x ** s`` at ``x = 0`` (where ``0 ** 0 = 1``, as
OpenGL specifies). The guards use the double-``where`` pattern, so that the
branch not taken never produces an inf or NaN that a gradient would multiply
by zero.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike


class Vec3(NamedTuple):
    """A 3-vector as three arrays of one broadcastable shape."""

    x: Array
    y: Array
    z: Array

    @classmethod
    def of(cls, v: ArrayLike) -> Vec3:
        """Split an array with a leading axis of length 3 (or more) into components."""
        v = jnp.asarray(v)
        return cls(v[0], v[1], v[2])

    def stack(self, axis: int = 0) -> Array:
        x, y, z = jnp.broadcast_arrays(self.x, self.y, self.z)
        return jnp.stack([x, y, z], axis=axis)

    def __add__(self, other: Vec3) -> Vec3:  # type: ignore[override]
        return Vec3(self.x + other.x, self.y + other.y, self.z + other.z)

    def __sub__(self, other: Vec3) -> Vec3:
        return Vec3(self.x - other.x, self.y - other.y, self.z - other.z)

    def __neg__(self) -> Vec3:
        return Vec3(-self.x, -self.y, -self.z)

    def scale(self, s: ArrayLike) -> Vec3:
        return Vec3(self.x * s, self.y * s, self.z * s)


def dot(a: Vec3, b: Vec3) -> Array:
    return a.x * b.x + a.y * b.y + a.z * b.z


def _tiny(x: Array) -> Array:
    return jnp.asarray(jnp.finfo(jnp.result_type(x)).tiny, jnp.result_type(x))


def _rsqrt(s: Array) -> tuple[Array, Array]:
    """``1 / sqrt(s)`` guarded at ``s = 0`` (returns 0 there), and the guard."""
    ok = s > _tiny(s)
    return jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, s, 1)), 0), ok


def norm(v: Vec3) -> Array:
    """Euclidean length; its gradient at the zero vector is zero, not NaN."""
    s = dot(v, v)
    r, _ = _rsqrt(s)
    return s * r


def normalize(v: Vec3) -> Vec3:
    """``v / |v|``; the zero vector maps to the zero vector, with zero gradient."""
    r, _ = _rsqrt(dot(v, v))
    return v.scale(r)


def normalize_norm(v: Vec3) -> tuple[Vec3, Array]:
    """``(v / |v|, |v|)`` from one reciprocal square root."""
    s = dot(v, v)
    r, _ = _rsqrt(s)
    return v.scale(r), s * r


def positive(x: ArrayLike) -> Array:
    """``max(x, 0)`` with the one-sided gradient 0 at ``x = 0`` (never halved, never NaN)."""
    x = jnp.asarray(x)
    return jnp.where(x > 0, x, 0)


def pow_clamped(x: ArrayLike, s: ArrayLike) -> Array:
    """``max(x, 0) ** s`` for ``s >= 0``, with ``0 ** 0 = 1``.

    The gradient with respect to ``x`` at ``x = 0`` is taken as 0 (it is infinite
    for ``0 < s < 1`` and undefined for ``s = 0``); with respect to ``s`` it is
    ``x ** s * log(x)`` for ``x > 0`` and 0 at ``x = 0``. Bases below the smallest
    normal float count as 0, so ``x ** (s - 1)`` in the gradient stays finite.
    """
    x = jnp.asarray(x)
    s = jnp.asarray(s)
    ok = x > _tiny(x)
    logx = jnp.log(jnp.where(ok, x, 1))
    at_zero = jnp.where(s == 0, 1, 0).astype(jnp.result_type(x, s))
    return jnp.where(ok, jnp.exp(s * logx), at_zero)
