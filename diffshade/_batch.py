"""Many fits at once: vmapped, sharded over devices (and hosts), with multi-start.

``fit_batch`` fits B items of one problem structure (the same views, free parameters
and geometry; per-item targets, starts and fixed values) as one vmapped solve, with
the batch axis sharded across a ``jax.sharding.Mesh`` (all devices by default; after
``jax.distributed.initialize()`` the same code spans hosts).

Items that end early under ``vmap`` would wait for the slowest one, since a vmapped
``while_loop`` runs until every item is done. Here the solve runs in rounds of at most
``round_steps`` steps; after each round the finished items leave the batch, and the
rest (compacted) restart from where they stopped. Every round of a phase runs one
compiled program: rows go in calls of one size (a power of two of at most
:data:`CHUNK_ROWS` per device), all of a round's calls made before any is waited for.
The phases (separable solve, shininess-scan restart, plain finish) are
``_engine.drive``'s, as in :func:`diffshade.fit`, each run on the items that need it;
each item is reported by the code that reports a single fit. One failing item never
affects the others: each has its own status, and no NaN crosses items.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._engine import (
    MAX_STEPS,
    SUCCESSFUL,
    _precision,
    drive,
    plain_solve,
    separable_solve,
    shininess_scan,
    to_solved,
)
from ._fit import (
    _as_views,
    _CompileClock,
    _prepare,
    check_count,
    check_flags,
    check_options,
    closed_form_colors,
    default_solver,
)
from ._memory import check as check_memory
from ._memory import fit_bytes
from ._params import BOUNDARY_OFFSET, Param, initial, param, put, resolve
from ._problem import _natural, _Problem, _residuals, _sum_of_squares, _View
from ._report import _rtol, _target_eps, report, rounding_floor, summarize
from ._scene import Scene
from ._solver import BoundedLevenbergMarquardt
from ._status import codes as status_code
from ._xla import import_lapack_early


@dataclasses.dataclass
class BatchResult:
    """Per-item results of :func:`fit_batch`, in item order.

    ``values`` and ``errors`` are ``(B, p)`` over ``components``; ``status`` the
    optimistix result name per item; ``start`` which of the starts won per item.
    ``items[i]`` is item i as a dict with the fields of ``diffshade fit --json``.
    """

    components: list[str]
    values: np.ndarray
    errors: np.ndarray
    status: list[str]
    steps: np.ndarray
    rms: np.ndarray
    start: np.ndarray
    undetermined: list[list[list[str]]]
    items: list[dict]
    results: list[Any]
    seconds: float
    compile_seconds: float
    devices: int
    rounds: int

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


# The first round's step budget. Well-posed items take 4-7 steps (bench_batch: median 5,
# 90th percentile 7); a vmapped round lasts as long as its slowest item, so a budget of
# 6 lets most finish without holding the rest for long. Measured there, alternating in
# one process: 1.32 s per 1000 fits with 6, 1.35 with 7, 1.46 with 8, 1.60 with 5.
ROUND_STEPS = 6

# Every round of a phase runs one program: the first round's padded size, at most this
# many rows per device, in as many calls as the rows need. A later round's rows are
# compacted and padded back to that size rather than compiled for a smaller one:
# compiling a second program costs seconds, solving a round's padding rows far less.
# Measured on bench_batch's 1000 items (2-core Xeon, one device, medians of 4
# alternating warm calls): 1.25 s with 32 rows a call, 1.26 with 64, 1.31 with 128,
# 1.63 with 256 and 2.15 with 1024; the first call compiles about 3 s against 5 with a
# second, compacted program (bench_batch.py --baseline).
CHUNK_ROWS = 64

# No batch is padded to fewer rows than this (per device): batches of 1 to 8 items (a
# small dataset, a resumed run's last items, a phase that only a few items reach) share
# one program per phase instead of compiling one for each power of two below it.
MIN_ROWS = 8


def _put_values(scene: Scene, names: Sequence[Param], values: Sequence[jax.Array]) -> Scene:
    for p, v in zip(names, values, strict=True):
        scene = put(scene, p, v)
    return scene


class _Batch(eqx.Module):
    """The problem shared by all items; per-item arrays (targets, weights and override
    values, with a leading batch axis) travel separately, as ``arrays``."""

    problem: _Problem  # templates: the views with item 0's targets and weights
    fixed_params: tuple[tuple[Param, ...], ...] = eqx.field(static=True)  # overrides per view


def _item_problem(batch: _Batch, arrays: tuple) -> _Problem:
    """One item's problem: the templates with its targets, weights and override values."""
    targets, sqrt_w, fixed = arrays
    views = []
    for i, v in enumerate(batch.problem.views):
        scene = _put_values(v.scene, batch.fixed_params[i], fixed[i])
        views.append(
            eqx.tree_at(lambda t: (t.scene, t.target, t.sqrt_w), v, (scene, targets[i], sqrt_w[i]))
        )
    return eqx.tree_at(lambda p: p.views, batch.problem, tuple(views))


def _one(
    batch: _Batch,
    arrays: tuple,
    u0: jax.Array,
    budget: jax.Array | None,
    solver: Any,
    max_steps: int,
    separable: bool,
    plain: bool,
):
    """One item's solve (vmapped by the caller): a phase of ``_engine.drive``."""
    problem = _item_problem(batch, arrays)
    if separable and not plain:
        theta, result, steps, valid, _ = separable_solve(problem, u0, solver, max_steps, budget)
    else:
        theta, result, steps = plain_solve(problem, u0, solver, max_steps, budget)
        valid = jnp.array(True)
    finite = jnp.all(jnp.isfinite(theta))
    theta = jnp.where(finite, theta, _natural(problem.params, u0, problem.log))
    return theta, status_code(result), steps, valid & finite


def _solve_items_impl(
    batch, arrays, u0, budget, solver_arrays, solver_static, max_steps, separable, plain
):
    solver = eqx.combine(solver_arrays, solver_static)
    return jax.vmap(lambda a, u: _one(batch, a, u, budget, solver, max_steps, separable, plain))(
        arrays, u0
    )


# jax.jit rather than eqx.filter_jit: its calls return at once, so the shards of a batch
# run on their devices at the same time (filter_jit waits for each result). The batch's
# programs keep XLA's defaults, not ``_xla.FIT_OPTIONS``: with them, bench_batch's 1000
# vmapped fits compiled in 0.77x the time but solved in 1.11x (three alternating pairs).
_solve_jit = jax.jit(
    _solve_items_impl,
    static_argnames=("solver_static", "max_steps", "separable", "plain"),
)


def _solve_items(batch, arrays, u0, *, solver, max_steps, budget, separable, plain):
    """``budget`` steps of at most ``max_steps``: the default solver takes the budget as a
    traced number (one program for every round), others as their ``max_steps``."""
    solver_arrays, solver_static = eqx.partition(solver, eqx.is_array)
    if isinstance(solver, BoundedLevenbergMarquardt):
        # Put on the device (no program, unlike jnp.asarray): the concurrent shard
        # solves take device arrays, not host ones (see ``arrays_for``).
        steps, budget = max_steps, jax.device_put(np.asarray(budget, np.int32))
    else:
        steps, budget = budget, None
    return _solve_jit(
        batch, arrays, u0, budget, solver_arrays, solver_static, steps, separable, plain
    )


def _scan_items_impl(batch, arrays, u, theta):
    """Per item: the shininess scan of ``_engine.drive``'s restart phase."""

    def one(a, u_i, th):
        return shininess_scan(_item_problem(batch, a), u_i, th)

    return jax.vmap(one)(arrays, u, theta)


_scan_items = jax.jit(_scan_items_impl)


@eqx.filter_jit
def _rss_items(batch, arrays, theta):
    def one(a, th):
        return _sum_of_squares(_residuals(th, _item_problem(batch, a)))

    return jax.vmap(one)(arrays, theta)


@eqx.filter_jit
def _summarize_items(batch, arrays, theta):
    """Per item: the report's reductions at the optimum (``_report.summarize``)."""
    return jax.vmap(lambda a, th: summarize(th, _item_problem(batch, a), False))(arrays, theta)


START_RANGES = {
    "color": ("uniform", 0.05, 1.0),
    "shininess": ("log", 1.0, 1000.0),
    "attenuation": ("log", 1e-3, 1.0),
    "spot_exponent": ("log", 0.1, 100.0),
    "position": ("shift", -1.0, 1.0),
}


def _draw_starts(rng: np.random.Generator, params: Sequence[Param], base: np.ndarray):
    out = base.copy()
    lo = 0
    for p in params:
        key = p.name.rsplit(".", 1)[1]
        kind = (
            "color"
            if p.kind == "color"
            else "position"
            if p.kind == "position"
            else "attenuation"
            if key.endswith("attenuation")
            else key
        )
        how, a, b = START_RANGES[kind]
        shape = (len(base), p.size)
        sl = slice(lo, lo + p.size)
        if how == "uniform":
            out[:, sl] = rng.uniform(a, b, shape)
        elif how == "log":
            out[:, sl] = np.exp(rng.uniform(np.log(a), np.log(b), shape))
        else:
            out[:, sl] = base[:, sl] + rng.uniform(a, b, shape)
        lo += p.size
    return out


def _bucket(n: int, multiple: int) -> int:
    """The padded batch size for n items: a power of two, at least :data:`MIN_ROWS`
    per device, a multiple of the devices."""
    size = 1 << max(0, math.ceil(math.log2(max(n, 1))))
    return max(multiple * MIN_ROWS, -(-size // multiple) * multiple)


def _devices(mesh: jax.sharding.Mesh | None) -> list:
    if mesh is None:
        return list(jax.devices())
    return list(np.asarray(mesh.devices).reshape(-1))


def _dispatch(
    devices: list, on_device: dict, solve: Any, arrays: tuple, per_row: tuple, dtype: Any
) -> tuple[int, list]:
    """Split the batch axis into one contiguous shard per device (of all hosts) and
    solve each on its device, not waiting: the row count and each local device's
    pending results, for :func:`_gather`.

    Each process dispatches the shards of its own devices; the calls return at once, so
    the devices work at the same time, each on its own shard, with no collective inside
    a solve (a vmapped solve's loop ends when its own shard is done). Across hosts the
    results are gathered with ``jax.experimental.multihost_utils``."""
    n = len(per_row[0])
    per = -(-n // len(devices))
    futures = []
    for k, device in enumerate(devices):
        if device.process_index != jax.process_index():
            continue
        rows = np.arange(k * per, (k + 1) * per) % n  # the last shard wraps around
        # One shard of all rows (one device) takes the arrays as they are: gathering them
        # eagerly would compile small programs of its own, and copy them.
        whole = per == n and k == 0
        shard = arrays if whole else jax.tree.map(lambda a, rows=rows: a[rows], arrays)
        args = jax.device_put(shard, device)
        host = tuple(jax.device_put(np.asarray(a[rows], dtype), device) for a in per_row)
        futures.append((k, solve(on_device[device], args, host)))
    return n, futures


def _gather(devices: list, pending: tuple[int, list]) -> Any:
    """The results of :func:`_dispatch`'s calls, on the host, in row order."""
    n, futures = pending
    local = {k: jax.tree.map(np.asarray, out) for k, out in futures}
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils  # noqa: PLC0415

        mine = np.array(sorted(local))
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *[local[k] for k in mine])
        ids, outs = jax.tree.map(np.asarray, multihost_utils.process_allgather((mine, stacked)))
        local = {}
        for p in range(ids.shape[0]):
            for j, k in enumerate(ids[p]):
                local[int(k)] = jax.tree.map(lambda a, p=p, j=j: a[p, j], outs)
    shards = [local[k] for k in range(len(devices))]
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *shards)


def fit_batch(
    views: Any,
    free: Any,
    solver: Any = None,
    *,
    overrides: dict | Sequence[dict] | None = None,
    starts: int = 1,
    seed: int = 0,
    mesh: jax.sharding.Mesh | None = None,
    noise: float | None = None,
    separable: bool | str = "auto",
    exclude_saturated: bool = True,
    max_steps: int = 256,
    round_steps: int = ROUND_STEPS,
    tolerance: float = 0.1,
    dtype: Any = None,
    exclude_edges: bool = False,
    luminance: bool = False,
) -> BatchResult:
    """Fit B items at once. The inputs are those of :func:`diffshade.fit`, batched:

    - ``views``: ``(scene, images)`` pairs (or :class:`View`), one per view, where
      ``images`` has a leading batch axis ``(B, H, W, C)`` (and ``weight``, if given,
      ``(B, H, W)`` or ``(B, H, W, C)``). The scene is the template of every item.
    - ``overrides``: per-item scene values, a dict from parameter name (as for
      ``free``) to an array with a leading batch axis, applied to every view; or a list
      of such dicts, one per view (e.g. per-item light positions). For a free
      parameter this is the item's start.
    - ``starts``: K starts per item (multi-start): the item's own start and K - 1 more
      drawn from :data:`START_RANGES` (colors uniform in [0.05, 1], shininess
      log-uniform in [1, 1000], attenuation log-uniform in [1e-3, 1], spot exponent
      log-uniform in [0.1, 100]; positions the item's own moved by up to 1 in each
      coordinate), seeded by ``seed``; the start with the lowest residual wins (a
      successful one if any).
    - ``mesh``: a ``jax.sharding.Mesh`` whose first axis the batch is sharded over
      (default: all devices; ``None`` and one device: unsharded).
    - ``round_steps``: the step budget of the first round; the items still going after
      it continue, compacted, in a second round (see the module docstring and
      :data:`ROUND_STEPS`).
    - ``exclude_edges``, ``luminance``: as for :func:`diffshade.fit`, for every item.
    """
    views = _as_views(views)
    import_lapack_early()  # for the report's QR, while the fit gets ready
    check_options(noise, max_steps, tolerance)
    check_count("starts", starts)
    check_count("round_steps", round_steps)
    check_flags(exclude_edges=exclude_edges, luminance=luminance)
    dtype = jnp.result_type(float) if dtype is None else dtype
    first = views[0].scene
    params = resolve(first, free)
    images = [np.asarray(v.image) for v in views]
    B = images[0].shape[0] if images[0].ndim else 0
    if B == 0:
        raise ValueError("views[0].image: the batch is empty (a leading axis of 0 items)")
    for k, im in enumerate(images):
        if im.ndim not in (3, 4) or im.shape[0] != B:
            raise ValueError(
                f"views[{k}].image: expected a leading batch axis of {B} items, got shape "
                f"{im.shape}"
            )
    over = (
        [dict(overrides or {})] * len(views)
        if not isinstance(overrides, list | tuple)
        else [dict(o or {}) for o in overrides]
    )
    if len(over) != len(views):
        raise ValueError(f"overrides: one dict per view ({len(views)}), got {len(over)}")
    fixed_params = []
    fixed_values = []
    for i, o in enumerate(over):
        ps, vals = [], []
        for name, value in o.items():
            p = param(views[i].scene, name)
            a = np.asarray(value, dtype=np.float64).reshape(B, -1)
            if a.shape[1] != p.size:
                raise ValueError(
                    f"overrides[{name!r}]: expected shape ({B}, {p.size}), got {np.shape(value)}"
                )
            if not np.all(np.isfinite(a)):
                raise ValueError(f"overrides[{name!r}]: values must be finite")
            ps.append(p)
            vals.append(a)
        fixed_params.append(tuple(ps))
        fixed_values.append(vals)
    use_separable = bool(closed_form_colors(params, separable))
    colors = closed_form_colors(params, "auto")  # also for the shininess scan

    # Templates (fragments once per view), then per-item targets and weights.
    targets, weights = [], []
    templates = []
    quantum = 0.0
    tops = []
    for k, v in enumerate(views):
        scene, frags, nb, t, w, q, top = _prepare(
            k,
            v,
            dtype,
            exclude_saturated,
            False,
            batch=True,
            exclude_edges=exclude_edges,
            luminance=luminance,
        )
        quantum = max(quantum, q)
        tops.append(top)
        sqrt_w = np.sqrt(w)
        templates.append(
            _View(
                scene,
                frags,
                jnp.asarray(t[0], dtype),
                jnp.asarray(sqrt_w[0], dtype),
                nb=nb,
            )
        )
        targets.append(t)
        weights.append(sqrt_w)
    solver = default_solver(dtype) if solver is None else solver
    per_item = sum(int(np.prod(t.shape[1:])) for t in targets)
    check_memory(
        f"a batch of {B * starts} fits of {per_item} residuals",
        fit_bytes(
            per_item, sum(q.size for q in params), jnp.dtype(dtype).itemsize, _bucket(B * starts, 1)
        ),
    )
    problem = _Problem(
        views=tuple(templates),
        params=params,
        linear=colors,
        log=not isinstance(solver, BoundedLevenbergMarquardt),
    )

    # Starts: each item's own, then K - 1 perturbed ones.
    base = np.repeat(initial(first, params)[None], B, axis=0)
    names = [q.name for q in params]
    for p, vals in zip(fixed_params[0], fixed_values[0], strict=True):
        if p.name in names:
            k = names.index(p.name)
            lo = sum(q.size for q in params[:k])
            low = BOUNDARY_OFFSET if p.kind != "position" else -np.inf
            base[:, lo : lo + p.size] = np.maximum(vals, low)
    # Overrides of free parameters are starts only (each solve puts its own values in):
    # the scenes need not carry them.
    for i, (ps, vals) in enumerate(zip(fixed_params, fixed_values, strict=True)):
        keep = [j for j, p in enumerate(ps) if p.name not in names]
        fixed_params[i] = tuple(ps[j] for j in keep)
        fixed_values[i] = [vals[j] for j in keep]
    rng = np.random.default_rng(seed)
    all_starts = [base]
    for _ in range(starts - 1):
        all_starts.append(_draw_starts(rng, params, base))
    theta0 = np.concatenate(all_starts)  # (K B, p): start j of item i at j * B + i
    item_of = np.tile(np.arange(B), starts)

    devices = _devices(mesh)
    ndev = len(devices)
    batch = _Batch(problem=problem, fixed_params=tuple(fixed_params))
    on_device = {
        d: jax.device_put(batch, d) for d in devices if d.process_index == jax.process_index()
    }

    def arrays_for(rows: np.ndarray) -> tuple:
        # Device arrays, not NumPy ones: with host arrays passed to the concurrent shard
        # solves, two simulated CPU devices deadlocked (bench_batch, 40 items).
        items = item_of[rows]
        return (
            tuple(jnp.asarray(t[items], dtype) for t in targets),
            tuple(jnp.asarray(w[items], dtype) for w in weights),
            tuple(tuple(jnp.asarray(v[items], dtype) for v in vals) for vals in fixed_values),
        )

    floor = rounding_floor(images, quantum, dtype, _rtol(solver), tops)
    runner = _Sharded(
        params=params,
        log=problem.log,
        devices=devices,
        on_device=on_device,
        arrays_for=arrays_for,
        solver=solver,
        dtype=dtype,
        max_steps=max_steps,
        round_steps=round_steps,
        use_separable=use_separable,
        scans=bool(colors),
        floor_by_row=sum(np.sum(w > 0, axis=(1, 2)) for w in weights)[item_of] * floor**2,
    )
    u0 = to_solved(params, theta0, problem.log)
    with _precision(dtype), _CompileClock() as clock:
        t0 = time.perf_counter()
        out = drive(runner, u0, use_separable)
        # Best start per item: the lowest residual, a successful one if any (with one
        # start per item there is nothing to choose).
        rss = runner.rss(np.arange(len(theta0)), out["theta"]) if starts > 1 else np.zeros(B)
        seconds = time.perf_counter() - t0
    compile_seconds = clock.seconds
    ok_status = out["code"] == SUCCESSFUL
    score = np.where(np.isfinite(rss), rss, np.inf) + np.where(ok_status, 0.0, 1e300)
    best = np.argmin(score.reshape(starts, B), axis=0)
    rows = best * B + np.arange(B)

    # The optimum's reductions per item (one vmapped program, in chunks that bound the
    # Jacobians held at once), then one report for all items, by ds.fit's code.
    chunk = 256
    parts = []
    with _precision(dtype):
        for lo in range(0, B, chunk):
            sel = rows[lo : lo + chunk]
            size = _bucket(len(sel), 1)
            padded = sel[np.concatenate([np.arange(len(sel)), np.zeros(size - len(sel), int)])]
            got = _summarize_items(
                batch, arrays_for(padded), jnp.asarray(out["theta"][padded], dtype)
            )
            m = len(sel)
            parts.append(jax.tree.map(lambda a, m=m: np.asarray(a)[:m], got))
    summary = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    results = report(
        summary,
        out["theta"][rows],
        out["code"][rows],
        out["steps"][rows],
        out["fell_back"][rows],
        theta0[rows],
        views=views,
        params=params,
        separable=use_separable,
        noise=noise,
        floor=floor,
        tolerance=tolerance,
        target_eps=_target_eps(problem),
        seconds=seconds / B,
        compile_seconds=compile_seconds / B,
        scenes=False,
    )
    items = []
    for i, res in enumerate(results):
        item = res.to_json()
        item["start"] = int(best[i])
        item["determined"] = not res.undetermined and res.residuals > 0
        items.append(item)
    return BatchResult(
        components=[c for q in params for c in q.components],
        values=np.asarray([r.values for r in results]),
        errors=np.asarray([r.errors for r in results]),
        status=[r.status for r in results],
        steps=out["steps"][rows],
        rms=np.array([r.rms for r in results]),
        start=best,
        undetermined=[r.undetermined for r in results],
        items=items,
        results=results,
        seconds=seconds,
        compile_seconds=compile_seconds,
        devices=ndev,
        rounds=runner.rounds,
    )


class _Sharded:
    """The engine's runner for a batch: each phase one vmapped solve per device shard,
    in rounds (``round_steps``, then the rest of ``max_steps`` for the rows still going,
    compacted), each round in calls of the first round's size."""

    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)
        self.rounds = 0

    def _sharded(self, fn: Any, rows: np.ndarray, *per_row: np.ndarray, size=None) -> Any:
        return self._collect(self._start(fn, rows, *per_row, size=size))

    def _start(self, fn: Any, rows: np.ndarray, *per_row: np.ndarray, size=None) -> tuple:
        """``fn`` on ``rows`` padded to ``size`` (default: their bucket), dispatched and
        not waited for (:meth:`_collect` waits)."""
        size = _bucket(len(rows), len(self.devices)) if size is None else size
        pad = np.concatenate([np.arange(len(rows)), np.zeros(size - len(rows), np.int64)])
        padded_rows = rows[pad]
        host = tuple(np.asarray(a)[pad] for a in per_row)
        arrays = self.arrays_for(padded_rows)
        return len(rows), _dispatch(self.devices, self.on_device, fn, arrays, host, self.dtype)

    def _collect(self, started: tuple) -> Any:
        n, pending = started
        return jax.tree.map(lambda a: np.asarray(a)[:n], _gather(self.devices, pending))

    def _solve(self, rows: np.ndarray, u: np.ndarray, plain: bool) -> tuple:
        theta = np.zeros((len(rows), u.shape[1]))
        code = np.zeros(len(rows), np.int64)
        steps = np.zeros(len(rows), np.int64)
        valid = np.ones(len(rows), bool)
        active = np.arange(len(rows))
        u = np.array(u, np.float64)
        first = min(self.round_steps, self.max_steps)
        # The rows still going are compacted each round and run in calls of one size
        # (:data:`CHUNK_ROWS`), so that every round reuses the first round's program.
        size = min(_bucket(len(rows), len(self.devices)), CHUNK_ROWS * len(self.devices))
        for budget in (first, self.max_steps - first):
            if not len(active) or budget <= 0:
                break
            self.rounds += 1

            def solve(batch_d, args, host, budget=int(budget)):
                return _solve_items(
                    batch_d,
                    args,
                    jnp.asarray(host[0], self.dtype),
                    solver=self.solver,
                    max_steps=self.max_steps,
                    budget=budget,
                    separable=self.use_separable,
                    plain=plain,
                )

            # All of a round's calls are made before any is waited for: they run at once.
            started = [
                self._start(solve, rows[at], u[at], size=size)
                for at in np.array_split(active, -(-len(active) // size))
            ]
            parts = [self._collect(x) for x in started]
            th, cd, st, ok = (np.concatenate(x) for x in zip(*parts, strict=True))
            theta[active], code[active], valid[active] = th, cd, ok
            steps[active] += st
            going = cd == MAX_STEPS
            active = active[going]
            u[active] = to_solved(self.params, theta[active], self.log)
        return theta, code, steps, valid

    def floor_rss(self, rows: np.ndarray) -> np.ndarray:
        return self.floor_by_row[rows]

    def separable(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        return self._solve(rows, u, plain=False)

    def plain(self, rows: np.ndarray, u: np.ndarray) -> tuple:
        return self._solve(rows, u, plain=True)[:3]

    def scan(self, rows: np.ndarray, u: np.ndarray, theta: np.ndarray) -> tuple:
        def fn(batch_d, args, host):
            return _scan_items(
                batch_d, args, jnp.asarray(host[0], self.dtype), jnp.asarray(host[1], self.dtype)
            )

        return self._sharded(fn, rows, u, theta)

    def rss(self, rows: np.ndarray, theta: np.ndarray) -> np.ndarray:
        def fn(batch_d, args, host):
            return _rss_items(batch_d, args, jnp.asarray(host[0], self.dtype))

        return self._sharded(fn, rows, theta)
