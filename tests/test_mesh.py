"""Meshes: glutSolidSphere, trimesh spheres and files; the rasterizer's rules; shade models."""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.flatten_util import ravel_pytree
from jax.test_util import check_grads

import diffshade as ds
from diffshade._raster import rasterize

# ------------------------------------------------------------------------- geometry


def test_glut_sphere_counts_and_normals():
    m = ds.GlutSphere(1.0, 20, 16).mesh()
    assert m.vertices.shape == (302, 3) and m.triangles.shape == (640, 3)
    degenerate = [t for t in m.triangles if len(set(t.tolist())) < 3]
    assert len(degenerate) == 40
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-7)
    np.testing.assert_array_equal(m.vertices[0], [0, 0, 1])
    np.testing.assert_array_equal(m.vertices[-1], [0, 0, -1])
    # ring 1 starts on +x (azimuth 0) and runs clockwise seen from +z (azimuth -2 pi j / n)
    assert m.vertices[1, 0] > 0 and abs(m.vertices[1, 1]) < 1e-7 and m.vertices[2, 1] < 0
    big = ds.GlutSphere(2.5, 7, 5).mesh()
    np.testing.assert_allclose(big.vertices, (big.normals * np.float32(2.5)).astype(np.float32))


def test_trimesh_spheres_have_radial_normals():
    for g, nv in ((ds.Icosphere(1.5, 3), 642), (ds.UVSphere(1.0, (8, 12)), None)):
        m = g.mesh()
        if nv:
            assert len(m.vertices) == nv
        np.testing.assert_allclose(
            m.normals, m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
        )
        assert m.triangles.dtype == np.int32 and m.triangles.max() < len(m.vertices)


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
def test_mesh_files(tmp_path, ext):
    src = trimesh.creation.capsule(height=1.0, radius=0.5, count=[8, 8])
    path = tmp_path / f"capsule.{ext}"
    src.export(path)
    m = ds.Mesh(str(path)).mesh()
    assert len(m.triangles) == len(src.faces)
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-6)
    img = ds.render(
        ds.Scene(viewport=ds.Viewport(40, 40), geometry=ds.Mesh(str(path)), lights=[ds.Light()])
    )
    assert float(jnp.max(img)) > 0.3


def test_mesh_file_normals_are_used(tmp_path):
    """An OBJ with its own normals keeps them (flat normals that differ from computed ones)."""
    path = tmp_path / "quad.obj"
    path.write_text(
        "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvn 0.6 0 0.8\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"
    )
    m = ds.Mesh(str(path)).mesh()
    np.testing.assert_allclose(m.normals, np.tile([0.6, 0, 0.8], (len(m.normals), 1)), atol=1e-7)


def test_a_mesh_file_written_anew_is_rasterized_anew(tmp_path, monkeypatch):
    """The fragments kept per camera are those of the file as it is now: a relative path
    in another folder is another file, and a file rewritten in place (a new modification
    time) is rasterized again."""
    from diffshade import _render

    monkeypatch.setattr(_render, "_MESH_CACHE", {})
    square = "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nf 1 2 3\nf 1 3 4\n"
    half = square.replace("f 1 3 4\n", "")  # the triangle (-1,-1), (1,-1), (1,1)
    for name, text in (("a", square), ("b", half)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "quad.obj").write_text(text)
        os.utime(tmp_path / name / "quad.obj", ns=(10**18, 10**18))  # the same times

    def covered():
        scene = ds.Scene(viewport=ds.Viewport(16, 16), geometry=ds.Mesh("quad.obj"))
        return int(np.sum(np.asarray(ds.fragments(scene).covered)))

    x = -1.5 + 3 * (np.arange(16) + 0.5) / 16  # pixel centres under glOrtho(-1.5, 1.5)
    inside = np.abs(x) < 1
    whole = int(inside.sum()) ** 2
    # The lower right half, with the 10 centres on the diagonal: the triangle's upper
    # left edge, whose centres OpenGL's fill rule keeps.
    lower = int(np.sum(inside[None, :] & inside[:, None] & (x[None, :] >= x[::-1, None])))
    monkeypatch.chdir(tmp_path / "a")
    assert covered() == whole
    monkeypatch.chdir(tmp_path / "b")
    assert covered() == lower
    path = tmp_path / "b" / "quad.obj"
    path.write_text(square)
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert covered() == whole
    assert len(_render._MESH_CACHE) == 3


def test_mesh_errors(tmp_path):
    with pytest.raises(ValueError, match=r"Mesh.path: no such file"):
        ds.Mesh(str(tmp_path / "missing.obj"))
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match=r"Mesh.path: .*(holds no triangles|cannot load)"):
        ds.Mesh(str(bad)).mesh()
    with pytest.raises(ValueError, match=r"GlutSphere.slices must be an integer in \[1, 4096\]"):
        ds.GlutSphere(1.0, 0, 16)
    with pytest.raises(ValueError, match=r"Icosphere.radius must be a finite number > 0"):
        ds.Icosphere(-1.0, 2)
    with pytest.raises(ValueError, match=r"geometry: unknown key 'slice'"):
        ds.load_scene({"geometry": {"type": "glut_sphere", "slice": 3}})


def test_mesh_json_round_trip(tmp_path):
    for g in (ds.GlutSphere(1.0, 12, 9), ds.Icosphere(0.8, 2), ds.UVSphere(1.0, (10, 14))):
        s = ds.Scene(geometry=g, normalize=True)
        ds.save_scene(s, tmp_path / "s.json")
        again = ds.load_scene(tmp_path / "s.json")
        assert again.geometry == g
        assert ds.scene_to_dict(again) == ds.scene_to_dict(s)


def test_mesh_in_front_of_the_eye_only():
    s = ds.Scene(geometry=ds.GlutSphere(), projection=ds.Perspective(40.0, 1.0, 0.5, 10.0))
    with pytest.raises(ValueError, match="behind the eye plane"):
        ds.fragments(s)


# ----------------------------------------------------------------------- rasterizer


def raster(window, triangles, w=8, h=8):
    window = np.asarray(window, float)
    if window.shape[1] == 2:
        window = np.concatenate([window, np.full((len(window), 1), 0.5)], 1)
    tri, wts, back = rasterize(window, np.ones(len(window)), np.asarray(triangles), w, h)
    return tri.reshape(h, w), wts.reshape(h, w, 3), back.reshape(h, w)


def test_shared_edges_have_no_gaps_and_no_double_coverage():
    """Triangles fanned around a vertex at a pixel center, edges through pixel centers."""
    c = [4.5, 4.5]
    ring = [
        [0.5, 0.5],
        [4.5, 0.5],
        [7.5, 0.5],
        [7.5, 4.5],
        [7.5, 7.5],
        [4.5, 7.5],
        [0.5, 7.5],
        [0.5, 4.5],
    ]
    verts = [c, *ring]
    tris = [[0, 1 + k, 1 + (k + 1) % 8] for k in range(8)]
    counts = np.zeros((8, 8), int)
    for t in tris:
        tri, _, _ = raster(verts, [t])
        counts += tri >= 0
    assert counts.max() == 1  # no pixel drawn twice
    union, _, _ = raster(verts, [[0, 1, 2], [0, 3, 4]] + tris)
    covered = union >= 0
    assert np.array_equal(covered, counts == 1)
    # The square [0.5, 7.5]^2 holds the 8 x 8 pixel centers from 0.5 to 7.5. By the
    # top-left rule its left (x = 0.5) and top (y = 7.5, row 0) boundaries count and its
    # right (x = 7.5, column 7) and bottom (y = 0.5, row 7) ones do not: exactly 7 x 7.
    want = np.zeros((8, 8), bool)
    want[:7, :7] = True
    assert counts.sum() == covered.sum() == 49
    np.testing.assert_array_equal(covered, want)


def test_top_left_rule():
    """Centers exactly on an edge: covered on a left edge, not on a right edge; covered
    on a top edge (window y up), not on a bottom edge."""
    # Square [1.5, 4.5] x [1.5, 4.5] as two CCW triangles: its boundary runs through centers.
    v = [[1.5, 1.5], [4.5, 1.5], [4.5, 4.5], [1.5, 4.5]]
    tri, _, _ = raster(v, [[0, 1, 2], [0, 2, 3]])
    cov = tri >= 0
    cols = np.flatnonzero(cov.any(0))
    ys = 8 - 1 - np.flatnonzero(cov.any(1))  # window y of covered rows
    assert cols.tolist() == [1, 2, 3]  # x = 1.5 (left edge) in, x = 4.5 (right edge) out
    assert sorted(ys.tolist()) == [2, 3, 4]  # y = 4.5 (top edge) in, y = 1.5 (bottom) out


def test_winding_depth_and_degenerate():
    v = [[0, 0, 0.2], [8, 0, 0.2], [0, 8, 0.2], [0, 0, 0.6], [8, 8, 0.6], [8, 0, 0.6]]
    tri, _, back = raster(v, [[3, 5, 4], [0, 1, 2]])  # far one first, CCW; near one CCW
    assert (tri == 1).sum() > 0 and not back[tri == 1].any()
    # The far triangle shows only where the near one does not cover.
    tri2, _, _ = raster(v, [[0, 1, 2], [3, 5, 4]])
    assert np.array_equal(tri2 == 0, tri == 1)
    _, _, b = raster(v, [[0, 2, 1]])  # clockwise: back-facing
    assert b[raster(v, [[0, 2, 1]])[0] >= 0].all()
    t0, _, _ = raster([[1, 1], [5, 5], [3, 3]], [[0, 1, 2]])  # zero area
    assert (t0 >= 0).sum() == 0
    t1, _, _ = raster([[0, 0, 1.5], [8, 0, 1.5], [0, 8, 1.5]], [[0, 1, 2]])  # beyond far
    assert (t1 >= 0).sum() == 0


def test_weights_are_barycentric():
    v = [[0.5, 0.5], [7.5, 0.5], [0.5, 7.5]]
    tri, w, _ = raster(v, [[0, 1, 2]])
    cov = tri >= 0
    np.testing.assert_allclose(w[cov].sum(-1), 1.0)
    # pixel (col 3, row 6): center (3.5, 1.5) in window coordinates
    np.testing.assert_allclose(w[6, 3], [3 / 7, 3 / 7, 1 / 7], atol=1e-12)
    assert tri[7, 3] == -1  # (3.5, 0.5) lies on the bottom edge: not drawn (top-left rule)


# ---------------------------------------------------------------------- shade models


def lit_scene(shade_model, geometry=None, **kw):
    return ds.Scene(
        viewport=ds.Viewport(48, 48),
        shade_model=shade_model,
        geometry=geometry or ds.GlutSphere(1.0, 12, 8),
        lights=[
            ds.Light(position=(0.3, 0.4, 1.0, 0.0)),
            ds.Light(
                position=(1.5, 1.0, 2.0, 1.0),
                diffuse=(0.5, 0.3, 0.2),
                specular=(1, 1, 1),
                linear_attenuation=0.2,
            ),
        ],
        material=ds.Material(diffuse=(0.6, 0.4, 0.3), specular=(0.8, 0.8, 0.8), shininess=10.0),
        **kw,
    )


def test_flat_takes_the_last_vertex():
    s = lit_scene("flat")
    fr = ds.fragments(s)
    img = np.asarray(ds.shade(s, fr)).reshape(-1, 3)
    P = np.stack([np.asarray(c) for c in fr.position], -1)
    n = np.stack([np.asarray(c) for c in fr.normal], -1)
    vertex_colors = np.asarray(ds.lighting(s, P, n))
    cov = np.asarray(fr.covered)
    last = np.asarray(fr.vertex[2])[cov]
    np.testing.assert_allclose(img[cov], vertex_colors[last], atol=1e-14)


def test_smooth_interpolates_vertex_colors_clamped_per_vertex():
    s = lit_scene("smooth")
    fr = ds.fragments(s)
    img = np.asarray(ds.shade(s, fr)).reshape(-1, 3)
    P = np.stack([np.asarray(c) for c in fr.position], -1)
    n = np.stack([np.asarray(c) for c in fr.normal], -1)
    vc = np.asarray(ds.lighting(s, P, n))  # clamped per vertex
    cov = np.asarray(fr.covered)
    want = sum(np.asarray(fr.weight[k])[:, None] * vc[np.asarray(fr.vertex[k])] for k in range(3))
    np.testing.assert_allclose(img[cov], want[cov], atol=1e-14)


def test_phong_mesh_converges_to_the_analytic_sphere():
    """Per-pixel shading of a fine mesh approaches the exact sphere; Gouraud less so."""
    exact = ds.render(lit_scene("phong", ds.Sphere()))
    errors = {}
    for model in ("phong", "smooth"):
        img = ds.render(lit_scene(model, ds.GlutSphere(1.0, 64, 48)))
        both = np.asarray(exact).any(-1) & np.asarray(img).any(-1)
        errors[model] = float(np.sqrt(np.mean((np.asarray(img) - np.asarray(exact))[both] ** 2)))
    assert errors["phong"] < 0.01 and errors["phong"] < errors["smooth"]


@pytest.mark.parametrize("shade_model", ["smooth", "flat", "phong"])
def test_mesh_gradients(shade_model):
    """Every material and light leaf, forward and reverse mode, against finite differences
    (check_grads), on fixed fragments; clamp off, so that the only kinks are at n.L = 0."""
    s = lit_scene(shade_model, clamp=False)
    fr = ds.fragments(s)
    part = (s.material, s.lights, s.light_model)
    params, static = eqx.partition(part, eqx.is_inexact_array)
    x0, unravel = ravel_pytree(params)
    cov = np.flatnonzero(np.asarray(fr.covered))
    if shade_model == "phong":  # per pixel: keep away from the terminators of both lights
        n = np.stack([np.asarray(c)[cov] for c in fr.normal], -1)
        ok = (n @ np.array([0.3, 0.4, 1.0]) > 0.2) & (n[:, 2] > 0.3)
        cov = cov[ok]

    def f(x):
        m, lights, lm = eqx.combine(unravel(x), static)
        scene = eqx.tree_at(lambda t: (t.material, t.lights, t.light_model), s, (m, lights, lm))
        return ds.shade(scene, fr).reshape(-1, 3)[cov].reshape(-1)

    f = jax.jit(f)  # check_grads's evaluations and derivatives as programs, not op by op
    rng = np.random.default_rng(3)
    for _ in range(2):
        x = x0 * jnp.asarray(rng.uniform(0.8, 1.2, x0.shape))
        check_grads(f, (x,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)
    jf = jax.jacfwd(
        lambda x: ds.shade(
            eqx.tree_at(
                lambda t: (t.material, t.lights, t.light_model), s, eqx.combine(unravel(x), static)
            ),
            fr,
        ).reshape(-1)
    )(x0)
    assert np.all(np.isfinite(np.asarray(jf)))


def test_two_sided_mesh_uses_back_colors_on_back_faces():
    proj = ds.Ortho(-1.5, 1.5, -1.5, 1.5, -0.4, 10.0)  # clip the front cap: see inside
    back_m = ds.Material(ambient=(0, 0, 0, 1), diffuse=(0, 1, 0), specular=(0, 0, 0))
    one = lit_scene("smooth", projection=proj)
    two = lit_scene(
        "smooth", projection=proj, back_material=back_m, light_model=ds.LightModel(two_side=True)
    )
    fr = ds.fragments(two)
    back = np.asarray(fr.back) & np.asarray(fr.covered)
    assert back.sum() > 50
    a = np.asarray(ds.shade(one, fr)).reshape(-1, 3)
    b = np.asarray(ds.shade(two, fr)).reshape(-1, 3)
    np.testing.assert_allclose(b[back][:, [0, 2]], 0.0, atol=1e-14)  # only the green back
    assert b[back][:, 1].max() > 0.3 and not np.allclose(a[back], b[back])
    front = np.asarray(fr.covered) & ~back
    np.testing.assert_allclose(a[front], b[front], atol=1e-14)


def test_mesh_fragments_are_kept_per_camera(monkeypatch):
    from diffshade import _render

    monkeypatch.setattr(_render, "_MESH_CACHE", {})
    small = ds.Scene(viewport=ds.Viewport(32, 32), geometry=ds.Icosphere(1.0, 1))
    again = ds.Scene(viewport=ds.Viewport(32, 32), geometry=ds.Icosphere(1.0, 1))
    moved = eqx.tree_at(
        lambda s: s.modelview, small, jnp.asarray(np.diag([0.5, 0.5, 0.5, 1.0]), jnp.float32)
    )
    first = ds.fragments(small)
    assert ds.fragments(again) is first  # equal geometry and camera: kept
    other = ds.fragments(moved)
    assert other is not first
    assert not np.array_equal(np.asarray(other.covered), np.asarray(first.covered))
    # Over the byte budget the least recently used entry goes, never the newest.
    ds.fragments(small)  # small is now the most recently used
    held = sum(size for _, size in _render._MESH_CACHE.values())
    monkeypatch.setattr(_render, "_MESH_CACHE_BYTES", held - 1)
    third = ds.Scene(viewport=ds.Viewport(40, 40), geometry=ds.Icosphere(1.0, 1))
    ds.fragments(third)
    keys = list(_render._MESH_CACHE)
    assert len(keys) < 3 and keys[-1] == _render._camera_key(third)
    assert _render._camera_key(moved) not in keys


@pytest.mark.optimized  # XLA's fusion as users run it
@pytest.mark.parametrize("shade_model", ["smooth", "phong"])
def test_mesh_fragments_are_those_a_render_traces(shade_model):
    """``ds.fragments`` of a concrete mesh scene is one compiled program, so its samples
    are bit for bit those that a render (which traces the stage inside its own program)
    shades, and shading them is the render: run op by op they differed by up to 2e-5 in
    the float32 barycentric weights under a perspective camera, where XLA's fused window
    arithmetic rounds otherwise."""
    s = ds.lecture_scene(
        geometry=ds.Icosphere(0.8, 2),
        viewport=ds.Viewport(41, 37),
        shade_model=shade_model,
        projection=ds.Perspective(40.0, 1.0, 1.0, 10.0),
        modelview=np.array([[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, -4.0], [0, 0, 0, 1]]),
    )
    alone = ds.fragments(s)
    traced = eqx.filter_jit(lambda t: ds.fragments(t))(s)
    assert type(alone) is type(traced)
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(traced), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # What a user sees: shading the fragments is the render, to the bit.
    np.testing.assert_array_equal(np.asarray(ds.shade(s, alone)), np.asarray(ds.render(s)))


def test_fragments_made_inside_a_jit_are_not_kept(monkeypatch):
    """A mesh's fragments made while tracing (a concrete camera, a traced material) are
    tracers: kept by the camera, they leaked into the next concrete call."""
    from diffshade import _render

    monkeypatch.setattr(_render, "_MESH_CACHE", {})
    s = ds.lecture_scene(geometry=ds.GlutSphere(1.0, 10, 8), viewport=ds.Viewport(15, 13))

    def image(d):
        t = eqx.tree_at(lambda t: t.material.diffuse, s, d)
        return ds.shade(t, ds.fragments(t))

    traced = jax.jit(image)(s.material.diffuse)
    np.testing.assert_allclose(np.asarray(ds.shade(s, ds.fragments(s))), traced, rtol=1e-6)


def test_fragments_of_a_concrete_mesh_scene_inside_a_jit():
    """A concrete scene closed over by an outer jit: its fragments are traced there, so
    the in-front check cannot be read; the stage rasterizes as a render does."""
    s = ds.lecture_scene(geometry=ds.GlutSphere(1.0, 10, 8), viewport=ds.Viewport(15, 13))
    image = jax.jit(lambda x: ds.shade(s, ds.fragments(s)) * x)(2.0)
    np.testing.assert_allclose(image, 2 * np.asarray(ds.shade(s, ds.fragments(s))), rtol=1e-6)
