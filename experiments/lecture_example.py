"""Does diffshade draw the lecture's program as real OpenGL does, frame by frame?

Question: the lecture's GLUT program (``tests/gl/lecture.c``: ``glutSolidSphere(1,
20, 16)``, light 0 at (1, 1, 1, 0), diffuse 0.5, specular 1, shininess 25, 500x500
``glOrtho``, smooth shading, GL_COLOR_MATERIAL on the diffuse) is run for real
under ``xvfb-run`` with freeglut and Mesa, and mouse clicks are replayed (L, M, R
add 0.1 to the red, green, blue diffuse, wrapping to 0 past 1.0). For every frame
it draws, how far is ``ds.render(ds.lecture_scene(clicks_so_far))`` from the
frame Mesa put in the framebuffer, in 8-bit levels and in covered pixels?

Answer (measured with the default clicks ``LLLLLMMR``, nine frames; Mesa 22.3.6
llvmpipe (LLVM 15.0.6, 256 bits), GL 4.5 compatibility profile; JAX 0.10.2 on the
2-core AMD EPYC; results in ``results/lecture_example/``): in every frame the
coverage is identical (0 of 250,000 pixels differ, 85,784 covered) and no channel
differs by more than 1 level. 1, 3, 1, 2, 3, 4, 6, 4 and 5 pixels (frames 0 to 8)
differ by exactly 1 level in some channel, none by more. The fifth L click takes
red from 0.9000001 to 1.0000001 (float32 sums), which is past 1.0, so it wraps to
0: frame 5 is a cyan sphere with no red diffuse, and diffshade matches it too.

GL_COLOR_MATERIAL and the first frame: ``init`` sets ``glMaterial`` diffuse 0.5 and
then enables GL_COLOR_MATERIAL with the current color still at its default, white.
The specification says enabling it makes the diffuse follow the current color at
once, so the first frame would be lit with diffuse white; Mesa keeps 0.5 until the
first ``glColor`` call (a click). ``--color-material mesa`` (the default) makes
diffshade read frame 0 as Mesa does; ``--color-material spec`` as the
specification says. The other reading is always measured for frame 0 too (key
``frame0_other_reading`` in the JSON, last row of the sheet): read as ``spec``,
frame 0 differs from Mesa by up to 121 levels, in 70,688 of the 85,784 covered
pixels (68,977 by more than 1 level). Later frames do not depend on the choice.

Run:  ``python experiments/lecture_example.py [--clicks LLLLLMMR]
[--color-material mesa|spec] [--out DIR] [--seed N] [--quick] [--plot-only]``

``run`` writes ``lecture_example.json`` (metadata and per-frame numbers),
``lecture_example.csv`` (one row per frame) and the 8-bit frames as PNG in
``raw/`` (git-ignored); ``plot`` reads only those and writes
``lecture_example.png`` (OpenGL | diffshade | difference x64 per frame).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
if str(REPO) not in sys.path:
    sys.path.insert(1, str(REPO))

from tests.gl import reference  # noqa: E402  (before anything imports OpenGL)

# isort: split
import _common  # noqa: E402

DEFAULT_CLICKS = "LLLLLMMR"
QUICK_CLICKS = "LM"
AMPLIFY = 64
NAME = "lecture_example"
COLUMNS = [
    "frame",
    "clicks",
    "diffuse_r",
    "diffuse_g",
    "diffuse_b",
    "gl_diffuse_r",
    "gl_diffuse_g",
    "gl_diffuse_b",
    "coverage_diff_px",
    "max_level_diff",
    "px_diff_1",
    "px_diff_gt1",
    "covered_px",
]

COLOR_MATERIAL_NOTE = (
    "GL_COLOR_MATERIAL: Mesa lights the first frame with the glMaterial diffuse 0.5; "
    "the specification says enabling GL_COLOR_MATERIAL makes the diffuse the current "
    "color (white) at once. Frames after a click (glColor4fv) agree either way."
)


def compare(ours, theirs, covered_ours) -> dict:
    """Per-frame differences of two (H, W, 3) uint8 frames. A pixel counts as covered
    by OpenGL when it is not black (every lit pixel of the lecture's sphere gets at
    least the ambient 0.2 * 0.2 = 10 levels)."""
    import numpy as np  # noqa: PLC0415

    level = np.abs(ours.astype(np.int16) - theirs.astype(np.int16)).max(axis=-1)
    covered_gl = theirs.any(axis=-1)
    return {
        "coverage_diff_px": int(np.sum(covered_ours != covered_gl)),
        "max_level_diff": int(level.max()),
        "px_diff_1": int(np.sum(level == 1)),
        "px_diff_gt1": int(np.sum(level > 1)),
        "covered_px": int(covered_gl.sum()),
    }


def run(out: Path, clicks: str, color_material: str, seed: int, quick: bool) -> dict:
    """Render every frame with real OpenGL and with diffshade; write JSON, CSV, raw PNGs."""
    import diffshade as ds  # noqa: PLC0415

    ds.set_cpu_flags()
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    ok, why = reference.glut_available()
    if not ok:
        raise SystemExit(f"{NAME}: cannot run the GLUT program: {why}")

    raw = out / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lecture_") as work:
        frames, info = reference.run_lecture(clicks, work)
    gl_s = time.perf_counter() - t0

    # The geometry never changes between frames: rasterize once, shade per frame.
    scene0 = ds.lecture_scene("", color_material)
    t0 = time.perf_counter()
    frags = ds.fragments(scene0)
    fragments_s = time.perf_counter() - t0
    covered = np.asarray(frags.covered).reshape(500, 500)

    def ours(k: int, reading: str):
        scene = ds.lecture_scene(clicks[:k], reading)
        return ds.to_8bit(np.asarray(jax.block_until_ready(ds.shade(scene, frags))))

    rows = []
    shade_s = []
    for k, frame in enumerate(frames):
        t0 = time.perf_counter()
        img = ours(k, color_material)
        shade_s.append(time.perf_counter() - t0)
        diffuse = ds.lecture_diffuse(clicks[:k], color_material)
        gl_diffuse = info["diffuse"][k] if k < len(info["diffuse"]) else [float("nan")] * 4
        row = {"frame": k, "clicks": clicks[:k]}
        row |= {f"diffuse_{c}": float(v) for c, v in zip("rgb", diffuse, strict=False)}
        row |= {f"gl_diffuse_{c}": float(v) for c, v in zip("rgb", gl_diffuse, strict=False)}
        row |= compare(img, frame, covered)
        rows.append(row)
        ds.write_image(raw / f"opengl_{k}.png", frame)
        ds.write_image(raw / f"diffshade_{k}.png", img)

    other = "spec" if color_material == "mesa" else "mesa"
    img_other = ours(0, other)
    frame0_other = compare(img_other, frames[0], covered)
    ds.write_image(raw / f"diffshade_0_{other}.png", img_other)
    frame0_other |= {
        "color_material": other,
        "diffuse": list(ds.lecture_diffuse("", other)),
    }

    result = {
        "question": "per-frame difference between real OpenGL (Mesa) running the "
        "lecture's GLUT program and diffshade's lecture_scene, 8-bit levels",
        "clicks": clicks,
        "color_material": color_material,
        "color_material_note": COLOR_MATERIAL_NOTE,
        "seed": seed,
        "quick": quick,
        "size": [500, 500],
        "amplify": AMPLIFY,
        "definitions": {
            "coverage_diff_px": "pixels covered by one renderer and not the other "
            "(OpenGL: non-black; diffshade: fragments.covered)",
            "max_level_diff": "largest |diffshade - OpenGL| over pixels and channels, 8-bit levels",
            "px_diff_1": "pixels whose largest channel difference is exactly 1 level",
            "px_diff_gt1": "pixels whose largest channel difference is more than 1 level",
        },
        "frames": rows,
        "frame0_other_reading": frame0_other,
        "timing_s": {
            "opengl_program_all_frames": gl_s,
            "diffshade_fragments": fragments_s,
            "diffshade_shade_first": shade_s[0],
            "diffshade_shade_median": float(np.median(shade_s[1:] or shade_s)),
        },
        "hardware": _common.hardware(),
        "versions": _common.versions(
            GL_RENDERER=info.get("GL_RENDERER"), GL_VERSION=info.get("GL_VERSION")
        ),
    }
    _common.write_json(out / f"{NAME}.json", result)
    _common.write_csv(out / f"{NAME}.csv", rows, COLUMNS)
    return result


def _load(out: Path) -> tuple[dict, list]:
    import json  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    result = json.loads((out / f"{NAME}.json").read_text())

    def read(path: Path):
        return np.rint(ds.read_image(path)[..., :3] * 255).astype(np.uint8)

    images = [
        (read(out / "raw" / f"opengl_{k}.png"), read(out / "raw" / f"diffshade_{k}.png"))
        for k in range(len(result["frames"]))
    ]
    other = result["frame0_other_reading"]["color_material"]
    images.append((images[0][0], read(out / "raw" / f"diffshade_0_{other}.png")))
    return result, images


def plot(out: Path) -> Path:
    """The side-by-side sheet, from the JSON and the raw PNGs only: one row per frame,
    and a last row with frame 0 under the other GL_COLOR_MATERIAL reading."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    result, images = _load(out)
    amp = int(result["amplify"])
    other = result["frame0_other_reading"]
    rows = [*result["frames"], {**result["frames"][0], **other, "other": True}]
    n = len(images)
    # Crop to the sphere with a margin (the same window for every frame).
    cov = np.zeros(images[0][0].shape[:2], bool)
    for a, b in images:
        cov |= a.any(-1) | b.any(-1)
    ys, xs = np.nonzero(cov)
    m = 8
    y0, y1 = max(ys.min() - m, 0), min(ys.max() + m + 1, cov.shape[0])
    x0, x1 = max(xs.min() - m, 0), min(xs.max() + m + 1, cov.shape[1])

    row_h = 2.45
    fig, axes = plt.subplots(n, 3, figsize=(7.2, row_h * n + 0.7), squeeze=False)
    for k, ((gl, ours), row) in enumerate(zip(images, rows, strict=True)):
        level = np.abs(ours.astype(np.int16) - gl.astype(np.int16))
        diff = np.clip(level * amp, 0, 255).astype(np.uint8)
        d = (
            row["diffuse"]
            if row.get("other")
            else (row["diffuse_r"], row["diffuse_g"], row["diffuse_b"])
        )
        label = f"frame {row['frame']}\nclicks: {row['clicks'] or 'none'}\n"
        if row.get("other"):
            label = f"frame 0, diffshade\nread as '{row['color_material']}'\n"
        label += f"diffuse ({d[0]:.2g}, {d[1]:.2g}, {d[2]:.2g})"
        axes[k, 0].set_ylabel(label, fontsize=8, color="#b00000" if row.get("other") else "k")
        mx = int(level.max())
        diff_title = (
            f"|difference| x{amp}: max {mx} level{'s' if mx != 1 else ''},\n"
            f"{row['px_diff_1']} px at 1, {row['px_diff_gt1']} px > 1, "
            f"{row['coverage_diff_px']} coverage"
        )
        panels = (
            (gl, "OpenGL (Mesa)"),
            (ours, "diffshade" + (f" ('{row['color_material']}')" if row.get("other") else "")),
            (diff, diff_title),
        )
        for j, (img, title) in enumerate(panels):
            ax = axes[k, j]
            ax.imshow(img[y0:y1, x0:x1], interpolation="nearest")
            ax.set_title(title, fontsize=7.5)
            ax.set_xticks([])
            ax.set_yticks([])
        # The silhouette for orientation; single differing pixels vanish when the panel
        # is scaled down, so ring them.
        axes[k, 2].contour(gl[y0:y1, x0:x1].any(-1), levels=[0.5], colors="#4070c0", linewidths=0.6)
        py, px = np.nonzero(level.max(-1) > 0)
        if 0 < len(py) <= 500:
            axes[k, 2].scatter(
                px - x0, py - y0, s=60, facecolors="none", edgecolors="#ff3030", linewidths=0.8
            )
    fig.suptitle(
        f"The lecture's program: real OpenGL vs diffshade\n{result['versions']['GL_RENDERER']},"
        f" {result['versions']['GL_VERSION']}\ndiffshade frame 0 read as "
        f"'{result['color_material']}'; red rings: differing pixels; blue: silhouette",
        fontsize=8.5,
    )
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / (row_h * n + 0.7)))
    path = out / f"{NAME}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def summary(result: dict) -> str:
    lines = [COLOR_MATERIAL_NOTE, f"diffshade reads frame 0 as: {result['color_material']}"]
    lines.append("frame  clicks      diffuse used        coverage  max  =1  >1")
    for r in result["frames"]:
        d = f"({r['diffuse_r']:.3f}, {r['diffuse_g']:.3f}, {r['diffuse_b']:.3f})"
        lines.append(
            f"{r['frame']:5d}  {r['clicks'] or '-':10s}  {d:20s} {r['coverage_diff_px']:8d}"
            f"  {r['max_level_diff']:3d}  {r['px_diff_1']:2d}  {r['px_diff_gt1']:2d}"
        )
    o = result["frame0_other_reading"]
    lines.append(
        f"frame 0 read as '{o['color_material']}' instead: max {o['max_level_diff']} level(s), "
        f"{o['px_diff_1']} px at 1, {o['px_diff_gt1']} px > 1, "
        f"{o['coverage_diff_px']} coverage"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clicks", default=None, help=f"L/M/R clicks (default {DEFAULT_CLICKS})")
    p.add_argument(
        "--color-material",
        choices=("mesa", "spec"),
        default="mesa",
        help="how diffshade reads frame 0 (default: as Mesa does)",
    )
    p.add_argument("--out", type=Path, default=HERE / "results" / NAME)
    p.add_argument("--seed", type=int, default=0, help="unused (nothing is random)")
    p.add_argument("--quick", action="store_true", help=f"clicks {QUICK_CLICKS} only")
    p.add_argument("--plot-only", action="store_true", help="redraw the PNG from saved data")
    args = p.parse_args(argv)
    clicks = (
        args.clicks if args.clicks is not None else (QUICK_CLICKS if args.quick else DEFAULT_CLICKS)
    )
    clicks = clicks.upper()
    if not set(clicks) <= set("LMR"):
        p.error(f"--clicks must be a string of L, M and R, got {args.clicks!r}")
    t0 = time.perf_counter()
    if not args.plot_only:
        result = run(args.out, clicks, args.color_material, args.seed, args.quick)
        print(summary(result))
    path = plot(args.out)
    print(f"wrote {path} ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
