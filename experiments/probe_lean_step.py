"""Can ``ds.fit``'s separable solve take a lean step on its own problem?

Question: on ``bench_fit``'s problem (a 128x128 analytic sphere, diffuse and specular
RGB in closed form, the shininess the one nonlinear parameter), how fast is a step of
Newton's method on the sum of squares that the closed-form colors explain, computed
from weighted sums of the basis images and their first two derivatives in ``t = log n``
(nested JVPs of diffshade's own lighting model), against the general separable solve
program (the one ``ds.fit`` ran before its lean solve, ``diffshade._lean``, and still
runs where that one fails)? Two forms, each 5 steps in one program without a loop:

- **general**: per channel, one Gram matrix of the bases, their two derivatives and the
  target (``3K + 3`` columns over all residuals);
- **structured**: the problem's structure found on the host once, from the bases and
  their tangent at the start (which bases vary with ``t``, on which pixels, whether
  the channels share them); the constant bases' sums computed once per solve, and per
  step only the varying basis and its derivatives, on its pixels.

The colors are the unconstrained closed form (no bounds, no clamp): a prototype of the
step, not of the solve's checks. Their runs alternate with that general separable
program, called on the same problem, so the ratios come from the same minutes.

Run: ``python experiments/probe_lean_step.py [--size 128] [--repeat 30] [--out F.json]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402
import bench_fit  # noqa: E402
import numpy as np  # noqa: E402
from bench_fit import explained, masked_step, newton_step  # noqa: E402

STEPS = 5
TOL = 1e-9


def capture_problem(ds, start, target, free):
    """The separable problem ``ds.fit`` builds for ``(start, target)``, and the arguments
    its separable solve program is called with: ``(problem, u0, solver, max_steps)``."""
    from diffshade import _engine  # noqa: PLC0415

    # The general separable program: ``ds.fit`` takes its lean solve (``_lean``) first.
    return _common.first_call_arguments(
        _engine,
        "_solve_separable",
        lambda: ds.fit((start, target), free),
        lean_applies=lambda *a: False,
    )


def _stacks(t, problem):
    """The basis images of the closed-form colors and the fixed remainder at shininess
    ``exp(t)``: ``(K + 1, n, C)``, the views' residuals one after the other."""
    import jax.numpy as jnp  # noqa: PLC0415

    from diffshade._separable import _bases  # noqa: PLC0415

    out = [jnp.stack([*basis, rest]) for basis, rest in _bases(jnp.exp(t)[None], problem)]
    return jnp.concatenate(out, axis=1)


def _derivatives(f, t):
    """``f(t)`` and its first two derivatives, by nested forward mode."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    one = jnp.ones_like(t)
    first = lambda t: jax.jvp(f, (t,), (one,))
    (v, d1), (_, d2) = first(t), jax.jvp(lambda t: first(t)[1], (t,), (one,))
    return v, d1, d2


def _weights(problem):
    import jax.numpy as jnp  # noqa: PLC0415

    w = jnp.concatenate([v.sqrt_w**2 for v in problem.views])
    y = jnp.concatenate([v.target for v in problem.views])
    return w, y


def _steps(newton, t, x0):
    """``STEPS`` steps of ``newton(t) -> (next t, size, x at t)`` without a loop
    (:func:`bench_fit.masked_step`): ``(t, last step's size, x)``."""
    import jax.numpy as jnp  # noqa: PLC0415

    step, c = masked_step(newton, TOL), (t, jnp.inf, x0, 0)
    for _ in range(STEPS):
        c = step(c)
    return c[:3]


def general_solve(K: int):
    """The general form: jitted ``solve(t0, problem) -> (t, last step, colors (C, K))``."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    k0, k1, k2, zi = np.arange(K), np.arange(K, 2 * K), np.arange(2 * K, 3 * K), 3 * K

    def step(t, problem):
        S0, S1, S2 = _derivatives(lambda t: _stacks(t, problem), t)
        w, y = _weights(problem)
        X = jnp.concatenate([S0[:K], S1[:K], S2[:K], jnp.stack([y - S0[K], -S1[K], -S2[K]])])
        G = jnp.einsum("inc,nc,jnc->cij", X, w, X)  # (C, 3K + 3, 3K + 3)
        Gm = G[:, k0][:, :, k0]
        G1 = G[:, k1][:, :, k0] + G[:, k0][:, :, k1]
        G2 = G[:, k2][:, :, k0] + 2 * G[:, k1][:, :, k1] + G[:, k0][:, :, k2]
        r = G[:, k0, zi]
        r1 = G[:, k1, zi] + G[:, k0, zi + 1]
        r2 = G[:, k2, zi] + 2 * G[:, k1, zi + 1] + G[:, k0, zi + 2]
        solve = lambda A, b: jnp.linalg.solve(A, b[..., None])[..., 0]
        mv = lambda A, v: jnp.einsum("cij,cj->ci", A, v)
        dot = lambda a, b: jnp.sum(a * b, axis=-1)
        x = solve(Gm, r)
        x1 = solve(Gm, r1 - mv(G1, x))
        phi1 = 2 * dot(r1, x) - dot(x, mv(G1, x))
        phi2 = 2 * dot(r2, x) + 2 * dot(r1, x1) - 2 * dot(x, mv(G1, x1)) - dot(x, mv(G2, x))
        # The remainder's own sum of squares (its derivatives: 0 where it does not vary).
        s1, s2 = 2 * G[:, zi, zi + 1], 2 * (G[:, zi + 1, zi + 1] + G[:, zi, zi + 2])
        dt, size = newton_step(jnp.sum(phi1 - s1), jnp.sum(phi2 - s2))
        return t + dt, size, x

    def solve(t, problem):
        x0 = jnp.zeros((problem.views[0].target.shape[1], K), t.dtype)
        return _steps(lambda t: step(t, problem), t, x0)

    return jax.jit(solve)


def structure(problem, t0):
    """On the host, from the bases and their tangent at ``t0``: the bases that vary with
    ``t`` (indices, the remainder as ``K``), the pixels where they do, and whether the
    channels share every basis."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    f = jax.jit(lambda t: jax.jvp(lambda t: _stacks(t, problem), (t,), (jnp.ones_like(t),)))
    S0, S1 = (np.asarray(a) for a in f(t0))
    vary = [k for k in range(S0.shape[0]) if np.any(S1[k] != 0)]
    pixels = np.flatnonzero(np.any(S1[vary] != 0, axis=(0, 2)))
    shared = all(np.array_equal(np.broadcast_to(b[:, :1], b.shape), b) for b in S0)
    return {"vary": vary, "pixels": pixels, "shared": shared}


def structured_solve(K: int, found: dict):
    """The structured form for one varying color basis shared by the channels, over a
    constant remainder (what :func:`structure` finds on the benchmark's problem): jitted
    ``solve(t0, problem) -> (t, last step, colors (2C,))``."""
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    if K != 2 or len(found["vary"]) != 1 or found["vary"][0] == K or not found["shared"]:
        raise ValueError(f"structured_solve: one varying shared color basis of 2, got {found}")
    vk = found["vary"][0]
    ck = 1 - vk
    pix = found["pixels"]

    def solve(t, problem):
        S0 = _stacks(t, problem)
        w, y = _weights(problem)
        Bc, z = S0[ck], y - S0[K]  # the constant basis, the target less the remainder
        A, D = jnp.sum(w * Bc * Bc, axis=0), jnp.sum(w * Bc * z, axis=0)
        V = jnp.concatenate([(w * Bc)[pix], (w * z)[pix], w[pix]], axis=1)  # (P, 3C)
        C = w.shape[1]

        def step(t):
            s, s1, s2 = _derivatives(lambda t: _stacks(t, problem)[vk][pix, 0], t)
            P = jnp.stack([s, s1, s2]) @ V[:, : 2 * C]  # B and E, with their derivatives
            Q = jnp.stack([s * s, s1 * s, s1 * s1 + s2 * s]) @ V[:, 2 * C :]
            B3, E3 = P[:, :C], P[:, C:]
            C3 = Q * jnp.array([1.0, 2.0, 2.0])[:, None]  # C and its derivatives in t
            g1, g2, (fixed, varying) = explained(A, D, B3, E3, C3)
            dt, size = newton_step(jnp.sum(g1), jnp.sum(g2))
            colors = {ck: fixed, vk: varying}
            return t + dt, size, jnp.concatenate([colors[0], colors[1]])

        return _steps(step, t, jnp.zeros(2 * C, t.dtype))

    return jax.jit(solve)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()

    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    jax.config.update("jax_enable_x64", True)
    target = np.asarray(ds.render(bench_fit.scene(ds, bench_fit.TRUTH, args.size)))
    start = bench_fit.scene(ds, bench_fit.TRUTH * bench_fit.FACTORS, args.size)
    problem, u0, solver, max_steps = capture_problem(ds, start, target, bench_fit.FREE)
    from diffshade import _engine  # noqa: PLC0415

    K = len(problem.linear)
    t0 = jax.numpy.log(u0[-1])
    found = structure(problem, t0)
    solves = {"general": general_solve(K), "structured": structured_solve(K, found)}
    out: dict = {
        "size": args.size,
        "structure": {
            "varying bases": found["vary"],
            "pixels": int(found["pixels"].size),
            "residual rows": int(sum(v.target.shape[0] for v in problem.views)),
            "shared by the channels": found["shared"],
        },
    }
    separable = _engine._solve_separable
    programs = {
        **{k: (lambda s=s: s(t0, problem)) for k, s in solves.items()},
        "ds.fit separable program": lambda: separable(problem, u0, solver, max_steps),
    }
    for run in programs.values():
        jax.block_until_ready(run())
    times: dict[str, list] = {k: [] for k in programs}
    for _ in range(args.repeat):
        for label, run in programs.items():
            t = time.perf_counter()
            jax.block_until_ready(run())
            times[label].append(time.perf_counter() - t)
    x = {k: np.array(v) for k, v in times.items()}
    base = x["ds.fit separable program"]
    print(
        f"lean separable step probe: {args.size}x{args.size}, structure {out['structure']}, "
        f"alternated runs (medians of {args.repeat})"
    )
    print(f"  ds.fit separable program     {1e6 * np.median(base):8.0f} us")
    for label, solve in solves.items():
        t, size, colors = solve(t0, problem)
        n = float(np.exp(np.asarray(t)))
        err = max(
            abs(n / bench_fit.TRUTH[6] - 1),
            float(np.max(np.abs(np.asarray(colors).T.ravel() / bench_fit.TRUTH[:6] - 1))),
        )
        ratio = float(np.median(base / x[label]))
        out[label] = {"seconds": float(np.median(x[label])), "error": err, "speedup": ratio}
        print(
            f"  {label:28s} {1e6 * np.median(x[label]):8.0f} us  (ds.fit's program takes "
            f"{ratio:.2f}x its time), error {err:.1e}"
        )
    out["ds.fit separable program"] = {"seconds": float(np.median(base))}
    if args.out:
        meta = {"hardware": _common.hardware(), "versions": _common.versions()}
        _common.write_json(args.out, {**meta, **out})


if __name__ == "__main__":
    main()
