"""Fits of meshes lit per vertex, solved per vertex.

Under flat and smooth shading with GL_SINGLE_COLOR, a view's image is linear in the
clamped colors of the mesh's vertices: pixel ``i`` is ``sum_j A_ij x_j``, where ``x``
holds the colors of the vertex slots (:func:`diffshade._render.vertex_slots`: the
vertices, and their back colors under two-sided lighting) and ``A`` the pixel's
perspective-correct barycentric weights (flat: 1 at the provoking vertex). Per channel,
with ``S`` the square roots of the residual weights and ``t`` the target,

    ||S (A x - t)||^2 = ||P x - q||^2 + const,

where ``G = A^T S^2 A = U L U^T``, ``P = L^(1/2) U^T`` and ``q = L^(-1/2) U^T A^T S^2 t``
(over the eigenvalues above ``RANK_RTOL`` times the largest; where ``G`` is well
conditioned on the slots that pixels see, its Cholesky factor ``L L^T`` instead:
``P = L^T``, ``q = L^-1 A^T S^2 t``). The ``k <= M`` residuals
``P x - q`` have the same ``J^T J`` and ``J^T r`` as the ``n`` pixel residuals, so a
least-squares solve on them takes the same steps, with a dense ``k x s`` product per
channel over the ``s`` vertex slots that pixels see instead of the pixels' interpolation
(used where ``s^2`` is at most ``MAX_WORK_PER_PIXEL n``). Only the solve uses them: the
sum of squares that phases compare, the report, the standard errors and the verdict use
the pixels.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import MeshFragments
from ._render import vertex_slots
from ._scene import Scene

# Eigenvalues of G below this fraction of the largest are left out (their directions
# carry no information in float64 either); pixels per slot well above 1 keep this
# far from any eigenvalue that matters.
RANK_RTOL = 1e-12
# The reduction pays when the slots are few next to the pixels, and its dense
# eigendecomposition stays small (M^3: 2 s at M = 4096 on 2 cores).
MAX_SLOTS = 4096
MAX_WORK_PER_PIXEL = 8
# Where the Cholesky factor is ill conditioned, the eigendecomposition (several times
# slower) is used up to this many seen slots; beyond, the view keeps its pixels.
MAX_EIGH = 1024


class Reduced(eqx.Module):
    """``P`` ``(c, k, s)`` and ``q`` ``(c, k)`` of one view over the ``s`` slots that its
    pixels see (``seen``; rows past a channel's rank are zero)."""

    P: jax.Array
    q: jax.Array
    seen: jax.Array


def reducible(scene: Scene, frags: object) -> bool:
    """Whether a view's image is linear in its vertex slots' colors."""
    return (
        isinstance(frags, MeshFragments)
        and scene.shade_model in ("flat", "smooth")
        and scene.light_model.color_control == "single_color"
    )


def slot_weights(scene: Scene, frags: MeshFragments) -> tuple[np.ndarray, np.ndarray, int]:
    """Each covered pixel's slots ``(n, 3)``, their weights ``(n, 3)``, and the number of
    slots."""
    vertices = int(frags.position.x.shape[0])
    index = np.stack([np.asarray(v) for v in frags.vertex], axis=1).astype(np.int64)
    if scene.shade_model == "flat":
        weight = np.zeros(index.shape)
        weight[:, 2] = 1.0
    else:
        weight = np.stack([np.asarray(w, np.float64) for w in frags.weight], axis=1)
    slots = vertices
    if scene.light_model.two_side:
        index = index + vertices * np.asarray(frags.back, np.int64)[:, None]
        slots = 2 * vertices
    return index, weight, slots


def reduce_view(
    scene: Scene, frags: MeshFragments, target: np.ndarray, weight: np.ndarray, dtype: object
) -> Reduced | None:
    """The per-vertex form of a view (see the module docstring), or None where it does
    not apply or does not pay. ``target`` and ``weight`` are ``(n, c)`` over the covered
    pixels of ``frags`` (compacted)."""
    if not reducible(scene, frags):
        return None
    index, w, slots = slot_weights(scene, frags)
    n, c = target.shape
    if slots > MAX_SLOTS:
        return None
    used = (w != 0) & np.any(weight > 0, axis=1)[:, None]  # w < 0 just outside an edge
    seen = np.unique(index[used])
    s = len(seen)
    # A dense (k x s) product per channel replaces the n pixels' interpolation: it pays
    # while k s (at most s^2) stays below a few times n (speed_vs_accuracy at 128x128:
    # s^2 / n = 2 solved in 3.8 ms against about 7 on the pixels; 32 took 24 ms).
    if s == 0 or s * s > MAX_WORK_PER_PIXEL * n:
        return None
    local = np.full(slots, -1)
    local[seen] = np.arange(s)
    index = np.where(used, local[index], 0)  # unused entries carry weight 0
    w = np.where(used, w, 0.0)
    # G = A^T S^2 A from the 9 slot pairs of each pixel, b = A^T S^2 t (over the seen).
    pairs = (index[:, :, None] * s + index[:, None, :]).reshape(n, 9)
    products = (w[:, :, None] * w[:, None, :]).reshape(n, 9)
    rows, rhs = [], []
    factor = None
    for ch in range(c):
        s2 = weight[:, ch]
        if factor is None or not np.array_equal(s2, weight[:, ch - 1]):
            G = np.bincount(
                pairs.ravel(), (products * s2[:, None]).ravel(), minlength=s * s
            ).reshape(s, s)
            factor = _factor(G)
            if factor is None:
                return None
        b = np.bincount(index.ravel(), (w * (s2 * target[:, ch])[:, None]).ravel(), s)
        R, solve = factor
        rows.append(R)
        rhs.append(solve(b))
    k = max(len(r) for r in rows)
    if k == 0:
        return None  # no pixel carries weight: nothing to reduce
    P = np.zeros((c, k, s))
    q = np.zeros((c, k))
    for ch, (R, v) in enumerate(zip(rows, rhs, strict=True)):
        P[ch, : len(R)], q[ch, : len(v)] = R, v
    # Put on the device as they are: jnp.asarray would compile a program per shape.
    put = jax.device_put
    return Reduced(P=put(np.asarray(P, dtype)), q=put(np.asarray(q, dtype)), seen=put(seen))


def _factor(G: np.ndarray) -> tuple[np.ndarray, Any] | None:
    """``R`` ``(k, M)`` with ``R^T R = G`` and the map ``b -> q`` with ``q^T q =
    b^T G^+ b`` and ``R^T q = b`` for ``b`` in the range of ``G``: a Cholesky factor over
    the slots that some pixel sees where it is well conditioned, else an
    eigendecomposition over the eigenvalues above ``RANK_RTOL`` (None where that would
    be larger than ``MAX_EIGH``)."""
    seen = np.flatnonzero(np.diag(G) > 0)
    M = G.shape[0]
    Gs = 0.5 * (G[np.ix_(seen, seen)] + G[np.ix_(seen, seen)].T)
    try:
        L = np.linalg.cholesky(Gs)
        d = np.diag(L)
        ok = d.size > 0 and d.min() > np.sqrt(RANK_RTOL) * d.max()
    except np.linalg.LinAlgError:
        ok = False
    if ok:
        R = np.zeros((len(seen), M))
        R[:, seen] = L.T
        return R, lambda b: np.linalg.solve(L, b[seen])
    if len(seen) > MAX_EIGH:
        return None
    lam, U = np.linalg.eigh(Gs)
    keep = lam > RANK_RTOL * max(float(lam[-1]) if lam.size else 0.0, np.finfo(float).tiny)
    root = np.sqrt(lam[keep])
    R = np.zeros((int(keep.sum()), M))
    R[:, seen] = root[:, None] * U[:, keep].T
    return R, lambda b: (U[:, keep].T @ b[seen]) / root


def reduced_residuals(reduced: Reduced, scene: Scene, frags: MeshFragments) -> jax.Array:
    """``P x - q`` over the channels, flat."""
    x = vertex_slots(scene, frags)[reduced.seen]
    return (jnp.einsum("cks,sc->ck", reduced.P, x) - reduced.q).reshape(-1)
