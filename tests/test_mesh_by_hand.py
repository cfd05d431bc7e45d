"""Mesh shading checked against colors computed by hand, in float64.

Each test writes a mesh of one or two triangles (an OBJ with explicit vertex normals,
through trimesh), renders it with ``ds.render``, and computes the colors of the pixels
well inside its triangles here, from the OpenGL formulas written out below: the
lighting equation per vertex (GL 2.1, 2.14.1), the projection and viewport transforms
(2.11, glFrustum and glOrtho), and the rasterization of the pixel centres (3.5,
perspective-correct interpolation, equation 3.8). Nothing here reads the
implementation's fragments (its triangle ids or weights). Each test also shows that
the obvious wrong rule (the first vertex, screen-space weights, an unnormalized
normal) gives colors measurably different from the ones asserted.
"""

from __future__ import annotations

import jax
import numpy as np
import trimesh

import diffshade as ds

jax.config.update("jax_enable_x64", True)

MATERIAL = dict(
    ambient=(0.2, 0.15, 0.1),
    diffuse=(0.7, 0.5, 0.3),
    specular=(0.6, 0.6, 0.6),
    emission=(0.02, 0.03, 0.05),
    shininess=12.0,
)
LIGHT = dict(
    position=(2.0, 3.0, 4.0, 1.0),
    ambient=(0.1, 0.1, 0.1),
    diffuse=(2.2, 1.4, 1.0),
    specular=(1.0, 1.0, 1.0),
    constant_attenuation=0.8,
    linear_attenuation=0.05,
    quadratic_attenuation=0.01,
)
GLOBAL_AMBIENT = (0.2, 0.2, 0.2)
SIZE = 24  # the viewport, SIZE x SIZE pixels
INSIDE = 0.15  # pixels whose barycentric weights are all above this: well inside


def unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def gl_color(P, n, clamp=True) -> np.ndarray:
    """The lighting equation for one positional light and the local viewer (eye at the
    origin), at eye-space point ``P`` with normal ``n`` (as given), clamped to [0, 1]
    (GL clamps per vertex)::

        e_m + a_m a_g + att (a_m a_l + max(n.L, 0) d_m d_l
                             + [n.L > 0] max(n.H, 0) ** s s_m s_l)

    with L = (p_l - P) / |p_l - P|, att = 1 / (k_c + k_l d + k_q d^2),
    V = -P / |P| and H = (L + V) / |L + V|."""
    rgb = {k: np.asarray(MATERIAL[k][:3]) for k in ("emission", "ambient", "diffuse", "specular")}
    a_l, d_l, s_l = (np.asarray(LIGHT[k][:3]) for k in ("ambient", "diffuse", "specular"))
    position = np.asarray(LIGHT["position"])
    to_light = position[:3] / position[3] - P
    d = np.linalg.norm(to_light)
    L = to_light / d
    k_c, k_l, k_q = (LIGHT[f"{k}_attenuation"] for k in ("constant", "linear", "quadratic"))
    att = 1 / (k_c + k_l * d + k_q * d * d)
    V = unit(-np.asarray(P, float))
    H = unit(L + V)
    n_l, n_h = float(np.dot(n, L)), float(np.dot(n, H))
    highlight = max(n_h, 0.0) ** MATERIAL["shininess"] if n_l > 0 else 0.0
    color = (
        rgb["emission"]
        + rgb["ambient"] * np.asarray(GLOBAL_AMBIENT)
        + att * (rgb["ambient"] * a_l + max(n_l, 0.0) * rgb["diffuse"] * d_l)
        + att * highlight * rgb["specular"] * np.asarray(LIGHT["specular"][:3])
    )
    return np.clip(color, 0.0, 1.0) if clamp else color


def frustum_matrix(l, r, b, t, n, f) -> np.ndarray:
    """glFrustum's matrix (its manual page)."""
    return np.array(
        [
            [2 * n / (r - l), 0, (r + l) / (r - l), 0],
            [0, 2 * n / (t - b), (t + b) / (t - b), 0],
            [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0, 0, -1, 0],
        ]
    )


def ortho_matrix(l, r, b, t, n, f) -> np.ndarray:
    """glOrtho's matrix (its manual page)."""
    return np.array(
        [
            [2 / (r - l), 0, 0, -(r + l) / (r - l)],
            [0, 2 / (t - b), 0, -(t + b) / (t - b)],
            [0, 0, -2 / (f - n), -(f + n) / (f - n)],
            [0, 0, 0, 1],
        ]
    )


def window(eye: np.ndarray, projection: np.ndarray):
    """Eye-space points to window x, y (glViewport(0, 0, SIZE, SIZE), y up) and w_clip."""
    clip = np.c_[eye, np.ones(len(eye))] @ projection.T
    ndc = clip[:, :2] / clip[:, 3:]
    return (ndc + 1) * SIZE / 2, clip[:, 3]


def pixel_weights(win: np.ndarray):
    """Screen-space barycentric weights of every pixel centre ``(col + 0.5, row + 0.5)``
    in window coordinates (image row 0 is the top, window row SIZE - 1), for a triangle
    with window vertices ``win`` (3, 2): ``(rows, cols, lambdas)`` of the pixels whose
    weights are all above INSIDE."""
    col, wrow = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    p = np.stack([col.ravel(), wrow.ravel()], -1)

    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    area = cross(win[1] - win[0], win[2] - win[0])
    lam = np.stack(
        [
            cross(win[1] - p, win[2] - p) / area,
            cross(win[2] - p, win[0] - p) / area,
            cross(win[0] - p, win[1] - p) / area,
        ],
        -1,
    )
    keep = lam.min(-1) > INSIDE
    cols, wrows = (p[keep] - 0.5).astype(int).T
    return SIZE - 1 - wrows, cols, lam[keep]


def write_mesh(path, vertices, normals, faces) -> tuple[ds.Mesh, np.ndarray, np.ndarray]:
    """An OBJ written by trimesh (``process=False``: the vertex order is kept), and the
    vertices and normals as the file holds them (trimesh writes 8 decimals); loading it
    gives exactly those, in that order."""
    vertices = np.array([[float(f"{c:.8f}") for c in v] for v in vertices])
    normals = np.array([[float(f"{c:.8f}") for c in v] for v in normals])
    trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False).export(path)
    mesh = ds.Mesh(str(path))
    data = mesh.mesh()
    np.testing.assert_array_equal(data.vertices, vertices)
    np.testing.assert_array_equal(data.normals, normals)
    np.testing.assert_array_equal(data.triangles, faces)
    return mesh, vertices, normals


def scene(mesh, shade_model, projection, modelview) -> ds.Scene:
    return ds.Scene(
        viewport=ds.Viewport(SIZE, SIZE),
        projection=projection,
        modelview=modelview,
        geometry=mesh,
        shade_model=shade_model,
        lights=[ds.Light(**LIGHT)],
        material=ds.Material(**MATERIAL),
        light_model=ds.LightModel(ambient=GLOBAL_AMBIENT, local_viewer=True),
    )


def translation(z) -> np.ndarray:
    m = np.eye(4)
    m[2, 3] = z
    return m


# ----------------------------------------------------------------------- GL_FLAT


def test_flat_takes_the_last_vertex(tmp_path):
    """A quad as two triangles (0, 1, 2) and (0, 2, 3), four different vertex normals:
    every pixel centre well inside a triangle has the color of its last vertex, the
    provoking vertex (GL 2.1's rule for GL_TRIANGLES; GL_LAST_VERTEX_CONVENTION, the
    default, from 3.2 on), not of its first or second."""
    v = [[-0.8, -0.8, 0.0], [0.8, -0.8, 0.0], [0.8, 0.8, 0.0], [-0.8, 0.8, 0.0]]
    n = unit([[0.3, 0.4, 1.0], [-0.9, 0.1, 0.4], [0.9, 0.1, 0.4], [0.2, -0.9, 0.4]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    mesh, v, n = write_mesh(tmp_path / "quad.obj", v, n, faces)
    proj = (-1.0, 1.0, -1.0, 1.0, 1.0, 5.0)
    image = np.asarray(ds.render(scene(mesh, "flat", ds.Ortho(*proj), translation(-3.0))))
    eye = v + [0.0, 0.0, -3.0]  # the modelview: a translation (normals unchanged)
    colors = np.array([gl_color(P, m) for P, m in zip(eye, n, strict=True)])
    win, _ = window(eye, ortho_matrix(*proj))
    for tri in faces:
        rows, cols, _ = pixel_weights(win[tri])
        assert len(rows) >= 20
        got = image[rows, cols]
        # Measured: 2.2e-16 at most (the pixels copy the vertex's color).
        np.testing.assert_allclose(
            got, np.broadcast_to(colors[tri[2]], got.shape), rtol=0, atol=1e-14
        )
        for other in tri[:2]:  # the first or second vertex: off by 0.28 to 0.78 here
            assert np.abs(colors[other] - colors[tri[2]]).max() > 0.2


# --------------------------------------------------------------------- GL_SMOOTH


def test_smooth_interpolates_perspective_correctly(tmp_path):
    """One triangle under glFrustum, its vertices 2.2, 9 and 4 units deep (w_clip), the
    modelview a rotation about y and a translation (normals rotate with it). At every
    pixel centre well inside it, the color is the per-vertex colors (clamped: vertex 0's
    red exceeds 1) weighted by the perspective-correct weights
    ``(l_i / w_i) / sum_j (l_j / w_j)`` of the screen-space barycentrics ``l_i``."""
    th = np.radians(25.0)
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    t = np.array([0.0, 0.0, -5.0])
    eye = np.array([[-1.0, -1.0, -2.2], [3.0, -2.5, -9.0], [0.2, 1.6, -4.0]])
    n_eye = unit([[2.0, 3.0, 6.2], [-0.9, 0.1, 0.4], [0.2, -0.8, 0.6]])
    mesh, v, n_obj = write_mesh(tmp_path / "tri.obj", (eye - t) @ R, n_eye @ R, [[0, 1, 2]])
    modelview = np.eye(4)
    modelview[:3, :3], modelview[:3, 3] = R, t
    proj = (-0.5, 0.5, -0.5, 0.5, 1.0, 20.0)
    image = np.asarray(ds.render(scene(mesh, "smooth", ds.Frustum(*proj), modelview)))

    eye = v @ R.T + t
    normals = n_obj @ R.T  # the inverse transpose of a rotation is itself
    assert gl_color(eye[0], normals[0], clamp=False)[0] > 1.15
    colors = np.array([gl_color(P, m) for P, m in zip(eye, normals, strict=True)])
    win, w = window(eye, frustum_matrix(*proj))
    rows, cols, lam = pixel_weights(win)
    assert len(rows) >= 30
    mu = lam / w
    mu /= mu.sum(-1, keepdims=True)
    want = mu @ colors
    screen = lam @ colors
    got = image[rows, cols]
    # Measured: 3.0e-9 at most over 51 pixels (the renderer's window coordinates are
    # float32, as GL's; here they are float64).
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-8)
    # Screen-space weights would be off by up to 0.20 (51 levels of 255; 0.15 at the
    # median pixel): a renderer without the perspective correction fails here.
    assert np.median(np.abs(screen - want).max(-1)) > 0.1


# ------------------------------------------------------------- per-pixel ("phong")


def test_phong_renormalizes_the_interpolated_normal(tmp_path):
    """Per-pixel lighting of one triangle under glOrtho: at every pixel centre well
    inside it, the lighting equation at the interpolated point with the interpolated
    normal rescaled to its interpolated length, ``normalize(sum l_i n_i) sum l_i |n_i|``
    (unit for unit vertex normals). The vertex normals are 99 to 126 degrees apart, so
    that their plain interpolation is much shorter (0.35 to 0.61 of unit length at these
    pixels)."""
    v = [[-0.9, -0.8, 0.0], [0.9, -0.8, 0.0], [0.0, 0.9, 0.0]]
    n = unit([[-0.9, -0.3, 0.35], [0.9, -0.3, 0.35], [0.0, 0.95, 0.35]])
    mesh, v, n = write_mesh(tmp_path / "tri.obj", v, n, [[0, 1, 2]])
    proj = (-1.0, 1.0, -1.0, 1.0, 1.0, 10.0)
    image = np.asarray(ds.render(scene(mesh, "phong", ds.Ortho(*proj), translation(-4.0))))
    eye = v + [0.0, 0.0, -4.0]
    win, _ = window(eye, ortho_matrix(*proj))
    rows, cols, lam = pixel_weights(win)
    assert len(rows) >= 30
    P = lam @ eye  # ortho: w_clip = 1, the screen-space weights are the correct ones
    raw = lam @ n
    length = lam @ np.linalg.norm(n, axis=1)
    normal = unit(raw) * length[:, None]
    want = np.array([gl_color(p, m) for p, m in zip(P, normal, strict=True)])
    plain = np.array([gl_color(p, m) for p, m in zip(P, raw, strict=True)])
    got = image[rows, cols]
    short = np.linalg.norm(raw, axis=1)
    assert short.max() < 0.65
    # Measured: 6.6e-8 at most over 72 pixels, all of it from the renderer's float32
    # window coordinates (9e-16 with this test's rounded to float32 likewise).
    np.testing.assert_allclose(got, want, rtol=0, atol=5e-7)
    # The normal left unnormalized would be off by up to 0.68 (0.37 at the median pixel).
    assert np.median(np.abs(plain - want).max(-1)) > 0.25
