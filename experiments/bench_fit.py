"""How fast is a diffshade fit, against what a user would write by hand?

Question: from the same start on the same 128x128 target (analytic sphere, light 0 at
(1, 1, 1, 0), 7 free parameters: diffuse RGB, specular RGB, shininess), how long until
the parameters are within a relative error of 1e-6, after compilation? Compared:
diffshade's default fit (``ds.fit``: Levenberg-Marquardt with closed-form colors), the
plain solve, ``scipy.optimize.least_squares`` (methods "lm" and "trf") with
finite-difference Jacobians on a NumPy renderer of the same scene written on component
arrays, and Adam (optax, at most 5000 steps, jitted), to the same error or to the best
error Adam reaches within its cap. Also: compile times, and a second ``diffshade fit``
process on the same problem reusing compiled code from JAX's persistent cache. And a
term the image lacks (``bench_bounds``): a Lambert target fitted with specular and
shininess free, against the diffuse-only fit, and ``ds.select_model`` on it. And the
demo's fit (``bench_demo``): a smooth-shaded glut sphere, solved per vertex and on the
pixels.

Run: ``python experiments/bench_fit.py [--size 128] [--repeat 15] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402
import numpy as np  # noqa: E402
from _common import median_time  # noqa: E402

TRUTH = np.array([0.6, 0.4, 0.3, 0.8, 0.7, 0.9, 25.0])
FACTORS = np.array([1.5, 0.7, 1.8, 0.6, 1.4, 1.3, 1.7])
FREE = "material.diffuse,material.specular,material.shininess"


def scene(ds, values, size):
    m = ds.Material(diffuse=values[:3], specular=values[3:6], shininess=float(values[6]))
    return ds.lecture_scene(geometry=ds.Sphere(), viewport=ds.Viewport(size, size), material=m)


class NumpyModel:
    """The same image on component arrays: geometry once, then the lighting equation per
    parameter vector (clamped, saturated target pixels left out, as diffshade does)."""

    def __init__(self, size: int, target: np.ndarray):
        x = -1.5 + 3 * (np.arange(size) + 0.5) / size
        X, Y = np.meshgrid(x, -x)
        cov = X**2 + Y**2 <= 1
        nx, ny = X[cov], Y[cov]
        nz = np.sqrt(1 - nx**2 - ny**2)
        L = np.ones(3) / np.sqrt(3)
        H = (L + [0, 0, 1]) / np.linalg.norm(L + [0, 0, 1])
        self.ndl = np.maximum(nx * L[0] + ny * L[1] + nz * L[2], 0)
        self.ndh = np.maximum(nx * H[0] + ny * H[1] + nz * H[2], 0)
        self.lit = self.ndl > 0
        self.y = target[cov]
        self.keep = self.y < 1.0 - 1e-7

    def residuals(self, p: np.ndarray) -> np.ndarray:
        spec = np.where(self.lit, self.ndh ** p[6], 0.0)
        color = 0.04 + self.ndl[:, None] * p[None, :3] + spec[:, None] * p[None, 3:6]
        return (np.clip(color, 0, 1) - self.y)[self.keep]


def bench_diffshade(ds, target, size, repeat):
    start = scene(ds, TRUTH * FACTORS, size)
    out = {}
    for label, kw in (
        ("diffshade default fit", {}),
        ("diffshade plain solve", {"separable": False}),
    ):
        first = ds.fit((start, target), FREE, **kw)
        r = None

        def run(kw=kw):
            nonlocal r
            r = ds.fit((start, target), FREE, **kw)

        wall = median_time(run, repeat)
        err = float(np.max(np.abs(r.values / TRUTH - 1)))
        # `seconds` of one call is noisy: the median over repeated calls.
        secs = [ds.fit((start, target), FREE, **kw).seconds for _ in range(repeat)]
        out[label] = {
            "seconds": float(np.median(secs)),
            "solve_seconds_first": first.seconds,
            "compile_seconds": first.compile_seconds,
            "call_seconds": wall,
            "steps": r.steps,
            "error": err,
            "method": r.method,
        }
    return out


LAMBERT_CODE = """
import sys, time, json, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import diffshade as ds
ds.set_cpu_flags()
size, what = int(sys.argv[1]), sys.argv[2]
g = lambda v: (v, v, v, 1.0)
sc = lambda **m: ds.Scene(viewport=ds.Viewport(size, size), geometry=ds.Sphere(),
    lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),), material=ds.Material(**m))
target = np.asarray(ds.render(sc(diffuse=g(0.5), specular=g(0.0))))
start = sc(diffuse=g(0.4), specular=g(0.3), shininess=20.0)
t0 = time.perf_counter()
if what == "fit":
    ds.fit((start, target), "material.ambient,material.diffuse,"
           "material.specular,material.shininess")
else:
    ds.select_model((start, target))
print(json.dumps({"seconds": time.perf_counter() - t0}))
"""


def lambert_scenes(ds, size):
    g = lambda v: (v, v, v, 1.0)

    def sc(**m):
        return ds.Scene(
            viewport=ds.Viewport(size, size),
            geometry=ds.Sphere(),
            lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
            material=ds.Material(**m),
        )

    target = np.asarray(ds.render(sc(diffuse=g(0.5), specular=g(0.0))))
    return sc, g, target


def bench_bounds(ds, size, repeat):
    """A term the image lacks: a Lambert target (specular 0) fitted with diffuse,
    specular and shininess free from specular 0.3, shininess 20, against the
    diffuse-only fit of the same target (warm solves, medians, one run); and
    ``ds.select_model`` on it, warm against one warm fit of its largest candidate that
    applies (ambient, diffuse, specular, shininess), and first calls in fresh processes
    without a compilation cache."""
    sc, g, target = lambert_scenes(ds, size)
    start = sc(diffuse=g(0.4), specular=g(0.3), shininess=20.0)
    start0 = sc(diffuse=g(0.4), specular=g(0.0), shininess=20.0)
    largest = "material.ambient,material.diffuse,material.specular,material.shininess"
    out = {}
    for label, s, free in (
        ("diffuse only", start0, "material.diffuse"),
        ("diffuse, specular, shininess", start, FREE),
        ("largest candidate", start, largest),
    ):
        r = ds.fit((s, target), free)
        secs = [ds.fit((s, target), free).seconds for _ in range(repeat)]
        wall = median_time(lambda s=s, free=free: ds.fit((s, target), free), repeat)
        out[label] = {
            "seconds": float(np.median(secs)),
            "call_seconds": wall,
            "steps": r.steps,
            "status": r.status,
            "at_bound": r.at_bound,
        }
    sel = ds.select_model((start, target))
    out["select_model"] = {
        "call_seconds": median_time(lambda: ds.select_model((start, target)), repeat),
        "chosen": sel.name,
    }
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    for what in ("fit", "select"):
        runs = []
        for _ in range(3):
            r = subprocess.run(
                [sys.executable, "-c", LAMBERT_CODE, str(size), what],
                capture_output=True,
                text=True,
                env=env,
                check=True,
            )
            runs.append(json.loads(r.stdout.strip().splitlines()[-1])["seconds"])
        out[f"first {what} in a fresh process"] = {"call_seconds": float(np.median(runs))}
    return out


DEMO_FREE = "material.diffuse,material.specular,material.shininess"


def bench_demo(ds, repeat):
    """The demo's fit (``diffshade demo``: the lecture's glut sphere, smooth, 500x500,
    from its perturbed start): per vertex (the default), and on the pixels as before,
    plain and separable-then-plain (``_reduce`` switched off for those two)."""
    import diffshade._fit as fit_module  # noqa: PLC0415

    truth = ds.lecture_scene()
    image = np.asarray(ds.render(truth))
    material = ds.Material(diffuse=(0.7, 0.35, 0.6), specular=(0.6, 0.8, 1.3), shininess=40.0)
    start = ds.lecture_scene(material=material)
    want = np.array([0.5] * 3 + [1.0] * 3 + [25.0])
    reduce_view = fit_module.reduce_view
    out = {}
    for label, kw, per_vertex in (
        ("per vertex (default)", {}, True),
        ("pixels, plain", {"separable": False}, False),
        ("pixels, separable then plain", {"separable": True}, False),
    ):
        fit_module.reduce_view = reduce_view if per_vertex else (lambda *a, **k: None)
        try:
            first = ds.fit((start, image), DEMO_FREE, **kw)
            runs = [ds.fit((start, image), DEMO_FREE, **kw) for _ in range(repeat)]
        finally:
            fit_module.reduce_view = reduce_view
        r = runs[-1]
        out[label] = {
            "seconds": float(np.median([x.seconds for x in runs])),
            "solve_seconds_first": first.seconds,
            "steps": r.steps,
            "method": r.method,
            "error": float(np.max(np.abs(r.values / want - 1))),
        }
    return out


def bench_scipy(target, size, repeat):
    import scipy.optimize as so  # noqa: PLC0415

    model = NumpyModel(size, target)
    p0 = TRUTH * FACTORS
    out = {}
    for method in ("lm", "trf"):
        res = {}

        def run(method=method, res=res):
            res["r"] = so.least_squares(
                model.residuals, p0, method=method, xtol=1e-12, ftol=1e-12, gtol=1e-12
            )

        secs = median_time(run, max(3, repeat // 3))
        r = res["r"]
        out[f"scipy least_squares {method} (finite differences)"] = {
            "seconds": secs,
            "steps": int(r.nfev),
            "error": float(np.max(np.abs(r.x / TRUTH - 1))),
        }
    return out


def bench_adam(ds, target, size, cap=5000, lr=1e-2):
    import equinox as eqx  # noqa: PLC0415
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import optax  # noqa: PLC0415

    from diffshade._render import shade_samples  # noqa: PLC0415

    base = scene(ds, TRUTH * FACTORS, size)
    frags = ds.fragments(base).compact()
    y = jnp.asarray(target.reshape(-1, 3)[np.asarray(frags.pixels)])
    w = (y < 1 - 1e-7).astype(y.dtype)

    def loss(u):
        p = jnp.exp(u)
        s = eqx.tree_at(
            lambda t: (t.material.diffuse, t.material.specular, t.material.shininess),
            base,
            (
                base.material.diffuse.at[:3].set(p[:3]),
                base.material.specular.at[:3].set(p[3:6]),
                p[6],
            ),
        )
        c, _ = shade_samples(s, frags)
        return 0.5 * jnp.sum(w * (c - y) ** 2)

    opt = optax.adam(lr)
    truth = jnp.asarray(TRUTH)

    @jax.jit
    def run(u0):
        def step(carry, _):
            u, st = carry
            g = jax.grad(loss)(u)
            upd, st = opt.update(g, st)
            u = optax.apply_updates(u, upd)
            return (u, st), jnp.max(jnp.abs(jnp.exp(u) / truth - 1))

        (_, _), errs = jax.lax.scan(step, (u0, opt.init(u0)), None, length=cap)
        return errs

    u0 = jnp.log(jnp.asarray(TRUTH * FACTORS))
    t = time.perf_counter()
    jax.block_until_ready(run(u0))
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    errs = np.asarray(jax.block_until_ready(run(u0)))
    total = time.perf_counter() - t
    hit = np.flatnonzero(errs <= 1e-6)
    steps = int(hit[0]) + 1 if len(hit) else cap
    return {
        "Adam (optax, lr 1e-2, <= 5000 steps)": {
            "seconds": total * steps / cap,
            "steps": steps,
            "error": float(errs[steps - 1]),
            "best_error": float(errs.min()),
            "reached_1e-6": bool(len(hit)),
            "compile_seconds": compile_s,
        }
    }


def bench_cache(ds, target, size):
    """Two `diffshade fit` processes on one problem, with a fresh persistent cache."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        truth = scene(ds, TRUTH, size)
        ds.write_image(tmp / "t.exr", target, scene=truth)
        ds.save_scene(scene(ds, TRUTH * FACTORS, size), tmp / "start.json")
        env = dict(os.environ, DIFFSHADE_CACHE=str(tmp / "cache"))
        runs = []
        for _ in range(2):
            t = time.perf_counter()
            r = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "diffshade",
                    "fit",
                    "--free",
                    FREE,
                    "start.json",
                    "t.exr",
                    "--json",
                ],
                cwd=tmp,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            out = json.loads(r.stdout)
            runs.append(
                {
                    "process_seconds": time.perf_counter() - t,
                    "compile_seconds": out["compile_seconds"],
                }
            )
        return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--repeat", type=int, default=15)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()

    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    jax.config.update("jax_enable_x64", True)
    target = np.asarray(ds.render(scene(ds, TRUTH, args.size)))
    results = {}
    results.update(bench_diffshade(ds, target, args.size, args.repeat))
    results.update(bench_scipy(target, args.size, args.repeat))
    results.update(bench_adam(ds, target, args.size))
    cache = bench_cache(ds, target, args.size)
    bounds = bench_bounds(ds, args.size, args.repeat)
    demo = bench_demo(ds, max(3, args.repeat // 3))
    default = results["diffshade default fit"]
    print(
        f"fit benchmark: {args.size}x{args.size} analytic sphere, 7 free parameters, "
        "float64, time to relative error 1e-6 after compilation (medians)"
    )
    for label, r in results.items():
        ratio = r["seconds"] / default["seconds"]
        extra = f", compile {r['compile_seconds']:.2f} s" if "compile_seconds" in r else ""
        note = ""
        if "reached_1e-6" in r and not r["reached_1e-6"]:
            note = f" (did not reach 1e-6 in 5000 steps; best {r['best_error']:.1e})"
        print(
            f"  {label:44s} {1e3 * r['seconds']:9.2f} ms  {ratio:7.1f}x  error "
            f"{r['error']:.1e}  steps {r['steps']}{extra}{note}"
        )
    print(
        "  persistent compilation cache, two `diffshade fit` processes: compile "
        f"{cache[0]['compile_seconds']:.2f} s then {cache[1]['compile_seconds']:.2f} s "
        f"(process {cache[0]['process_seconds']:.1f} s then {cache[1]['process_seconds']:.1f} s)"
    )
    only = bounds["diffuse only"]["seconds"]
    print(f"  a Lambert target (specular 0), {args.size}x{args.size}, warm solves (medians):")
    for label in ("diffuse only", "diffuse, specular, shininess", "largest candidate"):
        b = bounds[label]
        print(
            f"    {label:30s} {1e3 * b['seconds']:8.2f} ms  {b['seconds'] / only:5.2f}x the "
            f"diffuse-only solve; {b['steps']} steps, {b['status']}, at bound {b['at_bound']}"
        )
    big = bounds["largest candidate"]
    first_sel = bounds["first select in a fresh process"]["call_seconds"]
    first_fit = bounds["first fit in a fresh process"]["call_seconds"]
    print(
        f"    select_model: warm {1e3 * bounds['select_model']['call_seconds']:.1f} ms, "
        f"{bounds['select_model']['call_seconds'] / big['call_seconds']:.2f}x one warm fit "
        f"of its largest candidate (chose {bounds['select_model']['chosen']}); first call in "
        f"a fresh process {first_sel:.2f} s, {first_sel / first_fit:.2f}x that candidate's "
        "first fit"
    )
    print(
        "  the demo's fit (glut sphere, smooth, 500x500), warm solves (medians), against the "
        f"{args.size}x{args.size} analytic default solve:"
    )
    for label, x in demo.items():
        print(
            f"    {label:30s} {1e3 * x['seconds']:8.2f} ms  "
            f"{x['seconds'] / default['seconds']:6.1f}x; {x['steps']} steps, error "
            f"{x['error']:.1e} ({x['method']})"
        )
    if args.out:
        meta = {"hardware": _common.hardware(), "versions": _common.versions()}
        _common.write_json(
            args.out,
            {
                **meta,
                "size": args.size,
                "results": results,
                "cache": cache,
                "bounds": bounds,
                "demo": demo,
            },
        )


if __name__ == "__main__":
    main()
