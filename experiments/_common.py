"""Small helpers shared by the experiment scripts: what machine and versions a
result came from, timing with warm-up, and CSV/JSON output.

Nothing here imports JAX at import time, so a script can still call
``ds.set_cpu_flags()`` before the first JAX computation.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent


def _cpu_ticks() -> tuple[int, int] | None:
    """Linux's ticks since boot of CPU time stolen by the hypervisor (given to other
    guests while this one wanted to run) and of the time this one wanted to run (busy
    or stolen: all but idle), from ``/proc/stat``; or None."""
    try:
        first = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if first[0] != "cpu" or len(first) < 9:
        return None
    ticks = [int(v) for v in first[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks) - ticks[3] - ticks[4]


_TICKS_AT_IMPORT = _cpu_ticks()  # a script imports this module as it starts


def steal_fraction() -> float | None:
    """The share of the CPU time this machine wanted since this module was imported that
    the hypervisor gave to other guests (a shared virtual machine's figures are slow and
    noisy where it is large), or None where Linux does not say."""
    now = _cpu_ticks()
    if now is None or _TICKS_AT_IMPORT is None or now[1] <= _TICKS_AT_IMPORT[1]:
        return None
    return (now[0] - _TICKS_AT_IMPORT[0]) / (now[1] - _TICKS_AT_IMPORT[1])


def hardware() -> dict[str, Any]:
    """CPU model, logical core count, machine and OS, and the share of CPU time stolen
    by the hypervisor while the script ran (:func:`steal_fraction`)."""
    model = platform.processor() or "unknown"
    flags: list[str] = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("unknown", "", platform.machine()):
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = value.split()
    except OSError:
        pass
    simd = [f for f in ("avx", "avx2", "fma", "avx512f") if f in flags]
    return {
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "simd": simd,
        "machine": platform.machine(),
        "system": platform.platform(),
        "cpu_steal": steal_fraction(),
    }


def _git_commit() -> str | None:
    try:
        r = subprocess.run(
            ["git", "-C", str(REPO), "describe", "--always", "--dirty"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None


class Baseline:
    """A checkout of another commit (``git worktree``, detached) for a benchmark to run
    in the same session, removed on exit: ``with Baseline("175175d") as root: ...``."""

    def __init__(self, commit: str) -> None:
        self.commit = commit
        self.root: Path | None = None

    def __enter__(self) -> Path:
        import tempfile  # noqa: PLC0415

        self.root = Path(tempfile.mkdtemp(prefix="diffshade-baseline-")) / "tree"
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(self.root), self.commit],
            check=True,
            capture_output=True,
        )
        return self.root

    def __exit__(self, *exc: Any) -> None:
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "remove", "--force", str(self.root)],
            check=False,
            capture_output=True,
        )


def versions(**extra: Any) -> dict[str, Any]:
    """Python, NumPy, JAX, jaxlib and diffshade versions, the git commit and XLA_FLAGS;
    ``extra`` (e.g. GL_RENDERER) is added as given."""
    import jax  # noqa: PLC0415
    import jaxlib  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    return {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "jax_backend": jax.default_backend(),
        "diffshade": ds.__version__,
        "git": _git_commit(),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        **extra,
    }


def samples(
    f: Callable[[], Any], *, min_repeat: int = 5, max_repeat: int = 50, budget_s: float = 0.5
) -> list[float]:
    """Seconds per call of ``f`` (which must block until its result is ready): at least
    ``min_repeat`` calls, then more until ``budget_s`` has passed or ``max_repeat``."""
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_repeat or (
        len(times) < max_repeat and time.perf_counter() - start < budget_s
    ):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return times


def median_time(f: Callable[[], Any], repeat: int) -> float:
    """Median seconds per call of ``f`` (which must block until its result is ready) over
    ``repeat`` calls, after one warm-up call (for a jitted function: its compilation)."""
    f()
    return statistics.median(samples(f, min_repeat=repeat, max_repeat=repeat))


def first_call_arguments(module: Any, name: str, run: Callable[[], Any], **replaced: Any):
    """The arguments of the first call of ``module.name`` while ``run()`` runs (the
    function itself still runs), with ``module``'s other attributes in ``replaced`` set
    for the while; all put back afterwards. For a fit's program: its problem as
    ``ds.fit`` builds it."""
    seen = []
    real = getattr(module, name)

    def spy(*args: Any) -> Any:
        seen.append(args)
        return real(*args)

    saved = {k: getattr(module, k) for k in replaced}
    setattr(module, name, spy)
    for k, v in replaced.items():
        setattr(module, k, v)
    try:
        run()
    finally:
        setattr(module, name, real)
        for k, v in saved.items():
            setattr(module, k, v)
    return seen[0]


def _clean(x: Any) -> Any:
    """JSON-safe: NumPy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if hasattr(x, "item") and callable(x.item) and getattr(x, "ndim", 1) == 0:
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(data), indent=2) + "\n")


def write_csv(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Rows of dicts as CSV with the given column order (floats to 6 significant digits)."""
    path.parent.mkdir(parents=True, exist_ok=True)

    def fmt(v: Any) -> Any:
        v = _clean(v)
        return f"{v:.6g}" if isinstance(v, float) else v

    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), lineterminator="\n")
        w.writeheader()
        for row in rows:
            w.writerow({c: fmt(row.get(c)) for c in columns})


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))
