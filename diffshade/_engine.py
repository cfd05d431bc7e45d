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

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from ._params import BOUNDARY_OFFSET, Param, lower_bound
from ._status import RESULTS, names

SUCCESSFUL = int(np.asarray(RESULTS.successful._value))
MAX_STEPS = names().index("nonlinear_max_steps_reached")
SHININESS_SCAN = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)


class Runner(Protocol):
    """Solves for rows of a batch (``rows``: indices; starts ``(len(rows), p)`` in the
    solved space). Returns NumPy arrays, one entry per row."""

    params: tuple[Param, ...]
    log: bool

    def separable(self, rows: np.ndarray, u: np.ndarray) -> tuple: ...  # theta, code, steps, valid

    def plain(self, rows: np.ndarray, u: np.ndarray) -> tuple: ...  # theta, code, steps

    def scan(self, rows: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple: ...

    def rss(self, rows: np.ndarray, theta: np.ndarray) -> np.ndarray: ...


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


def drive(runner: Runner, u0: np.ndarray, separable: bool) -> dict[str, np.ndarray]:
    """Run the phases for every row of ``u0`` (starts in the solved space). Returns
    ``theta`` (natural), ``code`` (status codes), ``steps`` and ``fell_back`` per row."""
    B = len(u0)
    rows = np.arange(B)
    params, log = runner.params, runner.log
    fell_back = np.zeros(B, bool)
    if not separable:
        theta, code, steps = runner.plain(rows, u0)
        return {"theta": theta, "code": code, "steps": steps, "fell_back": fell_back}
    theta, code, steps, valid = runner.separable(rows, u0)
    theta, code, steps, valid = (np.array(a) for a in (theta, code, steps, valid))
    if shininess_index(params) is not None:
        restart, found, scan, end = runner.scan(rows, u0, theta)
        helps = found & restart_helps(params, log, restart, theta, valid, scan, end)
        todo = np.flatnonzero(helps)
        if todo.size:
            th2, c2, st2, v2 = runner.separable(todo, restart[todo])
            steps[todo] += st2
            better = v2 & (~valid[todo] | (runner.rss(todo, th2) < runner.rss(todo, theta[todo])))
            keep = todo[better]
            theta[keep], code[keep], valid[keep] = th2[better], c2[better], True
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
