"""Separable least squares (variable projection): for given nonlinear parameters, the
free colors in closed form, as nonnegative least squares per channel.

The unclamped image is linear in the colors: setting each free color to 1 in one
lighting evaluation gives its basis image, and the fixed remainder is the rest. Color
k's value in channel c multiplies basis ``B[k][:, c]``, so each channel is a small
K x K weighted problem, solved for all channels at once by :func:`nnls_solve`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._params import Param, inject, split
from ._problem import _model, _natural, _Problem, _sum_of_squares, _uncovered


def _owner_of_part(part: str, light: int | None, linear: Sequence[Param]) -> int | None:
    """Which free color multiplies a part of the lighting equation (or None: fixed)."""
    wanted = {
        "emission": ["material.emission"],
        "global_ambient": ["material.ambient", "light_model.ambient"],
        "ambient": ["material.ambient", f"lights[{light}].ambient"],
        "diffuse": ["material.diffuse", f"lights[{light}].diffuse"],
        "specular": ["material.specular", f"lights[{light}].specular"],
    }[part]
    for k, p in enumerate(linear):
        if p.name in wanted:
            return k
    return None


def _parts(terms: Any) -> list[tuple[str, int | None, jax.Array]]:
    out = [("emission", None, terms.emission), ("global_ambient", None, terms.global_ambient)]
    for i, (a, d, s) in enumerate(zip(terms.ambient, terms.diffuse, terms.specular, strict=True)):
        out += [("ambient", i, a), ("diffuse", i, d), ("specular", i, s)]
    return out


def _bases(theta_n: jax.Array | None, problem: _Problem) -> list[tuple[jax.Array, jax.Array]]:
    """Per view: the basis images (K of shape ``(n, C)``) of the K free colors (each color set to
    1, one lighting evaluation, its parts sorted by the color they scale) and the fixed
    remainder ``(n, C)``."""
    nonlinear = [p for k, p in enumerate(problem.params) if k not in problem.linear]
    linear = [problem.params[k] for k in problem.linear]
    out = []
    for v in problem.views:
        scene = v.scene if theta_n is None else inject(v.scene, nonlinear, theta_n)
        scene = inject(scene, linear, jnp.ones(sum(p.size for p in linear), scene.dtype))
        _, terms = _model(v, scene)
        b = jnp.zeros_like(v.target) + _uncovered(v, scene)
        basis = [jnp.zeros_like(v.target) for _ in linear]
        for part, light, value in _parts(terms):
            k = _owner_of_part(part, light, linear)
            if k is None:
                b = b + value
            else:
                basis[k] = basis[k] + value
        out.append((basis, b))
    return out


def _spd_solve(G: list[list[jax.Array]], b: list[jax.Array]) -> list[jax.Array]:
    """Solve ``G x = b`` for a small symmetric positive definite G, written out (a
    Cholesky factorization unrolled over K x K scalars, each an array over channels):
    cheap to compile and to differentiate, unlike a batched LAPACK call."""
    K = len(b)
    L = [[None] * K for _ in range(K)]
    for i in range(K):
        for j in range(i + 1):
            acc = G[i][j] - sum((L[i][m] * L[j][m] for m in range(j)), 0.0)
            if i == j:
                L[i][i] = jnp.sqrt(jnp.maximum(acc, jnp.finfo(acc.dtype).tiny))
            else:
                L[i][j] = acc / L[j][j]
    z = []
    for i in range(K):
        z.append((b[i] - sum((L[i][m] * z[m] for m in range(i)), 0.0)) / L[i][i])
    x: list[Any] = [None] * K
    for i in reversed(range(K)):
        x[i] = (z[i] - sum((L[m][i] * x[m] for m in range(i + 1, K)), 0.0)) / L[i][i]
    return x


NNLS_MAX_COLORS = 6


def on_support(G: list[list[jax.Array]], on: Sequence[Any]) -> list[list[jax.Array]]:
    """``G`` with the rows and columns of unknowns off the support (``on[k]`` false)
    replaced by the identity's, so that a solve leaves them at their right-hand side."""
    K = len(G)
    return [
        [jnp.where(on[i] & on[j], G[i][j], 1.0 if i == j else 0.0) for j in range(K)]
        for i in range(K)
    ]


def colors_from_sums(
    G: list[list[jax.Array]], b: list[jax.Array], energy: jax.Array
) -> tuple[list[jax.Array], list[list[jax.Array]]]:
    """The closed-form colors from their normal equations ``G``, ``b`` (K x K and K arrays
    over the channels; ``energy`` the weighted sum of squares of the target less the fixed
    rest), by :func:`nnls_solve`: a tiny ridge keeps a color without any visible effect
    at 0 instead of NaN, and supports that differ in cost by rounding only tie (the
    smaller one wins). Returns the colors and ``G`` with its ridge."""
    K = len(b)
    top = jnp.max(jnp.stack([G[k][k] for k in range(K)]), axis=0)
    ridge = 1e-14 * top + jnp.finfo(top.dtype).tiny
    G = [[G[i][j] + (ridge if i == j else 0.0) for j in range(K)] for i in range(K)]
    tie = 64 * jnp.finfo(top.dtype).eps * energy
    return nnls_solve(G, b, tie), G


def nnls_solve(G: list[list[jax.Array]], b: list[jax.Array], tie: Any = 0.0) -> list[jax.Array]:
    """Nonnegative least squares ``min x^T G x - 2 b^T x`` over ``x >= 0`` for K <=
    :data:`NNLS_MAX_COLORS` unknowns (each an array over channels), exactly, by
    enumeration: the minimum is the unconstrained solution on its support, so it is the
    cheapest feasible one among the 2^K supports. All supports are solved at once (their
    systems stacked on a leading axis, the rows and columns outside a support replaced by
    the identity), so the number of operations is that of one K x K solve. Each color in
    a support costs ``tie`` (rounding): a larger support must be cheaper by more than that
    to win. Traceable and vmappable; the derivative is that of the chosen support's
    solve (:func:`_nnls_jvp`: one K x K solve, not one per support). More unknowns: the
    unconstrained solution (the caller checks its sign)."""
    if len(b) > NNLS_MAX_COLORS:
        return _spd_solve(G, b)
    return _nnls(G, b, tie)


@jax.custom_jvp
def _nnls(G: list[list[jax.Array]], b: list[jax.Array], tie: Any) -> list[jax.Array]:
    K = len(b)
    masks = np.array([[m >> k & 1 for k in range(K)] for m in range(1, 2**K)], bool)  # (S, K)
    on = [jnp.asarray(masks[:, k]).reshape(-1, *([1] * jnp.ndim(b[k]))) for k in range(K)]
    Gs = on_support(G, on)
    xs = _spd_solve(Gs, [jnp.where(on[k], b[k], 0.0) for k in range(K)])  # each (S, ...)
    xs = [jnp.where(on[k], x, 0.0) for k, x in enumerate(xs)]
    feasible = functools.reduce(jnp.logical_and, [x >= 0 for x in xs])
    size = jnp.asarray(masks.sum(axis=1), b[0].dtype).reshape(on[0].shape)
    cost = jnp.where(feasible, -sum(b[k] * xs[k] for k in range(K)) + tie * size, jnp.inf)
    # The empty support (x = 0, cost 0) first: it wins where nothing is cheaper.
    cost = jnp.concatenate([jnp.zeros_like(cost[:1]), cost])
    pick = jax.nn.one_hot(jnp.argmin(cost, axis=0), cost.shape[0], axis=0, dtype=cost.dtype)
    return [jnp.sum(pick[1:] * x, axis=0) for x in xs]


@_nnls.defjvp
def _nnls_jvp(primals: tuple, tangents: tuple) -> tuple:
    """The derivative of the chosen support's solve: on the support S (where x > 0),
    ``G_SS dx_S = db_S - dG_S. x``, and ``dx = 0`` off it. Linear in the tangents, so
    reverse mode transposes it."""
    G, b, tie = primals
    dG, db, _ = tangents
    x = _nnls(G, b, tie)
    K = len(b)
    on = [x[k] > 0 for k in range(K)]
    Gs = on_support(G, on)
    rhs = [
        jnp.where(on[i], db[i] - sum((dG[i][j] * x[j] for j in range(K)), 0.0), 0.0)
        for i in range(K)
    ]
    dx = _spd_solve(Gs, rhs)
    return x, [jnp.where(on[k], d, 0.0) for k, d in enumerate(dx)]


def _separable(u_nonlinear: jax.Array, problem: _Problem) -> tuple[jax.Array, jax.Array]:
    """Variable projection: the closed-form colors for given nonlinear parameters, and
    the residuals there. Color k's value in channel c multiplies basis ``B[k][:, c]``,
    so each channel is a K x K weighted least-squares problem, solved for all channels
    at once."""
    nonlinear = [p for k, p in enumerate(problem.params) if k not in problem.linear]
    theta_n = _natural(nonlinear, u_nonlinear, problem.log) if nonlinear else None
    bases = _bases(theta_n, problem)
    K = len(problem.linear)
    pairs = [(k, j) for k in range(K) for j in range(k, K)]
    sums = 0.0
    for (B, b), v in zip(bases, problem.views, strict=True):
        w = v.sqrt_w**2
        y = v.target - b
        prods = [w * B[k] * B[j] for k, j in pairs] + [w * B[k] * y for k in range(K)]
        # One reduction per product, not one of their stack, which XLA writes to memory
        # first (6 x n x C numbers, and as many tangents, per step): a 128x128 separable
        # solve in 3.3-3.6 ms instead of 3.7-3.8 (alternating runs, 2-core Xeon).
        sums = sums + jnp.stack([jnp.sum(q, axis=0) for q in [*prods, w * y * y]])  # (M, C)
    gram = {pair: sums[m] for m, pair in enumerate(pairs)}
    G = [[gram[min(k, j), max(k, j)] for j in range(K)] for k in range(K)]
    b = [sums[len(pairs) + k] for k in range(K)]
    theta, _ = colors_from_sums(G, b, sums[-1])  # K arrays over C
    res = []
    for (B, b), v in zip(bases, problem.views, strict=True):
        pred = b + sum(B[k] * theta[k] for k in range(K))
        res.append((v.sqrt_w * (pred - v.target)).reshape(-1))
    return jnp.concatenate(res), jnp.concatenate(theta)  # color k's channels, in order


def _assemble(problem: _Problem, u_nonlinear: jax.Array, theta_l: jax.Array) -> jax.Array:
    """Natural values of all parameters from the nonlinear (unconstrained) and linear
    (closed-form) parts, in the order of ``problem.params``."""
    nonlinear = [p for k, p in enumerate(problem.params) if k not in problem.linear]
    theta_n = split(nonlinear, _natural(nonlinear, u_nonlinear, problem.log)) if nonlinear else []
    theta_lin = split([problem.params[k] for k in problem.linear], theta_l)
    out, ni, li = [], 0, 0
    for k in range(len(problem.params)):
        if k in problem.linear:
            out.append(theta_lin[li])
            li += 1
        else:
            out.append(theta_n[ni])
            ni += 1
    return jnp.concatenate(out)


def closed_form_holds(
    theta: jax.Array, theta_l: jax.Array, clamped: jax.Array, linear: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Whether the closed form holds at a separable solve's result (``theta`` all
    parameters, ``theta_l`` the colors): colors >= 0 and the clamp inactive on the
    pixels used (the ``clamped`` residuals those of the ``linear``, unclamped image, to
    rounding); and the clamped residuals' sum of squares."""
    gap = jnp.max(jnp.abs(clamped - linear))
    tol = 100 * jnp.finfo(theta.dtype).eps * (1 + jnp.max(jnp.abs(clamped)))
    valid = (jnp.min(theta_l) >= 0) & (gap <= tol) & jnp.all(jnp.isfinite(theta))
    return valid, _sum_of_squares(clamped)
