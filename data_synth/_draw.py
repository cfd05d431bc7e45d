"""Random primitives for scene parameters: ranges, colors, directions, rounding.

Every value a preset draws goes through :func:`nice` (four significant digits), so
scene files stay readable; the scene is then stored in float32, the precision it is
rendered in, and the ground truth is read back from that scene.
"""

from __future__ import annotations

import math

import numpy as np

Color = tuple[float, float, float]


def nice(x: float, digits: int = 4) -> float:
    """``x`` rounded to ``digits`` significant digits (0 stays 0)."""
    return float(f"{float(x):.{digits}g}")


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A uniform draw from ``[lo, hi)``, rounded by :func:`nice`."""
    return nice(rng.uniform(lo, hi))


def log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A log-uniform draw from ``[lo, hi)`` (both > 0), rounded by :func:`nice`."""
    return nice(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def rgb(rng: np.random.Generator, lo: float, hi: float) -> Color:
    """Three independent uniform channels."""
    r, g, b = (uniform(rng, lo, hi) for _ in range(3))
    return (r, g, b)


def gray(v: float) -> Color:
    """A gray color of value ``v``."""
    v = nice(v)
    return (v, v, v)


def cap_direction(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """A unit vector uniform over the cap within ``max_angle`` degrees of +z."""
    cos_max = math.cos(math.radians(max_angle))
    z = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    s = math.sqrt(max(0.0, 1.0 - z * z))
    return np.array([s * math.cos(phi), s * math.sin(phi), z])


def ball_point(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A point uniform in the ball of ``radius`` around the origin."""
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    return v * radius * rng.uniform() ** (1.0 / 3.0)


def point(p: np.ndarray) -> tuple[float, float, float]:
    """A 3-vector as rounded floats."""
    x, y, z = (nice(c) for c in p)
    return (x, y, z)


def unit(v: np.ndarray) -> tuple[float, float, float]:
    """``v`` normalized, as rounded floats."""
    v = np.asarray(v, dtype=float)
    return point(v / np.linalg.norm(v))
