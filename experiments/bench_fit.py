"""How fast is a diffshade fit, against what a user would write by hand?

Question: from the same start on the same 128x128 target (analytic sphere, light 0 at
(1, 1, 1, 0), 7 free parameters: diffuse RGB, specular RGB, shininess), how long until
the parameters are within a relative error of 1e-6, after compilation? Compared:
diffshade's default fit (``ds.fit``: Levenberg-Marquardt with closed-form colors), the
plain solve, ``scipy.optimize.least_squares`` (methods "lm" and "trf") with
finite-difference Jacobians on a NumPy renderer of the same scene written on component
arrays, and Adam (optax, at most 5000 steps, jitted), to the same error or to the best
error Adam reaches within its cap. Two references for what a solve of this one problem
can reach (``lean_lm``: the Jacobian's columns in closed form on the NumPy model's
geometry, ``J^T J`` from one product, one ``lax.while_loop``; ``varpro_newton``: the
colors in closed form, Newton's method on the shininess alone), their runs alternated
with the default fit's, scipy's ``lm`` and Adam's for ratios from the same minutes. Also:
compile times, and a second ``diffshade fit`` process on the same problem reusing the
first's exported programs and their compiled code from JAX's persistent cache. And a
term the image lacks (``bench_bounds``): a Lambert target fitted with specular and
shininess free, against the diffuse-only fit, and ``ds.select_model`` on it. And the
demo's fit (``bench_demo``): a smooth-shaded glut sphere, solved per vertex and on the
pixels. And the compiler options of the fit's programs (``bench_options``): the lean
solve's program compiled with ``_xla.FIT_OPTIONS`` and with XLA's defaults, in one
process.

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
        self.shine = self.lit & (self.ndh > 0)  # where the specular is not 0
        self.log_ndh = np.log(np.where(self.shine, self.ndh, 1.0))
        self.y = target[cov]
        self.keep = self.y < 1.0 - 1e-7

    def color(self, p, xp=np):
        """The unclamped color ``(n, 3)`` and the specular factor ``(n,)`` at ``p``, with
        ``xp`` (``jax.numpy`` under a trace)."""
        spec = xp.where(self.shine, xp.exp(p[6] * self.log_ndh), 0.0)
        return 0.04 + self.ndl[:, None] * p[:3] + spec[:, None] * p[3:6], spec

    def residuals(self, p: np.ndarray) -> np.ndarray:
        spec = np.where(self.lit, self.ndh ** p[6], 0.0)
        color = 0.04 + self.ndl[:, None] * p[None, :3] + spec[:, None] * p[None, 3:6]
        return (np.clip(color, 0, 1) - self.y)[self.keep]


def warm_calls(ds, start, target, kw, repeat):
    """``2 * repeat`` warm ``ds.fit`` calls: each call's wall time and its solve's
    (``FitResult.seconds``) from the same calls, so that the call's ratio to its solve
    does not depend on the machine's speed changing between two loops; and the last
    result."""
    walls, secs = [], []
    for _ in range(2 * repeat):
        t = time.perf_counter()
        r = ds.fit((start, target), FREE, **kw)
        walls.append(time.perf_counter() - t)
        secs.append(r.seconds)
    return walls, secs, r


def bench_diffshade(ds, target, size, repeat):
    start = scene(ds, TRUTH * FACTORS, size)
    out = {}
    for label, kw in (
        ("diffshade default fit", {}),
        ("diffshade plain solve", {"separable": False}),
    ):
        first = ds.fit((start, target), FREE, **kw)
        ds.fit((start, target), FREE, **kw)  # warm-up
        walls, secs, r = warm_calls(ds, start, target, kw, repeat)
        err = float(np.max(np.abs(r.values / TRUTH - 1)))
        out[label] = {
            "seconds": float(np.median(secs)),
            "solve_seconds_first": first.seconds,
            "compile_seconds": first.compile_seconds,
            "call_seconds": float(np.median(walls)),
            "call_over_solve": float(np.median(np.array(walls) / np.array(secs))),
            "steps": r.steps,
            "error": err,
            "method": r.method,
        }
    return out


def warm_with_cache(ds, target, size, repeat) -> dict:
    """The default fit's warm calls with ``ds.enable_cache()`` on (its exported programs
    found by a key per call), in a folder of its own. Run last of the in-process
    benchmarks: JAX keeps writing its persistent cache there once it has started to."""
    from diffshade import _export  # noqa: PLC0415

    start = scene(ds, TRUTH * FACTORS, size)
    with tempfile.TemporaryDirectory() as folder:
        ds.enable_cache(folder)
        try:
            for _ in range(2):  # export, then read back
                ds.fit((start, target), FREE)
            walls, secs, _ = warm_calls(ds, start, target, {}, repeat)
        finally:
            _export.enable(None)
    return {
        "call_seconds_with_cache": float(np.median(walls)),
        "seconds_with_cache": float(np.median(secs)),
    }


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
    from diffshade.cli import DEMO_START  # noqa: PLC0415

    start = ds.lecture_scene(material=ds.Material(**DEMO_START))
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


def lean_linearize(model: NumpyModel):
    """The sum of squares, ``J^T J`` and ``J^T r`` of :class:`NumpyModel`'s residuals at
    ``p``, traceable: the Jacobian's columns in closed form on the precomputed geometry
    (per channel: the diffuse, specular and shininess columns, zero where the clamp is
    active), reduced with the residuals by one ``(n, 12)`` product."""
    import jax.numpy as jnp  # noqa: PLC0415

    m = model
    ndl, y, keep, log_ndh = (jnp.asarray(a) for a in (m.ndl, m.y, m.keep, m.log_ndh))

    def linearize(p):
        color, spec = model.color(p, jnp)
        r = jnp.where(keep, jnp.clip(color, 0, 1) - y, 0.0)
        a = jnp.where(keep & (color > 0) & (color < 1), 1.0, 0.0)
        cols = [a * ndl[:, None], a * spec[:, None], a * (spec * log_ndh)[:, None] * p[3:6], r]
        Z = jnp.stack(cols, axis=-1).reshape(-1, 12)  # channel-major blocks of 4
        G = (Z.T @ Z).reshape(3, 4, 3, 4)[jnp.arange(3), :, jnp.arange(3)]  # (3, 4, 4)
        k, six = jnp.arange(3), jnp.full(3, 6)
        i = jnp.concatenate([k, k + 3, k, k, k + 3])
        j = jnp.concatenate([k, k + 3, k + 3, six, six])
        upper = [G[:, 0, 0], G[:, 1, 1], G[:, 0, 1], G[:, 0, 2], G[:, 1, 2]]
        U = jnp.zeros((7, 7)).at[i, j].set(jnp.concatenate(upper)).at[6, 6].set(G[:, 2, 2].sum())
        H = U + jnp.triu(U, 1).T
        g = jnp.concatenate([G[:, 0, 3], G[:, 1, 3], G[:, 2, 3].sum()[None]])
        return jnp.sum(r * r), H, g

    return linearize


def lean_lm(model: NumpyModel):
    """Levenberg-Marquardt over all 7 parameters of this one problem with nothing else in
    it, a reference for the lean step of a full solve: :func:`lean_linearize` (no
    renderer, no bounds, no scaling beyond Marquardt's), a 7 x 7 solve per step, and one
    ``lax.while_loop``.
    Returns the jitted solve of a start ``p0``: ``(p, steps)``."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    linearize = lean_linearize(model)

    @jax.jit
    def solve(p0):
        def body(c):
            p, lam, k, _, f, H, g = c
            dp = jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), -g)
            new = linearize(p + dp)
            ok = new[0] < f
            small = jnp.max(jnp.abs(dp) / (1e-12 + 1e-10 * jnp.abs(p))) < 1
            pick = lambda a, b: jnp.where(ok, a, b)
            return (
                pick(p + dp, p),
                jnp.where(ok, lam / 3, lam * 2),
                k + 1,
                small,
                *(pick(a, b) for a, b in zip(new, (f, H, g), strict=True)),
            )

        init = (p0, 1e-3, 0, False, *linearize(p0))
        out = jax.lax.while_loop(lambda c: (c[2] < 100) & ~c[3], body, init)
        return out[0], out[2]

    return solve


def explained(A, D, B3, E3, C3):
    """Per channel, for two colors in closed form, one fixed (its basis ``a``) and one
    varying with a parameter (its basis ``s``): the first two derivatives of the sum of
    squares they explain, ``g = b^T G^-1 b`` with ``G = [[A, B], [B, C]]`` and
    ``b = (D, E)``, and the two colors ``G^-1 b``. ``A = sum w a^2`` and ``D = sum w a z``
    are fixed; ``B3``, ``E3`` and ``C3`` are ``B = sum w a s``, ``E = sum w s z`` and
    ``C = sum w s^2`` with their first two derivatives in the parameter (``z``: the
    target less the fixed remainder)."""
    (B, B1, B2), (E, E1, E2), (C, C1, C2) = B3, E3, C3
    det, det1 = A * C - B * B, A * C1 - 2 * B * B1
    det2 = A * C2 - 2 * (B1 * B1 + B * B2)
    num = C * D * D - 2 * B * D * E + A * E * E
    num1 = C1 * D * D - 2 * D * (B1 * E + B * E1) + 2 * A * E * E1
    num2 = C2 * D * D - 2 * D * (B2 * E + 2 * B1 * E1 + B * E2) + 2 * A * (E1**2 + E * E2)
    g = num / det
    g1 = (num1 - g * det1) / det
    g2 = (num2 - 2 * g1 * det1 - g * det2) / det
    return g1, g2, ((C * D - B * E) / det, (A * E - B * D) / det)


def newton_step(d1, d2):
    """The step in ``t`` that maximizes a function with derivatives ``d1`` and ``d2``:
    Newton's where it is concave, an ascent of 0.5 elsewhere, at most 1; and its size."""
    import jax.numpy as jnp  # noqa: PLC0415

    dt = jnp.where(d2 < 0, -d1 / d2, 0.5 * jnp.sign(d1))
    return jnp.clip(dt, -1.0, 1.0), jnp.abs(dt)


def masked_step(newton, tol: float):
    """One step on ``c = (t, last step's size, x at the last t, evaluations)`` by
    ``newton(t) -> (next t, size, x at t)``, which changes nothing once the last step
    was at most ``tol`` (so that a fixed number of them can run without a loop)."""
    import jax.numpy as jnp  # noqa: PLC0415

    def step(c):
        t, last, x, k = c
        t_new, size, x_t = newton(t)
        done = last <= tol  # then keep t and its x
        pick = lambda a, b: jnp.where(done, a, b)
        return pick(t, t_new), pick(last, size), pick(x, x_t), k + pick(0, 1)

    return step


def varpro_newton(model: NumpyModel, unroll: int = 5, tol: float = 1e-9):
    """Variable projection for this one problem, as a reference for a lean separable
    step: for a shininess ``n``, each channel's diffuse and specular colors are the
    unconstrained 2 x 2 least-squares solution on the NumPy model's precomputed geometry
    (unclamped), and Newton's method runs on the sum of squares that they explain,
    ``g = b^T G^-1 b`` summed over the channels, as a function of ``t = log n`` alone.
    With ``s = ndh^n`` and ``L = log ndh``, ``G``, ``b`` and their first two derivatives
    in ``n`` are sums of ``s``, ``s L``, ``s L^2`` (against the diffuse basis and the
    target) and of ``s^2``, ``s^2 L``, ``s^2 L^2``: two small products per step, over the
    pixels the specular reaches. ``unroll`` steps in one program without a loop, then a
    loop only where the last step was still above ``tol``. The answer is checked:
    nonnegative colors and every kept pixel's color strictly inside (0, 1), so that the
    clamp and the bounds are inactive and the point is also a stationary point of the
    clamped problem; where the check fails, :func:`lean_lm` goes on from there. Returns
    ``run(p0)``: ``(p, evaluations)``."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    w, z, on = model.keep.astype(float), model.y - 0.04, model.shine  # (n, 3), (n, 3), (n,)
    A, D = np.sum(w * model.ndl[:, None] ** 2, axis=0), np.sum(w * model.ndl[:, None] * z, axis=0)
    L = jnp.asarray(model.log_ndh[on])
    V = jnp.asarray(np.concatenate([w[on] * model.ndl[on, None], w[on] * z[on], w[on]], axis=1))
    A, D = jnp.asarray(A), jnp.asarray(D)

    def sums(n):
        """Per channel: B = sum w ndl s, E = sum w z s, C = sum w s^2 and their first
        and second derivatives in n."""
        s = jnp.exp(n * L)
        P = jnp.stack([s, s * L, s * L * L]) @ V[:, :6]  # (3, 6): B, E and derivatives
        q = s * s
        Q = jnp.stack([q, q * L, q * L * L]) @ V[:, 6:]  # (3, 3): C / (1, 2, 4) likewise
        return P[:, :3], P[:, 3:], Q * jnp.array([1.0, 2.0, 4.0])[:, None]

    def newton(t):
        n = jnp.exp(t)
        g1, g2, (kd, ks) = explained(A, D, *sums(n))
        dt, size = newton_step(n * jnp.sum(g1), n * n * jnp.sum(g2) + n * jnp.sum(g1))  # in t
        return t + dt, size, jnp.concatenate([kd, ks, n[None]])

    w_all = jnp.asarray(w)

    def checked(p, step):
        color, _ = model.color(p, jnp)
        inside = jnp.all((w_all == 0) | ((color > 0) & (color < 1))) & jnp.all(p[:6] >= 0)
        return inside & (step <= tol) & jnp.all(jnp.isfinite(p))

    step = masked_step(newton, tol)

    @jax.jit
    def fixed(p0):
        c = (jnp.log(p0[6]), jnp.inf, p0, 0)
        for _ in range(unroll):
            c = step(c)
        return c, checked(c[2], c[1])

    @jax.jit
    def more(c):
        c = jax.lax.while_loop(lambda c: (c[1] > tol) & (c[3] < 50), step, c)
        return c, checked(c[2], c[1])

    lean = lean_lm(model)

    def run(p0):
        c, ok = fixed(p0)
        if not bool(ok):
            c, ok = more(c)
        p, k = c[2], int(c[3])
        if not bool(ok):
            p, extra = lean(p)
            k += int(extra)
        return p, k

    return run


def bench_lean(ds, target, size, repeat, adam_steps: int, cap: int = 5000) -> dict:
    """The warm solves of :func:`lean_lm` and :func:`varpro_newton`, their runs
    alternated with the default ``ds.fit``'s (whose solve time is ``FitResult.seconds``),
    scipy's ``lm`` and Adam's (one run of ``cap`` steps, counted for the ``adam_steps``
    it needs to reach 1e-6), so that the ratios among them come from the same minutes
    of the machine. Returns one entry per reference, and the default fit's ratios."""
    import jax  # noqa: PLC0415
    import scipy.optimize as so  # noqa: PLC0415

    model = NumpyModel(size, target)
    p0 = jax.device_put(TRUTH * FACTORS)
    refs, compile_s = {}, {}
    for label, make in (
        ("lean LM reference", lean_lm),
        ("variable projection reference", varpro_newton),
    ):
        refs[label] = make(model)
        t = time.perf_counter()
        jax.block_until_ready(refs[label](p0))
        compile_s[label] = time.perf_counter() - t
    start = scene(ds, TRUTH * FACTORS, size)
    ds.fit((start, target), FREE)
    adam, u0 = adam_solve(ds, target, size, cap)
    jax.block_until_ready(adam(u0))
    times: dict[str, list] = {k: [] for k in (*refs, "fit", "scipy", "adam")}
    last = {}
    for _ in range(2 * repeat):
        t = time.perf_counter()
        jax.block_until_ready(adam(u0))
        times["adam"].append((time.perf_counter() - t) * adam_steps / cap)
        for label, solve in refs.items():
            t = time.perf_counter()
            last[label] = jax.block_until_ready(solve(p0))
            times[label].append(time.perf_counter() - t)
        times["fit"].append(ds.fit((start, target), FREE).seconds)
        t = time.perf_counter()
        so.least_squares(
            model.residuals, TRUTH * FACTORS, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12
        )
        times["scipy"].append(time.perf_counter() - t)
    x = {k: np.array(v) for k, v in times.items()}
    out: dict = {
        "same minutes": {
            "scipy_lm_over_default_fit": float(np.median(x["scipy"] / x["fit"])),
            "adam_over_default_fit": float(np.median(x["adam"] / x["fit"])),
        }
    }
    for label in refs:
        p, k = last[label]
        out[label] = {
            "seconds": float(np.median(x[label])),
            "steps": int(k),
            "error": float(np.max(np.abs(np.asarray(p) / TRUTH - 1))),
            "compile_seconds": compile_s[label],
            "default_fit_over_it": float(np.median(x["fit"] / x[label])),
            "scipy_lm_over_it": float(np.median(x["scipy"] / x[label])),
            "adam_over_it": float(np.median(x["adam"] / x[label])),
        }
    return out


def adam_solve(ds, target, size, cap=5000, lr=1e-2):
    """Adam (optax) on the fit's loss over precomputed fragments: a jitted ``run(u0)`` of
    ``cap`` steps (a ``lax.scan``) that returns the relative error after each, and
    ``u0``, the start (logarithms of the parameters)."""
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
    return run, u0


def bench_adam(ds, target, size, cap=5000, lr=1e-2):
    import jax  # noqa: PLC0415

    run, u0 = adam_solve(ds, target, size, cap, lr)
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


def bench_options(ds, target, size, repeat: int) -> dict:
    """The lean solve's program (``ds.fit``'s default, ``_lean.lean_solve``) compiled with
    ``_xla.FIT_OPTIONS`` (as ``ds.fit`` compiles it) and with XLA's defaults, in this
    process on the same problem: each compiled twice (alternating; the faster kept), then
    run alternately ``repeat * 10`` times each (medians), with their results compared."""
    import equinox as eqx  # noqa: PLC0415
    import jax  # noqa: PLC0415

    from diffshade import _engine, _lean, _xla  # noqa: PLC0415

    fit = lambda: ds.fit((scene(ds, TRUTH * FACTORS, size), target), FREE)  # noqa: E731
    problem, u0, solver, _, shared = _common.first_call_arguments(_engine, "_solve_lean", fit)
    arrays, rest = eqx.partition(problem, eqx.is_array)
    options = {"FIT_OPTIONS": _xla.FIT_OPTIONS, "XLA defaults": None}
    compiled, compile_s = {}, {k: [] for k in options}
    for k in range(2):
        for label, opts in options.items():
            # Another tolerance each round (below rounding): a program of its own to compile.
            def run(a, u, k=k):
                problem = eqx.combine(a, rest)
                return _lean.lean_solve(
                    problem, u, solver.rtol + k * 1e-300, solver.atol, 256, shared
                )[:5]

            lowered = jax.jit(run, compiler_options=opts).lower(arrays, u0)
            t = time.perf_counter()
            compiled[label] = lowered.compile()
            compile_s[label].append(time.perf_counter() - t)
    times = {k: [] for k in options}
    for _ in range(repeat * 10):
        for label, c in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(c(arrays, u0))
            times[label].append(time.perf_counter() - t)
    outs = {label: [np.asarray(x) for x in c(arrays, u0)] for label, c in compiled.items()}
    a, b = outs.values()
    out = {
        label: {"compile_seconds": min(compile_s[label]), "seconds": float(np.median(times[label]))}
        for label in options
    }
    out["compile_ratio"] = (
        out["FIT_OPTIONS"]["compile_seconds"] / out["XLA defaults"]["compile_seconds"]
    )
    out["run_ratio"] = out["FIT_OPTIONS"]["seconds"] / out["XLA defaults"]["seconds"]
    out["steps"] = [int(a[2]), int(b[2])]
    out["max_relative_difference"] = float(np.max(np.abs(a[0] / b[0] - 1)))
    return out


MINIMAL_LM = """
import sys, time, json, numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import equinox as eqx
import diffshade as ds
from diffshade._render import shade_samples
ds.set_cpu_flags()
size, what = int(sys.argv[1]), sys.argv[2]
truth, factors = np.array(json.loads(sys.argv[3])), np.array(json.loads(sys.argv[4]))
def scene(v):
    m = ds.Material(diffuse=v[:3], specular=v[3:6], shininess=float(v[6]))
    return ds.lecture_scene(geometry=ds.Sphere(), viewport=ds.Viewport(size, size), material=m)
target = np.asarray(ds.render(scene(truth)))
start = scene(truth * factors)
free = "material.diffuse,material.specular,material.shininess"
if what in ("fit", "cached"):
    if what == "cached":
        ds.enable_cache(sys.argv[5])
    jax.block_until_ready(jnp.zeros(1))
    t0 = time.perf_counter()
    r = ds.fit((start, target), free)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_seconds": wall, "compile_seconds": r.compile_seconds,
                      "steps": r.steps, "error": float(np.max(np.abs(r.values / truth - 1)))}))
    raise SystemExit
if what == "demo":  # the demo's fit: the lecture's GLUT sphere, smooth, 500x500
    from diffshade.cli import DEMO_START
    material = ds.Material(**DEMO_START)
    image = np.asarray(ds.render(ds.lecture_scene()))
    jax.block_until_ready(jnp.zeros(1))
    t0 = time.perf_counter()
    r = ds.fit((ds.lecture_scene(material=material), image), free)
    print(json.dumps({"wall_seconds": time.perf_counter() - t0, "steps": r.steps}))
    raise SystemExit
frags = ds.fragments(start).compact()
y = jnp.asarray(target.reshape(-1, 3)[np.asarray(frags.pixels)])
w = (y < 1 - 1e-7).astype(y.dtype)
t0 = time.perf_counter()
# ---- the minimal LM: normal equations, one while_loop (about 20 lines)
m = start.material
def res(p):
    s = eqx.tree_at(lambda t: (t.material.diffuse, t.material.specular, t.material.shininess),
        start, (m.diffuse.at[:3].set(p[:3]), m.specular.at[:3].set(p[3:6]), p[6]))
    return (w * (shade_samples(s, frags)[0] - y)).reshape(-1)
def lin(p):
    J = jax.jacfwd(res)(p); r = res(p)
    return r @ r, J.T @ J, J.T @ r
@jax.jit
def lm(p0):
    def body(c):
        p, lam, k, _ = c
        f, H, g = lin(p)
        dp = jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), -g)
        ok = res(p + dp) @ res(p + dp) < f
        small = jnp.max(jnp.abs(dp) / (1e-12 + 1e-10 * jnp.abs(p))) < 1
        return (jnp.where(ok, p + dp, p), jnp.where(ok, lam / 3, lam * 2), k + 1, small)
    cond = lambda c: (c[2] < 100) & ~c[3]
    return jax.lax.while_loop(cond, body, (p0, 1e-3, 0, False))
p0 = jnp.asarray(truth * factors)
compiled = lm.lower(p0).compile()
compile_s = time.perf_counter() - t0
p, _, k, _ = jax.block_until_ready(compiled(p0))
times = []
for _ in range(15):
    t = time.perf_counter()
    jax.block_until_ready(compiled(p0))
    times.append(time.perf_counter() - t)
print(json.dumps({"compile_seconds": compile_s, "seconds": float(np.median(times)), "steps": int(k),
                  "error": float(np.max(np.abs(np.asarray(p) / truth - 1)))}))
"""


def bench_first(size: int, runs: int = 3) -> dict:
    """The first fit in a fresh process (no compilation cache), against a minimal jitted
    Levenberg-Marquardt on the same residuals (``MINIMAL_LM``: the lighting of
    ``shade_samples`` on precomputed fragments, ``jacfwd``, normal equations, one
    ``lax.while_loop``): its trace and compile time; medians of ``runs`` processes each.
    Also the demo's first fit (``"demo"``: the GLUT sphere at 500x500, per vertex), and
    with ``ds.enable_cache`` (a fresh folder): the process that fills it, and the
    median of ``runs`` later ones.
    The minimal LM closes over its fragments and target: they are constants of its
    program, and XLA folds the lighting's geometry (one residual evaluation measured
    0.07 ms so against 0.2 ms with them as arguments, as ``ds.fit`` passes them)."""
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    args = [str(size), json.dumps(TRUTH.tolist()), json.dumps(FACTORS.tolist())]
    out: dict = {"lm": [], "fit": [], "demo": []}
    for _ in range(runs):
        for what in ("lm", "fit", "demo"):
            r = subprocess.run(
                [sys.executable, "-c", MINIMAL_LM, args[0], what, *args[1:]],
                capture_output=True,
                text=True,
                env=env,
                check=True,
            )
            out[what].append(json.loads(r.stdout.strip().splitlines()[-1]))
    # With ``ds.enable_cache``: one process that fills a fresh cache, then ``runs`` more.
    on = {k: v for k, v in env.items() if k != "JAX_ENABLE_COMPILATION_CACHE"}
    with tempfile.TemporaryDirectory() as tmp:
        cached = []
        for _ in range(runs + 1):
            r = subprocess.run(
                [sys.executable, "-c", MINIMAL_LM, args[0], "cached", *args[1:], tmp],
                capture_output=True,
                text=True,
                env=on,
                check=True,
            )
            cached.append(json.loads(r.stdout.strip().splitlines()[-1]))
    med = lambda rows, key: float(np.median([x[key] for x in rows]))
    return {
        "minimal LM": {
            "compile_seconds": med(out["lm"], "compile_seconds"),
            "seconds": med(out["lm"], "seconds"),
            "steps": out["lm"][0]["steps"],
            "error": max(x["error"] for x in out["lm"]),
        },
        "first ds.fit": {
            "wall_seconds": med(out["fit"], "wall_seconds"),
            "compile_seconds": med(out["fit"], "compile_seconds"),
        },
        "first demo fit": {
            "wall_seconds": med(out["demo"], "wall_seconds"),
            "steps": out["demo"][0]["steps"],
        },
        "first ds.fit filling ds.enable_cache": cached[0],
        "first ds.fit, later process with ds.enable_cache": {
            "wall_seconds": med(cached[1:], "wall_seconds"),
            "compile_seconds": med(cached[1:], "compile_seconds"),
        },
        "runs": runs,
    }


JAX_ALONE = "import jax, equinox, optimistix; jax.numpy.zeros(1).block_until_ready()"


def bench_cache(ds, target, size, runs: int = 5) -> dict:
    """``diffshade fit`` processes on one problem with a fresh persistent cache: the
    first (which fills it), then ``runs`` more, against ``runs`` processes that only
    import JAX, equinox and optimistix and compute once (``JAX_ALONE``), alternating."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        truth = scene(ds, TRUTH, size)
        ds.write_image(tmp / "t.exr", target, scene=truth)
        ds.save_scene(scene(ds, TRUTH * FACTORS, size), tmp / "start.json")
        env = dict(os.environ, DIFFSHADE_CACHE=str(tmp / "cache"))
        command = [sys.executable, "-m", "diffshade", "fit", "--free", FREE]
        fits, alone = [], []
        for k in range(runs + 1):
            t = time.perf_counter()
            r = subprocess.run(
                [*command, "start.json", "t.exr", "--json"],
                cwd=tmp,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            fits.append(
                {
                    "process_seconds": time.perf_counter() - t,
                    "compile_seconds": json.loads(r.stdout)["compile_seconds"],
                }
            )
            if k:
                t = time.perf_counter()
                subprocess.run([sys.executable, "-c", JAX_ALONE], env=env, check=True)
                alone.append(time.perf_counter() - t)
        later = [f["process_seconds"] for f in fits[1:]]
        return {
            "first": fits[0],
            "later": fits[1:],
            "later_median_seconds": float(np.median(later)),
            "jax_alone_median_seconds": float(np.median(alone)),
            "runs": runs,
        }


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
    adam_steps = results["Adam (optax, lr 1e-2, <= 5000 steps)"]["steps"]
    references = bench_lean(ds, target, args.size, args.repeat, adam_steps)
    same_minutes = references.pop("same minutes")
    results.update(references)
    results["diffshade default fit"].update(same_minutes)
    cache = bench_cache(ds, target, args.size)
    first = bench_first(args.size)
    bounds = bench_bounds(ds, args.size, args.repeat)
    demo = bench_demo(ds, max(3, args.repeat // 3))
    # Before warm_with_cache, which leaves JAX's cache on a folder that it then removes.
    options = bench_options(ds, target, args.size, args.repeat)
    results["diffshade default fit"].update(warm_with_cache(ds, target, args.size, args.repeat))
    default = results["diffshade default fit"]
    print(
        f"fit benchmark: {args.size}x{args.size} analytic sphere, 7 free parameters, "
        "float64, time to relative error 1e-6 after compilation (medians)"
    )
    for label, r in results.items():
        ratio = r["seconds"] / default["seconds"]
        extra = f", compile {r['compile_seconds']:.2f} s" if "compile_seconds" in r else ""
        if "call_over_solve" in r:
            extra += (
                f"; the whole call {1e3 * r['call_seconds']:.2f} ms, "
                f"{r['call_over_solve']:.2f}x its solve"
            )
        if "call_seconds_with_cache" in r:
            extra += f" ({1e3 * r['call_seconds_with_cache']:.2f} ms with ds.enable_cache)"
        note = ""
        if "reached_1e-6" in r and not r["reached_1e-6"]:
            note = f" (did not reach 1e-6 in 5000 steps; best {r['best_error']:.1e})"
        print(
            f"  {label:44s} {1e3 * r['seconds']:9.2f} ms  {ratio:7.1f}x  error "
            f"{r['error']:.1e}  steps {r['steps']}{extra}{note}"
        )
    print(
        "  first fit in a fresh process, no compilation cache (medians of "
        f"{first['runs']}): {first['first ds.fit']['wall_seconds']:.2f} s wall, compile "
        f"{first['first ds.fit']['compile_seconds']:.2f} s; a minimal jitted LM on the same "
        f"residuals traces and compiles in {first['minimal LM']['compile_seconds']:.2f} s "
        f"({first['first ds.fit']['wall_seconds'] / first['minimal LM']['compile_seconds']:.1f}x)"
        f", solves in {1e3 * first['minimal LM']['seconds']:.2f} ms "
        f"({first['minimal LM']['seconds'] / default['seconds']:.2f}x the default fit), "
        f"{first['minimal LM']['steps']} steps; the demo's first fit (GLUT sphere, 500x500) "
        f"{first['first demo fit']['wall_seconds']:.2f} s"
    )
    default_same = results["diffshade default fit"]
    print(
        "  alternated in the same minutes: the default fit "
        f"{default_same['scipy_lm_over_default_fit']:.1f}x scipy lm, "
        f"{default_same['adam_over_default_fit']:.1f}x Adam"
    )
    for label in ("lean LM reference", "variable projection reference"):
        ref = results[label]
        print(
            f"    {label}: {ref['scipy_lm_over_it']:.1f}x scipy lm, {ref['adam_over_it']:.1f}x "
            f"Adam; the default fit takes {ref['default_fit_over_it']:.2f}x its time"
        )
    filled, later = (
        first["first ds.fit filling ds.enable_cache"],
        first["first ds.fit, later process with ds.enable_cache"],
    )
    print(
        f"  with ds.enable_cache(): the process that fills it {filled['wall_seconds']:.2f} s "
        f"(compile {filled['compile_seconds']:.2f} s), later processes' first fit "
        f"{later['wall_seconds']:.2f} s (compile {later['compile_seconds']:.2f} s)"
    )
    print(
        "  persistent compilation cache, `diffshade fit` processes: the first "
        f"{cache['first']['process_seconds']:.2f} s (compile "
        f"{cache['first']['compile_seconds']:.2f} s), then median "
        f"{cache['later_median_seconds']:.2f} s of {cache['runs']}; `{JAX_ALONE}`: median "
        f"{cache['jax_alone_median_seconds']:.2f} s (+"
        f"{cache['later_median_seconds'] - cache['jax_alone_median_seconds']:.2f} s)"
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
    fo, xd = options["FIT_OPTIONS"], options["XLA defaults"]
    print(
        "  the lean solve's program with _xla.FIT_OPTIONS (as ds.fit compiles it) against "
        f"XLA's defaults, in this process: compile {fo['compile_seconds']:.2f} s against "
        f"{xd['compile_seconds']:.2f} s ({options['compile_ratio']:.2f}x), run "
        f"{1e3 * fo['seconds']:.2f} ms against {1e3 * xd['seconds']:.2f} ms "
        f"({options['run_ratio']:.2f}x); steps {options['steps']}, values apart by "
        f"{options['max_relative_difference']:.1e} at most"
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
                "first": first,
                "bounds": bounds,
                "demo": demo,
                "fit options": options,
            },
        )


if __name__ == "__main__":
    main()
