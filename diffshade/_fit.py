"""Inverse shading: recover material and light parameters from images with optimistix.

``fit(views, free, solver)`` solves for the free parameters shared by all views (each a
scene with its target image, e.g. one material under lights at several distances),
then reports each parameter's value and standard error, the solver's status, and which
parameters the images cannot determine.

How a fit runs:

1. The geometry stage runs once per view; residuals are over the covered pixels only,
   per channel, optionally weighted. While the clamp is on, a pixel whose target sits
   at the clamp (1.0 in float, 255 in 8-bit) carries no information about how far past
   1 the model is, so that channel of that pixel is left out by default.
2. Bounded parameters (colors, attenuation, shininess, spot exponent: >= 0) are solved
   as they are by the default :class:`BoundedLevenbergMarquardt`, which can end them
   exactly on 0; other optimistix solvers solve them as ``log`` (see ``_params``). The
   Jacobian is exact, in forward mode.
3. Separable least squares (variable projection), the default where it applies: the
   unclamped image is linear in the colors (material and light colors, one channel
   each), so for given nonlinear parameters (shininess, attenuation, spot exponent,
   light position) the colors are solved in closed form, one small nonnegative
   least-squares problem per channel, and the solver only sees the nonlinear
   parameters. It does not apply when a material color and a light color of the same
   term are both free (only their product appears). The phases around it (a
   shininess-scan restart, the plain finish where the clamp is active on the pixels
   used) are ``_engine.drive``'s, shared with ``fit_batch``.
4. Standard errors come from the Jacobian at the optimum and the noise level (the
   residual RMS, or the ``noise`` given). Identifiability comes from the singular
   values of the Jacobian with columns scaled to the parameters' sizes: a direction is
   undetermined when it is numerically singular, or when the noise leaves it
   uncertain by more than ``tolerance`` (relative). The noise level used there is at
   least the target's quantization (1/255 steps for 8-bit images, float precision
   otherwise), so a noise-free fit still reports parameters that only trade off.

5. The verdict (``_verdict``): whether the model explains the images (``misfit``), and
   which parameters ended on their bounds (``at_bound``).

Solver failures never escape as NaN values or exceptions: solves run with
``throw=False`` and the status is reported (``_status.RESULTS``: optimistix's, and
``no_information``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ._engine import SHININESS_SCAN, drive, shininess_index
from ._geometry import Fragments, MeshFragments
from ._params import (
    Param,
    bilinear_pairs,
    initial,
    inject,
    lower_bound,
    resolve,
    split,
    to_natural,
    to_unconstrained,
)
from ._render import fragments as compute_fragments
from ._render import shade_samples
from ._scene import Scene, cast
from ._solver import BoundedLevenbergMarquardt
from ._status import codes as status_code
from ._status import names as _status_names
from ._status import status_name
from ._verdict import sentence as verdict_sentence
from ._verdict import verdict

STATUS_NAMES = tuple(_status_names())


class View(NamedTuple):
    """One image to fit: the scene that made it (holding this view's fixed values) and
    the target image ``(H, W, C)``; ``weight`` (``(H, W)`` or ``(H, W, C)``) scales each
    pixel's residual."""

    scene: Scene
    image: Any
    weight: Any = None


@dataclasses.dataclass
class FitResult:
    """What a fit found, how sure it is, and what the images cannot determine.

    ``params`` and ``stderr`` map parameter names to values (lists for colors and
    positions); an undetermined parameter's standard error is ``inf``.
    ``correlation`` is over ``components`` (one name per fitted number).
    ``undetermined`` lists groups of parameter names that the images do not separate;
    ``at_bound`` the parameters that end on their bound (0: a term the images lack),
    whose standard errors are then null. ``misfit`` says whether the model fails to
    explain the images (see ``_verdict``; None where no pixel carries information),
    with the figures in ``fit_quality``; the standard errors mean something only where
    it is False. ``report`` says all this in sentences.
    """

    scene: Scene
    scenes: list[Scene]
    params: dict[str, Any]
    stderr: dict[str, Any]
    components: list[str]
    values: np.ndarray
    errors: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    status: str
    converged: bool
    steps: int
    rms: float
    residuals: int
    noise: float
    noise_source: str
    rank: int
    condition_number: float
    singular_values: np.ndarray
    undetermined: list[list[str]]
    at_bound: list[str]
    misfit: bool | None
    fit_quality: dict
    report: list[str]
    method: str
    seconds: float
    compile_seconds: float

    def to_json(self) -> dict:
        """The ``diffshade fit --json`` object (an undetermined standard error is null)."""
        plain = json_value
        return {
            "params": {k: plain(v) for k, v in self.params.items()},
            "stderr": {k: plain(v) for k, v in self.stderr.items()},
            "status": self.status,
            "converged": self.converged,
            "steps": self.steps,
            "rms": self.rms,
            "seconds": self.seconds,
            "compile_seconds": self.compile_seconds,
            "undetermined": self.undetermined,
            "at_bound": self.at_bound,
            "misfit": self.misfit,
            "fit_quality": dict(self.fit_quality),
            "stderr_trustworthy": self.misfit is False,
            "method": self.method,
            "noise": self.noise,
            "rank": self.rank,
            "condition_number": self.condition_number
            if math.isfinite(self.condition_number)
            else None,
            "report": self.report,
        }

    def summary(self) -> str:
        """A readable table: value and standard error per parameter, then the status."""
        lines = [f"{'parameter':34s} {'value':>26s} {'std. error':>26s}"]
        for name in self.params:
            lines.append(
                f"{name:34s} {_fmt(self.params[name]):>26s} {_fmt(self.stderr[name]):>26s}"
            )
        lines.append(
            f"status {self.status} after {self.steps} steps ({self.method}); residual RMS "
            f"{self.rms:.3g} over {self.residuals} samples; noise {self.noise:.3g} "
            f"({self.noise_source}); {1e3 * self.seconds:.2f} ms (compile "
            f"{self.compile_seconds:.2f} s)"
        )
        lines += [f"note: {r}" for r in self.report]
        return "\n".join(lines)


def _fmt(v: Any) -> str:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    text = ", ".join("undetermined" if not np.isfinite(x) else f"{x:.6g}" for x in a)
    return text if a.size == 1 else f"[{text}]"


# ------------------------------------------------------------------------- problem


def json_value(v: Any) -> Any:
    """A parameter's value or standard error for JSON: a number or a list of numbers, with
    None (null) for what is not finite, such as an undetermined standard error."""
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return float(a) if np.isfinite(a) else None
    return [float(x) if np.isfinite(x) else None for x in a]


def by_name(params: Sequence[Param], flat: Any) -> dict[str, Any]:
    """Flat parameter values (or standard errors) by name: a float for a scalar, a list
    for a color or a position."""
    return {
        q.name: float(v[0]) if q.size == 1 else np.asarray(v).tolist()
        for q, v in zip(params, split(params, flat), strict=True)
    }


class _View(eqx.Module):
    scene: Scene
    frags: Fragments | MeshFragments
    target: jax.Array
    sqrt_w: jax.Array


class _Problem(eqx.Module):
    views: tuple[_View, ...]
    params: tuple[Param, ...] = eqx.field(static=True)
    linear: tuple[int, ...] = eqx.field(static=True)  # indices of closed-form colors
    # Bounded parameters solved as log (solvers without bounds) or as they are.
    log: bool = eqx.field(static=True, default=False)


def _model(view: _View, scene: Scene) -> tuple[jax.Array, jax.Array]:
    color, terms = shade_samples(scene, view.frags)
    return color, terms


def _residuals(theta: jax.Array, problem: _Problem) -> jax.Array:
    out = []
    for v in problem.views:
        color, _ = _model(v, inject(v.scene, problem.params, theta))
        out.append((v.sqrt_w * (color - v.target)).reshape(-1))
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
    return _residuals(_natural(problem.params, u, problem.log), problem)


# ------------------------------------------------------------- separable (VP) part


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
        b = jnp.zeros_like(v.target)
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


def nnls_solve(G: list[list[jax.Array]], b: list[jax.Array], tie: Any = 0.0) -> list[jax.Array]:
    """Nonnegative least squares ``min x^T G x - 2 b^T x`` over ``x >= 0`` for K <=
    :data:`NNLS_MAX_COLORS` unknowns (each an array over channels), exactly, by
    enumeration: the minimum is the unconstrained solution on its support, so it is the
    cheapest feasible one among the 2^K supports (each solved with the rows and columns
    outside it replaced by the identity); a larger support must be cheaper by more than
    ``tie`` (rounding) to win over a smaller one. Traceable and vmappable; the derivative is
    that of the chosen support's solve. More unknowns: the unconstrained solution (the
    caller checks its sign)."""
    K = len(b)
    if K > NNLS_MAX_COLORS:
        return _spd_solve(G, b)
    best_cost = best = None
    for mask in sorted(range(1, 2**K), key=lambda m: bin(m).count("1")):
        on = [bool(mask >> k & 1) for k in range(K)]
        Gs = [
            [
                G[i][j] if on[i] and on[j] else (jnp.ones_like(G[i][i]) if i == j else 0.0)
                for j in range(K)
            ]
            for i in range(K)
        ]
        xs = _spd_solve(Gs, [b[k] if on[k] else jnp.zeros_like(b[k]) for k in range(K)])
        xs = [x if on[k] else jnp.zeros_like(x) for k, x in enumerate(xs)]
        feasible = functools.reduce(jnp.logical_and, [x >= 0 for x in xs])
        cost = jnp.where(feasible, -sum(b[k] * xs[k] for k in range(K) if on[k]), jnp.inf)
        if best is None:
            best_cost, best = cost, xs
        else:
            # Supports in order of size: a tie (a color exactly 0 in a larger support)
            # keeps the smaller one.
            better = cost < best_cost - tie
            best = [jnp.where(better, x, y) for x, y in zip(xs, best, strict=True)]
            best_cost = jnp.where(better, cost, best_cost)
    # x = 0 (the empty support) where no support is feasible with a lower cost than 0.
    none = ~(best_cost < -tie)
    return [jnp.where(none, 0.0, x) for x in best]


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
        sums = sums + jnp.sum(jnp.stack([*prods, w * y * y]), axis=1)  # (M, C): one reduction
    gram = {pair: sums[m] for m, pair in enumerate(pairs)}
    # A tiny ridge keeps a color without any visible effect at 0 instead of NaN.
    top = jnp.max(jnp.stack([gram[k, k] for k in range(K)]), axis=0)
    ridge = 1e-14 * top + jnp.finfo(top.dtype).tiny
    G = [
        [gram[min(k, j), max(k, j)] + (ridge if k == j else 0.0) for j in range(K)]
        for k in range(K)
    ]
    # Supports that differ in cost by rounding only tie (the smaller one wins).
    tie = 64 * jnp.finfo(top.dtype).eps * sums[-1]
    theta = nnls_solve(G, [sums[len(pairs) + k] for k in range(K)], tie)  # K arrays over C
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


# --------------------------------------------------------------------------- solves


def _with_stored_jacobian(fn: Any) -> Any:
    """``fn`` whose forward-mode derivative is computed once per linearization, as a
    matrix: optimistix linearizes once per step and then applies the Jacobian several
    times (trust-region checks, materializing the damped system); each application
    is then a matrix product instead of a replay of the whole shading stage. It pays
    for few unknowns (the separable solve's nonlinear ones); with many, the product
    costs more than the replay."""

    @jax.custom_jvp
    def wrapped(y: jax.Array, args: Any) -> jax.Array:
        return fn(y, args)

    @wrapped.defjvp
    def _jvp(primals: tuple, tangents: tuple) -> tuple:
        y, args = primals
        dy, _ = tangents
        r, J = jax.vmap(lambda e: jax.jvp(lambda x: fn(x, args), (y,), (e,)), out_axes=(None, 1))(
            jnp.eye(y.shape[0], dtype=y.dtype)
        )
        return r, J @ dy

    return wrapped


def _run_solver(
    fn: Any,
    solver: Any,
    y0: jax.Array,
    problem: _Problem,
    max_steps: int,
    lower: jax.Array,
    stored: bool = False,
):
    """Solve ``fn`` from ``y0``: bounds (``lower``) go to :class:`BoundedLevenbergMarquardt`
    (others solve bounded parameters as logarithms and get ``-inf`` here)."""
    if isinstance(solver, BoundedLevenbergMarquardt):
        sol = optx.least_squares(
            fn, solver, y0, problem, {"lower": lower}, max_steps=max_steps, throw=False
        )
    elif isinstance(solver, optx.AbstractLeastSquaresSolver):
        fn = _with_stored_jacobian(fn) if stored else fn
        sol = optx.least_squares(fn, solver, y0, problem, max_steps=max_steps, throw=False)
    else:
        fn = _with_stored_jacobian(fn) if stored else fn

        def loss(y: jax.Array, args: _Problem) -> jax.Array:
            r = fn(y, args)
            return 0.5 * jnp.sum(r * r)

        sol = optx.minimise(loss, solver, y0, problem, max_steps=max_steps, throw=False)
    value = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, y0)
    return value, sol.result, sol.stats["num_steps"]


def _is_result(result: Any, name: str) -> jax.Array:
    return result == getattr(optx.RESULTS, name)


def separable_solve(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int):
    """The separable solve: the nonlinear parameters by ``solver``, the colors in closed
    form. Also says whether the closed form holds at the result (colors >= 0 and the
    clamp inactive on the pixels used: it assumes the unclamped, linear image)."""
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]
    parts = split(problem.params, u0)
    un0 = jnp.concatenate([parts[k] for k in nonlinear]) if nonlinear else u0[:0]
    if nonlinear:
        lower = _lower([problem.params[k] for k in nonlinear], problem.log, u0.dtype)
        un, result, steps = _run_solver(
            lambda y, p: _separable(y, p)[0], solver, un0, problem, max_steps, lower, stored=True
        )
    else:
        un, result, steps = un0, optx.RESULTS.successful, jnp.array(0)
    linear_res, theta_l = _separable(un, problem)
    theta = _assemble(problem, un, theta_l)
    clamped = _residuals(theta, problem)
    gap = jnp.max(jnp.abs(clamped - linear_res))
    tol = 100 * jnp.finfo(theta.dtype).eps * (1 + jnp.max(jnp.abs(clamped)))
    valid = (jnp.min(theta_l) >= 0) & (gap <= tol) & jnp.all(jnp.isfinite(theta))
    return theta, result, steps, valid


def plain_solve(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int):
    """The plain solve over all parameters; natural values at the result."""
    lower = _lower(problem.params, problem.log, u0.dtype)
    u, result, steps = _run_solver(_plain_residuals, solver, u0, problem, max_steps, lower)
    return _natural(problem.params, u, problem.log), result, steps


_solve_separable = eqx.filter_jit(separable_solve)


_solve_plain = eqx.filter_jit(plain_solve)


def jacobian(theta: jax.Array, problem: _Problem) -> tuple[jax.Array, jax.Array]:
    """Residuals and their Jacobian in natural parameters, at the optimum."""
    J, r = jax.jacfwd(lambda t: (_residuals(t, problem),) * 2, has_aux=True)(theta)
    return r, J


_jacobian = eqx.filter_jit(jacobian)


def _precision(dtype: Any) -> Any:
    """A float32 solve while float64 is on runs with float64 off: the solvers' own
    scalars (step sizes, trust radii) would otherwise come out float64 and clash."""
    if jnp.dtype(dtype) == jnp.float32 and jax.config.jax_enable_x64:
        return jax.enable_x64(False)
    return contextlib.nullcontext()


def _sum_of_squares(r: jax.Array) -> jax.Array:
    """The residual sum of squares; inf where a residual is not finite."""
    return jnp.sum(jnp.where(jnp.isfinite(r), r * r, jnp.inf))


@eqx.filter_jit
def _rss_jit(theta: jax.Array, problem: _Problem) -> jax.Array:
    return _sum_of_squares(_residuals(theta, problem))


def _rss(theta: jax.Array, problem: _Problem) -> float:
    return float(_rss_jit(theta, problem))


def _shininess_at(problem: _Problem) -> int | None:
    return shininess_index(problem.params)


def _scan_starts(problem: _Problem, u0: jax.Array) -> jax.Array | None:
    """``u0`` once per shininess of :data:`SHININESS_SCAN`, or None if the shininess is not
    free or there are no colors to solve in closed form."""
    at = _shininess_at(problem)
    if at is None or not problem.linear:
        return None
    grid = jnp.asarray(SHININESS_SCAN, u0.dtype)
    grid = jnp.log(grid) if problem.log else grid
    return jnp.tile(u0, (len(SHININESS_SCAN), 1)).at[:, at].set(grid)


def scan_costs(problem: _Problem, starts: jax.Array) -> jax.Array:
    """The residual sum of squares of each start, its colors solved in closed form."""
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]

    def cost(u: jax.Array) -> jax.Array:
        parts = split(problem.params, u)
        un = jnp.concatenate([parts[k] for k in nonlinear])
        return _sum_of_squares(_separable(un, problem)[0])

    return jax.vmap(cost)(starts)


def shininess_scan(
    problem: _Problem, u0: jax.Array, theta: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``u0`` with the shininess of :data:`SHININESS_SCAN` that fits best (colors in closed
    form for each), whether the scan applied and found a finite fit, its sum of squares,
    and that of the closed-form fit at ``theta`` (natural: where a solve ended).
    Traceable; ``u0`` itself where the scan does not apply."""
    starts = _scan_starts(problem, u0)
    if starts is None:
        return u0, jnp.array(False), jnp.array(jnp.inf), jnp.array(jnp.inf)
    u_end = _unconstrained(problem.params, theta, problem.log)
    costs = scan_costs(problem, jnp.concatenate([starts, u_end[None]]))
    found = jnp.any(jnp.isfinite(costs[:-1]))
    best = jnp.argmin(costs[:-1])
    return jnp.where(found, starts[best], u0), found, costs[best], costs[-1]


_shininess_scan = eqx.filter_jit(shininess_scan)


class _Single:
    """The engine's runner for one item (``ds.fit``): each phase one jitted solve."""

    def __init__(self, problem: _Problem, solver: Any, max_steps: int) -> None:
        self.problem, self.solver, self.max_steps = problem, solver, max_steps
        self.params, self.log = problem.params, problem.log
        self.dtype = problem.views[0].target.dtype

    def _u(self, u: np.ndarray) -> jax.Array:
        return jnp.asarray(u[0], self.dtype)

    def separable(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        theta, result, steps, valid = _solve_separable(
            self.problem, self._u(u), self.solver, self.max_steps
        )
        return _rows(theta, status_code(result), steps, valid)

    def plain(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        theta, result, steps = _solve_plain(self.problem, self._u(u), self.solver, self.max_steps)
        return _rows(theta, status_code(result), steps)

    def scan(self, rows: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple:
        out = _shininess_scan(self.problem, self._u(u), jnp.asarray(theta[0], self.dtype))
        return _rows(*out)

    def rss(self, rows: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return np.array([_rss(jnp.asarray(theta[0], self.dtype), self.problem)])


def _rows(*arrays: Any) -> tuple:
    """Results of one solve as rows of a batch of one."""
    return tuple(np.asarray(a)[None] for a in arrays)


def _solve(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int, separable: bool):
    """The engine's phases (``_engine.drive``) for one item."""
    out = drive(_Single(problem, solver, max_steps), np.asarray(u0, np.float64)[None], separable)
    theta = jnp.asarray(out["theta"][0], problem.views[0].target.dtype)
    return theta, int(out["code"][0]), int(out["steps"][0]), bool(out["fell_back"][0])


# --------------------------------------------------------------------------- public


def default_solver(dtype: Any = None) -> BoundedLevenbergMarquardt:
    """Levenberg-Marquardt with lower bounds (:class:`BoundedLevenbergMarquardt`: colors,
    attenuation, shininess and spot exponent can end exactly on 0), and tolerances that
    the precision can reach (1e-10 relative in float64, 1e-6 in float32)."""
    if dtype is not None and jnp.dtype(dtype) == jnp.float32:
        return BoundedLevenbergMarquardt(rtol=1e-6, atol=1e-8)
    return BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-12)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values (IEC 61966-2-1) to linear ones."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _as_views(views: Any) -> list[View]:
    if isinstance(views, View):
        return [views]
    if isinstance(views, tuple) and len(views) in (2, 3) and isinstance(views[0], Scene):
        return [View(*views)]
    out = []
    for k, v in enumerate(views):
        if isinstance(v, View):
            out.append(v)
        elif isinstance(v, tuple | list) and len(v) in (2, 3) and isinstance(v[0], Scene):
            out.append(View(*v))
        else:
            raise ValueError(f"views[{k}]: expected (scene, image) or View, got {type(v).__name__}")
    if not out:
        raise ValueError("views: at least one (scene, image) pair is needed")
    return out


def closed_form_colors(params: Sequence[Param], separable: bool | str) -> tuple[int, ...]:
    """The indices of the free colors that the separable solve finds in closed form (none:
    the plain solve). ``separable``: ``"auto"`` (where it applies), True (raise where it
    does not) or False."""
    pairs = bilinear_pairs(params)
    colors = tuple(k for k, p in enumerate(params) if p.kind == "color")
    if separable is True and (pairs or not colors):
        raise ValueError(
            "separable=True: needs free colors, and no material color free together with a "
            f"light color of the same term (got {pairs})"
        )
    return colors if separable and not pairs else ()


def _prepare(
    k: int, view: View, dtype: Any, exclude_saturated: bool, srgb: bool, batch: bool = False
) -> tuple[Scene, Any, np.ndarray, np.ndarray, float]:
    """A view's scene (cast to ``dtype``), its compacted fragments, and the targets and
    weights over the covered pixels, ``(n, c)`` each (``(B, n, c)`` with ``batch``: the
    image, and the weight if given, then have a leading batch axis); and the targets'
    quantization (see :func:`_quantum`)."""
    scene = cast(view.scene, dtype)
    c = scene.shape[2]
    h, w = scene.viewport.height, scene.viewport.width
    image = np.asarray(view.image)
    lead = image.shape[:1] if batch else ()
    is_8bit = image.dtype == np.uint8
    if image.ndim == len(lead) + 2:
        image = image[..., None]
    if image.ndim != len(lead) + 3 or image.shape[len(lead) : -1] != (h, w) or image.shape[-1] < c:
        raise ValueError(
            f"views[{k}].image: expected shape {(*lead, h, w, c)} to match the scene's viewport "
            f"and channels, got {image.shape}"
        )
    image = image[..., :c].astype(np.float64)
    if is_8bit:
        image = image / 255.0
    # A batch's quantization from its first item (the items share a format).
    quantum = _quantum(image[0] if batch else image, is_8bit, view.image)
    if srgb:
        image = srgb_to_linear(image)
    frags = compute_fragments(scene).compact()
    pix = np.asarray(frags.pixels)
    target = image.reshape(*lead, -1, c)[..., pix, :]
    weight = np.ones_like(target)
    if view.weight is not None:
        wt = np.asarray(view.weight, dtype=np.float64)
        wt = wt[..., None] if wt.ndim == len(lead) + 2 else wt
        if (
            wt.shape[: len(lead) + 2] != (*lead, h, w)
            or not np.all(np.isfinite(wt))
            or np.any(wt < 0)
        ):
            raise ValueError(
                f"views[{k}].weight: expected finite weights >= 0 of shape ({h}, {w}) or "
                f"({h}, {w}, {c})"
            )
        weight = weight * np.broadcast_to(wt, (*lead, h, w, c)).reshape(*lead, -1, c)[..., pix, :]
    bad = ~np.isfinite(target)
    weight[bad] = 0.0  # a NaN in the target is a pixel to ignore, never a NaN result
    target = np.where(bad, 0.0, target)
    if exclude_saturated and scene.clamp:
        weight[target >= 1.0 - 1e-7] = 0.0
    return scene, frags, target, weight, quantum


def _prepare_view(
    k: int, view: View, dtype: Any, exclude_saturated: bool, srgb: bool
) -> tuple[_View, float]:
    scene, frags, target, weight, quantum = _prepare(k, view, dtype, exclude_saturated, srgb)
    return (
        _View(
            scene=scene,
            frags=frags,
            target=jnp.asarray(target, dtype),
            sqrt_w=jnp.asarray(np.sqrt(weight), dtype),
        ),
        quantum,
    )


def _quantum(image: np.ndarray, is_8bit: bool, original: Any) -> float:
    """The target's quantization noise (standard deviation of a uniform rounding error)."""
    if is_8bit or (
        np.all(np.isfinite(image))
        and np.allclose(image * 255, np.round(image * 255), atol=1e-6)
        and image.size > 16
    ):
        return 1 / 255 / math.sqrt(12)
    eps = (
        np.finfo(np.asarray(original).dtype).eps
        if np.issubdtype(np.asarray(original).dtype, np.floating)
        else np.finfo(np.float32).eps
    )
    finite = np.abs(image[np.isfinite(image)])
    return float(eps) * max(1.0, float(finite.max()) if finite.size else 1.0) / math.sqrt(12)


def fit(
    views: Any,
    free: Any,
    solver: Any = None,
    *,
    noise: float | None = None,
    separable: bool | str = "auto",
    exclude_saturated: bool = True,
    srgb: bool = False,
    max_steps: int = 256,
    tolerance: float = 0.1,
    dtype: Any = None,
    coarse_to_fine: int = 0,
) -> FitResult:
    """Fit the ``free`` parameters to one or more views.

    - ``views``: ``(scene, image)``, a :class:`View`, or a sequence of them. Each view's
      scene holds its own fixed values; a free parameter is one unknown shared by all
      views, starting from the first view's value.
    - ``free``: parameter names (``"material.diffuse,material.shininess"`` or a list),
      or a function returning leaves of the scene, as for ``eqx.tree_at``
      (``lambda s: (s.material.diffuse, s.material.shininess)``).
    - ``solver``: any optimistix least-squares solver or minimiser (default
      :func:`default_solver`, Levenberg-Marquardt); e.g. ``optx.GaussNewton``,
      ``optx.Dogleg``, ``optx.BFGS``, ``optx.OptaxMinimiser(optax.adam(1e-2), ...)``.
    - ``noise``: the images' noise standard deviation, if known; otherwise estimated
      from the residuals (and never below the images' quantization).
    - ``separable``: ``"auto"`` (closed-form colors where that applies), ``True``
      (require it) or ``False`` (the plain solve over all parameters).
    - ``exclude_saturated``: leave out channels of pixels whose target is at the clamp
      (while the scene clamps): they do not say how far past 1 the model is.
    - ``srgb``: decode sRGB-encoded 8-bit targets (photographs) to linear values first;
      renders from OpenGL and diffshade are not sRGB-encoded.
    - ``tolerance``: a direction of parameter space is undetermined when its relative
      standard error exceeds this.
    - ``dtype``: the precision of the solve (default: JAX's default float).
    - ``coarse_to_fine``: fit first on images this many times halved (a pyramid of box
      filters, scikit-image's ``downscale_local_mean``, rendered at the matching
      viewport), each level starting from the one below; the full-resolution fit
      starts from there. A cheap way to widen the basin of convergence.
    """
    views = _as_views(views)
    if coarse_to_fine:
        return _coarse_to_fine(
            views,
            free,
            solver,
            coarse_to_fine,
            noise=noise,
            separable=separable,
            exclude_saturated=exclude_saturated,
            srgb=srgb,
            max_steps=max_steps,
            tolerance=tolerance,
            dtype=dtype,
        )
    dtype = jnp.result_type(float) if dtype is None else dtype
    first = views[0].scene
    params = resolve(first, free)
    for k, v in enumerate(views[1:], 1):
        if v.scene.channels != first.channels:
            raise ValueError(f"views[{k}].scene.channels differs from views[0]'s")
        resolve(v.scene, [p.name for p in params])  # the names must exist in every view
    solver = default_solver(dtype) if solver is None else solver
    if not isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        raise ValueError(
            f"solver must be an optimistix least-squares solver or minimiser, got {solver!r}"
        )
    colors = closed_form_colors(params, separable)
    use_separable = bool(colors)
    prepared = [_prepare_view(k, v, dtype, exclude_saturated, srgb) for k, v in enumerate(views)]
    problem = _Problem(
        views=tuple(p[0] for p in prepared),
        params=params,
        linear=colors,
        log=not isinstance(solver, BoundedLevenbergMarquardt),
    )
    quantum = max(p[1] for p in prepared)
    u0 = jnp.asarray(
        _unconstrained(params, jnp.asarray(initial(first, params), dtype), problem.log), dtype
    )
    with _precision(dtype), _CompileClock() as clock:
        t0 = time.perf_counter()
        theta, result, steps, fell_back = _solve(problem, u0, solver, max_steps, use_separable)
        seconds = time.perf_counter() - t0
    compile_seconds = clock.seconds
    with _precision(dtype):
        if compile_seconds > 0:
            # First call of this problem structure: the compile events overlap (nested
            # tracing), so elapsed minus compile time says nothing; time a warm run.
            t0 = time.perf_counter()
            theta, result, steps, fell_back = _solve(problem, u0, solver, max_steps, use_separable)
            seconds = time.perf_counter() - t0
        r, J = _jacobian(theta, problem)
    return _report(
        problem,
        views,
        params,
        theta,
        result,
        int(steps),
        np.asarray(r),
        np.asarray(J),
        bool(fell_back),
        use_separable,
        noise,
        quantum,
        rounding_floor([v.image for v in views], quantum, dtype, _rtol(solver)),
        tolerance,
        seconds,
        compile_seconds,
    )


class _CompileClock:
    """Adds up the time JAX spends tracing, lowering and compiling while it is open
    (from JAX's monitoring events): a fit's compile time. Nested events overlap, so the
    sum can exceed the wall time; a first call's solve time is timed on a warm run."""

    _listening = False
    _open: list[_CompileClock] = []

    def __init__(self) -> None:
        self.seconds = 0.0

    @classmethod
    def _event(cls, name: str, duration: float, **_: Any) -> None:
        if name.startswith("/jax/core/compile/"):
            for clock in cls._open:
                clock.seconds += duration

    def __enter__(self) -> _CompileClock:
        if not _CompileClock._listening:
            jax.monitoring.register_event_duration_secs_listener(_CompileClock._event)
            _CompileClock._listening = True
        _CompileClock._open.append(self)
        return self

    def __exit__(self, *exc: Any) -> None:
        _CompileClock._open.remove(self)


def _coarse_to_fine(views: list[View], free: Any, solver: Any, levels: int, **kw: Any):
    from skimage.transform import downscale_local_mean  # noqa: PLC0415

    first = views[0].scene
    params = resolve(first, free)
    w, h = first.viewport.width, first.viewport.height
    levels = min(int(levels), int(math.log2(max(1, min(w, h) // 8))))  # keep >= 8 pixels
    current = views
    seconds = compile_seconds = 0.0
    steps = 0
    for level in range(levels, -1, -1):
        f = 2**level
        if level:
            level_views = []
            for v in current:
                sc = v.scene
                vp = type(sc.viewport)(sc.viewport.width // f, sc.viewport.height // f)
                image = np.asarray(v.image, dtype=np.float64)
                image = image[..., None] if image.ndim == 2 else image
                image = image[: vp.height * f, : vp.width * f]
                small = downscale_local_mean(image, (f, f, 1))
                weight = (
                    None
                    if v.weight is None
                    else downscale_local_mean(
                        np.asarray(v.weight, np.float64)[: vp.height * f, : vp.width * f],
                        (f, f) + (1,) * (np.ndim(v.weight) - 2),
                    )
                )
                level_views.append(View(eqx.tree_at(lambda t: t.viewport, sc, vp), small, weight))
        else:
            level_views = current
        # A coarse level only needs to bring the start closer: a few steps suffice.
        level_kw = dict(kw, max_steps=min(kw["max_steps"], 16)) if level else kw
        result = fit(level_views, [p.name for p in params], solver, **level_kw)
        seconds += result.seconds
        compile_seconds += result.compile_seconds
        steps += result.steps
        current = [
            View(
                inject(v.scene, params, jnp.asarray(result.values, v.scene.dtype)),
                v.image,
                v.weight,
            )
            for v in current
        ]
    result.seconds, result.compile_seconds, result.steps = seconds, compile_seconds, steps
    result.method = f"coarse-to-fine ({levels} coarser levels), then {result.method}"
    return result


# --------------------------------------------------------------------- uncertainty


def uncertainty(
    params: Sequence[Param],
    s: np.ndarray,
    Vt: np.ndarray,
    scale: np.ndarray,
    sigma: float,
    sigma_id: float,
    tolerance: float,
    target_eps: float,
) -> dict:
    """Standard errors, correlations and undetermined groups from the singular values
    ``s`` and right singular vectors ``Vt`` of the Jacobian with columns scaled by
    ``scale`` (the parameters' sizes). A direction is undetermined when it is
    numerically singular, or when ``sigma_id / s > tolerance`` (its relative standard
    error exceeds the tolerance at the identification noise level); its parameters get
    an infinite standard error."""
    p = len(s)
    smax = float(s[0]) if p else 0.0
    eps = np.finfo(np.float64).eps
    singular = s <= smax * max(1e3 * eps, 10 * target_eps) if smax > 0 else np.ones(p, bool)
    uncertain = sigma_id / np.maximum(s, 1e-300) > tolerance
    bad = singular | uncertain
    inv = np.zeros(p)
    inv[~bad] = 1 / s[~bad] ** 2
    with np.errstate(over="ignore", invalid="ignore"):  # a fit that ran off to huge values
        cov = ((Vt.T * inv) @ Vt) * np.outer(scale, scale) * sigma**2
    cov[~np.isfinite(cov)] = np.inf
    err = np.sqrt(np.maximum(np.diag(cov), 0))
    owners = [q.name for q in params for _ in q.components]
    groups: list[set[str]] = []
    for k in np.flatnonzero(bad):
        v = np.abs(Vt[k])
        picked = np.flatnonzero(v >= 0.2 * v.max())
        err[picked] = np.inf
        members = {owners[j] for j in picked}
        for g in [g for g in groups if g & members]:
            members |= g
            groups.remove(g)
        groups.append(members)
    order = {q.name: i for i, q in enumerate(params)}
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    with np.errstate(over="ignore", invalid="ignore"):  # inf / inf where undetermined
        corr = cov / np.outer(d, d)
    corr[~np.isfinite(corr)] = 0.0
    np.fill_diagonal(corr, 1.0)
    return {
        "errors": err,
        "covariance": cov,
        "correlation": corr,
        "undetermined": [sorted(g, key=order.__getitem__) for g in groups],
        "rank": int(np.sum(~singular)),
        "condition_number": float(smax / s[-1]) if p and s[-1] > 0 else float("inf"),
    }


def _residual_images(problem: _Problem, r: np.ndarray) -> list[np.ndarray]:
    """The weighted residuals as images ``(H, W, C)`` per view, NaN where unused."""
    out, k = [], 0
    for v in problem.views:
        n, c = np.shape(v.target)
        rv = r[k : k + n * c].reshape(n, c).copy()
        k += n * c
        rv[np.asarray(v.sqrt_w) <= 0] = np.nan
        h, w = v.scene.viewport.height, v.scene.viewport.width
        image = np.full((h * w, c), np.nan)
        image[np.asarray(v.frags.pixels)] = rv
        out.append(image.reshape(h, w, c))
    return out


RENDER_ROUNDING = 256


def rounding_floor(images: Sequence[Any], quantum: float, dtype: Any, rtol: float = 0.0) -> float:
    """The residuals' floor: the targets' quantization, or the rounding of a render in
    the targets' and the solve's precision (:data:`RENDER_ROUNDING` units in the last
    place, uniform), or what the solver's relative tolerance ``rtol`` leaves of the
    image, whichever is largest. Residuals below it say nothing about the model."""
    eps = float(np.finfo(dtype).eps)
    top = 1.0
    for image in images:
        a = np.asarray(image)
        if np.issubdtype(a.dtype, np.floating):
            eps = max(eps, float(np.finfo(a.dtype).eps))
            finite = np.abs(a[np.isfinite(a)])
            top = max(top, float(finite.max()) if finite.size else 1.0)
    return max(quantum, RENDER_ROUNDING * eps * top / math.sqrt(12), rtol * top)


def _rtol(solver: Any) -> float:
    rtol = getattr(solver, "rtol", 0.0)
    return float(rtol) if isinstance(rtol, int | float) else 0.0


def at_bound(params: Sequence[Param], theta: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Which fitted numbers sit exactly on their lower bound (0), and the names of the
    parameters all of whose numbers do."""
    lower = np.array([lower_bound(q) for q in params for _ in range(q.size)])
    on = theta <= lower
    names = [q.name for q, part in zip(params, split(params, on), strict=True) if np.all(part)]
    return on, names


def _report(
    problem: _Problem,
    views: list[View],
    params: tuple[Param, ...],
    theta: jax.Array,
    result: Any,
    steps: int,
    r: np.ndarray,
    J: np.ndarray,
    fell_back: bool,
    separable: bool,
    noise: float | None,
    quantum: float,
    floor: float,
    tolerance: float,
    seconds: float,
    compile_seconds: float,
    scenes: bool = True,
) -> FitResult:
    """The result of one item's fit. ``r`` and ``J``: residuals and Jacobian (natural
    parameters) at ``theta``; ``scenes``: also build the fitted scenes (a batch item
    goes without: its ``scene`` is the first view's template, ``scenes`` empty)."""
    theta = np.asarray(theta, dtype=np.float64)
    used = np.concatenate([np.asarray(v.sqrt_w).reshape(-1) > 0 for v in problem.views])
    images = _residual_images(problem, r)
    r, J = r[used], J[used]
    n, p = J.shape
    status = status_name(result)
    finite = bool(np.all(np.isfinite(theta)) and np.all(np.isfinite(J)) and np.all(np.isfinite(r)))
    if not finite:  # never hand back NaN: report the start instead
        theta = np.asarray(initial(views[0].scene, params), dtype=np.float64)
        J = np.nan_to_num(J)
        r = np.nan_to_num(r)
        status = "nonfinite" if status == "successful" else status
    if n == 0:
        status = "no_information"
        theta = np.asarray(initial(views[0].scene, params), dtype=np.float64)
    rss = float(r @ r)
    rms = math.sqrt(rss / n) if n else float("nan")
    # Numbers on their bound are fixed there: the rest is fitted (and uncertain) given them.
    bound, bound_names = at_bound(params, theta)
    if n == 0:
        bound, bound_names = np.zeros(p, bool), []
    inner = ~bound
    dof = max(n - int(np.sum(inner)), 1)
    if noise is not None:
        sigma, source = float(noise), "given"
    else:
        sigma, source = math.sqrt(rss / dof) if n else 0.0, "residuals"
    sigma_id = max(sigma, quantum)  # for identifiability: never below the quantization
    scale = np.maximum(np.abs(theta), 1e-3)
    Js = (J * scale)[:, inner]
    inner_params = _sub_params(params, inner)
    if n == 0 or not np.any(Js):
        s = np.zeros(Js.shape[1])
        Vt = np.eye(Js.shape[1])
    else:
        # The singular values and vectors of Js from those of its p x p QR factor.
        _, s, Vt = np.linalg.svd(np.linalg.qr(Js, mode="r"), full_matrices=False)
    target_eps = float(np.finfo(np.asarray(problem.views[0].target).dtype).eps)
    u = uncertainty(inner_params, s, Vt, scale[inner], sigma, sigma_id, tolerance, target_eps)
    err = np.full(p, np.inf)
    err[inner] = u["errors"]
    cov = np.zeros((p, p))
    cov[np.ix_(inner, inner)] = u["covariance"]
    corr = np.eye(p)
    corr[np.ix_(inner, inner)] = u["correlation"]
    undetermined = [[n_.split("#", 1)[0] for n_ in g] for g in u["undetermined"]]
    undetermined = [list(dict.fromkeys(g)) for g in undetermined]
    rank, cond = u["rank"], u["condition_number"]
    misfit, quality = verdict(rss, n, n - rank, sigma if noise is not None else None, floor, images)
    comp_names = [c for q in params for c in q.components]
    report = []
    if n == 0:
        report.append(
            "no pixel carries information: every covered pixel is saturated, "
            "masked or not finite in the targets; the values are the start"
        )
    if misfit:
        report.append(verdict_sentence(quality, noise is not None))
    report += [f"{name} is 0 at its bound: {_absent(name)}" for name in bound_names]
    report += [_explain(g, len(views), bound_names) for g in undetermined]
    if fell_back:
        report.append(
            "the closed-form colors did not hold here (the clamp is active on pixels used), "
            "so the plain solve over all parameters finished"
        )
    fitted = [
        inject(cast(v.scene, jnp.asarray(theta).dtype), params, jnp.asarray(theta))
        for v in (views if scenes else [])
    ]
    values, errors = by_name(params, theta), by_name(params, err)
    method = "separable" if separable and not fell_back else "plain"
    if separable and fell_back:
        method = "separable, then plain"
    return FitResult(
        scene=fitted[0] if fitted else views[0].scene,
        scenes=fitted,
        params=values,
        stderr=errors,
        components=comp_names,
        values=theta,
        errors=err,
        covariance=cov,
        correlation=corr,
        status=status,
        converged=status == "successful",
        steps=steps,
        rms=rms,
        residuals=n,
        noise=sigma,
        noise_source=source,
        rank=rank,
        condition_number=cond,
        singular_values=s,
        undetermined=undetermined,
        at_bound=bound_names,
        misfit=misfit,
        fit_quality=quality,
        report=report,
        method=method,
        seconds=seconds,
        compile_seconds=compile_seconds,
    )


def _sub_params(params: Sequence[Param], keep: np.ndarray) -> list[Param]:
    """One parameter per kept number (named ``name#k`` where a color keeps some of its
    channels), for :func:`uncertainty` over the numbers not on a bound."""
    out, k = [], 0
    for q in params:
        part = keep[k : k + q.size]
        k += q.size
        if np.all(part):
            out.append(q)
        elif np.any(part):
            out += [Param(f"{q.name}#{j}", 1, q.kind) for j in np.flatnonzero(part)]
    return out


def _absent(name: str) -> str:
    key = name.rsplit(".", 1)[1]
    if key in ("ambient", "diffuse", "specular", "emission"):
        return f"these images show no {key} term"
    if key.endswith("_attenuation"):
        return "the light's intensity shows no such fall-off with distance"
    if key == "spot_exponent":
        return "the spotlight is uniform inside its cone"
    if key == "shininess":
        return "the highlight is uniform where lit (0^0 = 1)"
    return "its smallest allowed value fits best"


def _explain(group: list[str], n_views: int, bound: Sequence[str] = ()) -> str:
    """A plain sentence about one undetermined group of parameters."""
    if group == ["material.shininess"] and "material.specular" in bound:
        return "material.shininess: undetermined, it has no effect while material.specular is 0"
    att = [g for g in group if g.endswith("_attenuation")]
    colors = [
        g for g in group if g.rsplit(".", 1)[1] in ("ambient", "diffuse", "specular", "emission")
    ]
    if len(group) == 1:
        return (
            f"{group[0]}: not determined by these images (it has no visible effect, or too "
            "little for the noise level)"
        )
    if att and len(att) == len(group):
        light = att[0].split(".")[0]
        where = (
            "a single light distance determines"
            if n_views == 1
            else ("these light distances determine")
        )
        return (
            f"{light} attenuation: {where} only a combination of "
            f"{', '.join(g.split('.')[1] for g in att)}; hold one fixed (usually "
            "constant_attenuation = 1) or add views with the light at other distances"
        )
    if att and colors:
        return (
            f"{', '.join(group)}: the light's color and the overall scale of its attenuation "
            "coefficients trade off (only their ratio is seen); hold one of them fixed"
        )
    if len(colors) == len(group) == 2:
        return f"{group[0]} and {group[1]}: only their product is determined by these images"
    return f"{', '.join(group)}: these images do not separate them (they trade off)"


SOLVERS = ("lm", "gn", "dogleg", "bfgs", "lbfgs", "cg", "adam")


def make_solver(name: str, *, learning_rate: float = 1e-2) -> Any:
    """An optimistix solver by short name: ``lm`` (the default), ``gn``, ``dogleg``,
    ``bfgs``, ``lbfgs``, ``cg`` (nonlinear conjugate gradients) or ``adam`` (optax's
    Adam inside ``optx.OptaxMinimiser``; give it a step cap: it may never reach tight
    tolerances)."""
    if name == "lm":
        return default_solver()
    if name == "gn":
        return optx.GaussNewton(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())
    if name == "dogleg":
        return optx.Dogleg(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())
    if name == "bfgs":
        return optx.BFGS(rtol=1e-10, atol=1e-12)
    if name == "lbfgs":
        return optx.LBFGS(rtol=1e-10, atol=1e-12)
    if name == "cg":
        return optx.NonlinearCG(rtol=1e-10, atol=1e-12)
    if name == "adam":
        try:
            import optax  # noqa: PLC0415
        except ImportError:
            raise ValueError("solver 'adam' needs optax (pip install optax)") from None
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=1e-10, atol=1e-12)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; got {name!r}")
