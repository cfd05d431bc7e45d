"""Where do diffshade's fits fail, how, and which remedies work?

Question: fitting diffuse RGB, specular RGB and shininess (7 numbers) to one image of the
analytic sphere (light 0 directional, truth diffuse (0.5, 0.4, 0.3), specular (0.4, 0.5,
0.6), shininess 25, 64x64, float64), how often does each solver (LM, GN, Dogleg, BFGS,
Adam; separable, i.e. closed-form colors and the solver on shininess alone, diffshade's
default, and plain, the solver on all 7) recover the truth, along one axis at a time:
the start's distance from the truth (each parameter multiplied or divided by a factor
1.1 to 100, signs drawn at random), noise (sigma 0 to 0.05), the true shininess (1 to
1e4: the highlight shrinks below a pixel), the light's angle from the viewer (0 to 170
degrees: front, side, grazing, behind), resolution (16 to 256, at shininess 25 and at
1000) and saturation (light intensity times 1 to 10)? Other axes stay at the base: start
factor 2, no noise, shininess 25, light along (1, 1, 1), 64x64, intensity 1.

Success: status successful, finite values, and every parameter within its tolerance,
``|p_k - t_k| <= max(1e-3 |t_k|, 5 se_k)``, where ``se_k`` is the standard error at the
truth for that noise level (from a reference fit started at the truth, LM, noise given)
and 0 without noise (then: relative error below 1e-3). Failure modes, in this order:
``nan`` (status nonfinite or nonfinite_input: optimistix met a NaN, and ds.fit handed back
the start), ``step_limit`` (nonlinear_max_steps_reached), ``diverged``
(nonlinear_divergence, or a final residual RMS above the start's), ``stalled`` (any other
unsuccessful status: singular, breakdown, stagnation), ``wrong_minimum`` (successful, but
the residual RMS is above 1.05 x the truth's + 1e-5: a worse local minimum) and
``undetermined`` (successful, a residual as small as the truth's, the parameters off:
the image does not pin them down).

Remedies, on the start, shininess and light grids (plus noise for float32), with the
same draws: multi-start (``ds.fit_batch(starts=K)``, the engine of ``ds.fit``, K = 1 and
4), coarse-to-fine (``ds.fit(coarse_to_fine=2)``), damping and tolerances
(IndirectLevenbergMarquardt; optimistix's LM, in log space, with a cautious trust
region: initial damping 1e3, growth 2, shrink 0.1, and with rtol 1e-6 / atol 1e-8;
against the default bounded LM, GN and Dogleg in the base grid) and float32 against
float64.

Answer (full run on the bounded engine, 2-core AMD EPYC shared with other jobs, JAX
0.10.2; 203 items, 4022 fits in 11.9 min; the numbers in ``results/stability/findings.md``): the
separable solves are the robust ones: LM (the default, bounded), GN, Dogleg and Adam
separable succeed in 100% of the 203 grid items (starts 1.1x to 100x off on either side,
noise up to 0.05, shininess 1 to 1e4, the light up to 170 degrees from the viewer, up to
10x over-exposure, 16 to 256 px), BFGS separable in 99% (the step limit at 10x
saturation). The shininess-scan restart (shininess 1 to 30000, colors in closed form)
now follows every solve whose closed-form fit the scan beats, plain ones too, which
lifted the plain solves: GN plain 100% (77% before), Dogleg plain 100% (87%), BFGS plain
99% (89%), Adam plain 89% (87%), the bounded LM plain 99% (optimistix's LM in log space
had 99%: its 3 failures are undetermined fits at 10x over-exposure). Multi-start (K = 1
and 4) and coarse-to-fine are at 100% for LM, separable and plain; coarse-to-fine breaks
4 GN plain fits (a light at 150 degrees). Noise up to sigma 0.05 breaks no float64 fit.
float32 costs robustness: LM separable 100% -> 89% (shininess >= 1000 and the light at
170 degrees undetermined at float32 precision), GN plain 100% -> 9%, where most failures
are accurate fits that hit the step limit because the tolerances (rtol 1e-10, atol
1e-12) are below float32's resolution.

Run:  ``python experiments/stability.py [--out DIR] [--seed N] [--size 64]
[--sizes 16,32,64,128,256] [--solvers lm,gn,dogleg,bfgs,adam] [--draws N] [--quick]
[--plot-only] [--no-remedies]``

``run`` writes ``fits.csv`` (one row per fit), ``success.csv`` (success rate and
failure-mode counts per method, grid and value), ``failure_modes.csv``,
``boundaries.csv`` and ``stability.json``; the report step (also ``--plot-only``) reads
only those and writes ``heatmaps.png``, ``failure_modes.png``, ``remedies.png`` and
``findings.md``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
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

NAME = "stability"
TRUTH = (0.5, 0.4, 0.3, 0.4, 0.5, 0.6, 25.0)
FREE = "material.diffuse,material.specular,material.shininess"
SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
MODES = ("separable", "plain")
FAILURE_MODES = ("nan", "step_limit", "diverged", "stalled", "wrong_minimum", "undetermined")
OUTCOMES = ("success", *FAILURE_MODES)
BASE_LIGHT = (1.0, 1.0, 1.0)

# name: (axis label, values, draws per value, anchor (an easy value), harder when)
GRIDS = {
    "start": ("start factor per parameter", (1.1, 1.5, 2, 3, 5, 10, 30, 100), 8, 1.1, "up"),
    "noise": ("noise sigma", (0, 0.002, 0.005, 0.01, 0.02, 0.05), 4, 0, "up"),
    "shininess": ("true shininess", (1, 3, 10, 30, 100, 300, 1000, 3000, 10000), 4, 30, "both"),
    "light": ("light angle from the viewer (deg)", (0, 30, 60, 90, 120, 150, 170), 4, 60, "up"),
    "saturation": ("light intensity scale", (1, 1.25, 1.5, 2, 3, 5, 10), 3, 1, "up"),
    "resolution": ("image size (shininess 25)", (16, 32, 64, 128, 256), 3, 256, "down"),
    "resolution_s1000": ("image size (shininess 1000)", (16, 32, 64, 128, 256), 3, 256, "down"),
}
QUICK_GRIDS = {
    "start": (1.5, 100),
    "noise": (0, 0.02),
    "shininess": (30, 3000),
    "light": (60, 170),
    "saturation": (1, 5),
    "resolution": (16, 32),
    "resolution_s1000": (16, 32),
}
REMEDY_GRIDS = ("start", "shininess", "light")
FIT_COLUMNS = [
    "family",
    "method",
    "grid",
    "x",
    "draw",
    "item",
    "outcome",
    "success",
    "status",
    "steps",
    "error",
    "err_tol",
    "rms",
    "rms_truth",
    "rms_start",
    "seconds",
    "fit_method",
    "undetermined",
    "saturated_frac",
    "start_shininess",
    "true_shininess",
]
SUCCESS_COLUMNS = ["family", "method", "grid", "x", "n", "success_rate", *OUTCOMES]
MODE_COLUMNS = ["family", "method", "grid", "n", "success_rate", *OUTCOMES, "flagged_accurate"]
BOUNDARY_COLUMNS = ["family", "method", "grid", "anchor", "ok_from", "ok_to", "failing_values"]
DEFINITIONS = {
    "error": "max_k |p_k / t_k - 1| over the 7 fitted numbers (truth t)",
    "err_tol": "max_k |p_k - t_k| / max(1e-3 |t_k|, 5 se_k): <= 1 is within tolerance; se_k "
    "the standard error at the truth (reference LM fit from the truth, noise given), 0 "
    "without noise",
    "success": "status successful, finite values and err_tol <= 1",
    "nan": "status nonfinite or nonfinite_input (ds.fit then returns the start)",
    "step_limit": "status nonlinear_max_steps_reached (256 steps; Adam 5000)",
    "diverged": "status nonlinear_divergence, or the final residual RMS above the start's",
    "stalled": "another unsuccessful status (singular, breakdown, stagnation, ...)",
    "wrong_minimum": "status successful but residual RMS > 1.05 rms_truth + 1e-5",
    "undetermined": "status successful, residual RMS as small as the truth's, parameters "
    "outside the tolerance",
    "rms / rms_truth / rms_start": "residual RMS over the used samples (covered pixels and "
    "channels, saturated ones left out where ds.fit leaves them out) of the fit, the truth "
    "and the start",
    "saturated_frac": "fraction of the covered pixels with a channel at 1 in the target",
    "flagged_accurate": "fits that fail only by their status: every parameter within the "
    "tolerance, but the solver did not report success (mostly the step limit)",
    "start_shininess / true_shininess": "the fit's starting and true shininess (a separable "
    "solve starts from the shininess alone)",
    "noise grid": "Gaussian noise added to the float target, not clipped (the truth's "
    "brightest value is 0.90), exclude_saturated=False so that no noisy pixel is dropped",
    "start": "start = truth * factor**s_k with s_k = +-1 drawn per parameter (seeded, the "
    "same draws for every method)",
    "ok_from / ok_to": "the contiguous range of grid values around the anchor where the "
    "success rate is >= 90% (empty when the anchor itself fails)",
}


# ----------------------------------------------------------------------------- items


def light_direction(theta) -> tuple[float, float, float]:
    """Directional light at ``theta`` degrees from the view axis, in the plane of the
    view axis and (1, 1, 0); None: the base light (1, 1, 1), 54.7 degrees."""
    if theta is None:
        return BASE_LIGHT
    t = math.radians(theta)
    return (math.sin(t) / math.sqrt(2), math.sin(t) / math.sqrt(2), math.cos(t))


def build_items(grids: dict, size: int, seed: int, draws_override: int | None) -> list[dict]:
    import numpy as np  # noqa: PLC0415

    items = []
    for gi, (grid, values) in enumerate(grids.items()):
        draws = draws_override or GRIDS[grid][2]
        for xi, x in enumerate(values):
            for d in range(draws):
                rng = np.random.default_rng([seed, gi, xi, d])
                item = {
                    "item": len(items),
                    "grid": grid,
                    "x": x,
                    "draw": d,
                    "size": size,
                    "shininess": 25.0,
                    "theta": None,
                    "scale": 1.0,
                    "noise": 0.0,
                    "factor": 2.0,
                    "signs": rng.choice([-1.0, 1.0], size=7).tolist(),
                    "noise_seed": [seed, 99, gi, xi, d],
                    "exclude_saturated": True,
                }
                if grid == "start":
                    item["factor"] = float(x)
                elif grid == "noise":
                    item["noise"] = float(x)
                    item["exclude_saturated"] = False
                elif grid == "shininess":
                    item["shininess"] = float(x)
                elif grid == "light":
                    item["theta"] = float(x)
                elif grid == "saturation":
                    item["scale"] = float(x)
                elif grid == "resolution":
                    item["size"] = int(x)
                elif grid == "resolution_s1000":
                    item["size"] = int(x)
                    item["shininess"] = 1000.0
                items.append(item)
    return items


# --------------------------------------------------------------------------- methods


def methods(solvers, remedies: bool, quick: bool) -> list[dict]:
    """Base rows (every solver x mode on every grid) and remedy rows (on REMEDY_GRIDS)."""
    out = []
    for s in solvers:
        for mode in MODES:
            if quick and (s, mode) not in (("lm", "separable"), ("gn", "plain")):
                continue
            out.append({"family": "base", "solver": s, "mode": mode, "grids": None})
    if not remedies:
        return [m | {"label": method_label(m)} for m in out]
    c2f = [("lm", "separable"), ("lm", "plain"), ("gn", "plain"), ("bfgs", "plain")]
    if quick:
        c2f = [("lm", "separable")]
    for s, mode in c2f:
        if s in solvers:
            levels = 1 if quick else 2
            out.append({"family": "coarse-to-fine", "solver": s, "mode": mode, "c2f": levels})
    batch = [("default", m, k) for m in MODES for k in (1, 4)]
    if quick:
        batch = [("gn", "plain", 2)]
    for s, mode, k in batch:
        out.append({"family": "multi-start", "solver": s, "mode": mode, "starts": k, "batch": True})
    damping = [("ilm", "separable"), ("ilm", "plain"), ("lm-cautious", "plain")]
    damping += [("lm-rtol1e-6", "plain")]
    if quick:
        damping = [("lm-rtol1e-6", "plain")]
    for s, mode in damping:
        out.append({"family": "damping", "solver": s, "mode": mode})
    f32 = [("lm", "separable"), ("lm", "plain"), ("gn", "plain")]
    if quick:
        f32 = [("lm", "separable")]
    for s, mode in f32:
        if s in solvers:
            out.append({"family": "float32", "solver": s, "mode": mode, "dtype": "float32"})
    for m in out:
        if m["family"] == "float32":
            m["grids"] = (*REMEDY_GRIDS, "noise")
        elif m["family"] != "base":
            m["grids"] = REMEDY_GRIDS
        m["label"] = method_label(m)
    for m in out:
        m["baseline"] = baseline(m)
    return out


def baseline(m: dict) -> str | None:
    """The row a remedy is compared with: the same solver and mode without it (multi-start
    K > 1 against K = 1 of the same batch solver, K = 1 against ds.fit's LM; the damping
    variants against LM in the same mode)."""
    if m["family"] == "base":
        return None
    plain = {"family": "base", "mode": m["mode"]}
    if m["family"] == "multi-start":
        if m["starts"] > 1 and m["solver"] == "default":
            return method_label(m | {"starts": 1})
        return method_label(plain | {"solver": "lm" if m["solver"] == "default" else m["solver"]})
    if m["family"] == "damping":
        return method_label(plain | {"solver": "lm"})
    return method_label(plain | {"solver": m["solver"]})


def method_label(m: dict) -> str:
    names = {
        "lm": "LM",
        "gn": "GN",
        "dogleg": "Dogleg",
        "bfgs": "BFGS",
        "adam": "Adam",
        "ilm": "IndirectLM",
        "lm-cautious": "LM cautious",
        "lm-rtol1e-6": "LM rtol 1e-6",
        "default": "batch",
    }
    text = f"{names.get(m['solver'], m['solver'])} {'sep' if m['mode'] == 'separable' else 'plain'}"
    if m.get("c2f"):
        text += f" c2f{m['c2f']}"
    if m.get("batch"):
        if m["solver"] != "default":
            text += " batch"
        text += f" K={m['starts']}"
    if m.get("dtype") == "float32":
        text += " f32"
    return text


def make_solver(ds, name: str):
    import equinox as eqx  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import lineax as lx  # noqa: PLC0415
    import optimistix as optx  # noqa: PLC0415

    if name == "ilm":
        return optx.IndirectLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    if name == "lm-rtol1e-6":
        return optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8, linear_solver=lx.QR())
    if name == "lm-cautious":

        class CautiousTrustRegion(optx.ClassicalTrustRegion):
            """optimistix's trust region, starting from a small step (a large damping
            1 / step_size) instead of 1."""

            initial_step_size: float = 1.0

            def init(self, y, f_info_struct):
                state = super().init(y, f_info_struct)
                return eqx.tree_at(
                    lambda s: s.step_size, state, jnp.asarray(self.initial_step_size)
                )

        lm = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())
        search = CautiousTrustRegion(high_constant=2.0, low_constant=0.1, initial_step_size=1e-3)
        return eqx.tree_at(lambda s: s.search, lm, search)
    return ds.make_solver(name)


# -------------------------------------------------------------------------------- run


def classify(
    status: str, finite: bool, err_tol: float, rms: float, rms_truth: float, rms_start: float
) -> str:
    if status == "successful" and finite and err_tol <= 1:
        return "success"
    if status in ("nonfinite", "nonfinite_input") or not finite:
        return "nan"
    if status == "nonlinear_max_steps_reached":
        return "step_limit"
    if status == "nonlinear_divergence" or rms > rms_start * (1 + 1e-9):
        return "diverged"
    if status != "successful":
        return "stalled"
    if rms > 1.05 * rms_truth + 1e-5:
        return "wrong_minimum"
    return "undetermined"


def run(out: Path, args: argparse.Namespace) -> None:
    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    import jax  # noqa: PLC0415

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    grids = {g: (QUICK_GRIDS[g] if args.quick else GRIDS[g][1]) for g in GRIDS}
    if args.sizes:
        grids["resolution"] = grids["resolution_s1000"] = tuple(args.sizes)
    items = build_items(grids, args.size, args.seed, args.draws)
    rows_m = methods(args.solvers, not args.no_remedies, args.quick)
    print(f"{len(items)} items, {len(rows_m)} methods", flush=True)

    def scene(item, values):
        k = item["scale"]
        light = ds.Light(
            position=(*light_direction(item["theta"]), 0.0),
            diffuse=(k, k, k, 1.0),
            specular=(k, k, k, 1.0),
        )
        m = ds.Material(diffuse=values[:3], specular=values[3:6], shininess=float(values[6]))
        return ds.lecture_scene(
            geometry=ds.Sphere(),
            viewport=ds.Viewport(item["size"], item["size"]),
            material=m,
            lights=[light],
        )

    # Targets, masks and the truth's and start's residuals, once per item.
    frags: dict[int, object] = {}
    clean: dict[tuple, np.ndarray] = {}
    t = time.perf_counter()
    for it in items:
        truth = np.array(TRUTH)
        truth[6] = it["shininess"]
        it["truth"] = truth
        it["start"] = truth * it["factor"] ** np.asarray(it["signs"])
        key = (it["size"], it["shininess"], it["theta"], it["scale"])
        if key not in clean:
            clean[key] = np.asarray(ds.render(scene(it, truth)), np.float64)
        y = clean[key]
        if it["noise"] > 0:
            rng = np.random.default_rng(it["noise_seed"])
            y = y + it["noise"] * rng.standard_normal(y.shape)
        it["target"] = y
        if it["size"] not in frags:
            frags[it["size"]] = ds.fragments(scene(it, truth))
        covered = np.asarray(frags[it["size"]].covered).reshape(it["size"], it["size"])
        used = np.broadcast_to(covered[..., None], y.shape).copy()
        sat = np.any(clean[key] >= 1 - 1e-7, axis=-1) & covered
        it["saturated_frac"] = float(sat.sum() / covered.sum())
        if it["exclude_saturated"]:
            used &= y < 1 - 1e-7
        start_img = np.asarray(ds.shade(scene(it, it["start"]), frags[it["size"]]), np.float64)
        it["rms_truth"] = float(np.sqrt(np.mean((clean[key] - y)[used] ** 2))) if used.any() else 0
        it["rms_start"] = float(np.sqrt(np.mean((start_img - y)[used] ** 2))) if used.any() else 0
        it["se"] = np.zeros(7)
    # Reference standard errors at the truth, for the noisy items.
    ref_solver = ds.make_solver("lm")
    for it in items:
        if it["noise"] > 0:
            r = ds.fit(
                (scene(it, it["truth"]), it["target"]),
                FREE,
                ref_solver,
                noise=it["noise"],
                exclude_saturated=it["exclude_saturated"],
            )
            se = np.asarray(r.errors, np.float64)
            it["se"] = np.where(np.isfinite(se), se, 0.0)
    print(f"targets and references: {time.perf_counter() - t:.1f} s", flush=True)

    def record(m, it, status, values, steps, rms, seconds, fit_method, undetermined):
        values = np.asarray(values, np.float64)
        finite = bool(np.all(np.isfinite(values)))
        truth = it["truth"]
        err = float(np.max(np.abs(values / truth - 1))) if finite else math.inf
        tol = np.maximum(1e-3 * np.abs(truth), 5 * it["se"])
        err_tol = float(np.max(np.abs(values - truth) / tol)) if finite else math.inf
        outcome = classify(status, finite, err_tol, rms, it["rms_truth"], it["rms_start"])
        return {
            "family": m["family"],
            "method": m["label"],
            "grid": it["grid"],
            "x": it["x"],
            "draw": it["draw"],
            "item": it["item"],
            "outcome": outcome,
            "success": int(outcome == "success"),
            "status": status,
            "steps": int(steps),
            "error": err,
            "err_tol": err_tol,
            "rms": rms,
            "rms_truth": it["rms_truth"],
            "rms_start": it["rms_start"],
            "seconds": seconds,
            "fit_method": fit_method,
            "undetermined": int(bool(undetermined)),
            "saturated_frac": it["saturated_frac"],
            "start_shininess": float(it["start"][6]),
            "true_shininess": float(truth[6]),
        }

    fits: list[dict] = []
    method_meta = []
    for mi, m in enumerate(rows_m):
        t = time.perf_counter()
        mine = [it for it in items if m["grids"] is None or it["grid"] in m["grids"]]
        compile_s = 0.0
        f32 = m.get("dtype") == "float32"
        ctx = jax.enable_x64(False) if f32 else contextlib.nullcontext()
        if m.get("batch"):
            solver = None if m["solver"] == "default" else make_solver(ds, m["solver"])
            by_size = collections.defaultdict(list)
            for it in mine:
                by_size[it["size"]].append(it)
            for group in by_size.values():
                starts = np.array([it["start"] for it in group])
                images = np.array([it["target"] for it in group])
                light = np.array([light_direction(it["theta"]) for it in group])
                scale = np.array([[it["scale"]] * 3 for it in group])
                overrides = {
                    "material.diffuse": starts[:, :3],
                    "material.specular": starts[:, 3:6],
                    "material.shininess": starts[:, 6:7],
                    "lights[0].position": light,
                    "lights[0].diffuse": scale,
                    "lights[0].specular": scale,
                }
                r = ds.fit_batch(
                    [(scene(group[0], group[0]["start"]), images)],
                    FREE,
                    solver,
                    overrides=overrides,
                    starts=m["starts"],
                    seed=args.seed,
                    separable="auto" if m["mode"] == "separable" else False,
                )
                compile_s += r.compile_seconds
                per = r.seconds / len(group)
                for i, it in enumerate(group):
                    fits.append(
                        record(
                            m,
                            it,
                            r.status[i],
                            r.values[i],
                            r.steps[i],
                            float(r.rms[i]),
                            per,
                            f"batch, start {int(r.start[i])}",
                            r.undetermined[i],
                        )
                    )
        else:
            solver = make_solver(ds, m["solver"])
            kw = {
                "separable": "auto" if m["mode"] == "separable" else False,
                "max_steps": 5000 if m["solver"] == "adam" else 256,
                "dtype": jnp.float32 if f32 else jnp.float64,
                "coarse_to_fine": m.get("c2f", 0),
            }
            for it in sorted(mine, key=lambda it: it["size"]):
                with ctx:
                    r = ds.fit(
                        (scene(it, it["start"]), it["target"]),
                        FREE,
                        solver,
                        noise=it["noise"] or None,
                        exclude_saturated=it["exclude_saturated"],
                        **kw,
                    )
                compile_s += r.compile_seconds
                fits.append(
                    record(
                        m,
                        it,
                        r.status,
                        r.values,
                        r.steps,
                        float(r.rms),
                        r.seconds,
                        r.method,
                        r.undetermined,
                    )
                )
        wall = time.perf_counter() - t
        mine_fits = [f for f in fits if f["method"] == m["label"]]
        rate = sum(f["success"] for f in mine_fits) / max(len(mine_fits), 1)
        method_meta.append(
            {
                "label": m["label"],
                "family": m["family"],
                "solver": m["solver"],
                "mode": m["mode"],
                "baseline": m["baseline"],
                "grids": list(m["grids"] or GRIDS),
                "fits": len(mine_fits),
                "success_rate": rate,
                "compile_s": compile_s,
                "wall_s": wall,
            }
        )
        print(
            f"[{mi + 1}/{len(rows_m)}] {m['label']:24s} {len(mine_fits):4d} fits  success "
            f"{100 * rate:5.1f}%  compile {compile_s:5.1f} s  wall {wall:6.1f} s",
            flush=True,
        )

    _common.write_csv(out / "fits.csv", [_short(f) for f in fits], FIT_COLUMNS)
    summarize(out, fits)
    _common.write_json(
        out / f"{NAME}.json",
        {
            "question": "success rate and failure modes of diffshade fits along grids of "
            "start distance, noise, shininess, light direction, resolution and saturation; "
            "and what multi-start, coarse-to-fine, damping/tolerances and float64 buy",
            "truth": list(TRUTH),
            "free": FREE,
            "scene": "ds.lecture_scene(geometry=Sphere(), viewport=Viewport(size, size), "
            "lights=[Light(position=(direction, 0), diffuse=scale, specular=scale)], "
            "material=...)",
            "size": args.size,
            "seed": args.seed,
            "quick": args.quick,
            "grids": {
                g: {
                    "label": GRIDS[g][0],
                    "values": list(grids[g]),
                    "draws": args.draws or GRIDS[g][2],
                    "anchor": GRIDS[g][3],
                    "harder": GRIDS[g][4],
                }
                for g in grids
            },
            "remedy_grids": list(REMEDY_GRIDS),
            "methods": method_meta,
            "items": len(items),
            "fits": len(fits),
            "outcomes": list(OUTCOMES),
            "definitions": DEFINITIONS,
            "total_s": time.perf_counter() - t_start,
            "machine_note": "shared 2-core machine: other jobs (one at nice 19) ran at the "
            "same time; solve seconds per fit are recorded but are not the point here",
            "loadavg_start": list(load_start),
            "loadavg_end": list(os.getloadavg()),
            "hardware": _common.hardware(),
            "versions": _common.versions(),
        },
    )


def _short(row: dict) -> dict:
    """Floats to 4 significant digits (the per-fit CSV stays small)."""
    return {
        k: float(f"{v:.4g}") if isinstance(v, float) and math.isfinite(v) else v
        for k, v in row.items()
    }


def summarize(out: Path, fits: list[dict]) -> None:
    """success.csv (per method, grid, value), failure_modes.csv (per method and grid, and
    'all'), boundaries.csv; from the per-fit rows."""
    cells: dict[tuple, collections.Counter] = collections.defaultdict(collections.Counter)
    fam = {}
    for f in fits:
        cells[f["method"], f["grid"], f["x"]][f["outcome"]] += 1
        fam[f["method"]] = f["family"]
    success = []
    for (method, grid, x), c in cells.items():
        n = sum(c.values())
        success.append(
            {"family": fam[method], "method": method, "grid": grid, "x": x, "n": n}
            | {"success_rate": c["success"] / n}
            | {o: c[o] for o in OUTCOMES}
        )
    _common.write_csv(out / "success.csv", success, SUCCESS_COLUMNS)
    modes = []
    per: dict[tuple, collections.Counter] = collections.defaultdict(collections.Counter)
    for f in fits:
        flagged = f["outcome"] != "success" and f["err_tol"] <= 1
        for g in (f["grid"], "all"):
            per[f["method"], g][f["outcome"]] += 1
            per[f["method"], g]["flagged_accurate"] += flagged
    for (method, grid), c in per.items():
        n = sum(c[o] for o in OUTCOMES)
        modes.append(
            {"family": fam[method], "method": method, "grid": grid, "n": n}
            | {"success_rate": c["success"] / n}
            | {o: c[o] for o in (*OUTCOMES, "flagged_accurate")}
        )
    _common.write_csv(out / "failure_modes.csv", modes, MODE_COLUMNS)
    bounds = []
    for method in fam:
        for grid in GRIDS:
            pts = sorted(
                (float(x), c["success"] / sum(c.values()))
                for (mm, g, x), c in cells.items()
                if mm == method and g == grid
            )
            if not pts:
                continue
            bounds.append(
                {"family": fam[method], "method": method, "grid": grid}
                | ok_range(pts, float(GRIDS[grid][3]))
            )
    _common.write_csv(out / "boundaries.csv", bounds, BOUNDARY_COLUMNS)


def ok_range(pts: list[tuple[float, float]], anchor: float, level: float = 0.9) -> dict:
    """The contiguous run of values around the anchor (or the nearest value to it) whose
    success rate is >= level, and the values that fail."""
    xs = [x for x, _ in pts]
    i = min(range(len(xs)), key=lambda k: abs(math.log((xs[k] + 1e-3) / (anchor + 1e-3))))
    failing = ";".join(f"{x:g}" for x, s in pts if s < level)
    if pts[i][1] < level:
        return {"anchor": xs[i], "ok_from": "", "ok_to": "", "failing_values": failing}
    lo = hi = i
    while lo > 0 and pts[lo - 1][1] >= level:
        lo -= 1
    while hi < len(pts) - 1 and pts[hi + 1][1] >= level:
        hi += 1
    return {"anchor": xs[i], "ok_from": xs[lo], "ok_to": xs[hi], "failing_values": failing}


# ------------------------------------------------------------------------- report/plot


def _load(out: Path):
    success = _common.read_csv(out / "success.csv")
    for r in success:
        r["x"] = float(r["x"])
        r["n"] = int(r["n"])
        r["success_rate"] = float(r["success_rate"])
        for o in OUTCOMES:
            r[o] = int(r[o])
    modes = _common.read_csv(out / "failure_modes.csv")
    for r in modes:
        r["n"] = int(r["n"])
        r["success_rate"] = float(r["success_rate"])
        for o in (*OUTCOMES, "flagged_accurate"):
            r[o] = int(r[o])
    bounds = _common.read_csv(out / "boundaries.csv")
    meta = json.loads((out / f"{NAME}.json").read_text())
    return success, modes, bounds, meta


OUTCOME_COLORS = {
    "success": "#2ca02c",
    "nan": "#7f7f7f",
    "step_limit": "#ff7f0e",
    "diverged": "#d62728",
    "stalled": "#9467bd",
    "wrong_minimum": "#8c564b",
    "undetermined": "#1f77b4",
}


def _heat(ax, success, methods, grid, values, title, show_rows=True):
    import numpy as np  # noqa: PLC0415

    M = np.full((len(methods), len(values)), np.nan)
    N = np.zeros_like(M)
    for r in success:
        if r["grid"] == grid and r["method"] in methods and r["x"] in values:
            M[methods.index(r["method"]), values.index(r["x"])] = r["success_rate"]
            N[methods.index(r["method"]), values.index(r["x"])] = r["n"]
    ax.imshow(M, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            if np.isfinite(M[i, j]):
                ax.text(
                    j,
                    i,
                    f"{100 * M[i, j]:.0f}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="k" if 0.25 < M[i, j] < 0.85 else "w",
                )
    ax.set_xticks(range(len(values)))
    ax.set_xticklabels([f"{v:g}" for v in values], fontsize=8.5, rotation=45)
    ax.set_yticks(range(len(methods)))
    ax.set_yticklabels(methods if show_rows else [""] * len(methods), fontsize=9)
    ax.set_title(title, fontsize=10.5)


def plot(out: Path) -> list[Path]:
    """Heat maps of the success rate (base methods x grid values, one panel per grid),
    the failure modes per method, and the remedies against their baselines."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    success, modes, _, meta = _load(out)
    grids = meta["grids"]
    base = [m["label"] for m in meta["methods"] if m["family"] == "base"]
    paths = []

    # 1. Heat maps: one panel per grid, rows = solver x mode.
    names = list(grids)
    ncol = 4
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(4.6 * ncol, 0.42 * len(base) * nrow + 2.2), squeeze=False
    )
    for k, g in enumerate(names):
        ax = axes[k // ncol][k % ncol]
        _heat(
            ax,
            success,
            base,
            g,
            [float(v) for v in grids[g]["values"]],
            grids[g]["label"],
            show_rows=k % ncol == 0,
        )
    for k in range(len(names), nrow * ncol):
        ax = axes[k // ncol][k % ncol]
        ax.axis("off")
        ax.text(
            0.0,
            0.95,
            "Success rate (%) per grid value:\nstatus successful, finite, every parameter\n"
            "within max(1e-3 rel., 5 std. errors).\n\nsep: closed-form colors, solver on\n"
            "shininess (diffshade's default)\nplain: solver on all 7 parameters\n\n"
            f"base: start factor 2, no noise, s=25,\nlight (1,1,1), {meta['size']}x"
            f"{meta['size']}, intensity 1",
            va="top",
            fontsize=10,
            transform=ax.transAxes,
        )
    fig.suptitle(
        "Where fits fail: success rate (%) by solver and mode, one axis at a time", fontsize=13
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    p = out / "heatmaps.png"
    fig.savefig(p, dpi=80)
    plt.close(fig)
    paths.append(p)

    # 1b. One figure per solver: its rows (base and remedies) on every grid.
    prefixes = {
        "lm": ("LM sep", "LM plain", "LM cautious", "LM rtol", "IndirectLM"),
        "gn": ("GN ",),
        "dogleg": ("Dogleg",),
        "bfgs": ("BFGS",),
        "adam": ("Adam",),
    }
    for solver, pre in prefixes.items():
        mine = [m["label"] for m in meta["methods"] if m["label"].startswith(pre)]
        if solver == "lm":
            mine += [m["label"] for m in meta["methods"] if m["label"].startswith("batch")]
        if not any(m["solver"] == solver for m in meta["methods"]):
            continue
        fig, axes = plt.subplots(
            1, len(names), figsize=(3.1 * len(names) + 1.6, 0.42 * len(mine) + 2.0), squeeze=False
        )
        for k, g in enumerate(names):
            _heat(
                axes[0][k],
                success,
                mine,
                g,
                [float(v) for v in grids[g]["values"]],
                grids[g]["label"],
                show_rows=k == 0,
            )
        fig.suptitle(f"{solver}: success rate (%) per grid (blank: not run there)", fontsize=12)
        fig.tight_layout(rect=(0, 0, 1, 0.93))
        p = out / f"heatmap_{solver}.png"
        fig.savefig(p, dpi=75)
        plt.close(fig)
        paths.append(p)

    # 2. Failure modes per method (all grids), stacked.
    rows = [r for r in modes if r["grid"] == "all"]
    order = [m["label"] for m in meta["methods"]]
    rows.sort(key=lambda r: order.index(r["method"]))
    fig, ax = plt.subplots(figsize=(11.5, 0.32 * len(rows) + 1.8))
    left = [0.0] * len(rows)
    for o in OUTCOMES:
        vals = [r[o] / r["n"] for r in rows]
        ax.barh(range(len(rows)), vals, left=left, color=OUTCOME_COLORS[o], label=o)
        left = [a + b for a, b in zip(left, vals, strict=True)]
    for k, r in enumerate(rows):
        if r["flagged_accurate"]:
            ax.text(
                1.01,
                k,
                f"{r['flagged_accurate']} accurate but flagged",
                va="center",
                fontsize=8,
                color="0.3",
                transform=ax.get_yaxis_transform(),
            )
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([f"{r['method']} ({r['family']}, n={r['n']})" for r in rows], fontsize=8.5)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("fraction of fits (all grids the method ran on)")
    ax.set_title("Outcome of every fit, per method", fontsize=12, pad=34)
    ax.legend(ncol=4, fontsize=9, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    p = out / "failure_modes.png"
    fig.savefig(p, dpi=85)
    plt.close(fig)
    paths.append(p)

    # 3. Remedies: heat maps of each remedy family with its baselines, per remedy grid.
    fams = [
        f
        for f in ("multi-start", "coarse-to-fine", "damping", "float32")
        if any(m["family"] == f for m in meta["methods"])
    ]
    if fams:
        rgrids = [g for g in meta["remedy_grids"] + ["noise"] if g in grids]
        fig, axes = plt.subplots(
            len(fams),
            len(rgrids),
            figsize=(4.4 * len(rgrids) + 1.5, 0.45 * 8 * len(fams) + 1),
            squeeze=False,
        )
        for i, fam in enumerate(fams):
            rows_f = [m["label"] for m in meta["methods"] if m["family"] == fam]
            if fam == "multi-start":
                ref = [b for b in base if b.split()[0] in ("LM", "GN")]
            elif fam == "damping":
                ref = [b for b in base if b.split()[0] in ("LM", "GN", "Dogleg")]
            else:
                ref = [b for b in base if any(r.startswith(b + " ") for r in rows_f)]
            labels = ref + rows_f
            for j, g in enumerate(rgrids):
                ax = axes[i][j]
                ran = any(r["grid"] == g and r["method"] in rows_f for r in success)
                if not ran:
                    ax.axis("off")
                    continue
                _heat(
                    ax,
                    success,
                    labels,
                    g,
                    [float(v) for v in grids[g]["values"]],
                    f"{fam}: {grids[g]['label']}",
                    show_rows=True,
                )
        fig.suptitle("Remedies against their baselines: success rate (%)", fontsize=13)
        fig.tight_layout(rect=(0, 0, 1, 0.97))
        p = out / "remedies.png"
        fig.savefig(p, dpi=68)
        plt.close(fig)
        paths.append(p)
    return paths


def findings(out: Path) -> str:
    success, modes, bounds, meta = _load(out)
    methods_meta = meta["methods"]
    lines = [
        "# Where diffshade fits fail",
        "",
        f"Machine: {meta['hardware']['cpu_model']}, {meta['hardware']['cpu_count']} cores, "
        f"shared with other jobs (load average {meta['loadavg_start'][0]:.1f} at the start, "
        f"{meta['loadavg_end'][0]:.1f} at the end); JAX {meta['versions']['jax']}. "
        f"{meta['items']} grid items, {meta['fits']} fits, total "
        f"{meta['total_s'] / 60:.1f} min.",
        "",
        "Success: status successful, finite, each parameter within max(1e-3 relative, 5 "
        "standard errors at the truth). Base: start factor 2, no noise, shininess 25, light "
        f"(1, 1, 1), {meta['size']}x{meta['size']}, intensity 1.",
        "",
        "## Success rate and failure modes per method (all grids it ran on)",
        "",
        "| method | family | fits | success | " + " | ".join(FAILURE_MODES) + " | accurate but "
        "flagged | compile (s) | wall (s) |",
        "|---|---|---|---|" + "---|" * len(FAILURE_MODES) + "---|---|---|",
    ]
    allrows = {r["method"]: r for r in modes if r["grid"] == "all"}
    for m in methods_meta:
        r = allrows.get(m["label"])
        if r is None:
            continue
        lines.append(
            f"| {m['label']} | {m['family']} | {r['n']} | {100 * r['success_rate']:.0f}% | "
            + " | ".join(str(r[o]) for o in FAILURE_MODES)
            + f" | {r['flagged_accurate']} | {m['compile_s']:.1f} | {m['wall_s']:.0f} |"
        )
    lines += [
        "",
        "## Failure boundaries (success >= 90% from..to, around the anchor; failing values)",
        "",
        "| method | " + " | ".join(meta["grids"]) + " |",
        "|---|" + "---|" * len(meta["grids"]),
    ]
    bb = {(b["method"], b["grid"]): b for b in bounds}
    for m in methods_meta:
        cells = []
        for g in meta["grids"]:
            b = bb.get((m["label"], g))
            if b is None:
                cells.append("")
            elif b["ok_from"] == "":
                cells.append(f"fails at anchor; fails: {b['failing_values'] or '-'}")
            else:
                fail = b["failing_values"] or "none"
                cells.append(f"{float(b['ok_from']):g}..{float(b['ok_to']):g} (fails: {fail})")
        lines.append(f"| {m['label']} | " + " | ".join(cells) + " |")
    # Remedies against their baselines, item by item.
    fits = _common.read_csv(out / "fits.csv")
    ok = {(f["method"], int(f["item"])): f["outcome"] == "success" for f in fits}
    lines += [
        "",
        "## Remedies against their baselines (the same items; fixed: baseline failed and the "
        "remedy succeeded; broken: the reverse)",
        "",
        "| remedy | baseline | grids | baseline success | remedy success | fixed | broken |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in methods_meta:
        b = m.get("baseline")
        if not b:
            continue
        keys = [i for (mm, i) in ok if mm == m["label"] and (b, i) in ok]
        if not keys:
            continue
        n = len(keys)
        sb = sum(ok[b, i] for i in keys)
        sr = sum(ok[m["label"], i] for i in keys)
        fixed = sum(ok[m["label"], i] and not ok[b, i] for i in keys)
        broken = sum(ok[b, i] and not ok[m["label"], i] for i in keys)
        lines.append(
            f"| {m['label']} | {b} | {', '.join(m['grids'])} | {sb}/{n} = {100 * sb / n:.0f}% | "
            f"{sr}/{n} = {100 * sr / n:.0f}% | {fixed} | {broken} |"
        )
    # The start grid, split by the side of the truth the shininess starts on.
    far = [f for f in fits if f["grid"] == "start" and float(f["x"]) >= 30]
    if far:
        lines += [
            "",
            "## Far starts (factor 30 and 100): success by the side the shininess starts on",
            "",
            "| method | shininess start below the truth | above the truth |",
            "|---|---|---|",
        ]
        for m in methods_meta:
            mine = [f for f in far if f["method"] == m["label"]]
            if not mine:
                continue
            cells = []
            for below in (True, False):
                sel = [
                    f
                    for f in mine
                    if (float(f["start_shininess"]) < float(f["true_shininess"])) == below
                ]
                good = sum(f["outcome"] == "success" for f in sel)
                cells.append(f"{good}/{len(sel)}" if sel else "-")
            lines.append(f"| {m['label']} | {cells[0]} | {cells[1]} |")
    lines.append("")
    text = "\n".join(lines)
    (out / "findings.md").write_text(text + "\n")
    return text


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=HERE / "results" / NAME)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=None, help="base image size (64)")
    p.add_argument("--sizes", type=str, default=None, help="resolution grid, e.g. 16,32,64")
    p.add_argument("--solvers", type=str, default=None, help=f"from {','.join(SOLVERS)}")
    p.add_argument("--draws", type=int, default=None, help="draws per grid value")
    p.add_argument("--no-remedies", action="store_true")
    p.add_argument("--quick", action="store_true", help="a small run (under a minute)")
    p.add_argument("--plot-only", action="store_true", help="redraw from the saved data")
    args = p.parse_args()
    args.size = args.size or (32 if args.quick else 64)
    args.sizes = tuple(int(s) for s in args.sizes.split(",")) if args.sizes else None
    args.solvers = tuple(args.solvers.split(",")) if args.solvers else SOLVERS
    bad = [s for s in args.solvers if s not in SOLVERS]
    if bad:
        p.error(f"--solvers: unknown {bad}; choose from {','.join(SOLVERS)}")
    if args.quick and args.draws is None:
        args.draws = 1
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.plot_only:
        run(args.out, args)
    paths = plot(args.out)
    print(findings(args.out))
    for path in paths:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
