"""Fragments + scene -> image: the shading stage, and the public ``render``.

``fragments(scene)`` runs the geometry stage once; ``shade(scene, fragments)``
runs the lighting equation on them and is the hot, differentiated path;
``render(scene)`` is the two in a row.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._export import compiled
from ._geometry import (
    Footprints,
    Fragments,
    MeshFragments,
    _without_lighting,
    footprints,
    mesh_fragments,
    sphere_fragments,
)
from ._lighting import Terms, channel, color_sum, combine, lighting_terms, vertex_colors
from ._lru import lookup
from ._memory import check as check_memory
from ._memory import max_memory, render_bytes
from ._safe import Vec3
from ._scene import (
    Frustum,
    Material,
    Ortho,
    Perspective,
    Scene,
    Sphere,
    Viewport,
    _is_concrete,
)


def _require_scene(scene: Any) -> None:
    if not isinstance(scene, Scene):
        hint = " (read a scene file with ds.load_scene)" if isinstance(scene, str | dict) else ""
        raise ValueError(f"scene: expected a ds.Scene, got {type(scene).__name__}{hint}")


def fragments(scene: Scene) -> Fragments:
    """The geometry stage: which surface point and normal each pixel sees.

    Depends only on the geometry, the modelview, the projection and the
    viewport; compute it once and pass it to :func:`shade` for every change of
    material or lights. With ``samples_per_pixel`` above 1, :class:`Footprints` (the
    samples of every pixel).
    """
    _require_scene(scene)
    h, w = scene.viewport.height, scene.viewport.width
    n = scene.samples_per_pixel
    check_memory(f"a {w}x{h} render", render_bytes(h, w, jnp.dtype(scene.dtype).itemsize, n))
    if max(h, w) * math.isqrt(n) > 16384:
        raise ValueError(
            f"Scene.samples_per_pixel: {n} samples per pixel make a {w}x{h} viewport "
            "sample more than 16384 points across; use fewer samples"
        )
    if isinstance(scene.geometry, Sphere):
        lean = _without_lighting(scene)
        return _sphere_fragments(lean) if n == 1 else _sphere_footprints(lean)
    if hasattr(scene.geometry, "mesh"):
        stage = mesh_fragments if n == 1 else footprints
        # A traced camera has no key, and fragments made under a trace are not kept.
        return lookup(_MESH_CACHE, _camera_key(scene), lambda: stage(scene), _MESH_CACHE_BYTES)
    raise ValueError(f"Scene.geometry: no renderer for {type(scene.geometry).__name__}")


# The analytic ray cast is many small operations: compiled, it is one call. With
# ``_xla.FIT_OPTIONS`` it compiles in about half the time (0.17-0.18 s against 0.30-0.34 s
# at 128x128) to the same fragments bit for bit; it runs in 0.76 against 0.66 ms at
# 128x128 and in the same time at 512x512 (a fit computes its fragments once).
_sphere_fragments = compiled(sphere_fragments)
_sphere_footprints = eqx.filter_jit(footprints)

# Rasterized meshes by geometry and camera: fitting and rendering the same mesh from the
# same camera again reuse the fragments instead of rasterizing anew.
# Least recently used entries go first once they hold more than _MESH_CACHE_BYTES (a
# 128x128 frame's fragments take about 0.5 MB in float32, a 512x512 one about 7 MB).
_MESH_CACHE: dict[tuple, tuple[Any, int]] = {}  # ``_lru.lookup``'s (fragments, bytes)
_MESH_CACHE_BYTES = 256 * 2**20


def _camera_key(scene: Scene) -> tuple | None:
    """What the geometry stage reads of ``scene`` (the geometry, the camera, the viewport
    and the switches that change normals or sampling), hashable; None where any of it
    is traced. A sphere's radius is a leaf (its value, shape and dtype count); a mesh is
    its file, resolved, and the file's modification time (a file written anew is
    another mesh, as ``Mesh.mesh`` reads it)."""
    leaves = jax.tree.leaves((scene.geometry, scene.projection, scene.modelview))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    arrays = [np.asarray(x) for x in leaves]
    values = tuple((a.shape, a.dtype.str, a.tobytes()) for a in arrays)
    geometry = scene.geometry
    file = None
    if hasattr(geometry, "file"):
        path = geometry.file.resolve()
        try:
            file = (str(path), path.stat().st_mtime_ns)
        except OSError:  # gone: reading it says so, where no fragments are kept
            file = (str(path), None)
    return (
        jax.tree.structure(geometry),
        file,
        scene.viewport,
        type(scene.projection),
        values,
        scene.normalize,
        scene.shade_model,
        scene.samples_per_pixel,
        str(scene.dtype),
    )


def _sided(scene: Scene, frags: Fragments) -> tuple[Vec3, Material]:
    """Normals and material per sample, with two-sided lighting's flip for back faces."""
    n, material = frags.normal, scene.material
    if not scene.light_model.two_side:
        return n, material
    back = frags.back
    n = Vec3(*(jnp.where(back, -c, c) for c in n))
    if scene.back_material is not None:

        def pick(front: Array, other: Array) -> Array:
            b = back.reshape(back.shape + (1,) * front.ndim)
            return jnp.where(b, other, front)

        material = jax.tree.map(pick, material, scene.back_material)
    return n, material


def _light(scene: Scene, P: Vec3, n: Vec3, material: Material) -> tuple[Array, Terms]:
    terms = lighting_terms(
        P,
        n,
        material,
        scene.lights,
        scene.light_model,
        specular_model=scene.specular_model,
        channels=scene.channels,
    )
    color = combine(terms, clamp=scene.clamp, color_control=scene.light_model.color_control)
    return color, terms


def _lit_vertices(scene: Scene, frags: MeshFragments) -> tuple[tuple, tuple | None]:
    """Each side's vertex colors ``(primary, secondary)`` and terms: the front, and the
    back under two-sided lighting (None otherwise)."""

    def side(normal: Vec3, material: Material) -> tuple:
        terms = lighting_terms(
            frags.position,
            normal,
            material,
            scene.lights,
            scene.light_model,
            specular_model=scene.specular_model,
            channels=scene.channels,
        )
        colors = vertex_colors(
            terms, clamp=scene.clamp, color_control=scene.light_model.color_control
        )
        return colors, terms

    front = side(frags.normal, scene.material)
    if not scene.light_model.two_side:
        return front, None
    material = scene.material if scene.back_material is None else scene.back_material
    return front, side(-frags.normal, material)


def _shade_mesh(scene: Scene, frags: MeshFragments) -> tuple[Array, Terms]:
    """Light the vertices (colors clamped per vertex), then interpolate per pixel
    (GL_SMOOTH) or take the provoking vertex (GL_FLAT); primary and secondary colors
    are interpolated separately and summed per pixel. Under two-sided lighting every
    vertex is lit for both faces, and back-facing triangles take the back colors."""

    def at_pixels(values: Array) -> Array:
        if scene.shade_model == "flat":
            return values[frags.vertex[2]]
        w, v = frags.weight, frags.vertex
        return (
            w[0][:, None] * values[v[0]]
            + w[1][:, None] * values[v[1]]
            + (w[2][:, None] * values[v[2]])
        )

    front, back = _lit_vertices(scene, frags)
    out = jax.tree.map(at_pixels, front)
    if back is not None:
        flip = frags.back[:, None]
        out = jax.tree.map(lambda f, b: jnp.where(flip, b, f), out, jax.tree.map(at_pixels, back))
    (primary, secondary), terms = out
    return color_sum(primary, secondary, clamp=scene.clamp), terms


def vertex_slots(scene: Scene, frags: MeshFragments) -> Array:
    """The clamped colors ``(M, c)`` that a mesh lit per vertex under GL_SINGLE_COLOR
    interpolates: one per vertex, and under two-sided lighting the back colors after
    them (``M = 2V``). Each pixel is a convex combination of these (:func:`_shade_mesh`)."""
    front, back = _lit_vertices(scene, frags)
    if front[0][1] is not None:
        raise ValueError("vertex_slots: GL_SEPARATE_SPECULAR_COLOR sums two colors per pixel")
    if back is None:
        return front[0][0]
    return jnp.concatenate([front[0][0], back[0][0]])


def shade_samples(
    scene: Scene, frags: Fragments | MeshFragments | Footprints
) -> tuple[Array, Terms]:
    """Colors (clamped as the scene says) and the unclamped terms of every sample (of
    every pixel, for :class:`Footprints`: the mean of its samples', the samples that miss
    taking the clear color in the colors and 0 in the terms)."""
    if isinstance(frags, Footprints):
        color, terms = shade_samples(scene, frags.samples)
        zero = jnp.zeros_like(background(scene))
        return frags.resolve(color, background(scene)), jax.tree.map(
            lambda t: frags.resolve(t, zero), terms
        )
    if isinstance(frags, MeshFragments):
        return _shade_mesh(scene, frags)
    n, material = _sided(scene, frags)
    return _light(scene, frags.position, n, material)


def background(scene: Scene) -> Float[Array, " c"]:
    """The clear color's channels (GL_COLOR_CLEAR_VALUE)."""
    return channel(scene.clear_color.astype(scene.dtype), scene.channels)


@eqx.filter_jit
def shade(scene: Scene, frags: Fragments, *, terms: bool = False) -> Any:
    """The shading stage: an ``(height, width, channels)`` image from precomputed fragments.

    With ``terms=True``, returns ``(image, Terms)`` where each term is an image
    too (zero where nothing is covered): the emission and ambient sum, and the
    diffuse and specular contribution of every light, before the clamp.
    """
    _require_scene(scene)
    if not isinstance(frags, Fragments | MeshFragments | Footprints):
        raise ValueError(f"frags: expected ds.fragments(scene), got {type(frags).__name__}")
    color, t = shade_samples(scene, frags)
    image = frags.to_image(color, background(scene))
    if not terms:
        return image
    zero = jnp.zeros_like(background(scene))
    as_image = lambda v: frags.to_image(v, zero)  # noqa: E731
    return image, Terms(
        as_image(t.emission_ambient),
        tuple(as_image(v) for v in t.diffuse),
        tuple(as_image(v) for v in t.specular),
    )  # the finer parts of emission_ambient are left out of images


def render(scene: Scene, *, terms: bool = False) -> Any:
    """Render ``scene`` to a float image of shape ``(height, width, channels)``.

    Row 0 is the top of the image; uncovered pixels hold the clear color.
    Differentiable with respect to every numeric leaf of the scene (camera and
    geometry leaves get zero gradients). ``terms=True`` also returns the
    per-term images (see :func:`shade`). A render whose estimated memory exceeds the
    limit (``ds.set_max_memory``) is made in bands of rows that fit it, where the
    projection is concrete (each band is the same camera with its window cut to those
    rows: the same pixels are covered, and the image agrees with the whole render to
    rounding, measured: 1e-13 on the analytic sphere in float64, 7e-7 on a mesh).
    """
    _require_scene(scene)
    h = scene.viewport.height
    itemsize = jnp.dtype(scene.dtype).itemsize
    rows = _band_rows(scene, itemsize)
    if rows is None or rows >= h:
        return _render(scene, terms=terms)
    parts = [
        _render(band, terms=terms)
        for band in (_band(scene, r0, min(r0 + rows, h)) for r0 in range(0, h, rows))
    ]
    if not terms:
        return jnp.concatenate(parts, axis=0)
    return jnp.concatenate([p[0] for p in parts], axis=0), jax.tree.map(
        lambda *xs: jnp.concatenate(xs, axis=0), *[p[1] for p in parts]
    )


@eqx.filter_jit
def _render(scene: Scene, *, terms: bool = False) -> Any:
    return shade(scene, fragments(scene), terms=terms)


def _band_rows(scene: Scene, itemsize: int) -> int | None:
    """Rows per band for a render over the memory limit (None: within it, or a camera
    that cannot be cut); too little memory even for one row is the limit's error."""
    h, w = scene.viewport.height, scene.viewport.width
    limit = max_memory()
    if render_bytes(h, w, itemsize, scene.samples_per_pixel) <= limit:
        return None
    proj = scene.projection
    if not isinstance(proj, Ortho | Frustum | Perspective) or not all(
        _is_concrete(getattr(proj, k)) for k in proj.keys
    ):
        return None
    n = scene.samples_per_pixel
    image = h * w * (scene.shape[2] + 1) * itemsize  # the output, held whole
    per_row = render_bytes(1, w, itemsize, n) - render_bytes(0, w, itemsize, n)
    rows = int((limit - render_bytes(0, w, itemsize, n) - image) // max(per_row, 1))
    if rows < 1:
        check_memory(f"a {w}x{h} render", render_bytes(h, w, itemsize, n))
    return rows


def _band(scene: Scene, r0: int, r1: int) -> Scene:
    """The scene's camera cut to rows ``r0:r1`` (row 0 at the top)."""
    proj = scene.projection
    if isinstance(proj, Perspective):
        top = float(proj.near) * math.tan(math.radians(float(proj.fovy)) / 2)
        right = top * float(proj.aspect)
        proj = Frustum(-right, right, -top, top, proj.near, proj.far)
    h = scene.viewport.height
    top, bottom = float(proj.top), float(proj.bottom)
    cut = type(proj)(
        proj.left,
        proj.right,
        top - (top - bottom) * r1 / h,
        top - (top - bottom) * r0 / h,
        proj.near,
        proj.far,
    )
    view = Viewport(scene.viewport.width, r1 - r0)
    return eqx.tree_at(lambda s: (s.viewport, s.projection), scene, (view, cut))


@eqx.filter_jit
def lighting(
    scene: Scene,
    position: Float[Array, "*points 3"],
    normal: Float[Array, "*points 3"],
    *,
    terms: bool = False,
) -> Any:
    """The lighting equation at eye-space points with (lighting) normals, shape ``(..., 3)``.

    Uses the scene's material, lights, light model, specular model, channels and
    clamp; the normals are used as given (front face). Returns colors of shape
    ``(..., channels)``, or ``(colors, Terms)`` with ``terms=True``.
    """
    dtype = scene.dtype
    P = Vec3(*jnp.moveaxis(jnp.asarray(position, dtype), -1, 0))
    n = Vec3(*jnp.moveaxis(jnp.asarray(normal, dtype), -1, 0))
    t = lighting_terms(
        P,
        n,
        scene.material,
        scene.lights,
        scene.light_model,
        specular_model=scene.specular_model,
        channels=scene.channels,
    )
    color = combine(t, clamp=scene.clamp, color_control=scene.light_model.color_control)
    return (color, t) if terms else color
