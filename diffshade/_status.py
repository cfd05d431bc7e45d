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
    in :data:`RESULTS`: what a vmapped solve hands back per item."""
    if not isinstance(result, RESULTS.successful.__class__) or result._enumeration is not RESULTS:
        result = RESULTS.promote(result)
    return result._value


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
