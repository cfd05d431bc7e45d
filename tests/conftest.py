"""Test configuration: float64 everywhere, diffshade's CPU flags, strict dtype promotion off.

Set before JAX starts its backend (nothing has computed yet when pytest imports this).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

import diffshade as ds  # noqa: E402

ds.set_cpu_flags()
jax.config.update("jax_enable_x64", True)
