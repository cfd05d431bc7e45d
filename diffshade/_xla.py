"""XLA flags that make diffshade's kernels fast on CPU.

Measured on the project's 2-core machines (AMD EPYC, AVX2;
``experiments/bench_forward.py`` prints the comparison): XLA's YNNPACK reduction
fusions made the reverse-mode gradient of an image loss 2.8x slower than XLA's own
reduction loops. The flag changes code generation only, not results beyond rounding.
XLA reads its flags once, when its CPU backend starts, so they must be set before the
first JAX computation of the process.
"""

from __future__ import annotations

import os
import warnings

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=-reduce",)


def set_cpu_flags(warn: bool = True) -> bool:
    """Add :data:`CPU_FLAGS` to ``XLA_FLAGS`` (leaving any flag the user set alone).

    Call it before the first JAX computation; returns False, with a warning (unless
    ``warn`` is False), if JAX's backends are already running (the flags would have no
    effect).
    """
    from jax._src import xla_bridge  # noqa: PLC0415

    if xla_bridge.backends_are_initialized():
        if not warn:
            return False
        warnings.warn(
            "diffshade.set_cpu_flags: JAX has already started, so XLA_FLAGS cannot change now; "
            "call it before the first computation",
            stacklevel=2,
        )
        return False
    current = os.environ.get("XLA_FLAGS", "")
    names = {f.split("=")[0] for f in current.split()}
    extra = [f for f in CPU_FLAGS if f.split("=")[0] not in names]
    os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    return True
