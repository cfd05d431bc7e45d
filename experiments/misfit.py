"""Does a fit say when its model cannot explain the images, and only then?

Question: ``ds.fit`` reports ``misfit`` (the chi-squared test where the noise is given,
and Moran's I of neighbouring residuals, at the 1% level; see ``diffshade/_verdict.py``).
How often is it raised (a) on diffshade's own renders plus Gaussian noise (sigma 0.001
and 0.01), with the noise given and not, where it should be raised about 1% of the
time, and (b) on images the Blinn-Phong model cannot explain (noise-free, and with the
same noise: how much noise hides the difference?):
the mirror-vector Phong lobe, a shininess that changes across the sphere, and rough
plastic spheres from Mitsuba 3 (``scalar_rgb``, pixel centres, GGX roughness 0.1 to
0.3), each with the same noise? Fitted: diffuse RGB, specular RGB and shininess, 64x64
analytic sphere, light 0 directional at (1, 1, 1), float64.

Answer (100 draws per noisy target, 64x64, seed 0; AMD EPYC, 2 cores; 73 s): noise
alone was called a misfit in 1 to 2 of 100 fits in each setting (sigma 0.001 and 0.01,
noise given or not), as a 1% level should. Every target the model cannot explain was
flagged noise-free and in 100 of 100 draws at sigma 0.001, and at sigma 0.01 all but
the roughest plastic (GGX 0.3: 75 of 100 without the noise level, 84 with it), whose
difference from a Blinn lobe is then within the noise of a 64x64 image. Per target and
noise: ``results/misfit/findings.md``; per fit: ``misfit.csv``.

Run: ``python experiments/misfit.py [--draws 100] [--size 64] [--seed 0] [--out DIR]
[--quick]``. Noise-free targets are fitted once, noisy ones ``--draws`` times. Writes
``misfit.csv`` (one row per fit), ``misfit.json`` (settings, summary, hardware) and
``findings.md``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _common  # noqa: E402
import numpy as np  # noqa: E402

NAME = "misfit"
FREE = "material.diffuse,material.specular,material.shininess"
NOISES = (0.0, 0.001, 0.01)
QUICK = {"draws": 10, "size": 32}


def gray(v: float) -> tuple:
    return (v, v, v, 1.0)


def scene(ds, size, **changes):
    material = dict(diffuse=gray(0.5), specular=gray(0.5), shininess=25.0, ambient=gray(0.0))
    material.update(changes.pop("material", {}))
    return ds.Scene(
        viewport=ds.Viewport(size, size),
        geometry=ds.Sphere(),
        lights=(ds.Light(position=(1.0, 1.0, 1.0, 0.0)),),
        light_model=ds.LightModel(ambient=gray(0.0)),
        material=ds.Material(**material),
        clamp=False,
        **changes,
    )


def targets(ds, size: int) -> dict[str, np.ndarray]:
    """Noise-free images the model should explain (``own``) and cannot (the rest)."""
    out = {"own": np.asarray(ds.render(scene(ds, size)))}
    out["mirror-vector lobe"] = np.asarray(ds.render(scene(ds, size, specular_model="phong")))
    left = np.asarray(ds.render(scene(ds, size, material={"shininess": 8.0})))
    right = np.asarray(ds.render(scene(ds, size, material={"shininess": 60.0})))
    half = size // 2
    out["shininess 8 | 60"] = np.concatenate([left[:, :half], right[:, half:]], axis=1)
    try:
        from tests import mitsuba_ref  # noqa: PLC0415
    except ImportError:
        return out
    if mitsuba_ref.available():
        for alpha in (0.1, 0.2, 0.3):
            out[f"Mitsuba rough plastic (GGX {alpha})"] = mitsuba_ref.render(
                {
                    "type": "roughplastic",
                    "distribution": "ggx",
                    "alpha": alpha,
                    "diffuse_reflectance": {"type": "rgb", "value": 0.4},
                },
                size=size,
            )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--draws", type=int, default=100)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / NAME)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.draws, args.size = QUICK["draws"], QUICK["size"]

    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(args.seed)
    material = dict(diffuse=gray(0.4), specular=gray(0.3), shininess=20.0)
    start = scene(ds, args.size, material=material)
    t0 = time.perf_counter()
    rows = []
    for label, image in targets(ds, args.size).items():
        for sigma in NOISES:
            draws = 1 if sigma == 0 else args.draws
            for draw in range(draws):
                noisy = image + rng.normal(0.0, sigma, image.shape) if sigma else image
                for given in (False, True) if sigma else (False,):
                    r = ds.fit((start, noisy), FREE, noise=sigma if given else None)
                    rows.append(_row(label, sigma, draw, given, r))
    seconds = time.perf_counter() - t0
    summary: dict = {}
    for row in rows:
        how = "noise given" if row["noise_given"] else "noise not given"
        key = f"{row['target']}, sigma {row['sigma']:g} ({how})"
        s = summary.setdefault(key, {"target": row["target"], "sigma": row["sigma"]})
        s["fits"] = s.get("fits", 0) + 1
        s["misfits"] = s.get("misfits", 0) + row["misfit"]
    lines = [
        f"# Misfit verdict: {args.draws} draws per noisy target, "
        f"{args.size}x{args.size}, seed {args.seed} ({seconds:.0f} s)",
        "",
        "| target, noise | misfits / fits |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v['misfits']} / {v['fits']} |" for k, v in summary.items()]
    findings = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    _common.write_json(
        args.out / f"{NAME}.json",
        {
            "hardware": _common.hardware(),
            "versions": _common.versions(),
            "settings": {"draws": args.draws, "size": args.size, "seed": args.seed},
            "summary": summary,
            "timing_s": seconds,
        },
    )
    with (args.out / f"{NAME}.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "findings.md").write_text(findings)
    print(findings)


def _row(label: str, sigma: float, draw: int, given: bool, r) -> dict:
    q = r.fit_quality
    return {
        "target": label,
        "sigma": sigma,
        "draw": draw,
        "noise_given": given,
        "misfit": bool(r.misfit),
        "status": r.status,
        "chi2_per_dof": q["chi2_per_dof"],
        "chi2_p": q["chi2_p"],
        "residual_correlation": q["residual_correlation"],
        "correlation_p": q["correlation_p"],
    }


if __name__ == "__main__":
    main()
