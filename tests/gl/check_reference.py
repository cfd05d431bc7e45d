"""Check the real-OpenGL reference against itself and against freeglut, and print
a report: ``python tests/gl/check_reference.py [WORKDIR]``.

It builds and runs the lecture's program (clicks "LLL" and "MR"), captures
freeglut's glutSolidSphere(1, 20, 16) (interception and feedback), compares the
numpy re-implementation with the capture, renders the numpy sphere with
``render_gl`` in several scenes and compares each with the replayed freeglut
arrays, the lecture frames and the real freeglut GL_FLAT frame, checks the
provoking vertex, float output and clamping, the EGL backend (in a subprocess),
and times ``time_frames`` on the lecture scene. Exit status 1 if a check fails.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import reference as R  # noqa: E402, I001  (sets PYOPENGL_PLATFORM before OpenGL)
import numpy as np  # noqa: E402, I001

FAILURES: list[str] = []


def check(ok: bool, what: str) -> None:
    print(("ok   " if ok else "FAIL ") + what)
    if not ok:
        FAILURES.append(what)


def diff(a: np.ndarray, b: np.ndarray) -> tuple[int, float]:
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return int(np.count_nonzero(d.max(axis=-1))), float(d.max()) if d.size else 0.0


def lecture_scene(diffuse=(0.5, 0.5, 0.5, 1.0), **extra) -> dict:
    s = {
        "viewport": {"width": 500, "height": 500},
        "projection": {
            "type": "ortho", "left": -1.5, "right": 1.5, "bottom": -1.5, "top": 1.5,
            "near": -10.0, "far": 10.0,
        },
        "lights": [{"position": [1.0, 1.0, 1.0, 0.0]}],
        "material": {"diffuse": list(diffuse), "specular": [1.0, 1.0, 1.0, 1.0], "shininess": 25.0},
    }  # fmt: skip
    s.update(extra)
    return s


def rot(axis: str, deg: float) -> list[list[float]]:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    m = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m.tolist()


def main() -> int:
    workdir = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="gl_"))
    workdir.mkdir(parents=True, exist_ok=True)
    ok, why = R.gl_available()
    print("gl_available:", ok, why)
    ok2, why2 = R.glut_available()
    print("glut_available:", ok2, why2)
    if not (ok and ok2):
        return 1

    # ---- freeglut's sphere: capture vs numpy re-implementation
    cap = R.capture_glut_sphere(1.0, 20, 16, workdir, flat_frame=True)
    v, n, strips = R.glut_sphere(1.0, 20, 16)
    check(
        np.array_equal(v, cap["vertices"]) and np.array_equal(n, cap["normals"]),
        f"numpy glut_sphere(1, 20, 16) arrays bit-identical to freeglut's ({len(v)} vertices)",
    )
    same_draws = len(strips) == len(cap["draws"]) and all(
        m == "TRIANGLE_STRIP" and np.array_equal(s, idx)
        for s, (m, idx) in zip(strips, cap["draws"], strict=True)
    )
    check(
        same_draws,
        f"numpy strips == freeglut's {len(cap['draws'])} glDrawElements(GL_TRIANGLE_STRIP) calls",
    )
    tris = R.strips_to_triangles(strips)
    check(
        np.array_equal(tris, cap["feedback_triangles"]),
        f"strips_to_triangles == GL feedback triangles and vertex order ({len(tris)} triangles)",
    )
    degenerate = int(sum(len(set(t)) < 3 for t in tris.tolist()))
    print(
        f"     degenerate triangles: {degenerate}; feedback max position error "
        f"{cap['feedback_max_position_error']:.3g}, max normal error "
        f"{cap['feedback_max_normal_error']:.3g}"
    )
    for r, sl, st in ((2.5, 7, 5), (0.3, 3, 2), (1.0, 32, 24)):
        c2 = R.capture_glut_sphere(r, sl, st, workdir)
        v2, n2, s2 = R.glut_sphere(r, sl, st)
        same = (
            np.array_equal(v2, c2["vertices"])
            and np.array_equal(n2, c2["normals"])
            and all(np.array_equal(a, b) for a, (_, b) in zip(s2, c2["draws"], strict=True))
            and np.array_equal(R.strips_to_triangles(s2), c2["feedback_triangles"])
        )
        check(same, f"numpy glut_sphere({r}, {sl}, {st}) == freeglut capture")

    # ---- the lecture program vs render_gl of the numpy sphere
    results = {}
    for clicks in ("LLL", "MR"):
        frames, info = R.run_lecture(clicks, workdir)
        print(
            f"     lecture {clicks}: {info['GL_RENDERER']} / {info['GL_VERSION']}; "
            f"diffuse per frame {info['diffuse']}"
        )
        for k, (frame, dm) in enumerate(zip(frames, info["diffuse"], strict=True)):
            img, ginfo = R.render_gl(lecture_scene(dm), v, n, tris)
            cnt, mx = diff(img, frame)
            check(
                cnt == 0,
                f"lecture {clicks} frame {k} (diffuse {dm[:3]}) == render_gl: "
                f"{cnt} px differ, max {mx:g}",
            )
        white, _ = R.render_gl(lecture_scene((1, 1, 1, 1)), v, n, tris)
        cnt, _ = diff(white, frames[0])
        check(
            cnt > 0,
            f"lecture frame 0 differs from a diffuse-1.0 render ({cnt} px): "
            "Mesa uses 0.5 until the first glColor",
        )
        results[clicks] = frames
    print(
        "     lecture frame 0 center pixel",
        results["LLL"][0][250, 250].tolist(),
        "render_gl info",
        json.dumps(ginfo),
    )

    # ---- flat: real freeglut GL_FLAT frame vs render_gl flat (provoking vertex)
    flat, _ = R.render_gl(lecture_scene(shade_model="flat"), v, n, tris)
    cnt, mx = diff(flat, cap["flat_frame"])
    check(cnt == 0, f"freeglut GL_FLAT frame == render_gl flat: {cnt} px differ, max {mx:g}")
    first = tris[:, [1, 2, 0]]  # same triangles, a different vertex last
    flat_rot, _ = R.render_gl(lecture_scene(shade_model="flat"), v, n, first)
    cnt, _ = diff(flat_rot, cap["flat_frame"])
    check(cnt > 0, f"rotating each triangle's vertices changes the flat frame ({cnt} px)")
    tv = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0, 0.5, 0]], float)
    tn = np.array([[0, 0.98, 0.2], [0, 0.866, 0.5], [0, 0.6, 0.8]], float)
    one = {
        "viewport": {"width": 8, "height": 8},
        "shade_model": "flat",
        "lights": [{"position": [0, 0, 1, 0]}],
        "light_model": {"ambient": [0, 0, 0, 1]},
        "material": {"ambient": [0, 0, 0, 1], "diffuse": [1, 1, 1, 1]},
    }
    img, _ = R.render_gl(one, tv, tn, [[0, 1, 2]])
    check(img[4, 4].tolist() == [204, 204, 204], f"flat color is the last vertex's: {img[4, 4]}")

    # ---- scenes: render_gl(numpy sphere) vs replayed freeglut arrays
    scenes = {
        "lecture": lecture_scene(),
        "positional+attenuation": lecture_scene(lights=[{
            "position": [0.5, 1.0, 2.0, 1.0], "diffuse": [1.0, 0.9, 0.8],
            "constant_attenuation": 0.5, "linear_attenuation": 0.2,
            "quadratic_attenuation": 0.1}]),
        "spot30": lecture_scene(lights=[{
            "position": [0.0, 0.0, 3.0, 1.0], "spot_direction": [0.1, 0.2, -1.0],
            "spot_cutoff": 30.0, "spot_exponent": 4.0}]),
        "two_side+rotation": lecture_scene(
            modelview=rot("x", 60.0), light_model={"two_side": True, "local_viewer": True},
            back_material={"diffuse": [0.9, 0.2, 0.1], "specular": [0.2, 0.2, 0.2],
                           "shininess": 10}),
        "perspective": lecture_scene(
            projection={"type": "perspective", "fovy": 40.0, "aspect": 1.0, "near": 1.0,
                        "far": 10.0},
            modelview=(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -4.0], [0, 0, 0, 1]])
                       @ np.array(rot("y", 25.0))).tolist(),
            light_model={"color_control": "separate_specular_color"}),
        "frustum+mono": lecture_scene(
            projection={"type": "frustum", "left": -0.5, "right": 0.5, "bottom": -0.4,
                        "top": 0.4, "near": 1.0, "far": 10.0},
            modelview=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -3.0], [0, 0, 0, 1]],
            channels="mono", material={"diffuse": 0.6, "specular": 0.7, "shininess": 40},
            lights=[{"position": [1, 1, 1, 0], "diffuse": 0.9, "specular": 1.0}]),
        "flat": lecture_scene(shade_model="flat"),
        "scaled+normalize": lecture_scene(
            modelview=[[0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 0.5, 0], [0, 0, 0, 1]],
            normalize=True),
        "scaled+rescale": lecture_scene(
            modelview=[[0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 0.5, 0], [0, 0, 0, 1]],
            normalize="rescale"),
    }  # fmt: skip
    for name, sc in scenes.items():
        a, _ = R.render_gl(sc, v, n, tris)
        b, _ = R.render_glut_sphere_gl(sc, 1.0, 20, 16, workdir=workdir)
        cnt, mx = diff(a, b)
        lit = int(np.count_nonzero(a.max(axis=-1)))
        check(
            cnt == 0 and lit > 1000,
            f"scene {name}: render_gl == freeglut replay ({cnt} px differ, {lit} px lit)",
        )
        if name.endswith("mono"):
            check(
                bool(np.all(a[..., 0] == a[..., 1]) and np.all(a[..., 1] == a[..., 2])),
                "mono renders gray",
            )
    sc_n, sc_r = scenes["scaled+normalize"], scenes["scaled+rescale"]
    a, _ = R.render_gl(sc_n, v, n, tris)
    b, _ = R.render_gl(sc_r, v, n, tris)
    c, _ = R.render_gl({**sc_n, "normalize": False}, v, n, tris)
    print(f"     scaled modelview: normalize vs rescale {diff(a, b)}, vs none {diff(a, c)}")

    # ---- float output, clamping
    hot = lecture_scene(
        lights=[{"position": [1, 1, 1, 0], "diffuse": [3, 3, 3], "specular": [2, 2, 2]}]
    )
    f_un, finfo = R.render_gl({**hot, "clamp": False}, v, n, tris, float_output=True)
    f_cl, _ = R.render_gl(hot, v, n, tris, float_output=True)
    u8, _ = R.render_gl(hot, v, n, tris)
    print(
        f"     float unclamped: dtype {f_un.dtype}, shape {f_un.shape}, max {f_un.max():.4f}, "
        f"framebuffer {finfo['framebuffer']}; clamped max {f_cl.max():.4f}"
    )
    check(f_un.dtype == np.float32 and f_un.max() > 1.5, "unclamped float output exceeds 1")
    check(f_cl.max() <= 1.0, "clamped float output stays <= 1")
    q = np.floor(255 * np.clip(f_cl, 0, 1) + 0.5).astype(np.uint8)
    cnt, mx = diff(q, u8)
    frac = np.abs(255 * f_cl - np.floor(255 * f_cl) - 0.5)[np.abs(q.astype(int) - u8) > 0]
    near_tie = float(frac.max()) if frac.size else 0.0
    check(
        mx <= 1 and near_tie < 1e-3,
        f"round(255 * clamped float) vs 8-bit render: {cnt} px differ by {mx:g}, all at "
        f"255*c within {near_tie:.2g} of a .5 tie",
    )
    f_lec, _ = R.render_gl(lecture_scene(), v, n, tris, float_output=True)
    q = np.floor(255 * np.clip(f_lec, 0, 1) + 0.5).astype(np.uint8)
    cnt, mx = diff(q, results["LLL"][0])
    check(cnt == 0, f"float lecture render rounds to the lecture frame ({cnt} px, max {mx:g})")
    R.FLOAT_TARGET = "osmesa"
    f_os, oinfo = R.render_gl({**hot, "clamp": False}, v, n, tris, float_output=True)
    R.FLOAT_TARGET = "fbo"
    dos = np.abs(f_os.astype(np.float64) - f_un)
    check(
        oinfo["framebuffer"] == "osmesa-float" and dos.max() < 1e-5,
        f"OSMesa float buffer ~ RGBA32F FBO: {np.count_nonzero(dos)} values differ, "
        f"max {dos.max():.2g}",
    )
    with_alpha, _ = R.render_gl(lecture_scene(), v, n, tris, alpha=True)
    check(with_alpha.shape == (500, 500, 4), "alpha=True returns RGBA")
    check(bool(np.all(with_alpha[0, 0] == 0)), "clear color alpha 0 outside the sphere")

    # ---- orientation: row 0 is the top of the image
    top = {
        "viewport": {"width": 10, "height": 10},
        "material": {"emission": [1, 0, 0, 1], "ambient": [0, 0, 0, 1], "diffuse": [0, 0, 0, 1]},
        "light_model": {"ambient": [0, 0, 0, 1]},
    }
    quad_v = np.array([[-1, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 1, 0]], float)
    img, _ = R.render_gl(top, quad_v, np.tile([0, 0, 1.0], (4, 1)), [[0, 1, 2], [0, 2, 3]])
    check(img[0, 5, 0] == 255 and img[9, 5, 0] == 0, "upper half (y > 0) is drawn in rows 0..4")

    # ---- EGL backend, in a subprocess (the platform is fixed per process)
    code = (
        f"import sys, numpy as np; sys.path.insert(0, {str(HERE)!r}); import reference as R;"
        "print(R.gl_available()); v, n, t = R.glut_sphere_mesh(1, 20, 16);"
        f"img, info = R.render_gl({lecture_scene()!r}, v, n, t);"
        f"np.save({str(workdir / 'egl.npy')!r}, img); print(info)"
    )
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    print("     EGL:", (r.stdout + r.stderr).strip().replace("\n", " | ")[:600])
    if r.returncode == 0:
        cnt, mx = diff(np.load(workdir / "egl.npy"), results["LLL"][0])
        check(cnt == 0, f"EGL render == lecture frame 0 ({cnt} px differ, max {mx:g})")
    else:
        check(False, "EGL backend ran")

    # ---- timing
    per = [R.time_frames(lecture_scene(), v, n, tris, 200) for _ in range(3)]
    print(
        f"     time_frames lecture scene 500x500: {min(per) * 1e3:.3f} ms/frame "
        f"(runs: {', '.join(f'{p * 1e3:.3f}' for p in per)})"
    )
    perf = [R.time_frames(lecture_scene(), v, n, tris, 200, float_output=True) for _ in range(3)]
    print(f"     time_frames lecture scene 500x500 float FBO: {min(perf) * 1e3:.3f} ms/frame")

    print(f"\n{len(FAILURES)} failure(s)" + (": " + "; ".join(FAILURES) if FAILURES else ""))
    print("workdir:", workdir)
    return 1 if FAILURES else 0


if __name__ == "__main__":
    sys.exit(main())
