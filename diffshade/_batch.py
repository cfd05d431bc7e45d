"""Many fits at once: vmapped, sharded over devices (and hosts), with multi-start.

``fit_batch`` fits B items of one problem structure (the same views, free parameters
and geometry; per-item targets, starts and fixed values) as one vmapped solve, with
the batch axis sharded across a ``jax.sharding.Mesh`` (all devices by default; after
``jax.distributed.initialize()`` the same code spans hosts).

Items that end early under ``vmap`` would wait for the slowest one, since a vmapped
``while_loop`` runs until every item is done. Here the solve runs in rounds of at most
``round_steps`` steps; after each round the finished items leave the batch, and the
rest (compacted, padded to a power of two so that few shapes are compiled) restart from
where they stopped. A separable solve that did not succeed restarts once from its
start with the best shininess of a coarse scan (as in :func:`diffshade.fit`); items
whose closed-form colors still do not hold (see ``_fit``) are finished together by the
plain solve, again only those. One failing item never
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
import optimistix as optx

from ._fit import (
    STATUS_NAMES,
    View,
    _CompileClock,
    _natural,
    _precision,
    _prepare,
    _Problem,
    _residuals,
    _unconstrained,
    _View,
    by_name,
    closed_form_colors,
    default_solver,
    make_solver,
    plain_solve,
    separable_solve,
    shininess_scan,
    uncertainty,
)
from ._params import BOUNDARY_OFFSET, Param, initial, param, put, resolve
from ._scene import Scene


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
    seconds: float
    compile_seconds: float
    devices: int
    rounds: int

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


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
    solver: Any,
    max_steps: int,
    separable: bool,
    plain: bool,
):
    """One item's solve (vmapped by the caller)."""
    problem = _item_problem(batch, arrays)
    if separable and not plain:
        theta, result, steps, valid = separable_solve(problem, u0, solver, max_steps)
    else:
        theta, result, steps = plain_solve(problem, u0, solver, max_steps)
        valid = jnp.array(True)
    finite = jnp.all(jnp.isfinite(theta))
    theta = jnp.where(finite, theta, _natural(problem.params, u0))
    r = _residuals(theta, problem)
    r = jnp.where(jnp.isfinite(r), r, 0.0)
    codes = jnp.stack([result == getattr(optx.RESULTS, n) for n in STATUS_NAMES])
    return theta, codes, steps, valid & finite, jnp.sum(r * r)


def _solve_items_impl(batch, arrays, u0, solver_arrays, solver_static, max_steps, separable, plain):
    solver = eqx.combine(solver_arrays, solver_static)
    return jax.vmap(lambda a, u: _one(batch, a, u, solver, max_steps, separable, plain))(arrays, u0)


# jax.jit rather than eqx.filter_jit: its calls return at once, so the shards of a batch
# run on their devices at the same time (filter_jit waits for each result).
_solve_jit = jax.jit(
    _solve_items_impl,
    static_argnames=("solver_static", "max_steps", "separable", "plain"),
)


def _solve_items(batch, arrays, u0, *, solver, max_steps, separable, plain):
    solver_arrays, solver_static = eqx.partition(solver, eqx.is_array)
    return _solve_jit(batch, arrays, u0, solver_arrays, solver_static, max_steps, separable, plain)


def _scan_items_impl(batch, arrays, theta):
    """Per item: ``theta`` with the best shininess of a coarse scan (colors in closed
    form), the restart for a separable solve that failed."""

    def one(a, th):
        problem = _item_problem(batch, a)
        u = _unconstrained(problem.params, th)
        return _natural(problem.params, shininess_scan(problem, u)[0])

    return jax.vmap(one)(arrays, theta)


_scan_items = jax.jit(_scan_items_impl)


@eqx.filter_jit
def _gram_items(batch, arrays, theta):
    """Per item: J^T J (natural parameters) and the number of residuals used."""

    def one(a, th):
        problem = _item_problem(batch, a)
        J = jax.jacfwd(_residuals)(th, problem)
        J = jnp.where(jnp.isfinite(J), J, 0.0)
        used = jnp.concatenate([(v.sqrt_w > 0).reshape(-1) for v in problem.views])
        return J.T @ J, jnp.sum(used)

    return jax.vmap(one)(arrays, theta)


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


def _to_unconstrained(params: Sequence[Param], theta: np.ndarray, dtype: Any) -> np.ndarray:
    if len(theta) == 0:
        return np.zeros_like(theta)
    f = jax.vmap(lambda t: _unconstrained(params, t))
    return np.asarray(f(jnp.asarray(theta, dtype)), np.float64)


def _bucket(n: int, multiple: int) -> int:
    """The padded batch size for n items: a power of two, a multiple of the devices."""
    size = 1 << max(0, math.ceil(math.log2(max(n, 1))))
    return max(multiple, -(-size // multiple) * multiple)


def _devices(mesh: jax.sharding.Mesh | None) -> list:
    if mesh is None:
        return list(jax.devices())
    return list(np.asarray(mesh.devices).reshape(-1))


def _run_sharded(
    devices: list, on_device: dict, solve: Any, arrays: tuple, u: np.ndarray, dtype: Any
) -> Any:
    """Split the batch axis into one contiguous shard per device (of all hosts), solve
    each on its device, and gather the results on every host.

    Each process dispatches the shards of its own devices; the calls return at once, so
    the devices work at the same time, each on its own shard, with no collective inside
    a solve (a vmapped solve's loop ends when its own shard is done). Across hosts the
    results are gathered with ``jax.experimental.multihost_utils``."""
    n = len(u)
    per = -(-n // len(devices))
    futures = []
    for k, device in enumerate(devices):
        if device.process_index != jax.process_index():
            continue
        rows = np.arange(k * per, (k + 1) * per) % n  # the last shard wraps around
        args = jax.device_put(jax.tree.map(lambda a, rows=rows: a[rows], arrays), device)
        u_d = jax.device_put(jnp.asarray(u[rows], dtype), device)
        futures.append((k, solve(on_device[device], args, u_d)))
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
    round_steps: int = 8,
    tolerance: float = 0.1,
    dtype: Any = None,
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
      it continue, compacted, in a second round (see the module docstring). Most fits
      of a well-posed item take 5-8 Gauss-Newton steps: with 8, few items hold the
      first round longer than needed and few are left for the second
      (``experiments/bench_batch.py``: 8 is about 15% faster than 16).
    """
    views = [
        v if isinstance(v, View) else View(*v)
        for v in (views if isinstance(views, list) else list(views))
    ]
    if not views:
        raise ValueError("views: at least one (scene, images) pair is needed")
    dtype = jnp.result_type(float) if dtype is None else dtype
    first = views[0].scene
    params = resolve(first, free)
    images = [np.asarray(v.image) for v in views]
    B = images[0].shape[0]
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
    colors = closed_form_colors(params, separable)
    use_separable = bool(colors)

    # Templates (fragments once per view), then per-item targets and weights.
    targets, weights = [], []
    templates = []
    quantum = 0.0
    for k, v in enumerate(views):
        scene, frags, t, w, q = _prepare(k, v, dtype, exclude_saturated, False, batch=True)
        quantum = max(quantum, q)
        sqrt_w = np.sqrt(w)
        templates.append(
            _View(scene, frags, jnp.asarray(t[0], dtype), jnp.asarray(sqrt_w[0], dtype))
        )
        targets.append(t)
        weights.append(sqrt_w)
    problem = _Problem(views=tuple(templates), params=params, linear=colors)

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

    n_all = len(theta0)
    theta = np.array(theta0, dtype=np.float64)
    codes = np.zeros((n_all, len(STATUS_NAMES)), bool)
    steps = np.zeros(n_all, np.int64)
    valid = np.ones(n_all, bool)
    rss = np.full(n_all, np.inf)
    rounds = 0

    def run(todo: np.ndarray, solver: Any, plain: bool) -> None:
        """Solve items ``todo`` from their current values, in (at most) two rounds: all of
        them for ``round_steps`` steps, then the ones still going, compacted, for the rest
        of ``max_steps``. Two step budgets and power-of-two batch sizes keep the number
        of compiled programs small."""
        nonlocal rounds
        active = todo
        spent = np.zeros(n_all, np.int64)
        for budget in (min(round_steps, max_steps), max_steps - min(round_steps, max_steps)):
            if not len(active) or budget <= 0:
                break
            rounds += 1
            size = _bucket(len(active), ndev)
            rows = np.concatenate([active, np.full(size - len(active), active[0])])
            u = _to_unconstrained(params, theta[rows], dtype)

            def solve(batch_d, args, u_d, budget=int(budget), solver=solver, plain=plain):
                return _solve_items(
                    batch_d,
                    args,
                    u_d,
                    solver=solver,
                    max_steps=budget,
                    separable=use_separable,
                    plain=plain,
                )

            out = _run_sharded(devices, on_device, solve, arrays_for(rows), u, dtype)
            th, cd, st, ok, rs = (a[: len(active)] for a in out)
            theta[active], codes[active], rss[active] = th, cd, rs
            steps[active] += st
            spent[active] += st
            if not plain:
                valid[active] = ok
            going = cd[:, STATUS_NAMES.index("nonlinear_max_steps_reached")]
            active = active[going & (spent[active] < max_steps)]

    def restart(todo: np.ndarray, solver: Any) -> None:
        """Solve items ``todo`` again from their start with the shininess of a coarse scan
        (a shininess start far below the truth can lead the separable solve astray, as in
        :func:`diffshade.fit`); keep the new solve where it succeeds."""
        if not len(todo):
            return
        size = _bucket(len(todo), ndev)
        rows = np.concatenate([todo, np.full(size - len(todo), todo[0])])
        scanned = _run_sharded(
            devices,
            on_device,
            lambda batch_d, args, th: _scan_items(batch_d, args, th),
            arrays_for(rows),
            theta0[rows],
            dtype,
        )[: len(todo)]
        before = [a[todo].copy() for a in (theta, codes, valid, rss)]
        theta[todo] = scanned
        run(todo, solver, plain=False)  # its steps add to the items' counts either way
        keep = ~(codes[todo, 0] & valid[todo])  # the restart did not succeed: as before
        for a, old in zip((theta, codes, valid, rss), before, strict=True):
            a[todo[keep]] = old[keep]

    with _precision(dtype), _CompileClock() as clock:
        t0 = time.perf_counter()
        everyone = np.arange(n_all)
        if solver is None:
            # Gauss-Newton first (under vmap it is cheaper per step than LM's trust
            # region, whose branches all run); Levenberg-Marquardt for the items where
            # it did not succeed.
            run(everyone, make_solver("gn"), plain=not use_separable)
            again = np.flatnonzero(~codes[:, 0] | ~np.all(np.isfinite(theta), axis=1))
            theta[again] = theta0[again]
            chosen = default_solver(dtype)
            run(again, chosen, plain=not use_separable)
        else:
            run(everyone, solver, plain=not use_separable)
            chosen = solver
        if use_separable and "material.shininess" in [q.name for q in params]:
            restart(np.flatnonzero(~codes[:, 0] | ~valid), chosen)
        if use_separable:
            # Finish the items whose closed form did not hold with the plain solve.
            run(np.flatnonzero(~valid), chosen, plain=True)
        seconds = time.perf_counter() - t0
    compile_seconds = clock.seconds

    # Best start per item.
    ok_status = codes[:, 0]
    score = np.where(np.isfinite(rss), rss, np.inf) + np.where(ok_status, 0.0, 1e300)
    score = score.reshape(starts, B)
    best = np.argmin(score, axis=0)
    rows = best * B + np.arange(B)
    theta_b = theta[rows]
    gram, n_used = jax.tree.map(
        np.asarray, _gram_items(batch, arrays_for(rows), jnp.asarray(theta_b, dtype))
    )
    comps = [c for q in params for c in q.components]
    p = len(comps)
    items, values, errors, status, undetermined = [], [], [], [], []
    # Singular values of every item's scaled Jacobian, from its J^T J, all at once.
    scales = np.maximum(np.abs(theta_b), 1e-3)
    lams, vecs = np.linalg.eigh(gram * scales[:, :, None] * scales[:, None, :])
    eps = float(np.finfo(np.dtype(dtype)).eps)
    for i in range(B):
        r = rows[i]
        name = STATUS_NAMES[int(np.argmax(codes[r]))] if codes[r].any() else "unknown"
        n = int(n_used[i])
        rms_i = math.sqrt(rss[r] / n) if n and np.isfinite(rss[r]) else float("nan")
        sigma = (
            float(noise) if noise is not None else (math.sqrt(rss[r] / max(n - p, 1)) if n else 0.0)
        )
        scale = scales[i]
        s = np.sqrt(np.maximum(lams[i][::-1], 0.0))
        Vt = vecs[i][:, ::-1].T
        unc = uncertainty(
            params,
            s,
            Vt,
            scale,
            sigma,
            max(sigma, quantum),
            tolerance,
            eps,
        )
        values.append(theta_b[i])
        errors.append(unc["errors"])
        status.append(name)
        undetermined.append(unc["undetermined"])
        items.append(
            {
                "params": by_name(params, theta_b[i]),
                "stderr": by_name(params, unc["errors"]),
                "status": name,
                "converged": name == "successful",
                "steps": int(steps[r]),
                "rms": rms_i,
                "undetermined": unc["undetermined"],
                "determined": not unc["undetermined"] and n > 0,
                "start": int(best[i]),
            }
        )
    return BatchResult(
        components=comps,
        values=np.asarray(values),
        errors=np.asarray(errors),
        status=status,
        steps=steps[rows],
        rms=np.array([it["rms"] for it in items]),
        start=best,
        undetermined=undetermined,
        items=items,
        seconds=max(seconds - compile_seconds, 0.0),
        compile_seconds=compile_seconds,
        devices=ndev,
        rounds=rounds,
    )
