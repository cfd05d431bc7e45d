"""Targets from an independent renderer: Mitsuba 3's ``scalar_rgb`` variant.

A sphere of radius 1 at the origin seen by an orthographic sensor on +z (up +y) whose
square spans ``[-extent, extent]`` (diffshade's ``glOrtho``), lit by a directional
emitter along minus the GL light's xyz, with the ``direct`` integrator. With one
stratified sample per pixel and no jitter it samples the pixel centres, as diffshade
does, and renders deterministically; more samples per pixel with jitter antialias.
"""

from __future__ import annotations

import numpy as np


def available() -> bool:
    try:
        import mitsuba as mi

        mi.set_variant("scalar_rgb")
    except Exception:  # noqa: BLE001 - any failure to load means: not here
        return False
    return True


def render(
    bsdf: dict,
    *,
    size: int = 64,
    extent: float = 1.5,
    light: tuple[float, float, float] = (1.0, 1.0, 1.0),
    irradiance: float = 1.0,
    samples: int = 1,
    jitter: bool = False,
) -> np.ndarray:
    """An ``(size, size, 3)`` linear RGB image of the sphere with ``bsdf`` (a Mitsuba
    dict), row 0 at the top."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    T = mi.ScalarTransform4f
    d = -np.asarray(light, float)
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct"},
            "sensor": {
                "type": "orthographic",
                "to_world": T().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0])
                @ T().scale([extent, extent, 1.0]),
                "film": {
                    "type": "hdrfilm",
                    "width": size,
                    "height": size,
                    "rfilter": {"type": "box"},
                    "sample_border": False,
                    "pixel_format": "rgb",
                },
                "sampler": {"type": "stratified", "sample_count": samples, "jitter": jitter},
            },
            "emitter": {
                "type": "directional",
                "direction": (d / np.linalg.norm(d)).tolist(),
                "irradiance": {"type": "rgb", "value": [irradiance] * 3},
            },
            "sphere": {"type": "sphere", "radius": 1.0, "bsdf": bsdf},
        }
    )
    return np.asarray(mi.render(scene, spp=samples), dtype=np.float64)
