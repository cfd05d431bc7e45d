"""The ``diffshade`` command line: ``render``, ``demo`` (and ``python -m diffshade``)."""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time
import traceback
from pathlib import Path

from ._xla import set_cpu_flags

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_BUG = 0, 1, 2, 70


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""


# The demo's perturbed start (the benchmarks fit from it too).
DEMO_START = {"diffuse": (0.7, 0.35, 0.6), "specular": (0.6, 0.8, 1.3), "shininess": 40.0}


def positive_float(text: str) -> float:
    """An option's value: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def size(text: str) -> int:
    """An option's value: a memory size such as 4G or 512M."""
    from ._memory import parse_size  # noqa: PLC0415

    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("max_memory: ")) from None


def count(text: str) -> int:
    """An option's value: a whole number >= 1 (at most 10^9)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if not 1 <= v <= 10**9:
        raise argparse.ArgumentTypeError(f"expected a whole number from 1 to 10^9, got {text!r}")
    return v


def _render(args: argparse.Namespace) -> None:
    out = Path(args.output)
    if out.suffix.lower() not in (".exr", ".png"):
        raise CommandError(f"-o {out}: the output must end in .exr or .png")
    _start_jax(fits=False)
    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = ds.load_scene(args.scene)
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
    _start_jax()
    import jax  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = ds.lecture_scene()
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frags = ds.fragments(scene)
    image = np.asarray(jax.block_until_ready(ds.shade(scene, frags)))
    t1 = time.perf_counter()
    image = np.asarray(jax.block_until_ready(ds.shade(scene, frags)))
    t2 = time.perf_counter()
    png, exr = outdir / "lecture_sphere.png", outdir / "lecture_sphere.exr"
    ds.write_image(png, image)
    ds.write_image(exr, image, scene=scene)
    h, w, _ = image.shape
    print("diffshade demo: the lecture's lit sphere, rendered and fitted back")
    print("  glutSolidSphere(1.0, 20, 16), smooth shading; light 0 at (1, 1, 1, 0); diffuse 0.5,")
    print(f"  specular 1, shininess 25; glOrtho(-1.5, 1.5, -1.5, 1.5, -10, 10) in {w}x{h}")
    print(
        f"  rendered: shading {1e3 * (t2 - t1):.2f} ms (first frame with rasterization and "
        f"compilation {t1 - t0:.2f} s); {int(np.asarray(frags.covered).sum())} pixels covered"
    )
    print(f"  wrote {png} (8-bit framebuffer values) and {exr} (float, scene in the header)")

    # Fit diffuse, specular and shininess back from a perturbed start.
    free = ("material.diffuse", "material.specular", "material.shininess")
    start = ds.lecture_scene(material=ds.Material(**DEMO_START))
    result = ds.fit((start, image), free)
    print(
        f"  fitted {', '.join(free)} from a perturbed start: {result.status}, "
        f"{result.steps} steps, {1e3 * result.seconds:.1f} ms (compile "
        f"{result.compile_seconds:.2f} s), residual RMS {result.rms:.2g}"
    )
    print(
        f"  {'parameter':20s} {'truth':>22s} {'start':>22s} {'recovered':>28s} {'std. error':>10s}"
    )
    for name in free:
        truth = np.atleast_1d(np.asarray(_value(scene, name), float))
        first = np.atleast_1d(np.asarray(_value(start, name), float))
        got = np.atleast_1d(np.asarray(result.params[name], float))
        err = np.max(np.atleast_1d(np.asarray(result.stderr[name], float)))
        print(
            f"  {name:20s} {_short(truth):>22s} {_short(first):>22s} {_short(got, 6):>28s} "
            f"{err:10.1e}"
        )
    fitted = np.asarray(ds.shade(ds.cast(result.scene, scene.dtype), frags))
    residual = np.clip(np.abs(fitted - image) * 1e4, 0, 1)
    sheet = outdir / "lecture_fit.png"
    ds.write_image(sheet, np.concatenate([image, fitted, residual], axis=1))
    print(f"  wrote {sheet}: target | fit | |fit - target| x 10^4")


def _value(scene, name: str):
    from ._params import get, param  # noqa: PLC0415

    return get(scene, param(scene, name))


def _short(v, digits: int = 3) -> str:
    return (
        "(" + ", ".join(f"{x:.{digits}g}" for x in v) + ")" if len(v) > 1 else f"{v[0]:.{digits}g}"
    )


def _start_jax(fits: bool = True) -> None:
    """Load JAX and the modules a command needs, diffshade's XLA flags set first; a
    command that fits also turns on 64-bit floats and the persistent compilation cache.
    The commands call it after checking their arguments, so that ``--help`` and usage
    errors never load JAX.

    In the command's own process (:func:`program`), the modules are loaded with the
    garbage collector off, and what they made is then frozen out of its reach
    (``gc.freeze``): they are hundreds of thousands of objects that live as long as the
    process, which the collections during the imports (and every full one after them)
    would walk again and again for nothing. Measured: a second ``diffshade fit`` process
    on one problem 1.76-1.77 s against 2.02-2.35 s with the collector on (128x128,
    2-core Xeon). Called from Python (:func:`main`), the collector is left alone."""
    own = _OWN_PROCESS and gc.isenabled()
    if own:
        gc.disable()
    try:
        set_cpu_flags(warn=False)  # called from Python after JAX started: nothing to set
        import jax  # noqa: PLC0415

        from . import _io  # noqa: F401, PLC0415

        if fits:
            from . import _batchfile, _fit  # noqa: F401, PLC0415

            jax.config.update("jax_enable_x64", True)
            _enable_compile_cache()
        else:
            from . import _render  # noqa: F401, PLC0415
    finally:
        if own:
            gc.freeze()
            gc.enable()


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache, so that a second ``diffshade`` process on the
    same problem reuses the compiled solve (every compile is cached, however short), and
    the fit's exported programs beside it (``_export``: it skips tracing them too); none
    where the folder cannot be made. ``main()`` called from Python puts the caller's
    export folder back after the command."""
    from ._export import use_cache  # noqa: PLC0415

    use_cache()


def _fit(args: argparse.Namespace) -> int:
    pairs = args.views
    if len(pairs) % 2 or not pairs:
        raise CommandError("give SCENE.json IMAGE pairs (one pair per view)")
    n = len(pairs) // 2
    masks = _per_view("--mask", args.mask, n)
    weights = _per_view("--weight", args.weight, n)
    inputs = [*pairs, *(m for m in args.mask or [] if m != "alpha"), *(args.weight or [])]
    outputs = _outputs(args, n, inputs)  # checked before any work: a bad name fails fast
    _start_jax()
    import diffshade as ds  # noqa: PLC0415

    from ._batchfile import dumps  # noqa: PLC0415
    from ._io import read_image_alpha  # noqa: PLC0415

    views = []
    for k, (scene_path, image_path) in enumerate(zip(pairs[0::2], pairs[1::2], strict=True)):
        scene = ds.load_scene(scene_path)
        image, alpha = read_image_alpha(image_path)
        weight = _view_weight(scene, k, image_path, alpha, masks[k], weights[k])
        views.append(ds.View(scene, image, weight))
    solver = ds.make_solver(args.solver)
    max_steps = args.max_steps or (5000 if args.solver == "adam" else 256)
    if not args.json:
        print(
            f"fitting {args.free} to {n} view{'s' * (n > 1)} with {args.solver} ...",
            file=sys.stderr,
            flush=True,
        )
    extra = {}  # passed only when asked for
    if args.exclude_edges:
        extra["exclude_edges"] = True
    if args.luminance:
        extra["luminance"] = True
    result = ds.fit(
        views,
        args.free,
        solver,
        noise=args.noise,
        srgb=args.srgb,
        separable="auto" if not args.plain else False,
        max_steps=max_steps,
        **extra,
    )
    written, notes, scale = _write_outputs(outputs, views, result, args.srgb)
    if args.json:
        out = result.to_json()
        out["written"] = [str(path) for path in written]
        if scale is not None:
            out["sheet_scale"] = scale
        print(dumps(out))
    else:
        print(result.summary())
        for path, note in zip(written, notes, strict=True):
            print(f"wrote {path}: {note}")
    return EXIT_OK if result.status == "successful" else EXIT_FAILED


OUTPUTS = ("write_fit", "write_residual", "sheet")  # in the order they are written


def _per_view(option: str, given: list[str] | None, n: int) -> list[str | None]:
    """An option given once (for every view) or once per view, as one entry per view."""
    given = given or []
    if len(given) in (0, 1):
        return (given or [None]) * n
    if len(given) != n:
        raise CommandError(
            f"{option}: given {len(given)} times for {n} view{'s' * (n > 1)}; give it once "
            f"(for every view) or {n} times (one per view, in their order)"
        )
    return list(given)


def _numbered(path: Path, k: int, n: int) -> Path:
    """One view's output: ``path`` itself for one view, else ``stem-k.suffix``."""
    return path if n == 1 else path.with_name(f"{path.stem}-{k}{path.suffix}")


def _outputs(args: argparse.Namespace, n: int, inputs: list[str]) -> dict[str, list[Path]]:
    """The output files per kind, one per view; their names and folders checked, and none
    of them one of the ``inputs`` or another output."""
    out: dict[str, list[Path]] = {}
    seen: dict[str, str] = {os.path.realpath(p): "an input" for p in inputs}
    for kind in OUTPUTS:
        given = getattr(args, kind)
        if given is None:
            continue
        option = "--" + kind.replace("_", "-")
        path = Path(given)
        if path.suffix.lower() not in (".exr", ".png"):
            raise CommandError(f"{option} {given}: the output must end in .exr or .png")
        if not path.parent.is_dir():
            what = "is not a folder" if path.parent.exists() else "does not exist"
            raise CommandError(f"{option} {given}: the folder {path.parent} {what}")
        out[kind] = [_numbered(path, k, n) for k in range(n)]
        for p in out[kind]:
            key = os.path.realpath(p)
            if seen.get(key) == "an input":
                raise CommandError(f"{option} {given}: {p} is an input; it would be overwritten")
            if key in seen:
                raise CommandError(f"{option} {given}: {p} is also written by {seen[key]}")
            seen[key] = option
    return out


def _view_weight(scene, k: int, image_path: str, alpha, mask: str | None, weight: str | None):
    """View ``k``'s pixel weights from ``--mask`` and ``--weight`` (None: every pixel
    counts). A mask file keeps the pixels that are neither black nor fully transparent;
    ``--mask alpha`` the pixels of the target whose alpha is > 0."""
    import numpy as np  # noqa: PLC0415

    from ._io import read_image, read_image_alpha  # noqa: PLC0415

    h, w, c = scene.viewport.height, scene.viewport.width, scene.shape[2]

    def fits(option: str, path: str, a) -> None:
        if a.shape[:2] != (h, w):
            raise CommandError(
                f"{option} {path}: {a.shape[1]}x{a.shape[0]} pixels, but view {k}'s viewport "
                f"is {w}x{h}"
            )

    total = None
    if mask == "alpha":
        if alpha is None:
            raise CommandError(f"--mask alpha: {image_path} has no alpha channel")
        fits("--mask alpha", image_path, alpha)
        total = (alpha > 0).astype(np.float64)
    elif mask is not None:
        image, mask_alpha = read_image_alpha(mask)
        fits("--mask", mask, image)
        colors = image if mask_alpha is None else image[..., :-1]
        used = np.any(colors != 0, axis=-1)
        if mask_alpha is not None:
            used &= mask_alpha != 0
        total = used.astype(np.float64)
    if weight is not None:
        wt = np.asarray(read_image(weight), np.float64)
        fits("--weight", weight, wt)
        if wt.shape[-1] not in (1, c):
            want = "1" if c == 1 else f"1 or {c}"
            raise CommandError(
                f"--weight {weight}: {wt.shape[-1]} channels; expected {want} (the scene's "
                f"{scene.channels} has {c})"
            )
        bad = int(np.sum(~(np.isfinite(wt) & (wt >= 0))))
        if bad:
            raise CommandError(f"--weight {weight}: {bad} values are negative or not finite")
        wt = wt[..., 0] if wt.shape[-1] == 1 else wt
        if total is None:
            total = wt
        else:
            total = total[..., None] * wt if wt.ndim == 3 else total * wt
    return total


def _write_outputs(outputs: dict[str, list[Path]], views, result, srgb: bool):
    """Write the fitted renders, residuals and sheets; the paths, what each holds, and the
    sheets' residual scale (None without sheets)."""
    if not outputs:
        return [], [], None
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    fits, residuals, targets = [], [], []
    for k, view in enumerate(views):
        scene = ds.cast(result.scenes[k], view.scene.dtype)
        fit = np.asarray(ds.render(scene), np.float64)
        target = np.asarray(view.image, np.float64)[..., : fit.shape[-1]]
        if srgb:
            target = ds.srgb_to_linear(target)
        r = fit - target
        fits.append((fit, scene))
        residuals.append(np.where(np.isfinite(r), r, 0.0))  # a NaN target: a pixel ignored
        targets.append(np.where(np.isfinite(target), target, 0.0))
    written, notes = [], []
    for k, path in enumerate(outputs.get("write_fit", [])):
        ds.write_image(path, fits[k][0], scene=fits[k][1])
        written.append(path)
        notes.append(f"the fitted render of view {k}")
    for k, path in enumerate(outputs.get("write_residual", [])):
        ds.write_image(path, residuals[k])
        written.append(path)
        notes.append(f"fit - target of view {k}")
    scale = None
    if "sheet" in outputs:
        largest = max(float(np.max(np.abs(r), initial=0.0)) for r in residuals)
        # The power of ten that brings the largest residual into (0.1, 1].
        scale = 1.0 if largest == 0 else 10.0 ** min(300, math.floor(-math.log10(largest)))
        if largest * scale > 1:  # log10 rounded up
            scale /= 10
        for k, path in enumerate(outputs["sheet"]):
            sheet = np.concatenate([targets[k], fits[k][0], np.abs(residuals[k]) * scale], axis=1)
            ds.write_image(path, sheet)
            written.append(path)
            notes.append(f"view {k}: target | fit | |fit - target| x {scale:g}")
    return written, notes, scale


def _structure_key(scene) -> str:
    """What must be equal for items to share a batch: everything but the fitted values
    (geometry, camera, switches, spot directions, light kinds)."""
    import json  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    from ._params import LIGHT_KEYS, MATERIAL_KEYS  # noqa: PLC0415

    d = ds.scene_to_dict(scene)
    if isinstance(scene.geometry, ds.Mesh):  # one path in two folders: two meshes
        d["geometry"]["path"] = str(scene.geometry.file.resolve())
    for key in MATERIAL_KEYS:
        d["material"].pop(key)
    d["light_model"].pop("ambient")
    for light in d["lights"]:
        w = light["position"][3]
        for key in LIGHT_KEYS:
            light.pop(key)
        light["w"] = w
    return json.dumps(d, sort_keys=True)


def _fit_batch(args: argparse.Namespace) -> int:
    _start_jax()
    import numpy as np  # noqa: PLC0415

    import data_synth  # noqa: PLC0415
    import diffshade as ds  # noqa: PLC0415
    from data_synth._manifest import MANIFEST, sha256_file  # noqa: PLC0415
    from diffshade._params import START_VALUES, allowed_names, get, param  # noqa: PLC0415

    from ._batchfile import Output, dumps, header  # noqa: PLC0415
    from ._params import resolve  # noqa: PLC0415

    dataset = data_synth.load(args.dataset)
    free = [n.strip() for n in args.free.split(",") if n.strip()]
    if dataset:
        resolve(dataset[0].views[0].scene, free)  # bad names fail before --out is touched
    head = header(
        sha256_file(Path(args.dataset) / MANIFEST),
        free,
        args.solver or "default",
        args.start,
        args.starts,
        exclude_edges=args.exclude_edges,
        luminance=args.luminance,
    )
    out = Output(args.out, head) if args.out else None
    if out is None:
        print(dumps(head), flush=True)
    done = out.done if out is not None else set()
    todo = [s for s in dataset if s.id not in done]
    groups: dict[tuple, list] = {}
    for sample in todo:
        key = (len(sample.views),) + tuple(
            (_structure_key(v.scene), v.image.shape) for v in sample.views
        )
        groups.setdefault(key, []).append(sample)
    from ._progress import Progress  # noqa: PLC0415

    total, finished, failed = len(todo), 0, 0
    bar = Progress(total, label="fit-batch")
    try:
        for samples in groups.values():
            for lo in range(0, len(samples), args.chunk):
                chunk = samples[lo : lo + args.chunk]
                views = []
                overrides = []
                for k in range(len(chunk[0].views)):
                    template = chunk[0].views[k].scene
                    images = np.stack([s.views[k].image for s in chunk])
                    views.append((template, images))
                    over = {}
                    for name in allowed_names(template):
                        p = param(template, name)
                        values = np.stack([np.asarray(get(s.views[k].scene, p)) for s in chunk])
                        if name in free:
                            if args.start == "neutral" and p.kind != "position":
                                key = name.rsplit(".", 1)[1]
                                values = np.full_like(values, START_VALUES[key])
                            over[name] = values
                        elif not np.all(values == values[:1]):
                            over[name] = values
                    overrides.append(over)
                result = ds.fit_batch(
                    views,
                    free,
                    ds.make_solver(args.solver) if args.solver else None,
                    overrides=overrides,
                    starts=args.starts,
                    exclude_edges=args.exclude_edges,
                    luminance=args.luminance,
                )
                share = result.seconds / len(chunk)
                lines = []
                for sample, item in zip(chunk, result.items, strict=True):
                    lines.append(
                        {
                            "id": sample.id,
                            **item,
                            "seconds": share,
                            "compile_seconds": result.compile_seconds,
                        }
                    )
                    failed += item["status"] != "successful"
                if out is not None:
                    out.write(lines)
                else:
                    print("".join(dumps(x) + "\n" for x in lines), end="", flush=True)
                finished += len(chunk)
                bar.update(finished)
    finally:
        if out is not None:
            out.close()
    bar.close(finished, f"{len(done)} already done" if done else "")
    return EXIT_FAILED if failed else EXIT_OK


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (and exit status 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="diffshade",
        description="Differentiable OpenGL fixed-function lighting: render and fit lit spheres.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("render", help="render a JSON scene to an EXR or PNG image")
    r.add_argument("scene", help="scene JSON file")
    r.add_argument("-o", "--output", required=True, help="output image (.exr or .png)")
    r.set_defaults(run=_render)
    f = sub.add_parser("fit", help="fit material and light parameters to images")
    f.add_argument(
        "--free",
        required=True,
        help="comma-separated parameters, e.g. material.diffuse,material.shininess",
    )
    f.add_argument(
        "views",
        nargs="+",
        metavar="SCENE.json IMAGE",
        help="one or more scene/image pairs; the first scene holds the start",
    )
    f.add_argument(
        "--solver", default="lm", choices=["lm", "gn", "dogleg", "bfgs", "lbfgs", "cg", "adam"]
    )
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.add_argument(
        "--noise",
        type=positive_float,
        default=None,
        help="the images' noise standard deviation (> 0), if known",
    )
    f.add_argument(
        "--srgb",
        action="store_true",
        help="decode sRGB-encoded images (photographs) to linear values first",
    )
    f.add_argument(
        "--plain", action="store_true", help="solve all parameters together (no closed-form colors)"
    )
    f.add_argument(
        "--max-steps", type=count, default=None, help="at most this many steps (default 256)"
    )
    f.add_argument(
        "--mask",
        action="append",
        metavar="MASK",
        help="fit only the pixels of this image that are neither black nor fully "
        "transparent; 'alpha': the pixels of each target whose alpha is > 0. Once for every "
        "view, or once per view in their order",
    )
    f.add_argument(
        "--weight",
        action="append",
        metavar="WEIGHT",
        help="per-pixel weights >= 0 (an image of 1 channel, or one per color channel); "
        "once for every view, or once per view. With --mask, the two multiply",
    )
    f.add_argument(
        "--write-fit",
        metavar="FIT",
        help="write the fitted render (.exr or .png; with several views FIT-0, FIT-1, ...)",
    )
    f.add_argument(
        "--write-residual",
        metavar="RES",
        help="write fit - target, signed in .exr (a .png clamps it to [0, 1], losing the "
        "negative values); named per view as --write-fit",
    )
    f.add_argument(
        "--sheet",
        metavar="SHEET",
        help="write target | fit | |fit - target| side by side, the residual scaled by a "
        "power of ten that makes the largest one show (printed, and sheet_scale in --json); "
        "named per view as --write-fit",
    )
    f.set_defaults(run=_fit)
    b = sub.add_parser("fit-batch", help="fit every sample of a data_synth dataset")
    b.add_argument("--dataset", required=True, help="a data_synth dataset folder")
    b.add_argument(
        "--free",
        default="material.diffuse,material.specular,material.shininess",
        help="comma-separated parameters (default: diffuse, specular, shininess)",
    )
    b.add_argument(
        "--out", default=None, help="JSON lines file; items already in it are skipped (resume)"
    )
    b.add_argument(
        "--solver",
        default=None,
        choices=["lm", "gn", "dogleg", "bfgs", "lbfgs", "cg", "adam"],
        help="default: the bounded Levenberg-Marquardt (ds.default_solver)",
    )
    b.add_argument(
        "--start",
        default="neutral",
        choices=["neutral", "scene"],
        help="start the free parameters at neutral values (colors 0.5, shininess "
        "20, ...) or at the scenes' own values",
    )
    b.add_argument("--starts", type=count, default=1, help="starts per item (multi-start)")
    b.add_argument("--chunk", type=count, default=256, help="items per batch")
    b.set_defaults(run=_fit_batch)
    for command in (f, b):
        command.add_argument(
            "--exclude-edges",
            action="store_true",
            help="leave out the pixels on the object's silhouette (ds.fit's exclude_edges)",
        )
        command.add_argument(
            "--luminance",
            action="store_true",
            help="fit the targets' luminance, not their colors (ds.fit's luminance)",
        )
    for command in (r, f, b):
        command.add_argument(
            "--max-memory",
            type=size,
            default=None,
            metavar="SIZE",
            help="refuse work estimated to need more memory than this (e.g. 4G; default: "
            "half of the available memory)",
        )
    d = sub.add_parser("demo", help="render the lecture's sphere (no arguments needed)")
    d.add_argument("--out", default=".", help="folder for the images (default: here)")
    d.set_defaults(run=_demo)
    return p


_OWN_PROCESS = False  # set by :func:`program`: the process is the command's alone


def program() -> int:
    """The ``diffshade`` command: :func:`main` in a process of its own, which may tune
    the process's garbage collector for its start (see :func:`_start_jax`)."""
    global _OWN_PROCESS
    _OWN_PROCESS = True
    return main()


def main(argv: list[str] | None = None) -> int:
    """Run a command. Exit status: 0 done (a fit that succeeded), 1 a fit that did not
    succeed (or found no pixel with information), 2 bad input (one line on standard
    error naming the file, field or option), 70 a bug (with its traceback)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, already printed)
        return int(e.code or 0)
    # Called from Python, the command leaves the caller's exported programs as they were.
    exports = sys.modules.get("diffshade._export")
    before = exports.folder() if exports is not None else None
    try:
        return _run(args)
    finally:
        exports = sys.modules.get("diffshade._export")
        if not _OWN_PROCESS and exports is not None:
            exports.enable(before)


def _run(args: argparse.Namespace) -> int:
    try:
        if getattr(args, "max_memory", None) is not None:
            from ._memory import set_max_memory  # noqa: PLC0415

            set_max_memory(args.max_memory)
        status = args.run(args)
    except KeyboardInterrupt:
        print(f"diffshade {args.command}: interrupted", file=sys.stderr)
        return 130
    except (CommandError, ValueError, OSError, RecursionError, OverflowError) as e:
        print(f"diffshade {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except Exception:
        traceback.print_exc()
        print(
            f"diffshade {args.command}: internal error: this is a bug in diffshade; please "
            "report it with the command line and the traceback above",
            file=sys.stderr,
        )
        return EXIT_BUG
    return EXIT_OK if status is None else status


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, RecursionError):
        return "input nested too deeply"
    return text
