"""How much parameter accuracy does each fitting method buy per second?

Question: fitting diffuse RGB, specular RGB and shininess (7 numbers) to one image of a
lit sphere (light 0 at (1, 1, 1, 0); truth diffuse (0.5, 0.4, 0.3), specular (0.4, 0.5,
0.6), shininess 25, so no pixel saturates; start: the truth times bench_fit's factors
(1.5, 0.7, 1.8, 0.6, 1.4, 1.3, 1.7)), which solvers, precisions, resolutions and geometries
give the smallest parameter error for the time spent? Error: the largest relative error
``max_k |p_k / p_true_k - 1|`` over the 7 numbers, against a noise-free target and against
the same target plus Gaussian noise of standard deviation 0.01 (one draw per repeat,
shared by all methods; median over draws). Time: ``FitResult.seconds``, the solve after
compilation, median over repeats that are interleaved across configurations (and its
minimum); compile time (``FitResult.compile_seconds`` of the first call) and the wall
time of a whole ``ds.fit`` call are recorded apart. scipy's ``least_squares`` runs on a
NumPy model of the same image with finite-difference Jacobians (bench_fit's
``NumpyModel``); its time is the wall time of the call (nothing to compile).

Design (not the full product): (a) every solver (LM, LM with loose tolerances, GN,
Dogleg, BFGS, LBFGS, NonlinearCG, Adam) x float32/float64 x separable (closed-form
colors, diffshade's default) / plain (all 7 by the solver) at 128x128 on the analytic
sphere, plus scipy (lm and trf at tolerance 1e-12, lm at its default 1e-8); (b)
resolutions 32-512 for LM, GN and BFGS (separable), LM plain and scipy lm; (c) the
default fit (LM, separable, float64) on glut and icosphere meshes in flat, smooth and
phong shading, each fitted to a render of its own geometry (the default fit: per
vertex for flat and smooth meshes where that pays).

Answer (the figures of the last full run, its machine and load are in
``results/speed_vs_accuracy/findings.md``, written by this script; the README's Results
section quotes them): without noise, every Gauss-Newton-type solver (LM, GN, Dogleg)
and BFGS/LBFGS recovers the truth to rounding at 128x128 within tens of milliseconds
after compilation; scipy's least_squares with finite differences is a few times slower
than the default, NonlinearCG does not converge plain, and Adam is an order of magnitude
slower. float32
stops at an error of about 2e-5 and is hardly faster. Noise-free, resolution buys
nothing; with noise 0.01 the error is statistical and falls as 1/side, and the Pareto
front is the fastest separable solver at each size. Meshes lit per vertex (flat,
smooth) are solved per vertex where their visible vertices are few next to their
pixels (``diffshade._reduce``), phong-shaded meshes on their pixels. Compilation costs
seconds per new structure. float32 fits run with ``jax_enable_x64`` off
(``jax.enable_x64(False)`` around the call), as a float32 user would run them.

Run:  ``python experiments/speed_vs_accuracy.py [--out DIR] [--seed N] [--size 128]
[--sizes 32,64,128,256,512] [--solvers lm,gn,...,scipy] [--noise 0.01] [--repeat 5]
[--quick] [--plot-only]``

``run`` writes ``speed_vs_accuracy.csv`` (one row per configuration and noise level),
``speed_vs_accuracy.json`` (metadata, definitions, machine); the report step (also run by
``--plot-only``) reads only those two files and writes ``pareto_front.csv``,
``speed_vs_accuracy.png`` and ``findings.md``. On the Pareto front, noise-free errors
below 1e-10 count as ties (rounding).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import math
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _common  # noqa: E402

NAME = "speed_vs_accuracy"
TRUTH = (0.5, 0.4, 0.3, 0.4, 0.5, 0.6, 25.0)
FACTORS = (1.5, 0.7, 1.8, 0.6, 1.4, 1.3, 1.7)  # bench_fit's start, relative to the truth
FREE = "material.diffuse,material.specular,material.shininess"
SOLVERS = ("lm", "lm-loose", "gn", "dogleg", "bfgs", "lbfgs", "cg", "adam", "scipy")
SCIPY = ("scipy-lm", "scipy-trf", "scipy-lm-default")
RES_SOLVERS = (("lm", "separable"), ("gn", "separable"), ("bfgs", "separable"), ("lm", "plain"))
GEOMETRIES = (
    ("glut20x16", ("flat", "smooth", "phong")),
    ("glut40x32", ("flat", "smooth", "phong")),
    ("ico2", ("flat", "smooth", "phong")),
    ("ico3", ("flat", "smooth", "phong")),
    ("ico4", ("smooth", "phong")),
)
QUICK = {
    "size": 32,
    "sizes": (16, 32),
    "solvers": ("lm", "scipy"),
    "res_solvers": (("lm", "separable"),),
    "geometries": (("glut10x8", ("smooth",)),),
    "repeat": 2,
}
COLUMNS = [
    "group",
    "label",
    "solver",
    "mode",
    "dtype",
    "size",
    "geometry",
    "shade_model",
    "noise",
    "repeats",
    "time_ms",
    "time_min_ms",
    "call_ms",
    "compile_s",
    "error",
    "error_min",
    "error_max",
    "steps",
    "status",
    "converged_frac",
    "method",
]
FRONT_FLOOR = 1e-10  # noise-free errors below this are rounding, and tie
FRONT_COLUMNS = ["noise", "rank", "label", "time_ms", "error", "compile_s", "steps", "status"]
DEFINITIONS = {
    "error": "median over repeats of max_k |p_k / p_true_k - 1| over the 7 fitted numbers",
    "error_min / error_max": "the smallest and largest of those over repeats (noise draws)",
    "time_ms": "median over repeats of FitResult.seconds (the solve after compilation; for "
    "scipy the wall time of least_squares), repeats interleaved across configurations",
    "time_min_ms": "the fastest repeat",
    "call_ms": "median wall time of the whole ds.fit call (geometry stage, the solve, the "
    "Jacobian and SVD for standard errors); for scipy the same as time_ms",
    "compile_s": "FitResult.compile_seconds of the first (warm-up) call; 0 for scipy",
    "steps": "median solver steps (scipy: function evaluations, finite differences included)",
    "status": "the most common optimistix status (scipy: its status code as 'scipy:N')",
    "converged_frac": "fraction of repeats whose status is successful",
    "mode": "separable: colors in closed form, the solver sees shininess only (diffshade's "
    "default); plain: the solver sees all 7 (log-parametrized)",
    "noise": "standard deviation of the Gaussian noise added to the float target (not "
    "clipped; the truth's brightest pixel is 0.90)",
    "group": "solver: the solver x dtype x mode grid; resolution: the size sweep; geometry: "
    "meshes and shade models (each row appears once, under the first group that has it)",
}


# ----------------------------------------------------------------------------- design


def parse_geometry(ds, name: str):
    if name == "sphere":
        return ds.Sphere()
    if name.startswith("glut"):
        slices, stacks = (int(x) for x in name[4:].split("x"))
        return ds.GlutSphere(1.0, slices, stacks)
    if name.startswith("ico"):
        return ds.Icosphere(1.0, int(name[3:]))
    raise ValueError(f"unknown geometry {name!r}")


def label(c: dict) -> str:
    if c["solver"].startswith("scipy"):
        text = f"{c['solver']} FD {c['size']}"
    else:
        mode = "sep" if c["mode"] == "separable" else "plain"
        text = f"{c['solver']} {mode} {c['dtype'].replace('float', 'f')} {c['size']}"
    if c["geometry"] != "sphere":
        text += f" {c['geometry']} {c['shade_model']}"
    return text


def design(size: int, sizes, solvers, res_solvers, geometries) -> list[dict]:
    """The configurations, deduplicated (a row appears under the first group with it)."""
    out: dict[tuple, dict] = {}

    def add(group, solver, mode, dtype, sz, geometry="sphere", shade="per-pixel"):
        c = {
            "group": group,
            "solver": solver,
            "mode": mode,
            "dtype": dtype,
            "size": sz,
            "geometry": geometry,
            "shade_model": shade,
        }
        key = tuple(v for k, v in c.items() if k != "group")
        out.setdefault(key, c | {"label": label(c)})

    for s in solvers:
        if s == "scipy":
            for name in SCIPY:
                add("solver", name, "plain", "float64", size)
            continue
        for dtype in ("float64", "float32"):
            for mode in ("separable", "plain"):
                add("solver", s, mode, dtype, size)
    for sz in sizes:
        for s, mode in res_solvers:
            add("resolution", s, mode, "float64", sz)
        if "scipy" in solvers:
            add("resolution", "scipy-lm", "plain", "float64", sz)
    for geometry, shades in geometries:
        for shade in shades:
            add("geometry", "lm", "separable", "float64", size, geometry, shade)
    return list(out.values())


def make_solver(ds, name: str):
    import lineax as lx  # noqa: PLC0415
    import optimistix as optx  # noqa: PLC0415

    if name == "lm-loose":
        return optx.LevenbergMarquardt(rtol=1e-4, atol=1e-6, linear_solver=lx.QR())
    return ds.make_solver(name)


# -------------------------------------------------------------------------------- run


def run(out: Path, args: argparse.Namespace) -> None:
    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    import jax  # noqa: PLC0415

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    import scipy.optimize as so  # noqa: PLC0415
    from bench_fit import NumpyModel  # noqa: PLC0415

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    truth = np.asarray(TRUTH)
    p0 = truth * np.asarray(FACTORS)
    configs = design(args.size, args.sizes, args.solvers, args.res_solvers, args.geometries)
    noises = [0.0, args.noise] if args.noise > 0 else [0.0]
    print(f"{len(configs)} configurations x {len(noises)} noise levels", flush=True)

    def scene(values, cfg):
        m = ds.Material(diffuse=values[:3], specular=values[3:6], shininess=float(values[6]))
        shade = "smooth" if cfg["shade_model"] == "per-pixel" else cfg["shade_model"]
        return ds.lecture_scene(
            geometry=parse_geometry(ds, cfg["geometry"]),
            viewport=ds.Viewport(cfg["size"], cfg["size"]),
            shade_model=shade,
            material=m,
        )

    targets: dict[tuple, np.ndarray] = {}
    fields: dict[tuple, np.ndarray] = {}

    def target(cfg, noise: float, r: int) -> np.ndarray:
        key = (cfg["size"], cfg["geometry"], cfg["shade_model"])
        if key not in targets:
            targets[key] = np.asarray(ds.render(scene(truth, cfg)), np.float64)
        if noise == 0:
            return targets[key]
        fk = (cfg["size"], r)  # one noise field per size and repeat, shared by all methods
        if fk not in fields:
            rng = np.random.default_rng([args.seed, cfg["size"], r])
            fields[fk] = rng.standard_normal(targets[key].shape)
        return targets[key] + noise * fields[fk]

    solvers = {c["label"]: make_solver(ds, c["solver"]) for c in configs if c["solver"] in SOLVERS}

    def fit_once(cfg, noise: float, r: int) -> dict:
        y = target(cfg, noise, r)
        if cfg["solver"].startswith("scipy"):
            model = NumpyModel(cfg["size"], y)
            tol = (
                {}
                if cfg["solver"] == "scipy-lm-default"
                else dict(xtol=1e-12, ftol=1e-12, gtol=1e-12)
            )
            method = "trf" if cfg["solver"] == "scipy-trf" else "lm"
            t = time.perf_counter()
            res = so.least_squares(model.residuals, p0, method=method, **tol)
            dt = time.perf_counter() - t
            return {
                "seconds": dt,
                "call": dt,
                "compile": 0.0,
                "error": float(np.max(np.abs(res.x / truth - 1))),
                "steps": int(res.nfev),
                "status": f"scipy:{res.status}",
                "converged": res.status > 0,
                "method": f"scipy {method}",
            }
        f32 = cfg["dtype"] == "float32"
        ctx = jax.enable_x64(False) if f32 else contextlib.nullcontext()
        kw = {
            "separable": "auto" if cfg["mode"] == "separable" else False,
            "max_steps": 5000 if cfg["solver"] == "adam" else 256,
            "dtype": jnp.float32 if f32 else jnp.float64,
        }
        start = scene(p0, cfg)
        with ctx:
            t = time.perf_counter()
            res = ds.fit((start, y), FREE, solvers[cfg["label"]], **kw)
            call = time.perf_counter() - t
        return {
            "seconds": res.seconds,
            "call": call,
            "compile": res.compile_seconds,
            "error": float(np.max(np.abs(np.asarray(res.values) / truth - 1))),
            "steps": int(res.steps),
            "status": res.status,
            "converged": bool(res.converged),
            "method": res.method,
        }

    # Warm-up: one call per configuration (it compiles; ds.fit then times a warm solve).
    compile_s = {}
    for k, cfg in enumerate(configs):
        t = time.perf_counter()
        first = fit_once(cfg, 0.0, 0)
        compile_s[cfg["label"]] = first["compile"]
        print(
            f"[{k + 1}/{len(configs)}] {cfg['label']:34s} compile {first['compile']:5.2f} s  "
            f"solve {1e3 * first['seconds']:8.2f} ms  error {first['error']:.1e}  "
            f"{first['status']}  ({time.perf_counter() - t:.1f} s)",
            flush=True,
        )
    # Timed rounds, interleaved: every round visits every (configuration, noise) once, in
    # a fresh random order, so that load from other jobs spreads over all of them.
    tasks = [(cfg, noise) for cfg in configs for noise in noises]
    samples: dict[tuple, list[dict]] = collections.defaultdict(list)
    rng = np.random.default_rng(args.seed)
    for r in range(args.repeat):
        t = time.perf_counter()
        for i in rng.permutation(len(tasks)):
            cfg, noise = tasks[i]
            # Adam in float32 never meets its tolerance and always runs 5000 steps
            # (seconds per call): 3 repeats of it are enough.
            if cfg["solver"] == "adam" and r >= 3:
                continue
            samples[cfg["label"], noise].append(fit_once(cfg, noise, r))
        print(f"round {r + 1}/{args.repeat}: {time.perf_counter() - t:.1f} s", flush=True)

    rows = []
    for cfg, noise in tasks:
        s = samples[cfg["label"], noise]
        statuses = collections.Counter(x["status"] for x in s)
        rows.append(
            {k: cfg[k] for k in ("group", "label", "solver", "mode", "dtype", "size", "geometry")}
            | {
                "shade_model": cfg["shade_model"],
                "noise": noise,
                "repeats": len(s),
                "time_ms": 1e3 * statistics.median(x["seconds"] for x in s),
                "time_min_ms": 1e3 * min(x["seconds"] for x in s),
                "call_ms": 1e3 * statistics.median(x["call"] for x in s),
                "compile_s": compile_s[cfg["label"]],
                "error": statistics.median(x["error"] for x in s),
                "error_min": min(x["error"] for x in s),
                "error_max": max(x["error"] for x in s),
                "steps": statistics.median(x["steps"] for x in s),
                "status": statuses.most_common(1)[0][0],
                "converged_frac": sum(x["converged"] for x in s) / len(s),
                "method": collections.Counter(x["method"] for x in s).most_common(1)[0][0],
            }
        )
    _common.write_csv(out / f"{NAME}.csv", rows, COLUMNS)
    _common.write_json(
        out / f"{NAME}.json",
        {
            "question": "parameter error against solve time for solvers, precisions, "
            "resolutions, geometries and shade models (7 free numbers: diffuse RGB, "
            "specular RGB, shininess)",
            "truth": list(TRUTH),
            "start_factors": list(FACTORS),
            "free": FREE,
            "scene": "ds.lecture_scene(geometry=..., viewport=Viewport(size, size), "
            "shade_model=..., material=...): light 0 at (1, 1, 1, 0), glOrtho(-1.5, 1.5)",
            "size": args.size,
            "sizes": list(args.sizes),
            "solvers": list(args.solvers),
            "noise_levels": noises,
            "repeat": args.repeat,
            "seed": args.seed,
            "quick": args.quick,
            "configurations": len(configs),
            "columns": COLUMNS,
            "definitions": DEFINITIONS,
            "rows": len(rows),
            "total_s": time.perf_counter() - t_start,
            "machine_note": "shared 2-core machine: other jobs (one at nice 19) ran at the "
            "same time; repeats are interleaved across configurations and medians and "
            "minima reported",
            "loadavg_start": list(load_start),
            "loadavg_end": list(os.getloadavg()),
            "hardware": _common.hardware(),
            "versions": _common.versions(),
        },
    )


def front_error(r: dict) -> float:
    """The error the Pareto front compares: noise-free errors below FRONT_FLOOR count as
    equal (they are rounding: 1e-13 and 1e-15 are both the truth)."""
    e = float(r["error"])
    return max(e, FRONT_FLOOR) if float(r["noise"]) == 0 else e


def pareto(rows: list[dict], noise: float) -> list[dict]:
    """The rows at this noise level that no other row beats in both time and error
    (:func:`front_error`), fastest first."""
    pts = sorted(
        (r for r in rows if float(r["noise"]) == noise),
        key=lambda r: (float(r["time_ms"]), front_error(r)),
    )
    front, best = [], math.inf
    for r in pts:
        if front_error(r) < best:
            front.append(r)
            best = front_error(r)
    return front


# ------------------------------------------------------------------------- report/plot


def _load(out: Path) -> tuple[list[dict], dict]:
    import json  # noqa: PLC0415

    rows = _common.read_csv(out / f"{NAME}.csv")
    for r in rows:
        for c in ("noise", "time_ms", "time_min_ms", "call_ms", "compile_s", "error"):
            r[c] = float(r[c])
        for c in ("error_min", "error_max", "steps", "converged_frac"):
            r[c] = float(r[c])
        r["size"] = int(r["size"])
    meta = json.loads((out / f"{NAME}.json").read_text())
    return rows, meta


SOLVER_COLORS = {
    "lm": "#1f77b4",
    "lm-loose": "#17becf",
    "gn": "#ff7f0e",
    "dogleg": "#2ca02c",
    "bfgs": "#d62728",
    "lbfgs": "#9467bd",
    "cg": "#8c564b",
    "adam": "#e377c2",
    "scipy-lm": "#555555",
    "scipy-trf": "#999999",
    "scipy-lm-default": "#222222",
}


DEFAULT_KEYS = ("solver", "mode", "dtype", "geometry", "size")


def plot(out: Path) -> Path:
    """Error against time, log-log, one panel per noise level, the Pareto front marked."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415

    rows, meta = _load(out)
    noises = meta["noise_levels"]
    fig, axes = plt.subplots(1, len(noises), figsize=(9 * len(noises), 8.2), squeeze=False)
    floor = 1e-16
    for ax, noise in zip(axes[0], noises, strict=True):
        pts = [r for r in rows if r["noise"] == noise]
        for r in pts:
            color = SOLVER_COLORS.get(r["solver"], "k")
            marker = "^" if r["geometry"] != "sphere" else "o" if r["mode"] == "separable" else "D"
            ax.scatter(
                r["time_ms"],
                max(r["error"], floor),
                s=22 + 14 * math.log2(r["size"] / 16),
                marker=marker,
                facecolors=color if r["dtype"] == "float64" else "none",
                edgecolors=color,
                linewidths=1.4,
                alpha=0.8,
                zorder=3,
            )
        # The default fit (ds.fit's defaults: LM, separable, float64) at the base size.
        default = ("lm", "separable", "float64", "sphere", meta["size"])
        for r in [r for r in pts if tuple(r[k] for k in DEFAULT_KEYS) == default][:1]:
            ax.annotate(
                f"default ds.fit\n({meta['size']}x{meta['size']}: {r['time_ms']:.1f} ms)",
                (r["time_ms"], max(r["error"], floor)),
                xytext=(30, 40 if noise == 0 else -60),
                textcoords="offset points",
                color="crimson",
                fontsize=10,
                fontweight="bold",
                arrowprops={"arrowstyle": "->", "color": "crimson", "lw": 1.5},
                zorder=7,
            )
        front = pareto(rows, noise)
        xs = [r["time_ms"] for r in front]
        ys = [max(r["error"], floor) for r in front]
        ax.step(xs, ys, where="post", color="k", lw=1.5, zorder=2)
        ax.scatter(xs, ys, s=190, facecolors="none", edgecolors="k", linewidths=1.8, zorder=4)
        for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
            ax.annotate(
                str(k + 1),
                (x, y),
                xytext=(-4, 9 if k % 2 == 0 else -20),
                textcoords="offset points",
                fontsize=11,
                fontweight="bold",
                zorder=5,
            )
        table = "Pareto front (time ms, error)\n" + "\n".join(
            f"{k + 1}. {r['label']}: {r['time_ms']:.1f}, {r['error']:.1e}"
            for k, r in enumerate(front)
        )
        ax.text(
            0.99,
            0.99,
            table,
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=9,
            family="monospace",
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.6", "alpha": 0.9},
            zorder=6,
        )
        if noise == 0:
            ax.axhspan(floor, FRONT_FLOOR, color="0.9", zorder=0)
            ax.text(
                0.01,
                0.02,
                f"below {FRONT_FLOOR:g}: rounding level (ties for the front)",
                transform=ax.transAxes,
                fontsize=9,
                color="0.35",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="major", alpha=0.3)
        ax.set_xlabel("solve time after compilation, median (ms)", fontsize=11)
        ax.set_ylabel("max relative parameter error (median over repeats)", fontsize=11)
        title = "noise-free target" if noise == 0 else f"target + Gaussian noise sigma={noise:g}"
        ax.set_title(title, fontsize=12)
    solvers_seen = [s for s in SOLVER_COLORS if any(r["solver"] == s for r in rows)]
    handles = [
        Line2D([], [], ls="", marker="o", color=SOLVER_COLORS[s], label=s) for s in solvers_seen
    ]
    handles += [
        Line2D([], [], ls="", marker="o", mfc="gray", mec="gray", label="float64 (filled)"),
        Line2D([], [], ls="", marker="o", mfc="none", mec="gray", label="float32 (hollow)"),
        Line2D([], [], ls="", marker="o", color="gray", label="separable"),
        Line2D([], [], ls="", marker="D", color="gray", label="plain (and scipy)"),
        Line2D([], [], ls="", marker="^", color="gray", label="mesh (named in the label)"),
        Line2D([], [], color="k", marker="o", mfc="none", label="Pareto front"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=9, fontsize=10, frameon=False)
    fig.suptitle(
        "Fit error vs solve time: 7 parameters, analytic sphere unless a mesh is named; "
        "marker size grows with the image size (16 to 512)",
        fontsize=13,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    path = out / f"{NAME}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _headlines(rows: list[dict], meta: dict) -> list[str]:
    """A few computed sentences: scipy against diffshade, float32's floor, the overhead
    of a whole ds.fit call, how the noisy error falls with resolution, non-convergence."""
    base = meta["size"]
    noisy = meta["noise_levels"][-1]

    def get(solver, mode, dtype, size, noise=0.0, geometry="sphere"):
        for r in rows:
            if (r["solver"], r["mode"], r["dtype"], r["size"], r["noise"], r["geometry"]) == (
                solver,
                mode,
                dtype,
                size,
                noise,
                geometry,
            ):
                return r
        return None

    out = ["## Headlines", ""]
    sep = get("lm", "separable", "float64", base)
    plain = get("lm", "plain", "float64", base)
    sp = get("scipy-lm", "plain", "float64", base)
    if sep and sp:
        text = (
            f"- At {base}x{base}, noise-free: the default fit (LM, separable, float64) solves in "
            f"{sep['time_ms']:.1f} ms to error {sep['error']:.0e}"
        )
        if plain:
            text += f"; the plain LM solve over all 7 in {plain['time_ms']:.1f} ms"
        text += (
            f"; scipy least_squares (lm, finite differences, NumPy model) in "
            f"{sp['time_ms']:.1f} ms ({sp['time_ms'] / sep['time_ms']:.1f}x the default fit)."
        )
        out.append(text)
        out.append(
            f"- A whole ds.fit call takes {sep['call_ms']:.0f} ms there "
            f"({sep['call_ms'] / sep['time_ms']:.1f}x its solve): outside the solve, the "
            "Jacobian at the optimum and its QR (for the standard errors), Moran's sums and "
            "the report (bench_fit times the call against its own solve, call by call)."
        )
    f32 = [r for r in rows if r["dtype"] == "float32" and r["noise"] == 0]
    f64 = [r for r in rows if r["dtype"] == "float64" and r["noise"] == 0 and r["converged_frac"]]
    if f32 and f64:
        e32 = statistics.median(r["error"] for r in f32)
        e64 = statistics.median(r["error"] for r in f64)
        out.append(
            f"- float32 stops at a parameter error of {e32:.0e} (median over its noise-free "
            f"rows; float64: {e64:.0e}); with noise {noisy:g} both reach the same error, so "
            "float32 costs nothing in accuracy once the image is noisy."
        )
    sizes = sorted({r["size"] for r in rows if r["geometry"] == "sphere"})
    lo = get("lm", "separable", "float64", sizes[0], noisy)
    hi = get("lm", "separable", "float64", sizes[-1], noisy)
    if lo and hi and sizes[-1] > sizes[0] and noisy > 0:
        slope = math.log(hi["error"] / lo["error"]) / math.log(sizes[-1] / sizes[0])
        out.append(
            f"- With noise {noisy:g}, the error falls from {lo['error']:.1e} at "
            f"{sizes[0]}x{sizes[0]} to {hi['error']:.1e} at {sizes[-1]}x{sizes[-1]} (slope "
            f"{slope:.2f} against the image side; 1/sqrt(pixels) is -1) while the solve time "
            f"grows from {lo['time_ms']:.1f} to {hi['time_ms']:.1f} ms."
        )
    bad = [
        r
        for r in rows
        if r["size"] == base
        and r["noise"] == 0
        and r["converged_frac"] < 1
        and not r["solver"].startswith("scipy")
    ]
    if bad:
        out.append(
            "- Not converged (status) at the base size, noise-free: "
            + "; ".join(
                f"{r['label']} ({r['status']}, {r['steps']:.0f} steps, error {r['error']:.0e})"
                for r in bad
            )
            + "."
        )
    comp = [r["compile_s"] for r in rows if r["noise"] == 0 and not r["solver"].startswith("sc")]
    if comp:
        out.append(
            f"- Compilation costs {min(comp):.1f}-{max(comp):.1f} s (median "
            f"{statistics.median(comp):.1f} s) per new structure (solver, precision, mode, size, "
            "geometry), hundreds of solves: for one-off fits scipy's 0 s compile wins the "
            "wall clock."
        )
    mesh = [r for r in rows if r["geometry"] != "sphere" and r["noise"] == 0]
    if mesh and sep:
        worst = max(mesh, key=lambda r: r["call_ms"])
        out.append(
            f"- Meshes solve as fast as the sphere ({min(r['time_ms'] for r in mesh):.1f}-"
            f"{max(r['time_ms'] for r in mesh):.1f} ms); a whole ds.fit call on a mesh takes "
            f"{min(r['call_ms'] for r in mesh):.0f}-{worst['call_ms']:.0f} ms (worst: "
            f"{worst['label']}; ds.fragments keeps the rasterized mesh per camera, so only "
            "the first call rasterizes)."
        )
    out.append("")
    return out


def findings(out: Path) -> str:
    """The headline numbers as markdown, from the CSV and JSON alone."""
    rows, meta = _load(out)
    base = meta["size"]
    lines = [
        "# Speed against accuracy of diffshade fits",
        "",
        f"Machine: {meta['hardware']['cpu_model']}, {meta['hardware']['cpu_count']} cores, "
        f"shared with other jobs (load average {meta['loadavg_start'][0]:.1f} at the start, "
        f"{meta['loadavg_end'][0]:.1f} at the end); JAX {meta['versions']['jax']}. "
        f"{meta['configurations']} configurations, {meta['repeat']} interleaved repeats "
        f"(Adam: 3); total {meta['total_s'] / 60:.1f} min.",
        "",
        "Error: max relative error over the 7 parameters (median over repeats); time: solve "
        "after compilation (median; min in the CSV). Timing differences under about 15% are "
        "within the noise of this shared machine (compare the min column).",
        "",
    ]
    lines += _headlines(rows, meta)
    for noise in meta["noise_levels"]:
        front = pareto(rows, noise)
        what = "noise-free target" if noise == 0 else f"noise sigma = {noise:g}"
        lines += [
            f"## Pareto front, {what}",
            "",
            "| rank | configuration | time (ms) | min (ms) | error | compile (s) | steps |",
            "|---|---|---|---|---|---|---|",
        ]
        for k, r in enumerate(front):
            lines.append(
                f"| {k + 1} | {r['label']} | {r['time_ms']:.2f} | {r['time_min_ms']:.2f} | "
                f"{r['error']:.2e} | {r['compile_s']:.2f} | {r['steps']:.0f} |"
            )
        lines.append("")
    # Solver grid at the base size, noise-free.
    grid = [r for r in rows if r["size"] == base and r["geometry"] == "sphere"]
    if grid:
        lines += [
            f"## Solvers at {base}x{base} (analytic sphere): time (ms) / error, noise-free and "
            f"noise {meta['noise_levels'][-1]:g}",
            "",
            "| solver | mode | dtype | time, noise 0 | error, noise 0 | time, noisy | "
            "error, noisy | steps | status | call (ms) | compile (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        by = {(r["label"], r["noise"]): r for r in grid}
        seen = []
        for r in grid:
            if r["label"] in seen:
                continue
            seen.append(r["label"])
            z = by[r["label"], 0.0]
            n = by.get((r["label"], meta["noise_levels"][-1]), z)
            lines.append(
                f"| {r['solver']} | {r['mode']} | {r['dtype']} | {z['time_ms']:.2f} | "
                f"{z['error']:.1e} | {n['time_ms']:.2f} | {n['error']:.1e} | {z['steps']:.0f} | "
                f"{z['status']} | {z['call_ms']:.0f} | {z['compile_s']:.2f} |"
            )
        lines.append("")
    res = [r for r in rows if r["geometry"] == "sphere" and r["dtype"] == "float64"]
    sizes = sorted({r["size"] for r in res})
    keys = [
        ("lm", "separable"),
        ("gn", "separable"),
        ("bfgs", "separable"),
        ("lm", "plain"),
        ("scipy-lm", "plain"),
    ]
    lines += [
        "## Resolution (float64; time in ms / error; noisy = last noise level)",
        "",
        "| method | " + " | ".join(f"{s}" for s in sizes) + " |",
        "|---|" + "---|" * len(sizes),
    ]
    for s, mode in keys:
        for noise in meta["noise_levels"]:
            cells = []
            for sz in sizes:
                m = [
                    r
                    for r in res
                    if r["solver"] == s
                    and r["mode"] == mode
                    and r["size"] == sz
                    and r["noise"] == noise
                ]
                cells.append(f"{m[0]['time_ms']:.1f} / {m[0]['error']:.1e}" if m else "")
            if any(cells):
                tag = "noise-free" if noise == 0 else "noisy"
                lines.append(f"| {s} {mode} ({tag}) | " + " | ".join(cells) + " |")
    lines.append("")
    geo = [
        r
        for r in rows
        if r["group"] == "geometry"
        or (
            r["geometry"] == "sphere"
            and r["solver"] == "lm"
            and r["mode"] == "separable"
            and r["dtype"] == "float64"
            and r["size"] == base
        )
    ]
    if geo:
        lines += [
            f"## Geometry and shade model (LM, separable, float64, {base}x{base})",
            "",
            "| geometry | shade model | time (ms) | call (ms) | compile (s) | error noise-free | "
            "error noisy |",
            "|---|---|---|---|---|---|---|",
        ]
        by = {(r["geometry"], r["shade_model"], r["noise"]): r for r in geo}
        for (g, sh, noise), r in by.items():
            if noise != 0:
                continue
            n = by.get((g, sh, meta["noise_levels"][-1]), r)
            lines.append(
                f"| {g} | {sh} | {r['time_ms']:.2f} | {r['call_ms']:.0f} | {r['compile_s']:.2f} "
                f"| {r['error']:.1e} | {n['error']:.1e} |"
            )
        lines.append("")
    text = "\n".join(lines)
    (out / "findings.md").write_text(text + "\n")
    front = [
        r | {"rank": k + 1}
        for noise in meta["noise_levels"]
        for k, r in enumerate(pareto(rows, noise))
    ]
    _common.write_csv(out / "pareto_front.csv", front, FRONT_COLUMNS)
    return text


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=HERE / "results" / NAME)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=None, help="base size of the solver grid")
    p.add_argument("--sizes", type=str, default=None, help="resolution sweep, e.g. 32,64,128")
    p.add_argument("--solvers", type=str, default=None, help=f"from {','.join(SOLVERS)}")
    p.add_argument("--noise", type=float, default=0.01, help="second noise level (0: none)")
    p.add_argument("--repeat", type=int, default=None)
    p.add_argument("--quick", action="store_true", help="a small run (about 40 s)")
    p.add_argument("--plot-only", action="store_true", help="redraw from the saved data")
    args = p.parse_args()
    q = QUICK if args.quick else {}
    args.size = args.size or q.get("size", 128)
    args.sizes = (
        tuple(int(s) for s in args.sizes.split(","))
        if args.sizes
        else q.get("sizes", (32, 64, 128, 256, 512))
    )
    args.solvers = tuple(args.solvers.split(",")) if args.solvers else q.get("solvers", SOLVERS)
    bad = [s for s in args.solvers if s not in SOLVERS]
    if bad:
        p.error(f"--solvers: unknown {bad}; choose from {','.join(SOLVERS)}")
    args.res_solvers = tuple(
        (s, m) for s, m in q.get("res_solvers", RES_SOLVERS) if s in args.solvers
    )
    args.geometries = q.get("geometries", GEOMETRIES)
    args.repeat = args.repeat or q.get("repeat", 5)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.plot_only:
        run(args.out, args)
    path = plot(args.out)
    text = findings(args.out)
    print(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
