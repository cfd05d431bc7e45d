"""A memory limit, checked before a render or a fit spends the memory.

The limit is :func:`set_max_memory`'s (``--max-memory`` on the command line), by
default half of the available memory: the smaller of the cgroup's limit (less what the
cgroup already uses) and the kernel's ``MemAvailable``. The estimates are linear in
the work's size, with coefficients measured on these machines
(``experiments/bench_memory.py`` checks them against measured peaks): a render 20
numbers per pixel (the peak measured at 4096x4096 is about 15), a fit ``40 + 6 p``
numbers per residual (p unknowns), a batch twice that per residual of every item solved
at once, each plus a fixed allowance for compiling.
"""

from __future__ import annotations

import math
import os
import re
import time
from pathlib import Path

_LIMIT: int | None = None
_V1 = "/sys/fs/cgroup/memory"
COMPILE_ALLOWANCE = 256 << 20  # compiling a program of these sizes
RENDER_NUMBERS_PER_PIXEL = 20
_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


class MemoryLimitError(ValueError):
    """Work whose estimated memory exceeds the limit (refused before it starts)."""


def parse_size(text: str | int) -> int:
    """Bytes from ``"4G"``, ``"512M"``, ``"1.5G"``, ``"300K"`` or a plain number of bytes
    (units are powers of 1024; a trailing ``B`` or ``iB`` is allowed)."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(i?B)?\s*", str(text), re.IGNORECASE)
        if not m:
            raise ValueError(f"max_memory: expected a size such as 4G or 512M, got {text!r}")
        value = float(m.group(1)) * _UNITS[m.group(2).upper()]
    if not math.isfinite(value) or value < 1 << 20:
        raise ValueError(f"max_memory: expected at least 1M, got {text!r}")
    return int(value)


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


_READ: tuple[float, int] | None = None  # (when, bytes): reused for a second
_REREAD_SECONDS = 1.0


def available() -> int:
    """The memory this process can still use: the smaller of ``MemAvailable`` and the
    cgroup's remaining allowance (cgroup v2 or v1), in bytes. Read at most once a second
    (reading costs about 0.2 ms, a small render about 1 ms)."""
    global _READ
    now = time.monotonic()
    if _READ is not None and now - _READ[0] < _REREAD_SECONDS:
        return _READ[1]
    _READ = (now, _available())
    return _READ[1]


def _available() -> int:
    candidates = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                candidates.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    for limit, used in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        cap = _read_int(limit)
        if cap is not None and cap < 1 << 60:
            candidates.append(max(cap - (_read_int(used) or 0), 0))
    if not candidates:
        pages = os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else 0
        candidates.append(pages * os.sysconf("SC_PAGE_SIZE") if pages > 0 else 8 << 30)
    return min(candidates)


def set_max_memory(size: str | int | None) -> None:
    """Set the memory limit for renders and fits (``"4G"``, bytes, or None for the
    default: half of :func:`available`, read when checked)."""
    global _LIMIT
    _LIMIT = None if size is None else parse_size(size)


def max_memory() -> int:
    """The memory limit in bytes (see :func:`set_max_memory`)."""
    return _LIMIT if _LIMIT is not None else available() // 2


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def check(what: str, need: int) -> None:
    """Raise :class:`MemoryLimitError` if ``need`` bytes exceed the limit."""
    limit = max_memory()
    if need > limit:
        how = "set with max_memory" if _LIMIT is not None else "half of the available memory"
        raise MemoryLimitError(
            f"{what}: needs about {human(need)}, more than the memory limit of {human(limit)} "
            f"({how}; --max-memory on the command line, ds.set_max_memory in Python)"
        )


def render_bytes(height: int, width: int, itemsize: int, samples_per_pixel: int = 1) -> int:
    per = RENDER_NUMBERS_PER_PIXEL * samples_per_pixel
    return COMPILE_ALLOWANCE + per * itemsize * height * width


def fit_bytes(residuals: int, unknowns: int, itemsize: int, items: int = 1) -> int:
    per = (40 + 6 * unknowns) * (1 if items == 1 else 2)
    return COMPILE_ALLOWANCE + per * itemsize * residuals * items
