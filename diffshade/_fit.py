"""Inverse shading: recover material and light parameters from images with optimistix.

``fit(views, free, solver)`` solves for the free parameters shared by all views (each a
scene with its target image, e.g. one material under lights at several distances),
then reports each parameter's value and standard error, the status, which parameters
the images cannot determine, which ended on their bounds, and whether the model
explains the images at all. A fit, followed from here to its report:

1. ``_prepare``: the geometry stage runs once per view; the targets and weights over
   the covered pixels. While the clamp is on, a pixel whose target sits at the clamp
   (1.0 in float, 255 in 8-bit) carries no information about how far past 1 the model
   is, so that channel of that pixel is left out by default.
2. ``_problem``: the residuals. Bounded parameters (colors, attenuation, shininess,
   spot exponent: >= 0) are solved as they are by the default solver
   (``_solver.BoundedLevenbergMarquardt``), which can end them exactly on 0; other
   optimistix solvers solve them as ``log``.
3. ``_separable``: where it applies, the free colors in closed form (nonnegative least
   squares per channel), so the solver only iterates the nonlinear parameters.
4. ``_engine``: the phases (separable solve, shininess-scan restart, plain finish),
   written once for ``fit`` and ``fit_batch``.
5. ``_report``: standard errors and identifiability from the singular values of the
   column-scaled Jacobian at the optimum, parameters on bounds, and ``_verdict``'s
   misfit test.

Solver failures never escape as NaN values or exceptions: solves run with
``throw=False`` and the status is reported (``_status.RESULTS``: optimistix's, and
``no_information``).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ._edges import edge_pixels
from ._engine import _precision, _solve, to_solved
from ._lru import lookup, while_alive
from ._memory import check as check_memory
from ._memory import fit_bytes
from ._params import (
    Param,
    bilinear_pairs,
    initial,
    inject_values,
    resolve,
)
from ._problem import View, _Problem, _View
from ._reduce import reduce_view
from ._render import _camera_key
from ._render import fragments as compute_fragments
from ._report import (
    FitResult,
    _rtol,
    _target_eps,
    finite_max,
    report,
    rounding_floor,
)
from ._scene import Scene, _is_concrete, cast
from ._solver import BoundedLevenbergMarquardt
from ._status import names as _status_names
from ._verdict import neighbours
from ._xla import import_lapack_early

STATUS_NAMES = tuple(_status_names())


def default_solver(dtype: Any = None) -> BoundedLevenbergMarquardt:
    """Levenberg-Marquardt with lower bounds (:class:`BoundedLevenbergMarquardt`: colors,
    attenuation, shininess and spot exponent can end exactly on 0), and tolerances that
    the precision can reach (1e-10 relative in float64, 1e-6 in float32)."""
    return _default_solver(dtype is not None and jnp.dtype(dtype) == jnp.float32)


@functools.cache
def _default_solver(single: bool) -> BoundedLevenbergMarquardt:
    # One instance per precision (a solver is immutable): built once, not per fit.
    if single:
        return BoundedLevenbergMarquardt(rtol=1e-6, atol=1e-8)
    return BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-12)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values (IEC 61966-2-1) to linear ones."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _as_views(views: Any) -> list[View]:
    if isinstance(views, View):
        return [views]
    if isinstance(views, tuple) and len(views) in (2, 3) and isinstance(views[0], Scene):
        return [View(*views)]
    if not isinstance(views, list | tuple):
        raise ValueError(
            f"views: expected (scene, image), a View, or a list of them, got {type(views).__name__}"
        )
    out = []
    for k, v in enumerate(views):
        if isinstance(v, View):
            out.append(v)
        elif isinstance(v, tuple | list) and len(v) in (2, 3) and isinstance(v[0], Scene):
            out.append(View(*v))
        else:
            raise ValueError(f"views[{k}]: expected (scene, image) or View, got {type(v).__name__}")
    if not out:
        raise ValueError("views: at least one (scene, image) pair is needed")
    return out


def check_flags(**flags: Any) -> None:
    """Options that are True or False; a ValueError names the bad one."""
    for name, value in flags.items():
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected True or False, got {value!r}")


def check_options(noise: Any, max_steps: Any, tolerance: Any) -> None:
    """The options shared by ``fit`` and ``fit_batch``; a ValueError names the bad one."""
    if noise is not None and not (
        isinstance(noise, int | float | np.floating)
        and not isinstance(noise, bool)
        and math.isfinite(noise)
        and noise > 0
    ):
        raise ValueError(f"noise: expected a finite number > 0 (or None), got {noise!r}")
    check_count("max_steps", max_steps)
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance: expected a finite number > 0, got {tolerance!r}")


def check_count(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name}: expected a whole number >= 1, got {value!r}")


def closed_form_colors(params: Sequence[Param], separable: bool | str) -> tuple[int, ...]:
    """The indices of the free colors that the separable solve finds in closed form (none:
    the plain solve). ``separable``: ``"auto"`` (where it applies), True (raise where it
    does not) or False."""
    pairs = bilinear_pairs(params)
    colors = tuple(k for k, p in enumerate(params) if p.kind == "color")
    if separable is True and (pairs or not colors):
        raise ValueError(
            "separable=True: needs free colors, and no material color free together with a "
            f"light color of the same term (got {pairs})"
        )
    return colors if separable and not pairs else ()


REC709 = (0.2126, 0.7152, 0.0722)  # luminance weights of linear RGB


def _prepare(
    k: int,
    view: View,
    dtype: Any,
    exclude_saturated: bool,
    srgb: bool,
    batch: bool = False,
    *,
    exclude_edges: bool = False,
    luminance: bool = False,
) -> tuple[Scene, Any, jax.Array, np.ndarray, np.ndarray, float, float | None]:
    """A view's scene (cast to ``dtype``), its compacted fragments and their neighbours
    (:func:`covered`), and the targets and weights over the covered pixels, ``(n, c)``
    each (``(B, n, c)`` with ``batch``: the image, and the weight if given, then have a
    leading batch axis); the targets' quantization (see :func:`_quantum`); and the
    largest finite magnitude in a floating-point image (``_report.finite_max``, for
    ``rounding_floor``; None for an 8-bit one). The target's channels are matched to
    the scene's by :func:`_channels`."""
    scene, camera = _for_fit(view.scene, dtype)
    c = scene.shape[2]
    h, w = scene.viewport.height, scene.viewport.width
    image = np.asarray(view.image)
    lead = image.shape[:1] if batch else ()
    is_8bit = image.dtype == np.uint8
    if image.ndim == len(lead) + 2:
        image = image[..., None]
    if image.ndim != len(lead) + 3 or image.shape[len(lead) : -1] != (h, w):
        raise ValueError(
            f"views[{k}].image: expected shape {(*lead, h, w, c)} to match the scene's viewport "
            f"and channels, got {image.shape}"
        )
    top = finite_max(image) if np.issubdtype(image.dtype, np.floating) else None
    image = np.asarray(image, np.float64)  # never written in place below
    if is_8bit:
        image = image / 255.0
    # A batch's quantization from its first item (the items share a format).
    quantum = _quantum(image[0] if batch else image, is_8bit, view.image, None if batch else top)
    image = _channels(k, image, scene, quantum, luminance)
    if srgb:
        image = srgb_to_linear(image)
    frags, nb = covered(scene, camera)
    pix = np.asarray(frags.pixels)
    target = np.take(image.reshape(*lead, -1, c), pix, axis=-2)
    weight = np.ones_like(target)
    if view.weight is not None:
        wt = np.asarray(view.weight, dtype=np.float64)
        wt = wt[..., None] if wt.ndim == len(lead) + 2 else wt
        if (
            wt.shape[: len(lead) + 2] != (*lead, h, w)
            or not np.all(np.isfinite(wt))
            or np.any(wt < 0)
        ):
            raise ValueError(
                f"views[{k}].weight: expected finite weights >= 0 of shape ({h}, {w}) or "
                f"({h}, {w}, {c})"
            )
        weight = weight * np.broadcast_to(wt, (*lead, h, w, c)).reshape(*lead, -1, c)[..., pix, :]
    bad = ~np.isfinite(target)
    if bad.any():  # a NaN in the target is a pixel to ignore, never a NaN result
        weight[bad] = 0.0
        target = np.where(bad, 0.0, target)
    if exclude_saturated and scene.clamp:
        weight[target >= 1.0 - 1e-7] = 0.0
    if exclude_edges:
        weight[..., edge_pixels(scene)[pix], :] = 0.0
    return scene, frags, nb, target, weight, quantum, top


# The covered pixels' fragments and neighbours by what the geometry stage reads
# (``_render._camera_key``): another fit from the same camera (a loop of fits over
# images, a model selection's candidates, a benchmark's warm calls) reuses them instead
# of ray casting (or rasterizing), compacting and indexing again (at 128x128 about 4 of
# a warm fit's 14 ms). Least recently used entries go first beyond _COVERED_BYTES.
_COVERED: dict[tuple, tuple[tuple[Any, jax.Array], int]] = {}  # ``_lru.lookup``'s entries
_COVERED_BYTES = 128 * 2**20


def covered(scene: Scene, camera: tuple | None = None) -> tuple[Any, jax.Array]:
    """The compacted fragments of ``scene`` (concrete) and each covered pixel's
    neighbours (:func:`view_neighbours`), from the cache where the camera was seen
    (``camera``: the scene's camera key, where already made)."""

    def make() -> tuple[Any, jax.Array]:
        frags = compute_fragments(scene).compact()
        return frags, view_neighbours(scene, frags)

    key = _camera_key(scene) if camera is None else camera
    return lookup(_COVERED, key, make, _COVERED_BYTES)


# What a fit makes of a view's scene before its pixels (the scene in the solve's
# precision and its camera key; the free parameters by their names, and their starting
# values), kept while the scene lives (``_lru.while_alive``): a loop of fits from one
# start, or a benchmark's warm calls, makes them once (about 0.3 ms of a warm fit at
# 128x128). Only for scenes whose leaves are all JAX arrays (immutable; a leaf put in
# with ``eqx.tree_at`` can be a NumPy array), and for the camera key only without a
# mesh file (a file written anew is another mesh: its time is read every fit). As
# elsewhere in JAX, a JAX array that shares a NumPy array's memory (``device_put`` on
# the CPU may alias an aligned one) is taken not to change.
_SCENES: dict[tuple, tuple[Any, Any]] = {}


def _kept(scene: Scene, tag: Any, make: Any) -> Any:
    def frozen() -> bool:  # as long as the scene lives
        return all(isinstance(x, jax.Array) and _is_concrete(x) for x in jax.tree.leaves(scene))

    if while_alive(_SCENES, scene, "frozen", frozen):
        return while_alive(_SCENES, scene, tag, make)
    return make()


def _for_fit(scene: Scene, dtype: Any) -> tuple[Scene, Any]:
    """``scene`` cast to ``dtype``, and its camera key (``_render._camera_key``), kept
    by the precision JAX computes in (float64 asked for with x64 off is float32)."""
    precision = jax.dtypes.canonicalize_dtype(dtype)

    def make() -> tuple[Scene, Any]:
        cast_ = cast(scene, dtype)
        return cast_, _camera_key(cast_)

    if hasattr(scene.geometry, "file"):
        cast_ = _kept(scene, ("cast", precision), lambda: cast(scene, dtype))
        return cast_, _camera_key(cast_)
    return _kept(scene, ("fit", precision), make)


def _resolve(scene: Scene, free: Any) -> tuple[Param, ...]:
    """:func:`_params.resolve`, kept for names given as a string or a tuple of them."""
    if isinstance(free, str) or (
        isinstance(free, tuple | list) and all(isinstance(n, str) for n in free)
    ):
        tag = ("resolve", free if isinstance(free, str) else tuple(free))
        return _kept(scene, tag, lambda: resolve(scene, free))
    return resolve(scene, free)


def _initial(scene: Scene, params: tuple[Param, ...]) -> np.ndarray:
    """:func:`_params.initial` (a copy: the caller may change it)."""
    return _kept(scene, ("initial", params), lambda: initial(scene, params)).copy()


def _is_gray(scene: Scene) -> bool:
    """Whether every color of the scene has equal red, green and blue."""
    colors = [scene.clear_color, scene.light_model.ambient]
    for m in (scene.material, scene.back_material):
        if m is not None:
            colors += [getattr(m, name) for name in m.colors]
    for light in scene.lights:
        colors += [light.ambient, light.diffuse, light.specular]
    return all(np.ptp(np.asarray(x, np.float64)[..., :3], axis=-1).max() == 0 for x in colors)


def _channels(
    k: int, image: np.ndarray, scene: Scene, quantum: float, luminance: bool
) -> np.ndarray:
    """The target's color channels matched to the scene's: RGB (or RGBA: alpha is not
    fitted) for an RGB scene; one channel (gray, gray and alpha, or with ``luminance``
    the Rec. 709 luminance of RGB) for a mono scene. A mono scene with a colored RGB
    target (channels apart by more than its quantization step) is an error, and so is
    an RGB scene with a one-channel target unless the scene's colors are gray."""
    have = image.shape[-1]
    color = image[..., : 3 if have >= 3 else 1]
    if luminance:
        if scene.channels != "mono":
            raise ValueError(
                "luminance=True fits the luminance of RGB targets with a mono scene; "
                f"views[{k}].scene has channels 'rgb'"
            )
        if color.shape[-1] == 3:
            return color @ np.asarray(REC709)[:, None]
        return color
    if scene.channels == "mono":
        if color.shape[-1] == 3:
            step = quantum * math.sqrt(12)
            spread = np.ptp(color, axis=-1)
            spread = float(np.max(spread[np.isfinite(spread)], initial=0.0))
            if spread > step * (1 + 1e-6):
                raise ValueError(
                    f"views[{k}].image: an RGB target whose channels differ (by up to "
                    f"{spread:.3g}, more than its quantization step {step:.2g}) for a mono "
                    "scene; fit in RGB (scene channels 'rgb'), or fit its luminance "
                    "(luminance=True, --luminance on the command line: Rec. 709 weights)"
                )
        return color[..., :1]
    if color.shape[-1] == 1:
        if not _is_gray(scene):
            raise ValueError(
                f"views[{k}].image: a one-channel target for an RGB scene whose colors are "
                "not gray; use a mono scene (channels 'mono'), an RGB target, or gray colors"
            )
        return np.repeat(color, 3, axis=-1)
    return color


HOST_TARGET_BYTES = 2**20  # see _prepare_view


def _prepare_view(
    k: int, view: View, dtype: Any, exclude_saturated: bool, srgb: bool, **options: bool
) -> tuple[_View, float, float | None]:
    scene, frags, nb, target, weight, quantum, top = _prepare(
        k, view, dtype, exclude_saturated, srgb, **options
    )
    # On the CPU, small targets stay host arrays (read-only, in the precision JAX
    # computes in): each program's call transfers them with its other arguments, which
    # at 128x128 costs less than a transfer of their own (about 0.6 ms of a warm fit on
    # these machines, where each handover to JAX's runtime waits for a core to wake).
    # Larger ones, and any on an accelerator, are transferred once.
    precision = jax.dtypes.canonicalize_dtype(dtype)
    target_h, sqrt_w = np.asarray(target, precision), np.sqrt(weight).astype(precision)
    target_h.flags.writeable = sqrt_w.flags.writeable = False
    if target_h.nbytes > HOST_TARGET_BYTES or jax.default_backend() != "cpu":
        target_h, sqrt_w = jax.device_put((target_h, sqrt_w))
    return (
        _View(
            scene=scene,
            frags=frags,
            target=target_h,
            sqrt_w=sqrt_w,
            reduced=reduce_view(scene, frags, target, weight, dtype),
            nb=nb,
        ),
        quantum,
        top,
    )


def view_neighbours(scene: Scene, frags: Any) -> jax.Array:
    """Each covered pixel's neighbours in the view (for the report's Moran sums)."""
    vp = scene.viewport
    return jax.device_put(neighbours(frags.pixels, vp.height, vp.width))  # compiles nothing


def _on_8bit_levels(image: np.ndarray) -> bool:
    """Whether every value is in [0, 1] (to 1e-5) and a multiple of 1/255 (``np.allclose``
    with ``atol=1e-6``), as decoded 8-bit values are: checked on a strided sample of
    about a thousand values first, where a float render fails at once, then on all."""
    flat = image.reshape(-1)
    for part in (flat[:: max(1, flat.size // 1024)], flat):
        # The range first (NaN fails it): no value that could overflow is scaled below,
        # and infinity minus itself is never taken.
        if not np.all((part >= -1e-5) & (part <= 1 + 1e-5)):
            return False
        levels = part * 255
        steps = np.round(levels)
        if not np.all(np.abs(levels - steps) <= 1e-6 + 1e-5 * np.abs(steps)):
            return False
    return True


def _quantum(image: np.ndarray, is_8bit: bool, original: Any, top: float | None = None) -> float:
    """The target's quantization noise (standard deviation of a uniform rounding error);
    ``top``: ``finite_max(image)``, where known."""
    if is_8bit or (image.size > 16 and _on_8bit_levels(image)):
        return 1 / 255 / math.sqrt(12)
    eps = (
        np.finfo(np.asarray(original).dtype).eps
        if np.issubdtype(np.asarray(original).dtype, np.floating)
        else np.finfo(np.float32).eps
    )
    top = finite_max(image) if top is None else top
    return float(eps) * max(1.0, top) / math.sqrt(12)


def fit(
    views: Any,
    free: Any,
    solver: Any = None,
    *,
    noise: float | None = None,
    separable: bool | str = "auto",
    exclude_saturated: bool = True,
    srgb: bool = False,
    max_steps: int = 256,
    tolerance: float = 0.1,
    dtype: Any = None,
    coarse_to_fine: int = 0,
    exclude_edges: bool = False,
    luminance: bool = False,
) -> FitResult:
    """Fit the ``free`` parameters to one or more views.

    - ``views``: ``(scene, image)``, a :class:`View`, or a sequence of them. Each view's
      scene holds its own fixed values; a free parameter is one unknown shared by all
      views, starting from the first view's value.
    - ``free``: parameter names (``"material.diffuse,material.shininess"`` or a list),
      or a function returning leaves of the scene, as for ``eqx.tree_at``
      (``lambda s: (s.material.diffuse, s.material.shininess)``).
    - ``solver``: any optimistix least-squares solver or minimiser (default
      :func:`default_solver`, Levenberg-Marquardt); e.g. ``optx.GaussNewton``,
      ``optx.Dogleg``, ``optx.BFGS``, ``optx.OptaxMinimiser(optax.adam(1e-2), ...)``.
    - ``noise``: the images' noise standard deviation, if known; otherwise estimated
      from the residuals (and never below the images' quantization).
    - ``separable``: ``"auto"`` (closed-form colors where that applies, but for meshes
      lit per vertex: see below), ``True`` (require it) or ``False`` (the plain solve
      over all parameters). Where every view is a mesh under flat or smooth shading
      with GL_SINGLE_COLOR, the image is linear in the clamped vertex colors, and the
      plain solve runs on an equivalent problem with one residual per visible vertex
      and channel (``_reduce``: the same steps as on the pixels, at a cost per step
      proportional to the vertices); ``"auto"`` then takes it, since the clamp at the
      vertices that a highlight saturates breaks the closed form anyway.
    - ``exclude_saturated``: leave out channels of pixels whose target is at the clamp
      (while the scene clamps): they do not say how far past 1 the model is.
    - ``srgb``: decode sRGB-encoded 8-bit targets (photographs) to linear values first;
      renders from OpenGL and diffshade are not sRGB-encoded.
    - ``tolerance``: a direction of parameter space is undetermined when its relative
      standard error exceeds this.
    - ``dtype``: the precision of the solve (default: JAX's default float).
    - ``coarse_to_fine``: fit first on images this many times halved (a pyramid of box
      filters, scikit-image's ``downscale_local_mean``, rendered at the matching
      viewport), each level starting from the one below; the full-resolution fit
      starts from there. A cheap way to widen the basin of convergence.
    - ``exclude_edges``: leave out the pixels whose square crosses the silhouette
      (``_edges``: exact for the analytic sphere), for targets whose edge filtering is
      unknown. Where it is known to be a box filter (most antialiasing renderers), set
      the scene's ``samples_per_pixel`` instead and keep those pixels.
    - ``luminance``: fit a mono scene to the Rec. 709 luminance of RGB targets. Without
      it, a mono scene takes a gray RGB target's one channel, and a colored one is an
      error.
    """
    views = _as_views(views)
    import_lapack_early()  # for the report's QR, while the fit gets ready
    check_options(noise, max_steps, tolerance)
    if separable not in ("auto", True, False):
        raise ValueError(f"separable: expected 'auto', True or False, got {separable!r}")
    check_flags(exclude_edges=exclude_edges, luminance=luminance)
    if (
        isinstance(coarse_to_fine, bool)
        or not isinstance(coarse_to_fine, int)
        or coarse_to_fine < 0
    ):
        raise ValueError(f"coarse_to_fine: expected a whole number >= 0, got {coarse_to_fine!r}")
    if coarse_to_fine:
        return _coarse_to_fine(
            views,
            free,
            solver,
            coarse_to_fine,
            noise=noise,
            separable=separable,
            exclude_saturated=exclude_saturated,
            srgb=srgb,
            exclude_edges=exclude_edges,
            luminance=luminance,
            max_steps=max_steps,
            tolerance=tolerance,
            dtype=dtype,
        )
    dtype = jax.dtypes.canonicalize_dtype(float) if dtype is None else dtype
    first = views[0].scene
    params = _resolve(first, free)
    for k, v in enumerate(views[1:], 1):
        if v.scene.channels != first.channels:
            raise ValueError(f"views[{k}].scene.channels differs from views[0]'s")
        _resolve(v.scene, tuple(p.name for p in params))  # the names must exist in every view
    solver = default_solver(dtype) if solver is None else solver
    if not isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        raise ValueError(
            f"solver must be an optimistix least-squares solver or minimiser, got {solver!r}"
        )
    use_separable = bool(closed_form_colors(params, separable))
    colors = closed_form_colors(params, "auto")  # also for the shininess scan
    options = dict(exclude_edges=exclude_edges, luminance=luminance)
    prepared = [
        _prepare_view(k, v, dtype, exclude_saturated, srgb, **options) for k, v in enumerate(views)
    ]
    residuals = sum(int(np.size(p[0].target)) for p in prepared)
    check_memory(
        f"a fit of {residuals} residuals",
        fit_bytes(residuals, sum(q.size for q in params), jnp.dtype(dtype).itemsize),
    )
    problem = _Problem(
        views=tuple(p[0] for p in prepared),
        params=params,
        linear=colors,
        log=not isinstance(solver, BoundedLevenbergMarquardt),
    )
    if separable == "auto" and all(v.reduced is not None for v in problem.views):
        use_separable = False  # per vertex (see the docstring)
    quantum = max(p[1] for p in prepared)
    start = _initial(first, params)
    u0 = to_solved(params, start[None], problem.log)[0]  # as fit_batch
    floor = rounding_floor(
        [v.image for v in views], quantum, dtype, _rtol(solver), [p[2] for p in prepared]
    )
    with _precision(dtype), _CompileClock() as clock:
        t0 = time.perf_counter()
        theta, result, steps, fell_back, runner = _solve(
            problem, u0, solver, max_steps, use_separable, floor
        )
        seconds = time.perf_counter() - t0
    # ``seconds`` is this call's wall time of the solve, compilation included on a first
    # call (JAX's compile events overlap, so no solve time is subtracted from it);
    # ``compile_seconds`` adds up those events. ``fit_batch`` reports the same way.
    compile_seconds = clock.seconds
    with _precision(dtype):
        summary = jax.tree.map(lambda a: np.asarray(a)[None], runner.summary(theta))
    return report(
        summary,
        np.asarray(theta)[None],
        np.array([result]),
        np.array([int(steps)]),
        np.array([bool(fell_back)]),
        start[None],
        views=views,
        params=params,
        separable=use_separable,
        noise=noise,
        floor=floor,
        tolerance=tolerance,
        target_eps=_target_eps(problem),
        seconds=seconds,
        compile_seconds=compile_seconds,
    )[0]


class _CompileClock:
    """Adds up the time JAX spends tracing, lowering and compiling while it is open
    (from JAX's monitoring events): a fit's compile time. Nested events overlap, so the
    sum can exceed the wall time; a first call's solve time is timed on a warm run."""

    _listening = False
    _open: list[_CompileClock] = []

    def __init__(self) -> None:
        self.seconds = 0.0

    @classmethod
    def _event(cls, name: str, duration: float, **_: Any) -> None:
        if name.startswith("/jax/core/compile/"):
            for clock in cls._open:
                clock.seconds += duration

    def __enter__(self) -> _CompileClock:
        if not _CompileClock._listening:
            jax.monitoring.register_event_duration_secs_listener(_CompileClock._event)
            _CompileClock._listening = True
        _CompileClock._open.append(self)
        return self

    def __exit__(self, *exc: Any) -> None:
        _CompileClock._open.remove(self)


def _coarse_to_fine(views: list[View], free: Any, solver: Any, levels: int, **kw: Any):
    from skimage.transform import downscale_local_mean  # noqa: PLC0415

    first = views[0].scene
    params = resolve(first, free)
    w, h = first.viewport.width, first.viewport.height
    levels = min(int(levels), int(math.log2(max(1, min(w, h) // 8))))  # keep >= 8 pixels
    current = views
    seconds = compile_seconds = 0.0
    steps = 0
    for level in range(levels, -1, -1):
        f = 2**level
        if level:
            level_views = []
            for v in current:
                sc = v.scene
                vp = type(sc.viewport)(sc.viewport.width // f, sc.viewport.height // f)
                image = np.asarray(v.image, dtype=np.float64)
                image = image[..., None] if image.ndim == 2 else image
                image = image[: vp.height * f, : vp.width * f]
                small = downscale_local_mean(image, (f, f, 1))
                weight = (
                    None
                    if v.weight is None
                    else downscale_local_mean(
                        np.asarray(v.weight, np.float64)[: vp.height * f, : vp.width * f],
                        (f, f) + (1,) * (np.ndim(v.weight) - 2),
                    )
                )
                level_views.append(View(eqx.tree_at(lambda t: t.viewport, sc, vp), small, weight))
        else:
            level_views = current
        # A coarse level only needs to bring the start closer: a few steps suffice.
        level_kw = dict(kw, max_steps=min(kw["max_steps"], 16)) if level else kw
        result = fit(level_views, [p.name for p in params], solver, **level_kw)
        seconds += result.seconds
        compile_seconds += result.compile_seconds
        steps += result.steps
        current = [
            View(
                inject_values(v.scene, params, result.values),
                v.image,
                v.weight,
            )
            for v in current
        ]
    result.seconds, result.compile_seconds, result.steps = seconds, compile_seconds, steps
    result.method = f"coarse-to-fine ({levels} coarser levels), then {result.method}"
    return result


SOLVERS = ("lm", "gn", "dogleg", "bfgs", "lbfgs", "cg", "adam")


def make_solver(name: str, *, learning_rate: float = 1e-2) -> Any:
    """An optimistix solver by short name: ``lm`` (the default), ``gn``, ``dogleg``,
    ``bfgs``, ``lbfgs``, ``cg`` (nonlinear conjugate gradients) or ``adam`` (optax's
    Adam inside ``optx.OptaxMinimiser``; give it a step cap: it may never reach tight
    tolerances)."""
    if name == "lm":
        return default_solver()
    if name == "gn":
        return optx.GaussNewton(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())
    if name == "dogleg":
        return optx.Dogleg(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())
    if name == "bfgs":
        return optx.BFGS(rtol=1e-10, atol=1e-12)
    if name == "lbfgs":
        return optx.LBFGS(rtol=1e-10, atol=1e-12)
    if name == "cg":
        return optx.NonlinearCG(rtol=1e-10, atol=1e-12)
    if name == "adam":
        try:
            import optax  # noqa: PLC0415
        except ImportError:
            raise ValueError("solver 'adam' needs optax (pip install optax)") from None
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=1e-10, atol=1e-12)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; got {name!r}")
