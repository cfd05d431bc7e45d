"""What a fit reports: values and standard errors, what the images cannot determine,
parameters on their bounds, and the verdict on misfit (``_verdict``).

:class:`FitResult` is one item's result, for ``ds.fit`` and for each item of
``ds.fit_batch`` alike. :func:`summarize` reduces the residuals and Jacobian at the
optimum in JAX (vmapped over a batch's items); :func:`report` builds the results from
those reductions, for a single fit and a batch with the same code.

Mutation testing (``tests/mutation_report.md``) covers the numerics here; the functions
marked ``# pragma: no mutate block`` build sentences, tables and JSON and are left out.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._export import exportable, register
from ._params import Param, inject_values, lower_bound, split
from ._problem import Tangents, View, _Problem, tangents, triangular_factor
from ._scene import Scene
from ._status import status_name
from ._verdict import moran_from_sums, moran_sums, verdict
from ._verdict import sentence as verdict_sentence
from ._xla import materialized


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
    it is False. ``report`` says all this in sentences. ``seconds``: the wall time of
    the solve in this call, compilation included on a first call; ``compile_seconds``:
    JAX's compile events within it (for a batch item, both its share of the batch's).
    ``scenes`` are the views' scenes with the fitted values and ``scene`` the first of
    them (for a batch item: no scenes, and ``scene`` is the first view's template),
    built when first read: a caller who reads only the numbers does not wait for them.
    """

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
    _make_scenes: Callable[[], list[Scene]] = dataclasses.field(
        default=list, repr=False, compare=False
    )
    _template: Scene | None = dataclasses.field(default=None, repr=False, compare=False)

    @functools.cached_property
    def scenes(self) -> list[Scene]:
        return self._make_scenes()

    @property
    def scene(self) -> Scene:
        scenes = self.scenes
        return scenes[0] if scenes else self._template

    def to_json(self) -> dict:  # pragma: no mutate block
        """The ``diffshade fit --json`` object (an undetermined standard error is null)."""
        plain = json_value
        return {
            "params": {k: plain(v) for k, v in self.params.items()},
            "stderr": {k: plain(v) for k, v in self.stderr.items()},
            "status": self.status,
            "converged": self.converged,
            "steps": self.steps,
            "rms": self.rms if math.isfinite(self.rms) else None,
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

    def summary(self) -> str:  # pragma: no mutate block
        """A readable table: value and standard error per parameter, then the status."""
        lines = [f"{'parameter':34s} {'value':>26s} {'std. error':>26s}"]
        for name in self.params:
            err = "at its bound" if name in self.at_bound else _fmt(self.stderr[name])
            lines.append(f"{name:34s} {_fmt(self.params[name]):>26s} {err:>26s}")
        lines.append(
            f"status {self.status} after {self.steps} steps ({self.method}); residual RMS "
            f"{self.rms:.3g} over {self.residuals} samples; noise {self.noise:.3g} "
            f"({self.noise_source}); {1e3 * self.seconds:.2f} ms (compile "
            f"{self.compile_seconds:.2f} s)"
        )
        lines += [f"note: {r}" for r in self.report]
        return "\n".join(lines)


def _fmt(v: Any) -> str:  # pragma: no mutate block
    a = np.atleast_1d(np.asarray(v, dtype=float))
    text = ", ".join("undetermined" if not np.isfinite(x) else f"{x:.6g}" for x in a)
    return text if a.size == 1 else f"[{text}]"


def json_value(v: Any) -> Any:  # pragma: no mutate block
    """A parameter's value or standard error for JSON: a number or a list of numbers, with
    None (null) for what is not finite, such as an undetermined standard error."""
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return float(a) if np.isfinite(a) else None
    return [float(x) if np.isfinite(x) else None for x in a]


def by_name(params: Sequence[Param], flat: Any) -> dict[str, Any]:  # pragma: no mutate block
    """Flat parameter values (or standard errors) by name: a float for a scalar, a list
    for a color or a position."""
    return {
        q.name: float(v[0]) if q.size == 1 else np.asarray(v).tolist()
        for q, v in zip(params, split(params, flat), strict=True)
    }


@register
class Summary(NamedTuple):
    """What the report reads of an optimum, reduced in JAX (one program, vmapped over
    the items of a batch): the samples used, the residual sum of squares, whether the
    residuals and Jacobian are finite where used, the ``(p, p)`` triangular factor of
    the Jacobian's QR (natural parameters; it has the Jacobian's singular values and
    right singular vectors) and Moran's sums (``_verdict.moran_sums``, added over views)."""

    n: jax.Array
    rss: jax.Array
    finite: jax.Array
    R: jax.Array
    moran: jax.Array


def summarize(
    theta: jax.Array, problem: _Problem, materialize: bool = True, given: Tangents | None = None
) -> Summary:
    """The :class:`Summary` of ``problem`` at ``theta`` (traceable). ``materialize``:
    see below (off under ``vmap``, which turns the conditional into a select).
    ``given``: the residuals and tangents there, where a solve already has them
    (``_lean.tangents_at``); otherwise computed here."""
    # The residuals and their tangents (``_problem.tangents``: the Jacobian's columns
    # without forming it), computed once and read by the checks, the QR and Moran's
    # gathers (``materialized``; the weights are never negative, checked when the view
    # is made, so the flag is true): at 128x128 the summary in 1.2-1.4 ms instead of
    # 2.4-3.0 with the Jacobian formed and fused into each of its consumers.
    t = tangents(theta, problem) if given is None else given
    r, T = t.r, t.T
    flag = problem.views[0].sqrt_w.reshape(-1)[0] >= 0 if materialize else None
    if flag is not None:
        r, T = materialized((r, T), flag)
    used = jnp.concatenate([(v.sqrt_w > 0).reshape(-1) for v in problem.views])
    # A row of J holds tangents of its own channel only, so it is finite where they are.
    rows_finite = jnp.isfinite(r) & jnp.all(jnp.isfinite(T), axis=1)
    finite = jnp.all(rows_finite | ~used) & jnp.all(jnp.isfinite(theta))
    ok = used & rows_finite
    r = jnp.where(ok, r, 0)
    R = triangular_factor(jnp.where(ok[:, None], T, 0), t.columns, t.channels)
    count = jnp.sum(ok)
    mean = jnp.sum(r) / jnp.maximum(count, 1)
    sums = jnp.zeros(5, r.dtype)
    k = 0
    for v in problem.views:
        rows, c = v.target.shape
        z = (r[k : k + rows * c] - mean).reshape(rows, c)
        on = ok[k : k + rows * c].reshape(rows, c)
        k += rows * c
        sums = sums + moran_sums(z, on, v.nb, flag)
    return Summary(count, jnp.sum(r * r), finite, R, sums)


_summarize = exportable(summarize)


def _target_eps(problem: _Problem) -> float:
    return float(np.finfo(problem.views[0].target.dtype).eps)


def uncertainty(
    owners: Sequence[str],
    s: np.ndarray,
    Vt: np.ndarray,
    scale: np.ndarray,
    sigma: np.ndarray,
    tolerance: float,
    target_eps: float,
) -> dict:
    """Standard errors, correlations and undetermined groups of G items at once, from
    the singular values ``s`` ``(G, k)`` and right singular vectors ``Vt`` ``(G, k, k)``
    of each item's Jacobian with columns scaled by ``scale`` ``(G, k)`` (the parameters'
    sizes); ``owners`` names the parameter of each of the k columns; ``sigma`` the noise
    per item (never below the data's floor, hence never below the quantization). A
    direction is undetermined when it is numerically singular, or when ``sigma / s >
    tolerance`` (its relative standard error exceeds the tolerance); its parameters get
    an infinite standard error."""
    G, k = s.shape
    smax = s[:, :1] if k else np.zeros((G, 1))
    eps = np.finfo(np.float64).eps
    singular = (s <= smax * max(1e3 * eps, 10 * target_eps)) | (smax <= 0)
    uncertain = sigma[:, None] / np.maximum(s, 1e-300) > tolerance
    bad = singular | uncertain
    inv = np.divide(1.0, s * s, out=np.zeros_like(s), where=~bad & (s > 0))
    with np.errstate(over="ignore", invalid="ignore"):  # a fit that ran off to huge values
        cov = np.einsum("gki,gk,gkj->gij", Vt, inv, Vt)
        cov = cov * (scale[:, :, None] * scale[:, None, :]) * (sigma**2)[:, None, None]
    cov[~np.isfinite(cov)] = np.inf
    err = np.sqrt(np.maximum(np.einsum("gii->gi", cov), 0))
    order = {name: i for i, name in enumerate(dict.fromkeys(owners))}
    undetermined: list[list[list[str]]] = []
    for g in range(G):
        groups: list[set[str]] = []
        for d in np.flatnonzero(bad[g]):
            v = np.abs(Vt[g, d])
            picked = np.flatnonzero(v >= 0.2 * v.max())
            err[g, picked] = np.inf
            members = {owners[j] for j in picked}
            for other in [o for o in groups if o & members]:
                members |= other
                groups.remove(other)
            groups.append(members)
        undetermined.append([sorted(m, key=order.__getitem__) for m in groups])
    d = np.sqrt(np.maximum(np.einsum("gii->gi", cov), 1e-300))
    with np.errstate(over="ignore", invalid="ignore"):  # inf / inf where undetermined
        corr = cov / (d[:, :, None] * d[:, None, :])
    corr[~np.isfinite(corr)] = 0.0
    corr[:, np.arange(k), np.arange(k)] = 1.0
    rank = np.sum(~singular, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(s[:, -1] > 0, smax[:, 0] / s[:, -1], np.inf) if k else np.full(G, np.inf)
    return {
        "errors": err,
        "covariance": cov,
        "correlation": corr,
        "undetermined": undetermined,
        "rank": rank,
        "condition_number": cond,
    }


RENDER_ROUNDING = 256


def finite_max(a: np.ndarray) -> float:
    """The largest magnitude among the finite values of ``a`` (0 if there are none),
    without copying them out: from the plain maximum and minimum where they are finite
    (NaN and infinity propagate into them otherwise), else a masked maximum."""
    if a.size == 0:
        return 0.0
    if a.dtype.kind in "ui":  # no infinity, and -min would wrap for unsigned values
        return float(np.max(np.abs(a.astype(np.int64))))
    top = float(max(np.max(a), -np.min(a), 0.0))
    if math.isfinite(top):
        return top
    m = np.abs(a)
    return float(np.max(m, where=np.isfinite(m), initial=0.0))


def rounding_floor(
    images: Sequence[Any],
    quantum: float,
    dtype: Any,
    rtol: float = 0.0,
    tops: Sequence[float | None] | None = None,
) -> float:
    """The residuals' floor: the targets' quantization, or the rounding of a render in
    the targets' and the solve's precision (:data:`RENDER_ROUNDING` units in the last
    place, uniform), or what the solver's relative tolerance ``rtol`` leaves of the
    image, whichever is largest. Residuals below it say nothing about the model.
    ``tops``: each image's :func:`finite_max` where already found (None for an image
    that is not floating-point)."""
    eps = float(np.finfo(dtype).eps)
    top = 1.0
    for k, image in enumerate(images):
        a = np.asarray(image)
        if np.issubdtype(a.dtype, np.floating):
            eps = max(eps, float(np.finfo(a.dtype).eps))
            top = max(top, finite_max(a) if tops is None else tops[k])
    return max(quantum, RENDER_ROUNDING * eps * top / math.sqrt(12), rtol * top)


def _rtol(solver: Any) -> float:  # pragma: no mutate block
    rtol = getattr(solver, "rtol", 0.0)
    return float(rtol) if isinstance(rtol, int | float) else 0.0


@functools.lru_cache(maxsize=64)
def _layout(params: tuple[Param, ...]) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Per fitted number of ``params``: its lower bound, where each parameter's numbers
    start, each number's parameter and component names (the same for every fit of
    these parameters)."""
    lower = np.array([lower_bound(q) for q in params for _ in range(q.size)])
    starts = np.cumsum([0] + [q.size for q in params[:-1]])
    lower.flags.writeable = starts.flags.writeable = False
    owners = [q.name for q in params for _ in q.components]
    return lower, starts, owners, [c for q in params for c in q.components]


def at_bound(params: Sequence[Param], theta: np.ndarray) -> tuple[np.ndarray, list[list[str]]]:
    """Which fitted numbers sit exactly on their lower bound (0), ``(B, p)`` for values
    ``theta`` ``(B, p)``, and per item the names of the parameters all of whose numbers
    do."""
    lower, starts, _, _ = _layout(tuple(params))
    on = theta <= lower
    whole = np.logical_and.reduceat(on, starts, axis=1)
    names = [[params[j].name for j in np.flatnonzero(row)] for row in whole]
    return on, names


# pragma: no mutate block (from here to the end: the results, their sentences)
def report(
    summary: Summary,
    theta: np.ndarray,
    codes: np.ndarray,
    steps: np.ndarray,
    fell_back: np.ndarray,
    start: np.ndarray,
    *,
    views: list[View],
    params: tuple[Param, ...],
    separable: bool,
    noise: float | None,
    floor: float,
    tolerance: float,
    target_eps: float,
    seconds: float,
    compile_seconds: float,
    scenes: bool = True,
) -> list[FitResult]:
    """The results of B items' fits, the same code for ``ds.fit`` (B = 1) and each item
    of ``ds.fit_batch``. ``summary``: each item's :class:`Summary` at its ``theta``
    (NumPy, leading axis B); ``codes``, ``steps``, ``fell_back``: the solve's; ``start``:
    the values reported where the solve gives none (not finite, or no pixel carries
    information); ``scenes``: also build the fitted scenes (a batch item goes without:
    its ``scene`` is the first view's template, ``scenes`` empty)."""
    theta = np.asarray(theta, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    B, p = theta.shape
    n = np.asarray(summary.n).astype(np.int64)
    rss = np.asarray(summary.rss, dtype=np.float64)
    finite = np.asarray(summary.finite, bool) & np.all(np.isfinite(theta), axis=1)
    status = [status_name(int(c)) for c in codes]
    for i in np.flatnonzero(~finite):  # never hand back NaN: report the start instead
        status[i] = "nonfinite" if status[i] == "successful" else status[i]
    for i in np.flatnonzero(n == 0):
        status[i] = "no_information"
    theta = np.where((finite & (n > 0))[:, None], theta, start)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.where(n > 0, np.sqrt(rss / np.maximum(n, 1)), np.nan)
    # Numbers on their bound are fixed there: the rest is fitted (and uncertain) given them.
    bound, bound_names = at_bound(params, theta)
    bound[n == 0] = False
    bound_names = [[] if n[i] == 0 else names for i, names in enumerate(bound_names)]
    inner = ~bound
    dof = np.maximum(n - np.sum(inner, axis=1), 1)
    # The noise behind the standard errors is never below the data's floor (their
    # rounding: 8-bit steps, or a float32 render's error): residuals smaller than that
    # are the rounding of a smooth image, not independent noise.
    if noise is not None:
        sigma = np.full(B, math.hypot(float(noise), floor))
        sources = ["given"] * B
    else:
        estimate = np.where(n > 0, np.sqrt(rss / dof), 0.0)
        sigma = np.maximum(estimate, floor)
        sources = ["residuals" if e >= floor else "the data's floor" for e in estimate]
    scale = np.maximum(np.abs(theta), 1e-3)
    Rs = np.asarray(summary.R, dtype=np.float64) * scale[:, None, :]
    _, _, owners_all, comp_names = _layout(tuple(params))
    err = np.full((B, p), np.inf)
    cov = np.zeros((B, p, p))
    corr = np.repeat(np.eye(p)[None], B, axis=0)
    s_all: list[np.ndarray] = [np.zeros(0)] * B
    undetermined: list[list[list[str]]] = [[] for _ in range(B)]
    rank = np.zeros(B, np.int64)
    cond = np.full(B, np.inf)
    # The items that hold the same numbers on their bounds share one batched SVD.
    if B == 1:  # one item (ds.fit): one group, without np.unique's sort
        patterns, group_of = inner, np.zeros(1, np.int64)
    else:
        patterns, group_of = np.unique(inner, axis=0, return_inverse=True)
    for g, keep in enumerate(patterns):
        idx = np.flatnonzero(group_of.reshape(-1) == g)
        cols = np.flatnonzero(keep)
        k = len(cols)
        sub = Rs[idx][:, :, cols]
        if k:
            # The singular values and vectors of the scaled Jacobian from its R factor.
            _, s, Vt = np.linalg.svd(sub, full_matrices=False)
        else:
            s, Vt = np.zeros((len(idx), 0)), np.zeros((len(idx), 0, 0))
        empty = (n[idx] == 0) | ~np.any(sub != 0, axis=(1, 2))
        s[empty] = 0.0
        Vt[empty] = np.eye(k)
        owners = [owners_all[j] for j in cols]
        u = uncertainty(owners, s, Vt, scale[idx][:, cols], sigma[idx], tolerance, target_eps)
        if k == p and len(idx) == B:  # every item, every number (a plain ds.fit)
            err[:], cov[:], corr[:] = u["errors"], u["covariance"], u["correlation"]
        else:
            err[np.ix_(idx, cols)] = u["errors"]
            cov[np.ix_(idx, cols, cols)] = u["covariance"]
            corr[np.ix_(idx, cols, cols)] = u["correlation"]
        rank[idx] = u["rank"]
        cond[idx] = u["condition_number"]
        for j, i in enumerate(idx):
            s_all[i] = s[j]
            undetermined[i] = u["undetermined"][j]
    method = "separable" if separable else "plain"
    results = []
    for i in range(B):
        correlation = moran_from_sums(summary.moran[i])
        misfit, quality = verdict(
            float(rss[i]),
            int(n[i]),
            int(n[i] - rank[i]),
            float(noise) if noise is not None else None,
            floor,
            correlation,
        )
        lines = []
        if n[i] == 0:
            lines.append(
                "no pixel carries information: every covered pixel is saturated, "
                "masked or not finite in the targets; the values are the start"
            )
        if misfit:
            lines.append(verdict_sentence(quality, noise is not None))
        lines += [f"{name} is 0 at its bound: {_absent(name)}" for name in bound_names[i]]
        lines += [_explain(g, len(views), bound_names[i]) for g in undetermined[i]]
        if fell_back[i]:
            lines.append(
                "the closed-form colors did not hold here (the clamp is active on pixels "
                "used), so the plain solve over all parameters finished"
            )
        th = theta[i]
        results.append(
            FitResult(
                _make_scenes=functools.partial(
                    _fitted_scenes, [v.scene for v in views] if scenes else [], params, th
                ),
                _template=views[0].scene,
                params=by_name(params, th),
                stderr=by_name(params, err[i]),
                components=list(comp_names),
                values=th,
                errors=err[i],
                covariance=cov[i],
                correlation=corr[i],
                status=status[i],
                converged=status[i] == "successful",
                steps=int(steps[i]),
                rms=float(rms[i]),
                residuals=int(n[i]),
                noise=float(sigma[i]),
                noise_source=sources[i],
                rank=int(rank[i]),
                condition_number=float(cond[i]),
                singular_values=s_all[i],
                undetermined=undetermined[i],
                at_bound=bound_names[i],
                misfit=misfit,
                fit_quality=quality,
                report=lines,
                method="separable, then plain" if separable and fell_back[i] else method,
                seconds=seconds,
                compile_seconds=compile_seconds,
            )
        )
    return results


def _fitted_scenes(scenes: Sequence[Scene], params: Sequence[Param], th: np.ndarray) -> list:
    """The views' ``scenes`` with the fitted values ``th`` (:attr:`FitResult.scenes`;
    the targets are not kept for it)."""
    dtype = jax.dtypes.canonicalize_dtype(th.dtype)
    return [inject_values(sc, params, th, dtype) for sc in scenes]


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
