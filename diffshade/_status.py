"""A fit's statuses: optimistix's results, and the cases a fit adds to them."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore
    no_information = (
        "No pixel carries information: every covered pixel is saturated, masked or not "
        "finite in the targets."
    )


def codes(result: Any) -> Any:
    """The integer code of ``result`` (an optimistix or diffshade result, traced or not)
    in :data:`RESULTS`: what a vmapped solve hands back per item. A result of an
    enumeration whose codes RESULTS keeps as they are (optimistix's: RESULTS only adds
    cases after them) is its own code; equinox's promotion would make the table of
    offsets an array eagerly, compiling a program of its own in the first fit."""
    item = RESULTS.successful.__class__
    if not (isinstance(result, item) and _same_codes(result._enumeration)):
        result = RESULTS.promote(result)
    return result._value


@functools.cache
def _same_codes(enumeration: type) -> bool:
    """Whether RESULTS gives each case of ``enumeration`` the code it has there."""
    if enumeration is RESULTS:
        return True
    offsets = RESULTS._base_offsets.get(enumeration)
    return offsets is not None and np.array_equal(offsets, np.arange(len(offsets)))


@functools.cache
def names() -> tuple[str, ...]:
    """Status names by code."""
    out = [""] * len(RESULTS)
    for name, item in RESULTS._name_to_item.items():
        out[int(np.asarray(item._value))] = name
    return tuple(out)


def status_name(result: Any) -> str:
    """A result's (or a code's) name (``successful``, ``nonlinear_max_steps_reached``, ...): only at
    the edge, for reports and JSON."""
    if isinstance(result, int | np.integer) or (
        isinstance(result, np.ndarray) and np.issubdtype(result.dtype, np.integer)
    ):
        return names()[int(result)]
    return names()[int(np.asarray(codes(result)))]
