"""Small, fast cases with expectations worked out by hand or by an independent method
(SciPy's NNLS, NumPy's solve, finite differences), written for the mutation run
(tests/mutation_report.md): each pins behaviour of ``_raster``, ``_lighting``, the
closed-form colors (``_separable``) or the uncertainty numerics (``_report``) that the
rest of the suite checks only through whole renders and fits, if at all.

Nothing here computes at import: mutmut forks each mutant's process from a server that
has collected the tests, and a process that has started XLA cannot fork safely.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import _raster, _report, _separable
from diffshade._params import Param


def unit_np(*v):
    a = np.asarray(v, float)
    return a / np.linalg.norm(a)


# --- rasterization -------------------------------------------------------------------


def raster(tris, width=4, height=4, z=0.5, inv_w=None):
    """Rasterize triangles given as lists of window (x, y) vertices (y up), all at depth
    ``z`` (a number or one per triangle); the coverage as (H, W) triangle ids, row 0 at
    the top."""
    tris = [np.asarray(t, float) for t in tris]
    zs = np.broadcast_to(np.asarray(z, float), (len(tris),))
    window = np.concatenate([np.c_[t, np.full(3, zt)] for t, zt in zip(tris, zs, strict=True)])
    inv_w = np.ones(len(window)) if inv_w is None else np.asarray(inv_w, float)
    index = np.arange(len(window)).reshape(-1, 3)
    tri, weights, back = _raster.rasterize(window, inv_w, index, width, height)
    return (
        tri.reshape(height, width),
        weights.reshape(height, width, 3),
        back.reshape(height, width),
    )


def covered(tri_ids, t=0):
    """The (x, y) pixels (y up from the bottom row) that show triangle ``t``."""
    height = tri_ids.shape[0]
    return {(x, height - 1 - r) for r, x in zip(*np.nonzero(tri_ids == t), strict=True)}


def test_snap_rounds_to_the_256th_of_a_pixel_half_to_even():
    got = _raster.snap([0.5 / 256, 1.5 / 256, 2.5 / 256, -0.5 / 256, 1.0, 0.3 / 256])
    assert got.tolist() == [0, 2, 2, 0, 256, 0]
    assert got.dtype == np.int64


def test_right_triangle_and_the_open_right_edge():
    """(0,0), (4,0), (0,4): centers (x + .5, y + .5) inside when x + y <= 2; those with
    x + y = 3 lie on the hypotenuse, a right edge, and are left out."""
    tri, _, back = raster([[(0, 0), (4, 0), (0, 4)]])
    assert covered(tri) == {(x, y) for x in range(4) for y in range(4) if x + y <= 2}
    assert not back.any()
    assert (tri == -1).sum() == 10


def test_clockwise_winding_covers_the_same_pixels_as_a_back_face():
    tri, _, back = raster([[(0, 0), (0, 4), (4, 0)]])
    assert covered(tri) == {(x, y) for x in range(4) for y in range(4) if x + y <= 2}
    assert back[tri == 0].all() and not back[tri == -1].any()


def test_top_left_rule_on_edges_through_pixel_centers():
    """Vertices on pixel centers: (.5,.5), (3.5,.5), (.5,3.5). The bottom edge (y = .5)
    and the hypotenuse are not top or left edges: their centers are out; the left edge
    (x = .5) is a left edge: its centers are in."""
    tri, _, _ = raster([[(0.5, 0.5), (3.5, 0.5), (0.5, 3.5)]])
    assert covered(tri) == {(0, 1), (0, 2), (1, 1)}
    # Mirrored top to bottom (and wound CCW again): the horizontal edge is now a top edge.
    tri, _, _ = raster([[(0.5, 3.5), (0.5, 0.5), (3.5, 3.5)]])
    assert covered(tri) == {(0, 3), (0, 2), (0, 1), (1, 3), (1, 2), (2, 3)}
    # Mirrored left to right: the vertical edge is now a right edge, out.
    tri, _, _ = raster([[(3.5, 0.5), (3.5, 3.5), (0.5, 0.5)]])
    assert covered(tri) == {(2, 1), (2, 2), (1, 1)}


def test_a_square_in_two_triangles_covers_each_pixel_once():
    lower = [(0, 0), (4, 0), (4, 4)]
    upper = [(0, 0), (4, 4), (0, 4)]
    a, b = (covered(raster([t])[0]) for t in (lower, upper))
    assert a | b == {(x, y) for x in range(4) for y in range(4)}
    assert not a & b
    # The diagonal's centers (x = y) lie on the shared edge, the lower triangle's left
    # edge (its upper-left side) and the upper triangle's right edge.
    assert {(x, x) for x in range(4)} <= a
    tri, _, _ = raster([lower, upper])
    assert (tri >= 0).all()


def test_screen_and_perspective_correct_weights():
    """At the center (.5, .5) of (0,0), (4,0), (0,4) the screen weights are (3/4, 1/8,
    1/8); with 1/w = (1, 2, 4) they become (3/4, 1/4, 1/2) / (3/2)."""
    tri, w, _ = raster([[(0, 0), (4, 0), (0, 4)]])
    np.testing.assert_allclose(w[3, 0], [0.75, 0.125, 0.125], rtol=1e-15)
    np.testing.assert_allclose(w[2, 1], [0.25, 0.375, 0.375], rtol=1e-15)  # center (1.5, 1.5)
    assert np.all(w[tri == -1] == 0)
    _, w, _ = raster([[(0, 0), (4, 0), (0, 4)]], inv_w=[1, 2, 4])
    np.testing.assert_allclose(w[3, 0], [0.5, 1 / 6, 1 / 3], rtol=1e-14)


def test_depth_interpolates_and_the_nearer_fragment_wins_in_either_order():
    near, far = [(0, 0), (4, 0), (0, 4)], [(0, 0), (4, 0), (4, 4)]
    tri, _, _ = raster([near, far], z=[0.25, 0.75])
    assert tri[3, 0] == 0 and tri[3, 3] == 1  # (0, 0): both; (3, 0): only the far one
    tri, _, _ = raster([far, near], z=[0.75, 0.25])
    assert tri[3, 0] == 1 and tri[3, 3] == 0
    tri, _, _ = raster([near, far], z=[0.5, 0.5])
    assert tri[3, 0] == 0  # GL_LESS: the second at equal depth does not replace the first
    # Depth varies across a triangle: z = x / 4 at the vertices (0, 1, 0) of one, 0.3 for
    # the other; at the center (.5, .5) the first is at 0.125 (nearer), at (2.5, .5) 0.625.
    window = np.array([[0, 0, 0], [4, 0, 1], [0, 4, 0], [0, 0, 0.3], [4, 0, 0.3], [0, 4, 0.3]])
    t, _, _ = _raster.rasterize(window, np.ones(6), np.array([[0, 1, 2], [3, 4, 5]]), 4, 4)
    t = t.reshape(4, 4)
    assert t[3, 0] == 0 and t[3, 2] == 1


@pytest.mark.parametrize("z,drawn", [(-0.1, False), (0.0, True), (0.999, True), (1.0, False)])
def test_depth_range_and_the_cleared_buffer(z, drawn):
    tri, _, _ = raster([[(0, 0), (4, 0), (0, 4)]], z=z)
    assert (tri == 0).any() == drawn


def test_triangles_partly_outside_the_viewport():
    """Only the pixels inside the viewport, up to its last row and column."""
    tri, _, _ = raster([[(-4, -4), (12, -4), (-4, 12)]], width=3, height=2)
    assert (tri == 0).all()
    tri, _, _ = raster([[(2, 1), (9, 1), (2, 9)]], width=3, height=2)
    assert covered(tri) == {(2, 1)}
    tri, _, _ = raster([[(-9, -1), (3, -1), (-9, 11)]], width=3, height=2)  # x + y < 2
    assert covered(tri) == {(0, 0)}
    tri, _, _ = raster([[(5, 5), (9, 5), (5, 9)]], width=3, height=2)
    assert (tri == -1).all()


def test_zero_area_and_thin_triangles_draw_nothing():
    tri, _, _ = raster([[(0, 0), (4, 4), (2, 2)]])
    assert (tri == -1).all()
    tri, _, _ = raster([[(0.6, 0.6), (0.9, 0.6), (0.6, 0.9)]])  # no center inside
    assert (tri == -1).all()


def test_an_irregular_triangle_against_a_point_in_triangle_loop():
    v = np.array([(0.3, 0.7), (6.1, 2.2), (2.45, 5.6)])
    tri, w, _ = raster([v], width=7, height=6)

    def side(a, b, p):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    want = set()
    for x in range(7):
        for y in range(6):
            p = (x + 0.5, y + 0.5)
            s = [side(v[0], v[1], p), side(v[1], v[2], p), side(v[2], v[0], p)]
            assert min(abs(e) for e in s) > 1e-3  # no center on an edge here
            if all(e > 0 for e in s):
                want.add((x, y))
    assert covered(tri) == want and len(want) > 8
    # The weights reproduce the pixel center.
    for x, y in want:
        np.testing.assert_allclose(w[5 - y, x] @ v, [x + 0.5, y + 0.5], rtol=1e-12)


def test_float32_window_coordinates_are_used_in_float64():
    """The same weights as from the coordinates converted to float64 first (float32
    differences of far-apart coordinates would round)."""
    v = np.array([(0.1, 0.3, 0.2), (30.3, 2.7, 0.4), (3.3, 20.1, 0.9)], np.float32)
    index = np.array([[0, 1, 2]])
    a = _raster.rasterize(v, np.ones(3, np.float32), index, 32, 24)
    b = _raster.rasterize(v.astype(np.float64), np.ones(3), index, 32, 24)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert (a[0] == 0).sum() > 100


def test_coverage_and_winding_do_not_depend_on_where_the_triangle_is():
    """A counter-clockwise triangle moved by whole pixels: the same pixels, moved, and
    never a back face."""
    base = np.array([(3.0, 1.0), (1.0, 3.0), (0.0, 0.0)]) + 0.25
    ref = None
    for dx, dy in [(0, 0), (0, 3), (4, 0), (3, 4)]:
        tri, _, back = raster([base + (dx, dy)], width=8, height=8)
        got = {(x - dx, y - dy) for x, y in covered(tri)}
        ref = got if ref is None else ref
        assert got == ref and len(got) > 3, (dx, dy)
        assert not back.any()


def test_the_smallest_triangle_covers_the_pixel_center_on_its_vertex():
    """Vertex a on the center (.5, .5), b and c 1/256 pixel away: twice the area is 1 in
    grid units (the least a triangle can have). Both edges at a run downwards (left
    edges), so the center is covered; the edge function of the third edge there is 1."""
    g = 1 / 256
    tri, w, back = raster([[(0.5, 0.5), (0.5 + g, 0.5 - g), (0.5, 0.5 + g)]], 2, 2)
    assert covered(tri) == {(0, 0)} and not back.any()
    np.testing.assert_allclose(w[1, 0], [1.0, 0.0, 0.0], atol=1e-12)
    # Wound the other way, it is a back face with the same coverage.
    tri, _, back = raster([[(0.5, 0.5), (0.5, 0.5 + g), (0.5 + g, 0.5 - g)]], 2, 2)
    assert covered(tri) == {(0, 0)} and back[1, 0]


def test_triangles_after_one_that_draws_nothing_are_drawn():
    full = [(0, 0), (4, 0), (0, 4)]
    thin = [(0.6, 0.6), (0.9, 0.6), (0.6, 0.9)]  # no pixel center in its bounding box
    tri, _, _ = raster([thin, full])
    assert covered(tri, 1) == {(x, y) for x in range(4) for y in range(4) if x + y <= 2}
    # A sliver between y = x + 0.2 and y = 0.975 x + 0.2: its bounding box holds pixel
    # centers, where y - x is a whole number, but it covers none.
    sliver = [(0.0, 0.2), (4.0, 4.1), (4.0, 4.2)]
    tri, _, _ = raster([sliver])
    assert (tri == -1).all()
    tri, _, _ = raster([sliver, full])
    assert covered(tri, 1) == {(x, y) for x in range(4) for y in range(4) if x + y <= 2}
    # A first triangle whose fragments all fail the depth test.
    tri, _, _ = raster([full, full, [(0, 0), (4, 0), (4, 4)]], z=[0.2, 0.5, 0.5])
    assert (tri == 1).sum() == 0 and tri[3, 3] == 2
    tri, _, _ = raster([full, full], z=[1.5, 0.5])
    assert (tri == 1).sum() == 6


# --- lighting ------------------------------------------------------------------------


def no_ambient():
    return ds.LightModel(ambient=(0.0, 0.0, 0.0, 1.0))


def _shade(scene, P=(0.0, 0.0, 0.0), n=(0.0, 0.0, 1.0), **kw):
    return ds.lighting(scene, np.asarray(P, float), np.asarray(n, float), **kw)


def test_float32_scenes_shade_in_float32():
    """A float32 scene gives float32 colors (nothing promotes them to float64), equal to
    the float64 colors to float32 precision: directional and positional lights, the
    infinite viewer, clamped and not."""
    from diffshade._scene import cast

    lights = (
        ds.Light(position=(0.3, 0.5, 1.0, 0.0), specular=(1, 1, 1)),
        ds.Light(position=(1.0, 2.0, 3.0, 1.0), diffuse=(0.5, 0.5, 0.5)),
    )
    m = ds.Material(diffuse=(0.6, 0.5, 0.4), specular=(1, 1, 1), shininess=8.0)
    for clamp in (True, False):
        s64 = ds.Scene(lights=lights, material=m, clamp=clamp)
        s32 = cast(s64, jnp.float32)
        P, n = [[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]], [[0.0, 0.6, 0.8], [0.0, 0.0, 1.0]]
        c32, t32 = _shade(s32, P, n, terms=True)
        assert c32.dtype == jnp.float32, clamp
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(t32))
        np.testing.assert_allclose(c32, _shade(s64, P, n), rtol=1e-6)


def test_the_w_of_a_light_position_divides_all_of_xyz():
    """(2, 4, 6, 2) is the point (1, 2, 3): the same colors as (1, 2, 3, 1)."""
    m = ds.Material(ambient=(0, 0, 0, 1), diffuse=(1, 1, 1), specular=(1, 1, 1), shininess=5.0)
    s1 = ds.Scene(
        lights=[ds.Light(position=(1, 2, 3, 1))], material=m, light_model=no_ambient(), clamp=False
    )
    s2 = ds.Scene(
        lights=[ds.Light(position=(2, 4, 6, 2))], material=m, light_model=no_ambient(), clamp=False
    )
    P, n = [0.5, -0.5, 0.0], unit_np(0.2, 0.3, 1.0)
    L = unit_np(*(np.array([1, 2, 3]) - P))
    np.testing.assert_allclose(_shade(s2, P, n), _shade(s1, P, n), rtol=1e-14)
    H = unit_np(*(L + [0, 0, 1]))
    np.testing.assert_allclose(_shade(s1, P, n), [n @ L + (n @ H) ** 5] * 3, rtol=1e-13)


def test_a_zero_attenuation_denominator_turns_the_light_off():
    """k_c = 0, k_l = 1 at the light's own position: d = 0, so the denominator is 0. The
    light then adds nothing (not inf): only the emission and the global ambient remain."""
    light = ds.Light(
        position=(0, 0, 0, 1), ambient=(1, 1, 1), constant_attenuation=0.0, linear_attenuation=1.0
    )
    m = ds.Material(ambient=(0.5, 0.5, 0.5), diffuse=(0, 0, 0, 1), emission=(0.1, 0.1, 0.1))
    s = ds.Scene(lights=[light], material=m, clamp=False)
    np.testing.assert_allclose(_shade(s), [0.1 + 0.5 * 0.2] * 3, rtol=1e-14)
    # One unit away: 1 / (0 + 1 * 1) = 1, the ambient 0.5 * 1 is added.
    np.testing.assert_allclose(_shade(s, P=(0, 0, -1)), [0.1 + 0.1 + 0.5] * 3, rtol=1e-14)


def test_no_highlight_where_n_dot_l_is_exactly_zero():
    """f_i = 1 only where n.L > 0: with L perpendicular to n and shininess 0 (0^0 = 1 would
    light every point where f_i = 1) the specular term is 0, as is the diffuse."""
    m = ds.Material(ambient=(0, 0, 0, 1), diffuse=(1, 1, 1), specular=(1, 1, 1), shininess=0.0)
    s = ds.Scene(lights=[ds.Light(position=(1, 0, 0, 0))], material=m, light_model=no_ambient())
    np.testing.assert_array_equal(_shade(s), [0.0, 0.0, 0.0])
    s2 = ds.Scene(lights=[ds.Light(position=(1, 0, 1e-3, 0))], material=m, light_model=no_ambient())
    assert float(_shade(s2)[0]) > 0.9  # just lit: the full highlight


def test_a_zero_normal_has_finite_gradients_with_the_mirror_vector():
    """n = 0 (an interpolated normal can vanish): no light, and finite derivatives."""
    m = ds.Material(ambient=(0, 0, 0, 1), diffuse=(1, 1, 1), specular=(1, 1, 1), shininess=3.0)
    s = ds.Scene(
        lights=[ds.Light(position=(0.3, 0.4, 1, 0))],
        material=m,
        light_model=no_ambient(),
        specular_model="phong",
    )
    f = lambda n: jnp.sum(ds.lighting(s, jnp.zeros(3), n))
    assert float(f(jnp.zeros(3))) == 0.0
    assert np.isfinite(np.asarray(jax.grad(f)(jnp.zeros(3)))).all()


def _terms_scene(**kw):
    return ds.Scene(
        lights=[
            ds.Light(position=(0, 0, 1, 0), ambient=(0.1, 0.2, 0.3), specular=(1, 1, 1)),
            ds.Light(
                position=(0, 0, 2, 1),
                ambient=(0.3, 0.3, 0.3),
                diffuse=(1, 1, 1),
                linear_attenuation=1.0,
            ),
        ],
        material=ds.Material(
            ambient=(0.5, 0.4, 0.2),
            diffuse=(0.5, 0.5, 0.5),
            specular=(0.5, 0.5, 0.5),
            emission=(0.1, 0.0, 0.2),
            shininess=2.0,
        ),
        light_model=ds.LightModel(ambient=(0.2, 0.5, 1.0), **kw),
    )


def test_the_parts_of_the_ambient_by_hand():
    """At P = 0 with n = z: light 0 (directional) and light 1 (at distance 2, 1 / (1 + 2)
    attenuation). Terms holds the emission, a_m * a_g and each light's a_m * a_i * att."""
    _, t = _shade(_terms_scene(), terms=True)
    a_m = np.array([0.5, 0.4, 0.2])
    np.testing.assert_allclose(t.emission, [0.1, 0.0, 0.2])
    np.testing.assert_allclose(t.global_ambient, a_m * [0.2, 0.5, 1.0], rtol=1e-14)
    np.testing.assert_allclose(t.ambient[0], a_m * [0.1, 0.2, 0.3], rtol=1e-14)
    np.testing.assert_allclose(t.ambient[1], a_m * 0.3 / 3, rtol=1e-14)
    want = [0.1, 0.0, 0.2] + a_m * [0.2, 0.5, 1.0] + a_m * [0.1, 0.2, 0.3] + a_m * 0.1
    np.testing.assert_allclose(t.emission_ambient, want, rtol=1e-14)
    np.testing.assert_allclose(t.diffuse[1], [0.5 / 3] * 3, rtol=1e-14)
    np.testing.assert_allclose(t.specular[0], [0.5] * 3, rtol=1e-14)  # n.H = 1


def test_terms_take_the_shape_of_the_points_or_of_the_normals():
    """One point with two normals, or two points with one normal: the color and the
    emission and ambient terms have shape (2, 3)."""
    s = _terms_scene()
    for P, n in (([0, 0, 0], [[0, 0, 1], [0, 0.6, 0.8]]), ([[0, 0, 0], [0, 0, -1]], [0, 0, 1])):
        c, t = _shade(s, P, n, terms=True)
        assert c.shape == (2, 3)
        for x in (t.emission_ambient, t.emission, t.global_ambient, *t.ambient):
            assert x.shape == (2, 3)


def test_separate_specular_color_clamps_each_then_the_sum():
    """primary 0.7 (0.2 emission + 0.5 diffuse), secondary 0.8 (n.H = 1): separate colors
    give clamp(0.7 + 0.8) = 1, unclamped 1.5; a primary of -0.3 is clamped to 0 first."""
    m = ds.Material(
        ambient=(0, 0, 0, 1),
        diffuse=(0.5, 0.5, 0.5),
        specular=(0.8, 0.8, 0.8),
        emission=(0.2, 0.2, 0.2),
        shininess=1.0,
    )
    lm = ds.LightModel(ambient=(0, 0, 0, 1), color_control="separate_specular_color")
    light = ds.Light(position=(0, 0, 1, 0))
    for clamp, want in ((True, 1.0), (False, 1.5)):
        s = ds.Scene(lights=[light], material=m, light_model=lm, clamp=clamp)
        np.testing.assert_allclose(_shade(s), [want] * 3, rtol=1e-14)
    m2 = ds.Material(
        ambient=(0, 0, 0, 1),
        diffuse=(-0.5, -0.5, -0.5),
        specular=(0.8, 0.8, 0.8),
        emission=(0.0, 0.0, 0.0),
        shininess=1.0,
    )
    for clamp, want in ((True, 0.8), (False, 0.3)):
        s = ds.Scene(lights=[light], material=m2, light_model=lm, clamp=clamp)
        np.testing.assert_allclose(_shade(s), [want] * 3, rtol=1e-14)


def test_separate_specular_color_without_lights():
    m = ds.Material(ambient=(0.5, 0.5, 0.5), emission=(0.9, 0.1, 0.0))
    lm = ds.LightModel(ambient=(1.0, 1.0, 1.0), color_control="separate_specular_color")
    for clamp, want in ((True, [1.0, 0.6, 0.5]), (False, [1.4, 0.6, 0.5])):
        s = ds.Scene(lights=[], material=m, light_model=lm, clamp=clamp)
        np.testing.assert_allclose(_shade(s), want, rtol=1e-14)


def test_the_lighting_functions_defaults():
    """Called without options: Blinn's half vector, RGB, GL_SINGLE_COLOR, clamped."""
    from diffshade import _lighting

    s = ds.Scene(
        lights=[
            ds.Light(position=(0.6, 0, 0.8, 0), diffuse=(2, 0.5, 0.5), specular=(0.5, 0.5, 0.5))
        ],
        material=ds.Material(
            ambient=(0, 0, 0, 1), diffuse=(1, 1, 1), specular=(1, 1, 1), shininess=4.0
        ),
        light_model=no_ambient(),
    )
    z, one = jnp.zeros(()), jnp.ones(())
    P, n = ds.Vec3(z, z, z), ds.Vec3(z, z, one)
    t = _lighting.lighting_terms(P, n, s.material, s.lights, s.light_model)
    H = unit_np(0.6, 0, 1.8)
    hl = 0.5 * H[2] ** 4
    np.testing.assert_allclose(t.specular[0], [hl] * 3, rtol=1e-14)  # Blinn, not R.V
    assert t.diffuse[0].shape == (3,)
    np.testing.assert_allclose(t.diffuse[0], [1.6, 0.4, 0.4], rtol=1e-14)
    total = 1.6 + hl
    np.testing.assert_allclose(_lighting.combine(t), [1.0, 0.4 + hl, 0.4 + hl])
    primary, secondary = _lighting.vertex_colors(t)
    assert secondary is None
    np.testing.assert_allclose(primary, _lighting.combine(t))
    p, q = _lighting.vertex_colors(t, clamp=False, color_control="separate_specular_color")
    np.testing.assert_allclose(_lighting.color_sum(p, q), [1.0, 0.4 + hl, 0.4 + hl])
    np.testing.assert_allclose(_lighting.color_sum(p, q, clamp=False)[0], total, rtol=1e-14)
    np.testing.assert_allclose(_lighting.color_sum(p, None), p)
    sep = _lighting.combine(t, color_control="separate_specular_color")
    np.testing.assert_allclose(sep, [1.0, 0.4 + hl, 0.4 + hl], rtol=1e-14)


def test_clamp01_values_and_gradients_at_the_ends():
    """1 inside [0, 1], the ends included (never halved), 0 outside."""
    from diffshade import _lighting

    c = jnp.array([-0.5, 0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(_lighting.clamp01(c), [0.0, 0.0, 0.5, 1.0, 1.0])
    g = jax.vmap(jax.grad(_lighting.clamp01))(c)
    np.testing.assert_array_equal(g, [0.0, 1.0, 1.0, 1.0, 0.0])
    assert _lighting.clamp01(c.astype(jnp.float32)).dtype == jnp.float32


# --- closed-form colors: nonnegative least squares -----------------------------------


def _random_nnls(K, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(12, K))
    y = rng.normal(size=12)
    return A, y


def _solve(G, b, tie=0.0):
    K = len(b)
    x = _separable.nnls_solve(
        [[jnp.asarray(G[i, j])[None] for j in range(K)] for i in range(K)],
        [jnp.asarray(b[i])[None] for i in range(K)],
        tie,
    )
    return np.array([np.asarray(v)[0] for v in x])


@pytest.mark.parametrize("K", [1, 2, 3, 4, 6])
def test_nnls_matches_scipy(K):
    from scipy.optimize import nnls

    active = []
    for seed in range(6):
        A, y = _random_nnls(K, seed)
        want, _ = nnls(A, y)
        active.append(0 < np.count_nonzero(want) < K)
        got = _solve(A.T @ A, A.T @ y)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert K == 1 or any(active)  # some bound is active, some not


def test_nnls_over_channels_at_once():
    """Each channel (a trailing axis) is its own problem: (1, 2) -> x = b / diag."""
    G = [[jnp.array([2.0, 4.0]), jnp.array([0.0, 0.0])], [jnp.array([0.0, 0.0]), jnp.ones(2)]]
    b = [jnp.array([1.0, -1.0]), jnp.array([3.0, 0.5])]
    x = _separable.nnls_solve(G, b)
    np.testing.assert_allclose(np.asarray(x[0]), [0.5, 0.0])
    np.testing.assert_allclose(np.asarray(x[1]), [3.0, 0.5])


def test_nnls_tie_goes_to_the_smaller_support():
    """One color, G = 1, b = 1e-3: x = 1e-3 saves 1e-6 in cost; a tie of 2e-6 per color
    makes x = 0 cheaper, a tie of 5e-7 does not."""
    G, b = np.array([[1.0]]), np.array([1e-3])
    np.testing.assert_allclose(_solve(G, b), [1e-3])
    np.testing.assert_allclose(_solve(G, b, 2e-6), [0.0])
    np.testing.assert_allclose(_solve(G, b, 5e-7), [1e-3])
    # Two colors: the full support saves 2 (x = (1, 1)), one color alone 1: with a tie
    # of 0.6 per color the full support still wins (2 - 1.2 > 1 - 0.6), with 1.5 none does.
    G2, b2 = np.eye(2), np.ones(2)
    np.testing.assert_allclose(_solve(G2, b2, 0.6), [1.0, 1.0])
    np.testing.assert_allclose(_solve(G2, b2, 1.5), [0.0, 0.0])


def test_nnls_with_more_colors_is_the_unconstrained_solve():
    K = _separable.NNLS_MAX_COLORS + 1
    A, y = _random_nnls(K, 3)
    G, b = A.T @ A, A.T @ y
    np.testing.assert_allclose(_solve(G, b), np.linalg.solve(G, b), rtol=1e-9)


@pytest.mark.parametrize("K", [1, 2, 3, 5])
def test_spd_solve_matches_numpy(K):
    rng = np.random.default_rng(K)
    A = rng.normal(size=(K + 3, K))
    G = A.T @ A + 0.1 * np.eye(K)
    b = rng.normal(size=K)
    x = _separable._spd_solve(
        [[jnp.asarray(G[i, j]) for j in range(K)] for i in range(K)],
        [jnp.asarray(v) for v in b],
    )
    np.testing.assert_allclose(np.array([float(v) for v in x]), np.linalg.solve(G, b), rtol=1e-10)


def test_spd_solve_of_a_zero_system_is_zero_not_nan():
    x = _separable._spd_solve([[jnp.asarray(0.0)]], [jnp.asarray(0.0)])
    assert float(x[0]) == 0.0


# --- closed-form colors on a rendered scene ------------------------------------------

SMALL = ds.Viewport(10, 10)


def separable_jit(u, problem):
    """``_separable._separable``, compiled (the module attribute is looked up per call, so
    a mutant's trampoline is what gets traced)."""
    import equinox as eqx

    return eqx.filter_jit(lambda u, p: _separable._separable(u, p))(u, problem)


def make_problem(
    scene, free, linear, *, start=None, log=False, dtype=jnp.float64, image=None, weight=None
):
    """The fit's problem for a render of ``scene`` (or ``image``), from the scene ``start``
    (default: ``scene`` itself)."""
    from diffshade import _fit, _params

    start = scene if start is None else start
    params = _params.resolve(start, free)
    image = np.asarray(ds.render(scene)) if image is None else image
    view, *_ = _fit._prepare_view(0, ds.View(start, image, weight), dtype, True, False)
    return _fit._Problem(views=(view,), params=params, linear=tuple(linear), log=log), image


def with_shininess(scene, s):
    import equinox as eqx

    return eqx.tree_at(lambda t: t.material.shininess, scene, jnp.asarray(s, jnp.float64))


def _two_lights(viewport=SMALL, **kw):
    return ds.Scene(
        **kw,
        viewport=viewport,
        geometry=ds.Sphere(),
        lights=(
            ds.Light(position=(1.0, 1.0, 1.0, 0.0), diffuse=(0.4, 0.3, 0.2), specular=(0, 0, 0)),
            ds.Light(
                position=(-1.0, 0.5, 2.0, 1.0),
                linear_attenuation=0.5,
                ambient=(0.1, 0.2, 0.3),
                diffuse=(0.3, 0.25, 0.2),
                specular=(0.5, 0.4, 0.3),
            ),
        ),
        material=ds.Material(
            ambient=(0.3, 0.2, 0.1),
            diffuse=(0.5, 0.6, 0.7),
            specular=(0.6, 0.5, 0.4),
            emission=(0.05, 0.1, 0.02),
            shininess=12.0,
        ),
        light_model=ds.LightModel(ambient=(0.2, 0.1, 0.3)),
    )


FREE_ALL = (
    "material.emission,material.ambient,lights[0].diffuse,material.specular,material.shininess"
)
TRUTH_ALL = np.array([0.05, 0.1, 0.02, 0.3, 0.2, 0.1, 0.4, 0.3, 0.2, 0.6, 0.5, 0.4])


@pytest.mark.parametrize("log", [False, True])
def test_closed_form_colors_are_the_truth_at_the_true_shininess(log):
    """Every part of the lighting equation has its owner here: the emission, the global
    and light 1's ambient (material.ambient), light 0's diffuse (its own color), light 1's
    diffuse and specular (the material's). From a start at shininess 30, the closed form
    at the true shininess (12, solved as log(12) with ``log``) gives the true colors and
    zero residuals."""
    scene = _two_lights()
    problem, _ = make_problem(
        scene, FREE_ALL, (0, 1, 2, 3), start=with_shininess(scene, 30.0), log=log
    )
    u = jnp.array([math.log(12.0) if log else 12.0])
    res, theta = separable_jit(u, problem)
    np.testing.assert_allclose(np.asarray(theta), TRUTH_ALL, rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(np.asarray(res))) < 1e-10
    assert res.shape == (problem.views[0].target.size,)
    # At the start's shininess the residuals are not zero.
    res2, _ = separable_jit(jnp.array([math.log(30.0) if log else 30.0]), problem)
    assert np.max(np.abs(np.asarray(res2))) > 1e-3
    # All parameters back in their order, in natural units.
    np.testing.assert_allclose(
        np.asarray(_separable._assemble(problem, u, theta)), [*TRUTH_ALL, 12.0], rtol=1e-8
    )


def test_closed_form_with_a_free_light_position_solved_with_log():
    """A position is solved as it is, also where bounded parameters are solved as logs:
    at the true position of light 1 the closed-form colors are the truth."""
    scene = _two_lights()
    problem, _ = make_problem(scene, "material.diffuse,lights[1].position", (0,), log=True)
    res, theta = separable_jit(jnp.array([-1.0, 0.5, 2.0]), problem)
    np.testing.assert_allclose(np.asarray(theta), [0.5, 0.6, 0.7], rtol=1e-8)
    assert np.max(np.abs(np.asarray(res))) < 1e-10


def test_closed_form_in_float32():
    scene = _two_lights()
    problem, _ = make_problem(
        scene, FREE_ALL, (0, 1, 2, 3), start=with_shininess(scene, 30.0), dtype=jnp.float32
    )
    res, theta = separable_jit(jnp.array([12.0], jnp.float32), problem)
    assert theta.dtype == res.dtype == jnp.float32
    # Emission and ambient are nearly collinear here: float32 keeps 3 digits of them.
    np.testing.assert_allclose(np.asarray(theta), TRUTH_ALL, rtol=5e-3, atol=1e-3)


def test_closed_form_with_footprints_over_a_clear_color():
    """Antialiased pixels (2 x 2 samples) at the silhouette mix in the clear color, which
    no fitted color scales: it is part of the fixed rest."""
    scene = _two_lights(ds.Viewport(8, 8), samples_per_pixel=4, clear_color=(0.3, 0.2, 0.1, 1))
    problem, _ = make_problem(scene, FREE_ALL, (0, 1, 2, 3), start=with_shininess(scene, 30.0))
    from diffshade._geometry import Footprints

    assert isinstance(problem.views[0].frags, Footprints)
    res, theta = separable_jit(jnp.array([12.0]), problem)
    np.testing.assert_allclose(np.asarray(theta), TRUTH_ALL, rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(np.asarray(res))) < 1e-10


def test_closed_form_is_the_weighted_least_squares_optimum():
    """Noisy targets and uneven weights: at the closed-form colors the residuals equal
    the plain problem's there, and the gradient of the weighted sum of squares with
    respect to each positive color is 0 (J^T r = 0, J by JAX's jacfwd of the plain
    residuals). Scaling all weights by 1e-12 changes nothing."""
    from diffshade import _fit, _problem

    scene = _two_lights(clamp=False)
    free = "material.diffuse,material.specular,material.shininess"
    rng = np.random.default_rng(1)
    image = np.asarray(ds.render(scene))
    image = image + 0.02 * rng.normal(size=image.shape)
    weight = rng.uniform(0.2, 2.0, size=image.shape[:2])
    sep, _ = make_problem(scene, free, (0, 1), image=image, weight=weight)
    res, theta = separable_jit(jnp.array([12.0]), sep)
    plain = _fit._Problem(views=sep.views, params=sep.params, linear=())
    x = jnp.concatenate([theta, jnp.array([12.0])])
    r = _problem._residuals(x, plain)
    np.testing.assert_allclose(np.asarray(res), np.asarray(r), rtol=1e-10, atol=1e-12)
    g = np.asarray(jax.jacfwd(lambda t: _problem._residuals(t, plain))(x)).T @ np.asarray(r)
    assert np.all(np.asarray(theta) > 0.05)
    np.testing.assert_allclose(g[:6], 0.0, atol=1e-10)
    assert abs(g[6]) > 1e-6  # the shininess is not at its optimum: only the colors are
    tiny, _ = make_problem(scene, free, (0, 1), image=image, weight=weight * 1e-12)
    _, theta_tiny = separable_jit(jnp.array([12.0]), tiny)
    np.testing.assert_allclose(np.asarray(theta_tiny), np.asarray(theta), rtol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_a_color_the_images_lack_is_exactly_zero(dtype):
    """No specular in the images: the closed form's specular is 0 exactly (not a rounding
    error of either sign), so that the fit reports it on its bound. With light 0 at the
    second and third positions, one channel's unconstrained solution is +2e-14 in
    float64 on the machine this was written on: the tie (a larger support must be
    cheaper by more than rounding) makes it 0."""
    import equinox as eqx

    free = "material.diffuse,material.specular,material.shininess"
    for pos in (
        (1.0, 1.0, 1.0, 0.0),
        (-0.4767757315013672, -0.4030177131717534, 1.5, 0.0),
        (-0.8287016657127513, -0.5263789868078006, 1.5, 0.0),
    ):
        scene = eqx.tree_at(lambda t: t.material.specular, _two_lights(), jnp.zeros(4))
        scene = eqx.tree_at(lambda t: t.lights[0].position, scene, jnp.asarray(pos))
        problem, _ = make_problem(scene, free, (0, 1), dtype=dtype)
        _, theta = separable_jit(jnp.array([12.0], dtype), problem)
        np.testing.assert_array_equal(np.asarray(theta)[3:], 0.0)
        np.testing.assert_allclose(np.asarray(theta)[:3], [0.5, 0.6, 0.7], rtol=1e-4)


def test_closed_form_with_the_light_colors_free_and_no_nonlinear_part():
    """lights[1].ambient and light_model.ambient free, everything else fixed: no
    nonlinear parameter at all."""
    scene = _two_lights()
    problem, _ = make_problem(
        scene, "lights[1].ambient,light_model.ambient,lights[1].diffuse", (0, 1, 2)
    )
    res, theta = separable_jit(jnp.zeros(0), problem)
    want = [0.1, 0.2, 0.3, 0.2, 0.1, 0.3, 0.3, 0.25, 0.2]
    np.testing.assert_allclose(np.asarray(theta), want, rtol=1e-8)
    assert np.max(np.abs(np.asarray(res))) < 1e-10
    got = _separable._assemble(problem, jnp.zeros(0), theta)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-8)


def test_assemble_puts_each_value_in_its_parameter_order():
    """Nonlinear and linear parameters interleaved; with ``log`` the nonlinear ones are
    exponentiated."""
    scene = _two_lights()
    free = "material.shininess,material.diffuse,lights[1].linear_attenuation,material.specular,"
    free += "lights[1].quadratic_attenuation"
    problem, _ = make_problem(scene, free, linear=(1, 3))
    got = _separable._assemble(problem, jnp.array([7.0, 0.25, 0.5]), jnp.arange(6.0))
    np.testing.assert_array_equal(np.asarray(got), [7.0, 0, 1, 2, 0.25, 3, 4, 5, 0.5])
    problem_log = _separable._Problem(
        views=problem.views, params=problem.params, linear=problem.linear, log=True
    )
    u = jnp.array([math.log(7.0), 0.0, math.log(0.5)])
    got = _separable._assemble(problem_log, u, jnp.arange(6.0))
    np.testing.assert_allclose(np.asarray(got), [7.0, 0, 1, 2, 1.0, 3, 4, 5, 0.5], rtol=1e-14)


def test_owner_of_each_part():
    lin = [Param(n, 3, "color") for n in ("light_model.ambient", "lights[2].diffuse")]
    assert _separable._owner_of_part("global_ambient", None, lin) == 0
    assert _separable._owner_of_part("diffuse", 2, lin) == 1
    assert _separable._owner_of_part("diffuse", 1, lin) is None
    assert _separable._owner_of_part("ambient", 2, lin) is None
    assert _separable._owner_of_part("emission", None, lin) is None
    lin2 = [Param("material.specular", 3, "color"), Param("lights[0].ambient", 3, "color")]
    assert _separable._owner_of_part("specular", 5, lin2) == 0
    assert _separable._owner_of_part("ambient", 0, lin2) == 1
    lin3 = [Param("lights[0].specular", 3, "color"), Param("material.diffuse", 3, "color")]
    assert _separable._owner_of_part("diffuse", 0, lin3) == 1
    assert _separable._owner_of_part("specular", 0, lin3) == 0
    assert _separable._owner_of_part("specular", 1, lin3) is None


# --- uncertainty ---------------------------------------------------------------------


def _unc(s, Vt, sigma=0.1, scale=None, owners=None, tolerance=math.inf, target_eps=0.0):
    s = np.atleast_2d(np.asarray(s, float))
    k = s.shape[1]
    Vt = np.asarray(Vt, float).reshape(1, k, k)
    scale = np.ones((1, k)) if scale is None else np.asarray(scale, float).reshape(1, k)
    owners = owners or [f"p{j}" for j in range(k)]
    return _report.uncertainty(owners, s, Vt, scale, np.array([sigma]), tolerance, target_eps)


def test_uncertainty_of_a_diagonal_problem():
    """J = diag(2, 1) (already scaled), sigma 0.1: errors sigma / s, no correlation."""
    u = _unc([2.0, 1.0], np.eye(2))
    np.testing.assert_allclose(u["errors"], [[0.05, 0.1]], rtol=1e-14)
    np.testing.assert_allclose(u["covariance"], [np.diag([0.0025, 0.01])], rtol=1e-14)
    np.testing.assert_allclose(u["correlation"], [np.eye(2)], atol=1e-15)
    assert u["undetermined"] == [[]]
    assert u["rank"].tolist() == [2] and u["condition_number"].tolist() == [2.0]


def test_uncertainty_with_rotation_and_scale():
    """V rotated by 45 degrees: cov = V diag(1/s^2) V^T sigma^2, then scaled by the
    parameters' sizes (3, 0.5). By hand: diag(1/4, 1) rotated is [[5/8, -3/8], [-3/8,
    5/8]]."""
    r = 1 / math.sqrt(2)
    Vt = [[r, r], [-r, r]]
    u = _unc([2.0, 1.0], Vt, sigma=0.2, scale=[3.0, 0.5])
    base = np.array([[5 / 8, -3 / 8], [-3 / 8, 5 / 8]]) * 0.04
    cov = base * np.outer([3.0, 0.5], [3.0, 0.5])
    np.testing.assert_allclose(u["covariance"][0], cov, rtol=1e-13)
    np.testing.assert_allclose(u["errors"][0], np.sqrt(np.diag(cov)), rtol=1e-13)
    np.testing.assert_allclose(u["correlation"][0], [[1, -0.6], [-0.6, 1]], rtol=1e-13)


def test_uncertainty_of_a_singular_direction():
    """s = (1, 1e-14): the second direction, (0.6, 0.8) over the last two columns, is
    numerically singular; p1 and p2 are undetermined (one group), p0 is not."""
    Vt2 = np.array([[1, 0, 0], [0, -0.8, 0.6], [0, 0.6, 0.8]])
    u = _unc([1.0, 1.0, 1e-14], Vt2, owners=["a", "b", "c"])
    assert u["undetermined"] == [[["b", "c"]]]
    assert u["errors"][0, 0] == pytest.approx(0.1) and np.isinf(u["errors"][0, 1:]).all()
    assert u["rank"].tolist() == [2]
    assert u["condition_number"][0] == pytest.approx(1e14)
    # The covariance leaves the singular direction out (1/s^2 of it is not added).
    cov = 0.01 * np.outer(Vt2[0], Vt2[0]) + 0.01 * np.outer(Vt2[1], Vt2[1])
    np.testing.assert_allclose(u["covariance"][0], cov, atol=1e-15)
    np.testing.assert_allclose(np.diag(u["correlation"][0]), 1.0)


def test_uncertainty_picks_the_parameters_of_a_direction_by_a_fifth_of_its_largest():
    """A singular direction (1, 0.2, 0.1): |v| >= 0.2 max picks the first two (0.2 is
    exactly a fifth of 1), not the third."""
    Vt = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.2, 0.1]])
    u = _unc([1.0, 1.0, 0.0], Vt, owners=["a", "b", "c"])
    assert u["undetermined"] == [[["a", "b"]]]
    u = _unc([1.0, 1.0, 0.0], -Vt, owners=["a", "b", "c"])  # the sign does not matter
    assert u["undetermined"] == [[["a", "b"]]]
    Vt[2] = [0.5, 0.1, 0.05]  # a fifth of 0.5 is 0.1
    u = _unc([1.0, 1.0, 0.0], Vt, owners=["a", "b", "c"])
    assert u["undetermined"] == [[["a", "b"]]]


def test_undetermined_groups_merge_and_keep_the_owners_order():
    """Two singular directions sharing parameter 'b' make one group, in the owners' order;
    a parameter with two numbers ('a') appears once."""
    r = 1 / math.sqrt(2)
    Vt = np.array([[0, 0, 0, 1], [0, 0, r, r], [r, -r, 0, 0], [r, r, 0, 0]])
    # Columns: a[0], b, a[1], c. Directions 2 and 3 (singular) hold {a, b} each, merged.
    u = _unc([1.0, 0.5, 0.0, 0.0], Vt, owners=["a", "b", "a", "c"])
    assert u["undetermined"] == [[["a", "b"]]]
    Vt2 = np.array([[r, r, 0, 0], [0, 0, 0, 1], [0, r, r, 0], [r, 0, 0, -r]])
    u2 = _unc([1.0, 0.5, 0.0, 0.0], Vt2, owners=["c", "b", "a", "d"])
    # Singular directions {b, a} and {c, d}: separate groups.
    assert u2["undetermined"] == [[["b", "a"], ["c", "d"]]]
    Vt3 = np.array([[0, 0, 0, 1], [0, 0, 1, 0], [0, r, r, 0], [r, r, 0, 0]])
    u3 = _unc([1.0, 0.5, 1e-20, 0.0], Vt3, owners=["c", "b", "a", "d"])
    assert u3["undetermined"] == [[["c", "b", "a"]]]


def test_singular_threshold_follows_the_targets_precision():
    """A direction is singular at s <= smax * max(1e3 eps64, 10 eps_target)."""
    eps32 = float(np.finfo(np.float32).eps)
    edge = 10 * eps32  # exactly representable: the comparison is <=
    for s2, target_eps, singular in [
        (edge, eps32, True),
        (2 * edge, eps32, False),
        (edge, 0.0, False),
        (1e3 * np.finfo(np.float64).eps, 0.0, True),
        (2e3 * np.finfo(np.float64).eps, 0.0, False),
        (1000.5 * np.finfo(np.float64).eps, 0.0, False),
        (10.5 * eps32, eps32, False),
    ]:
        u = _unc([1.0, s2], np.eye(2), sigma=0.0, target_eps=target_eps)
        assert (u["rank"][0] == 1) == singular, (s2, target_eps)
        assert np.isinf(u["errors"][0, 1]) == singular


def test_relative_error_tolerance():
    """sigma / s > tolerance is undetermined; at equality it is not."""
    u = _unc([2.0, 1.0], np.eye(2), sigma=0.5, tolerance=0.5)
    assert u["undetermined"] == [[]] and np.isfinite(u["errors"]).all()
    u = _unc([2.0, 1.0], np.eye(2), sigma=0.5, tolerance=0.4999)
    assert u["undetermined"] == [[["p1"]]]
    assert u["errors"][0, 0] == pytest.approx(0.25) and np.isinf(u["errors"][0, 1])
    assert u["rank"].tolist() == [2]  # uncertain, not singular
    np.testing.assert_allclose(u["covariance"][0], np.diag([0.0625, 0.0]))
    # Small singular values: 0.1 / 0.5 = 0.2 > 0.15.
    u = _unc([0.5, 0.25], np.eye(2), sigma=0.1, tolerance=0.15)
    assert u["undetermined"] == [[["p0"], ["p1"]]]
    u = _unc([0.5, 0.25], np.eye(2), sigma=0.1, tolerance=0.45)
    assert u["undetermined"] == [[]]


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_uncertainty_with_nothing_seen_and_with_no_columns():
    u = _unc([0.0, 0.0], np.eye(2))
    assert u["rank"].tolist() == [0] and np.isinf(u["errors"]).all()
    assert np.isinf(u["condition_number"][0])
    assert u["undetermined"] == [[["p0"], ["p1"]]]
    np.testing.assert_array_equal(u["correlation"][0], np.eye(2))
    e = _report.uncertainty(
        [], np.zeros((2, 0)), np.zeros((2, 0, 0)), np.zeros((2, 0)), np.ones(2), 1.0, 0.0
    )
    assert e["errors"].shape == (2, 0) and e["rank"].tolist() == [0, 0]
    assert np.isinf(e["condition_number"]).all() and e["undetermined"] == [[], []]


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_uncertainty_of_several_items_at_once():
    s = np.array([[2.0, 1.0], [4.0, 0.0]])
    Vt = np.stack([np.eye(2), np.eye(2)])
    u = _report.uncertainty(["a", "b"], s, Vt, np.ones((2, 2)), np.array([0.1, 0.2]), 1.0, 0.0)
    np.testing.assert_allclose(u["errors"][0], [0.05, 0.1])
    assert u["errors"][1, 0] == pytest.approx(0.05) and np.isinf(u["errors"][1, 1])
    assert u["undetermined"] == [[], [["b"]]]
    assert u["rank"].tolist() == [2, 1]
    assert u["condition_number"][0] == 2.0 and np.isinf(u["condition_number"][1])


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_uncertainty_of_huge_values_is_infinite_not_nan():
    """A fit that ran off to huge values: infinite errors and covariances, correlations
    0 off the diagonal, and no floating-point warnings."""
    u = _unc([1e-150, 1e-151], np.eye(2), sigma=1.0, scale=[1e200, 1e200])
    assert np.isinf(u["errors"]).all() and not np.isnan(u["covariance"]).any()
    np.testing.assert_array_equal(u["correlation"][0], np.eye(2))


def test_uncertainty_of_one_column():
    u = _unc([2.0], [[1.0]], sigma=0.1, scale=[3.0])
    np.testing.assert_allclose(u["errors"], [[0.15]], rtol=1e-14)
    assert u["condition_number"].tolist() == [1.0] and u["rank"].tolist() == [1]


# --- the residuals' floor and the bounds ---------------------------------------------


def test_rounding_floor():
    def approx(x):
        return pytest.approx(x, rel=1e-12, abs=0)

    k = _report.RENDER_ROUNDING / math.sqrt(12)
    e64, e32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)
    assert _report.rounding_floor([], 0.0, np.float64) == approx(k * e64)
    assert _report.rounding_floor([], 1e-3, np.float64) == 1e-3
    img32 = np.array([[0.5, 3.0], [np.inf, -np.nan]], np.float32)
    assert _report.rounding_floor([img32], 0.0, np.float64) == approx(3 * k * e32)
    img = np.array([-4.0, 0.5])
    assert _report.rounding_floor([img], 0.0, np.float32) == approx(4 * k * e32)
    assert _report.rounding_floor([np.array([0.25])], 0.0, np.float64) == approx(k * e64)
    assert _report.rounding_floor([np.full(2, np.nan)], 0.0, np.float64) == approx(k * e64)
    # Integer images (8-bit): their quantum is given, their values do not count.
    assert _report.rounding_floor([np.array([200], np.uint8)], 0.0, np.float64) == approx(k * e64)
    assert _report.rounding_floor([img], 0.0, np.float64, rtol=1e-6) == approx(4e-6)
    assert _report.rounding_floor([img, img32], 0.0, np.float64, 1e-9) == approx(4 * k * e32)


def test_quantum_of_a_target():
    """The targets' quantization: 8-bit steps for uint8 and for floats on the 8-bit
    levels (to 1e-6 of a step), else the float type's rounding at the largest value."""
    from diffshade import _fit

    step = 1 / 255 / math.sqrt(12)
    rng = np.random.default_rng(0)
    levels = rng.integers(0, 256, size=(40, 30, 3)) / 255.0
    assert _fit._quantum(levels, False, levels) == step
    assert _fit._quantum(levels.astype(np.uint8), True, levels.astype(np.uint8)) == step
    assert _fit._quantum(levels + 2e-7 / 255, False, levels) == step  # within 1e-6 of a step
    off = levels.copy()
    off[17, 11, 1] += 0.3 / 255  # one value between levels, off the strided sample
    eps = np.finfo(np.float64).eps / math.sqrt(12)
    assert _fit._quantum(off, False, off) == pytest.approx(eps * max(1.0, off.max()), rel=1e-12)
    f32 = off.astype(np.float32)
    e32 = np.finfo(np.float32).eps / math.sqrt(12)
    assert _fit._quantum(off * 3, False, f32) == pytest.approx(e32 * 3 * off.max(), rel=1e-12)
    bad = levels.copy()
    bad[0, 0, 0] = np.nan  # not finite: not on the levels; the finite values count
    assert _fit._quantum(bad, False, bad) == pytest.approx(eps, rel=1e-12)
    assert _fit._quantum(levels[:2, :2, :3], False, levels) == pytest.approx(eps)  # 12 values
    # Decoded 8-bit values lie in [0, 1]: whole numbers above are a float image's, and
    # values near the largest float are checked without overflowing (no warning).
    assert _fit._quantum(levels * 255, False, levels) == pytest.approx(eps * 255)
    huge = np.full((40, 30, 3), 1e307)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _fit._quantum(huge, False, huge) == pytest.approx(eps * 1e307, rel=1e-12)


def test_at_bound():
    params = (
        Param("material.diffuse", 3, "color"),
        Param("lights[0].position", 3, "position"),
        Param("material.shininess", 1, "positive"),
    )
    theta = np.array(
        [
            [0.0, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0],
            [0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 2.0],
            [-1e-300, 0.0, 0.0, 1.0, 1.0, 1.0, 1e-300],
        ]
    )
    on, names = _report.at_bound(params, theta)
    np.testing.assert_array_equal(
        on,
        [
            [1, 1, 1, 0, 0, 0, 1],
            [1, 0, 1, 0, 0, 0, 0],
            [1, 1, 1, 0, 0, 0, 0],
        ],
    )
    assert names == [["material.diffuse", "material.shininess"], [], ["material.diffuse"]]


def test_target_eps():
    class V:
        def __init__(self, dtype):
            self.target = np.zeros(2, dtype)

    class P:
        def __init__(self, dtype):
            self.views = (V(dtype), V(np.float16))

    assert _report._target_eps(P(np.float32)) == float(np.finfo(np.float32).eps)
    assert _report._target_eps(P(np.float64)) == float(np.finfo(np.float64).eps)


# --- the summary of an optimum -------------------------------------------------------


def test_summarize_against_finite_differences():
    """On a small render with some pixels masked (weight 0) and one not finite: the count,
    the residual sum of squares, finiteness and the R factor (R^T R = J^T J over the used
    rows), with J by central differences."""
    from diffshade import _fit, _problem
    from diffshade._verdict import moran_sums, neighbours
    from tests.helpers import central_difference

    scene = _two_lights(ds.Viewport(6, 6))
    problem, image = make_problem(scene, "material.diffuse,material.shininess", linear=())
    v = problem.views[0]
    rng = np.random.default_rng(0)
    target = np.asarray(v.target) + 0.01 * rng.normal(size=v.target.shape)
    sqrt_w = np.asarray(v.sqrt_w).copy()
    sqrt_w[:3] = 0.0
    target[5, 1] = np.nan  # a used residual that is not finite
    views = (
        _fit._View(
            scene=v.scene,
            frags=v.frags,
            target=jnp.asarray(target),
            sqrt_w=jnp.asarray(sqrt_w),
            nb=v.nb,
        ),
    )
    prob = _fit._Problem(views=views, params=problem.params, linear=())
    theta = jnp.array([0.45, 0.55, 0.75, 11.0])
    s = _report._summarize(theta, prob)
    f = jax.jit(lambda t: _problem._residuals(t, prob))
    J = np.asarray(central_difference(f, theta, 1e-6))
    r = np.asarray(f(theta))
    used = (np.broadcast_to(sqrt_w, target.shape) > 0).reshape(-1) & np.isfinite(r)
    assert int(s.n) == used.sum() == (sqrt_w > 0).sum() - 1
    np.testing.assert_allclose(float(s.rss), np.sum(r[used] ** 2), rtol=1e-12)
    assert bool(s.finite) is False  # a used residual is NaN
    R = np.asarray(s.R)
    np.testing.assert_allclose(R.T @ R, J[used].T @ J[used], rtol=1e-6, atol=1e-8)
    # Moran's sums of the used residuals about their mean, over the pixels' neighbours.
    z = np.where(used, r, 0.0)
    z = np.where(used, z - z.sum() / used.sum(), 0.0).reshape(target.shape)
    nb = neighbours(v.frags.pixels, scene.viewport.height, scene.viewport.width)
    want = moran_sums(jnp.asarray(z), jnp.asarray(used.reshape(target.shape)), nb)
    np.testing.assert_allclose(np.asarray(s.moran), np.asarray(want), rtol=1e-10, atol=1e-14)
    # Without the NaN, everything used is finite; masked rows never count.
    target[5, 1] = 0.5
    sqrt_w[3] = 0.0
    target[3, 0] = np.inf  # masked: does not make the summary not finite
    views = (
        _fit._View(
            scene=v.scene,
            frags=v.frags,
            target=jnp.asarray(target),
            sqrt_w=jnp.asarray(sqrt_w),
            nb=v.nb,
        ),
    )
    prob = _fit._Problem(views=views, params=problem.params, linear=())
    s = _report._summarize(theta, prob)
    assert bool(s.finite) is True and int(s.n) == (sqrt_w > 0).sum()
    assert bool(_report._summarize(theta.at[0].set(jnp.nan), prob).finite) is False


def test_summarize_of_fewer_residuals_than_parameters_and_of_several_views():
    """A 1 x 1 view (3 residuals, 4 parameters: R is padded to 4 x 4), alone with one
    channel used (the mean of one residual is itself), and after a 6 x 6 view, twice:
    the counts, sums of squares and Moran's sums add over the views, about the mean of
    all."""
    from diffshade import _fit, _problem
    from diffshade._verdict import moran_sums, neighbours

    free = "material.diffuse,material.shininess"
    big, _ = make_problem(_two_lights(ds.Viewport(6, 6)), free, ())
    one, _ = make_problem(_two_lights(ds.Viewport(1, 1)), free, ())
    theta = jnp.array([0.45, 0.55, 0.75, 11.0])
    f = jax.jit(lambda t, p: _problem._residuals(t, p))
    s = _report._summarize(theta, one)
    J = np.asarray(jax.jacfwd(f)(theta, one))
    assert J.shape == (3, 4) and int(s.n) == 3
    R = np.asarray(s.R)
    assert R.shape == (4, 4)
    np.testing.assert_allclose(R.T @ R, J.T @ J, rtol=1e-10, atol=1e-14)
    # One channel used: its residual minus the mean (itself) is 0.
    v = one.views[0]
    view = _fit._View(
        scene=v.scene,
        frags=v.frags,
        target=v.target,
        sqrt_w=v.sqrt_w * jnp.array([[0.0, 1.0, 0.0]]),
        nb=v.nb,
    )
    single = _fit._Problem(views=(view,), params=one.params, linear=())
    s1 = _report._summarize(theta, single)
    assert int(s1.n) == 1 and float(s1.rss) > 0
    assert float(s1.moran[1]) == 0.0  # the sum of squares about the mean
    # Three views (the 1 x 1 one twice).
    views = (big, one, one)
    both = _fit._Problem(views=tuple(p.views[0] for p in views), params=big.params, linear=())
    s2 = _report._summarize(theta, both)
    r = [np.asarray(f(theta, p)) for p in views]
    assert int(s2.n) == sum(x.size for x in r)
    np.testing.assert_allclose(float(s2.rss), sum(np.sum(x * x) for x in r), rtol=1e-12)
    mean = sum(x.sum() for x in r) / sum(x.size for x in r)
    want = 0
    for x, p in zip(r, views, strict=True):
        w = p.views[0]
        vp = w.scene.viewport
        z = jnp.asarray((x - mean).reshape(w.target.shape))
        nb = neighbours(w.frags.pixels, vp.height, vp.width)
        want = want + moran_sums(z, jnp.ones(w.target.shape, bool), nb)
    np.testing.assert_allclose(np.asarray(s2.moran), np.asarray(want), rtol=1e-10, atol=1e-14)


def test_summarize_in_float32():
    from diffshade import _fit

    free = "material.diffuse,material.shininess"
    one, _ = make_problem(_two_lights(ds.Viewport(1, 1)), free, (), dtype=jnp.float32)
    big, _ = make_problem(_two_lights(ds.Viewport(3, 3)), free, (), dtype=jnp.float32)
    theta = jnp.array([0.45, 0.55, 0.75, 11.0], jnp.float32)
    for p in (one, _fit._Problem(views=(*big.views, *one.views), params=big.params, linear=())):
        s = _report._summarize(theta, p)
        assert s.R.dtype == s.moran.dtype == s.rss.dtype == jnp.float32


def test_report_jacobian_is_jacfwd_for_every_kind_of_parameter():
    """The report's Jacobian (``_problem.tangents``: one tangent per RGB color, split by
    channel into the columns it names) equals ``jax.jacfwd`` of the residuals, column by
    column, with material and light colors, the global ambient, shininess, an
    attenuation and a light's position free, over two views (one with 2x2 footprints),
    float64; and the report's triangular factor from the tangents (one QR per channel)
    has R^T R = J^T J and J's singular values, also with fewer pixels per channel than
    tangents (a 3x3 view), and in a mono scene (colors of one number: a tangent each)."""
    from diffshade import _fit, _params, _problem

    free = (
        "material.diffuse,material.specular,material.shininess,light_model.ambient,"
        "lights[1].specular,lights[1].linear_attenuation,lights[1].position"
    )
    one = _two_lights(ds.Viewport(7, 6))

    def problem(*scenes):
        params = _params.resolve(scenes[0], free)
        views = [
            _fit._prepare_view(
                k, ds.View(s, np.asarray(ds.render(s)) * 0.9), jnp.float64, True, False
            )
            for k, s in enumerate(scenes)
        ]
        return _fit._Problem(views=tuple(v[0] for v in views), params=params, linear=())

    @jax.jit
    def both(theta, prob):
        t = _problem.tangents(theta, prob)
        R = _problem.triangular_factor(t.T, t.columns, t.channels)
        want = jax.jacfwd(lambda u: _problem._residuals(u, prob))(theta)
        # Column k: tangent columns[k][0] on the rows of channel columns[k][1] (-1: all).
        tangent = np.array([d for d, _ in t.columns])
        own = np.array([c for _, c in t.columns])
        channel = jnp.arange(t.r.shape[0]) % t.channels
        J = jnp.where((own < 0) | (channel[:, None] == own), t.T[:, tangent], 0.0)
        return (t.r, J), want, _problem._residuals(theta, prob), R, t.T

    two = _two_lights(ds.Viewport(5, 5), samples_per_pixel=4)
    mono = ds.Scene(  # colors of one number each
        viewport=ds.Viewport(6, 6),
        geometry=ds.Sphere(),
        channels="mono",
        lights=(
            ds.Light(position=(1.0, 1.0, 1.0, 0.0), diffuse=0.4, specular=0.0),
            ds.Light(position=(-1.0, 0.5, 2.0, 1.0), linear_attenuation=0.5, specular=0.5),
        ),
        material=ds.Material(diffuse=0.5, specular=0.6, shininess=12.0),
        light_model=ds.LightModel(ambient=0.2),
    )
    cases = (problem(one, two), problem(_two_lights(ds.Viewport(3, 3))), problem(mono))
    shapes = []
    for prob in cases:
        theta = jnp.asarray(_params.initial(prob.views[0].scene, prob.params)) * 1.1
        (r, J), want, res, R, T = jax.tree.map(np.asarray, both(theta, prob))
        shapes.append(T.shape)
        assert J.shape == want.shape == (r.shape[0], theta.shape[0])
        assert np.abs(want).sum(axis=0).min() > 0  # every column has an effect
        np.testing.assert_allclose(J, want, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(r, res, rtol=1e-14, atol=1e-16)  # one program: rounding
        assert R.shape == (J.shape[1],) * 2 and np.all(np.tril(R, -1) == 0)
        scale = np.abs(J.T @ J).max()
        np.testing.assert_allclose(R.T @ R, J.T @ J, rtol=0, atol=1e-13 * scale)
        s_J = np.linalg.svd(J, compute_uv=False)  # fewer rows than columns: fewer values
        s_R = np.linalg.svd(R, compute_uv=False)
        np.testing.assert_allclose(s_R[: s_J.size], s_J, rtol=0, atol=1e-12 * s_J[0])
        assert np.all(s_R[s_J.size :] <= 1e-12 * s_J[0])
    assert shapes[1][0] // 3 < shapes[1][1]  # the 3x3 view: fewer rows than tangents
    assert shapes[2][1] == sum(q.size for q in cases[2].params)  # mono: one per number
