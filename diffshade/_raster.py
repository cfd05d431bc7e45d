"""Triangle rasterization with OpenGL's rules, as Mesa's llvmpipe applies them.

- Vertices are snapped to a grid of 1/256 pixel (8 sub-pixel bits) in window
  coordinates, and coverage is decided with exact integer edge functions there.
- A pixel is covered when its center ``(x + 0.5, y + 0.5)`` is inside the triangle;
  a center exactly on an edge counts for a top or a left edge only (the top-left
  rule), so triangles sharing an edge neither leave gaps nor overlap.
- Front faces wind counter-clockwise in window coordinates (GL_CCW); zero-area
  triangles draw nothing.
- The depth test is GL_LESS against a depth buffer cleared to 1, in draw order;
  fragments outside the depth range [0, 1] are clipped.

The output is, per pixel (row 0 at the top): the triangle seen (or -1) and its
perspective-correct barycentric weights. This runs once per geometry and camera,
on concrete values (NumPy), and is never differentiated.
"""

from __future__ import annotations

import numpy as np

SUBPIXEL = 256  # llvmpipe's 8 bits of sub-pixel precision


def snap(window_xy: np.ndarray) -> np.ndarray:
    """Window coordinates to integers on the 1/256-pixel grid (round half to even)."""
    return np.rint(np.asarray(window_xy, np.float64) * SUBPIXEL).astype(np.int64)


def _barycentrics(window, a, b, c, PX, PY):
    """Screen-space barycentric weights at pixel centers from the unsnapped window
    coordinates (coverage uses the snapped ones; attributes interpolate exactly)."""
    x, y = window[:, 0], window[:, 1]
    px, py = PX / SUBPIXEL, PY / SUBPIXEL
    area = (x[b] - x[a]) * (y[c] - y[a]) - (x[c] - x[a]) * (y[b] - y[a])
    l0 = ((x[c] - x[b]) * (py - y[b]) - (y[c] - y[b]) * (px - x[b])) / area
    l1 = ((x[a] - x[c]) * (py - y[c]) - (y[a] - y[c]) * (px - x[c])) / area
    return l0, l1, 1.0 - l0 - l1


def rasterize(
    window: np.ndarray,
    inv_w: np.ndarray,
    triangles: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterize triangles given their vertices' window coordinates.

    ``window`` is ``(V, 3)`` window x, y (pixels, y up) and depth z in [0, 1];
    ``inv_w`` is ``(V,)`` 1 / w_clip for perspective-correct weights; ``triangles``
    ``(T, 3)`` vertex indices in draw order. Returns ``triangle`` ``(H * W,)`` int32
    (-1 where nothing is drawn), ``weights`` ``(H * W, 3)`` float64 (zero where
    nothing is drawn) and ``back`` ``(H * W,)`` bool (the triangle winds clockwise),
    all row-major from the top row.
    """
    window = np.asarray(window, np.float64)
    X, Y = snap(window[:, 0]), snap(window[:, 1])
    Z = window[:, 2]
    inv_w = np.asarray(inv_w, np.float64)
    tri = np.asarray(triangles, np.int64)
    depth = np.ones((height, width))
    tri_id = np.full((height, width), -1, np.int32)
    weights = np.zeros((height, width, 3))
    back = np.zeros((height, width), bool)
    half = SUBPIXEL // 2

    x0, x1, x2 = X[tri[:, 0]], X[tri[:, 1]], X[tri[:, 2]]
    y0, y1, y2 = Y[tri[:, 0]], Y[tri[:, 1]], Y[tri[:, 2]]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)  # twice the signed area
    # Pixel ranges whose centers c * 256 + 128 can lie in each bounding box.
    cmin = np.maximum(-(-(np.minimum(np.minimum(x0, x1), x2) - half) // SUBPIXEL), 0)
    cmax = np.minimum((np.maximum(np.maximum(x0, x1), x2) - half) // SUBPIXEL, width - 1)
    rmin = np.maximum(-(-(np.minimum(np.minimum(y0, y1), y2) - half) // SUBPIXEL), 0)
    rmax = np.minimum((np.maximum(np.maximum(y0, y1), y2) - half) // SUBPIXEL, height - 1)
    live = np.flatnonzero((area != 0) & (cmin <= cmax) & (rmin <= rmax))

    for t in live:
        a, b, c = tri[t]
        px = np.arange(cmin[t], cmax[t] + 1) * SUBPIXEL + half
        py = np.arange(rmin[t], rmax[t] + 1) * SUBPIXEL + half
        PX, PY = px[None, :], py[:, None]
        s = 1 if area[t] > 0 else -1
        inside = np.ones((len(py), len(px)), bool)
        e = []
        for (ua, va), (ub, vb) in (
            ((X[b], Y[b]), (X[c], Y[c])),  # edge opposite vertex a
            ((X[c], Y[c]), (X[a], Y[a])),
            ((X[a], Y[a]), (X[b], Y[b])),
        ):
            # Oriented so that the interior is positive, whatever the winding.
            dx, dy = s * (ub - ua), s * (vb - va)
            E = dx * (PY - va) - dy * (PX - ua)
            # Top-left rule (window y up, interior on the left of the directed edge):
            # a left edge runs downwards, a top edge runs in -x.
            top_left = dy < 0 or (dy == 0 and dx < 0)
            inside &= (E > 0) | ((E == 0) & top_left)
            e.append(E)
        if not inside.any():
            continue
        l0, l1, l2 = _barycentrics(window, a, b, c, PX, PY)
        z = l0 * Z[a] + l1 * Z[b] + l2 * Z[c]
        rows = height - 1 - np.arange(rmin[t], rmax[t] + 1)  # row 0 at the top
        cols = np.arange(cmin[t], cmax[t] + 1)
        region = (rows[:, None], cols[None, :])
        win = inside & (z < depth[region]) & (z >= 0) & (z <= 1)
        if not win.any():
            continue
        q0, q1, q2 = l0 * inv_w[a], l1 * inv_w[b], l2 * inv_w[c]
        qs = q0 + q1 + q2
        rr, cc = np.nonzero(win)
        rr, cc = rows[rr], cols[cc]
        depth[rr, cc] = z[win]
        tri_id[rr, cc] = t
        weights[rr, cc] = np.stack([q0[win], q1[win], q2[win]], -1) / qs[win][:, None]
        back[rr, cc] = area[t] < 0
    return tri_id.reshape(-1), weights.reshape(-1, 3), back.reshape(-1)
