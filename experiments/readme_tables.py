"""The README's figures, written from the committed results in experiments/results/.

Each generated block of README.md sits between ``<!-- begin generated: NAME -->`` and
``<!-- end generated: NAME -->``; NAME is a key of :data:`BLOCKS`, which names the JSON
file the block is written from. Everything between the markers is rewritten: edit the
wording here, not in the README. Every block ends with the machine that its file
recorded (CPU model, SIMD flags, cores, JAX version and commit), or says that the
machine was not recorded.

Run: ``python experiments/readme_tables.py`` rewrites README.md; ``--check`` writes
nothing and exits 1 with a diff when the README differs from what it would write
(``tests/test_readme_tables.py`` runs it on the committed files).
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
import math
import re
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
RESULTS = REPO / "experiments" / "results"
WIDTH = 88  # the README's paragraphs are wrapped at this width

MARKERS = re.compile(
    r"(<!-- begin generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)"
    r"(<!-- end generated: (?P=name) -->)",
    re.S,
)
WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}


# Formatting: numbers as the README writes them.


def sci(x: float, digits: int = 0) -> str:
    """``4e-13``, ``1.6e-6``: scientific notation without the exponent's leading zero."""
    mantissa, exponent = f"{x:.{digits}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def up(x: float) -> str:
    """``x`` rounded up to one significant digit (a bound: "within 0.0007")."""
    scale = 10.0 ** math.floor(math.log10(x))
    return f"{math.ceil(x / scale - 1e-9) * scale:.{max(0, -math.floor(math.log10(x)))}f}"


def faster(speedup: float) -> str:
    return f"{speedup:.2f}x faster" if speedup >= 1 else f"{1 / speedup:.2f}x slower"


def word(n: int) -> str:
    return WORDS.get(n, str(n))


def para(text: str) -> str:
    """One paragraph, wrapped at the README's width."""
    return textwrap.fill(
        " ".join(text.split()), WIDTH, break_long_words=False, break_on_hyphens=False
    )


def table(header: list[str], rows: list[list[str]]) -> str:
    def line(cells: list[str]) -> str:
        return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"

    return "\n".join([line(header), "|" + "---|" * len(header), *map(line, rows)])


def machine(data: dict[str, Any], source: str, extra: str = "") -> str:
    """The closing line of a block: the machine and versions its JSON recorded."""
    hw, versions, meta = data.get("hardware"), data.get("versions", {}), data.get("meta", {})
    if hw:
        simd = ", ".join(hw.get("simd") or []) or "no AVX"
        cpu = f"{hw['cpu_model']} ({simd}), {hw['cpu_count']} cores"
        if hw.get("cpu_steal") is not None:
            cpu += f", {100 * hw['cpu_steal']:.0f}% of its CPU time taken by the hypervisor"
    elif data.get("cpu_model"):
        cpu = f"{data['cpu_model']} (SIMD not recorded), {data.get('cpu_count')} cores"
    else:
        seen = [str(meta[k]) for k in ("machine",) if meta.get(k)]
        seen += [f"{meta['cpus']} CPUs"] if meta.get("cpus") else []
        cpu = "machine not recorded" + (f" ({', '.join(seen)})" if seen else "")
    parts = [cpu]
    jax = versions.get("jax") or meta.get("jax")
    if jax:
        parts.append(f"JAX {jax}")
    if versions.get("git"):
        parts.append(f"commit {versions['git']}")
    if extra:
        parts.append(extra)
    return para(f"Measured on: {'; '.join(parts)} ([figures](experiments/results/{source}.json)).")


def blocks(*parts: str) -> str:
    return "\n\n".join(parts)


# The blocks, one function each, from the loaded JSON of its file.


def bench_forward(d: dict[str, Any]) -> str:
    r = d["results"]["diffshade CPU_FLAGS"]
    default = d["results"]["XLA default flags"]
    render = r["render_s"]
    rows = [
        [
            "diffshade `render` (ray cast + shading)",
            f"{render * 1e3:.1f} ms",
            f"{r['numpy64_s'] / render:.1f}x faster than NumPy float64 "
            f"({r['numpy64_s'] * 1e3:.0f} ms)",
        ],
        ["shading alone, fragments cached", f"{r['shade_s'] * 1e3:.1f} ms", ""],
        [
            "value + gradient of an L2 loss w.r.t. the material",
            f"{r['value_and_grad_s'] * 1e3:.1f} ms",
            f"{r['value_and_grad_s'] / render:.1f}x the render",
        ],
        [
            "a plain copy of the image's bytes",
            f"{r['jax_copy_s'] * 1e3:.2f} ms",
            f"the render is {render / r['jax_copy_s']:.0f}x a copy",
        ],
    ]
    if "mesa_frame_s" in r:
        mesa = (
            f"{r['mesh_shade_s'] / r['mesa_frame_s']:.2f}x Mesa llvmpipe's "
            f"{r['mesa_frame_s'] * 1e3:.2f} ms per frame"
        )
    else:
        mesa = "Mesa not measured"
    rows += [
        [
            "lecture frame (glutSolidSphere(1, 20, 16), smooth, 500x500), fragments cached",
            f"{r['mesh_shade_s'] * 1e3:.2f} ms",
            mesa,
        ],
        [
            "its one-off rasterization",
            f"{r['mesh_fragments_s'] * 1e3:.0f} ms",
            "kept by `ds.fragments` per geometry and camera",
        ],
    ]
    n = d["size"]
    grad = default["value_and_grad_s"]
    return blocks(
        para(
            f"**Forward model** (`experiments/bench_forward.py`: {n}x{n} analytic sphere, one "
            "directional and one attenuated positional light, float32):"
        ),
        table(["", "time", "ratio"], rows),
        para(
            f"With XLA's default CPU flags the same gradient takes {grad * 1e3:.0f} ms "
            f"({grad / default['render_s']:.1f}x the render): its YNNPACK reduction fusions "
            "are slow here, and `ds.set_cpu_flags()` turns them off."
        ),
        machine(d, "bench_forward"),
    )


def demo_first_text(fresh: dict) -> str:
    """The sentence on the demo's first fit (absent from results made before it)."""
    demo = fresh.get("first demo fit")
    if demo is None:
        return ""
    return (
        "The demo's first fit (the GLUT sphere, smooth, 500x500, fitted per vertex) takes "
        f"{demo['wall_seconds']:.1f} s in a fresh process, {demo['steps']} steps. "
    )


def enable_cache_text(fresh: dict) -> str:
    """The sentence on ``ds.enable_cache`` (absent from results made before it)."""
    later = fresh.get("first ds.fit, later process with ds.enable_cache")
    if later is None:
        return ""
    filled = fresh["first ds.fit filling ds.enable_cache"]
    return (
        f"With `ds.enable_cache()` (what the commands do), the process that fills the cache "
        f"takes {filled['wall_seconds']:.1f} s for its first fit, and a later Python process's "
        f"first `ds.fit` on a problem of the same structure {later['wall_seconds']:.2f} s "
        f"(JAX's compile events: {later['compile_seconds']:.2f} s; medians of "
        f"{fresh['runs']}). "
    )


def bench_fit(d: dict[str, Any]) -> str:
    r = d["results"]
    base = r["diffshade default fit"]["seconds"]

    def row(label: str, key: str, steps: bool) -> list[str]:
        x = r[key]
        time = f"{x['seconds'] * 1e3:.1f} ms" + (f", {x['steps']} steps" if steps else "")
        return [label, time, f"{x['seconds'] / base:.1f}x", sci(x["error"])]

    adam_key = "Adam (optax, lr 1e-2, <= 5000 steps)"
    adam = "Adam (optax, lr 1e-2), " + (
        "to 1e-6" if r[adam_key].get("reached_1e-6") else "5000 steps, not reaching 1e-6"
    )
    cache, fresh = d["cache"], d["first"]
    first, second = cache["first"]["compile_seconds"], cache["later"][0]["compile_seconds"]
    lm, fresh_fit_wall = fresh["minimal LM"], fresh["first ds.fit"]["wall_seconds"]
    rows = [
        row(
            "`ds.fit` default (separable, lean Gauss-Newton)",
            "diffshade default fit",
            True,
        ),
        row("plain bounded LM over all 7", "diffshade plain solve", True),
        row(
            "scipy `least_squares` lm, finite differences, NumPy renderer",
            "scipy least_squares lm (finite differences)",
            False,
        ),
        row(
            "scipy `least_squares` trf, the same",
            "scipy least_squares trf (finite differences)",
            False,
        ),
        row(adam, adam_key, True),
        [
            "minimal jitted LM (`MINIMAL_LM`: `jacfwd`, normal equations, one `while_loop`)",
            f"{lm['seconds'] * 1e3:.1f} ms, {lm['steps']} steps",
            f"{lm['seconds'] / base:.1f}x",
            sci(lm["error"]),
        ],
    ]
    lean, varpro = r.get("lean LM reference"), r.get("variable projection reference")
    lean_text = ""
    if lean is not None and varpro is not None:
        rows.append(
            row(
                "lean LM reference (`lean_lm`: closed-form Jacobian, one product for "
                "`J^T J`, no bounds)",
                "lean LM reference",
                True,
            )
        )
        rows.append(
            row(
                "variable projection reference (`varpro_newton`: colors in closed form, "
                "Newton on the shininess)",
                "variable projection reference",
                True,
            )
        )
        same = r["diffshade default fit"]
        lean_text = (
            "Two references show what a solve of this one problem can reach on this "
            "machine, both on the NumPy model's geometry, without bounds or a report. "
            "The lean LM is the issue's lean step over all 7 parameters (the Jacobian's "
            "columns in closed form, `J^T J` and `J^T r` from one product, one "
            "`while_loop`). The variable projection reference solves the colors in "
            "closed form for a shininess and runs Newton's method on the shininess "
            "alone (the explained sum of squares and its two derivatives from two small "
            "products per step, 5 steps in a program without a loop, then a check that "
            "the clamp and the bounds are inactive). Their runs alternated with the "
            "default fit's, scipy `lm`'s and Adam's, in the same minutes, against scipy "
            f"`lm` and Adam: the lean LM {lean['scipy_lm_over_it']:.1f}x and "
            f"{lean['adam_over_it']:.1f}x, the variable projection reference "
            f"{varpro['scipy_lm_over_it']:.1f}x and {varpro['adam_over_it']:.1f}x, the "
            f"default fit {same['scipy_lm_over_default_fit']:.1f}x and "
            f"{same['adam_over_default_fit']:.1f}x; the default fit's solve takes "
            f"{varpro['default_fit_over_it']:.1f}x the variable projection reference's "
            "time. "
        )
    half = base / r["diffshade plain solve"]["seconds"]
    half_text = "about half" if 0.4 <= half <= 0.6 else f"{half:.1f}x"
    scipy = min(r[k]["seconds"] for k in r if k.startswith("scipy")) / base
    aims = {
        "20x scipy": scipy >= 20,
        "50x Adam": r[adam_key]["seconds"] / base >= 50,
        "a first fit within 2x the minimal LM": fresh_fit_wall <= 2 * lm["compile_seconds"],
    }
    if not any(aims.values()):
        verdict = "are not met"
    elif all(aims.values()):
        verdict = "are met"
    else:
        met = ", ".join(k for k, v in aims.items() if v)
        verdict = f"are met for {met} only"

    default = r["diffshade default fit"]
    call_text = ""
    if "call_over_solve" in default:
        call_text = (
            f"A whole warm `ds.fit` call (the solve, the Jacobian at the optimum and the "
            f"report; the same camera each time, whose covered pixels `ds.fit` keeps) takes "
            f"{default['call_seconds'] * 1e3:.1f} ms, {default['call_over_solve']:.2f}x its "
            "own solve (median over the calls; the aim: at most 2x"
            f"{'' if default['call_over_solve'] <= 2 else ', not met'}). The solve's time "
            "includes transferring its targets: at this size `ds.fit` keeps them on the "
            "host, for each program's call to take with its other arguments, rather than "
            "transfer them on their own beforehand. "
        )
        if "call_seconds_with_cache" in default:
            call_text += (
                "With `ds.enable_cache()` on (its exported programs, found by a key made "
                "on every call), the same warm call takes "
                f"{default['call_seconds_with_cache'] * 1e3:.1f} ms, measured after the "
                "other benchmarks of the process: the machine's speed may differ from the "
                "figure before it. "
            )

    b = d["bounds"]
    full, diffuse = b["diffuse, specular, shininess"], b["diffuse only"]
    ends = "at once" if full["steps"] == 0 else f"after {full['steps']} steps"
    zero = " with specular exactly 0" if "material.specular" in full["at_bound"] else ""
    select, largest = b["select_model"], b["largest candidate"]
    fresh_select = b["first select in a fresh process"]["call_seconds"]
    fresh_fit = b["first fit in a fresh process"]["call_seconds"]
    n = d["size"]
    return blocks(
        para(
            f"**One fit** (`experiments/bench_fit.py`: {n}x{n} analytic sphere, 7 free "
            "parameters, diffuse RGB, specular RGB and shininess, float64, the same start; "
            "time to a relative parameter error of 1e-6):"
        ),
        table(["", "solve", "ratio", "error"], rows),
        para(
            f"A first `ds.fit` in a fresh process without a compilation cache takes "
            f"{fresh_fit_wall:.1f} s (medians of {fresh['runs']} processes), "
            f"{fresh_fit_wall / lm['compile_seconds']:.1f}x the {lm['compile_seconds']:.2f} s "
            "in which the minimal LM traces and compiles (the aim: at most 2x). The minimal "
            "LM closes over its fragments and target, so XLA folds the lighting's geometry "
            f"into constants and it solves in {lm['seconds'] * 1e3:.1f} ms; `ds.fit` takes "
            "them as arguments, so that one program serves every image of the problem's "
            "structure. "
            + demo_first_text(fresh)
            + enable_cache_text(fresh)
            + f"`diffshade fit` compiles for {first:.1f} s in its first process, which "
            "also writes the fit's programs exported (`jax.export`, keyed by the problem's "
            "structure); the next ones read those back instead of tracing them, find their "
            f"compiled code in the persistent cache (JAX's compile events: {second:.2f} s) "
            f"and take {cache['later_median_seconds']:.2f} s each, "
            f"{cache['later_median_seconds'] - cache['jax_alone_median_seconds']:+.2f} s from a "
            "process that only imports JAX, equinox and optimistix and computes once "
            f"({cache['jax_alone_median_seconds']:.2f} s; the aim: at most +0.5 s; medians of "
            f"{cache['runs']}). The separable solve (colors in closed form, the lean solve only on "
            f"the shininess) takes {half_text} the plain solve. {call_text}{lean_text}"
            "The aims of the "
            "time-to-an-answer issue (20x scipy, 50x Adam, a first fit in a fresh process "
            "within 2x the minimal LM's trace and compile) "
            f"{verdict}."
        ),
        para(
            "A term the image lacks (`bench_bounds` in the same script: a Lambert target, "
            f"{n}x{n}, fitted with diffuse, specular and shininess free from specular 0.3, "
            f"shininess 20): the solve ends {ends}{zero} and takes "
            f"{full['seconds'] * 1e3:.1f} ms, {full['seconds'] / diffuse['seconds']:.2f}x the "
            f"diffuse-only fit of the same target ({diffuse['seconds'] * 1e3:.1f} ms). "
            f"`ds.select_model` on that image chooses `{select['chosen']}`; a warm call takes "
            f"{select['call_seconds'] * 1e3:.0f} ms, "
            f"{select['call_seconds'] / largest['call_seconds']:.1f}x one warm fit of its "
            f"largest candidate, and a first call in a fresh process {fresh_select:.1f} s, "
            f"{fresh_select / fresh_fit:.1f}x that candidate's first fit."
        ),
        *([_demo_paragraph(d)] if "demo" in d else []),
        machine(d, "bench_fit"),
    )


def _demo_paragraph(d: dict[str, Any]) -> str:
    m = d["demo"]
    base = d["results"]["diffshade default fit"]["seconds"]
    fast, plain, sep = (
        m["per vertex (default)"],
        m["pixels, plain"],
        m["pixels, separable then plain"],
    )
    n = d["size"]
    return para(
        "The demo's fit (`bench_demo`: the lecture's glut sphere, smooth shading, 500x500, "
        "diffuse, specular and shininess from the demo's start) is solved per vertex: "
        f"{fast['steps']} steps and {fast['seconds'] * 1e3:.1f} ms "
        f"({fast['seconds'] / base:.1f}x the {n}x{n} analytic solve above; error "
        f"{sci(fast['error'])}), against {plain['seconds'] * 1e3:.0f} ms for the same "
        f"{plain['steps']} steps on the pixels and {sep['seconds'] * 1e3:.0f} ms in "
        f"{sep['steps']} steps for the separable solve finished by the plain one."
    )


def _round_steps() -> int:
    """``fit_batch``'s first-round budget, read from the source (no JAX import)."""
    tree = ast.parse((REPO / "diffshade" / "_batch.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "ROUND_STEPS" for t in node.targets
        ):
            return ast.literal_eval(node.value)
    raise ValueError("diffshade/_batch.py has no ROUND_STEPS")


def bench_batch(d: dict[str, Any]) -> str:
    base = d["baseline"]
    items = d["items"]
    p50, p90, _ = d["results"]["1 device"]["steps_p50_p90_max"]
    steps = (
        f"The first round's budget is {_round_steps()} steps (the median fit takes "
        f"{p50:.0f}, the 90th percentile {p90:.0f})."
    )
    design = (
        "Every item is reported by the code that reports a single fit: one program (vmapped "
        "over the items) reduces each optimum to its R factor, residual sums and Moran's "
        "sums; the host then does one batched SVD per pattern of parameters on their "
        f"bounds, and the sentences. {steps}"
    )
    if not base:
        return blocks(
            para(
                f"**Many fits** (`experiments/bench_batch.py`: {items} fits of 64x64 mono "
                "spheres, 5 free parameters, float64; no baseline in this run)."
            ),
            para(design),
            machine(d, "bench_batch"),
        )
    c = base["commit"]
    this, then, speedup = base["medians"]["this"], base["medians"]["baseline"], base["speedup"]

    def row(label: str, key: str) -> list[str]:
        return [label, f"{this[key]:.2f} s", f"{then[key]:.2f} s", faster(speedup[key])]

    rows = [
        row(f"`ds.fit_batch` wall time, {items} items", "batch_wall_seconds"),
        row("its solving", "batch_solve_seconds"),
        [
            "first call's compiling",
            f"{this['compile_seconds']:.1f} s",
            f"{then['compile_seconds']:.1f} s",
            faster(speedup["compile_seconds"]),
        ],
    ]
    pairs = list(zip(base["runs"]["this"], base["runs"]["baseline"], strict=True))
    won = sum(a["batch_wall_seconds"] < b["batch_wall_seconds"] for a, b in pairs)
    who = (
        "This tree was the faster of each pair"
        if won == len(pairs)
        else f"This tree was the faster in {won} of {len(pairs)} pairs"
    )
    each = ", ".join(
        f"{a['batch_wall_seconds']:.2f} against {b['batch_wall_seconds']:.2f} s" for a, b in pairs
    )
    return blocks(
        para(
            f"**Many fits** (`experiments/bench_batch.py --baseline {c}`: {items} fits of 64x64 "
            "mono spheres, 5 free parameters, float64). The comparison that counts is the one "
            f"made in one run: this tree's one-device batch and that of commit {c}, "
            f"alternating, {word(base['pairs'])} times each. Medians:"
        ),
        table(["", "this tree", c, "ratio"], rows),
        para(f"{who} ({each}). {design}"),
        machine(d, "bench_batch"),
    )


def bench_batch_runs(d: dict[str, Any]) -> str:
    r = d["results"]
    items = d["items"]
    one, two, flat = r["1 device"], r["2 devices"], r["1 device, no compaction"]
    wall = one["batch_wall_seconds"]
    loop, loop_solve = one["loop_wall_seconds_per_fit"], one["loop_solve_seconds_per_fit"]
    rounds = one["rounds"]
    rows = [
        [
            f"`ds.fit_batch`, 1 device ({one['batch_solve_seconds']:.2f} s solving, "
            f"{rounds} round{'s' * (rounds != 1)})",
            f"{wall:.2f} s",
            f"{items / wall:.0f}",
            f"{loop * items / wall:.1f}x a loop of `ds.fit` calls",
        ],
        [
            f"`ds.fit_batch`, {two['devices']} host devices",
            f"{two['batch_wall_seconds']:.2f} s",
            f"{items / two['batch_wall_seconds']:.0f}",
            f"{wall / two['batch_wall_seconds']:.2f}x one device",
        ],
        [
            f"`ds.fit_batch`, 1 device, no compaction ({word(flat['rounds'])} "
            f"round{'s' * (flat['rounds'] != 1)})",
            f"{flat['batch_wall_seconds']:.2f} s",
            f"{items / flat['batch_wall_seconds']:.0f}",
            f"compaction gains {flat['batch_wall_seconds'] / wall:.2f}x",
        ],
        ["loop of warm `ds.fit` calls", f"{loop * 1e3:.1f} ms a fit", f"{1 / loop:.0f}", ""],
        [
            "the same loop, counting only its solves",
            f"{loop_solve * 1e3:.2f} ms a fit",
            f"{1 / loop_solve:.0f}",
            f"the batch is {loop_solve * items / wall:.1f}x",
        ],
    ]
    ok = min(x["successful"] for x in (one, two, flat))
    succeed = f"All {items} items succeed" if ok == items else f"{ok} of {items} items succeed"
    worst = max(x["max_relative_error"] for x in (one, two, flat))
    gain = wall / two["batch_wall_seconds"]
    cores = d.get("hardware", {}).get("cpu_count")
    if gain < 1.05:
        second = (
            "The second device adds nothing on this machine: XLA already spreads one "
            "device's vmapped work over "
            + ("both cores." if cores == 2 else f"its {cores} cores." if cores else "its cores.")
        )
    else:
        second = f"The second device gains {gain:.2f}x."
    return blocks(
        table(["", "wall", "fits/s", "ratio"], rows),
        para(
            f"{succeed} (largest relative error {sci(worst)}); the peak memory is "
            f"{one['peak_rss_mb'] / 1024:.1f} GB. {second}"
        ),
        machine(d, "bench_batch"),
    )


def bench_startup(d: dict[str, Any]) -> str:
    med, over = d["median_seconds"], d["over_python_seconds"]
    target = d["target_seconds"]
    holds = "the target allows" if d["target_holds"] else "over the target of"
    text = (
        f"**Start-up** (`experiments/bench_startup.py`: fresh processes, medians of "
        f"{d['repeat']} runs taken in turn): `python -m diffshade --help` takes "
        f"{med['python -m diffshade --help']:.2f} s, "
        f"{d['help_over_python_seconds']:.2f} s over `python -c pass` ({holds} {target} s; "
        f"the console script `diffshade --help` {med['diffshade --help']:.2f} s); "
        f"`import diffshade` {med['import diffshade']:.2f} s "
        f"({over['import diffshade']:.2f} s over `python -c pass`), `import jax` alone "
        f"{med['import jax']:.1f} s."
    )
    base = d.get("baseline")
    if base:
        then = base["median_seconds"]
        text += (
            f" At commit {base['commit']}, before the lazy namespace, `import diffshade` took "
            f"{then['import diffshade']:.1f} s and `--help` "
            f"{then['python -m diffshade --help']:.1f} s."
        )
    return blocks(para(text), machine(d, "bench_startup"))


def _case(c: dict[str, Any]) -> str:
    n = c["size"]
    if c["kind"] == "mesh":
        return f"a {n}x{n} mesh"
    if c["unknowns"]:
        return f"a {n}x{n} float{c['bits']} fit of {c['unknowns']} numbers"
    return f"a {n}x{n} float{c['bits']} render"


def bench_memory(d: dict[str, Any]) -> str:
    low = min(d["cases"], key=lambda c: c["estimate_over_peak"])
    high = max(d["cases"], key=lambda c: c["estimate_over_peak"])
    return blocks(
        para(
            "The estimates (20 numbers per pixel for a render, `40 + 6p` per residual for a "
            "fit of p numbers, twice that per residual of a batch, plus 256 MiB for compiling) "
            "are checked against measured peaks by `experiments/bench_memory.py`: from "
            f"{low['estimate_over_peak']:.2f}x ({_case(low)}, peak "
            f"{low['peak_bytes'] / 2**30:.1f} GiB) to {high['estimate_over_peak']:.1f}x "
            f"({_case(high)}) the measured peak."
        ),
        machine(d, "bench_memory"),
    )


def msaa_parity(d: dict[str, Any]) -> str:
    scenes = d["scenes"]
    positions = [f"({x:g}, {y:g})" for x, y in d["sample_positions"]]
    where = ", ".join(positions[:-1]) + f" and {positions[-1]}"
    ortho = max(
        s["interior_one_triangle_max"]
        for sc in scenes.values()
        if sc["projection"] == "Ortho"
        for s in sc["spp"].values()
    )
    persp = max(
        s["interior_one_triangle_max"]
        for sc in scenes.values()
        if sc["projection"] == "Perspective"
        for s in sc["spp"].values()
    )
    edge = {k: s["edge_rms"] for k, s in scenes["lecture"]["spp"].items()}
    near = max(sc["coverage_at_mesa_positions"]["max_edge_distance"] for sc in scenes.values())
    renderer = f"{d['GL_RENDERER']}, OpenGL {d['GL_VERSION']}"
    return blocks(
        para(
            "**Against Mesa's 4x multisampling** (`test_msaa_4x_against_footprints`): "
            f"llvmpipe covers and depth-tests each of {d['samples']} samples in a rotated "
            f"pattern, at {where} of the pixel, but shades once per pixel at its centre and "
            "then averages. Inside one triangle the two agree to float32 rounding "
            f"({sci(ortho, 1)} under `glOrtho`; {sci(persp, 1)} under perspective, where the "
            "mean of a perspective-correct interpolation over the pixel is not its centre "
            "value). On silhouette pixels of the lecture sphere the RMS difference from "
            f"Mesa's resolved image is {edge['1']:.3f} with point sampling, {edge['4']:.3f} "
            f"with `samples_per_pixel` 4 and {edge['16']:.3f} with 16. Mesa's four positions "
            "are cells of the 4 x 4 grid, so 16 samples read at those cells give Mesa's "
            f"coverage pixel for pixel, apart from samples within {up(near)} pixel of an edge."
        ),
        machine(d, "msaa_parity", renderer),
    )


BLOCKS: dict[str, tuple[str, Callable[[dict[str, Any]], str]]] = {
    "bench_forward": ("bench_forward", bench_forward),
    "bench_fit": ("bench_fit", bench_fit),
    "bench_batch": ("bench_batch", bench_batch),
    "bench_batch_runs": ("bench_batch", bench_batch_runs),
    "bench_startup": ("bench_startup", bench_startup),
    "bench_memory": ("bench_memory", bench_memory),
    "msaa_parity": ("msaa_parity", msaa_parity),
}


def generate(text: str, results: Path = RESULTS) -> str:
    """``text`` (the README) with every generated block rewritten from ``results``.

    Raises ``ValueError`` for a block the README lacks, a marker without its end, or a
    block name that :data:`BLOCKS` does not know."""
    loaded: dict[str, dict[str, Any]] = {}

    def body(m: re.Match[str]) -> str:
        name = m["name"]
        if name not in BLOCKS:
            raise ValueError(f"README block {name!r}: not one of {', '.join(BLOCKS)}")
        source, write = BLOCKS[name]
        if source not in loaded:
            loaded[source] = json.loads((results / f"{source}.json").read_text())
        return f"{m[1]}{write(loaded[source])}\n{m[4]}"

    found = [m["name"] for m in MARKERS.finditer(text)]
    for name in re.findall(r"<!-- begin generated: ([\w-]+) -->", text):
        if name not in found:
            raise ValueError(f"README block {name!r} has no end marker")
    missing = [name for name in BLOCKS if name not in found]
    if missing:
        raise ValueError(f"README lacks the generated blocks {', '.join(missing)}")
    if len(found) != len(set(found)):
        raise ValueError("README has a generated block twice")
    return MARKERS.sub(body, text)


def diff(readme: Path = README, results: Path = RESULTS) -> str:
    """The unified diff from ``readme`` to what :func:`generate` writes; empty if none."""
    old = readme.read_text()
    new = generate(old, results)
    return "".join(
        difflib.unified_diff(
            old.splitlines(keepends=True),
            new.splitlines(keepends=True),
            f"{readme.name}",
            f"{readme.name} (generated from {results.name}/*.json)",
        )
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 with a diff")
    p.add_argument("--readme", type=Path, default=README)
    p.add_argument("--results", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.check:
        d = diff(args.readme, args.results)
        sys.stdout.write(d)
        return 1 if d else 0
    old = args.readme.read_text()
    new = generate(old, args.results)
    if new != old:
        args.readme.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
