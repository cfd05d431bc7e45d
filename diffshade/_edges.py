"""Which pixels' footprints cross the silhouette: the pixels whose value depends on how
the renderer that made a target filtered its edges (``fit(..., exclude_edges=True)``).

- The analytic sphere, exactly: along the line of sight through window point
  ``(x, y)`` the discriminant of the ray-sphere equation, with the line written from a
  point that moves linearly with ``(x, y)`` (the eye under a perspective camera, the
  near plane under an orthographic one), is a quadratic polynomial ``q(x, y)``, and the
  sphere covers the points where ``q >= 0``. A pixel's square crosses the silhouette
  when ``q`` takes both signs on it: its extremes on the square lie at the corners, on
  an edge where the restriction to that edge peaks, or at the critical point inside.
  The depth range is not an edge here: a sphere cut by the near or far plane has more
  edges than its silhouette.
- Meshes, by sampling: the pixels whose 16 x 16 grid of samples (``samples_per_pixel``
  256) is partly covered. A sliver that misses all 256 samples covers less than about
  1/256 of the pixel.

Everything here runs once per view on concrete values (NumPy) and is not differentiated.
"""

from __future__ import annotations

import numpy as np

from ._scene import Ortho, Perspective, Scene, Sphere, with_samples

MESH_SAMPLES = 256


def edge_pixels(scene: Scene) -> np.ndarray:
    """A ``(height * width,)`` boolean mask, row-major from the top row: the pixels
    whose square crosses the silhouette of the scene's geometry."""
    if isinstance(scene.geometry, Sphere):
        return _sphere_edges(scene)
    from ._render import fragments  # noqa: PLC0415

    coverage = np.asarray(fragments(with_samples(scene, MESH_SAMPLES)).coverage)
    return (coverage > 0) & (coverage < 1)


def _line(scene: Scene, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line of sight through window points ``(x, y)`` (pixels, y up), in the
    sphere's object space: a point on it and its direction, ``(..., 3)`` each, both
    affine in ``(x, y)`` (one of them constant)."""
    vp, p = scene.viewport, scene.projection
    if isinstance(p, Perspective):
        t = float(p.near) * np.tan(np.deg2rad(float(p.fovy)) / 2)
        l, r, b, top = -t * float(p.aspect), t * float(p.aspect), -t, t
    else:
        l, r, b, top = (float(v) for v in (p.left, p.right, p.bottom, p.top))
    n = float(p.near)
    ex = (l + r) / 2 + (r - l) / 2 * (2 * x / vp.width - 1)
    ey = (b + top) / 2 + (top - b) / 2 * (2 * y / vp.height - 1)
    on_near = np.stack([ex, ey, np.full_like(ex, -n)], -1)
    if isinstance(p, Ortho):
        point, direction = on_near, np.broadcast_to([0.0, 0.0, -1.0], on_near.shape)
    else:
        point, direction = np.zeros_like(on_near), on_near
    mv = np.asarray(scene.modelview, np.float64)
    inv = np.linalg.inv(mv[:3, :3])
    return (point - mv[:3, 3]) @ inv.T, direction @ inv.T


def _sphere_edges(scene: Scene) -> np.ndarray:
    r = float(scene.geometry.radius)

    def q(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        o, d = _line(scene, np.asarray(x, float), np.asarray(y, float))
        a, b, c = np.sum(d * d, -1), np.sum(o * d, -1), np.sum(o * o, -1) - r * r
        return b * b - a * c

    # q = A x^2 + B x y + C y^2 + D x + E y + F exactly: its coefficients from six values
    # around the viewport's centre, a viewport apart (well conditioned).
    vp = scene.viewport
    cx, cy, s = vp.width / 2, vp.height / 2, float(max(vp.width, vp.height))
    f0, fx, fmx, fy, fmy, fxy = q(
        np.array([cx, cx + s, cx - s, cx, cx, cx + s]),
        np.array([cy, cy, cy, cy + s, cy - s, cy + s]),
    )
    A, C = (fx + fmx) / 2 - f0, (fy + fmy) / 2 - f0
    D, E = (fx - fmx) / 2, (fy - fmy) / 2
    B = fxy - f0 - A - C - D - E
    A, B, C, D, E = A / s**2, B / s**2, C / s**2, D / s, E / s  # per pixel, from the centre
    # Each pixel's square in local coordinates u, v in [0, 1] from its lower left corner.
    col = np.arange(vp.width, dtype=float)
    row = np.arange(vp.height, dtype=float)
    X0 = np.broadcast_to(col[None, :] - cx, (vp.height, vp.width))
    Y0 = np.broadcast_to((vp.height - 1 - row)[:, None] - cy, (vp.height, vp.width))

    def local(u: float | np.ndarray, v: float | np.ndarray) -> np.ndarray:
        x, y = X0 + u, Y0 + v
        return A * x * x + B * x * y + C * y * y + D * x + E * y + f0

    values = [local(u, v) for u in (0.0, 1.0) for v in (0.0, 1.0)]
    # Along the edges v = const (x varies): d/du = 2 A x + B y + D = 0.
    for v in (0.0, 1.0):
        if A != 0:
            u = (-(B * (Y0 + v) + D) / (2 * A)) - X0
            values.append(np.where((u > 0) & (u < 1), local(np.clip(u, 0, 1), v), values[0]))
    for u in (0.0, 1.0):
        if C != 0:
            v = (-(B * (X0 + u) + E) / (2 * C)) - Y0
            values.append(np.where((v > 0) & (v < 1), local(u, np.clip(v, 0, 1)), values[0]))
    det = 4 * A * C - B * B
    if det != 0:
        xc = (-2 * C * D + B * E) / det
        yc = (B * D - 2 * A * E) / det
        u, v = xc - X0, yc - Y0
        inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
        values.append(np.where(inside, local(np.clip(u, 0, 1), np.clip(v, 0, 1)), values[0]))
    stack = np.stack(values)
    return ((stack.max(0) >= 0) & (stack.min(0) < 0)).reshape(-1)
