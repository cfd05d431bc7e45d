"""XLA flags and compiler options that make diffshade's kernels fast on CPU.

Measured on the project's 2-core machines (AMD EPYC, AVX2;
``experiments/bench_forward.py`` prints the comparison): XLA's YNNPACK reduction
fusions made the reverse-mode gradient of an image loss 2.8x slower than XLA's own
reduction loops. The flag changes code generation only, not results beyond rounding.
XLA reads its flags once, when its CPU backend starts, so they must be set before the
first JAX computation of the process.

The fit's programs (:func:`jit`, for ``_export.exportable`` and ``_export.compiled``)
are compiled with :data:`FIT_OPTIONS`, per program: XLA's CPU fusion emitters turned
off, its older elemental emitters taking their place. The lean solve at 128x128 (about
100 fusions, most of them small) then compiles in about 0.6x the time and runs in
0.8-0.95x (``experiments/bench_fit.py`` compares the two in one process), and the sphere's
ray cast compiles in about half the time. The forward model's other programs keep
XLA's defaults (the smooth-shaded mesh's shading ran 1.4x slower with the option set
process-wide), and so do ``fit_batch``'s vmapped solves (0.9x the throughput with it).
"""

from __future__ import annotations

import os
import sys
import threading
import warnings
from typing import Any

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=-reduce",)

# The first jaxlib whose XLA knows each flag. An XLA that does not know a flag in
# XLA_FLAGS aborts the process when its backend starts: jaxlib 0.6.2 and 0.8.0 do so on
# the YNNPACK flag, 0.8.1 to 0.10.2 accept it (each release's wheel tried).
FLAG_SINCE = {"--xla_cpu_experimental_ynn_fusion_type": (0, 8, 1)}


def known_flags(jaxlib: tuple[int, ...]) -> list[str]:
    """The flags of :data:`CPU_FLAGS` that a jaxlib of release ``jaxlib`` knows (none
    for an unknown release)."""
    return [f for f in CPU_FLAGS if jaxlib and jaxlib >= FLAG_SINCE.get(f.split("=")[0], ())]


def set_cpu_flags(warn: bool = True) -> bool:
    """Add :data:`CPU_FLAGS` to ``XLA_FLAGS`` (leaving any flag the user set alone), those
    that the installed jaxlib knows (:data:`FLAG_SINCE`; XLA aborts the process on one
    it does not).

    Call it before the first JAX computation; returns False, with a warning (unless
    ``warn`` is False), if JAX's backends are already running (the flags would have no
    effect).
    """
    from jax._src import xla_bridge  # noqa: PLC0415
    from jax._src.lib import version as jaxlib  # the installed jaxlib's, as numbers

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
    extra = [f for f in known_flags(jaxlib) if f.split("=")[0] not in names]
    os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    return True


# Compiler options of the fit's programs (see the module's docstring); an XLA that does
# not know one rejects the compilation, and :func:`jit` then compiles without them.
FIT_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_options_known = [True]


def jit(fn: Any) -> Any:
    """``jax.jit(fn)`` compiled with :data:`FIT_OPTIONS`, or without them where this
    XLA has no such option (found at the first compilation, then for the process)."""
    import jax  # noqa: PLC0415

    with_options = jax.jit(fn, compiler_options=FIT_OPTIONS)
    plain = jax.jit(fn)

    def call(*args: Any) -> Any:
        if _options_known[0]:
            try:
                return with_options(*args)
            except jax.errors.JaxRuntimeError as e:
                if "No such compile option" not in str(e):
                    raise
                _options_known[0] = False
        return plain(*args)

    return call


def materialized(tree: Any, flag: Any) -> Any:
    """``tree`` computed once into memory, for its consumers to read.

    XLA's CPU fusion copies a producer that it counts as cheap into each of its
    consumers: the residuals and their tangents (the whole lighting equation per
    sample) are then computed again in every finiteness check, mask, product and
    neighbour gather that reads them. A conditional's operands are computed into
    buffers, so passing ``tree`` through one stops that. ``flag`` is a traced boolean,
    true wherever ``tree`` is used as it is: XLA removes a conditional on a constant,
    and one whose branches are the same, so the other branch (taken where ``flag`` is
    false) gives ``tree`` with NaN in place of its values.
    """
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    return jax.lax.cond(
        flag, lambda t: t, lambda t: jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), t), tree
    )


# SciPy's LAPACK wrappers: JAX imports them when it first lowers a LAPACK call in a
# process (the summary's QR in a fit), which took 0.11-0.18 s of a first ``ds.fit`` here.
LAPACK_MODULE = "scipy.linalg.cython_lapack"
_lapack_import: list[threading.Thread] = []


def import_lapack_early() -> None:
    """Start importing :data:`LAPACK_MODULE` on a thread of its own, once per process,
    where it is not imported yet: a first fit calls this as it starts, and the import
    runs while the fit computes its fragments and traces its solve (a first fit at
    128x128 in a median of 2.21 s against 2.36 s, 8 fresh processes each, alternating).
    Python's import lock makes JAX wait for it where it needs the module first; a
    failure is JAX's to report then."""
    if _lapack_import or LAPACK_MODULE in sys.modules:
        return

    def load() -> None:
        try:
            __import__(LAPACK_MODULE)
        except Exception:  # noqa: BLE001, S110 (JAX's own import raises it where it matters)
            pass

    thread = threading.Thread(target=load, name="diffshade-lapack-import", daemon=True)
    _lapack_import.append(thread)
    thread.start()
