"""What a fit reports: values and standard errors, what the images cannot determine,
parameters on their bounds, and the verdict on misfit (``_verdict``).

:class:`FitResult` is one item's result, for ``ds.fit`` and for each item of
``ds.fit_batch`` alike; :func:`_report` builds it from the residuals and Jacobian at the
optimum.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._params import Param, initial, inject, lower_bound, split
from ._problem import View, _Problem
from ._scene import Scene, cast
from ._status import status_name
from ._verdict import sentence as verdict_sentence
from ._verdict import verdict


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

    def summary(self) -> str:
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


def _fmt(v: Any) -> str:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    text = ", ".join("undetermined" if not np.isfinite(x) else f"{x:.6g}" for x in a)
    return text if a.size == 1 else f"[{text}]"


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
    start: np.ndarray | None = None,
) -> FitResult:
    """The result of one item's fit. ``r`` and ``J``: residuals and Jacobian (natural
    parameters) at ``theta``; ``scenes``: also build the fitted scenes (a batch item
    goes without: its ``scene`` is the first view's template, ``scenes`` empty);
    ``start``: the values reported where the solve gives none (not finite, or no pixel
    carries information), by default the first view's."""
    theta = np.asarray(theta, dtype=np.float64)
    start = np.asarray(
        initial(views[0].scene, params) if start is None else start, dtype=np.float64
    )
    used = np.concatenate([np.asarray(v.sqrt_w).reshape(-1) > 0 for v in problem.views])
    images = _residual_images(problem, r)
    r, J = r[used], J[used]
    n, p = J.shape
    status = status_name(result)
    finite = bool(np.all(np.isfinite(theta)) and np.all(np.isfinite(J)) and np.all(np.isfinite(r)))
    if not finite:  # never hand back NaN: report the start instead
        theta = start
        J = np.nan_to_num(J)
        r = np.nan_to_num(r)
        status = "nonfinite" if status == "successful" else status
    if n == 0:
        status = "no_information"
        theta = start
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
