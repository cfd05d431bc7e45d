"""The geometry stage: what surface point and normal each pixel sees.

Its output, :class:`Fragments`, depends only on the geometry, the modelview and
the camera. Material fitting never moves those, so fragments are computed once
and every shading call reuses them. The stage is not differentiated: its inputs
pass through ``stop_gradient``, so their gradients are zero (finite), never NaN.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._camera import eye_rays, mirrors
from ._safe import Vec3, dot, normalize
from ._scene import Ortho, Scene, Sphere


class Fragments(eqx.Module):
    """Per-pixel surface samples for per-pixel lighting.

    ``position`` and ``normal`` are eye-space :class:`Vec3` of arrays of shape
    ``(n,)``; ``normal`` is OpenGL's lighting normal (the object normal times the
    inverse transpose of the modelview, then GL_NORMALIZE / GL_RESCALE_NORMAL if
    asked), not yet flipped for back faces. ``back`` marks back-facing samples
    (by window winding, as OpenGL decides), ``covered`` the pixels the geometry
    covers. ``pixels`` holds each sample's flat pixel index (row-major from the
    top row); ``None`` means sample ``k`` is pixel ``k`` of the whole image.
    """

    position: Vec3
    normal: Vec3
    back: Bool[Array, " n"]
    covered: Bool[Array, " n"]
    pixels: Int[Array, " n"] | None
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)

    @property
    def size(self) -> int:
        return int(self.covered.shape[0])

    def compact(self) -> Fragments:
        """Only the covered samples (needs concrete fragments, not traced ones)."""
        keep = np.flatnonzero(np.asarray(self.covered))
        pixels = keep if self.pixels is None else np.asarray(self.pixels)[keep]
        idx = jnp.asarray(keep)
        take = lambda v: Vec3(*(c[idx] for c in v))  # noqa: E731
        return Fragments(
            position=take(self.position),
            normal=take(self.normal),
            back=self.back[idx],
            covered=self.covered[idx],
            pixels=jnp.asarray(pixels, dtype=jnp.int32),
            height=self.height,
            width=self.width,
        )

    def to_image(self, values: Float[Array, "n c"], background: Float[Array, " c"]) -> Array:
        """Place per-sample values into an ``(height, width, c)`` image over ``background``."""
        c = values.shape[-1]
        values = jnp.where(self.covered[:, None], values, background)
        if self.pixels is None:
            return values.reshape(self.height, self.width, c)
        image = jnp.broadcast_to(background, (self.height * self.width, c))
        return image.at[self.pixels].set(values).reshape(self.height, self.width, c)


def inverse3(m: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The inverse of a 3x3 matrix by cofactors (no LAPACK call for nine numbers)."""
    c = jnp.stack(
        [
            jnp.cross(m[1], m[2]),
            jnp.cross(m[2], m[0]),
            jnp.cross(m[0], m[1]),
        ]
    )  # rows of the cofactor matrix
    return c.T / jnp.dot(m[0], c[0])


def normal_matrix(modelview: Float[Array, "4 4"]) -> Float[Array, "3 3"]:
    """The inverse transpose of the modelview's upper-left 3x3, which carries normals."""
    return inverse3(modelview[:3, :3]).T


def apply3(m: Float[Array, "3 3"], v: Vec3) -> Vec3:
    return Vec3(*(m[i, 0] * v.x + m[i, 1] * v.y + m[i, 2] * v.z for i in range(3)))


def eye_normals(scene: Scene, n_obj: Vec3) -> Vec3:
    """Object normals to OpenGL's eye-space lighting normals, with the scene's
    ``normalize`` switch (False, GL_NORMALIZE or GL_RESCALE_NORMAL)."""
    mv = scene.modelview.astype(scene.dtype)
    n = apply3(normal_matrix(mv), n_obj)
    if scene.normalize is True:
        return normalize(n)
    if scene.normalize == "rescale":
        inv = inverse3(mv[:3, :3])
        return n.scale(1 / jnp.sqrt(jnp.sum(inv[2] ** 2)))
    return n


def winding_flips(scene: Scene) -> Array:
    """Whether the modelview and projection together mirror window winding."""
    m = scene.modelview[:3, :3]
    det = jnp.dot(m[0], jnp.cross(m[1], m[2]))
    return jnp.logical_xor(det < 0, mirrors(scene))


def sphere_fragments(scene: Scene) -> Fragments:
    """Ray-cast the analytic sphere: the first hit inside the depth range per pixel.

    The line of sight is intersected with the sphere in object space, so any
    affine modelview (an ellipsoid under non-uniform scale) is exact. A pixel
    whose nearer hit lies outside the depth range sees the inside of the far
    side, which is back-facing.
    """
    geometry = scene.geometry
    assert isinstance(geometry, Sphere)
    scene = jax.lax.stop_gradient(scene)
    dtype = scene.dtype
    r = geometry.radius.astype(dtype)
    r = jax.lax.stop_gradient(r)
    origin, direction = eye_rays(scene)
    mv = scene.modelview.astype(dtype)
    inv = inverse3(mv[:3, :3])
    o = apply3(inv, origin - Vec3(mv[0, 3], mv[1, 3], mv[2, 3]))
    d = apply3(inv, direction)
    a = dot(d, d)
    b = dot(o, d)
    c = dot(o, o) - r * r
    disc = b * b - a * c
    hit = disc >= 0
    s = jnp.sqrt(jnp.where(hit, disc, 0))
    t0 = (-b - s) / a
    t1 = (-b + s) / a
    in0 = hit & (t0 >= 0) & (t0 <= 1)
    in1 = hit & (t1 >= 0) & (t1 <= 1)
    t = jnp.where(in0, t0, t1)
    covered = in0 | in1
    t = jnp.where(covered, t, 0)
    p_obj = o + d.scale(t)
    n_obj = p_obj.scale(1 / r)
    P = origin + direction.scale(t)
    # Facing by window winding: the outward normal towards the viewer, unless mirrored.
    n_geo = apply3(normal_matrix(mv), n_obj)
    toward_eye = Vec3(jnp.zeros_like(P.x), jnp.zeros_like(P.x), jnp.ones_like(P.x))
    if not isinstance(scene.projection, Ortho):
        toward_eye = -P
    front = jnp.logical_xor(dot(n_geo, toward_eye) > 0, winding_flips(scene))
    back = covered & jnp.logical_not(front)
    return Fragments(
        position=P,
        normal=eye_normals(scene, n_obj),
        back=back,
        covered=covered,
        pixels=None,
        height=scene.viewport.height,
        width=scene.viewport.width,
    )
