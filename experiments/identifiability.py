"""Which parameters does a given set of images determine?

Question: a sphere of one material (ambient, diffuse, specular RGB, shininess) under
one white positional light with k_c = 1 and unknown k_l, k_q, seen in 1 to 5 images
with the light at different distances along one direction, or at one distance from
different directions, with Gaussian noise sigma 0, 0.001, 0.01 or 0.05: what are the
condition number of the fit and the relative standard errors of each parameter, which
parameters does ``ds.fit`` call undetermined, and how many views pin each parameter to
a relative standard error below 1% at sigma 0.01? Also two exact ambiguities: a
light's color against the albedo it lights (``material.diffuse`` and
``lights[0].diffuse`` both free), and the overall scale of (k_c, k_l, k_q) against the
material colors (all three coefficients free).

Method: images rendered in float64 and stored as float32 (as data_synth's EXRs).
"Expected" numbers come from ``ds.fit`` on the noise-free images, starting at the truth,
with the noise sigma given: its standard errors are then sigma times those of the
Jacobian at the truth (sigma 0: the residuals' float32 rounding), and its verdict
(``undetermined``, ``report``) is the one it gives at that noise level. Relative
standard errors are stderr / true value (the largest over RGB), from the full covariance
(refitted with ``tolerance=1e12``: only numerically singular directions left out); the
default-tolerance ones, which leave out every direction ``ds.fit`` calls undetermined,
are kept apart. One noisy draw per case (``default_rng([seed, case, draw, view])``) is
also fitted from the truth, for its actual error and its condition number. Fits with 2
to 5 views use five views, those beyond the count weighted 0, so one compile serves
every count; one view is its own problem, so the fit's report speaks of a single
image. A calibration check compares the expected standard errors with the spread of
fitted values over repeated noise draws.

Answer (64x64 px, seed 0, 20 calibration draws; AMD EPYC 2 cores, JAX 0.10.2; results in
``results/identifiability/``):

- One image does not separate k_l from k_q: at sigma 0.01 their relative standard
  errors are 90% and 120%, and ``ds.fit`` reports them undetermined ("a single light
  distance determines only a combination of linear_attenuation,
  quadratic_attenuation"); the condition number is 1.2e3. Light distances 2, 3, 4, 6, 8
  bring it to 208, 68, 33, 26 and pin k_q to 1% with 5 distances at sigma 0.01 (3 at
  sigma 0.001); k_l stays at 1.6% with 5. Diffuse and specular need 3 distances (one
  image: 10%, as the albedo trades with the attenuation's overall level), shininess 1,
  ambient 5; at sigma 0.05 no parameter gets below 1% within 5 views (table in
  ``findings.md``).
- Moving the light around at one distance (3) does not help: the condition number
  stays at about 2e3 for 1 to 5 directions, k_l, k_q stay undetermined and diffuse and
  specular at 16-37%, since every view sees the same attenuation level.
- A light's color and the albedo it lights are never separated (rank 3 of 6, 1 to 5
  views, sigma 0 and 0.01; "only their product is determined"), nor the overall scale
  of (k_c, k_l, k_q) from the colors (rank 11 of 12; "the light's color and the overall
  scale of its attenuation coefficients trade off").
- The expected standard errors match the spread over 20 noise draws (ratio 0.66-0.98).
  The standard errors ``ds.fit`` itself reports on one image understate the spread of
  diffuse and specular 8-fold: they leave out the k_l, k_q direction it calls
  undetermined, with which those colors trade off.
- Time: 96 s for the whole run (compile 31 s).

Run: ``python experiments/identifiability.py [--size 64] [--seed 0] [--repeats 20]
[--out DIR] [--quick] [--plot-only]``

The run step writes ``parameters.csv`` (one row per sweep, view count, noise level and
parameter), ``fits.csv`` (one row per fit: condition number, rank, undetermined
groups, report), ``ambiguities.csv``, ``calibration.csv``, ``smallest_views.csv``,
``identifiability.json`` and ``findings.md``; the plot step reads only the CSVs and
writes ``identifiability.png`` and ``parameters.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _common  # noqa: E402
import numpy as np  # noqa: E402

NAME = "identifiability"
NOISES = (0.0, 0.001, 0.01, 0.05)
DISTANCES = (2.0, 3.0, 4.0, 6.0, 8.0)
DIRECTION = (0.3, 0.4, 0.87)
DIRECTIONS_AT = 3.0
DIRECTIONS = (  # (tilt from +z, azimuth) in degrees; the first is DIRECTION's
    (None, None),
    (0.0, 0.0),
    (40.0, 200.0),
    (30.0, 300.0),
    (50.0, 120.0),
)
TRUTH = {
    "material.ambient": (0.2, 0.15, 0.1),
    "material.diffuse": (0.6, 0.45, 0.3),
    "material.specular": (0.5, 0.5, 0.5),
    "material.shininess": 30.0,
    "lights[0].linear_attenuation": 0.2,
    "lights[0].quadratic_attenuation": 0.05,
}
FREE = tuple(TRUTH)
SHORT = {
    "material.ambient": "ambient",
    "material.diffuse": "diffuse",
    "material.specular": "specular",
    "material.shininess": "shininess",
    "lights[0].linear_attenuation": "k_l",
    "lights[0].quadratic_attenuation": "k_q",
}
AMBIGUITIES = {
    "light color vs albedo": ("material.diffuse", "lights[0].diffuse"),
    "attenuation scale vs colors": (
        "material.ambient",
        "material.diffuse",
        "material.specular",
        "lights[0].constant_attenuation",
        "lights[0].linear_attenuation",
        "lights[0].quadratic_attenuation",
    ),
}
TARGET = 0.01  # relative standard error that "pins" a parameter
FULL = 1e12  # a fit tolerance that drops only numerically singular directions
PARAM_COLUMNS = [
    "sweep",
    "views",
    "noise",
    "parameter",
    "truth",
    "stderr",
    "rel_stderr",
    "rel_stderr_default",
    "undetermined",
    "fit_value",
    "fit_rel_error",
    "fit_rel_stderr",
    "fit_status",
]
FIT_COLUMNS = [
    "sweep",
    "views",
    "noise",
    "at",
    "status",
    "rank",
    "condition_number",
    "undetermined",
    "rms",
    "residuals",
    "seconds",
    "compile_seconds",
    "report",
]
AMBIGUITY_COLUMNS = [
    "case",
    "views",
    "noise",
    "free",
    "rank",
    "parameters",
    "condition_number",
    "undetermined",
    "report",
]
CALIBRATION_COLUMNS = [
    "views",
    "noise",
    "parameter",
    "draws",
    "empirical_sd",
    "expected_stderr",
    "ratio",
    "median_fit_stderr",
    "ratio_fit",
]
SMALLEST_COLUMNS = ["parameter", "sweep"] + [f"noise_{s:g}" for s in NOISES]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def light_positions(sweep: str) -> list[np.ndarray]:
    """The five light positions of a sweep, in view order."""
    if sweep == "distances":
        return [d * _unit(DIRECTION) for d in DISTANCES]
    out = []
    for tilt, az in DIRECTIONS:
        if tilt is None:
            out.append(DIRECTIONS_AT * _unit(DIRECTION))
            continue
        t, a = math.radians(tilt), math.radians(az)
        out.append(
            DIRECTIONS_AT
            * np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])
        )
    return out


def make_scene(ds, size: int, position: np.ndarray):
    light = ds.Light(
        position=(*position, 1.0),
        diffuse=(1.0, 1.0, 1.0),
        specular=(1.0, 1.0, 1.0),
        constant_attenuation=1.0,
        linear_attenuation=TRUTH["lights[0].linear_attenuation"],
        quadratic_attenuation=TRUTH["lights[0].quadratic_attenuation"],
    )
    material = ds.Material(
        ambient=TRUTH["material.ambient"],
        diffuse=TRUTH["material.diffuse"],
        specular=TRUTH["material.specular"],
        shininess=TRUTH["material.shininess"],
    )
    return ds.Scene(
        viewport=ds.Viewport(size, size),
        projection=ds.lecture_ortho(size, size),
        lights=[light],
        material=material,
        light_model=ds.LightModel(ambient=(0.2, 0.2, 0.2)),
        geometry=ds.Sphere(1.0),
    )


class Views:
    """Clean renders of a sweep's five scenes, and noisy float32 targets from them."""

    def __init__(self, ds, size: int, sweep: str, seed: int):
        import jax.numpy as jnp  # noqa: PLC0415

        self.scenes = [make_scene(ds, size, p) for p in light_positions(sweep)]
        self.clean = [np.asarray(ds.render(ds.cast(s, jnp.float64))) for s in self.scenes]
        self.seed = seed
        self.case = {"distances": 0, "directions": 1}[sweep]

    def views(self, ds, m: int, noise: float, draw: int = 0) -> list:
        """``m`` views with noise ``noise``: one view alone, or all five with those
        beyond ``m`` weighted 0 (one compile for every count)."""
        out = []
        for k, (scene, clean) in enumerate(zip(self.scenes, self.clean, strict=True)):
            rng = np.random.default_rng([self.seed, self.case, draw, k])
            image = (clean + noise * rng.normal(size=clean.shape)).astype(np.float32)
            h, w = clean.shape[:2]
            weight = np.ones((h, w)) if k < m else np.zeros((h, w))
            out.append(ds.View(scene, image, weight))
        return out[:1] if m == 1 else out


def refit(ds, f, views: list, noise: float | None):
    """The fit ``f`` again from its optimum, with the tolerance :data:`FULL`: standard
    errors from the full covariance (only numerically singular directions left out)."""
    again = [ds.View(s, v.image, v.weight) for s, v in zip(f.scenes, views, strict=True)]
    return ds.fit(again, list(FREE), noise=noise, tolerance=FULL)


def _rel_stderr(err, truth) -> float:
    """The largest over components of stderr / |true value|."""
    e = np.atleast_1d(np.asarray(err, dtype=float))
    t = np.atleast_1d(np.asarray(truth, dtype=float))
    return float(np.max(e / np.abs(t)))


def _rel_error(value, truth) -> float:
    v = np.atleast_1d(np.asarray(value, dtype=float))
    t = np.atleast_1d(np.asarray(truth, dtype=float))
    return float(np.max(np.abs(v - t) / np.abs(t)))


def run(out: Path, size: int, seed: int, quick: bool, repeats: int) -> dict:
    import jax  # noqa: PLC0415

    jax.config.update("jax_enable_x64", True)
    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    counts = (1, 2, 3) if quick else (1, 2, 3, 4, 5)
    t_start = time.perf_counter()
    params, fits, ambig, calib = [], [], [], []
    sweeps = {name: Views(ds, size, name, seed) for name in ("distances", "directions")}
    render_s = time.perf_counter() - t_start
    compile_s = 0.0
    for sweep, views in sweeps.items():
        for m in counts:
            for noise in NOISES:
                sigma = noise or None  # sigma 0: the residuals' (float32 rounding)
                # At the truth: noise-free images, the noise level given (the expected
                # standard errors and the verdict ds.fit gives at this noise level).
                clean = views.views(ds, m, 0.0)
                e = ds.fit(clean, list(FREE), noise=sigma)
                g = refit(ds, e, clean, sigma)
                # What a fit of one noisy draw returns.
                f = ds.fit(views.views(ds, m, noise), list(FREE), noise=sigma)
                compile_s += e.compile_seconds + g.compile_seconds + f.compile_seconds
                bad = {p for grp in e.undetermined for p in grp}
                for kind, r in (("truth", e), ("noisy", f)):
                    fits.append(
                        {
                            "sweep": sweep,
                            "views": m,
                            "noise": noise,
                            "at": kind,
                            "status": r.status,
                            "rank": r.rank,
                            "condition_number": r.condition_number,
                            "undetermined": json.dumps(r.undetermined),
                            "rms": r.rms,
                            "residuals": r.residuals,
                            "seconds": r.seconds,
                            "compile_seconds": r.compile_seconds,
                            "report": " | ".join(r.report),
                        }
                    )
                for p in FREE:
                    params.append(
                        {
                            "sweep": sweep,
                            "views": m,
                            "noise": noise,
                            "parameter": p,
                            "truth": float(np.mean(TRUTH[p])),
                            "stderr": float(np.max(g.stderr[p])),
                            "rel_stderr": _rel_stderr(g.stderr[p], TRUTH[p]),
                            "rel_stderr_default": _rel_stderr(e.stderr[p], TRUTH[p]),
                            "undetermined": int(p in bad),
                            "fit_value": float(np.mean(f.params[p])),
                            "fit_rel_error": _rel_error(f.params[p], TRUTH[p]),
                            "fit_rel_stderr": _rel_stderr(f.stderr[p], TRUTH[p]),
                            "fit_status": f.status,
                        }
                    )
    # The exact ambiguities: undetermined whatever the views (distances sweep).
    for case, free in AMBIGUITIES.items():
        for m in counts if not quick else (1,):
            for noise in (0.0, 0.01):
                v = sweeps["distances"].views(ds, m, 0.0)
                f = ds.fit(v, list(free), noise=noise or None)
                compile_s += f.compile_seconds
                ambig.append(
                    {
                        "case": case,
                        "views": m,
                        "noise": noise,
                        "free": ",".join(free),
                        "rank": f.rank,
                        "parameters": len(f.components),
                        "condition_number": f.condition_number,
                        "undetermined": json.dumps(f.undetermined),
                        "report": " | ".join(f.report),
                    }
                )
    # Calibration: reported stderr against the spread over noise draws (sigma 0.01).
    for m in (1, 3):
        clean = sweeps["distances"].views(ds, m, 0.0)
        expected = refit(ds, ds.fit(clean, list(FREE), noise=0.01), clean, 0.01)
        values: dict[str, list[float]] = {p: [] for p in FREE}
        errs_default: dict[str, list[float]] = {p: [] for p in FREE}
        for draw in range(1, repeats + 1):
            f = ds.fit(sweeps["distances"].views(ds, m, 0.01, draw), list(FREE), noise=0.01)
            for p in FREE:
                values[p].append(float(np.atleast_1d(f.params[p])[0]))
                errs_default[p].append(float(np.atleast_1d(f.stderr[p])[0]))
        for p in FREE:
            sd = float(np.std(values[p], ddof=1)) if repeats > 1 else float("nan")
            med = float(np.atleast_1d(expected.stderr[p])[0])
            med_d = float(np.median(errs_default[p]))
            calib.append(
                {
                    "views": m,
                    "noise": 0.01,
                    "parameter": p + ("[0]" if np.ndim(TRUTH[p]) else ""),
                    "draws": repeats,
                    "empirical_sd": sd,
                    "expected_stderr": med,
                    "ratio": sd / med if 0 < med < math.inf else float("nan"),
                    "median_fit_stderr": med_d,
                    "ratio_fit": sd / med_d if 0 < med_d < math.inf else float("nan"),
                }
            )
    smallest = smallest_views(params, counts)
    total_s = time.perf_counter() - t_start
    _common.write_csv(out / "parameters.csv", params, PARAM_COLUMNS)
    _common.write_csv(out / "fits.csv", fits, FIT_COLUMNS)
    _common.write_csv(out / "ambiguities.csv", ambig, AMBIGUITY_COLUMNS)
    _common.write_csv(out / "calibration.csv", calib, CALIBRATION_COLUMNS)
    _common.write_csv(out / "smallest_views.csv", smallest, SMALLEST_COLUMNS)
    meta = {
        "question": __doc__.split("\n\n")[1].replace("\n", " "),
        "settings": {
            "size": size,
            "seed": seed,
            "quick": quick,
            "repeats": repeats,
            "counts": list(counts),
            "noises": list(NOISES),
            "distances": list(DISTANCES),
            "direction": list(DIRECTION),
            "directions_at": DIRECTIONS_AT,
            "directions": [list(map(float, p)) for p in light_positions("directions")],
            "truth": TRUTH,
            "target_rel_stderr": TARGET,
        },
        "smallest_views": smallest,
        "single_image": {
            r["parameter"]: {"rel_stderr": r["rel_stderr"], "undetermined": r["undetermined"]}
            for r in params
            if r["sweep"] == "distances" and r["views"] == 1 and r["noise"] == 0.01
        },
        "ambiguities": ambig,
        "calibration": calib,
        "timing_s": {"total": total_s, "render": render_s, "compile": compile_s},
        "hardware": _common.hardware(),
        "versions": _common.versions(),
    }
    meta["findings"] = findings(meta, fits)
    _common.write_json(out / f"{NAME}.json", meta)
    (out / "findings.md").write_text(meta["findings"] + "\n")
    return meta


def smallest_views(params: list[dict], counts) -> list[dict]:
    """Per parameter and sweep: the smallest view count whose relative stderr is below
    :data:`TARGET` at each noise level ("" where none of ``counts`` reaches it)."""
    out = []
    for p in FREE:
        for sweep in ("distances", "directions"):
            row: dict = {"parameter": p, "sweep": sweep}
            for s in NOISES:
                ok = [
                    int(r["views"])
                    for r in params
                    if r["parameter"] == p
                    and r["sweep"] == sweep
                    and float(r["noise"]) == s
                    and float(r["rel_stderr"]) < TARGET
                ]
                row[f"noise_{s:g}"] = min(ok) if ok else f">{max(counts)}"
            out.append(row)
    return out


def findings(meta: dict, fits: list[dict]) -> str:
    """The headline numbers as markdown, from the JSON metadata and the fits' rows (as
    written, or as read back from ``fits.csv``)."""
    s = meta["settings"]
    n = max(s["counts"])
    lines = [
        f"# Identifiability ({s['size']}x{s['size']} px sphere, one positional white light, "
        f"k_c = 1; seed {s['seed']})",
        "",
        f"Smallest number of views for a relative standard error below "
        f"{100 * TARGET:g}% (the light at distances {', '.join(f'{d:g}' for d in DISTANCES[:n])}"
        f" in that order, or at {DIRECTIONS_AT:g} from {n} directions; `>{n}`: not within {n}):",
        "",
        "| parameter | sweep | " + " | ".join(f"sigma {x:g}" for x in NOISES) + " |",
        "|---|---|" + "---|" * len(NOISES),
    ]
    for r in meta["smallest_views"]:
        lines.append(
            f"| {SHORT[r['parameter']]} | {r['sweep']} | "
            + " | ".join(str(r[f"noise_{x:g}"]) for x in NOISES)
            + " |"
        )
    one = meta["single_image"]
    cond = {
        (f["sweep"], int(f["views"]), float(f["noise"]), f["at"]): f["condition_number"]
        for f in fits
    }
    lines += [
        "",
        "- One image, sigma 0.01: relative stderr (full covariance) "
        + ", ".join(f"{SHORT[p]} {_pct(v['rel_stderr'])}" for p, v in one.items())
        + "; ds.fit reports undetermined: "
        + (", ".join(SHORT[p] for p, v in one.items() if v["undetermined"]) or "none")
        + ".",
        "- Condition number at the truth vs views, distances: "
        + ", ".join(f"{m}: {_num(cond.get(('distances', m, 0.01, 'truth')))}" for m in s["counts"])
        + "; directions: "
        + ", ".join(f"{m}: {_num(cond.get(('directions', m, 0.01, 'truth')))}" for m in s["counts"])
        + ". At a noisy fit's optimum (sigma 0.01) it is "
        + ", ".join(f"{m}: {_num(cond.get(('distances', m, 0.01, 'noisy')))}" for m in s["counts"])
        + " (distances): where a coefficient is pulled to its bound 0, its column (scaled by "
        "the fitted value) shrinks.",
    ]
    for case in AMBIGUITIES:
        rows = [a for a in meta["ambiguities"] if a["case"] == case]
        always = all(json.loads(a["undetermined"]) for a in rows)
        example = rows[-1]
        lines.append(
            f"- {case}: undetermined in {sum(bool(json.loads(a['undetermined'])) for a in rows)}"
            f"/{len(rows)} fits ({'always' if always else 'not always'}; 1 to "
            f"{max(a['views'] for a in rows)} views, sigma 0 and 0.01); rank "
            f'{example["rank"]} of {example["parameters"]}; the fit says: "{example["report"]}"'
        )
    cal = meta["calibration"]
    if cal and cal[0]["draws"] > 1:
        lines.append(
            f"- Calibration ({cal[0]['draws']} noise draws, sigma 0.01; red channel of "
            "colors): spread of the fitted values / the expected stderr at the truth [/ the "
            "median stderr the noisy fits report, which leaves out the directions ds.fit calls "
            "undetermined; n/a: infinite]: "
            + ", ".join(
                f"{SHORT[c['parameter'].removesuffix('[0]')]} ({c['views']} view"
                f"{'s' if c['views'] > 1 else ''}) {_num(c['ratio'], '.2f')} "
                f"[{_num(c['ratio_fit'], '.2f')}]"
                for c in cal
            )
            + "."
        )
    t = meta["timing_s"]
    lines.append(
        f"- Time: {t['total']:.0f} s in all (compile {t['compile']:.0f} s); "
        f"{meta['hardware']['cpu_model']}, {meta['hardware']['cpu_count']} cores, "
        f"JAX {meta['versions']['jax']}."
    )
    return "\n".join(lines)


def _pct(x) -> str:
    x = float(x)
    return "inf" if not math.isfinite(x) else f"{100 * x:.2g}%"


def _num(x, fmt: str = ".3g") -> str:
    if x in (None, ""):
        return "n/a"
    if not math.isfinite(float(x)):
        return "n/a" if x is None or math.isnan(float(x)) else "inf"
    return f"{float(x):{fmt}}"


# --------------------------------------------------------------------------- plot

CEILING = 1e3  # where infinite (numerically singular) standard errors are drawn


def plot(out: Path) -> list[Path]:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415

    params = _common.read_csv(out / "parameters.csv")
    fits = _common.read_csv(out / "fits.csv")
    noise_colors = dict(zip(NOISES, ("#555555", "#4c72b0", "#dd8452", "#c44e52"), strict=True))

    def pick(rows, sweep, noise, **match):
        sel = [
            r
            for r in rows
            if r["sweep"] == sweep
            and (noise is None or float(r["noise"]) == noise)
            and all(r[k] == v for k, v in match.items())
        ]
        return sorted(sel, key=lambda r: int(r["views"]))

    def col(rows, key):
        return np.array([float(r[key]) if r[key] not in ("", None) else np.inf for r in rows])

    def clip(y):
        return np.where(np.isfinite(y), y, CEILING)

    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    for row, sweep in enumerate(("distances", "directions")):
        what = (
            "light at distances " + ", ".join(f"{d:g}" for d in DISTANCES)
            if sweep == "distances"
            else f"light at {DIRECTIONS_AT:g} from 5 directions"
        )
        ax = axes[row, 0]
        truth = pick(fits, sweep, 0.01, at="truth")
        x = np.array([int(r["views"]) for r in truth])
        ax.plot(x, clip(col(truth, "condition_number")), "k-o", lw=2.5, label="at the truth")
        for noise in NOISES[1:]:
            noisy = pick(fits, sweep, noise, at="noisy")
            ax.plot(
                [int(r["views"]) for r in noisy],
                clip(col(noisy, "condition_number")),
                ls=":",
                marker="s",
                mfc="none",
                color=noise_colors[noise],
                label=f"noisy fit, sigma {noise:g}",
            )
        ax.set_title(f"condition number\n({what})", fontsize=10)
        ax.legend(fontsize=8.5)
        for c, parameter in enumerate(
            ("lights[0].linear_attenuation", "lights[0].quadratic_attenuation"), 1
        ):
            ax = axes[row, c]
            for noise in NOISES:
                rs = pick(params, sweep, noise, parameter=parameter)
                x = np.array([int(r["views"]) for r in rs])
                y = clip(col(rs, "rel_stderr"))
                color = noise_colors[noise]
                ax.plot(x, y, "-o", color=color, lw=2)
                flagged = np.array([r["undetermined"] == "1" for r in rs], dtype=bool)
                if flagged.any():
                    ax.plot(x[flagged], y[flagged], "x", color=color, ms=13, mew=2.5)
                if noise > 0:
                    err = col(rs, "fit_rel_error")
                    ax.plot(x, np.maximum(err, 1e-9), "s", mfc="none", color=color, ms=7)
            ax.axhline(TARGET, color="black", ls="--", lw=1)
            ax.text(5.0, TARGET * 1.15, "1%", ha="right", fontsize=9)
            ax.set_title(
                f"{SHORT[parameter]}: relative standard error\n({what})",
                fontsize=10,
            )
            ax.set_ylim(1e-8, 30)
            if row == 1 and c == 1:
                handles = [
                    Line2D([], [], color=noise_colors[n], lw=2, marker="o", label=f"sigma {n:g}")
                    for n in NOISES
                ] + [
                    Line2D(
                        [],
                        [],
                        color="k",
                        ls="",
                        marker="x",
                        ms=10,
                        mew=2,
                        label="ds.fit: undetermined",
                    ),
                    Line2D(
                        [],
                        [],
                        color="k",
                        ls="",
                        marker="s",
                        mfc="none",
                        label="|error| of one noisy fit",
                    ),
                ]
                axes[1, 1].legend(handles=handles, fontsize=8.5, loc="center left")
        for ax in axes[row]:
            ax.set_yscale("log")
            ax.set_xticks(range(1, 6))
            ax.set_xlim(0.8, 5.2)
            ax.set_xlabel(f"number of views ({sweep})")
            ax.grid(which="major", alpha=0.35)
    fig.suptitle(
        "Attenuation from images: lines are expected at the truth (sigma 0: float32 rounding "
        "only); k_c = 1 fixed",
        fontsize=12,
    )
    fig.tight_layout()
    path1 = out / f"{NAME}.png"
    fig.savefig(path1, dpi=75)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True)
    colors = plt.get_cmap("tab10")
    for ax, sweep in zip(axes, ("distances", "directions"), strict=True):
        for i, p in enumerate(FREE):
            rs = pick(params, sweep, 0.01, parameter=p)
            x = np.array([int(r["views"]) for r in rs])
            y = clip(col(rs, "rel_stderr"))
            style = "--" if p == "material.diffuse" else "-"
            ax.plot(x, y, style, marker="os^v<>"[i], color=colors(i), lw=2, label=SHORT[p])
            flagged = np.array([r["undetermined"] == "1" for r in rs], dtype=bool)
            if flagged.any():
                ax.plot(x[flagged], y[flagged], "x", color=colors(i), ms=13, mew=2.5)
        ax.axhline(TARGET, color="black", ls="--", lw=1)
        ax.set_yscale("log")
        ax.set_xticks(range(1, 6))
        ax.set_xlabel(f"number of views ({sweep})")
        ax.grid(which="major", alpha=0.35)
        ax.set_title(
            "light at distances " + ", ".join(f"{d:g}" for d in DISTANCES)
            if sweep == "distances"
            else f"light at {DIRECTIONS_AT:g} from different directions",
            fontsize=10,
        )
    axes[0].set_ylabel("relative standard error at the truth (max over RGB)")
    axes[0].legend(fontsize=9, title="x: ds.fit says undetermined", title_fontsize=8.5)
    fig.suptitle(
        "Which parameters the views pin at sigma 0.01 (below the dashed line: < 1%)", fontsize=12
    )
    fig.tight_layout()
    path2 = out / "parameters.png"
    fig.savefig(path2, dpi=75)
    plt.close(fig)
    return [path1, path2]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=HERE / "results" / NAME)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=None, help="image size (default 64; quick 24)")
    p.add_argument("--repeats", type=int, default=None, help="calibration draws (20; quick 3)")
    p.add_argument("--quick", action="store_true", help="1-3 views at 24x24 (< 60 s)")
    p.add_argument("--plot-only", action="store_true", help="redraw the PNGs from the CSVs")
    args = p.parse_args(argv)
    size = args.size if args.size is not None else (24 if args.quick else 64)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 20)
    if size < 16 or repeats < 1:
        p.error("--size must be >= 16 and --repeats >= 1")
    t0 = time.perf_counter()
    if not args.plot_only:
        args.out.mkdir(parents=True, exist_ok=True)
        meta = run(args.out, size, args.seed, args.quick, repeats)
        print(meta["findings"])
    else:
        meta = json.loads((args.out / f"{NAME}.json").read_text())
        meta["findings"] = findings(meta, _common.read_csv(args.out / "fits.csv"))
        _common.write_json(args.out / f"{NAME}.json", meta)
        (args.out / "findings.md").write_text(meta["findings"] + "\n")
    for path in plot(args.out):
        print(f"wrote {path}")
    print(f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
