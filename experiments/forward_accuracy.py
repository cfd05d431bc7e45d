"""How much accuracy does each tessellation and shade model buy, and at what cost?

Question: the lecture's lighting (light 0 at (1, 1, 1, 0), diffuse 0.5, specular 1,
shininess 25, ``glOrtho(-1.5, 1.5, ...)``) on glutSolidSphere meshes of increasing
tessellation and on icospheres, in flat, smooth (Gouraud) and phong (per-pixel)
shading, against the exact analytic sphere ``ds.Sphere(1.0)`` under the same
lighting. Error: RMS and maximum of the per-channel color difference over the
pixels both images cover, in 8-bit levels (x255), with the pixels only one of them
covers (the silhouette, where the inscribed mesh falls short) counted apart. Cost:
the shading stage ``ds.shade(scene, fragments)`` on cached fragments (median after
warm-up, float32), with the one-off geometry stage ``ds.fragments`` (host
rasterization) and the compile time (first call minus median) recorded apart.

Answer (256x256, float32, 2-core AMD EPYC (AVX2, no AVX-512), JAX 0.10.2; results in
``results/forward_accuracy/``): per-pixel (phong) shading of an icosphere-3 (1280
triangles) is within RMS 0.42 levels (max 4.7) of the exact sphere, shading in 0.70
ms (the exact sphere itself: 0.68 ms). Gouraud needs an icosphere-5 (20480
triangles, RMS 0.35, max 8.1) to match it, 16 times the triangles; flat shading
never does (best: glut 160x128, RMS 2.3, max 21). The lecture's own
glutSolidSphere(1, 20, 16) in Gouraud shading is off by RMS 4.9 and up to 40 levels
(a faceted highlight), and misses 352 silhouette pixels. Halving the facet size
cuts the RMS error about 2x in flat shading (first order), 2.4-3.4x in smooth and
3.3-3.9x in phong (nearly second order), so the gaps widen with tessellation:
flat/smooth grows from 1.6x (glut 6x4) to 13x (glut 160x128), smooth/phong from
2.8x to 6.3x (glut) and 3.2x to 12x (icospheres 1 to 5). The silhouette (the same
for every shade model) shrinks from 3940 to 8 pixels.
Shading time hardly depends on the mesh (medians 0.43-0.70 ms, with flat cheapest
and timing noise of the same size as the differences): every pixel is interpolated
or lit whatever the mesh. What tessellation costs is the one-off rasterization,
0.05 s for glut 6x4 up to 6.4 s for glut 160x128, about 160 us per triangle
(diffshade's rasterizer loops over triangles in Python), plus about 0.6 s on the
first call of each new mesh, which also compiles eager ops.

Run:  ``python experiments/forward_accuracy.py [--size 256] [--out DIR] [--seed N]
[--quick] [--plot-only]``

``run`` writes ``forward_accuracy.csv`` (one row per geometry x shade model, and
one for the analytic sphere), ``forward_accuracy.json`` (metadata, column
definitions, the conclusion) and ``conclusion.md``; ``plot`` reads only the CSV and
writes ``forward_accuracy.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _common  # noqa: E402

NAME = "forward_accuracy"
SHADE_MODELS = ("flat", "smooth", "phong")
GLUT = ((6, 4), (10, 8), (20, 16), (40, 32), (80, 64), (160, 128))
ICO = (1, 2, 3, 4, 5)
QUICK_GLUT = ((10, 8), (20, 16))
QUICK_ICO = (1, 2)
COLUMNS = [
    "family",
    "tessellation",
    "shade_model",
    "size",
    "vertices",
    "triangles",
    "rms_levels",
    "max_levels",
    "both_covered_px",
    "coverage_diff_px",
    "only_exact_px",
    "only_mesh_px",
    "shade_ms",
    "shade_min_ms",
    "repeats",
    "compile_ms",
    "fragments_ms",
    "fragments_first_ms",
    "mesh_ms",
]
DEFINITIONS = {
    "family": "glut (glutSolidSphere(1, slices, stacks)), icosphere (trimesh, "
    "subdivisions), or analytic (ds.Sphere(1.0), the reference)",
    "tessellation": "slicesxstacks for glut, subdivisions for icosphere",
    "rms_levels": "RMS over the pixels both images cover and the 3 channels of "
    "(mesh - exact) color, times 255 (8-bit levels)",
    "max_levels": "largest |mesh - exact| over those pixels and channels, times 255",
    "coverage_diff_px": "pixels covered by exactly one of mesh and exact sphere",
    "only_exact_px / only_mesh_px": "the same split by which one covers",
    "shade_ms": "median of ds.shade(scene, fragments) after warm-up, block_until_ready",
    "compile_ms": "first ds.shade call minus shade_ms (trace + compile)",
    "fragments_ms": "the second call of ds.fragments(scene): the geometry stage (host "
    "rasterization for meshes, a ray cast for the analytic sphere), run eagerly",
    "fragments_first_ms": "the first call, which also compiles eager ops for new shapes",
    "mesh_ms": "building the mesh arrays (geometry.mesh(), cached after the first call; "
    "on the first shade model's row only)",
}


def geometries(quick: bool):
    import diffshade as ds  # noqa: PLC0415

    for slices, stacks in QUICK_GLUT if quick else GLUT:
        yield "glut", f"{slices}x{stacks}", ds.GlutSphere(1.0, slices, stacks)
    for k in QUICK_ICO if quick else ICO:
        yield "icosphere", str(k), ds.Icosphere(1.0, k)


def run(out: Path, size: int, seed: int, quick: bool) -> dict:
    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    t_start = time.perf_counter()
    viewport = ds.Viewport(size, size)
    timers = []  # (row, scene, fragments, first call s), timed together at the end

    def measure(scene) -> tuple[dict, np.ndarray, np.ndarray]:
        # The first call of a scene also compiles eager ops for new array shapes; the
        # second is the geometry stage itself.
        t = time.perf_counter()
        jax.block_until_ready(ds.fragments(scene))
        fragments_first_s = time.perf_counter() - t
        t = time.perf_counter()
        frags = jax.block_until_ready(ds.fragments(scene))
        fragments_s = time.perf_counter() - t
        t = time.perf_counter()
        image = jax.block_until_ready(ds.shade(scene, frags))
        first_s = time.perf_counter() - t
        row = {
            "size": size,
            "fragments_ms": 1e3 * fragments_s,
            "fragments_first_ms": 1e3 * fragments_first_s,
        }
        timers.append((row, scene, frags, first_s))
        covered = np.asarray(frags.covered).reshape(size, size)
        return row, np.asarray(image, np.float64), covered

    exact_scene = ds.lecture_scene(geometry=ds.Sphere(1.0), viewport=viewport)
    row, exact, exact_cov = measure(exact_scene)
    row |= {
        "family": "analytic",
        "tessellation": "exact",
        "shade_model": "per-pixel",
        "vertices": 0,
        "triangles": 0,
        "mesh_ms": 0.0,
        "rms_levels": 0.0,
        "max_levels": 0.0,
        "both_covered_px": int(exact_cov.sum()),
        "coverage_diff_px": 0,
        "only_exact_px": 0,
        "only_mesh_px": 0,
    }
    rows = [row]
    for family, tess, geometry in geometries(quick):
        t = time.perf_counter()
        mesh = geometry.mesh()  # built once per geometry and cached by diffshade
        mesh_ms = 1e3 * (time.perf_counter() - t)
        for shade_model in SHADE_MODELS:
            scene = ds.lecture_scene(geometry=geometry, viewport=viewport, shade_model=shade_model)
            row, image, cov = measure(scene)
            both = cov & exact_cov
            d = (image - exact)[both]
            row |= {
                "family": family,
                "tessellation": tess,
                "shade_model": shade_model,
                "vertices": len(mesh.vertices),
                "triangles": len(mesh.triangles),
                "mesh_ms": mesh_ms if shade_model == SHADE_MODELS[0] else 0.0,
                "rms_levels": 255 * float(np.sqrt(np.mean(d**2))) if d.size else math.nan,
                "max_levels": 255 * float(np.abs(d).max()) if d.size else math.nan,
                "both_covered_px": int(both.sum()),
                "coverage_diff_px": int(np.sum(cov != exact_cov)),
                "only_exact_px": int(np.sum(exact_cov & ~cov)),
                "only_mesh_px": int(np.sum(cov & ~exact_cov)),
            }
            rows.append(row)
            print(f"{family} {tess} {shade_model}: rendered", flush=True)
    # Shading times: on 2 cores a single timing run is bimodal (XLA's thread pool), so
    # every configuration is timed in several interleaved rounds and the samples pooled.
    rounds = 3 if quick else 7
    budget = 0.02 if quick else 0.06
    pooled: list[list[float]] = [[] for _ in timers]
    for _ in range(rounds):
        for times, (_, scene, frags, _) in zip(pooled, timers, strict=True):
            times += _common.samples(
                lambda s=scene, f=frags: jax.block_until_ready(ds.shade(s, f)),
                min_repeat=5,
                max_repeat=200,
                budget_s=budget,
            )
    for times, (row, _, _, first_s) in zip(pooled, timers, strict=True):
        median = float(np.median(times))
        row |= {
            "shade_ms": 1e3 * median,
            "shade_min_ms": 1e3 * min(times),
            "repeats": len(times),
            "compile_ms": 1e3 * max(first_s - median, 0.0),
        }
    timers.clear()
    for r in rows:
        print(
            f"{r['family']:9s} {r['tessellation']:8s} {r['shade_model']:9s} "
            f"rms {r['rms_levels']:7.3f} max {r['max_levels']:6.1f} levels  "
            f"silhouette {r['coverage_diff_px']:5d} px  shade {r['shade_ms']:6.3f} ms "
            f"(min {r['shade_min_ms']:6.3f})  compile {r['compile_ms']:5.0f} ms  "
            f"fragments {r['fragments_ms']:7.1f} ms"
        )
    text = conclusion(rows)
    _common.write_csv(out / f"{NAME}.csv", rows, COLUMNS)
    (out / "conclusion.md").write_text(text + "\n")
    _common.write_json(
        out / f"{NAME}.json",
        {
            "question": "image error against the exact analytic sphere, and shading time, "
            "for glut spheres and icospheres in flat, smooth and phong shading",
            "scene": "ds.lecture_scene(geometry=..., viewport=Viewport(size, size), "
            "shade_model=...), float32",
            "size": size,
            "seed": seed,
            "quick": quick,
            "shade_models": list(SHADE_MODELS),
            "glut": [list(g) for g in (QUICK_GLUT if quick else GLUT)],
            "icosphere_subdivisions": list(QUICK_ICO if quick else ICO),
            "columns": COLUMNS,
            "definitions": DEFINITIONS,
            "rows": len(rows),
            "conclusion": text,
            "total_s": time.perf_counter() - t_start,
            "hardware": _common.hardware(),
            "versions": _common.versions(),
        },
    )
    return {"rows": rows, "conclusion": text}


def _label(r: dict) -> str:
    if r["family"] == "glut":
        return f"glut {r['tessellation']}"
    if r["family"] == "icosphere":
        return f"icosphere-{r['tessellation']}"
    return "analytic sphere"


def conclusion(rows: list[dict]) -> str:
    """Two or three sentences with the headline numbers, from the rows alone."""

    def get(family: str, tess: str, shade: str) -> dict | None:
        for r in rows:
            if (r["family"], r["tessellation"], r["shade_model"]) == (family, tess, shade):
                return r
        return None

    exact = rows[0]
    meshes = [r for r in rows if r["family"] != "analytic"]
    size = exact["size"]
    ref = get("icosphere", "3", "phong") or min(
        (r for r in meshes if r["shade_model"] == "phong"), key=lambda r: float(r["rms_levels"])
    )
    parts = [
        f"At {size}x{size}, phong shading of the {_label(ref)} ({ref['triangles']} triangles) "
        f"is within RMS {float(ref['rms_levels']):.2f} (max {float(ref['max_levels']):.1f}) "
        f"8-bit levels of the exact sphere, shading in {float(ref['shade_ms']):.2f} ms "
        f"(the exact sphere: {float(exact['shade_ms']):.2f} ms)"
    ]
    for shade in ("smooth", "flat"):
        ok = [
            r
            for r in meshes
            if r["shade_model"] == shade and float(r["rms_levels"]) <= float(ref["rms_levels"])
        ]
        if ok:
            best = min(ok, key=lambda r: int(r["triangles"]))  # shading time is flat
            parts.append(
                f"{'Gouraud' if shade == 'smooth' else 'flat'} shading needs the "
                f"{_label(best)} ({best['triangles']} triangles) to match it "
                f"(RMS {float(best['rms_levels']):.2f}, {float(best['shade_ms']):.2f} ms, "
                f"rasterized once in {float(best['fragments_ms']) / 1e3:.1f} s)"
            )
        else:
            cand = [r for r in meshes if r["shade_model"] == shade]
            if cand:
                best = min(cand, key=lambda r: float(r["rms_levels"]))
                parts.append(
                    f"no {'Gouraud' if shade == 'smooth' else 'flat'} mesh tested matches it: "
                    f"the best, {_label(best)}, has RMS {float(best['rms_levels']):.2f} levels"
                )
    text = parts[0] + "; " + "; ".join(parts[1:]) + "." if len(parts) > 1 else parts[0] + "."
    lecture = get("glut", "20x16", "smooth")
    if lecture is not None:
        text += (
            f" The lecture's own glutSolidSphere(1, 20, 16) in Gouraud shading is off by RMS "
            f"{float(lecture['rms_levels']):.1f} and up to {float(lecture['max_levels']):.0f} "
            f"levels (its faceted highlight), with {lecture['coverage_diff_px']} silhouette "
            "pixels missing."
        )
    times = [float(r["shade_ms"]) for r in meshes]
    frag = [float(r["fragments_ms"]) for r in meshes]
    text += (
        f" Shading time hardly depends on the mesh ({min(times):.2f}-{max(times):.2f} ms: "
        "every pixel is shaded or interpolated); the cost of tessellation is the one-off "
        f"rasterization ({min(frag) / 1e3:.2f}-{max(frag) / 1e3:.1f} s)."
    )
    return text


def plot(out: Path) -> Path:
    """Error against time (and the silhouette against triangle count), from the CSV only."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415
    from matplotlib.ticker import FormatStrFormatter, LogLocator  # noqa: PLC0415

    rows = _common.read_csv(out / f"{NAME}.csv")
    for r in rows:
        for c in ("rms_levels", "max_levels", "shade_ms", "fragments_ms"):
            r[c] = float(r[c])
        for c in ("triangles", "coverage_diff_px", "size"):
            r[c] = int(r[c])
    exact = next(r for r in rows if r["family"] == "analytic")
    meshes = [r for r in rows if r["family"] != "analytic"]
    colors = {"flat": "#1f77b4", "smooth": "#ff7f0e", "phong": "#2ca02c"}
    markers = {"glut": "o", "icosphere": "^"}
    lines = {"glut": "-", "icosphere": "--"}
    size = exact["size"]
    shade_label = "shading time on cached fragments, median (ms)"

    fig, axes = plt.subplots(2, 2, figsize=(13, 10.5))
    panels = (
        (
            axes[0, 0],
            "shade_ms",
            "rms_levels",
            shade_label,
            "RMS color error (8-bit levels)",
            "RMS error vs shading time (the hot path: material fitting)",
        ),
        (
            axes[0, 1],
            "fragments_ms",
            "rms_levels",
            "one-off geometry stage ds.fragments (ms)",
            "RMS color error (8-bit levels)",
            "RMS error vs rasterization time (once per geometry)",
        ),
        (
            axes[1, 0],
            "shade_ms",
            "max_levels",
            shade_label,
            "max color error (8-bit levels)",
            "max error vs shading time",
        ),
    )
    for ax, xk, yk, xlabel, ylabel, title in panels:
        ymin = min(r[yk] for r in meshes if r[yk] > 0)
        floor = ymin / 3
        for shade in SHADE_MODELS:
            for family in markers:
                pts = [r for r in meshes if r["shade_model"] == shade and r["family"] == family]
                if not pts:
                    continue
                ys = [max(r[yk], floor) for r in pts]
                # Shading time is nearly the same for every mesh (its spread is timing
                # noise), so only the rasterization panel joins a family's points.
                ax.plot(
                    [r[xk] for r in pts],
                    ys,
                    linestyle=lines[family] if xk == "fragments_ms" else "none",
                    marker=markers[family],
                    color=colors[shade],
                    markersize=6,
                    linewidth=1.2,
                    alpha=0.9,
                )
                for r, y in zip(pts, ys, strict=True):
                    ax.annotate(
                        r["tessellation"],
                        (r[xk], y),
                        textcoords="offset points",
                        xytext=(4, 3 if family == "glut" else -9),
                        fontsize=6.5,
                        color=colors[shade],
                    )
        # The exact sphere has error 0: a star on the bottom edge, at its own time.
        ax.plot(
            [exact[xk]],
            [floor],
            marker="*",
            color="k",
            markersize=15,
            clip_on=False,
            linestyle="none",
            zorder=5,
        )
        ax.annotate(
            "analytic sphere\n(exact, error 0)",
            (exact[xk], floor),
            textcoords="offset points",
            xytext=(7, 5),
            fontsize=7.5,
        )
        ax.axvline(exact[xk], color="k", linewidth=0.6, linestyle=":", alpha=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(bottom=floor * 0.75)
        lo, hi = ax.get_ylim()
        if lo < 1.0 < hi:
            ax.axhline(1.0, color="0.5", linestyle="--", linewidth=0.8)
            ax.annotate(
                "1 level",
                (0.005, 1.0),
                xycoords=("axes fraction", "data"),
                xytext=(0, 2),
                textcoords="offset points",
                fontsize=7,
                color="0.35",
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.25)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FormatStrFormatter("%g"))
            axis.set_minor_formatter(FormatStrFormatter(""))

    # Silhouette: shade-model independent (the same rasterized coverage).
    ax = axes[1, 1]
    for family in markers:
        pts = sorted(
            {
                (r["triangles"], r["coverage_diff_px"], r["tessellation"])
                for r in meshes
                if r["family"] == family
            }
        )
        if not pts:
            continue
        ax.plot(
            [t for t, _, _ in pts],
            [max(c, 0.5) for _, c, _ in pts],
            linestyle=lines[family],
            marker=markers[family],
            color="0.3",
        )
        for t, c, lab in pts:
            ax.annotate(
                lab,
                (t, max(c, 0.5)),
                textcoords="offset points",
                xytext=(4, 3),
                fontsize=6.5,
                color="0.3",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles")
    ax.set_ylabel("pixels covered by only one of mesh and exact sphere")
    ax.set_title("silhouette difference (the same for every shade model)", fontsize=10)
    ax.annotate(
        f"the exact sphere covers {int(exact['both_covered_px'])} px",
        (0.98, 0.96),
        xycoords="axes fraction",
        ha="right",
        va="top",
        fontsize=8,
    )
    ax.grid(True, which="both", alpha=0.25)
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set_minor_formatter(FormatStrFormatter(""))

    handles = [
        Line2D([], [], color=colors[s], linewidth=2, label=f"{s} shading") for s in SHADE_MODELS
    ]
    handles += [
        Line2D(
            [],
            [],
            color="0.3",
            marker="o",
            linestyle="-",
            label="glutSolidSphere (label: slices x stacks)",
        ),
        Line2D(
            [], [], color="0.3", marker="^", linestyle="--", label="icosphere (label: subdivisions)"
        ),
        Line2D(
            [],
            [],
            color="k",
            marker="*",
            markersize=12,
            linestyle="none",
            label="analytic sphere (reference)",
        ),
    ]
    fig.legend(
        handles=handles,
        fontsize=8.5,
        loc="upper center",
        ncol=6,
        bbox_to_anchor=(0.5, 0.945),
        frameon=False,
    )
    fig.suptitle(
        f"Forward model: accuracy against the exact sphere vs time, lecture lighting, "
        f"{size}x{size}, float32\n(color error over the pixels both cover; the silhouette "
        "apart, bottom right)",
        fontsize=11,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.925))
    path = out / f"{NAME}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=None, help="image size in pixels (default 256)")
    p.add_argument("--out", type=Path, default=HERE / "results" / NAME)
    p.add_argument("--seed", type=int, default=0, help="unused (nothing is random)")
    p.add_argument("--quick", action="store_true", help="4 meshes at 64x64")
    p.add_argument("--plot-only", action="store_true", help="redraw the PNG from the CSV")
    args = p.parse_args(argv)
    size = args.size if args.size is not None else (64 if args.quick else 256)
    if size < 8:
        p.error(f"--size must be at least 8, got {size}")
    t0 = time.perf_counter()
    if not args.plot_only:
        args.out.mkdir(parents=True, exist_ok=True)
        result = run(args.out, size, args.seed, args.quick)
        print(result["conclusion"])
    path = plot(args.out)
    print(f"wrote {path} ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
