"""The default solver's step budget and first step (``_solver.BoundedLevenbergMarquardt``),
against optimistix's own ``max_steps``; and a small batch whose later rounds reuse the
first round's program."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import diffshade as ds
from diffshade import _batch
from diffshade._solver import BoundedLevenbergMarquardt

from .batch_worker import FREE, problem


def exponentials(y, args):
    """A small nonlinear least-squares problem: a sum of two decaying exponentials
    sampled at ``t`` against data ``d`` (about ten steps from the start below)."""
    t, d = args
    return y[0] * jnp.exp(-y[1] * t) + y[2] * jnp.exp(-y[3] * t) - d


T = jnp.linspace(0.0, 4.0, 40)
DATA = 2.0 * jnp.exp(-0.5 * T) + 1.0 * jnp.exp(-3.0 * T)
Y0 = jnp.array([1.0, 1.0, 1.0, 5.0])
LOWER = jnp.zeros(4)


@jax.jit
def solve_with_budget(budget):
    solver = BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    options = {"lower": LOWER, "budget": budget}
    sol = optx.least_squares(
        exponentials, solver, Y0, (T, DATA), options, max_steps=100, throw=False
    )
    return sol.value, sol.result, sol.stats["num_steps"]


def solve_with_max_steps(max_steps):
    solver = BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    sol = optx.least_squares(
        exponentials, solver, Y0, (T, DATA), {"lower": LOWER}, max_steps=max_steps, throw=False
    )
    return sol.value, sol.result, sol.stats["num_steps"]


def test_the_solve_recovers_the_exponentials():
    y, result, steps = solve_with_max_steps(100)
    assert result == optx.RESULTS.successful
    np.testing.assert_allclose(y, [2.0, 0.5, 1.0, 3.0], rtol=1e-8)
    assert 3 < int(steps) < 100


@pytest.mark.parametrize("budget", [0, 1, 2, 5])
def test_a_budget_stops_where_max_steps_does(budget):
    """``budget`` steps after the start's evaluation (optimistix's step 1) are optimistix's
    ``max_steps = budget + 1``: the same iterate and status."""
    y_b, result_b, steps_b = solve_with_budget(budget)
    y_m, result_m, steps_m = solve_with_max_steps(budget + 1)
    np.testing.assert_array_equal(y_b, y_m)
    assert result_b == result_m == optx.RESULTS.nonlinear_max_steps_reached
    assert int(steps_b) == int(steps_m) == budget + 1


def test_a_budget_beyond_the_solve_changes_nothing_and_compiles_once():
    y_b, result_b, steps_b = solve_with_budget(90)
    y_m, result_m, steps_m = solve_with_max_steps(100)
    np.testing.assert_array_equal(y_b, y_m)
    assert result_b == result_m == optx.RESULTS.successful and int(steps_b) == int(steps_m)
    assert solve_with_budget._cache_size() == 1  # every budget above ran one program


def test_a_start_with_non_finite_residuals_is_reported_and_left_alone():
    solver = BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    bad = DATA.at[3].set(jnp.nan)
    sol = optx.least_squares(exponentials, solver, Y0, (T, bad), max_steps=50, throw=False)
    assert sol.result == optx.RESULTS.nonfinite
    np.testing.assert_array_equal(sol.value, Y0)


def fit_copies(monkeypatch, copies: int):
    """The worker's 8 items ``copies`` times over, fitted with round budget 4: the
    result, the batch sizes the solves were called with, and the items' truth."""
    template, images, truth, lights = problem()
    images, lights = np.concatenate([images] * copies), np.concatenate([lights] * copies)
    sizes = []
    real = _batch._solve_jit
    monkeypatch.setattr(
        _batch, "_solve_jit", lambda *a, **k: sizes.append(len(a[2])) or real(*a, **k)
    )
    overrides = {"lights[0].position": lights}
    r = ds.fit_batch([(template, images)], FREE, round_steps=4, overrides=overrides)
    return r, sizes, truth


def test_a_small_batchs_later_round_reuses_the_first_rounds_program(monkeypatch):
    """Round budget 4 on the worker's 8 items twice over (padded size 16): 10 end in the
    first round (those of 4 steps, and the 6 without a solution), 6 go on; that round
    runs at the first round's padded size (its compiled solve again), not compacted to
    8. The sizes are those the solves are called with (what an earlier test compiled
    does not matter)."""
    r, sizes, truth = fit_copies(monkeypatch, 2)
    assert r.rounds == 2 and sum(s > 4 for s in r.steps) == 6
    assert sizes == [16, 16]
    np.testing.assert_allclose(r.values[:5], truth[:5], rtol=1e-6)
    np.testing.assert_allclose(r.values[8:13], truth[:5], rtol=1e-6)


def test_a_large_batchs_rounds_run_one_program_in_calls_of_one_size(monkeypatch):
    """More rows than a call takes (``CHUNK_ROWS``, 8 here): the worker's 8 items five
    times over, round budget 4. Every call of both rounds is of one size (one compiled
    solve), the first round's 40 rows in 5 calls, the 15 still going in 2, and every item
    gets its own result back (the copies of item k recover item k's truth)."""
    copies = 5
    monkeypatch.setattr(_batch, "CHUNK_ROWS", 8)
    r, sizes, truth = fit_copies(monkeypatch, copies)
    devices = len(jax.devices())  # a call is one shard of 8 rows per device
    going = sum(s > 4 for s in r.steps)
    assert r.rounds == 2 and going == 3 * copies
    calls = -(-8 * copies // (8 * devices)) + -(-going // (8 * devices))
    assert sizes == [8] * (devices * calls)
    for k in range(copies):
        np.testing.assert_allclose(r.values[8 * k : 8 * k + 5], truth[:5], rtol=1e-6)
