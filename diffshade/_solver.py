"""The default least-squares solver: Levenberg-Marquardt with lower bounds, lean steps.

:class:`BoundedLevenbergMarquardt` is an optimistix least-squares solver (pass it to
``optx.least_squares``; bounds go in ``options={"lower": ...}``, a pytree like ``y``
with ``-inf`` where a parameter is unbounded; ``options={"budget": n}``, a traced
integer, stops it after ``n`` steps with ``max_steps_reached``, as ``max_steps`` would
but without a program per value; ``options={"materialize": True}`` computes each step's
residuals and Jacobian into memory once, for XLA's CPU fusion not to recompute them in
each of their consumers: it pays for one or two unknowns). Each step:

1. forms the Jacobian ``J`` of the residuals once (forward mode, one column per
   unknown), then only what the step needs from it: ``H = J^T J`` and ``g = J^T r``
   (small, dense: the fit's unknowns are a handful);
2. fixes the unknowns that sit on their bound with the gradient pointing out of the
   feasible set (``y_i = lower_i`` and ``g_i > 0``), and those without any effect on
   the residuals (a zero column of ``J``, such as the shininess of a zero specular);
3. solves Marquardt's damped system ``(H + lambda diag(H)) s = -g`` over the other
   unknowns (a Cholesky factorization of a p x p matrix, with column scaling through
   ``diag(H)``), and projects ``y + s`` onto the bounds;
4. accepts the step when the residuals' sum of squares falls by a fraction of what
   the linear model predicts for the projected step (gain ratio), and updates the
   damping as Nielsen (1999) does: down after a good step, doubling up after each
   rejected one.

A parameter whose best value is its bound therefore ends *exactly* on it, in a few
steps, with a nonzero derivative there: a logarithm would put the bound at minus
infinity. It stops when the last accepted step changed ``y`` and every residual by
less than ``atol + rtol * |.|`` (optimistix's Cauchy test), or when the next step
would be that small.

``init`` does not linearize: optimistix's first step evaluates the start (a step of
zero, always taken), so the compiled solve holds the residuals and their Jacobian once,
inside its loop, not a second time before it. optimistix's ``num_steps`` counts that
evaluation (diffshade's fits report one fewer: the steps that moved ``y`` or tried to).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.flatten_util import ravel_pytree

from ._xla import materialized


class _State(eqx.Module):
    y: jax.Array  # flat, last accepted
    r: jax.Array  # residuals there (flat)
    H: jax.Array  # J^T J there
    g: jax.Array  # J^T r there
    lam: jax.Array
    nu: jax.Array
    step: jax.Array  # the next step's proposal (flat, projected)
    count: jax.Array  # steps taken after the start's evaluation; -1 before it
    terminate: jax.Array
    result: optx.RESULTS
    aux: Any


def _linearize(fn: Callable, y: jax.Array, unravel: Callable, args: Any, flag: Any = None):
    """Residuals (flat), J^T J, J^T r and aux at flat ``y``: one primal pass and one
    tangent per unknown (``jacfwd``), reduced at once."""

    def flat(y_flat: jax.Array):
        out, aux = fn(unravel(y_flat), args)
        r, _ = ravel_pytree(out)
        return r, (r, aux)

    J, (r, aux) = jax.jacfwd(flat, has_aux=True)(y)
    if flag is not None:
        J, r = materialized((J, r), flag)
    # Checked elementwise: checking only the small H and g lets XLA fuse the Jacobian
    # into its products (the plain step's program compiles in 0.32 s instead of 0.37 s)
    # but ran the 1000-item batch's solve 6% slower (bench_batch, alternating runs).
    ok_J, ok_r = jnp.isfinite(J), jnp.isfinite(r)
    finite = jnp.all(ok_J) & jnp.all(ok_r)
    J = jnp.where(ok_J, J, 0.0)
    H, g = J.T @ J, J.T @ jnp.where(ok_r, r, 0.0)
    return r, H, g, aux, finite


class Damped(eqx.Module):
    """What the damped solvers (:class:`BoundedLevenbergMarquardt`, and
    ``_lean.ReducedGaussNewton``) share beyond their steps: the size test of a step
    against ``atol + rtol * |y|``, and a state that says when to stop and why. Listed
    before the optimistix base class, so that these methods are the ones used."""

    def _small(self, y, s):
        return self.norm(s / (self.atol + self.rtol * jnp.abs(y))) < 1

    def _fresh(self, y, aux_struct) -> dict:
        """The state's fields before the start's evaluation, but for the cost (the
        residuals, or the function's value): the first step evaluates the start, a
        zero step that is always taken."""
        p = y.shape[0]
        return dict(
            y=y,
            H=jnp.zeros((p, p), y.dtype),
            g=jnp.zeros(p, y.dtype),
            lam=jnp.asarray(self.initial_damping, y.dtype),
            nu=jnp.asarray(2.0, y.dtype),
            step=jnp.zeros_like(y),
            count=jnp.array(-1),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            aux=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), aux_struct),
        )

    def terminate(self, fn, y, args, options, state, tags):
        del fn, y, args, options, tags
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        del fn, args, options, state, tags, result
        return y, aux, {}


class BoundedLevenbergMarquardt(Damped, optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt with lower bounds and Marquardt scaling (see the module
    docstring). ``rtol`` and ``atol`` as for optimistix's solvers; bounds through
    ``options={"lower": ...}``."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    initial_damping: float = 1e-3

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        # No linearization here: the first step evaluates the start (a zero step that is
        # always taken), so the compiled solve holds one copy of the residuals and their
        # Jacobian, inside the loop, instead of a second one before it.
        del args, tags
        y_flat, unravel = ravel_pytree(y)
        lower = _lower(options, y, y_flat)
        y_flat = jnp.maximum(y_flat, lower)
        n = sum(math.prod(x.shape) for x in jax.tree.leaves(f_struct))
        return _State(r=jnp.zeros(n, y_flat.dtype), **self._fresh(y_flat, aux_struct))

    def step(self, fn, y, args, options, state, tags):
        del tags
        _, unravel = ravel_pytree(y)
        lower = _lower(options, y, state.y)
        s = state.step
        y_t = state.y + s
        # With ``materialize`` the residuals and their Jacobian are computed once per step
        # into memory (``_xla.materialized``; the step count is never below -1): the
        # separable solve, whose one or two tangents each consumer would otherwise
        # recompute (a 128x128 solve in 3.5-3.8 ms instead of 4.0-4.5). The plain solve's
        # seven tangents are better left to fuse (5.6-7.2 ms against 8.1-8.6).
        flag = state.count >= -1 if (options or {}).get("materialize") else None
        r_t, H_t, g_t, aux_t, finite = _linearize(fn, y_t, unravel, args, flag)
        cost = 0.5 * jnp.sum(state.r**2)
        cost_t = 0.5 * jnp.sum(r_t**2)
        predicted = -(state.g @ s + 0.5 * s @ (state.H @ s))
        first = state.count < 0
        accept, lam, nu = gain(cost, cost_t, predicted, finite, first, state.lam, state.nu)
        keep = lambda new, old: jnp.where(accept, new, old)
        y_n, r_n, H_n, g_n = (
            keep(y_t, state.y),
            keep(r_t, state.r),
            keep(H_t, state.H),
            keep(g_t, state.g),
        )
        aux = jax.tree.map(keep, aux_t, state.aux)
        nxt = damped_step(y_n, H_n, g_n, lam, lower)
        f_scale = self.atol + self.rtol * jnp.abs(state.r)
        cauchy = self._small(y_t, s) & (self.norm(jnp.abs(r_t - state.r) / f_scale) < 1)
        terminate = stops(accept, first, finite, cauchy, self._small(y_n, nxt), lam)
        count = state.count + 1
        budget = (options or {}).get("budget")
        spent = jnp.array(False) if budget is None else ~terminate & (count >= budget)
        new = _State(
            y=y_n,
            r=r_n,
            H=H_n,
            g=g_n,
            lam=lam.astype(state.lam.dtype),
            nu=nu,
            step=nxt,
            count=count,
            terminate=terminate | spent,
            result=optx.RESULTS.where(
                first & ~finite,
                optx.RESULTS.nonfinite,
                optx.RESULTS.where(
                    spent, optx.RESULTS.nonlinear_max_steps_reached, optx.RESULTS.successful
                ),
            ),
            aux=aux,
        )
        return unravel(y_n), new, aux


def damped_step(y, H, g, lam, lower, written_out: bool = False):
    """Marquardt's damped step from ``y`` for the quadratic model ``g``, ``H``, projected
    onto the lower bounds: the unknowns without effect (a zero diagonal of ``H``) or on
    their bound with the gradient pointing outwards stay; the others solve
    ``(H + lam diag(H)) s = -g``; with ``written_out`` (a few unknowns, never under
    ``vmap``) by ``_separable._spd_solve`` instead of LAPACK's Cholesky and two triangular
    solves: a few fused kernels for the lean solve's step (its program in 0.96x the time),
    where vmapped over ``fit_batch``'s items the batched LAPACK calls are faster (the
    batch solved in 1.2x the time written out)."""
    d = jnp.diag(H)
    scale = jnp.max(d)
    inert = d <= 1e-12 * scale + jnp.finfo(d.dtype).tiny
    pinned = (y <= lower) & (g > 0)
    free = ~(inert | pinned)
    both = free[:, None] & free[None, :]
    A = jnp.where(both, H + lam * jnp.diag(d), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    rhs = jnp.where(free, -g, 0.0)
    # A is symmetric positive definite on the free block (H is positive semidefinite,
    # lam diag(H) > 0 there), the identity elsewhere.
    n = A.shape[0]
    if written_out:
        from ._separable import _spd_solve  # noqa: PLC0415

        s = jnp.stack(_spd_solve([[A[i, j] for j in range(n)] for i in range(n)], list(rhs)))
    else:
        L = jnp.linalg.cholesky(A)
        s = jax.scipy.linalg.cho_solve((L, True), rhs)
    s = jnp.where(free & jnp.all(jnp.isfinite(s)), s, 0.0)
    return jnp.maximum(y + s, lower) - y


def gain(cost, cost_t, predicted, finite, first, lam, nu):
    """Whether a step is taken (always after evaluating the start; else where the cost
    fell by a fraction of what the model predicts: the gain ratio), and Nielsen's update
    of the damping ``lam`` and its factor ``nu`` (none after evaluating the start)."""
    rho = (cost - cost_t) / jnp.where(predicted > 0, predicted, 1.0)
    accept = first | (finite & (predicted > 0) & (cost_t <= cost) & (rho > 1e-4))
    new = jnp.where(accept, lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), lam * nu)
    new = jnp.where(first, lam, new)
    return accept, new, jnp.where(accept, 2.0, 2 * nu).astype(nu.dtype)


def stops(accept, first, finite, small_step, small_next, lam):
    """Stop after an accepted step that changed little (``small_step``), or when the next
    one would move nothing; a step that keeps being rejected with a negligible size (a
    minimum the model cannot improve on) also ends the solve. After the start's
    evaluation: stop where it is not finite, or where the first proposal is already
    negligible."""
    terminate = (accept & (small_step | small_next)) | (~accept & small_next & (lam > 1e8))
    return jnp.where(first, ~finite | small_next, terminate)


def _lower(options: dict | None, y: Any, y_flat: jax.Array) -> jax.Array:
    lower = (options or {}).get("lower")
    if lower is None:
        return jnp.full_like(y_flat, -jnp.inf)
    flat, _ = ravel_pytree(jax.tree.map(lambda a, b: jnp.broadcast_to(a, jnp.shape(b)), lower, y))
    return flat.astype(y_flat.dtype)
