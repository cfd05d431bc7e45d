"""Pixel parity with real OpenGL: Mesa's llvmpipe against diffshade, scene by scene.

What must hold (issue: meshes and parity):
- coverage identical, apart from silhouette pixels whose centers lie within GL's
  sub-pixel precision (1/256 pixel) of a triangle edge, which are counted and bounded;
- smooth shading: every 8-bit channel of every pixel both cover within 1 level of
  Mesa's; float output within 1e-5 (measured 3.5e-6);
- flat shading: the same, apart from pixels exactly on shared edges (counted, bounded).

Mesa is needed: on a developer's machine these tests skip with the reason; under CI
(``CI=true``) a missing Mesa fails them.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

import diffshade as ds  # noqa: I001
from experiments._common import hardware
from tests.gl import reference as gl  # before anything imports OpenGL (sets the platform)

BLACK = (0.0, 0.0, 0.0, 1.0)
EDGE_TOLERANCE = 1.0 / 128  # a pixel center this close to an edge may go either way
# Pixels that may differ (coverage, or more than 1 level), each within EDGE_TOLERANCE of
# an edge: measured 0 in every scene on Mesa 22.3.6; 2 allow for a tie that another
# CPU's float32 rounding of a window coordinate could decide the other way.
MAX_DIFFERING = 2
FLOAT_TOLERANCE = 1e-5  # float output, measured 3.5e-6 at most (the float32 pipeline)


def _need(ok_reason):
    ok, reason = ok_reason
    if ok:
        return
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        pytest.fail(f"real OpenGL is required under CI: {reason}")
    pytest.skip(f"real OpenGL (Mesa) unavailable: {reason}")


@pytest.fixture(scope="module")
def mesa():
    _need(gl.gl_available())


def translate(x, y, z, rotate_deg=0.0, axis="y", scale=1.0):
    m = np.eye(4)
    t = np.radians(rotate_deg)
    c, s = np.cos(t), np.sin(t)
    if axis == "y":
        m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    else:
        m[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    m[:3, :3] *= scale
    m[:3, 3] = [x, y, z]
    return m.tolist()


def _capsule(tmp_dir):
    import trimesh

    path = tmp_dir / "capsule.obj"
    if not path.exists():
        m = trimesh.creation.capsule(height=1.0, radius=0.6, count=[16, 16])
        m.export(path, include_normals=True)
    return path


GLUT = ds.GlutSphere(1.0, 20, 16)
MAT = ds.Material(diffuse=(0.6, 0.45, 0.3), specular=(0.9, 0.9, 0.9), shininess=30.0)


def scenes(tmp_dir):
    """The parity scenes: name -> Scene (shade model "smooth" or "flat")."""
    v = ds.Viewport(160, 160)
    return {
        "lecture": ds.lecture_scene(),
        "positional_attenuation": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            lights=[
                ds.Light(
                    position=(1.5, 1.0, 2.0, 1.0),
                    linear_attenuation=0.3,
                    quadratic_attenuation=0.1,
                    ambient=(0.1, 0.1, 0.1),
                )
            ],
        ),
        "spotlight_edge": ds.Scene(
            viewport=v,
            geometry=ds.GlutSphere(1.0, 40, 32),
            material=MAT,
            lights=[
                ds.Light(
                    position=(0.3, 0.2, 4.0, 1.0),
                    spot_direction=(-0.1, 0.05, -1.0),
                    spot_cutoff=11.0,
                    spot_exponent=3.0,
                )
            ],
        ),
        "three_colored_lights": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            lights=[
                ds.Light(position=(1, 0.5, 1, 0), diffuse=(1, 0.2, 0.2), specular=(1, 0, 0)),
                ds.Light(position=(-1, 0.5, 1, 0), diffuse=(0.2, 1, 0.2), specular=(0, 1, 0)),
                ds.Light(
                    position=(0, -2, 2, 1),
                    diffuse=(0.2, 0.3, 1),
                    specular=(0, 0, 1),
                    linear_attenuation=0.2,
                ),
            ],
        ),
        "local_viewer_moved": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            modelview=translate(0.6, -0.4, -4.0),
            projection=ds.Perspective(45.0, 1.0, 1.0, 20.0),
            light_model=ds.LightModel(local_viewer=True),
            lights=[ds.Light(position=(2, 2, 1, 1))],
        ),
        "two_sided_clipped": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            back_material=ds.Material(diffuse=(0.2, 0.7, 0.3), specular=BLACK),
            projection=ds.Ortho(-1.5, 1.5, -1.5, 1.5, -0.45, 10.0),
            light_model=ds.LightModel(two_side=True),
            lights=[ds.Light(position=(0.3, 0.4, 1.0, 0.0))],
        ),
        "one_sided_clipped": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            projection=ds.Ortho(-1.5, 1.5, -1.5, 1.5, -0.45, 10.0),
            lights=[ds.Light(position=(0.3, 0.4, 1.0, 0.0))],
        ),
        "flat": ds.lecture_scene(shade_model="flat", viewport=v),
        "flat_icosphere": ds.Scene(
            viewport=v,
            shade_model="flat",
            geometry=ds.Icosphere(1.0, 2),
            material=MAT,
            modelview=translate(0, 0, 0, 20.0),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
        "perspective": ds.Scene(
            viewport=ds.Viewport(200, 150),
            geometry=GLUT,
            material=MAT,
            modelview=translate(0.0, 0.0, -5.0, 30.0, "x"),
            projection=ds.Perspective(35.0, 200 / 150, 2.0, 12.0),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
        "frustum_separate_specular": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            modelview=translate(0, 0, -4.0),
            projection=ds.Frustum(-0.5, 0.6, -0.55, 0.5, 1.5, 10.0),
            light_model=ds.LightModel(color_control="separate_specular_color"),
            lights=[ds.Light(position=(1, 1, 1, 0), diffuse=(1.5, 1.5, 1.5))],
        ),
        "icosphere": ds.Scene(
            viewport=v,
            geometry=ds.Icosphere(1.0, 3),
            material=MAT,
            modelview=translate(0, 0, 0, 25.0),
            lights=[ds.Light(position=(0.5, 1, 1, 0))],
        ),
        "uv_sphere": ds.Scene(
            viewport=v,
            geometry=ds.UVSphere(1.0, (12, 18)),
            material=MAT,
            lights=[ds.Light(position=(0.5, 1, 1, 0))],
        ),
        "loaded_mesh": ds.Scene(
            viewport=v,
            geometry=ds.Mesh(str(_capsule(tmp_dir))),
            material=MAT,
            modelview=translate(0, 0, 0, 35.0, "x"),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
        "mono_gray": ds.Scene(
            viewport=v,
            geometry=GLUT,
            channels="mono",
            material=ds.Material(diffuse=0.55, specular=0.8, ambient=0.3, shininess=12.0),
            light_model=ds.LightModel(ambient=0.15),
            lights=[
                ds.Light(position=(1, 1, 2, 1), diffuse=0.9, specular=1.0, linear_attenuation=0.1)
            ],
        ),
        "scaled_normalize": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            normalize=True,
            modelview=translate(0, 0, 0, 0.0, scale=0.7),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
        "scaled_rescale": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            normalize="rescale",
            modelview=translate(0, 0, 0, 0.0, scale=1.3),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
        "scaled_unnormalized": ds.Scene(
            viewport=v,
            geometry=GLUT,
            material=MAT,
            modelview=translate(0, 0, 0, 0.0, scale=0.8),
            lights=[ds.Light(position=(1, 1, 1, 0))],
        ),
    }


def _window(scene):
    import jax.numpy as jnp

    from diffshade._geometry import apply3, window_coordinates

    mesh = scene.geometry.mesh()
    mv = jnp.asarray(scene.modelview, jnp.float64)
    v = ds.Vec3.of(jnp.asarray(mesh.vertices.T))
    P = apply3(mv[:3, :3], v) + ds.Vec3(mv[0, 3], mv[1, 3], mv[2, 3])
    return np.asarray(window_coordinates(scene, P)[0], np.float64)


def _clip_distance(scene, frags, pixels):
    """Distance (pixels) from each pixel center to the line where the triangle it sees
    (in diffshade) crosses the near or far clip plane (window depth 0 or 1)."""
    win = _window(scene)
    out = np.full(len(pixels), np.inf)
    if not isinstance(frags, ds.MeshFragments):
        return out
    h = scene.viewport.height
    rows, cols = np.divmod(pixels, scene.viewport.width)
    for k, p in enumerate(pixels):
        if not bool(frags.covered[p]):
            continue
        a, b, c = (win[int(frags.vertex[i][p])] for i in range(3))
        n = np.cross(b - a, c - a)  # plane z = z0 + gx x + gy y
        if n[2] == 0:
            continue
        gx, gy = -n[0] / n[2], -n[1] / n[2]
        x, y = cols[k] + 0.5, h - rows[k] - 0.5
        z = a[2] + gx * (x - a[0]) + gy * (y - a[1])
        g = np.hypot(gx, gy)
        if g > 0:
            out[k] = min(abs(z) / g, abs(z - 1) / g)
    return out


def _edge_distance(scene, pixels):
    """Distance (pixels) from each pixel center to the nearest projected triangle edge."""
    h = scene.viewport.height
    rows, cols = np.divmod(pixels, scene.viewport.width)
    return _point_edge_distance(scene, np.stack([cols + 0.5, h - rows - 0.5], -1))


def _point_edge_distance(scene, c):
    """Distance (pixels) from each window point ``c`` (``(N, 2)``, y up) to the nearest
    projected triangle edge."""
    mesh = scene.geometry.mesh()
    win = _window(scene)[:, :2]
    tri = mesh.triangles
    best = np.full(len(c), np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = win[tri[:, i]], win[tri[:, j]]
        ab = b - a
        L2 = np.maximum(np.sum(ab * ab, -1), 1e-30)
        for k in range(len(c)):
            t = np.clip(np.sum((c[k] - a) * ab, -1) / L2, 0, 1)
            d = np.linalg.norm(a + t[:, None] * ab - c[k], axis=-1)
            best[k] = min(best[k], d.min())
    return best


def compare(scene, record_property, float_output=False):
    """Render with Mesa and diffshade; assert coverage and color parity; return stats."""
    mesh = scene.geometry.mesh()
    d = ds.scene_to_dict(scene)
    img_gl, info = gl.render_gl(
        d, mesh.vertices, mesh.normals, mesh.triangles, float_output=float_output, alpha=True
    )
    record_property("GL_RENDERER", info["GL_RENDERER"])
    record_property("GL_VERSION", info["GL_VERSION"])
    assert "Mesa" in info["GL_VERSION"]
    frags = ds.fragments(scene)
    ours = np.asarray(ds.shade(scene, frags), np.float64)
    cov = np.asarray(frags.covered).reshape(ours.shape[:2])
    cov_gl = img_gl[..., 3] > 0
    n_cov = int(cov_gl.sum())
    assert n_cov > 100
    differ = np.flatnonzero((cov != cov_gl).reshape(-1))
    dist = _edge_distance(scene, differ) if len(differ) else np.zeros(0)
    stats = {
        "covered": n_cov,
        "coverage_differs": len(differ),
        "max_edge_distance": float(dist.max()) if len(dist) else 0.0,
    }
    assert np.all(dist <= EDGE_TOLERANCE), (
        f"coverage differs {dist.max():.4f} px from any edge (allowed {EDGE_TOLERANCE})"
    )
    assert len(differ) <= MAX_DIFFERING, stats
    both = cov & cov_gl
    c = 1 if scene.channels == "mono" else 3
    if float_output:
        err = np.abs(ours[..., :c] - img_gl[..., :c].astype(np.float64))[both]
        stats["max_float_error"] = float(err.max())
        assert err.max() <= FLOAT_TOLERANCE, stats
        return stats
    level = np.abs(ds.to_8bit(ours[..., :c]).astype(int) - img_gl[..., :c].astype(int))[both]
    bad = level.max(-1) > 1
    stats["max_level_difference"] = int(level.max())
    stats["pixels_over_1_level"] = int(bad.sum())
    where = np.flatnonzero(both.reshape(-1))[bad]
    # Where a near or far clip plane cuts a triangle, OpenGL clips the polygon (a new
    # edge, snapped like the others) and diffshade tests depth per pixel: the pixels
    # within sub-pixel precision of that line may see the other surface.
    clip = _clip_distance(scene, frags, where) <= EDGE_TOLERANCE
    stats["clip_edge_pixels"] = int(clip.sum())
    if scene.shade_model == "flat":
        # Flat shading also differs on shared edges, where the fill rule picks a side.
        on_edge = _edge_distance(scene, where[~clip]) <= EDGE_TOLERANCE
        stats["flat_edge_pixels"] = int(on_edge.sum())
        assert np.all(on_edge), stats
    else:
        assert np.all(clip), stats
    assert bad.sum() <= MAX_DIFFERING, stats
    return stats


NAMES = [
    "lecture",
    "positional_attenuation",
    "spotlight_edge",
    "three_colored_lights",
    "local_viewer_moved",
    "two_sided_clipped",
    "one_sided_clipped",
    "flat",
    "flat_icosphere",
    "perspective",
    "frustum_separate_specular",
    "icosphere",
    "uv_sphere",
    "loaded_mesh",
    "mono_gray",
    "scaled_normalize",
    "scaled_rescale",
    "scaled_unnormalized",
]


@pytest.mark.parametrize("name", NAMES)
def test_parity_8bit(name, mesa, tmp_path_factory, record_property):
    scene = scenes(tmp_path_factory.getbasetemp())[name]
    stats = compare(scene, record_property)
    record_property("stats", stats)
    print(name, stats)


@pytest.mark.parametrize(
    "name",
    [
        "lecture",
        "positional_attenuation",
        "three_colored_lights",
        "frustum_separate_specular",
        "mono_gray",
    ],
)
@pytest.mark.parametrize("clamp", [True, False])
def test_parity_float(name, clamp, mesa, tmp_path_factory, record_property):
    scene = scenes(tmp_path_factory.getbasetemp())[name]
    if not clamp:
        scene = ds.scene_from_dict(ds.scene_to_dict(scene) | {"clamp": False})
    stats = compare(scene, record_property, float_output=True)
    if not clamp and name == "frustum_separate_specular":
        assert float(np.max(np.asarray(ds.render(scene)))) > 1.2  # really unclamped
    print(name, clamp, stats)


def test_spot_edge_is_visible(tmp_path_factory):
    """The spot scene really has a cone edge across the sphere (lit and unlit pixels)."""
    scene = scenes(tmp_path_factory.getbasetemp())["spotlight_edge"]
    _, t = ds.render(scene, terms=True)
    d = np.asarray(t.diffuse[0])[..., 0]
    cov = np.asarray(ds.fragments(scene).covered).reshape(d.shape)
    assert (d[cov] > 0.05).sum() > 50 and (d[cov] == 0).sum() > 50


@pytest.fixture(scope="module")
def lecture_frames(tmp_path_factory):
    _need(gl.glut_available())  # freeglut under Xvfb draws through GLX, not the headless GL
    work = tmp_path_factory.mktemp("lecture")
    return {clicks: gl.run_lecture(clicks, work) for clicks in ("LLLLLLL", "MRR", "RMLRML")}


@pytest.mark.parametrize("clicks", ["LLLLLLL", "MRR", "RMLRML"])
def test_lecture_program(clicks, lecture_frames, record_property):
    """The lecture's GLUT program as written (freeglut glutSolidSphere(1, 20, 16) under
    xvfb-run) and after each click of a sequence, against diffshade's lecture scene."""
    frames, info = lecture_frames[clicks]
    record_property("GL_RENDERER", info["GL_RENDERER"])
    record_property("GL_VERSION", info["GL_VERSION"])
    assert len(frames) == len(clicks) + 1
    for k, frame in enumerate(frames):
        diffuse = ds.lecture_diffuse(clicks[:k])
        np.testing.assert_allclose(info["diffuse"][k], diffuse, atol=1e-7)
        ours = ds.to_8bit(np.asarray(ds.render(ds.lecture_scene(clicks[:k]))))
        cov, cov_gl = ours.any(-1), frame.any(-1)
        assert np.array_equal(cov, cov_gl), f"frame {k}: coverage differs"
        level = np.abs(ours.astype(int) - frame.astype(int))
        assert level.max() <= 1, f"frame {k} ({clicks[:k]}): {level.max()} levels"


def test_lecture_first_frame_is_diffuse_one_half(lecture_frames):
    """Mesa keeps the glMaterial diffuse 0.5 for the first frame; the specification's
    white (GL_COLOR_MATERIAL) would differ by far more than a level."""
    frame = lecture_frames["MRR"][0][0]
    mesa = ds.to_8bit(np.asarray(ds.render(ds.lecture_scene(color_material="mesa"))))
    spec = ds.to_8bit(np.asarray(ds.render(ds.lecture_scene(color_material="spec"))))
    assert np.abs(mesa.astype(int) - frame).max() <= 1
    assert np.abs(spec.astype(int) - frame).max() > 50


def test_glut_sphere_is_freeglut_exactly(tmp_path):
    """diffshade's glutSolidSphere against the arrays and draw calls freeglut really makes."""
    _need(gl.glut_available())
    for r, slices, stacks in ((1.0, 20, 16), (2.5, 7, 5)):
        cap = gl.capture_glut_sphere(r, slices, stacks, tmp_path)
        mesh = ds.GlutSphere(r, slices, stacks).mesh()
        np.testing.assert_array_equal(mesh.vertices, cap["vertices"].astype(np.float64))
        np.testing.assert_array_equal(mesh.normals, cap["normals"].astype(np.float64))
        np.testing.assert_array_equal(mesh.triangles, cap["feedback_triangles"])


# ------------------------------------------------------------------- multisampling

MSAA_RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results" / "msaa_parity.json"
MSAA_SCENES = ("lecture", "flat", "perspective")  # smooth ortho 500x500, flat, perspective
WHITE = {"emission": 1.0, "ambient": 0.0, "diffuse": 0.0, "specular": 0.0}  # coverage only


def _grid_cells(positions, k=4):
    """Mesa's sample positions (pixel fractions, y up) as cells ``(row from the top,
    column)`` of diffshade's k x k footprint grid, or ``None`` if one is off the grid."""
    cells = []
    for x, y in positions or ():
        j, i = x * k - 0.5, (1 - y) * k - 0.5
        if abs(j - round(j)) > 1e-6 or abs(i - round(i)) > 1e-6:
            return None
        cells.append((int(round(i)), int(round(j))))
    return cells or None


def _diff_stats(a, b, where):
    """Max and RMS (over pixels and channels) of ``a - b`` on the pixels ``where``."""
    e = np.abs(a - b)[where]
    if e.size == 0:
        return 0.0, 0.0
    return float(e.max()), float(np.sqrt(np.mean(e**2)))


def _exact_area(scene):
    """The projected mesh's exact area in pixels: its front-facing triangles' (a closed
    convex mesh seen from outside, unclipped, so they tile its silhouette once)."""
    win = _window(scene)[:, :2]
    t = scene.geometry.mesh().triangles
    a, b, c = win[t[:, 0]], win[t[:, 1]], win[t[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return float(0.5 * cross[cross > 0].sum()), float(-0.5 * cross[cross < 0].sum())


def msaa_figures(scene):
    """Mesa's 4x multisampled float render of ``scene`` against diffshade's footprints
    (``samples_per_pixel`` 1, 4, 16): per-pixel color differences on interior and edge
    pixels, and coverage. Returns ``(figures, info, arrays)``."""
    from diffshade._scene import with_samples

    mesh = scene.geometry.mesh()
    d = ds.scene_to_dict(scene)
    args = (mesh.vertices, mesh.normals, mesh.triangles)
    img, info = gl.render_gl(d, *args, float_output=True, alpha=True, samples=4)
    white = d | {"material": WHITE, "clear_color": [0.0, 0.0, 0.0, 0.0]}
    wimg, winfo = gl.render_gl(white, *args, float_output=True, samples=4)
    assert info["samples"] == winfo["samples"] == 4, info
    n = info["samples"]
    # Each pixel's covered fraction: quarters, up to float rounding of the perspective-
    # correct emission (0.99999994 for 1 in the perspective scene).
    raw = wimg[..., 0].astype(np.float64)
    cov_gl = np.round(raw * n) / n
    assert np.abs(raw - cov_gl).max() < 1e-6
    h, w = cov_gl.shape
    c = 1 if scene.channels == "mono" else 3
    ref = img[..., :c].astype(np.float64)

    ours, cov, frags = {}, {}, {}
    for k in (1, 4, 16):
        sk = with_samples(scene, k)
        f = frags[k] = ds.fragments(sk)
        ours[k] = np.asarray(ds.shade(sk, f), np.float64)[..., :c]
        cv = f.coverage if k > 1 else f.covered
        cov[k] = np.asarray(cv, np.float64).reshape(h, w)
    partial = lambda x: (x > 0) & (x < 1)  # noqa: E731
    interior = (cov_gl == 1) & (cov[1] == 1) & (cov[4] == 1) & (cov[16] == 1)
    edge = partial(cov_gl) | partial(cov[4]) | partial(cov[16])
    # Interior pixels inside one triangle (all 16 footprint samples see the same one;
    # Mesa's 4 sample positions are among them, see below): there Mesa's color is the
    # triangle's at the pixel centre, the footprint's the mean over its grid.
    s16 = frags[16].samples
    hit16 = np.asarray(s16.covered).reshape(h, w, 16)
    vert = np.stack([np.asarray(v).reshape(h, w, 16) for v in s16.vertex], -1)
    one_triangle = interior & hit16.all(-1) & (vert == vert[:, :, :1]).all((-1, -2))

    exact, back = _exact_area(scene)
    fig = {
        "viewport": [w, h],
        "shade_model": scene.shade_model,
        "projection": type(scene.projection).__name__,
        "triangles": int(len(mesh.triangles)),
        "pixels": {
            "interior": int(interior.sum()),
            "interior_one_triangle": int(one_triangle.sum()),
            "edge": int(edge.sum()),
        },
        "exact_area_px": exact,
        "mesa_coverage_px": float(cov_gl.sum()),
        "mesa_coverage_minus_exact_px": float(cov_gl.sum() - exact),
        "spp": {},
    }
    assert abs(exact - back) < 1e-6 * exact  # closed: front and back areas agree
    for k in (1, 4, 16):
        imax, irms = _diff_stats(ours[k], ref, interior)
        omax, _ = _diff_stats(ours[k], ref, one_triangle)
        emax, erms = _diff_stats(ours[k], ref, edge)
        cmax, crms = _diff_stats(cov[k], cov_gl, edge)
        fig["spp"][str(k)] = {
            "interior_max": imax,
            "interior_rms": irms,
            "interior_one_triangle_max": omax,
            "edge_max": emax,
            "edge_rms": erms,
            "edge_coverage_max": cmax,
            "edge_coverage_rms": crms,
            "coverage_minus_mesa_px": float(cov[k].sum() - cov_gl.sum()),
            "coverage_minus_exact_px": float(cov[k].sum() - exact),
        }

    # Mesa's sample positions are cells of the 4 x 4 footprint grid (llvmpipe's standard
    # pattern): the footprint's samples there must give Mesa's coverage, apart from
    # samples within GL's sub-pixel precision of an edge.
    cells = _grid_cells(info.get("sample_positions"))
    fig["mesa_positions_as_4x4_cells"] = cells
    if cells is not None:
        hit = hit16.reshape(h, w, 4, 4)
        at_mesa = np.mean([hit[:, :, i, j] for i, j in cells], axis=0)
        differ = np.flatnonzero((at_mesa != cov_gl).reshape(-1))
        rows, cols = np.divmod(differ, w)
        pos = np.asarray(info["sample_positions"], np.float64)
        pts = np.stack([cols[:, None] + pos[:, 0], (h - 1 - rows)[:, None] + pos[:, 1]], -1)
        dist = _point_edge_distance(scene, pts.reshape(-1, 2)).reshape(-1, n).min(-1)
        fig["coverage_at_mesa_positions"] = {
            "pixels_differ": int(len(differ)),
            "max_edge_distance": float(dist.max()) if len(dist) else 0.0,
        }
        assert np.all(dist <= EDGE_TOLERANCE), fig["coverage_at_mesa_positions"]
        # Measured 4, 4 and 2 pixels (lecture, flat, perspective), all within 0.0007 px.
        assert len(differ) <= 8, fig["coverage_at_mesa_positions"]
    return fig, info


def _write_json(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


@pytest.mark.optimized  # it runs more than it compiles
def test_msaa_4x_against_footprints(mesa, tmp_path_factory, record_property):
    """Mesa's 4x multisampling against diffshade's pixel footprints.

    Mesa covers and depth-tests each of 4 samples (a rotated pattern) but shades a
    primitive once per pixel, at its centre; the footprint averages coverage and
    shading over a k x k grid. So where one triangle covers the whole pixel they agree
    to rounding (a triangle's colors are affine in the window under ``glOrtho``), and
    on silhouettes the footprint is much closer to Mesa than point sampling. Writes the
    figures to experiments/results/msaa_parity.json with ``DIFFSHADE_RECORD=1``."""
    start = time.perf_counter()
    all_scenes = scenes(tmp_path_factory.getbasetemp())
    figures, info = {}, None
    for name in MSAA_SCENES:
        figures[name], info = msaa_figures(all_scenes[name])
    seconds = time.perf_counter() - start
    record_property("GL_RENDERER", info["GL_RENDERER"])
    # The committed figures are rewritten only when asked (DIFFSHADE_RECORD=1), so that a
    # test run leaves the tree as it was.
    record = _write_json if os.environ.get("DIFFSHADE_RECORD") == "1" else (lambda *_: None)
    record(
        MSAA_RESULTS,
        {
            "what": (
                "Mesa (llvmpipe) 4x MSAA, RGBA32F, resolved by glBlitFramebuffer, against "
                "diffshade with samples_per_pixel 1 (point sampling), 4 and 16 (k x k box "
                "footprints). Color differences are per channel, max and RMS over the pixels "
                "and channels of each set. interior: fully covered in Mesa and in every "
                "diffshade render; interior_one_triangle: interior pixels whose 16 footprint "
                "samples all see one triangle; edge: partially covered in Mesa or in the "
                "4- or 16-sample footprint. Coverage: Mesa's from an emission-only white "
                "render on black; diffshade's the fraction of footprint samples hit "
                "(0 or 1 for spp 1); exact_area_px is the projected mesh's area."
            ),
            "GL_RENDERER": info["GL_RENDERER"],
            "GL_VERSION": info["GL_VERSION"],
            "backend": info["backend"],
            "framebuffer": info["framebuffer"],
            "samples": info["samples"],
            "sample_positions": info["sample_positions"],
            "sample_positions_note": "pixel fractions from the lower-left corner, y up",
            "hardware": hardware(),
            "test_seconds": round(seconds, 2),
            "scenes": figures,
        },
    )
    print(json.dumps(figures, indent=1))

    for name, fig in figures.items():
        spp = fig["spp"]
        one, four, sixteen = spp["1"], spp["4"], spp["16"]
        # Edge pixels: the footprint is much closer to Mesa's resolve than point sampling
        # (measured edge RMS lecture 0.084 / 0.041 / 0.026 for spp 1 / 4 / 16, flat
        # 0.067 / 0.032 / 0.023, perspective 0.086 / 0.041 / 0.027).
        assert four["edge_rms"] <= 0.6 * one["edge_rms"], (name, spp)  # measured 0.47-0.48
        assert sixteen["edge_rms"] <= 0.85 * four["edge_rms"], (name, spp)  # 0.65-0.72
        assert four["edge_max"] <= 0.6 * one["edge_max"], (name, spp)  # 0.37-0.50
        # The same for coverage alone (measured edge coverage RMS lecture 0.36 / 0.18 /
        # 0.12, flat 0.29 / 0.14 / 0.10, perspective 0.34 / 0.16 / 0.11).
        assert four["edge_coverage_rms"] <= 0.6 * one["edge_coverage_rms"], (name, spp)  # 0.48
        assert sixteen["edge_coverage_rms"] <= 0.85 * four["edge_coverage_rms"], (name, spp)
        # (0.65-0.72); a footprint pixel is never a whole sample of Mesa's (1/4) off:
        assert four["edge_coverage_max"] <= 0.25 and sixteen["edge_coverage_max"] <= 0.25
        # Total coverage: Mesa's, the 4- and the 16-sample footprint's within 0.3 % of the
        # projected mesh's exact area (measured at most 0.15 %, 0.11 % and 0.06 %).
        for total in (fig["mesa_coverage_minus_exact_px"], four["coverage_minus_exact_px"]):
            assert abs(total) <= 3e-3 * fig["exact_area_px"], (name, fig)
        assert abs(sixteen["coverage_minus_exact_px"]) <= 3e-3 * fig["exact_area_px"]
        # Pixels inside one triangle: the same color to float32 rounding under glOrtho
        # (measured 1.6e-6, all spp); under perspective the grid's mean of a perspective-
        # correct interpolation differs from its centre value (measured 7.7e-5 for 16,
        # 6.2e-5 for 4, 2.2e-6 for point sampling at the centre).
        for k, s in spp.items():
            bound = 1e-5 if (fig["projection"] == "Ortho" or k == "1") else 2e-4
            assert s["interior_one_triangle_max"] <= bound, (name, k, s)
        if fig["shade_model"] == "smooth":
            # Interior pixels across triangle edges: Mesa takes each triangle's color at
            # the pixel centre (extrapolated for the triangle that misses it), weighted by
            # its samples; continuous colors keep that small (measured max lecture 0.0030,
            # perspective 0.016; RMS at most 1.5e-4 and 7.5e-4).
            for s in spp.values():
                assert s["interior_max"] <= (0.006 if name == "lecture" else 0.03), (name, s)
                assert s["interior_rms"] <= 2e-3, (name, s)
        else:
            # Flat: the color jumps across every triangle edge, which footprints blend as
            # Mesa's samples do (measured interior RMS 0.017 / 0.0074 / 0.0055).
            assert four["interior_rms"] <= 0.6 * one["interior_rms"], (name, spp)  # 0.43
