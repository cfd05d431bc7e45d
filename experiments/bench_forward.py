"""How fast is diffshade's forward model, against NumPy and against a memory copy?

Question: the jitted float32 render of a 512x512 analytic sphere with one
directional and one attenuated positional light, against a straightforward NumPy
implementation of the same equation (experiments/numpy_reference.py); the value
and gradient of an L2 image loss with respect to the material, against the
forward time; both against a plain copy of the image's bytes. Medians of
repeated runs after warm-up (the best of ``--rounds`` alternating runs), compile time
apart. Each configuration of XLA flags
runs in its own process (XLA reads them once, at start-up): diffshade's
``CPU_FLAGS`` and XLA's defaults.

Run: ``python experiments/bench_forward.py [--size 512] [--repeat 30] [--out FILE.json]``.
The README's forward table is written from experiments/results/bench_forward.json by
experiments/readme_tables.py.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import hardware, median_time, versions, write_json  # noqa: E402


def scene_for(size: int):
    import diffshade as ds  # noqa: PLC0415

    lights = [
        ds.Light(position=(1.0, 1.0, 1.0, 0.0)),
        ds.Light(
            position=(2.0, 1.0, 3.0, 1.0),
            diffuse=(0.5, 0.4, 0.3),
            specular=(1.0, 1.0, 1.0),
            linear_attenuation=0.1,
            quadratic_attenuation=0.05,
        ),
    ]
    m = ds.Material(diffuse=(0.5, 0.5, 0.5), specular=(1.0, 1.0, 1.0), shininess=25.0)
    return ds.Scene(viewport=ds.Viewport(size, size), lights=lights, material=m)


def numpy_args(scene, dtype):
    import numpy as np  # noqa: PLC0415

    def c(v):
        return np.asarray(v, dtype=dtype)

    m = scene.material
    material = {k: c(getattr(m, k)) for k in m.colors} | {"shininess": float(m.shininess)}
    lights = [
        dict(
            position=c(light.position),
            ambient=c(light.ambient),
            diffuse=c(light.diffuse),
            specular=c(light.specular),
            kc=float(light.constant_attenuation),
            kl=float(light.linear_attenuation),
            kq=float(light.quadratic_attenuation),
        )
        for light in scene.lights
    ]
    p = scene.projection
    ortho = (float(p.left), float(p.right), float(p.bottom), float(p.top))
    return ortho, material, lights, c(scene.light_model.ambient)


def measure(size: int, repeat: int) -> dict:
    """All timings of one process (one set of XLA flags)."""
    import equinox as eqx  # noqa: PLC0415
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    sys.path.insert(0, str(HERE))
    import numpy_reference  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = scene_for(size)
    t = time.perf_counter()
    image = jax.block_until_ready(ds.render(scene))
    compile_render = time.perf_counter() - t
    out: dict = {"compile_render_s": compile_render}
    out["render_s"] = median_time(lambda: jax.block_until_ready(ds.render(scene)), repeat)
    frags = ds.fragments(scene)
    out["shade_s"] = median_time(lambda: jax.block_until_ready(ds.shade(scene, frags)), repeat)
    out["fragments_s"] = median_time(
        lambda: jax.block_until_ready(eqx.filter_jit(ds.fragments)(scene)), repeat
    )

    target = image * 0.9

    def loss(material, s):
        s = eqx.tree_at(lambda t: t.material, s, material)
        return jnp.mean((ds.render(s) - target) ** 2)

    vg = eqx.filter_jit(eqx.filter_value_and_grad(loss))
    t = time.perf_counter()
    jax.block_until_ready(vg(scene.material, scene))
    out["compile_value_and_grad_s"] = time.perf_counter() - t
    out["value_and_grad_s"] = median_time(
        lambda: jax.block_until_ready(vg(scene.material, scene)), repeat
    )

    def loss_frags(material, s, fr):
        s = eqx.tree_at(lambda t: t.material, s, material)
        return jnp.mean((ds.shade(s, fr) - target) ** 2)

    vgf = eqx.filter_jit(eqx.filter_value_and_grad(loss_frags))
    out["value_and_grad_shade_s"] = median_time(
        lambda: jax.block_until_ready(vgf(scene.material, scene, frags)), repeat
    )

    # A plain copy of the image's bytes: the memory-bandwidth floor of any render.
    x = jnp.ones((size, size, 3), jnp.float32)
    copy = jax.jit(lambda a: a + 1)  # one read and one write of every byte
    out["jax_copy_s"] = median_time(lambda: jax.block_until_ready(copy(x)), repeat)
    xa = np.ones((size, size, 3), np.float32)
    ya = np.empty_like(xa)
    out["numpy_copy_s"] = median_time(lambda: np.copyto(ya, xa), repeat)

    out.update(measure_mesh(repeat))

    for name, dtype in (("numpy64", np.float64), ("numpy32", np.float32)):
        ortho, material, lights, ga = numpy_args(scene, dtype)

        def ref(material=material, lights=lights, ortho=ortho, ga=ga):
            return numpy_reference.render(size, size, ortho, 1.0, material, lights, ga)

        out[f"{name}_s"] = median_time(ref, max(3, repeat // 5))
        err = float(np.abs(np.asarray(image, np.float64) - ref()).max())
        out[f"{name}_max_abs_difference"] = err
    return out


def measure_mesh(repeat: int) -> dict:
    """The lecture's frame (glutSolidSphere(1, 20, 16), smooth, 500x500): diffshade's
    shading stage on fragments computed once, against Mesa llvmpipe drawing the same
    frame in a loop (glClear + draw + glFinish per frame)."""
    import jax  # noqa: PLC0415

    import diffshade as ds  # noqa: PLC0415

    scene = ds.lecture_scene()
    out: dict = {}
    t = time.perf_counter()
    frags = jax.block_until_ready(ds.fragments(scene))
    out["mesh_fragments_first_s"] = time.perf_counter() - t
    # ds.fragments keeps rasterized meshes by camera; time the rasterization itself.
    from diffshade._geometry import mesh_fragments  # noqa: PLC0415

    out["mesh_fragments_s"] = median_time(
        lambda: jax.block_until_ready(mesh_fragments(scene)), max(3, repeat // 5)
    )
    out["mesh_fragments_cached_s"] = median_time(
        lambda: jax.block_until_ready(ds.fragments(scene)), max(3, repeat // 5)
    )
    covered = frags.compact()
    t = time.perf_counter()
    jax.block_until_ready(ds.shade(scene, covered))
    out["compile_mesh_shade_s"] = time.perf_counter() - t
    out["mesh_shade_s"] = median_time(
        lambda: jax.block_until_ready(ds.shade(scene, covered)), repeat
    )
    out["mesh_shade_full_frame_s"] = median_time(
        lambda: jax.block_until_ready(ds.shade(scene, frags)), repeat
    )
    try:
        sys.path.insert(0, str(HERE.parent))
        from tests.gl import reference  # noqa: PLC0415

        ok, why = reference.gl_available()
        if ok:
            mesh = scene.geometry.mesh()
            out["mesa_frame_s"] = reference.time_frames(
                ds.scene_to_dict(scene),
                mesh.vertices,
                mesh.normals,
                mesh.triangles,
                max(50, 3 * repeat),
            )
            out["mesa_renderer"] = reference._context().renderer
        else:
            out["mesa_unavailable"] = why
    except ImportError as e:
        out["mesa_unavailable"] = str(e)
    return out


def run_child(flags: str, size: int, repeat: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = flags
    env["DIFFSHADE_BENCH_CHILD"] = "1"
    cmd = [sys.executable, __file__, "--size", str(size), "--repeat", str(repeat), "--child"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit(f"benchmark child failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def report(results: dict, size: int) -> None:
    print(
        f"diffshade forward benchmark, {size}x{size} analytic sphere, 1 directional + 1 "
        "attenuated positional light, float32 (medians)"
    )
    for label, r in results.items():
        ms = {k: 1e3 * v for k, v in r.items() if k.endswith("_s")}
        print(f"\n[{label}]")
        print(
            f"  render (fragments + shading)      {ms['render_s']:8.3f} ms   "
            f"(compile {r['compile_render_s']:.2f} s)"
        )
        print(f"    shading on cached fragments     {ms['shade_s']:8.3f} ms")
        print(f"    fragments alone                 {ms['fragments_s']:8.3f} ms")
        print(
            f"  NumPy float64 / float32           {ms['numpy64_s']:8.1f} / {ms['numpy32_s']:.1f} ms"
        )
        print(
            f"  speed-up over NumPy float64       {r['numpy64_s'] / r['render_s']:8.1f}x   "
            f"(over float32 NumPy {r['numpy32_s'] / r['render_s']:.1f}x)"
        )
        print(
            f"  value+grad of L2 loss (material)  {ms['value_and_grad_s']:8.3f} ms   = "
            f"{r['value_and_grad_s'] / r['render_s']:.2f}x the render"
        )
        print(
            f"    on cached fragments             {ms['value_and_grad_shade_s']:8.3f} ms   = "
            f"{r['value_and_grad_shade_s'] / r['shade_s']:.2f}x the shading"
        )
        print(
            f"  copy of the image's bytes (JAX)   {ms['jax_copy_s']:8.3f} ms   render = "
            f"{r['render_s'] / r['jax_copy_s']:.1f}x a copy (NumPy copy "
            f"{ms['numpy_copy_s']:.3f} ms)"
        )
        print(f"  max |diffshade - NumPy float64|   {r['numpy64_max_abs_difference']:.2e}")
        print("  lecture frame, glutSolidSphere(1, 20, 16), smooth, 500x500:")
        print(
            f"    diffshade shading, fragments cached   {ms['mesh_shade_s']:8.3f} ms   (full-frame "
            f"fragments {ms['mesh_shade_full_frame_s']:.3f} ms; compile "
            f"{r['compile_mesh_shade_s']:.2f} s)"
        )
        print(
            f"    one-off fragments (rasterization)     {ms['mesh_fragments_s']:8.1f} ms   (first "
            f"call with compilation {r['mesh_fragments_first_s']:.2f} s)"
        )
        if "mesh_fragments_cached_s" in ms:
            print(
                f"    ds.fragments again, same camera       "
                f"{ms['mesh_fragments_cached_s']:8.3f} ms   (kept from the first call)"
            )
        if "mesa_frame_s" in r:
            print(
                f"    Mesa llvmpipe per frame               {ms['mesa_frame_s']:8.3f} ms   "
                f"-> diffshade/Mesa = {r['mesh_shade_s'] / r['mesa_frame_s']:.2f}"
            )
        else:
            print(f"    Mesa: not measured ({r['mesa_unavailable']})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--rounds", type=int, default=2, help="runs of each configuration")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(measure(args.size, args.repeat)))
        return
    sys.path.insert(0, str(HERE.parent))
    from jax._src.lib import version as jaxlib  # noqa: PLC0415

    from diffshade._xla import known_flags  # noqa: PLC0415

    # Alternate the configurations (A B A B) and keep each timing's best median, so that
    # a burst of load from elsewhere on the machine does not decide the comparison.
    # The flags ds.set_cpu_flags() adds: those of CPU_FLAGS this jaxlib knows.
    flags = " ".join(known_flags(jaxlib))
    configs = {"diffshade CPU_FLAGS": flags, "XLA default flags": ""}
    results: dict = {}
    for _ in range(args.rounds):
        for label, flags in configs.items():
            r = run_child(flags, args.size, args.repeat)
            best = results.setdefault(label, r)
            for k, v in r.items():
                if k.endswith("_s") and isinstance(v, float):
                    best[k] = min(best[k], v)
    report(results, args.size)
    if args.out:
        # Each configuration ran with its own XLA_FLAGS (in "xla_flags"), not this process's.
        meta = {"hardware": hardware(), "versions": versions(), "xla_flags": configs}
        write_json(args.out, {**meta, "size": args.size, "results": results})


if __name__ == "__main__":
    main()
