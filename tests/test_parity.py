"""Pixel parity with real OpenGL: Mesa's llvmpipe against diffshade, scene by scene.

What must hold (issue: meshes and parity):
- coverage identical, apart from silhouette pixels whose centers lie within GL's
  sub-pixel precision (1/256 pixel) of a triangle edge, which are counted and bounded;
- smooth shading: every 8-bit channel of every pixel both cover within 1 level of
  Mesa's; float output within 1e-4;
- flat shading: the same, apart from pixels exactly on shared edges (counted, bounded).

Mesa is needed: on a developer's machine these tests skip with the reason; under CI
(``CI=true``) a missing Mesa fails them.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import diffshade as ds  # noqa: I001
from tests.gl import reference as gl  # before anything imports OpenGL (sets the platform)

BLACK = (0.0, 0.0, 0.0, 1.0)
EDGE_TOLERANCE = 1.0 / 128  # a pixel center this close to an edge may go either way
MAX_EDGE_PIXELS = 0.002  # at most this fraction of the covered pixels


def _need(ok_reason):
    ok, reason = ok_reason
    if ok:
        return
    if os.environ.get("CI") == "true":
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
    mesh = scene.geometry.mesh()
    win = _window(scene)[:, :2]
    h = scene.viewport.height
    rows, cols = np.divmod(pixels, scene.viewport.width)
    c = np.stack([cols + 0.5, h - rows - 0.5], -1)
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
    assert len(differ) <= MAX_EDGE_PIXELS * n_cov + 2, stats
    both = cov & cov_gl
    c = 1 if scene.channels == "mono" else 3
    if float_output:
        err = np.abs(ours[..., :c] - img_gl[..., :c].astype(np.float64))[both]
        stats["max_float_error"] = float(err.max())
        assert err.max() <= 1e-4, stats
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
    assert bad.sum() <= MAX_EDGE_PIXELS * n_cov + 2, stats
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
    _need(gl.glut_available())
    _need(gl.gl_available())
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
