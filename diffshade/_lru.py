"""Caches kept least recently used first out, bounded in bytes or in entries: the
rasterized meshes by camera (``_render``), a fit's covered pixels by camera (``_fit``),
and the jitted programs and key descriptions by argument structure (``_export``). And
what is made of an object while it lives (:func:`while_alive`): an argument's split
(``_export``), a scene's form for a fit (``_fit``)."""

from __future__ import annotations

import contextlib
import math
import weakref
from collections.abc import Callable, Hashable
from typing import Any

import jax

from ._scene import _is_concrete


def lookup(
    cache: dict,
    key: Hashable | None,
    make: Callable[[], Any],
    budget: float = math.inf,
    entries: int | None = None,
) -> Any:
    """``cache[key]``'s value, made by ``make()`` where it is missing (``key`` None, or a
    value holding tracers: made, not kept). Entries are ``(value, bytes)``, the most
    recently used last; a new entry drops the least recently used while all of them
    would hold more than ``budget`` bytes, or number more than ``entries``, but never
    itself. (Another thread may have dropped one already: it is not dropped twice.)"""
    if key is None:
        return make()
    entry = cache.pop(key, None)
    if entry is None:
        value = make()
        if not all(_is_concrete(x) for x in jax.tree.leaves(value)):
            return value  # made under a transformation (from concrete inputs): not kept
        entry = (value, sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(value)))
        limit = math.inf if entries is None else entries - 1
        while cache and (
            sum(e[1] for e in cache.values()) + entry[1] > budget or len(cache) > limit
        ):
            with contextlib.suppress(KeyError, StopIteration, RuntimeError):
                del cache[next(iter(cache))]
    cache[key] = entry
    return entry[0]


def while_alive(
    cache: dict,
    obj: Any,
    tag: Hashable,
    make: Callable[[], Any],
    keep: Callable[[Any], bool] = lambda value: True,
) -> Any:
    """``make()``'s value for ``obj`` and ``tag``, kept in ``cache`` while ``obj`` lives
    (by its id, a weak reference removing the entry when it goes) where ``keep(value)``.
    Only for what does not change while ``obj`` lives (an equinox module is frozen, but
    a NumPy array among its leaves can change in place)."""
    key = (id(obj), tag)
    entry = cache.get(key)
    if entry is not None and entry[0]() is obj:
        return entry[1]
    value = make()
    if not keep(value):
        return value

    def gone(ref: weakref.ref, key: tuple = key) -> None:
        if cache.get(key, (None,))[0] is ref:
            del cache[key]

    cache[key] = (weakref.ref(obj, gone), value)
    return value
