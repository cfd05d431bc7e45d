"""The lean separable solve: Gauss-Newton on the problem that the closed-form colors
leave, from sums of products over the pixels, without materializing the residuals'
Jacobian.

For nonlinear parameters ``u`` (shininess, spot exponent, attenuation, positions) the
image is ``b(u) + sum_k B_k(u) theta_k`` (:mod:`._separable`), and the colors ``theta``
are the nonnegative least-squares solution for each channel. With the columns
``X = [B_1 .. B_K, z]`` (``z = target - b``) and ``c = [theta, -1]``, the residual is
``rho = X c`` and the reduced objective ``f(u) = sum w rho^2``. On the colors' support
``S`` (``theta`` fixed at 0 off it) they change with ``u`` as ``dtheta_a = -G_SS^-1
q_a``, with ``G = B^T W B`` and ``q_a[k] = sum w (dB_ak rho + B_k drho_a)``,
``drho_a = dX_a c`` (the colors held). The reduced residuals' Jacobian is then
``J_a = drho_a + B dtheta_a``, and a step needs:

- ``J^T W J`` (Gauss-Newton's matrix), from the sums of products of the varying columns
  and their tangents against all columns and tangents, one small product per step;
- ``f`` and the gradient ``2 J^T W rho`` from the residuals themselves: from the sums,
  they cancel to rounding where the residuals are small (a solve that stalls short of
  the precision the image allows).

So a step needs the columns and their first derivatives in ``u`` (forward mode
through the lighting model): no ``(n, p)`` Jacobian, no QR. The columns that no
nonlinear parameter reaches (the diffuse basis when only the shininess is free) are
evaluated once per solve, with their products (:func:`varying_columns`); under gray
lights one basis image serves every channel (:func:`shares_channels`).

:class:`ReducedGaussNewton` is the optimistix minimiser that takes these steps, with the
damping, bounds, gain ratio and stopping rule of
:class:`~diffshade._solver.BoundedLevenbergMarquardt` (a parameter can end exactly on
its bound). ``ds.fit`` takes it for its separable phase (see :func:`applies`) and the
general separable solve where it does not end successfully.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._geometry import Fragments
from ._params import Param, split
from ._problem import Tangents, _lower, _natural, _Problem, _residuals
from ._separable import (
    NNLS_MAX_COLORS,
    _assemble,
    _bases,
    _owner_of_part,
    _spd_solve,
    closed_form_holds,
    colors_from_sums,
    on_support,
)
from ._solver import Damped, damped_step, gain, stops
from ._solver import _lower as _lower_option
from ._xla import materialized

# A lean solve for at most this many nonlinear parameters (each adds a tangent image
# per varying column to every step's product; more go to the general solve).
MAX_NONLINEAR = 3


def _reached(part: str, light: int | None, nonlinear: Sequence[Param]) -> bool:
    """Whether a nonlinear parameter changes a part of the lighting equation: the
    shininess the specular parts; a light's own parameters (position, attenuation,
    spotlight) its three parts, which OpenGL attenuates and spot-scales together;
    anything else every part."""
    for p in nonlinear:
        if p.name == "material.shininess":
            if part == "specular":
                return True
        elif p.name.startswith("lights[") and p.kind != "color":
            if light is not None and p.name.startswith(f"lights[{light}]."):
                return True
        else:
            return True
    return False


def varying_columns(problem: _Problem) -> tuple[int, ...]:
    """The columns (``0..K-1`` the closed-form colors' bases, ``K`` the target less the
    fixed rest) that a nonlinear parameter changes. Static: from the parameters' names
    and the scene's lights."""
    nonlinear = [p for k, p in enumerate(problem.params) if k not in problem.linear]
    linear = [problem.params[k] for k in problem.linear]
    K = len(linear)
    lights = max(len(v.scene.lights) for v in problem.views)
    parts = [("emission", None), ("global_ambient", None)]
    parts += [(part, i) for i in range(lights) for part in ("ambient", "diffuse", "specular")]
    out = set()
    for part, light in parts:
        if _reached(part, light, nonlinear):
            k = _owner_of_part(part, light, linear)
            out.add(K if k is None else k)
    return tuple(sorted(out))


def applies(problem: _Problem, dtype: Any) -> bool:
    """Whether ``ds.fit``'s separable phase takes the lean solve: float64 (its sums are
    normal equations), closed-form colors (at most :data:`NNLS_MAX_COLORS`, solved
    exactly) and 1 to :data:`MAX_NONLINEAR` nonlinear numbers, bounded ones solved as
    they are."""
    m = sum(p.size for k, p in enumerate(problem.params) if k not in problem.linear)
    return (
        jnp.dtype(dtype) == jnp.float64
        and 0 < len(problem.linear) <= NNLS_MAX_COLORS
        and 0 < m <= MAX_NONLINEAR
        and not problem.log
    )


def shares_channels(problem: _Problem) -> bool:
    """Whether the closed-form colors' bases are the same in every channel: each basis is
    then one image, not one per channel (the weights may still differ by channel, as
    where a saturated channel is left out). A basis's channels come from the fixed
    color that multiplies the free one in each of its parts (a material color's
    light's, a light color's material's), so those must be gray; a view's fixed rest
    may have any color. Needs
    the target less that rest to be all that varies by channel: no nonlinear parameter
    may change the rest."""
    C = problem.views[0].target.shape[-1]
    K = len(problem.linear)
    if K in varying_columns(problem):  # one channel too: the rest then varies with u
        return False
    if C == 1:
        return True
    linear = [problem.params[k] for k in problem.linear]
    names = {p.name for p in linear}
    for v in problem.views:
        scene = v.scene
        partners = {"material.ambient": [scene.light_model.ambient]}
        partners["light_model.ambient"] = [scene.material.ambient]
        for i, light in enumerate(scene.lights):
            for key in ("ambient", "diffuse", "specular"):
                partners.setdefault(f"material.{key}", []).append(getattr(light, key))
                partners[f"lights[{i}].{key}"] = [getattr(scene.material, key)]
        for name in names:
            for color in partners.get(name, []):
                rgb = np.asarray(color)[:C]
                if np.any(rgb != rgb[0]):
                    return False
    return True


def _columns(u: jax.Array, problem: _Problem, shared: bool = False) -> list[jax.Array]:
    """The bases (``(N, C)`` each, or ``(N,)`` where ``shared``) and the target less the
    fixed rest ``(N, C)``, the views' pixels one after the other."""
    nonlinear = [p for k, p in enumerate(problem.params) if k not in problem.linear]
    theta_n = _natural(nonlinear, u, problem.log)
    K = len(problem.linear)
    per_view = []
    for (B, b), v in zip(_bases(theta_n, problem), problem.views, strict=True):
        B = [x[:, 0] if shared else x for x in B]
        per_view.append([*B, v.target - b])
    return [jnp.concatenate([cols[j] for cols in per_view]) for j in range(K + 1)]


def _roots(problem: _Problem) -> jax.Array:
    """The square roots of the residuals' weights, ``(N, C)``, the views' one after the
    other."""
    return jnp.concatenate(
        [jnp.broadcast_to(jnp.asarray(v.sqrt_w), v.target.shape) for v in problem.views]
    )


class Constants(eqx.Module):
    """What a solve computes once: the weights, the columns no nonlinear parameter changes,
    and the sums of their pairwise products (per channel)."""

    w: jax.Array
    fixed: list[jax.Array]  # the columns that do not vary, in order
    sums: jax.Array  # (pairs of them, C)
    kept: jax.Array  # true (the weights are >= 0): ``_xla.materialized``'s flag
    shared: bool = eqx.field(static=True)
    # Where ``shared``: the weights and the target less the fixed rest as ``(C, N)``, the
    # layout in which a product over the pixels reads them without a transpose per step.
    transposed: tuple[jax.Array, jax.Array] | None = None


def _pixel_sum(x: jax.Array) -> jax.Array:
    """``x`` summed over its pixels (the axis before the channels): as a product with a
    vector of ones, which XLA's CPU backend vectorizes (its column reductions run one
    dependent addition per element: 55 us for ``(5720, 3)`` float64 against 7 us)."""
    ones = jnp.ones(x.shape[-2], x.dtype)
    return jnp.einsum("n,...nc->...c", ones, x)


def _ordered(vary: Sequence[int], varying: Sequence[Any], fixed: Sequence[Any], count: int):
    """Columns ``0 .. count - 1`` from the varying ones (``varying[i]`` is column
    ``vary[i]``; a prefix of them will do) and the fixed ones (the others, in order)."""
    moving = dict(zip(vary, varying, strict=False))
    still = iter(fixed)
    return [moving[j] if j in moving else next(still) for j in range(count)]


def _pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i, n)]


def _per_channel(x: jax.Array) -> jax.Array:
    """A column shared by the channels, ``(N,)``, as ``(N, 1)`` to broadcast over them."""
    return x if x.ndim == 2 else x[:, None]


def constants(problem: _Problem, u0: jax.Array, shared: bool) -> Constants:
    K = len(problem.linear)
    C = problem.views[0].target.shape[-1]
    vary = varying_columns(problem)
    cols = _columns(u0, problem, shared)
    w = _roots(problem) ** 2
    fixed = [cols[j] for j in range(K + 1) if j not in vary]
    pairs = _pairs(len(fixed))
    transposed = None
    if shared:  # the fixed bases (N,) then the target less the rest (N, C)
        w_t, z_t = transposed = (w.T, cols[K].T)
        n = len(fixed) - 1
        # Every pair's sums from one product (each sum of its own took a kernel or more):
        # row i * C + c the column i weighted in channel c, against the bases and the
        # target's channels.
        rows = jnp.concatenate([*(x[None, :] * w_t for x in fixed[:n]), z_t * w_t])
        M = rows @ jnp.concatenate([*(x[:, None] for x in fixed[:n]), fixed[n]], axis=1)
        ch = np.arange(C)
        at = lambda j: np.full(C, j) if j < n else n + ch  # noqa: E731
        sums = M[np.array([i * C + ch for i, _ in pairs]), np.array([at(j) for _, j in pairs])]
    else:
        full = [_per_channel(x) for x in fixed]
        sums = [_pixel_sum(w * full[i] * full[j]) for i, j in pairs]
        sums = jnp.stack(sums) if sums else jnp.zeros((0, C), u0.dtype)
    # ``materialized``'s flag: true (weights are squares), read from one weight, which
    # costs no pass over them.
    kept = w[0, 0] >= 0
    return Constants(w, fixed, sums, kept, shared, transposed)


def reduced(u: jax.Array, args: tuple[_Problem, Constants]) -> tuple[jax.Array, tuple]:
    """The reduced objective at ``u`` (the nonlinear parameters, solved space), with its
    gradient, Gauss-Newton's matrix and the closed-form colors there (color k's
    channels, in order): the sums from one product per step (the varying columns and
    their tangents, weighted, against every column and the tangents), the sum of
    squares and the gradient from the residuals (where the channels share their bases,
    a second product: the columns and the residuals against the weighted residuals)."""
    problem, const = args
    K = len(problem.linear)
    C = problem.views[0].target.shape[-1]
    vary = list(varying_columns(problem))
    fixed_at = [j for j in range(K + 1) if j not in vary]
    m, v = u.shape[0], len(vary)
    eye = jnp.eye(m, dtype=u.dtype)

    def moving(x: jax.Array) -> list[jax.Array]:
        cols = _columns(x, problem, const.shared)
        return [cols[j] for j in vary]

    if m == 1:  # one tangent: no batch to trace (a first fit's trace in about 0.8x the time)
        V, dV = jax.jvp(moving, (u,), (eye[0],))
        dV = [x[None] for x in dV]
    else:
        V, dV = jax.vmap(lambda e: jax.jvp(moving, (u,), (e,)), out_axes=(None, 0))(eye)
    # Into memory once: XLA would light the scene again in each product that reads them.
    V, dV = materialized((V, dV), const.kept)
    # V[i] (N[, C]) and dV[i] (m, N[, C]) for the i-th varying column.
    cols = _ordered(vary, V, const.fixed, K + 1)
    # Symbols: x_j (the columns), then d_aj (their derivatives in u_a).
    x_at = list(range(K + 1))
    d_at = {(a, j): K + 1 + a * v + i for a in range(m) for i, j in enumerate(vary)}
    S = K + 1 + m * v
    rows = [cols[j] for j in vary]
    rows += [dV[i][a] for a in range(m) for i in range(v)]
    row_at = [x_at[j] for j in vary] + [d_at[a, j] for a in range(m) for j in vary]
    col_list = [*cols, *(dV[i][a] for a in range(m) for i in range(v))]
    col_at = [*x_at, *(d_at[a, j] for a in range(m) for j in vary)]
    w = const.w
    if const.shared:
        # Rows and columns (N,) but the target's, weights (N, C): the rows weighted per
        # channel against the columns and the target's channels, as one product
        # (one kernel, where a product per block and its transposes took several).
        # XLA's CPU products take their operands as (M, N) @ (N, P) without copies.
        w_t, z_t = const.transposed
        r = len(rows)
        shared_at = [at for at in col_at if at != K]
        Q = jnp.stack([q for q, at in zip(col_list, col_at, strict=True) if at != K], axis=1)
        Rw = (jnp.stack(rows)[:, None, :] * w_t[None]).reshape(r * C, -1)
        M = (Rw @ jnp.concatenate([Q, cols[K]], axis=1)).reshape(r, C, -1)
        prod = jnp.swapaxes(M[:, :, : Q.shape[1]], 1, 2)  # (r, q, C)
        prod_z = jnp.diagonal(M[:, :, Q.shape[1] :], axis1=1, axis2=2)  # (r, C)
        blocks = [(prod, np.array(shared_at)), (prod_z[:, None, :], np.array([K]))]
    else:
        R = jnp.stack(rows) * w  # (r, N, C)
        blocks = [(jnp.einsum("rnc,qnc->rqc", R, jnp.stack(col_list)), np.array(col_at))]
    # Gamma (S, S, C) from the products and the constant sums by one gather of static
    # indices (each entry from where it was computed: the varying columns' and the
    # tangents' rows against every column, the fixed columns' pairs): one kernel, where
    # writing each block in place took one per write.
    ra = np.array(row_at)
    where = np.full((S, S), -1)
    flat, at = [], 0
    for block, ca in blocks:
        n = block.shape[0] * block.shape[1]
        here = at + np.arange(n).reshape(block.shape[:2])
        where[ra[:, None], ca[None, :]] = here
        where[ca[None, :], ra[:, None]] = here
        flat.append(block.reshape(n, C))
        at += n
    for i, j in _pairs(len(fixed_at)):  # in the order of const.sums
        where[fixed_at[i], fixed_at[j]] = where[fixed_at[j], fixed_at[i]] = at
        at += 1
    assert np.all(where >= 0), "a pair of Gamma that nothing computes"
    gamma = jnp.concatenate([*flat, const.sums])[where]
    G = [[gamma[k, l] for l in range(K)] for k in range(K)]
    theta, G = colors_from_sums(G, [gamma[k, K] for k in range(K)], gamma[K, K])
    c = jnp.stack([*theta, -jnp.ones_like(theta[0])])  # (K + 1, C)
    # e0 = (c, 0) and e1_a (the varying columns' c in their tangents' places,
    # d_at[a, vary], which are consecutive), written by concatenation.
    zeros = lambda n: jnp.zeros((n, C), u.dtype)
    e0 = jnp.concatenate([c, zeros(S - K - 1)])
    c_vary = jnp.stack([c[j] for j in vary])
    e1 = jnp.stack(
        [jnp.concatenate([zeros(K + 1 + a * v), c_vary, zeros((m - a - 1) * v)]) for a in range(m)]
    )  # (m, S, C)
    g0 = jnp.einsum("stc,tc->sc", gamma, e0)  # Gamma e0
    g1 = jnp.einsum("stc,atc->asc", gamma, e1)  # Gamma e1_a
    # The sum of squares and the gradient from the residuals themselves: the sums above
    # cancel to rounding where the residuals are small, and a sum of squares that
    # rounding makes go up rejects good steps near the end.
    rho = sum(_per_channel(cols[j]) * c[j] for j in range(K + 1))  # (N, C)
    drho = jnp.stack(
        [sum(_per_channel(dV[i][a]) * c[j] for i, j in enumerate(vary)) for a in range(m)]
    )
    if const.shared:
        # The shared columns and the residuals' channels against the weighted residuals,
        # as one product: the bases' rows give B^T W rho, the tangents' the gradient
        # (drho_a = sum_i dV_ia c_i), the residuals' diagonal the sum of squares.
        at_q = {at: i for i, at in enumerate(shared_at)}
        # The residuals again, (C, N), as the product reads them: a few multiply-adds
        # per pixel, where a transpose of rho is a copy of its own.
        rho_t = sum(cols[j][None, :] * c[j][:, None] for j in range(K)) - z_t
        # (C, q + C), read by columns: a transpose of the product would become a
        # product of transposed operands, which XLA's CPU backend runs unvectorized.
        M2 = (w_t * rho_t) @ jnp.concatenate([Q, rho], axis=1)
        f = jnp.trace(M2[:, Q.shape[1] :])
        grad = 2 * jnp.stack([sum(M2[:, at_q[d_at[a, j]]] @ c[j] for j in vary) for a in range(m)])
        b_rho = jnp.stack([M2[:, at_q[k]] for k in range(K)])  # (K, C)
    else:
        w_rho = w * rho
        wr = w_rho.reshape(-1)
        f = wr @ rho.reshape(-1)
        grad = 2 * (drho.reshape(m, -1) @ wr)
        b_rho = _pixel_sum(jnp.stack(cols[:K]) * w_rho)
    # q[k] (m, C): the change of the colors' normal equations with u, the colors held;
    # the colors' own change is -G_SS^-1 q on their support (0 off it).
    q = []
    for k in range(K):
        qk = g1[:, k]
        if k in vary:
            qk = qk + jnp.stack([g0[d_at[a, k]] for a in range(m)])
        q.append(qk)
    on = [t > 0 for t in theta]
    Gs = on_support(G, on)
    rhs = [jnp.where(on[k], q[k], 0.0) for k in range(K)]  # (m, C) each
    sol = jnp.stack(_spd_solve(Gs, rhs))  # (K, m, C)
    # The gradient is J^T W rho: B^T W rho is 0 where the colors solve their normal
    # equations exactly, but those come from the sums and are off by their rounding,
    # which would stall the solve short of the precision the residuals allow.
    grad = grad - 2 * jnp.einsum("kac,kc->a", sol, jnp.where(jnp.stack(on), b_rho, 0.0))
    # Gauss-Newton: J_a = drho_a - B sol_a (the reduced residuals' Jacobian), and
    # J^T W J from the same sums (B^T W drho_b is g1's color rows).
    Gk = jnp.stack([jnp.stack(row) for row in G])  # (K, K, C)
    cross = jnp.einsum("kac,bkc->ab", sol, g1[:, :K])
    H = jnp.einsum("asc,bsc->ab", e1, g1) - cross - cross.T
    H = 2 * (H + jnp.einsum("kac,klc,lbc->ab", sol, Gk, sol))
    # The unclamped image less the target, for the closed form's check; the varying
    # bases and the tangents of the residuals, for the Jacobian at the result
    # (:func:`tangents_at`). (Carried from step to step as they are: a state carrying the
    # varying columns and their tangents instead, these made from them at the result,
    # ran the bench_fit solve in 1.17x the time.)
    varying = tuple(cols[j] for j in vary if j < K)
    return f, (grad, 0.5 * (H + H.T), jnp.concatenate(theta), rho, varying, drho)


class _State(eqx.Module):
    y: jax.Array
    f: jax.Array
    g: jax.Array
    H: jax.Array
    lam: jax.Array
    nu: jax.Array
    step: jax.Array
    count: jax.Array
    terminate: jax.Array
    result: optx.RESULTS
    aux: Any


class ReducedGaussNewton(Damped, optx.AbstractMinimiser):
    """Damped Gauss-Newton for a function that returns its own gradient and Gauss-Newton
    matrix (``fn`` gives ``(f, (g, H, ...))``), with lower bounds
    (``options={"lower": ...}``), Marquardt's damping ``(H + lambda diag H) s = -g``,
    the gain ratio against the quadratic model and Nielsen's damping update, as
    :class:`~diffshade._solver.BoundedLevenbergMarquardt` does on residuals. Stops when
    an accepted step, or the next proposal, changes ``y`` by less than
    ``atol + rtol * |y|``."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    initial_damping: float = 1e-3

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del args, tags, f_struct
        lower = _lower_option(options, y, y)
        y = jnp.maximum(y, lower)
        return _State(f=jnp.zeros((), y.dtype), **self._fresh(y, aux_struct))

    def step(self, fn, y, args, options, state, tags):
        del y, tags
        lower = _lower_option(options, state.y, state.y)
        s = state.step
        y_t = state.y + s
        f_t, aux_t = fn(y_t, args)
        g_t, H_t = aux_t[0], aux_t[1]
        finite = jnp.isfinite(f_t) & jnp.all(jnp.isfinite(g_t)) & jnp.all(jnp.isfinite(H_t))
        predicted = -(state.g @ s + 0.5 * s @ (state.H @ s))
        first = state.count < 0
        accept, lam, nu = gain(state.f, f_t, predicted, finite, first, state.lam, state.nu)
        keep = lambda new, old: jnp.where(accept, new, old)
        y_n, f_n, g_n, H_n = (
            keep(y_t, state.y),
            keep(f_t, state.f),
            keep(g_t, state.g),
            keep(H_t, state.H),
        )
        aux = jax.tree.map(keep, aux_t, state.aux)
        nxt = damped_step(y_n, H_n, g_n, lam, lower, written_out=True)
        terminate = stops(accept, first, finite, self._small(y_t, s), self._small(y_n, nxt), lam)
        new = _State(
            y=y_n,
            f=f_n,
            g=g_n,
            H=H_n,
            lam=lam.astype(state.lam.dtype),
            nu=nu,
            step=nxt,
            count=state.count + 1,
            terminate=terminate,
            result=optx.RESULTS.where(
                first & ~finite, optx.RESULTS.nonfinite, optx.RESULTS.successful
            ),
            aux=aux,
        )
        return y_n, new, aux


def _clamps_the_sum(problem: _Problem) -> bool:
    """Whether every view's image is its terms' sum clamped to [0, 1] pixel by pixel
    (fragments of an analytic shape, GL_SINGLE_COLOR, the clamp on): not footprints
    (a pixel averages clamped samples) nor meshes (clamped vertex colors interpolated)."""
    return all(
        type(v.frags) is Fragments
        and v.scene.clamp
        and v.scene.light_model.color_control == "single_color"
        for v in problem.views
    )


def lean_solve(
    problem: _Problem, u0: jax.Array, rtol: float, atol: float, max_steps: int, shared: bool
):
    """The separable solve by :class:`ReducedGaussNewton` (see :func:`applies`): natural values,
    the optimistix result, the steps, whether the closed form holds there and the
    (clamped) residuals' sum of squares, as ``_engine.separable_solve`` gives them; and
    what gives the Jacobian there (:func:`tangents_at`): the clamped residuals, the
    colors' bases and the tangents of the residuals in the nonlinear parameters."""
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]
    parts = split(problem.params, u0)
    un0 = jnp.concatenate([parts[k] for k in nonlinear])
    lower = _lower([problem.params[k] for k in nonlinear], problem.log, u0.dtype)
    const = constants(problem, un0, shared)
    sol = optx.minimise(
        reduced,
        ReducedGaussNewton(rtol=rtol, atol=atol),
        un0,
        (problem, const),
        {"lower": lower},
        has_aux=True,
        max_steps=max_steps + 1,  # the first step evaluates the start
        throw=False,
    )
    un = sol.value
    _, _, theta_l, rho, varying, drho = sol.aux
    theta = _assemble(problem, un, theta_l)
    sqrt_w = _roots(problem)
    linear_res = (sqrt_w * rho).reshape(-1)  # as ``_separable`` gives them
    if _clamps_the_sum(problem):
        # The image is the clamped sum of the terms, pixel by pixel: its residuals
        # follow from the unclamped ones without lighting the scene again.
        target = jnp.concatenate([jnp.asarray(v.target) for v in problem.views])
        clamped = (sqrt_w * (jnp.clip(target + rho, 0.0, 1.0) - target)).reshape(-1)
    else:
        clamped = _residuals(theta, problem)
    valid, rss = closed_form_holds(theta, theta_l, clamped, linear_res)
    steps = jnp.maximum(sol.stats["num_steps"] - 1, 0)
    bases = _ordered(varying_columns(problem), varying, const.fixed, len(problem.linear))
    return theta, sol.result, steps, valid, rss, (clamped, bases, drho)


def tangents_at(problem: _Problem, clamped: jax.Array, bases: Sequence[jax.Array], drho: jax.Array):
    """The residuals and their tangents at a lean solve's result, as
    ``_problem.tangents`` gives them there, from what the solve computed: a color's
    column is its basis image (weighted), a nonlinear number's the tangent of the
    residuals with the colors held (``J_a = drho_a``, the colors being parameters of
    their own here). Valid where the closed form holds (the clamp inactive on the pixels
    used), as at a result that ``ds.fit`` keeps from its separable phase."""
    C = problem.views[0].target.shape[-1]
    sqrt_w = _roots(problem)
    directions, columns = [], []
    colors = iter(bases)
    numbers = iter(drho)
    for k, p in enumerate(problem.params):
        if k in problem.linear:  # one basis for the C channels of the color (size C)
            directions.append(sqrt_w * _per_channel(next(colors)))
            columns += [(len(directions) - 1, c) for c in range(C)]
        else:
            for _ in range(p.size):
                directions.append(sqrt_w * next(numbers))
                columns.append((len(directions) - 1, -1))
    T = jnp.stack([d.reshape(-1) for d in directions], axis=1)
    return Tangents(clamped, T, tuple(columns), C)
