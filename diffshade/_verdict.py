"""Does the model explain the images? The verdict on a fit, from its residuals.

Two tests at level :data:`ALPHA` (1%):

- **Chi-squared**, where the noise sigma is given: ``chi2 = RSS / (sigma^2 + q^2)`` on
  ``n - rank`` degrees of freedom (q: the targets' quantization, a floor under the
  noise), with its upper tail probability. Wilson and Hilferty's cube-root normal
  approximation gives the tail; for the tens of thousands of degrees of freedom of an
  image it is exact to many digits.
- **Residual correlation**, needing no noise level: Moran's I of the residuals over
  the pairs of horizontally and vertically neighbouring pixels used (per channel and
  view, pooled). Independent noise gives I near ``-1/(n-1)``; a model that cannot
  follow the image leaves smooth, structured residuals and a large positive I. Its
  one-sided p-value is from I's null distribution under normality (Cliff and Ord's
  moments), as a normal deviate.

Residuals at or below the targets' floor (their rounding: 8-bit steps, float
precision) are never a misfit: rounding a smooth image is itself smooth, and says
nothing about the model. The fit is called a misfit when the residuals exceed that
floor (a chi-squared test against it) and either test rejects.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import materialized

ALPHA = 0.01


def chi2_sf(x: float, k: float) -> float:
    """P(X > x) for X ~ chi-squared with ``k`` degrees of freedom (Wilson-Hilferty)."""
    if k <= 0 or not math.isfinite(x):
        return 0.0 if x > 0 else 1.0
    if x <= 0:
        return 1.0
    c = 2.0 / (9.0 * k)
    z = ((x / k) ** (1.0 / 3.0) - (1.0 - c)) / math.sqrt(c)
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def neighbours(pixels: Any, height: int, width: int) -> np.ndarray:
    """For samples at the flat pixel indices ``pixels`` of a ``height x width`` image:
    the sample at the pixel to the right, below, to the left and above each one,
    ``(4, n)``, -1 where that pixel has no sample (NumPy: a fit computes it once per
    view, with the view, not in its compiled programs)."""
    pixels = np.asarray(pixels)
    index = np.full(height * width, -1, np.int32)
    index[pixels] = np.arange(pixels.shape[0], dtype=np.int32)
    y, x = pixels // width, pixels % width
    out = []
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        yy, xx = y + dy, x + dx
        inside = (yy >= 0) & (yy < height) & (xx >= 0) & (xx < width)
        j = index[np.clip(yy, 0, height - 1) * width + np.clip(xx, 0, width - 1)]
        out.append(np.where(inside, j, -1))
    return np.stack(out)


def moran_sums(z: Any, used: Any, nb: Any, flag: Any = None) -> jax.Array:
    """Moran's sums of one view's residuals: ``(n, ss, num, m, deg2)``, the samples used,
    their sum of squares, the sum of products over neighbouring pairs (right and down,
    each pair once), the number of such pairs, and the sum of the squared neighbour
    counts. ``z``: the residuals ``(n, C)`` minus their mean (any value, NaN too, where
    not used); ``used``: which count,
    ``(n, C)``; ``nb``: :func:`neighbours` (pairs are within a channel). Traceable and
    vmappable; gathers only (no scatter per item). ``flag``: as for
    ``_xla.materialized``, which then computes the masked residuals and the mask (as
    numbers of the residuals' type, so that counts are sums of them, exact below 2^24
    in float32) into memory once, for the six gathers to read (in ``ds.fit``'s
    summary at 128x128, about 0.2 of its 0.5 ms of Moran sums); not under ``vmap``."""
    z = jnp.asarray(z)
    used = jnp.asarray(used, bool)
    u = used.astype(z.dtype)
    z = jnp.where(used, z, 0)
    if flag is not None:
        z, u = materialized((z, u), flag)
    at = jnp.maximum(nb, 0)  # (4, n): right, down, left, up (clipped where outside)
    # The neighbour's mask, 0 where it is outside.
    near = [jnp.where((nb[k] >= 0)[:, None], u[at[k]], 0) for k in range(4)]
    right, down = u * near[0], u * near[1]  # each pair once: right and down only
    num = jnp.sum(right * z * z[at[0]]) + jnp.sum(down * z * z[at[1]])
    deg = near[0] + near[1] + near[2] + near[3]
    return jnp.stack(
        [jnp.sum(u), jnp.sum(z * z), num, jnp.sum(right) + jnp.sum(down), jnp.sum(u * deg * deg)]
    )


def moran_from_sums(sums: Sequence[float]) -> tuple[float | None, float | None]:
    """Moran's I and its one-sided (positive correlation) p-value from
    :func:`moran_sums` (added over views)."""
    n, ss, num, m, deg2 = (float(x) for x in sums)
    if n < 3 or m == 0 or not ss > 0:
        return None, None
    s0 = 2.0 * m
    s1 = 4.0 * m
    s2 = 4.0 * deg2
    value = (n / s0) * (2.0 * num) / ss
    mean_i = -1.0 / (n - 1)
    var = (n * n * s1 - n * s2 + 3 * s0 * s0) / ((n * n - 1) * s0 * s0) - mean_i**2
    if var <= 0:
        return value, None
    z = (value - mean_i) / math.sqrt(var)
    return value, 0.5 * math.erfc(z / math.sqrt(2.0))


def moran(residuals: Sequence[np.ndarray]) -> tuple[float | None, float | None]:
    """Moran's I over neighbouring pixels, and its one-sided (positive correlation)
    p-value. ``residuals``: images ``(H, W, C)``, NaN where a sample is not used."""
    images = [np.asarray(e, dtype=np.float64) for e in residuals]
    n = sum(int(np.sum(np.isfinite(e))) for e in images)
    if n < 3:
        return None, None
    mean = sum(float(np.sum(e[np.isfinite(e)])) for e in images) / n
    sums = 0.0
    for e in images:
        h, w, c = e.shape
        used = np.isfinite(e).reshape(-1, c)
        z = e.reshape(-1, c) - mean
        sums = sums + np.asarray(moran_sums(z, used, neighbours(np.arange(h * w), h, w)))
    return moran_from_sums(sums)


def verdict(
    rss: float,
    n: int,
    dof: int,
    noise: float | None,
    floor: float,
    correlation: tuple[float | None, float | None],
) -> tuple[bool | None, dict]:
    """``misfit`` (None where no sample is used) and the ``fit_quality`` figures:
    ``chi2_per_dof`` and ``chi2_p`` (None without a given noise), ``residual_correlation``
    and ``correlation_p`` (None where no neighbours are used). ``correlation``: Moran's
    I and its p-value (:func:`moran_from_sums`)."""
    quality: dict = {
        "chi2_per_dof": None,
        "chi2_p": None,
        "residual_correlation": None,
        "correlation_p": None,
        "alpha": ALPHA,
    }
    if n == 0:
        return None, quality
    dof = max(dof, 1)
    if noise is not None:
        chi2 = rss / (noise**2 + floor**2)
        quality["chi2_per_dof"] = chi2 / dof
        quality["chi2_p"] = chi2_sf(chi2, dof)
    quality["residual_correlation"], quality["correlation_p"] = correlation
    above_floor = floor <= 0 or chi2_sf(rss / floor**2, dof) < ALPHA
    rejected = (quality["chi2_p"] is not None and quality["chi2_p"] < ALPHA) or (
        quality["correlation_p"] is not None and quality["correlation_p"] < ALPHA
    )
    return bool(above_floor and rejected), quality


def sentence(quality: dict, noise_given: bool) -> str:
    """The report's sentence for a misfit, with the figures."""
    parts = []
    if quality["residual_correlation"] is not None:
        parts.append(
            f"neighbouring residuals correlate (Moran's I {quality['residual_correlation']:.3g}, "
            f"p = {quality['correlation_p']:.2g})"
        )
    if noise_given and quality["chi2_per_dof"] is not None:
        parts.append(
            f"chi-squared per degree of freedom {quality['chi2_per_dof']:.3g} "
            f"(p = {quality['chi2_p']:.2g}) for the noise given"
        )
    return (
        "the model does not explain these images: "
        + " and ".join(parts)
        + f", at the {ALPHA:g} level; the standard errors assume that it does and are "
        "not trustworthy"
    )
