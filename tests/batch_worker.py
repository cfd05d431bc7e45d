"""Runs a small batch fit in its own process and prints the results as JSON.

Used by tests/test_batch.py: with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
(two host devices, which must be set before JAX starts), and as the two processes of a
``jax.distributed`` run (``--process-id K --num-processes 2 --port P``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FREE = "material.diffuse,material.specular,material.shininess"


def problem():
    """Items 0-4 ordinary; 5 unlit (light behind), 6 all saturated, 7 a NaN target."""
    import numpy as np

    import diffshade as ds

    rng = np.random.default_rng(7)
    n = 8
    truth = np.concatenate(
        [
            rng.uniform(0.2, 0.7, (n, 3)),
            rng.uniform(0.2, 0.5, (n, 3)),
            np.exp(rng.uniform(np.log(5), np.log(60), (n, 1))),
        ],
        axis=1,
    )
    template = ds.Scene(
        viewport=ds.Viewport(32, 32),
        geometry=ds.Sphere(),
        lights=[ds.Light(position=(1, 1, 1, 0))],
        material=ds.Material(diffuse=0.5, specular=0.3, shininess=20.0),
    )
    images = []
    lights = np.tile([1.0, 1.0, 1.0], (n, 1))
    lights[5] = [0.0, 0.0, -1.0]
    for i in range(n):
        m = ds.Material(diffuse=truth[i, :3], specular=truth[i, 3:6], shininess=truth[i, 6])
        s = ds.Scene(
            viewport=template.viewport,
            geometry=ds.Sphere(),
            material=m,
            lights=[ds.Light(position=(*lights[i], 0.0))],
        )
        images.append(np.asarray(ds.render(s)))
    images = np.stack(images)
    images[6] = 1.0
    images[7] = np.nan
    return template, images, truth, lights


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--port", type=int, default=0)
    args = p.parse_args()
    import jax

    if args.process_id is not None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=f"127.0.0.1:{args.port}",
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    jax.config.update("jax_enable_x64", True)
    import diffshade as ds

    template, images, truth, lights = problem()
    r = ds.fit_batch([(template, images)], FREE, overrides={"lights[0].position": lights})
    out = {
        "devices": r.devices,
        "processes": jax.process_count(),
        "values": r.values.tolist(),
        "status": r.status,
        "determined": [it["determined"] for it in r.items],
        "finite": bool(np.isfinite(r.values).all()),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    import numpy as np

    main()
