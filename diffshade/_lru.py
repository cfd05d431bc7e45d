"""Caches of concrete arrays kept least recently used first out, bounded in bytes: the
rasterized meshes by camera (``_render``) and a fit's covered pixels by camera
(``_fit``)."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any

import jax


def lookup(cache: dict, key: Hashable | None, make: Callable[[], Any], budget: int) -> Any:
    """``cache[key]``'s value, made by ``make()`` where it is missing (``key`` None: made,
    not kept). Entries are ``(value, bytes)``, the most recently used last; a new entry
    drops the least recently used while all of them would hold more than ``budget``
    bytes, but never itself."""
    if key is None:
        return make()
    entry = cache.pop(key, None)
    if entry is None:
        value = make()
        entry = (value, sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(value)))
        while cache and sum(e[1] for e in cache.values()) + entry[1] > budget:
            cache.pop(next(iter(cache)))
    cache[key] = entry
    return entry[0]
