"""Cameras: projection matrices, the viewport, and eye rays through pixel centers.

Pixel ``(row, col)`` of an image (row 0 at the top) has its center at window
coordinates ``(col + 0.5, height - row - 0.5)``, as OpenGL samples. Window
coordinates map to normalized device coordinates by ``x_ndc = 2 x / width - 1``
(``glViewport(0, 0, width, height)``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._safe import Vec3
from ._scene import Frustum, Ortho, Perspective, Scene


def pixel_ndc(width: int, height: int, dtype) -> tuple[Array, Array]:
    """NDC ``x`` and ``y`` of every pixel center, flattened row-major from the top row."""
    col = (np.arange(width) + 0.5) * (2.0 / width) - 1.0
    row = 1.0 - (np.arange(height) + 0.5) * (2.0 / height)
    # Broadcast after the conversion: under jit, a row and a column are the program's
    # constants, not an array of every pixel (which XLA compiles slowly).
    x = jnp.broadcast_to(jnp.asarray(col, dtype)[None, :], (height, width)).reshape(-1)
    y = jnp.broadcast_to(jnp.asarray(row, dtype)[:, None], (height, width)).reshape(-1)
    return x, y


def eye_rays(scene: Scene) -> tuple[Vec3, Vec3]:
    """Per pixel, the eye-space point where its line of sight meets the near clip
    plane (``z_ndc = -1``), and the step from there to the far plane (``z_ndc = +1``).

    Points ``near + t * step`` with ``t`` in [0, 1] are inside the depth range, and
    a smaller ``t`` is a smaller window depth (it wins GL_LESS). Closed forms of
    the inverse projections, so no matrix is inverted per pixel.
    """
    vp = scene.viewport
    dtype = scene.dtype
    x, y = pixel_ndc(vp.width, vp.height, dtype)
    p = scene.projection
    if isinstance(p, Perspective):
        t = p.near * jnp.tan(jnp.deg2rad(p.fovy) / 2)
        l, r, b, top = -t * p.aspect, t * p.aspect, -t, t
    else:
        l, r, b, top = p.left, p.right, p.bottom, p.top
    l, r, b, top, n, f = (jnp.asarray(v, dtype) for v in (l, r, b, top, p.near, p.far))
    ex = (l + r) / 2 + (r - l) / 2 * x
    ey = (b + top) / 2 + (top - b) / 2 * y
    if isinstance(p, Ortho):
        zero = jnp.zeros((), dtype)
        return Vec3(ex, ey, jnp.broadcast_to(-n, ex.shape)), Vec3(zero, zero, n - f)
    # Frustum and perspective: the far point is the near point scaled by far / near.
    near = Vec3(ex, ey, jnp.broadcast_to(-n, ex.shape))
    return near, near.scale((f - n) / n)


def mirrors(scene: Scene) -> bool | Array:
    """Whether the projection flips window winding (``left > right`` xor ``bottom > top``)."""
    p = scene.projection
    if isinstance(p, Ortho | Frustum):
        return (p.right - p.left) * (p.top - p.bottom) < 0
    return False
