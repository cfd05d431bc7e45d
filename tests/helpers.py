"""Shared test helpers: tolerances, finite differences, parameter lists, the command."""

from __future__ import annotations

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds

RTOL = 1e-9
ATOL = 1e-12


def tree_allclose(a, b, rtol=RTOL, atol=ATOL) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    if len(la) != len(lb):
        return False
    return all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
        for x, y in zip(la, lb, strict=True)
    )


def central_difference(f, x: jax.Array, h: float = 1e-6) -> jax.Array:
    """Jacobian of ``f`` (vector to vector) at ``x`` by central differences, vmapped."""
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    plus = jax.vmap(lambda e: f(x + h * e))(eye)
    minus = jax.vmap(lambda e: f(x - h * e))(eye)
    return ((plus - minus) / (2 * h)).T


def point(x, y, z) -> ds.Vec3:
    return ds.Vec3(*(jnp.asarray(v, jnp.float64) for v in (x, y, z)))


def unit(*v) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def rgb(scene_or_color) -> np.ndarray:
    return np.asarray(scene_or_color, dtype=float)[..., :3]


# Shared parametrize lists: one light of each kind, and the switches.
LIGHT_KINDS = {
    "directional": dict(position=(0.3, 0.5, 1.0, 0.0)),
    "positional": dict(
        position=(1.0, 2.0, 3.0, 1.0), linear_attenuation=0.2, quadratic_attenuation=0.05
    ),
    "spot": dict(
        position=(0.0, 0.0, 4.0, 1.0),
        spot_direction=(0.0, 0.1, -1.0),
        spot_cutoff=40.0,
        spot_exponent=3.0,
        constant_attenuation=0.5,
    ),
}
SPECULAR_MODELS = ("blinn", "phong")


def replace(tree, where, value):
    return eqx.tree_at(where, tree, value)


def run_cli(*args: str, cwd, env=None, timeout: int = 600) -> subprocess.CompletedProcess:
    """``python -m diffshade ARGS`` in ``cwd``, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "diffshade", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def synth_dataset(root, n: int, size: int, seed: int = 0, preset: str = "general"):
    """A ``data_synth`` dataset of ``n`` samples of ``preset`` at ``root``, made in-process
    (``general``: each sample's structure drawn from a short list, so a few samples are
    fitted as a few batches; ``lecture``: one structure, one batch)."""
    from data_synth.__main__ import main  # noqa: PLC0415

    args = ["--n", str(n), "--seed", str(seed), "--out", str(root), "--size", str(size)]
    args += ["--preset", preset]
    assert main([*args, "--quiet"]) == 0
    return root
