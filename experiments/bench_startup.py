"""How long does diffshade take to start?

Question: the wall time of a fresh process for ``python -c pass``, ``import diffshade``,
``diffshade --help`` (as ``python -m diffshade --help`` and as the installed console
script) and ``import jax``, each the median of ``--repeat`` runs taken in turn (so that
the shared machine's load falls on all of them alike), and each one's difference from
``python -c pass``. The target: ``diffshade --help`` at most 0.3 s more than
``python -c pass``. With ``--baseline COMMIT`` that commit's ``import diffshade`` and
``--help`` (a temporary ``git worktree``) are measured in the same rounds.

Answer (2-core AMD EPYC, AVX2, Python 3.11.7, JAX 0.10.2, medians of 5, a shared
machine at load average 7 to 9; experiments/results/bench_startup.json): ``python -c
pass`` 0.06 s, ``import diffshade`` 0.07 s, ``diffshade --help`` 0.12 s (0.06 s over
``python -c pass``; the target allows 0.3 s), ``import jax`` 2.9 s. At the commit before
the lazy namespace (7779d10) ``import diffshade`` took 4.3 s and ``--help`` 4.2 s: both
loaded JAX and every module.

Run: ``python experiments/bench_startup.py [--repeat 5] [--baseline COMMIT]
[--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402

TARGET_S = 0.3  # --help over python -c pass, at most
PY = sys.executable


def commands(tree: Path) -> dict[str, list[str]]:
    """What is timed, by name, for the checkout at ``tree``."""
    out = {
        "python -c pass": [PY, "-c", "pass"],
        "import diffshade": [PY, "-c", "import diffshade"],
        "python -m diffshade --help": [PY, "-m", "diffshade", "--help"],
        "import jax": [PY, "-c", "import jax"],
    }
    script = shutil.which("diffshade")
    if script is not None:
        out["diffshade --help"] = [script, "--help"]
    return out


def seconds(cmd: list[str], tree: Path) -> float:
    """The wall time of one fresh process running ``cmd`` on the checkout at ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr}")
    return elapsed


def measure(trees: dict[str, Path], repeat: int) -> dict[str, dict[str, list[float]]]:
    """Per checkout and command, ``repeat`` wall times, taken round by round after one
    round of warm-up (file caches)."""
    plan = [
        (label, name, cmd, tree)
        for label, tree in trees.items()
        for name, cmd in commands(tree).items()
        if label == "this" or name in ("import diffshade", "python -m diffshade --help")
    ]
    times: dict[str, dict[str, list[float]]] = {label: {} for label in trees}
    for k in range(repeat + 1):
        for label, name, cmd, tree in plan:
            t = seconds(cmd, tree)
            if k:
                times[label].setdefault(name, []).append(t)
    return times


def write_json_atomic(path: Path, data: dict) -> None:
    """``data`` as JSON at ``path``, written to a temporary file beside it and renamed over
    it: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(_common._clean(data), indent=2) + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=5, help="runs per command (the median)")
    p.add_argument("--baseline", default=None, help="a commit to compare with in this run")
    p.add_argument(
        "--out",
        type=Path,
        default=_common.REPO / "experiments" / "results" / "bench_startup.json",
    )
    args = p.parse_args()
    if args.repeat < 1:
        p.error("--repeat must be >= 1")

    load = [os.getloadavg()[0]]  # the shared machine's load, before and after
    if args.baseline:
        with _common.Baseline(args.baseline) as tree:
            times = measure({"this": _common.REPO, "baseline": tree}, args.repeat)
    else:
        times = measure({"this": _common.REPO}, args.repeat)
    load.append(os.getloadavg()[0])
    medians = {
        label: {name: statistics.median(ts) for name, ts in by.items()}
        for label, by in times.items()
    }
    bare = medians["this"]["python -c pass"]
    print(
        f"  fresh processes, medians of {args.repeat} (seconds; over = minus python -c pass; "
        f"load average {load[0]:.1f} before, {load[1]:.1f} after):"
    )
    print(f"    {'':28s} {'this':>8s} {'over':>8s}" + ("  baseline     over" * bool(args.baseline)))
    for name, t in medians["this"].items():
        line = f"    {name:28s} {t:8.3f} {t - bare:+8.3f}"
        if name in medians.get("baseline", {}):
            b = medians["baseline"][name]
            line += f"  {b:8.3f} {b - bare:+8.3f}"
        print(line)
    helps = [t for n, t in medians["this"].items() if n.endswith("--help")]
    margin = max(helps) - bare
    holds = margin <= TARGET_S
    print(
        f"  --help over python -c pass: {margin:.3f} s (target <= {TARGET_S} s: "
        f"{'holds' if holds else 'FAILS'})"
    )
    meta = {"hardware": _common.hardware(), "versions": _common.versions()}
    write_json_atomic(
        args.out,
        {
            **meta,
            "repeat": args.repeat,
            "load_average_before_after": load,
            "commands": {n: " ".join(c) for n, c in commands(_common.REPO).items()},
            "seconds": times["this"],
            "median_seconds": medians["this"],
            "over_python_seconds": {n: t - bare for n, t in medians["this"].items()},
            "help_over_python_seconds": margin,
            "target_seconds": TARGET_S,
            "target_holds": holds,
            "baseline": None
            if not args.baseline
            else {
                "commit": args.baseline,
                "seconds": times["baseline"],
                "median_seconds": medians["baseline"],
            },
        },
    )
    print(f"  wrote {args.out}")


if __name__ == "__main__":
    main()
