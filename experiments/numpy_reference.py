"""A straightforward NumPy renderer of the analytic sphere: the baseline for benchmarks.

What a user would write by hand from the lecture's formulas: vectors in
``(H, W, 3)`` arrays, the lighting equation term by term, orthographic camera,
identity modelview, directional and positional lights with attenuation, Blinn
specular, clamp. It shares no code with diffshade, so it also checks it.
"""

from __future__ import annotations

import numpy as np


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1)


def render(
    width: int,
    height: int,
    ortho: tuple[float, float, float, float],
    radius: float,
    material: dict,
    lights: list[dict],
    global_ambient: np.ndarray,
    clamp: bool = True,
) -> np.ndarray:
    """An ``(height, width, 3)`` image of a sphere at the origin under ``glOrtho``."""
    left, right, bottom, top = ortho
    x = left + (right - left) * (np.arange(width) + 0.5) / width
    y = top - (top - bottom) * (np.arange(height) + 0.5) / height
    X, Y = np.meshgrid(x, y)
    r2 = X**2 + Y**2
    covered = r2 <= radius**2
    Z = np.sqrt(np.where(covered, radius**2 - r2, 0.0))
    P = np.stack([X, Y, Z], axis=-1)
    N = P / radius
    V = np.array([0.0, 0.0, 1.0])
    color = material["emission"][:3] + material["ambient"][:3] * global_ambient[:3]
    color = np.broadcast_to(color, P.shape).copy()
    for light in lights:
        pos = np.asarray(light["position"], dtype=float)
        if pos[3] == 0:
            L = np.broadcast_to(_normalize(pos[:3]), P.shape)
            att = np.ones(P.shape[:2] + (1,))
        else:
            VP = pos[:3] / pos[3] - P
            d = np.linalg.norm(VP, axis=-1, keepdims=True)
            L = VP / d
            att = 1.0 / (light["kc"] + light["kl"] * d + light["kq"] * d**2)
        ndotl = np.sum(N * L, axis=-1, keepdims=True)
        H = _normalize(L + V)
        ndoth = np.maximum(np.sum(N * H, axis=-1, keepdims=True), 0.0)
        spec = np.where(ndotl > 0, ndoth ** material["shininess"], 0.0)
        color += att * (
            material["ambient"][:3] * light["ambient"][:3]
            + np.maximum(ndotl, 0.0) * material["diffuse"][:3] * light["diffuse"][:3]
            + spec * material["specular"][:3] * light["specular"][:3]
        )
    if clamp:
        color = np.clip(color, 0.0, 1.0)
    return np.where(covered[..., None], color, 0.0)
