"""Free parameters of a fit: their names, where they live in a scene, and their ranges.

A free parameter is named as on the command line: ``material.diffuse``,
``lights[0].linear_attenuation``, ``light_model.ambient``. Colors are fitted as their
RGB part (3 numbers; alpha stays fixed) or one number in mono, a light position as its
xyz (w stays fixed), everything else as one number.

Colors, attenuation coefficients, shininess and the spot exponent are >= 0; positions
are unbounded. The default solver handles the bound itself, so these are solved as
they are and can end exactly on 0 (:func:`lower_bound`); for an optimistix solver
without bounds they are solved as ``log``. A start on the boundary (a value of exactly
0) is moved inside to :data:`BOUNDARY_OFFSET`, so its logarithm is finite and the
parameters that it multiplies have an effect at the start.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._scene import Scene, cast, on_host

BOUNDARY_OFFSET = 1e-3

MATERIAL_KEYS = ("ambient", "diffuse", "specular", "emission", "shininess")
LIGHT_KEYS = (
    "ambient",
    "diffuse",
    "specular",
    "position",
    "constant_attenuation",
    "linear_attenuation",
    "quadratic_attenuation",
    "spot_exponent",
)
COLORS = ("ambient", "diffuse", "specular", "emission")
_NAME = re.compile(r"^(material|light_model|lights\[(\d+)\])\.([a-z_]+)$")


START_VALUES: dict[str, float] = {
    "ambient": 0.2,
    "diffuse": 0.5,
    "specular": 0.5,
    "emission": 0.05,
    "shininess": 20.0,
    "constant_attenuation": 1.0,
    "linear_attenuation": 0.1,
    "quadratic_attenuation": 0.05,
    "spot_exponent": 2.0,
}
"""The one table of neutral start values, by key (every light alike; a color's is
gray): where a fit needs a start that the scene does not give (``select_model`` where
the views hold a term's off value, ``fit-batch --start neutral``)."""


class Name(NamedTuple):
    """A parsed parameter name: ``owner`` (``material``, ``light_model`` or
    ``lights``), the light ``index`` (None otherwise) and the ``key``."""

    owner: str
    index: int | None
    key: str


def parse(name: str) -> Name | None:
    """``lights[0].diffuse`` -> ``Name("lights", 0, "diffuse")``; None if it is not of
    the grammar ``material.KEY``, ``lights[i].KEY`` or ``light_model.KEY`` (whether the
    key exists is :func:`allowed_names`'s business)."""
    m = _NAME.match(name) if isinstance(name, str) else None
    if m is None:
        return None
    head, index, key = m.group(1), m.group(2), m.group(3)
    if head.startswith("lights["):
        return Name("lights", int(index), key)
    return Name(head, None, key)


def start_value(name: str) -> float | None:
    """The neutral start of a parameter (:data:`START_VALUES`), None for positions."""
    parsed = parse(name)
    return None if parsed is None else START_VALUES.get(parsed.key)


class Param(NamedTuple):
    """One free parameter: its name, how many numbers it has, and how it is solved."""

    name: str
    size: int
    kind: str  # "color", "position" or "positive"

    @property
    def components(self) -> list[str]:
        if self.size == 1:
            return [self.name]
        return [f"{self.name}[{k}]" for k in range(self.size)]


def allowed_names(scene: Scene) -> list[str]:
    names = [f"material.{k}" for k in MATERIAL_KEYS]
    for i in range(len(scene.lights)):
        names += [f"lights[{i}].{k}" for k in LIGHT_KEYS]
    return names + ["light_model.ambient"]


def _owner(scene: Scene, name: str) -> tuple[Callable[[Scene], Any], str]:
    parsed = parse(name)
    if parsed is None or name not in allowed_names(scene):
        allowed = ", ".join(allowed_names(scene))
        raise ValueError(f"free parameter {name!r} is not one of: {allowed}")
    if parsed.owner == "material":
        return (lambda s: s.material), parsed.key
    if parsed.owner == "light_model":
        return (lambda s: s.light_model), parsed.key
    i = parsed.index
    return (lambda s: s.lights[i]), parsed.key


def param(scene: Scene, name: str) -> Param:
    _, key = _owner(scene, name)
    if key in COLORS:
        return Param(name, 3 if scene.channels == "rgb" else 1, "color")
    if key == "position":
        return Param(name, 3, "position")
    return Param(name, 1, "positive")


def get_leaf(scene: Scene, name: str) -> jax.Array:
    owner, key = _owner(scene, name)
    return getattr(owner(scene), key)


def _numbers(p: Param, leaf: Any, xp: Any = jnp) -> Any:
    """The fitted numbers of ``p`` in its ``leaf``: RGB of a color, xyz of a position
    (``xp``: ``jnp``, traceable, or ``np`` for concrete values on the host)."""
    if p.kind in ("color", "position") and leaf.ndim == 1:
        return leaf[:3]
    if p.size == 3 and leaf.ndim == 0:  # a gray color put in with eqx.tree_at
        return xp.broadcast_to(leaf, (3,))
    return xp.reshape(leaf, (p.size,))


def _with_numbers(p: Param, leaf: Any, value: Any, xp: Any = jnp) -> Any:
    """``leaf`` with the numbers of ``p`` set to ``value`` (alpha and w kept), in the
    leaf's dtype (``xp`` as for :func:`_numbers`)."""
    value = xp.asarray(value).astype(leaf.dtype)
    if p.kind in ("color", "position") and leaf.ndim == 1:
        if xp is np:
            new = leaf.copy()
            new[:3] = value
            return new
        return leaf.at[:3].set(value)
    if p.size == 3 and leaf.ndim == 0:  # a gray color put in with eqx.tree_at: RGBA now
        return xp.concatenate([value, xp.ones((1,), leaf.dtype)])
    return xp.reshape(value, leaf.shape)


def get(scene: Scene, p: Param) -> jax.Array:
    """The fitted numbers of ``p`` in ``scene``: RGB of a color, xyz of a position."""
    return on_host(lambda xp, a: _numbers(p, a, xp), get_leaf(scene, p.name))


def put(scene: Scene, p: Param, value: jax.Array) -> Scene:
    """``scene`` with ``p`` set to ``value`` (alpha and w kept)."""
    owner, key = _owner(scene, p.name)
    leaf = getattr(owner(scene), key)
    new = on_host(lambda xp, a, v: _with_numbers(p, a, v, xp), leaf, value)
    return eqx.tree_at(lambda s: getattr(owner(s), key), scene, new)


def put_number(scene: Scene, name: str, value: float) -> Scene:
    """``scene`` with parameter ``name`` set to one number (every channel of a color,
    alpha kept)."""
    p = param(scene, name)
    return put(scene, p, np.full((p.size,), value, scene.dtype))


def names_from_where(scene: Scene, where: Callable[[Scene], Any]) -> list[str]:
    """The parameter names of the leaves that ``where`` picks (``eqx.tree_at`` style)."""
    picked = where(scene)
    picked = picked if isinstance(picked, tuple | list) else (picked,)
    by_id = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(scene)[0]:
        by_id[id(leaf)] = jax.tree_util.keystr(path).lstrip(".")
    names = []
    for leaf in picked:
        if id(leaf) not in by_id:
            raise ValueError("free: the function must return leaves of the scene it is given")
        names.append(by_id[id(leaf)])
    return names


def resolve(scene: Scene, free: Any) -> tuple[Param, ...]:
    """Free parameters from names (a comma-separated string or a sequence) or from a
    function of the scene returning its leaves."""
    if callable(free):
        names = names_from_where(scene, free)
    elif isinstance(free, str):
        names = [n.strip() for n in free.split(",") if n.strip()]
    elif isinstance(free, Sequence):
        names = list(free)
    else:
        raise ValueError(f"free must be parameter names or a function of the scene, got {free!r}")
    if not names:
        raise ValueError("free: no parameters given")
    if len(set(names)) != len(names):
        raise ValueError(f"free: a parameter is named twice in {names}")
    return tuple(param(scene, n) for n in names)


def lower_bound(p: Param) -> float:
    """The lower end of ``p``'s range: 0, or minus infinity for a position."""
    return -math.inf if p.kind == "position" else 0.0


def to_unconstrained(p: Param, x: jax.Array, log: bool = True) -> jax.Array:
    """The solved value of ``x``: its logarithm for a bounded parameter where ``log`` (for
    solvers without bounds), else ``x`` itself."""
    if p.kind == "position" or not log:
        return x
    return jnp.log(jnp.maximum(x, BOUNDARY_OFFSET))


def to_natural(p: Param, u: jax.Array, log: bool = True) -> jax.Array:
    if p.kind == "position" or not log:
        return u
    return jnp.exp(u)


def split(params: Sequence[Param], flat: jax.Array) -> list[jax.Array]:
    out, k = [], 0
    for p in params:
        out.append(flat[k : k + p.size])
        k += p.size
    return out


def inject(scene: Scene, params: Sequence[Param], natural: jax.Array) -> Scene:
    for p, v in zip(params, split(params, natural), strict=True):
        scene = put(scene, p, v)
    return scene


def inject_values(scene: Scene, params: Sequence[Param], natural: Any, dtype: Any = None) -> Scene:
    """:func:`inject` for concrete values (a fit's result), the scene first cast to
    ``dtype`` if given: the leaves are replaced in one flatten and unflatten of the
    scene, the new ones made on the host, not by one device scatter and one
    ``eqx.tree_at`` per parameter (the same scene, in a fraction of the time)."""
    scene = scene if dtype is None else cast(scene, dtype)
    natural = np.asarray(natural)
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    where = _leaf_index(treedef)
    at = [where[p.name] for p in params]
    host = [
        _with_numbers(p, np.asarray(leaves[i]), value, np)
        for p, i, value in zip(params, at, split(params, natural), strict=True)
    ]
    for i, leaf in zip(at, jax.device_put(host), strict=True):  # one transfer for all
        leaves[i] = leaf
    return jax.tree_util.tree_unflatten(treedef, leaves)


@functools.lru_cache(maxsize=64)
def _leaf_index(treedef: Any) -> dict[str, int]:
    """Each leaf's name (``material.diffuse``, ``lights[0].position``) and its place
    among the leaves of a scene of this structure."""
    paths = jax.tree_util.tree_flatten_with_path(
        jax.tree_util.tree_unflatten(treedef, [0] * treedef.num_leaves)
    )[0]
    return {jax.tree_util.keystr(path).lstrip("."): i for i, (path, _) in enumerate(paths)}


def initial(scene: Scene, params: Sequence[Param]) -> np.ndarray:
    """The natural starting values from ``scene``, with boundary starts moved inside."""
    values = []
    for p in params:
        v = _numbers(p, np.asarray(get_leaf(scene, p.name), dtype=float), np)  # on the host
        if p.kind != "position":
            v = np.maximum(v, BOUNDARY_OFFSET)
        values.append(v)
    return np.concatenate(values)


def bilinear_pairs(params: Sequence[Param]) -> list[tuple[str, str]]:
    """Pairs of free colors that only appear as a product in the lighting equation: a
    material color and a light color (or the global ambient) of the same term. Such a
    pair is neither identifiable nor linear, so it cannot be solved in closed form."""
    colors = [p for p in params if p.kind == "color"]
    out = []
    for a in colors:
        for b in colors:
            ka, kb = a.name.rsplit(".", 1)[1], b.name.rsplit(".", 1)[1]
            if a.name.startswith("material.") and not b.name.startswith("material.") and ka == kb:
                out.append((a.name, b.name))
    return out
