"""The phases of a fit, written once: ``ds.fit`` runs them for one item, ``ds.fit_batch``
for many (vmapped, sharded, compacted between phases).

1. **Separable solve** where free colors can be solved in closed form (nonnegative
   least squares for the colors, the bounded solver for the rest).
2. **Shininess-scan restart** where the shininess is free: the closed-form fit at each
   shininess of a coarse grid; where the best of them fits better than where the solve
   ended (or the solve ended where the closed form does not hold, and the scan points
   elsewhere), the separable solve runs again from there, and the better valid result
   is kept.
3. **Plain finish** where the closed form does not hold (the clamp is active on pixels
   used): the solve over all parameters from the separable result; where that does
   not succeed, also from the start, keeping the better.

A *runner* does the solving for a set of rows (items, or item-start pairs); the phases
decide, on the host, which rows go on to the next phase.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._export import exportable
from ._lean import applies as lean_applies
from ._lean import lean_solve, shares_channels, tangents_at
from ._params import BOUNDARY_OFFSET, Param, lower_bound, split
from ._problem import (
    _lower,
    _natural,
    _plain_residuals,
    _Problem,
    _residuals,
    _sum_of_squares,
    _unconstrained,
)
from ._report import Summary, _summarize, summarize
from ._separable import _assemble, _separable, closed_form_holds
from ._solver import BoundedLevenbergMarquardt
from ._status import RESULTS, names
from ._status import codes as status_code

SUCCESSFUL = int(np.asarray(RESULTS.successful._value))
MAX_STEPS = names().index("nonlinear_max_steps_reached")
SHININESS_SCAN = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0, 10000.0, 30000.0)


class Runner(Protocol):
    """Solves for rows of a batch (``rows``: indices; starts ``(len(rows), p)`` in the
    solved space). Returns NumPy arrays, one entry per row."""

    params: tuple[Param, ...]
    log: bool
    scans: bool  # whether colors can be solved in closed form for the shininess scan

    def separable(self, rows: np.ndarray, u: np.ndarray) -> tuple: ...  # theta, code, steps, valid

    def plain(self, rows: np.ndarray, u: np.ndarray) -> tuple: ...  # theta, code, steps

    def scan(self, rows: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple: ...

    def rss(self, rows: np.ndarray, theta: np.ndarray) -> np.ndarray: ...

    def floor_rss(self, rows: np.ndarray) -> np.ndarray: ...  # residuals used x floor^2


def to_solved(params: Sequence[Param], theta: np.ndarray, log: bool) -> np.ndarray:
    """Natural values ``(B, p)`` in the solved space (logarithms of bounded parameters
    where ``log``)."""
    theta = np.array(theta, dtype=np.float64)
    if not log:
        return theta
    lo = 0
    for q in params:
        if lower_bound(q) == 0.0:
            theta[:, lo : lo + q.size] = np.log(
                np.maximum(theta[:, lo : lo + q.size], BOUNDARY_OFFSET)
            )
        lo += q.size
    return theta


def shininess_index(params: Sequence[Param]) -> int | None:
    """Where the shininess sits in the parameter vector (None: not free)."""
    k = 0
    for q in params:
        if q.name == "material.shininess":
            return k
        k += q.size
    return None


def restart_helps(
    params: Sequence[Param],
    log: bool,
    u: np.ndarray,
    theta: np.ndarray,
    valid: np.ndarray,
    scan: np.ndarray,
    end: np.ndarray,
) -> np.ndarray:
    """Per row: whether a separable solve that ended at ``theta`` (natural) is worth
    restarting from ``u``, the best start of the shininess scan (``scan`` its
    closed-form sum of squares, ``end`` that of ``theta``). Where the solve ended valid:
    when the scan fits better (a start far from the truth can end where a zero specular
    leaves the shininess without effect, or on a branch without highlight). Where it
    ended invalid (the clamp broke the closed form): unless the scan's shininess lies
    within one step of :data:`SHININESS_SCAN` of where the solve ended, where a restart
    runs into the same clamp (a smooth-shaded mesh whose highlight vertices saturate,
    as in the demo)."""
    at = shininess_index(params)
    step = float(np.max(np.diff(np.log(SHININESS_SCAN))))
    s = theta[:, at]
    start = u[:, at] if log else np.log(np.maximum(u[:, at], 1e-300))
    with np.errstate(divide="ignore", invalid="ignore"):
        near = (s > 0) & (np.abs(start - np.log(np.maximum(s, 1e-300))) <= step)
    return np.where(valid, scan < end * (1 - 1e-6), ~near)


def _scan_restart(runner: Runner, solve: Any, u0: np.ndarray, out: tuple) -> None:
    """The shininess-scan restart, after a separable or a plain ``solve`` alike (``solve``
    returns theta, code, steps and validity for rows): for the rows above the floor where
    :func:`restart_helps`, solve again from the scan's start and keep the new result where
    it fits better (or only it is valid). Updates ``out`` (theta, code, steps, valid) in
    place."""
    theta, code, steps, valid = out
    if shininess_index(runner.params) is None or not runner.scans:
        return
    # Only where the fit leaves residuals above the data's floor (twice its RMS) can a
    # restart find a better fit: a fit at the floor explains the images to their
    # rounding, and the scan would cost more than the solve.
    rows = np.arange(len(u0))
    rss = runner.rss(rows, theta)
    open_ = rows[~(rss <= 4.0 * runner.floor_rss(rows))]
    if not open_.size:
        return
    restart, found, scan, end = runner.scan(open_, u0[open_], theta[open_])
    helps = restart_helps(runner.params, runner.log, restart, theta[open_], valid[open_], scan, end)
    todo = open_[found & helps]
    if not todo.size:
        return
    th2, c2, st2, v2 = solve(todo, restart[np.searchsorted(open_, todo)])
    steps[todo] += st2
    # Keep the restart where it fits better (its residuals as clamped, valid or not: an
    # invalid one is then finished by the plain solve), or where only it is valid.
    lower = runner.rss(todo, th2) < rss[todo]
    better = lower | (v2 & ~valid[todo])
    keep = todo[better]
    theta[keep], code[keep], valid[keep] = th2[better], c2[better], v2[better]


def drive(runner: Runner, u0: np.ndarray, separable: bool) -> dict[str, np.ndarray]:
    """Run the phases for every row of ``u0`` (starts in the solved space). Returns
    ``theta`` (natural), ``code`` (status codes), ``steps`` and ``fell_back`` per row."""
    B = len(u0)
    rows = np.arange(B)
    params, log = runner.params, runner.log
    fell_back = np.zeros(B, bool)
    if not separable:
        # A bounded shininess can end on 0 from a start far above the truth (the specular
        # then a constant term): the scan restart rescues plain solves too.
        def plain(rows: np.ndarray, u: np.ndarray) -> tuple:
            th, c, st = (np.array(a) for a in runner.plain(rows, u))
            return th, c, st, np.all(np.isfinite(th), axis=1)

        out = plain(rows, u0)
        _scan_restart(runner, plain, u0, out)
        theta, code, steps, _ = out
        return {"theta": theta, "code": code, "steps": steps, "fell_back": fell_back}
    out = tuple(np.array(a) for a in runner.separable(rows, u0))
    _scan_restart(runner, runner.separable, u0, out)
    theta, code, steps, valid = out
    bad = np.flatnonzero(~valid)
    if bad.size:
        fell_back[bad] = True
        start = to_solved(params, theta[bad], log)
        start = np.where(np.isfinite(start), start, u0[bad])
        th, c, st = runner.plain(bad, start)
        steps[bad] += st
        theta[bad], code[bad] = th, c
        again = bad[c != SUCCESSFUL]
        if again.size:
            th2, c2, st2 = runner.plain(again, u0[again])
            steps[again] += st2
            better = (runner.rss(again, th2) < runner.rss(again, theta[again])) | (c2 == SUCCESSFUL)
            keep = again[better]
            theta[keep], code[keep] = th2[better], c2[better]
    return {"theta": theta, "code": code, "steps": steps, "fell_back": fell_back}


# ------------------------------------------------------------------ the solves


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
    budget: jax.Array | None = None,
    aux: Any = None,
    materialize: bool = False,
):
    """Solve ``fn`` from ``y0``: bounds (``lower``) go to :class:`BoundedLevenbergMarquardt`
    (others solve bounded parameters as logarithms and get ``-inf`` here), and so does
    ``budget`` (a traced step limit below ``max_steps``; others take ``max_steps`` only).
    With ``aux`` (``fn``'s form that also returns an aux), the bounded solver also returns
    the residuals and the aux at its result (others: None); ``materialize`` goes to it
    as its option of that name."""
    # The bounded solver's first step evaluates the start (see its ``init``): not counted.
    uncounted, at_result = 0, None
    if isinstance(solver, BoundedLevenbergMarquardt):
        uncounted = 1
        options = {"lower": lower, **({} if budget is None else {"budget": budget})}
        options["materialize"] = materialize
        sol = optx.least_squares(
            fn if aux is None else aux,
            solver,
            y0,
            problem,
            options,
            has_aux=aux is not None,
            max_steps=max_steps + 1,
            throw=False,
        )
        # Its iterates are finite (a step that is not is never taken; a start that is not
        # ends the solve there), so the residuals in its state and the aux are those of
        # the value returned.
        at_result = None if aux is None else (sol.state.r, sol.aux)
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
    steps = jnp.maximum(sol.stats["num_steps"] - uncounted, 0)
    return (value, sol.result, steps) + (() if aux is None else (at_result,))


def separable_solve(
    problem: _Problem,
    u0: jax.Array,
    solver: Any,
    max_steps: int,
    budget: Any = None,
    materialize: bool = False,
):
    """The separable solve: the nonlinear parameters by ``solver``, the colors in closed
    form. Also says whether the closed form holds at the result (colors >= 0 and the
    clamp inactive on the pixels used: it assumes the unclamped, linear image), and
    gives the sum of squares of the (clamped) residuals there. ``materialize``: the
    default solver's ``materialize`` option (one item; a vmapped batch turns the
    conditional into a select, which only costs)."""
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]
    parts = split(problem.params, u0)
    un0 = jnp.concatenate([parts[k] for k in nonlinear]) if nonlinear else u0[:0]
    solved = None
    if nonlinear:
        lower = _lower([problem.params[k] for k in nonlinear], problem.log, u0.dtype)
        un, result, steps, solved = _run_solver(
            lambda y, p: _separable(y, p)[0],
            solver,
            un0,
            problem,
            max_steps,
            lower,
            stored=True,
            budget=budget,
            aux=_separable,  # the residuals, and the colors as the aux
            materialize=materialize,
        )
    else:
        un, result, steps = un0, optx.RESULTS.successful, jnp.array(0)
    # The default solver returns the closed form at its result (no second evaluation of
    # it in the program); others evaluate it again there.
    linear_res, theta_l = _separable(un, problem) if solved is None else solved
    theta = _assemble(problem, un, theta_l)
    valid, rss = closed_form_holds(theta, theta_l, _residuals(theta, problem), linear_res)
    return theta, result, steps, valid, rss


def plain_solve(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int, budget: Any = None):
    """The plain solve over all parameters; natural values at the result."""
    lower = _lower(problem.params, problem.log, u0.dtype)
    u, result, steps = _run_solver(
        _plain_residuals, solver, u0, problem, max_steps, lower, budget=budget
    )
    return _natural(problem.params, u, problem.log), result, steps


@exportable
def _solve_separable(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int):
    """:func:`separable_solve` with its result as an integer code (made in the program,
    not by an eager promotion afterwards)."""
    theta, result, steps, valid, rss = separable_solve(
        problem, u0, solver, max_steps, materialize=True
    )
    return theta, status_code(result), steps, valid, rss


@exportable
def _solve_lean(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int, shared: bool):
    """:func:`_lean.lean_solve` with the default solver's tolerances, its result as an
    integer code."""
    theta, result, steps, valid, rss, at = lean_solve(
        problem, u0, solver.rtol, solver.atol, max_steps, shared
    )
    return theta, status_code(result), steps, valid, rss, at


@exportable
def _summarize_lean(theta: jax.Array, problem: _Problem, at: tuple) -> Summary:
    """The summary at a lean solve's result from its Jacobian's columns there (``at``:
    :func:`_lean.tangents_at`'s arguments), without evaluating the lighting again."""
    return summarize(theta, problem, given=tangents_at(problem, *at))


@exportable
def _solve_plain(problem: _Problem, u0: jax.Array, solver: Any, max_steps: int):
    """:func:`plain_solve` with its result as an integer code."""
    theta, result, steps = plain_solve(problem, u0, solver, max_steps)
    return theta, status_code(result), steps


def _precision(dtype: Any) -> Any:
    """A float32 solve while float64 is on runs with float64 off: the solvers' own
    scalars (step sizes, trust radii) would otherwise come out float64 and clash."""
    if jnp.dtype(dtype) == jnp.float32 and jax.config.jax_enable_x64:
        return jax.enable_x64(False)
    return contextlib.nullcontext()


@exportable
def _rss_jit(theta: jax.Array, problem: _Problem) -> jax.Array:
    return _sum_of_squares(_residuals(theta, problem))


def _rss(theta: jax.Array, problem: _Problem) -> float:
    return float(_rss_jit(theta, problem))


def _scan_starts(problem: _Problem, u0: jax.Array) -> jax.Array | None:
    """``u0`` once per shininess of :data:`SHININESS_SCAN`, or None if the shininess is not
    free or there are no colors to solve in closed form."""
    at = shininess_index(problem.params)
    if at is None or not problem.linear:
        return None
    grid = jnp.asarray(SHININESS_SCAN, u0.dtype)
    grid = jnp.log(grid) if problem.log else grid
    return jnp.tile(u0, (len(SHININESS_SCAN), 1)).at[:, at].set(grid)


def scan_costs(problem: _Problem, starts: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The residual sum of squares of each start, its colors solved in closed form, and
    those colors."""
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]

    def cost(u: jax.Array) -> tuple[jax.Array, jax.Array]:
        parts = split(problem.params, u)
        un = jnp.concatenate([parts[k] for k in nonlinear])
        res, theta_l = _separable(un, problem)
        return _sum_of_squares(res), theta_l

    return jax.vmap(cost)(starts)


def shininess_scan(
    problem: _Problem, u0: jax.Array, theta: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``u0`` with the shininess of :data:`SHININESS_SCAN` that fits best and the colors
    in closed form there, whether the scan applied and found a finite fit, its sum of
    squares, and that of the closed-form fit at ``theta`` (natural: where a solve
    ended). Traceable; ``u0`` itself where the scan does not apply."""
    starts = _scan_starts(problem, u0)
    if starts is None:
        return u0, jnp.array(False), jnp.array(jnp.inf), jnp.array(jnp.inf)
    u_end = _unconstrained(problem.params, theta, problem.log)
    costs, colors = scan_costs(problem, jnp.concatenate([starts, u_end[None]]))
    found = jnp.any(jnp.isfinite(costs[:-1]))
    best = jnp.argmin(costs[:-1])
    # The start at the best shininess, its colors the closed form's there (the separable
    # solve ignores them; a plain solve starts from them).
    nonlinear = [k for k in range(len(problem.params)) if k not in problem.linear]
    parts = split(problem.params, starts[best])
    un = jnp.concatenate([parts[k] for k in nonlinear])
    full = _assemble(problem, un, colors[best])
    start = _unconstrained(problem.params, full, problem.log)
    start = jnp.where(jnp.all(jnp.isfinite(start)), start, starts[best])
    return jnp.where(found, start, u0), found, costs[best], costs[-1]


_shininess_scan = exportable(shininess_scan)


class _Single:
    """The engine's runner for one item (``ds.fit``): each phase one jitted solve."""

    def __init__(self, problem: _Problem, solver: Any, max_steps: int, floor: float) -> None:
        self.problem, self.solver, self.max_steps = problem, solver, max_steps
        self.params, self.log = problem.params, problem.log
        self.scans = bool(problem.linear)
        self.dtype = problem.views[0].target.dtype  # a NumPy dtype
        used = sum(int(np.sum(np.asarray(v.sqrt_w) > 0)) for v in problem.views)
        self._floor_rss = used * floor**2
        # The separable solves' results: their sums of squares, and the lean ones' what
        # gives the Jacobian there where the closed form holds (``_lean.tangents_at``).
        self._ended: dict[bytes, tuple[float, tuple | None]] = {}
        # The default solver's separable phase takes the lean solve first (``_lean``).
        self.lean = isinstance(solver, BoundedLevenbergMarquardt) and lean_applies(
            problem, self.dtype
        )

    @functools.cached_property
    def shared(self) -> bool:
        """Whether the lean solve's bases serve every channel (found once, when first
        needed: a plain fit never asks)."""
        return shares_channels(self.problem)

    def floor_rss(self, rows: np.ndarray) -> np.ndarray:
        return np.full(len(rows), self._floor_rss)

    def _u(self, u: np.ndarray) -> np.ndarray:
        # A host array: the jitted call transfers it itself (jnp.asarray would dispatch
        # a conversion of its own first).
        return np.asarray(u[0], self.dtype)

    def separable(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        spent, at = 0, None
        if self.lean:
            theta, code, steps, valid, rss, at = _solve_lean(
                self.problem, self._u(u), self.solver, self.max_steps, self.shared
            )
            spent = int(steps)
        if not self.lean or int(code) not in (SUCCESSFUL, MAX_STEPS):
            at = None
            # Where the lean solve fails (not where it used the steps allowed, which the
            # general solve would too): the solver's own solve.
            theta, code, steps, valid, rss = _solve_separable(
                self.problem, self._u(u), self.solver, self.max_steps
            )
            steps = np.asarray(steps) + spent  # on the host: no program for a sum
        out = _rows(theta, code, steps, valid)
        self._ended[out[0][0].tobytes()] = (float(rss), at if out[3][0] else None)
        return out

    def summary(self, theta: np.ndarray) -> Summary:
        """The report's reductions at the final ``theta`` (natural), from a lean solve's
        Jacobian where one ended there."""
        _, at = self._ended.get(theta.tobytes(), (None, None))
        if at is None:
            return _summarize(theta, self.problem)
        return _summarize_lean(theta, self.problem, at)

    def plain(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        theta, code, steps = _solve_plain(self.problem, self._u(u), self.solver, self.max_steps)
        return _rows(theta, code, steps)

    def scan(self, rows: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple:
        out = _shininess_scan(self.problem, self._u(u), self._u(theta))
        return _rows(*out)

    def rss(self, rows: np.ndarray, theta: np.ndarray) -> np.ndarray:
        known = self._ended.get(np.asarray(theta[0]).tobytes())
        if known is not None:  # where a separable solve ended: no program of its own
            return np.array([known[0]])
        return np.array([_rss(self._u(theta), self.problem)])


def _rows(*arrays: Any) -> tuple:
    """Results of one solve as rows of a batch of one."""
    return tuple(np.asarray(a)[None] for a in arrays)


def _solve(
    problem: _Problem, u0: jax.Array, solver: Any, max_steps: int, separable: bool, floor: float
):
    """The engine's phases (``_engine.drive``) for one item: the values, status code,
    steps and whether the plain solve finished, and the runner (its :meth:`_Single.summary`
    at the values)."""
    runner = _Single(problem, solver, max_steps, floor)
    out = drive(runner, np.asarray(u0, np.float64)[None], separable)
    theta = np.asarray(out["theta"][0], problem.views[0].target.dtype)
    code, steps, fell_back = int(out["code"][0]), int(out["steps"][0]), bool(out["fell_back"][0])
    return theta, code, steps, fell_back, runner
