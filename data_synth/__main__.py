"""``python -m data_synth --n N --seed S --out DIR [options]``: generate a dataset.

Exit status 0 on success, 1 when the folder may not be written (it holds another
dataset, or this one without ``--resume``; it cannot be created), 2 for bad arguments
or a folder that another run holds (locked).
"""

from __future__ import annotations

import argparse
import sys


def _noise(spec: str) -> str:
    from ._noise import parse_noise  # noqa: PLC0415

    try:
        return parse_noise(spec).spec
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("noise: ")) from None


def _whole(text: str) -> int:
    """A whole number (range checks are make_settings')."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def _size(text: str) -> int:
    from diffshade.cli import size  # noqa: PLC0415

    return size(text)


def parser() -> argparse.ArgumentParser:
    from ._presets import PRESETS  # noqa: PLC0415

    p = argparse.ArgumentParser(
        prog="python -m data_synth",
        description="Render a synthetic dataset of lit spheres with known ground truth.",
    )
    p.add_argument("--n", type=_whole, required=True, help="number of samples")
    p.add_argument("--seed", type=_whole, required=True, help="random seed (>= 0)")
    p.add_argument("--out", required=True, help="output folder (created if needed)")
    p.add_argument("--preset", default="general", choices=list(PRESETS), help="default: general")
    p.add_argument(
        "--noise",
        type=_noise,
        default="none",
        metavar="SPEC",
        help="none (default), gaussian:SIGMA or poisson:PEAK; on the whole image",
    )
    p.add_argument(
        "--bits", default="float", choices=["8", "float"], help="float (EXR) or 8 (EXR + PNG)"
    )
    p.add_argument("--size", type=_whole, default=64, metavar="PX", help="image size (default 64)")
    p.add_argument("--resume", action="store_true", help="complete or repair a dataset in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--max-memory",
        type=_size,
        default=None,
        metavar="SIZE",
        help="refuse renders estimated to need more memory than this (default: half of the "
        "available memory)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    from diffshade import set_cpu_flags  # noqa: PLC0415

    from ._generate import generate, make_settings  # noqa: PLC0415
    from ._manifest import DatasetError  # noqa: PLC0415

    try:
        make_settings(args.n, args.seed, args.preset, args.noise, args.bits, args.size)
    except ValueError as e:
        p.error(str(e))
    set_cpu_flags(warn=False)  # called from Python after JAX started: nothing to set
    if args.max_memory is not None:
        from diffshade import set_max_memory  # noqa: PLC0415

        set_max_memory(args.max_memory)
    try:
        summary = generate(
            args.out,
            args.n,
            args.seed,
            preset=args.preset,
            noise=args.noise,
            bits=args.bits,
            size=args.size,
            resume=args.resume,
            progress=not args.quiet,
        )
    except DatasetError as e:
        print(f"python -m data_synth: error: {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as e:  # InUseError (locked) among them
        print(f"python -m data_synth: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {summary.manifest}: {summary.generated} samples rendered, {summary.reused} kept")
    return 0


if __name__ == "__main__":
    sys.exit(main())
