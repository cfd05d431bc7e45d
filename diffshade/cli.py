"""The ``diffshade`` command line: ``render``, ``demo`` (and ``python -m diffshade``)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ._xla import set_cpu_flags


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""


def _render(args: argparse.Namespace) -> None:
    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = ds.load_scene(args.scene)
    out = Path(args.output)
    if out.suffix.lower() not in (".exr", ".png"):
        raise CommandError(f"-o {out}: the output must end in .exr or .png")
    t0 = time.perf_counter()
    image = jax.block_until_ready(ds.render(scene))
    t1 = time.perf_counter()
    image = jax.block_until_ready(ds.render(scene))
    t2 = time.perf_counter()
    ds.write_image(out, image, scene=scene)
    h, w, c = image.shape
    print(
        f"wrote {out}: {w}x{h}, {'rgb' if c == 3 else 'mono'}; "
        f"render {1e3 * (t2 - t1):.2f} ms (first call with compilation {t1 - t0:.2f} s)"
    )


def _demo(args: argparse.Namespace) -> None:
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = ds.lecture_scene()
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    image = jax.block_until_ready(ds.render(scene))
    t1 = time.perf_counter()
    image = np.asarray(jax.block_until_ready(ds.render(scene)))
    t2 = time.perf_counter()
    png, exr = outdir / "lecture_sphere.png", outdir / "lecture_sphere.exr"
    ds.write_image(png, image)
    ds.write_image(exr, image, scene=scene)
    covered = np.asarray(ds.fragments(scene).covered).sum()
    h, w, _ = image.shape
    print("diffshade demo: the lecture's lit sphere")
    print("  light 0 at (1, 1, 1, 0); diffuse 0.5, specular 1, shininess 25; glOrtho(-1.5, 1.5,")
    print(f"  -1.5, 1.5, -10, 10) in {w}x{h}; glutSolidSphere(1.0, 20, 16), smooth shading")
    print(
        f"  rendered in {1e3 * (t2 - t1):.2f} ms (first call with compilation "
        f"{t1 - t0:.2f} s); {covered} pixels covered"
    )
    c = image[h // 2, w // 2]
    print(f"  color range [{image.min():.4f}, {image.max():.4f}]; center pixel {np.round(c, 4)}")
    print(f"  wrote {png} (8-bit) and {exr} (float, scene in the header)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="diffshade",
        description="Differentiable OpenGL fixed-function lighting: render and fit lit spheres.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("render", help="render a JSON scene to an EXR or PNG image")
    r.add_argument("scene", help="scene JSON file")
    r.add_argument("-o", "--output", required=True, help="output image (.exr or .png)")
    r.set_defaults(run=_render)
    d = sub.add_parser("demo", help="render the lecture's sphere (no arguments needed)")
    d.add_argument("--out", default=".", help="folder for the images (default: here)")
    d.set_defaults(run=_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    set_cpu_flags()
    try:
        args.run(args)
    except (CommandError, ValueError, OSError) as e:
        print(f"diffshade {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0
