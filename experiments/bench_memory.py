"""Are the memory estimates behind ``--max-memory`` above the measured peaks?

Question: for renders (analytic sphere and the lecture's mesh, float32 and float64) and
fits (7 and 11 fitted numbers) of growing size, the peak resident memory of a fresh process
(its growth over the same work at a tiny size, which holds JAX and the compiled code of
the small case) against ``diffshade._memory``'s estimate. The estimate must not be
below the measured peak (it is a limit's guard), and should not be far above it.

Run: ``python experiments/bench_memory.py [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402

FREE = {  # by the number of fitted numbers
    7: "material.diffuse,material.specular,material.shininess",
    11: "material.diffuse,material.specular,material.shininess,lights[0].linear_attenuation,"
    "lights[0].position",
}


def child(kind: str, n: int, bits: int, unknowns: int) -> dict:
    import resource  # noqa: PLC0415

    import jax  # noqa: PLC0415

    jax.config.update("jax_enable_x64", bits == 64)
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415
    from diffshade import _memory  # noqa: PLC0415

    def scene(size, **material):
        geometry = ds.GlutSphere(1.0, 20, 16) if kind == "mesh" else ds.Sphere()
        light = ds.Light(position=(1, 1, 2, 1), linear_attenuation=0.1)
        return ds.Scene(
            viewport=ds.Viewport(size, size),
            geometry=geometry,
            lights=[light],
            material=ds.Material(**material),
        )

    truth = {"diffuse": 0.5, "specular": 0.4, "shininess": 20.0}
    start = {"diffuse": 0.6, "specular": 0.3, "shininess": 10.0}

    def work(size):
        image = np.asarray(ds.render(scene(size, **truth)))
        if unknowns:
            r = ds.fit((scene(size, **start), image), FREE[unknowns])
            assert len(r.values) == unknowns
            return r.residuals
        return 0

    work(16)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    residuals = work(n)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    itemsize = 8 if bits == 64 else 4
    if unknowns:
        estimate = _memory.fit_bytes(residuals, unknowns, itemsize)
    else:
        estimate = _memory.render_bytes(n, n, itemsize)
    return {
        "kind": kind,
        "size": n,
        "bits": bits,
        "unknowns": unknowns,
        "peak_bytes": peak,
        "estimate_bytes": estimate,
        "estimate_over_peak": estimate / max(peak, 1),
    }


CASES = [
    *[("sphere", n, b, 0) for b in (32, 64) for n in (1024, 2048, 4096)],
    *[("mesh", n, b, 0) for b in (32, 64) for n in (1024, 2048)],
    *[("sphere", n, 64, u) for u in (7, 11) for n in (256, 512)],
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--child", nargs=4, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        kind, n, bits, unknowns = args.child
        print(json.dumps(child(kind, int(n), int(bits), int(unknowns))))
        return
    rows = []
    for case in CASES:
        cmd = [sys.executable, __file__, "--child", *map(str, case)]
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise SystemExit(r.stderr)
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        what = f"fit, {row['unknowns']} unknowns" if row["unknowns"] else "render"
        print(
            f"  {row['kind']:6s} {row['size']:5d}^2 float{row['bits']} {what:18s} peak "
            f"{row['peak_bytes'] / 2**20:8.1f} MiB, estimate {row['estimate_bytes'] / 2**20:8.1f}"
            f" MiB: {row['estimate_over_peak']:.2f}x"
        )
    low = min(r["estimate_over_peak"] for r in rows)
    print(f"  smallest estimate / peak: {low:.2f} (must be >= 1)")
    if args.out:
        meta = {"hardware": _common.hardware(), "versions": _common.versions()}
        _common.write_json(args.out, {**meta, "cases": rows, "smallest_ratio": low})


if __name__ == "__main__":
    main()
