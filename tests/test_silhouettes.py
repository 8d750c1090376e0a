"""The silhouettes a vectorsurface hands to Mitsuba's projective integrators
(plugin/sampling/silhouette.h): Mitsuba's sphere tests 11 to 14 and 16 to 18
(src/shapes/tests/test_sphere.py, v3.9.1) rewritten for a vector sphere, and the
same quantities on a torus and on an open surface against closed forms.

Where Mitsuba's sphere has a closed-form density, this one samples points by
area from a table of parameter cells and the contour as chords found on a grid:
so the tests assert what makes an estimator unbiased, that E[1/pdf] is the
measure sampled (area x 2 pi, perimeter length x 4 pi, contour length), and
that every point lies on the silhouette it claims.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, TORUS

HELICOID = {"type": "vectorsurface", "x": "u*cos(v)", "y": "u*sin(v)", "z": "0.3*v",
            "u_min": 0.2, "u_max": 1.0, "v_min": 0.0, "v_max": "2*pi"}
# Its perimeter: two helices (u = 0.2, u = 1) and two segments of length 0.8
HELICOID_PERIMETER = sum(2 * np.pi * np.hypot(u, 0.3) for u in (0.2, 1.0)) + 2 * 0.8


def grid_samples(n=10):
    x = dr.linspace(mi.Float, 1e-6, 1 - 1e-6, n)
    return mi.Point3f(dr.meshgrid(x, x, x))


def random_samples(n, seed=1):
    return np.random.default_rng(seed).random((3, n))


def arr(x):
    return np.array(x, dtype=np.float64)


def same_shape(ss, shape):
    return np.all(arr(dr.reinterpret_array(mi.UInt32, ss.shape)) ==
                  arr(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))))


def test11_sample_silhouette_wrong_type(variant_llvm):
    s = mi.load_dict(SPHERE)
    ss = s.sample_silhouette([0.1, 0.2, 0.3], mi.DiscontinuityFlags.PerimeterType)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.Empty.value)


def test12_sample_silhouette(variant_llvm):
    s = mi.load_dict(SPHERE)
    ss = s.sample_silhouette(grid_samples(), mi.DiscontinuityFlags.InteriorType)
    p, n, d = arr(ss.p), arr(ss.n), arr(ss.d)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.InteriorType.value)
    assert np.allclose(np.linalg.norm(p, axis=0), 1, atol=1e-6)
    assert np.allclose(p, n, atol=1e-6)
    assert np.allclose((n * d).sum(0), 0, atol=1e-6)
    assert same_shape(ss, s)
    # |normal curvature| of a unit sphere in every direction
    assert np.allclose(arr(ss.foreshortening), 1, atol=1e-6)
    # Mitsuba's density is 1 / (4 pi * 2 pi) everywhere; this one varies inside
    # each parameter cell, and E[1/pdf] is the measure it samples, 4 pi * 2 pi
    ss = s.sample_silhouette(mi.Point3f(random_samples(200_000)),
                             mi.DiscontinuityFlags.InteriorType)
    pdf = arr(ss.pdf)
    assert np.all(pdf > 0)
    assert abs(np.mean(1 / pdf) / (8 * np.pi**2) - 1) < 2e-3


def test12_sample_silhouette_torus_curvature(variant_llvm):
    """On a torus the normal curvature along d = cos(a) e_u + sin(a) e_v is
    cos^2(a) k_u + sin^2(a) k_v with k_u = cos(v) / (R + r cos(v)), k_v = 1 / r."""
    R, r = 1.0, 0.35
    s = mi.load_dict(TORUS)
    ss = s.sample_silhouette(mi.Point3f(random_samples(4096, 3)), mi.DiscontinuityFlags.InteriorType)
    p, d = arr(ss.p), arr(ss.d)
    u = np.arctan2(p[1], p[0])
    rho = np.hypot(p[0], p[1])
    v = np.arctan2(p[2], rho - R)
    e_u = np.stack([-np.sin(u), np.cos(u), 0 * u])
    cos_a = (e_u * d).sum(0)
    k = cos_a**2 * np.cos(v) / (R + r * np.cos(v)) + (1 - cos_a**2) / r
    assert np.allclose(arr(ss.foreshortening), np.abs(k), rtol=1e-4, atol=1e-5)
    # Boundary normals point away from where the surface bends: outwards
    # where it is convex (k > 0), inwards where it is saddle-shaped along d
    n_out = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    side = (arr(ss.n) * n_out).sum(0)
    clear = np.abs(k) > 1e-3
    assert np.all(np.sign(side[clear]) == np.sign(k[clear]))


def test13_sample_silhouette_bijective(variant_llvm):
    s = mi.load_dict(SPHERE)
    x = random_samples(20_000, 4)
    ss = s.sample_silhouette(mi.Point3f(x), mi.DiscontinuityFlags.InteriorType)
    out = arr(s.invert_silhouette_sample(ss))
    # Away from the borders of parameter cells exactly inverse. At a border a
    # float rounding may pick the neighbouring cell: the cell is chosen from x
    # by its cumulative area, where the next cell is the next along v, and x
    # then places u inside it, so a sample there may move by a cell.
    err = np.abs(out - x).max(0)
    assert np.quantile(err, 0.999) < 1e-5
    again = s.sample_silhouette(mi.Point3f(out), mi.DiscontinuityFlags.InteriorType)
    moved = np.abs(arr(again.p) - arr(ss.p)).max(0)
    assert np.quantile(moved, 0.999) < 1e-4
    turned = np.abs(arr(again.d) - arr(ss.d)).max(0)
    assert np.quantile(turned, 0.999) < 1e-4
    # Mitsuba's grid of samples, endpoints included
    ss = s.sample_silhouette(grid_samples(), mi.DiscontinuityFlags.InteriorType)
    again = s.sample_silhouette(s.invert_silhouette_sample(ss), mi.DiscontinuityFlags.InteriorType)
    assert np.mean(np.abs(arr(again.p) - arr(ss.p)).max(0) < 1e-4) >= 0.99


def test13_sample_silhouette_perimeter(variant_llvm):
    h = mi.load_dict(HELICOID)
    x = random_samples(400_000, 5)
    ss = h.sample_silhouette(mi.Point3f(x), mi.DiscontinuityFlags.PerimeterType)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.PerimeterType.value)
    # Points by length along the four edges, directions over the whole sphere
    assert abs(np.mean(1 / arr(ss.pdf)) / (4 * np.pi * HELICOID_PERIMETER) - 1) < 1e-4
    p = arr(ss.p)
    rho = np.hypot(p[0], p[1])
    on_helix = (np.abs(rho - 0.2) < 1e-5) | (np.abs(rho - 1.0) < 1e-5)
    on_segment = (np.abs(p[2]) < 1e-5) | (np.abs(p[2] - 0.3 * 2 * np.pi) < 1e-5)
    assert np.all(on_helix | on_segment)
    # The boundary normal is perpendicular to the ray and to the edge
    assert np.allclose((arr(ss.n) * arr(ss.d)).sum(0), 0, atol=1e-5)
    assert np.allclose((arr(ss.n) * arr(ss.silhouette_d)).sum(0), 0, atol=1e-5)
    out = arr(h.invert_silhouette_sample(ss))
    assert np.abs(out - x).max() < 1e-5
    # and interior points by area: E[1/pdf] = area * 2 pi
    ss = h.sample_silhouette(mi.Point3f(x), mi.DiscontinuityFlags.InteriorType)
    area = h.surface_area()[0]
    assert abs(np.mean(1 / arr(ss.pdf)) / (2 * np.pi * area) - 1) < 2e-3


def test14_discontinuity_types(variant_llvm):
    Interior, Perimeter = mi.DiscontinuityFlags.InteriorType, mi.DiscontinuityFlags.PerimeterType
    # closed surfaces: wrapped edges and collapsed ones (the sphere's poles)
    for d in (SPHERE, TORUS):
        types = mi.load_dict(d).silhouette_discontinuity_types()
        assert mi.has_flag(types, Interior)
        assert not mi.has_flag(types, Perimeter)
    types = mi.load_dict(HELICOID).silhouette_discontinuity_types()
    assert mi.has_flag(types, Interior) and mi.has_flag(types, Perimeter)


def test16_primitive_silhouette_projection(variant_llvm):
    s = mi.load_dict(SPHERE)
    u = dr.linspace(mi.Float, 1e-6, 1 - 1e-6, 10)
    si = s.eval_parameterization(mi.Point2f(dr.meshgrid(u, u)))
    ss = s.primitive_silhouette_projection(mi.Point3f(0, 0, 5), si,
                                           mi.DiscontinuityFlags.InteriorType, 0.)
    p, n = arr(ss.p), arr(ss.n)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.InteriorType.value)
    assert np.allclose(np.linalg.norm(p, axis=0), 1, atol=1e-6)
    assert np.allclose(p, n, atol=1e-6)
    assert np.allclose((n * arr(ss.d)).sum(0), 0, atol=1e-5)
    # the contour seen from (0, 0, 5): the circle z = 1/5
    assert np.allclose(p[2], 0.2, atol=1e-5)
    assert same_shape(ss, s)


def test17_precompute_silhouette(variant_llvm):
    """Mitsuba's sphere returns one index of weight 1; this shape returns the
    chords of the contour, weighted by length: they add up to the contour,
    the circle of radius sqrt(1 - 1/9) seen from 3 away."""
    s = mi.load_dict(SPHERE)
    indices, weights = s.precompute_silhouette(mi.ScalarPoint3f(0, 0, 3))
    assert len(indices) == len(weights) > 16
    assert abs(np.sum(arr(weights)) / (2 * np.pi * np.sqrt(8 / 9)) - 1) < 2e-4


def precomputed_samples(shape, viewpoint, per_segment=8):
    indices, weights = shape.precompute_silhouette(viewpoint)
    W = arr(weights)
    index = np.repeat(arr(indices), per_segment).astype(np.uint32)
    x = np.tile((np.arange(per_segment) + 0.5) / per_segment, len(W))
    ss = shape.sample_precomputed_silhouette(viewpoint, mi.UInt32(index), mi.Float(x))
    return ss, np.repeat(W / W.sum(), per_segment)


def test18_sample_precomputed_silhouette(variant_llvm):
    s = mi.load_dict(SPHERE)
    V = mi.ScalarPoint3f(0, 0, 5)
    ss, pmf = precomputed_samples(s, V)
    p, n = arr(ss.p), arr(ss.n)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.InteriorType.value)
    assert np.allclose(np.linalg.norm(p, axis=0), 1, atol=1e-6)
    assert np.allclose(p, n, atol=1e-6)
    ring_radius = 1 / 5 * np.linalg.norm(p - arr(V)[:, None], axis=0)
    # the integrator multiplies by the segment's probability: then Mitsuba's density
    assert np.allclose(arr(ss.pdf) * pmf, 1 / (2 * np.pi * ring_radius), rtol=2e-4)
    assert np.allclose((n * arr(ss.d)).sum(0), 0, atol=1e-6)
    assert same_shape(ss, s)


def test18_sample_precomputed_silhouette_torus(variant_llvm):
    """Seen from (0, 0, D) on its axis, a torus's contour is two circles at the v
    solving R cos(v) + r = D sin(v): its length is the sum of 2 pi (R + r cos(v))."""
    R, r, D = 1.0, 0.35, 4.0
    t = mi.load_dict(TORUS)
    V = mi.ScalarPoint3f(0, 0, D)
    c, phi = np.arccos(-r / np.hypot(R, D)), np.arctan2(D, R)
    length = sum(2 * np.pi * (R + r * np.cos(v)) for v in (c - phi, -c - phi))
    ss, pmf = precomputed_samples(t, V)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.InteriorType.value)
    # 1/pdf is the contour's speed: its mean over each chord, the arc it maps to
    speed = 1 / arr(ss.pdf)
    assert abs(speed.reshape(-1, 8).mean(1).sum() / length - 1) < 1e-5
    # From an oblique viewpoint every sample lies on the contour n . (p - V) = 0
    for V in (mi.ScalarPoint3f(3, -2, 1.5), mi.ScalarPoint3f(0.3, 0.2, 3)):
        ss, pmf = precomputed_samples(t, V)
        ok = arr(ss.discontinuity_type) == mi.DiscontinuityFlags.InteriorType.value
        assert ok.mean() > 0.999
        e = arr(ss.p) - arr(V)[:, None]
        g = (arr(ss.n) * e).sum(0) / np.linalg.norm(e, axis=0)
        assert np.abs(g[ok]).max() < 1e-4
        assert np.allclose((arr(ss.d) * e / np.linalg.norm(e, axis=0)).sum(0)[ok], 1, atol=1e-6)


def test18_precomputed_perimeter(variant_llvm):
    """An open surface's precomputed silhouette also holds its perimeter edges:
    the pieces' weights add up to the perimeter's length."""
    h = mi.load_dict(HELICOID)
    V = mi.ScalarPoint3f(3, 1, 2)
    ss, pmf = precomputed_samples(h, V)
    kind = arr(ss.discontinuity_type)
    perimeter = kind == mi.DiscontinuityFlags.PerimeterType.value
    assert perimeter.any() and (kind == mi.DiscontinuityFlags.InteriorType.value).any()
    speed = 1 / arr(ss.pdf)[perimeter]
    assert abs(speed.reshape(-1, 8).mean(1).sum() / HELICOID_PERIMETER - 1) < 1e-4


def test19_shape_type(variant_llvm):
    """Mitsuba's projective integrators pick the routine that projects a guiding
    ray's hit onto a silhouette by shape type: Sphere's calls
    primitive_silhouette_projection for interior silhouettes, Cylinder's for
    interior and perimeter ones. With no listed type the octree guiding of
    indirect visibility finds no sample at all."""
    assert mi.load_dict(SPHERE).shape_type() == mi.ShapeType.Sphere.value
    assert mi.load_dict(TORUS).shape_type() == mi.ShapeType.Sphere.value
    assert mi.load_dict(HELICOID).shape_type() == mi.ShapeType.Cylinder.value
    h = mi.load_dict(HELICOID)
    assert not h.is_mesh()
    # the projection the Cylinder routine asks for, perimeter flag alone
    si = h.eval_parameterization(mi.Point2f(0.9, 0.37))
    ss = h.primitive_silhouette_projection(mi.Point3f(3, 1, 2), si,
                                           mi.DiscontinuityFlags.PerimeterType, 0.)
    assert np.all(arr(ss.discontinuity_type) == mi.DiscontinuityFlags.PerimeterType.value)
    p = arr(ss.p)[:, 0]
    assert abs(np.hypot(p[0], p[1]) - 1.0) < 1e-5  # the edge u = 1, nearest to uv.x = 0.9


@pytest.mark.parametrize("name", ["sphere", "helicoid", "teapot"])
def test_no_sample_carries_a_nan(variant_llvm, name):
    """Samples at a pole (where F_u x F_v vanishes and the density is 0), on a patch
    without perimeter edges, or where no contour is found are empty, the kind the
    integrators skip; every other field is finite (a NaN would reach the gradient).
    Samples on the corners and edges of [0, 1]^3, and projections from a grid of uv."""
    import vecsurf
    shapes = {"sphere": SPHERE, "helicoid": HELICOID,
              "teapot": {"type": "vectorsurface",
                         "filename": str(vecsurf.PLUGIN_DIR / "data" / "teapot.bpt")}}
    s = mi.load_dict(shapes[name])
    x = np.array([0, 1e-7, 0.5, 1 - 1e-7, 1.0])
    corners = np.array(np.meshgrid(x, x, x)).reshape(3, -1)
    F = mi.DiscontinuityFlags
    fields = ("p", "n", "d", "silhouette_d", "foreshortening", "pdf")

    def finite(ss, names=fields):
        return all(np.all(np.isfinite(arr(getattr(ss, f)))) for f in names)

    for flags in (F.InteriorType, F.PerimeterType, F.AllTypes):
        ss = s.sample_silhouette(mi.Point3f(corners), flags.value)
        assert finite(ss)
        valid = arr(ss.discontinuity_type) != F.Empty.value
        assert np.all(arr(ss.pdf)[valid] > 0)
        assert np.all(np.isfinite(arr(s.invert_silhouette_sample(ss))))
    u = np.linspace(0, 1, 21)
    si = s.eval_parameterization(mi.Point2f(np.array(np.meshgrid(u, u)).reshape(2, -1)))
    for V in (mi.ScalarPoint3f(0, 0, 5), mi.ScalarPoint3f(3, -2, 1.5), mi.ScalarPoint3f(0, 0, 0.2)):
        for flags in (F.InteriorType, F.PerimeterType):
            assert finite(s.primitive_silhouette_projection(mi.Point3f(V), si, flags.value, 0.),
                          ("p", "n", "d", "foreshortening"))
        indices, weights = s.precompute_silhouette(V)
        assert np.all(np.isfinite(arr(weights)))
        n = len(arr(weights))
        ss = s.sample_precomputed_silhouette(V, mi.UInt32(np.repeat(arr(indices), 5).astype(np.uint32)),
                                             mi.Float(np.tile(np.linspace(0, 1, 5), n)))
        assert finite(ss)
