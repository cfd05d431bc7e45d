"""The least-squares problem of a fit: views (a scene, its fragments, the targets and
weights over the covered pixels), the free parameters, and the residuals.

Bounded parameters are solved as they are (the default, bounded solver) or as ``log``
(``_Problem.log``, for solvers without bounds); positions as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import Footprints, Fragments, MeshFragments
from ._params import Param, inject, lower_bound, split, to_natural, to_unconstrained
from ._reduce import Reduced, reduced_residuals
from ._render import background, shade_samples
from ._scene import Scene


class View(NamedTuple):
    """One image to fit: the scene that made it (holding this view's fixed values) and
    the target image ``(H, W, C)``; ``weight`` (``(H, W)`` or ``(H, W, C)``) scales each
    pixel's residual."""

    scene: Scene
    image: Any
    weight: Any = None


class _View(eqx.Module):
    scene: Scene
    frags: Fragments | MeshFragments | Footprints
    # The targets and the square roots of their weights over the covered pixels: host
    # arrays (read-only) in ``ds.fit``, transferred with each program's call; device
    # arrays in ``ds.fit_batch``.
    target: np.ndarray | jax.Array
    sqrt_w: np.ndarray | jax.Array
    # Each sample's neighbours (``_verdict.neighbours``), for the report's Moran sums:
    # computed once per view, not in every compiled report.
    nb: jax.Array
    # The per-vertex form of the view's residuals, for the solve (``_reduce``).
    reduced: Reduced | None = None

    # Initializers of their own (the fields as given): equinox then skips its check of
    # every leaf passed for a JAX-transformed function (a walk over the whole scene and
    # its fragments, 0.2-0.4 ms of a warm fit for these two classes).
    def __init__(
        self,
        scene: Scene,
        frags: Fragments | MeshFragments | Footprints,
        target: np.ndarray | jax.Array,
        sqrt_w: np.ndarray | jax.Array,
        nb: jax.Array,
        reduced: Reduced | None = None,
    ) -> None:
        self.scene, self.frags, self.target, self.sqrt_w = scene, frags, target, sqrt_w
        self.nb, self.reduced = nb, reduced


class _Problem(eqx.Module):
    views: tuple[_View, ...]
    params: tuple[Param, ...] = eqx.field(static=True)
    linear: tuple[int, ...] = eqx.field(static=True)  # indices of closed-form colors
    # Bounded parameters solved as log (solvers without bounds) or as they are.
    log: bool = eqx.field(static=True, default=False)

    def __init__(
        self,
        views: tuple[_View, ...],
        params: tuple[Param, ...],
        linear: tuple[int, ...],
        log: bool = False,
    ) -> None:
        self.views, self.params, self.linear, self.log = views, params, linear, log


def _model(view: _View, scene: Scene) -> tuple[jax.Array, jax.Array]:
    color, terms = shade_samples(scene, view.frags)
    return color, terms


def _uncovered(view: _View, scene: Scene) -> jax.Array | float:
    """The clear color's part of each pixel: its samples that miss the geometry (0 but
    for :class:`Footprints`). No color is fitted there, so it is part of the fixed rest."""
    if not isinstance(view.frags, Footprints):
        return 0.0
    return (1 - view.frags.coverage.astype(scene.dtype))[:, None] * background(scene)


def _pixel_residuals(v: _View, scene: Scene) -> jax.Array:
    color, _ = _model(v, scene)
    return (v.sqrt_w * (color - v.target)).reshape(-1)


def _residuals(theta: jax.Array, problem: _Problem, *, reduced: bool = False) -> jax.Array:
    """The weighted pixel residuals of every view. With ``reduced`` (what the plain solve
    minimizes), a view with a per-vertex form gives its ``k`` reduced residuals instead
    (the same sum of squares but for a constant, the same ``J^T J`` and ``J^T r``)."""
    out = []
    for v in problem.views:
        scene = inject(v.scene, problem.params, theta)
        if reduced and v.reduced is not None:
            out.append(reduced_residuals(v.reduced, scene, v.frags))
        else:
            out.append(_pixel_residuals(v, scene))
    return jnp.concatenate(out)


def _natural(params: Sequence[Param], u: jax.Array, log: bool = False) -> jax.Array:
    return jnp.concatenate(
        [to_natural(p, x, log) for p, x in zip(params, split(params, u), strict=True)]
    )


def _unconstrained(params: Sequence[Param], x: jax.Array, log: bool = False) -> jax.Array:
    return jnp.concatenate(
        [to_unconstrained(p, v, log) for p, v in zip(params, split(params, x), strict=True)]
    )


def _lower(params: Sequence[Param], log: bool, dtype: Any) -> jax.Array:
    """The solved values' lower bounds: 0 for bounded parameters solved as they are."""
    bounds = [lower_bound(p) if not log else -math.inf for p in params for _ in range(p.size)]
    return jnp.asarray(bounds, dtype)


def _plain_residuals(u: jax.Array, problem: _Problem) -> jax.Array:
    return _residuals(_natural(problem.params, u, problem.log), problem, reduced=True)


class Tangents(NamedTuple):
    """The residuals ``r`` ``(n,)`` at a point and their tangents ``T`` ``(n, d)``;
    ``columns[k]`` says which tangent and channel the Jacobian's column ``k`` is
    (channel -1: every channel; a residual's channel is its index modulo ``channels``,
    every view's residuals being its ``(n, C)`` samples in row-major order): see
    :func:`tangents`."""

    r: jax.Array
    T: jax.Array
    columns: tuple[tuple[int, int], ...]
    channels: int


def tangents(theta: jax.Array, problem: _Problem) -> Tangents:
    """The residuals at ``theta`` (natural parameters) and the fewest tangents that
    give their Jacobian. In an RGB scene each of a color's red, green and blue changes
    only its own channel (OpenGL lights every channel apart), so one tangent, all three
    components at once, gives the color's three columns, each on its own channel's
    rows: for diffuse, specular and shininess free, 3 tangents instead of 7."""
    channels = problem.views[0].target.shape[-1]
    directions, columns = [], []
    k = 0
    for q in problem.params:
        if q.kind == "color" and q.size == channels == 3:
            directions.append(range(k, k + 3))
            columns += [(len(directions) - 1, c) for c in range(3)]
        else:
            for j in range(k, k + q.size):
                directions.append(range(j, j + 1))
                columns.append((len(directions) - 1, -1))
        k += q.size
    E = np.zeros((len(directions), k))
    for d, at in enumerate(directions):
        E[d, list(at)] = 1.0
    r, T = jax.vmap(
        lambda e: jax.jvp(lambda t: _residuals(t, problem), (theta,), (e,)), out_axes=(None, 1)
    )(jnp.asarray(E, theta.dtype))
    return Tangents(r, T, tuple(columns), channels)


def triangular_factor(T: jax.Array, columns: Sequence[tuple[int, int]], channels: int) -> jax.Array:
    """The ``(p, p)`` triangular factor R of the Jacobian's QR (``R^T R = J^T J``, the
    same singular values and right singular vectors), from the tangents ``T`` without
    forming the Jacobian: the rows of one channel see only the tangents, so a QR per
    channel of its rows' tangents (``(n / C, d)`` each, a fifth of the work at 128x128
    RGB), each factor's columns put in the parameters' places, and a QR of those
    stacked factors (orthogonal transformations only, as stable as one QR of J)."""
    d = T.shape[1]
    per = T.reshape(-1, channels, d)
    if per.shape[0] < d:  # fewer rows than tangents: zero rows keep the factors square
        per = jnp.concatenate([per, jnp.zeros((d - per.shape[0], channels, d), T.dtype)])
    blocks = jnp.linalg.qr(jnp.swapaxes(per, 0, 1), mode="r")  # (C, d, d)
    p = len(columns)
    place = np.zeros((channels, d, p))  # tangent j of channel c -> its column
    for col, (j, c) in enumerate(columns):
        for ch in range(channels) if c < 0 else (c,):
            place[ch, j, col] = 1.0
    stacked = jnp.einsum("cij,cjk->cik", blocks, jnp.asarray(place, T.dtype)).reshape(-1, p)
    return jnp.linalg.qr(stacked, mode="r")


def _sum_of_squares(r: jax.Array) -> jax.Array:
    """The residual sum of squares; inf where a residual is not finite."""
    return jnp.sum(jnp.where(jnp.isfinite(r), r * r, jnp.inf))
