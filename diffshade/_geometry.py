"""The geometry stage: what surface point and normal each pixel sees.

Its output, :class:`Fragments`, depends only on the geometry, the modelview and
the camera. Material fitting never moves those, so fragments are computed once
and every shading call reuses them. The stage is not differentiated: its inputs
pass through ``stop_gradient``, so their gradients are zero (finite), never NaN.
"""

from __future__ import annotations

import functools
import math
from typing import Any, ClassVar, Self

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._camera import eye_rays, mirrors
from ._safe import Vec3, dot, normalize
from ._scene import LightModel, Material, Ortho, Scene, Sphere, _is_concrete, cast


def _place(frags: Any, values: Array, background: Array) -> Array:
    c = values.shape[-1]
    values = jnp.where(frags.covered[:, None], values, background)
    if frags.pixels is None:
        return values.reshape(frags.height, frags.width, c)
    image = jnp.broadcast_to(background, (frags.height * frags.width, c))
    return image.at[frags.pixels].set(values).reshape(frags.height, frags.width, c)


class _PixelSet(eqx.Module):
    """Per-pixel arrays of one length ``n``: the whole image, or its covered pixels."""

    back: Bool[Array, " n"]
    covered: Bool[Array, " n"]
    pixels: Int[Array, " n"] | None
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)

    per_pixel: ClassVar[tuple[str, ...]] = ("back", "covered")

    @property
    def size(self) -> int:
        return int(self.covered.shape[0])

    def compact(self) -> Self:
        """Only the covered pixels (needs concrete fragments, not traced ones)."""
        keep = np.flatnonzero(np.asarray(self.covered))
        pixels = keep if self.pixels is None else np.asarray(self.pixels)[keep]

        out = eqx.tree_at(
            lambda f: f.pixels,
            self,
            jax.device_put(np.asarray(pixels, np.int32)),
            is_leaf=lambda x: x is None,
        )
        return out.take(keep, host=True)

    def take(self, index: np.ndarray, host: bool = False) -> Self:
        """The samples at ``index`` (a constant index array): traceable, or with ``host``
        gathered on the host (concrete values: one copy each, no eager device gathers;
        put back with ``jax.device_put``, which compiles nothing, where ``jnp.asarray``
        compiles a small program per shape and dtype: about 20 ms each in a first fit)."""
        out = self
        for name in self.per_pixel:
            if host:
                value = jax.tree.map(
                    lambda a: jax.device_put(np.asarray(a)[index]), getattr(self, name)
                )
            else:
                value = jax.tree.map(lambda a: a[index], getattr(self, name))
            out = eqx.tree_at(lambda f, name=name: getattr(f, name), out, value)
        return out

    def to_image(self, values: Float[Array, "n c"], background: Float[Array, " c"]) -> Array:
        """Place per-pixel values into an ``(height, width, c)`` image over ``background``."""
        return _place(self, values, background)


class Fragments(_PixelSet):
    """Per-pixel surface samples, lit per pixel (the analytic sphere; meshes in
    ``"phong"`` shading).

    ``position`` and ``normal`` are eye-space :class:`Vec3` of arrays of shape
    ``(n,)``; ``normal`` is OpenGL's lighting normal (the object normal times the
    inverse transpose of the modelview, then GL_NORMALIZE / GL_RESCALE_NORMAL if
    asked), not yet flipped for back faces. ``back`` marks back-facing samples (by
    window winding, as OpenGL decides), ``covered`` the pixels the geometry covers.
    ``pixels`` holds each sample's flat pixel index (row-major from the top row);
    ``None`` means sample ``k`` is pixel ``k`` of the whole image.
    """

    position: Vec3
    normal: Vec3

    per_pixel: ClassVar[tuple[str, ...]] = ("back", "covered", "position", "normal")


class MeshFragments(_PixelSet):
    """A rasterized mesh, lit per vertex (``"smooth"`` and ``"flat"`` shading).

    ``position`` and ``normal`` are the mesh's eye-space vertices and lighting normals,
    :class:`Vec3` of ``(V,)`` arrays. Per pixel, ``vertex`` holds the three vertex
    indices of the triangle it sees (the last is the provoking vertex) and ``weight``
    their perspective-correct barycentric weights.
    """

    position: Vec3
    normal: Vec3
    vertex: tuple[Int[Array, " n"], Int[Array, " n"], Int[Array, " n"]]
    weight: tuple[Float[Array, " n"], Float[Array, " n"], Float[Array, " n"]]

    per_pixel: ClassVar[tuple[str, ...]] = ("back", "covered", "vertex", "weight")


class Footprints(eqx.Module):
    """Pixels seen through ``k * k`` samples each (``Scene.samples_per_pixel``): a k x k
    grid over each pixel's square, at the centres of its cells, averaged with equal
    weights (a box filter).

    ``samples`` holds the samples, ``k * k`` consecutive ones per pixel, in the order
    of ``pixels`` (:class:`Fragments` or :class:`MeshFragments` of a viewport k times
    larger each way, whose pixel centres are those sample points). A pixel is
    ``covered`` when any of its samples is; its value is the mean of its samples,
    those that miss the geometry taking the clear color.
    """

    samples: Fragments | MeshFragments
    covered: Bool[Array, " n"]
    pixels: Int[Array, " n"] | None
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    per: int = eqx.field(static=True)  # samples per pixel

    @property
    def size(self) -> int:
        return int(self.covered.shape[0])

    @property
    def coverage(self) -> Float[Array, " n"]:
        """The fraction of each pixel's samples that hit the geometry."""
        hit = self.samples.covered.reshape(-1, self.per)
        return jnp.mean(hit.astype(jnp.result_type(float)), axis=1)

    def resolve(self, values: Float[Array, "m c"], fill: Float[Array, " c"]) -> Array:
        """Per-sample values to per-pixel means, samples that miss taking ``fill``."""
        values = jnp.where(self.samples.covered[:, None], values, fill)
        return jnp.mean(values.reshape(-1, self.per, values.shape[-1]), axis=1)

    def compact(self) -> Self:
        """Only the covered pixels, each with all its samples (needs concrete values)."""
        keep = np.flatnonzero(np.asarray(self.covered))
        pixels = keep if self.pixels is None else np.asarray(self.pixels)[keep]
        index = (keep[:, None] * self.per + np.arange(self.per)).reshape(-1)
        samples = self.samples.take(index, host=True)
        return Footprints(
            samples=samples,
            covered=jax.device_put(np.asarray(self.covered)[keep]),
            pixels=jax.device_put(np.asarray(pixels, np.int32)),
            height=self.height,
            width=self.width,
            per=self.per,
        )

    def to_image(self, values: Float[Array, "n c"], background: Float[Array, " c"]) -> Array:
        """Place per-pixel values into an ``(height, width, c)`` image over ``background``."""
        return _place(self, values, background)


def footprints(scene: Scene) -> Footprints:
    """The geometry stage of a scene with ``samples_per_pixel = k * k``: the samples are
    the pixels of the same camera with a viewport k times larger each way, regrouped so
    that each pixel's k x k samples are consecutive."""
    from ._scene import Viewport  # noqa: PLC0415

    n, vp = scene.samples_per_pixel, scene.viewport
    k = math.isqrt(n)
    big = eqx.tree_at(lambda s: s.viewport, scene, Viewport(k * vp.width, k * vp.height))
    frags = sphere_fragments(big) if isinstance(scene.geometry, Sphere) else mesh_fragments(big)
    # The sample order from iotas, not a NumPy array: under jit an array of every
    # sample's index would be a constant of the program, which XLA compiles slowly.
    y, x, i, j = (
        jax.lax.broadcasted_iota(jnp.int32, (vp.height, vp.width, k, k), d) for d in range(4)
    )
    order = ((y * k + i) * (k * vp.width) + x * k + j).reshape(-1)
    samples = frags.take(order)
    return Footprints(
        samples=samples,
        covered=jnp.any(samples.covered.reshape(-1, n), axis=1),
        pixels=None,
        height=vp.height,
        width=vp.width,
        per=n,
    )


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


def window_coordinates(scene: Scene, P: Vec3) -> tuple[Array, Array]:
    """Eye-space points to window ``(x, y, depth)`` and ``1 / w_clip``, in float32 as
    OpenGL computes them."""
    f32 = jnp.float32
    proj = scene.projection.matrix().astype(f32)
    p = Vec3(*(c.astype(f32) for c in P))
    clip = [proj[i, 0] * p.x + proj[i, 1] * p.y + proj[i, 2] * p.z + proj[i, 3] for i in range(4)]
    inv_w = 1 / clip[3]
    vp = scene.viewport
    x = (clip[0] * inv_w + 1) * (vp.width / 2)
    y = (clip[1] * inv_w + 1) * (vp.height / 2)
    z = (clip[2] * inv_w + 1) / 2
    return jnp.stack([x, y, z], -1), inv_w


@functools.cache
def _plain_lighting(dtype: Any) -> tuple[LightModel, Material]:
    # Concrete even when first asked inside a transformation (cached for every later one).
    with jax.ensure_compile_time_eval():
        return cast(LightModel(), dtype), cast(Material(), dtype)


def _without_lighting(scene: Scene) -> Scene:
    """``scene`` with no lights and a default light model and material (in its dtype),
    for the compiled geometry stage, which reads none of them: scenes that differ only
    in their lighting (a model selection's candidates, a spot cone on or off) then share
    one compiled ray cast instead of each compiling its own."""
    light_model, material = _plain_lighting(jnp.dtype(scene.dtype))
    return eqx.tree_at(
        lambda s: (s.lights, s.light_model, s.material), scene, ((), light_model, material)
    )


def mesh_fragments(scene: Scene) -> Fragments | MeshFragments:
    """Rasterize the scene's mesh (OpenGL's rules, see ``_raster``) once.

    For ``"smooth"`` and ``"flat"`` shading, returns :class:`MeshFragments` (lighting
    per vertex); for ``"phong"``, :class:`Fragments` whose normals are the interpolated
    vertex normals, renormalized to their interpolated length (unit for unit vertex
    normals, so a scaled modelview without GL_NORMALIZE shortens them as it does for
    the analytic sphere).

    One compiled program (the mesh's arrays its arguments): run op by op, as it was for
    a concrete scene, its operations compiled 57 small programs in a fresh process,
    2.4 s of a first fit on the GLUT sphere.
    """
    mesh = scene.geometry.mesh()  # type: ignore[attr-defined]
    arrays = (_without_lighting(scene), mesh.vertices, mesh.normals, mesh.triangles)
    # Run, nothing is rasterized where a vertex is behind the eye, and this raises; traced
    # (inside a render, or any outer transformation, even of a concrete scene), the stage
    # rasterizes whatever it gets, as it always did.
    frags, in_front = _mesh_stage(*arrays, True)
    if not _is_concrete(in_front):
        return _mesh_stage(*arrays, False)[0]
    if not bool(in_front):
        raise ValueError(
            "Scene.geometry: part of the mesh is at or behind the eye plane (w <= 0), "
            "which this rasterizer does not clip; move it in front of the camera"
        )
    return frags


@eqx.filter_jit
def _mesh_stage(
    scene: Scene, vertices: Any, normals: Any, triangles: Any, guard: bool
) -> tuple[Fragments | MeshFragments, Array]:
    """:func:`mesh_fragments`, and whether every vertex is in front of the eye (where
    one is not and ``guard`` is set, nothing is rasterized: the caller raises)."""
    from ._raster import rasterize  # noqa: PLC0415

    scene = jax.lax.stop_gradient(scene)
    dtype = scene.dtype
    mv = scene.modelview.astype(dtype)
    v = Vec3.of(jnp.asarray(vertices, dtype).T)
    P = apply3(mv[:3, :3], v) + Vec3(mv[0, 3], mv[1, 3], mv[2, 3])
    n = eye_normals(scene, Vec3.of(jnp.asarray(normals, dtype).T))
    window, inv_w = window_coordinates(scene, P)
    in_front = jnp.all(inv_w > 0)
    vp = scene.viewport
    npix = vp.width * vp.height

    def host(window: Any, inv_w: Any, triangles: Any) -> tuple:
        window, inv_w = np.asarray(window), np.asarray(inv_w)
        if guard and not np.all(inv_w > 0):  # not rasterized: the caller raises
            return (
                np.full(npix, -1, np.int32),
                np.zeros((npix, 3), np.dtype(dtype)),
                np.zeros(npix, bool),
            )
        tri, w, back = rasterize(window, inv_w, np.asarray(triangles), vp.width, vp.height)
        return tri, w.astype(np.dtype(dtype)), back

    shapes = (
        jax.ShapeDtypeStruct((npix,), jnp.int32),
        jax.ShapeDtypeStruct((npix, 3), dtype),
        jax.ShapeDtypeStruct((npix,), jnp.bool_),
    )
    tri, w, back = jax.pure_callback(
        host, shapes, window, inv_w, triangles, vmap_method="sequential"
    )
    covered = tri >= 0
    corners = jnp.asarray(triangles)[jnp.where(covered, tri, 0)]
    vertex = (corners[:, 0], corners[:, 1], corners[:, 2])
    weight = (w[:, 0], w[:, 1], w[:, 2])
    if scene.shade_model != "phong":
        frags = MeshFragments(
            position=P,
            normal=n,
            vertex=vertex,
            weight=weight,
            back=back,
            covered=covered,
            pixels=None,
            height=vp.height,
            width=vp.width,
        )
        return frags, in_front

    def interpolate(a: Array) -> Array:
        return sum(wk * a[vk] for wk, vk in zip(weight, vertex, strict=True))

    Pp = Vec3(*(interpolate(c) for c in P))
    length = interpolate(jnp.sqrt(dot(n, n)))
    npix_n = normalize(Vec3(*(interpolate(c) for c in n))).scale(length)
    frags = Fragments(
        position=Pp,
        normal=npix_n,
        back=back,
        covered=covered,
        pixels=None,
        height=vp.height,
        width=vp.width,
    )
    return frags, in_front
