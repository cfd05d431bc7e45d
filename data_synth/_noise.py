"""Image noise: ``none``, ``gaussian:SIGMA`` or ``poisson:PEAK``, seeded.

Noise is applied to the whole image, background included, after the render (which
clamps to [0, 1]) and before any 8-bit quantization:

- ``gaussian:SIGMA`` adds independent normal noise of standard deviation ``SIGMA`` to
  every channel of every pixel (``skimage.util.random_noise`` with ``var=SIGMA**2``
  and ``clip=False``: values may leave [0, 1], and the black background gets noise
  around 0 too).
- ``poisson:PEAK`` counts photons: a value ``v`` becomes ``Poisson(PEAK * v) / PEAK``,
  so 1 is ``PEAK`` photons and the black background stays exactly 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from skimage.util import random_noise

KINDS = ("none", "gaussian", "poisson")
USAGE = "none, gaussian:SIGMA (standard deviation > 0) or poisson:PEAK (photons at 1, > 0)"


class Noise(NamedTuple):
    """A parsed noise setting: ``kind`` and its ``amount`` (SIGMA or PEAK; None for none)."""

    kind: str
    amount: float | None = None

    @property
    def spec(self) -> str:
        """The canonical spelling, as stored in the manifest."""
        return "none" if self.kind == "none" else f"{self.kind}:{self.amount!r}"


def parse_noise(spec: str | Noise | None) -> Noise:
    """Parse ``"none"``, ``"gaussian:SIGMA"`` or ``"poisson:PEAK"`` (None means none)."""
    if isinstance(spec, Noise):
        spec = spec.spec
    if spec is None:
        return Noise("none")
    if not isinstance(spec, str):
        raise ValueError(f"noise: expected {USAGE}; got {spec!r}")
    kind, sep, amount = spec.strip().partition(":")
    kind = kind.strip().lower()
    if kind == "none" and not sep:
        return Noise("none")
    if kind not in KINDS[1:] or not sep:
        raise ValueError(f"noise: expected {USAGE}; got {spec!r}")
    try:
        value = float(amount)
    except ValueError:
        raise ValueError(f"noise: {kind}'s amount must be a number; got {spec!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"noise: {kind}'s amount must be finite and > 0; got {spec!r}")
    return Noise(kind, value)


def add_noise(image: np.ndarray, noise: Noise, rng: np.random.Generator) -> np.ndarray:
    """``image`` with ``noise`` drawn from ``rng``, as float32."""
    image = np.asarray(image, dtype=np.float32)
    if noise.kind == "none":
        return image
    if noise.kind == "gaussian":
        out = random_noise(image, mode="gaussian", var=noise.amount**2, clip=False, rng=rng)
    elif noise.kind == "poisson":
        peak = noise.amount
        photons = rng.poisson(peak * np.clip(image.astype(np.float64), 0.0, None))
        out = photons / peak
    else:
        raise ValueError(f"noise.kind must be one of {', '.join(KINDS)}, got {noise.kind!r}")
    return np.asarray(out, dtype=np.float32)
