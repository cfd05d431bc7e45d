"""Model selection: fit the smallest lighting model that the images need.

``select_model(views, candidates)`` fits each candidate model (a set of free parameters,
with the terms it does not have switched off) to the same views and scores every fit
with an information criterion: the misfit, measured against the noise, plus a penalty
per fitted number. The lowest score wins; the penalty keeps a model from winning by
fitting the noise with parameters the images do not need.

**Candidates.** ``candidates`` is an ordered mapping from a name to a
:class:`Candidate` (free parameter names and the terms switched off) or to a plain list
of free parameter names. For plain lists, a term is switched off in a candidate when
its parameters are free in some other candidate but not in this one; a term free in no
candidate keeps the views' values (it is known, not selected). The default,
:data:`NESTED`, is the chain of ``data_synth``'s ``nested`` preset:

===========================================  ==========================================
``ambient+diffuse``                          ``material.ambient``, ``material.diffuse``
``ambient+diffuse+specular``                 ``+ material.specular``, ``material.shininess``
``ambient+diffuse+specular+attenuation``     ``+ lights[0].linear_attenuation``,
                                             ``lights[0].quadratic_attenuation``
``ambient+diffuse+specular+attenuation+spot``  ``+ lights[0].spot_exponent``
===========================================  ==========================================

Light colors, light positions, the global ambient and ``constant_attenuation`` (k_c)
stay at the views' values in these candidates.

**Terms** (:data:`TERMS`) and how one is switched off in every view's scene:
``ambient``, ``diffuse``, ``emission``, ``specular``: that material color set to 0
(alpha kept; the shininess then has no effect); ``lights[i].attenuation``: k_l = k_q = 0
(k_c kept, or 1 if it is 0); ``lights[i].spot``: the light rebuilt with spot cutoff 180
(no cone; ``spot_cutoff`` is a static field) and exponent 0. So the views should hold the
structure of the largest candidate: a spotlight's cone (cutoff and direction), a
positional light for attenuation. A candidate whose free parameter cannot have an effect
in the views (the attenuation of a directional light, the exponent of a light without a
cone) is skipped with that reason.

**Starts.** Each free parameter starts at the views' value (``start="scene"``), except
where that value is the off value of its term (a color of 0, k_l or k_q of 0, a spot
exponent of 0, a shininess of 0): then it starts at :data:`DEFAULT_STARTS` (specular 0.5,
shininess 20, k_l 0.1, k_q 0.05, exponent 2, ...). ``start="defaults"`` starts every
parameter that has a default there, whatever the views hold (use it when the views'
values are placeholders, or the truth). ``starts`` adds further starting values for
parameters (default: shininess also from 2: a broad highlight on a saturating image can
leave Levenberg-Marquardt from 20 on a wrong, very narrow highlight); each candidate
holding such a parameter is fitted from every start (one at a time, the others at their
start) and the fit with the lowest residual sum of squares is kept; with a known noise,
a first fit whose chi-squared per residual is already within 4 standard deviations of 1
(``chi2 / n <= 1 + 4 sqrt(2 / n)``) is kept without trying the others.

**Scores.** With ``n`` residuals (covered pixels times channels, saturated ones left
out as by :func:`diffshade.fit`), ``k`` fitted numbers (an RGB color counts 3) and RSS
the fit's (weighted) residual sum of squares:

- known noise (``noise=sigma``): ``BIC = RSS / sigma^2 + k ln n`` (``AIC``: ``+ 2 k``),
  i.e. chi-squared plus the penalty;
- unknown noise (``noise=None``): the Gaussian likelihood with sigma profiled out,
  ``BIC = n ln(RSS / n) + k ln n`` (``AIC``: ``+ 2 k``).

RSS is floored at ``n q^2``, with q the residuals' floor of the fits' verdict (the
targets' quantization, 1/255/sqrt(12) for 8-bit images; the rounding of a render in
the targets' precision; the solver's tolerance), so noise-free images do not rank
exact fits by rounding error. BIC is the default: its penalty grows with ``n``, so a candidate with
``m`` needless numbers wins only if fitting the noise lowers chi-squared by more than
``m ln n`` (ln n is about 7 for a 32x32 RGB sphere, 8.4 at 64x64): for one needless
number P(chi2_1 > 7) is under 1%, for two P(chi2_2 > 14) about 0.1% (less where the
number sits at a bound, as a needless color at 0 does), while AIC's 2 per number lets
the noise win P(chi2_1 > 2) = 16% of the time for one. A term that matters visibly
raises chi-squared by far more than either penalty. Measured on ``data_synth``'s
``nested`` preset (``experiments/model_selection.py``: 240 samples, 64x64, sigma 0.01):
BIC picks the generating model in 240 of 240, AIC in 234 (its 6 errors add specular
to ambient+diffuse).

**The verdict.** A candidate whose fit is a misfit (the model does not explain the
images: see :class:`diffshade.FitResult`) is never chosen over one that is not; when
every candidate misfits, the criterion decides among them, and ``Selection.explained``
is False with a sentence in the report.

**Ties and failures.** The lowest score wins; scores within 1e-9 (relative) of each
other tie, and a tie goes to the candidate with fewer fitted numbers, then to the
earlier one in ``candidates``. A candidate whose fit raises, whose residuals or values
are not finite, or whose status is ``nonfinite``, is skipped and listed in
``Selection.skipped`` with the reason; one that stops at the step limit is still scored
(its RSS is an upper bound on its best) and noted in ``Selection.report``. If every
candidate is skipped, ``RuntimeError`` says why. Bad candidates (unknown names, empty
lists, unknown terms) are ``ValueError`` before any fit.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._fit import _as_views, _quantum, default_solver, fit
from ._params import START_VALUES, get_leaf, parse, put_number, resolve, start_value
from ._problem import View
from ._report import FitResult, _rtol, rounding_floor
from ._scene import Light, Scene, on_host

CRITERIA = ("bic", "aic")

MATERIAL_TERMS = {
    "material.ambient": "ambient",
    "material.diffuse": "diffuse",
    "material.emission": "emission",
    "material.specular": "specular",
    "material.shininess": "specular",
}
_LIGHT_TERMS = {
    "constant_attenuation": "attenuation",
    "linear_attenuation": "attenuation",
    "quadratic_attenuation": "attenuation",
    "spot_exponent": "spot",
}
_TERM = re.compile(r"^(ambient|diffuse|emission|specular|lights\[(\d+)\]\.(attenuation|spot))$")
TERMS = (
    "ambient",
    "diffuse",
    "emission",
    "specular",
    "lights[i].attenuation",
    "lights[i].spot",
)
"""The terms a candidate can leave out (``i`` a light index)."""

DEFAULT_STARTS = START_VALUES
"""Starting values where the views hold a term's off value: ``_params``'s one table."""

DEFAULT_EXTRA_STARTS: dict[str, tuple[float, ...]] = {"material.shininess": (2.0,)}

TIE = 1e-9


class Candidate(NamedTuple):
    """One candidate model: its free parameter names, and the terms (see :data:`TERMS`)
    switched off in the scenes it fits."""

    free: tuple[str, ...]
    off: tuple[str, ...] = ()


def _nested() -> dict[str, Candidate]:
    groups = {
        "ambient": ("material.ambient",),
        "diffuse": ("material.diffuse",),
        "specular": ("material.specular", "material.shininess"),
        "attenuation": ("lights[0].linear_attenuation", "lights[0].quadratic_attenuation"),
        "spot": ("lights[0].spot_exponent",),
    }
    term_names = {"specular": "specular", "attenuation": "lights[0].attenuation"}
    term_names["spot"] = "lights[0].spot"
    order = ["ambient", "diffuse", "specular", "attenuation", "spot"]
    out = {}
    for last in range(2, len(order) + 1):
        present = order[:last]
        free = tuple(p for t in present for p in groups[t])
        off = tuple(term_names[t] for t in order[last:])
        out["+".join(present)] = Candidate(free, off)
    return out


NESTED: dict[str, Candidate] = _nested()
"""The default candidates: the nested chain of ``data_synth``'s ``nested`` preset."""


@dataclasses.dataclass
class Selection:
    """The chosen candidate ``name`` and its ``fit``; every scored candidate's ``scores``
    (lower is better) and ``fits``; ``criterion`` as a formula (e.g. ``"BIC = RSS /
    sigma^2 + k ln n (sigma = 0.01)"``).

    Also: ``candidates`` (name -> :class:`Candidate`, with the inferred ``off`` terms),
    ``k`` (name -> fitted numbers), ``rss`` (name -> residual sum of squares), ``n``
    (residuals per fit), ``skipped`` (name -> reason), ``report`` (sentences),
    ``explained`` (whether some candidate's fit is not a misfit: a misfitting candidate
    is never chosen over one that is not; when all misfit, the criterion decides).
    """

    name: str
    fit: FitResult
    scores: dict[str, float]
    fits: dict[str, FitResult]
    criterion: str
    candidates: dict[str, Candidate] = dataclasses.field(default_factory=dict)
    k: dict[str, int] = dataclasses.field(default_factory=dict)
    rss: dict[str, float] = dataclasses.field(default_factory=dict)
    n: int = 0
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)
    report: list[str] = dataclasses.field(default_factory=list)
    explained: bool = True

    def summary(self) -> str:
        """A table of the candidates (score, k, RSS, status), then the report."""
        lines = [f"{'candidate':46s} {'score':>14s} {'k':>4s} {'RSS':>12s}  status"]
        for name in self.candidates:
            if name in self.scores:
                f = self.fits[name]
                mark = " <-" if name == self.name else ""
                lines.append(
                    f"{name:46s} {self.scores[name]:14.6g} {self.k[name]:4d} "
                    f"{self.rss[name]:12.6g}  {f.status}{mark}"
                )
            else:
                lines.append(f"{name:46s} {'skipped':>14s}  {self.skipped.get(name, '')}")
        lines.append(f"criterion: {self.criterion}; n = {self.n}")
        lines += [f"note: {r}" for r in self.report]
        return "\n".join(lines)


# ------------------------------------------------------------------------ candidates


def term_of(name: str) -> str | None:
    """The term a free parameter belongs to (``"specular"``, ``"lights[0].spot"``, ...),
    or None for parameters that are never switched off (light colors and positions, the
    global ambient)."""
    if name in MATERIAL_TERMS:
        return MATERIAL_TERMS[name]
    parsed = parse(name)
    if parsed is not None and parsed.owner == "lights" and parsed.key in _LIGHT_TERMS:
        return f"lights[{parsed.index}].{_LIGHT_TERMS[parsed.key]}"
    return None


def _names(free: Any, where: str) -> tuple[str, ...]:
    if isinstance(free, str):
        names = [n.strip() for n in free.split(",") if n.strip()]
    elif isinstance(free, Sequence) and all(isinstance(n, str) for n in free):
        names = list(free)
    else:
        raise ValueError(f"{where}: expected parameter names (a list of strings), got {free!r}")
    if not names:
        raise ValueError(f"{where}: no free parameters")
    return tuple(names)


def resolve_candidates(candidates: Any, scene: Scene) -> dict[str, Candidate]:
    """Check ``candidates`` against ``scene`` (names, terms, light indices) and return
    them as :class:`Candidate` s, with the ``off`` terms of plain lists inferred."""
    if candidates is None:
        candidates = NESTED
    if not isinstance(candidates, Mapping) or not candidates:
        raise ValueError(
            "candidates: expected a non-empty mapping name -> free parameter names "
            f"(or Candidate), got {candidates!r}"
        )
    given: dict[str, tuple[tuple[str, ...], tuple[str, ...] | None]] = {}
    for name, c in candidates.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"candidates: names must be non-empty strings, got {name!r}")
        where = f"candidates[{name!r}]"
        if isinstance(c, Candidate):
            off = c.off if not isinstance(c.off, str) else (c.off,)
            given[name] = (_names(c.free, where), tuple(off))
        else:
            given[name] = (_names(c, where), None)
        try:
            resolve(scene, list(given[name][0]))
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    all_terms = {t for free, _ in given.values() for p in free if (t := term_of(p))}
    out = {}
    for name, (free, off) in given.items():
        mine = {t for p in free if (t := term_of(p))}
        if off is None:
            off = tuple(sorted(all_terms - mine))
        for t in off:
            m = _TERM.match(t) if isinstance(t, str) else None
            if m is None:
                raise ValueError(
                    f"candidates[{name!r}].off: {t!r} is not a term; terms are {', '.join(TERMS)}"
                )
            if m.group(2) is not None and int(m.group(2)) >= len(scene.lights):
                raise ValueError(
                    f"candidates[{name!r}].off: {t!r} names a light the scene does not have "
                    f"({len(scene.lights)} lights)"
                )
            if t in mine:
                raise ValueError(
                    f"candidates[{name!r}]: term {t!r} is both switched off and free "
                    f"({', '.join(p for p in free if term_of(p) == t)})"
                )
        out[name] = Candidate(free, tuple(off))
    return out


def _rebuild_light(light: Light, **changes: Any) -> Light:
    fields = {k: getattr(light, k) for k in Light.keys}
    fields.update(changes)
    return Light(**fields, positional=light.positional)


def switch_off(scene: Scene, terms: Sequence[str]) -> Scene:
    """``scene`` with ``terms`` switched off (see the module docstring)."""
    for t in terms:
        m = _TERM.match(t)
        if m is None:
            raise ValueError(f"{t!r} is not a term; terms are {', '.join(TERMS)}")
        if m.group(2) is None:
            leaf = getattr(scene.material, t)
            value = on_host(_without_color, leaf)
            scene = eqx.tree_at(lambda s, t=t: getattr(s.material, t), scene, value)
            continue
        i, what = int(m.group(2)), m.group(3)
        light = scene.lights[i]
        if what == "attenuation":
            kc = on_host(
                lambda xp, k: xp.where(k > 0, k, xp.ones_like(k)), light.constant_attenuation
            )
            zero = on_host(lambda xp, k: xp.zeros_like(k), light.linear_attenuation)
            new = _rebuild_light(
                light, constant_attenuation=kc, linear_attenuation=zero, quadratic_attenuation=zero
            )
        else:
            new = _rebuild_light(
                light,
                spot_cutoff=180.0,
                spot_exponent=on_host(lambda xp, e: xp.zeros_like(e), light.spot_exponent),
            )
        lights = tuple(new if j == i else x for j, x in enumerate(scene.lights))
        scene = eqx.tree_at(lambda s: s.lights, scene, lights)
    return scene


def _without_color(xp: Any, leaf: Any) -> Any:
    """A material color switched off: RGB 0 (alpha kept), or a gray 0."""
    if leaf.ndim == 1 and leaf.shape[0] >= 3:
        return xp.concatenate([xp.zeros_like(leaf[:3]), leaf[3:]])
    return leaf * 0


def with_starts(scene: Scene, free: Sequence[str], start: str = "scene") -> Scene:
    """``scene`` with the start values of ``free`` as :func:`select_model` uses them."""
    for name in free:
        default = start_value(name)
        if default is None:
            continue
        leaf = np.asarray(get_leaf(scene, name), dtype=float)
        values = leaf[:3] if leaf.ndim == 1 and leaf.shape[0] == 4 else leaf
        if start == "defaults" or not np.any(values != 0):
            scene = put_number(scene, name, default)
    return scene


def _void_reason(c: Candidate, scene: Scene) -> str | None:
    """Why a free parameter of ``c`` cannot affect the views, or None."""
    for p in c.free:
        t = term_of(p)
        m = re.match(r"^lights\[(\d+)\]\.(attenuation|spot)$", t or "")
        if not m:
            continue
        light = scene.lights[int(m.group(1))]
        if m.group(2) == "attenuation" and not light.positional:
            return f"{p} has no effect: lights[{m.group(1)}] is directional"
        if m.group(2) == "spot" and light.spot_cutoff == 180.0:
            return f"{p} has no effect: lights[{m.group(1)}] has no spot cone (cutoff 180)"
    return None


# --------------------------------------------------------------------------- scores


def score(rss: float, n: int, k: int, noise: float | None = None, criterion: str = "bic") -> float:
    """The information criterion of a fit with residual sum of squares ``rss`` over
    ``n`` residuals and ``k`` fitted numbers (see the module docstring)."""
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    penalty = k * math.log(n) if criterion == "bic" else 2.0 * k
    if noise is not None:
        return rss / noise**2 + penalty
    return n * math.log(rss / n) + penalty


def criterion_text(noise: float | None, criterion: str) -> str:
    penalty = "k ln n" if criterion == "bic" else "2 k"
    if noise is None:
        return f"{criterion.upper()} = n ln(RSS / n) + {penalty} (noise unknown)"
    return f"{criterion.upper()} = RSS / sigma^2 + {penalty} (sigma = {noise:g})"


def _floor(views: list[View], fit_kwargs: dict) -> float:
    """The residuals' floor, as the fits' verdict takes it: the largest quantization of
    the views' targets, the rounding of a render in their precision, the solver's
    tolerance (see ``diffshade._report.rounding_floor``)."""
    out = 0.0
    for v in views:
        image = np.asarray(v.image)
        is_8bit = image.dtype == np.uint8
        values = image.astype(np.float64) / (255.0 if is_8bit else 1.0)
        out = max(out, _quantum(values, is_8bit, v.image))
    dtype = fit_kwargs.get("dtype") or jnp.result_type(float)
    solver = fit_kwargs.get("solver") or default_solver(dtype)
    return rounding_floor([v.image for v in views], out, dtype, _rtol(solver))


# --------------------------------------------------------------------------- select


def _fit_candidate(
    views: list[View],
    c: Candidate,
    start: str,
    starts: Mapping[str, Sequence[float]],
    noise: float | None,
    fit_kwargs: dict,
) -> FitResult:
    prepared = []
    for v in views:
        scene = with_starts(switch_off(v.scene, c.off), c.free, start)
        prepared.append(View(scene, v.image, v.weight))
    tries = [prepared]
    for name, values in starts.items():
        if name not in c.free:
            continue
        for value in values:
            tries.append(
                [View(put_number(v.scene, name, value), v.image, v.weight) for v in prepared]
            )
    results = [fit(tries[0], list(c.free), noise=noise, **fit_kwargs)]
    for t in tries[1:]:
        if _within_noise(results[0], noise):
            break
        results.append(fit(t, list(c.free), noise=noise, **fit_kwargs))
    usable = [f for f in results if _usable(f)]
    return min(usable, key=lambda f: f.rms) if usable else results[0]


def _within_noise(f: FitResult, noise: float | None) -> bool:
    """Whether a fit already explains the images to the known noise level (chi-squared
    per residual within 4 standard deviations of 1), so other starts cannot do better."""
    if noise is None or not _usable(f):
        return False
    n = f.residuals
    return f.rms**2 / noise**2 <= 1.0 + 4.0 * math.sqrt(2.0 / n)


def _usable(f: FitResult) -> bool:
    return bool(
        math.isfinite(f.rms)
        and np.all(np.isfinite(f.values))
        and f.status != "nonfinite"
        and f.residuals > 0
    )


def _check_starts(starts: Any, scene: Scene) -> None:
    if not isinstance(starts, Mapping):
        raise ValueError(f"starts: expected a mapping name -> start values, got {starts!r}")
    for name, values in starts.items():
        try:
            (p,) = resolve(scene, [name])
        except ValueError as e:
            raise ValueError(f"starts: {e}") from None
        v = np.asarray(values, dtype=float) if isinstance(values, Sequence) else np.array([np.nan])
        if p.kind == "position":
            raise ValueError(f"starts[{name!r}]: extra starts are for colors and numbers only")
        if v.ndim != 1 or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(
                f"starts[{name!r}]: expected a list of finite numbers >= 0 (a color's start is "
                f"gray), got {values!r}"
            )


def select_model(
    views: Any,
    candidates: Any = None,
    noise: float | None = None,
    *,
    criterion: str = "bic",
    start: str = "scene",
    starts: Mapping[str, Sequence[float]] | None = None,
    **fit_kwargs: Any,
) -> Selection:
    """Fit each candidate model to ``views`` and pick the one with the lowest score.

    - ``views``: as for :func:`diffshade.fit` (``(scene, image)``, a ``View`` or a list),
      the scenes holding the structure of the largest candidate.
    - ``candidates``: ordered mapping name -> :class:`Candidate` or free parameter names
      (default :data:`NESTED`); see the module docstring for the off terms.
    - ``noise``: the images' noise standard deviation if known (chi-squared scores),
      else None (the profiled Gaussian likelihood). Also passed to each fit.
    - ``criterion``: ``"bic"`` (default) or ``"aic"``.
    - ``start``: ``"scene"`` or ``"defaults"``; ``starts``: extra start values per
      parameter (default :data:`DEFAULT_EXTRA_STARTS`; ``{}`` for one start).
    - ``fit_kwargs``: passed to :func:`diffshade.fit` (``max_steps``, ``tolerance``,
      ``exclude_saturated``, ``solver``, ...).

    Returns a :class:`Selection`. Raises ``ValueError`` for bad candidates or options
    and ``RuntimeError`` when no candidate could be scored.
    """
    views = _as_views(views)
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    if start not in ("scene", "defaults"):
        raise ValueError(f"start must be 'scene' or 'defaults', got {start!r}")
    if noise is not None:
        try:
            sigma = float(noise)
        except (TypeError, ValueError):
            sigma = math.nan
        if not (math.isfinite(sigma) and sigma > 0) or isinstance(noise, bool):
            raise ValueError(f"noise must be a finite number > 0 or None, got {noise!r}")
        noise = sigma
    if "free" in fit_kwargs or "views" in fit_kwargs:
        raise ValueError("select_model: 'free' and 'views' come from the candidates")
    starts = DEFAULT_EXTRA_STARTS if starts is None else starts
    resolved = resolve_candidates(candidates, views[0].scene)
    _check_starts(starts, views[0].scene)
    floor = _floor(views, fit_kwargs)
    fits: dict[str, FitResult] = {}
    skipped: dict[str, str] = {}
    report: list[str] = []
    for name, c in resolved.items():
        reason = _void_reason(c, views[0].scene)
        if reason is not None:
            skipped[name] = reason
            continue
        try:
            f = _fit_candidate(views, c, start, starts, noise, fit_kwargs)
        except Exception as e:  # noqa: BLE001 - a failing candidate is skipped, not fatal
            skipped[name] = f"the fit raised {type(e).__name__}: {e}"
            continue
        if not _usable(f):
            skipped[name] = (
                f"the fit returned non-finite numbers or no residuals (status {f.status})"
            )
            continue
        fits[name] = f
        if not f.converged:
            report.append(f"{name}: the fit stopped with status {f.status}; scored as it stands")
    if not fits:
        why = "; ".join(f"{k}: {v}" for k, v in skipped.items())
        raise RuntimeError(f"select_model: no candidate could be scored ({why})")
    ns = {f.residuals for f in fits.values()}
    if len(ns) > 1:
        report.append(f"the candidates' fits used different numbers of residuals {sorted(ns)}")
    ks = {name: len(f.components) for name, f in fits.items()}
    rss = {name: f.rms**2 * f.residuals for name, f in fits.items()}
    scores = {}
    for name, f in fits.items():
        r = max(rss[name], f.residuals * floor**2, np.finfo(float).tiny)
        scores[name] = score(r, f.residuals, ks[name], noise, criterion)
    order = list(resolved)
    # The verdict first: a candidate that misfits is never chosen over one that does not.
    explaining = [n for n, f in fits.items() if not f.misfit]
    pool = explaining or list(scores)
    best = min(scores[n] for n in pool)
    tied = [n for n in pool if scores[n] - best <= TIE * max(1.0, abs(best))]
    chosen = min(tied, key=lambda n: (ks[n], order.index(n)))
    ranked = sorted(scores, key=lambda n: scores[n])
    runner = next((n for n in ranked if n != chosen), None)
    if runner is not None:
        report.insert(
            0,
            f"chose {chosen} (score {scores[chosen]:.6g}); next {runner} by "
            f"{scores[runner] - scores[chosen]:.3g}",
        )
    else:
        report.insert(0, f"chose {chosen}, the only candidate scored")
    if not explaining:
        report.insert(
            1,
            "no candidate explains these images (every fit is a misfit): the criterion chose "
            "among them",
        )
    else:
        for name in scores:
            if name not in explaining:
                report.append(f"{name}: a misfit (the model does not explain these images)")
    for name, reason in skipped.items():
        report.append(f"skipped {name}: {reason}")
    if fits[chosen].undetermined:
        report.append(
            f"{chosen}: these images leave undetermined: "
            + "; ".join(", ".join(g) for g in fits[chosen].undetermined)
        )
    return Selection(
        name=chosen,
        fit=fits[chosen],
        scores=scores,
        fits=fits,
        criterion=criterion_text(noise, criterion),
        candidates=resolved,
        k=ks,
        rss=rss,
        n=max(ns),
        skipped=skipped,
        report=report,
    )
