"""How fast are many fits at once?

Question: 1000 fits of 64x64 spheres with 5 free parameters (mono: diffuse, specular,
shininess, emission, and the light's linear attenuation), as one sharded batch
(``ds.fit_batch``) on 1 and 2 devices of this machine, against a Python loop of
``ds.fit`` calls; the throughput in fits per second; what the round-based compaction of
unfinished items gains over one vmapped solve that runs until its slowest item is done;
the effect of variable projection and of coarse-to-fine on single-fit time; and peak
memory. Each configuration runs in its own process (the device count is fixed when
JAX starts).

With ``--baseline COMMIT`` the one-device batch of that commit (a temporary ``git
worktree``) runs in the same session, alternating with this tree's ``--pairs`` times,
and the ratios of the medians are printed and stored: this machine is shared and
noisy, and only figures from one run compare.

Run: ``python experiments/bench_batch.py [--items 1000] [--loop 50] [--baseline COMMIT]
[--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402

FREE = (
    "material.diffuse,material.specular,material.shininess,material.emission,"
    "lights[0].linear_attenuation"
)


def problem(n: int, seed: int = 0):
    import equinox as eqx  # noqa: PLC0415
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    truth = np.stack(
        [
            rng.uniform(0.3, 0.8, n),
            rng.uniform(0.2, 0.6, n),
            np.exp(rng.uniform(np.log(5), np.log(60), n)),
            rng.uniform(0.0, 0.1, n),
            rng.uniform(0.05, 0.3, n),
        ],
        1,
    )
    template = ds.Scene(
        viewport=ds.Viewport(64, 64),
        geometry=ds.Sphere(),
        channels="mono",
        lights=[ds.Light(position=(1.5, 1.5, 2.5, 1), linear_attenuation=0.15)],
        material=ds.Material(diffuse=0.5, specular=0.4, shininess=20.0, emission=0.05, ambient=0.2),
    )
    frags = ds.fragments(template)

    def one(x):
        s = eqx.tree_at(
            lambda t: (
                t.material.diffuse,
                t.material.specular,
                t.material.shininess,
                t.material.emission,
                t.lights[0].linear_attenuation,
            ),
            template,
            tuple(x),
        )
        return ds.shade(s, frags)

    images = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(truth)))
    return template, images, truth


def child(args) -> dict:
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    jax.config.update("jax_enable_x64", True)
    template, images, truth = problem(args.items)
    out: dict = {"devices": len(jax.devices())}
    rounds = {} if args.round_steps is None else {"round_steps": args.round_steps}
    first = ds.fit_batch([(template, images)], FREE, **rounds)
    out["compile_seconds"] = first.compile_seconds
    t = time.perf_counter()
    r = ds.fit_batch([(template, images)], FREE, **rounds)
    out["batch_wall_seconds"] = time.perf_counter() - t
    out["batch_solve_seconds"] = r.seconds
    out["rounds"] = r.rounds
    out["successful"] = r.status.count("successful")
    out["max_relative_error"] = float(np.max(np.abs(r.values / truth - 1)))
    out["steps_p50_p90_max"] = [float(x) for x in np.percentile(r.steps, [50, 90, 100])]
    if args.loop:
        walls, solves = [], []
        ds.fit((template, images[0]), FREE)
        for i in range(args.loop):
            t = time.perf_counter()
            f = ds.fit((template, images[i]), FREE)
            walls.append(time.perf_counter() - t)
            solves.append(f.seconds)
        out["loop_wall_seconds_per_fit"] = float(np.mean(walls))
        out["loop_solve_seconds_per_fit"] = float(np.mean(solves))
        for label, kw in (
            ("plain", {"separable": False}),
            ("coarse_to_fine", {"coarse_to_fine": 2}),
        ):
            ds.fit((template, images[0]), FREE, **kw)
            secs = [ds.fit((template, images[i]), FREE, **kw).seconds for i in range(10)]
            out[f"single_{label}_solve_seconds"] = float(np.mean(secs))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def run(
    devices: int, items: int, loop: int, round_steps: int | None, tree: Path | None = None
) -> dict:
    """One configuration in its own process; ``tree``: another checkout's benchmark."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_cpu_experimental_ynn_fusion_type=-reduce"
        f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    script = __file__ if tree is None else str(tree / "experiments" / "bench_batch.py")
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    cmd = [
        sys.executable,
        script,
        "--child",
        "--items",
        str(items),
        "--loop",
        str(loop),
    ]
    if round_steps is not None:
        cmd += ["--round-steps", str(round_steps)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit(r.stderr)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--items", type=int, default=1000)
    p.add_argument("--loop", type=int, default=50, help="single fits timed for the loop")
    p.add_argument("--round-steps", type=int, default=None, help="default: fit_batch's")
    p.add_argument("--baseline", default=None, help="a commit to compare with in this run")
    p.add_argument("--pairs", type=int, default=3, help="alternating runs with the baseline")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    results = {
        "1 device": run(1, args.items, args.loop, args.round_steps),
        "2 devices": run(2, args.items, 0, args.round_steps),
        "1 device, no compaction": run(1, args.items, 0, 256),
    }
    one = results["1 device"]
    loop_fits = 1 / one["loop_wall_seconds_per_fit"]
    loop_solve = 1 / one["loop_solve_seconds_per_fit"]
    print(f"batch benchmark: {args.items} fits of 64x64 spheres, 5 free parameters, float64")
    for label, r in results.items():
        rate = args.items / r["batch_wall_seconds"]
        print(
            f"  fit_batch, {label:24s} {r['batch_wall_seconds']:6.2f} s wall "
            f"({r['batch_solve_seconds']:.2f} s solving, {r['rounds']} rounds; compile "
            f"{r['compile_seconds']:.1f} s): {rate:7.0f} fits/s; {r['successful']}/"
            f"{args.items} successful, max error {r['max_relative_error']:.1e}, peak "
            f"{r['peak_rss_mb']:.0f} MB"
        )
    wall_ms = one["loop_wall_seconds_per_fit"] * 1e3
    solve_ms = one["loop_solve_seconds_per_fit"] * 1e3
    print(
        f"  loop of ds.fit calls: {wall_ms:.1f} ms per fit wall ({loop_fits:.0f} fits/s), of "
        f"which solving {solve_ms:.2f} ms ({loop_solve:.0f} fits/s if the solve were all)"
    )
    rate1 = args.items / one["batch_wall_seconds"]
    print(
        f"  batch / loop throughput: {rate1 / loop_fits:.1f}x (wall), "
        f"{rate1 / loop_solve:.2f}x (against the loop's solve time alone)"
    )
    two = one["batch_wall_seconds"] / results["2 devices"]["batch_wall_seconds"]
    compaction = (
        results["1 device, no compaction"]["batch_wall_seconds"] / one["batch_wall_seconds"]
    )
    print(f"  second device: {two:.2f}x; compaction of unfinished items: {compaction:.2f}x")
    print(
        f"  single fit solve: default (separable) {solve_ms:.2f} ms, plain "
        f"{one['single_plain_solve_seconds'] * 1e3:.2f} ms, coarse-to-fine "
        f"{one['single_coarse_to_fine_solve_seconds'] * 1e3:.2f} ms"
    )
    baseline = compare(args) if args.baseline else None
    if args.out:
        meta = {"hardware": _common.hardware(), "versions": _common.versions()}
        _common.write_json(
            args.out, {**meta, "items": args.items, "results": results, "baseline": baseline}
        )


KEYS = ("batch_wall_seconds", "batch_solve_seconds", "compile_seconds")


def compare(args) -> dict:
    """The one-device batch here and at ``args.baseline``, alternating, in this run."""
    import statistics  # noqa: PLC0415

    runs: dict[str, list[dict]] = {"this": [], "baseline": []}
    with _common.Baseline(args.baseline) as tree:
        for _ in range(args.pairs):
            runs["this"].append(run(1, args.items, 0, args.round_steps))
            runs["baseline"].append(run(1, args.items, 0, None, tree))
    med = {who: {k: statistics.median(r[k] for r in rs) for k in KEYS} for who, rs in runs.items()}
    ratios = {k: med["baseline"][k] / med["this"][k] for k in KEYS}
    print(f"  against {args.baseline}, medians of {args.pairs} alternating runs (1 device):")
    for k in KEYS:
        print(
            f"    {k:22s} this {med['this'][k]:6.2f} s, baseline {med['baseline'][k]:6.2f} s: "
            f"{ratios[k]:.2f}x"
        )
    return {
        "commit": args.baseline,
        "pairs": args.pairs,
        "runs": runs,
        "medians": med,
        "speedup": ratios,
    }


if __name__ == "__main__":
    main()
