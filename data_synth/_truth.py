"""Ground truth in the names ``diffshade fit`` uses for free parameters.

``material.{ambient,diffuse,specular,emission,shininess}``,
``lights[i].{ambient,diffuse,specular,position,constant_attenuation,
linear_attenuation,quadratic_attenuation,spot_exponent}`` and ``light_model.ambient``.
Colors are RGB lists of 3 (alpha is not a parameter), positions xyz lists (w is
fixed), everything else a number. Values are read from the scene itself, so they
are exactly the numbers that made the image.
"""

from __future__ import annotations

from typing import Any

import diffshade as ds
from diffshade._params import COLORS, LIGHT_KEYS, MATERIAL_KEYS, parse

VECTOR_KEYS = (*COLORS, "position")


def _value(key: str, v: Any) -> Any:
    if key in VECTOR_KEYS:
        return [float(c) for c in v[:3]]
    return float(v)


def truth_of(scene: ds.Scene) -> dict[str, Any]:
    """Every fit parameter of ``scene``, name -> value, in a fixed order."""
    d = ds.scene_to_dict(scene)
    out: dict[str, Any] = {}
    for key in MATERIAL_KEYS:
        out[f"material.{key}"] = _value(key, d["material"][key])
    for i, light in enumerate(d["lights"]):
        for key in LIGHT_KEYS:
            out[f"lights[{i}].{key}"] = _value(key, light[key])
    out["light_model.ambient"] = _value("ambient", d["light_model"]["ambient"])
    return out


def shared_truth(truths: list[dict[str, Any]]) -> dict[str, Any]:
    """The parameters whose values agree across all views (what a multi-view fit shares)."""
    first = truths[0]
    return {k: v for k, v in first.items() if all(t.get(k) == v for t in truths[1:])}


def _slot(d: dict, name: str) -> tuple[dict, str]:
    """The JSON object that holds parameter ``name`` and its key there."""
    parsed = parse(name)
    if parsed is None:
        raise ValueError(
            f"truth: {name!r} is not a parameter name (material.KEY, lights[i].KEY or "
            "light_model.ambient)"
        )
    head, index, key = parsed
    if head == "material":
        allowed, owner = MATERIAL_KEYS, d["material"]
    elif head == "light_model":
        allowed, owner = ("ambient",), d["light_model"]
    else:
        i = int(index)
        if i >= len(d["lights"]):
            raise ValueError(
                f"truth: {name!r} names light {i}, but the scene has only {len(d['lights'])} lights"
            )
        allowed, owner = LIGHT_KEYS, d["lights"][i]
    if key not in allowed:
        raise ValueError(f"truth: {name!r}: {key!r} is not one of {', '.join(allowed)}")
    return owner, key


def _put(owner: dict, key: str, value: Any, name: str) -> None:
    if key not in VECTOR_KEYS:
        owner[key] = float(value)
        return
    v = [float(c) for c in value]
    if len(v) != 3:
        raise ValueError(f"truth: {name} takes 3 numbers, got {len(v)}")
    owner[key] = v + list(owner[key][3:])  # alpha (colors) and w (position) stay


def with_truth(scene: ds.Scene, truth: dict[str, Any]) -> ds.Scene:
    """``scene`` with the parameters of ``truth`` set (in ``scene``'s float precision); a
    mesh keeps the folder its relative path is resolved against."""
    d = ds.scene_to_dict(scene)
    for name, value in truth.items():
        owner, key = _slot(d, name)
        _put(owner, key, value, name)
    base = getattr(scene.geometry, "base", None)
    return ds.cast(ds.scene_from_dict(d, base=base), scene.dtype)
