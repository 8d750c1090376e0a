"""Mitsuba's own sphere tests (src/shapes/tests/test_sphere.py, v3.9.1), rewritten for
a vector sphere (vecsurf.truth.SPHERE: x = a sin(u) cos(v), y = a sin(u) sin(v),
z = a cos(u)), numbered as there.

The two spheres have the same geometry and the same poles (z = +a at u = 0, z = -a
at u = pi; Mitsuba's theta is our u, its phi our v), but their uv are swapped:
ours is (u/pi, v/(2 pi)) = (Mitsuba's uv.y, Mitsuba's uv.x), so our dp_du is its
dp_dv and the other way round. Where Mitsuba's test asserts a uv, the assertion
here is its own with the two components swapped. At a pole the parameterization
is singular: v is undefined there, and Mitsuba picks a fixed direction for its
derivative where this surface reports the one of the v the search returned; the
pole tests compare with the closed form at that v.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, TORUS


def sphere(a=1.0, **kw):
    return mi.load_dict(dict(SPHERE, a=float(a), **kw))


def grad(x):
    return np.array(dr.grad(x), dtype=np.float64).ravel()


# test02: a vector sphere's bbox() is its own bounds (Mitsuba's: exactly +-r)
def test02_bbox(variant_scalar):
    for r in [1, 2, 4]:
        s = sphere(r)
        b = s.bbox()
        assert b.valid()
        assert dr.allclose(b.center(), [0, 0, 0], atol=1e-6)
        # rounded outwards to float, so within one ulp of +-r
        assert np.all(np.abs(np.array(b.min) + r) <= 4e-7 * r)
        assert np.all(np.abs(np.array(b.max) - r) <= 4e-7 * r)
        assert dr.allclose(b.extents(), [2 * r] * 3)
        # Embree's box (the tree's, conservative) holds it
        c = s.bbox(0)
        assert np.all(np.array(c.min) <= np.array(b.min)) and np.all(np.array(c.max) >= np.array(b.max))


def test02_bbox_rotated_torus(variant_scalar):
    """A torus whose axis is tilted by alpha about x: along a direction e its extent is
    R sqrt(1 - (n . e)^2) + r (n the axis); the 65 x 65 grid alone falls 3e-4 short."""
    R, r, alpha = 1.0, 0.35, 37.0
    T = mi.ScalarTransform4f().rotate([1, 0, 0], alpha)
    b = mi.load_dict(dict(TORUS, to_world=T)).bbox()
    n = np.array([0, -np.sin(np.radians(alpha)), np.cos(np.radians(alpha))])
    half = R * np.sqrt(1 - n**2) + r
    assert np.max(np.abs(np.array(b.max) - half)) <= 1e-6
    assert np.max(np.abs(np.array(b.min) + half)) <= 1e-6


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test03_ray_intersect_transform(variant):
    """Direct calls on the shape (shape.ray_test, shape.ray_intersect) trace the whole
    tree. Shifting the origin by dp_du (dp_dv) eps moves uv by (eps, 0) ((0, eps))."""
    mi.set_variant(variant)
    for r in [1, 3]:
        s = sphere(r, to_world=mi.ScalarTransform4f().translate([0, 1, 0]) @
                   mi.ScalarTransform4f().rotate([0, 1, 0], 30.0))
        n = 21
        xy = np.array([[r * (2 * x / n - 1), r * (2 * y / n - 1)]
                       for x in range(n) for y in range(n)])
        expect = (xy[:, 0]**2 + xy[:, 1]**2 <= r * r)
        o = np.c_[xy[:, 0], xy[:, 1] + 1, np.full(len(xy), -8.0)]
        eps = 1e-4
        if variant.startswith("scalar"):
            found, du, dv = [], [], []
            for oi in o:
                ray = mi.Ray3f(o=mi.Point3f(oi), d=[0.0, 0.0, 1.0], time=0.0, wavelengths=[])
                found.append(bool(s.ray_test(ray)))
                if not found[-1]:
                    du.append([np.nan] * 2); dv.append([np.nan] * 2)
                    continue
                si = s.ray_intersect(ray)
                ray_u, ray_v = mi.Ray3f(ray), mi.Ray3f(ray)
                ray_u.o += si.dp_du * eps
                ray_v.o += si.dp_dv * eps
                si_u, si_v = s.ray_intersect(ray_u), s.ray_intersect(ray_v)
                du.append(np.array(si_u.uv - si.uv) / eps if si_u.is_valid() else [np.nan] * 2)
                dv.append(np.array(si_v.uv - si.uv) / eps if si_v.is_valid() else [np.nan] * 2)
            found, du, dv = np.array(found), np.array(du), np.array(dv)
        else:
            ray = mi.Ray3f(mi.Point3f(*[mi.Float(o[:, i]) for i in range(3)]), mi.Vector3f(0, 0, 1))
            found = np.array(s.ray_test(ray))
            si = s.ray_intersect(ray)
            ray_u, ray_v = mi.Ray3f(ray), mi.Ray3f(ray)
            ray_u.o += si.dp_du * eps
            ray_v.o += si.dp_dv * eps
            si_u, si_v = s.ray_intersect(ray_u), s.ray_intersect(ray_v)
            uv = np.array(si.uv).T
            du = np.where(np.array(si_u.is_valid())[:, None], (np.array(si_u.uv).T - uv) / eps, np.nan)
            dv = np.array(np.where(np.array(si_v.is_valid())[:, None],
                                   (np.array(si_v.uv).T - uv) / eps, np.nan))
        assert np.array_equal(found, expect)
        ok_u, ok_v = found & ~np.isnan(du[:, 0]), found & ~np.isnan(dv[:, 0])
        assert np.count_nonzero(ok_u) > 0.9 * np.count_nonzero(found)
        assert np.max(np.abs(du[ok_u] - [1, 0])) <= 2e-2
        assert np.max(np.abs(dv[ok_v] - [0, 1])) <= 2e-2


def test06_differentiable_surface_interaction_ray_forward(variant_llvm):
    """The ray (0, -10, 0) + t (0, 1, 0) hits (0, -1, 0) at u = pi/2, v = 3 pi/2 (no pole)."""
    shape = sphere()
    ray = mi.Ray3f(mi.Vector3f(0.0, -10.0, 0.0), mi.Vector3f(0.0, 1.0, 0.0))
    pi = shape.ray_intersect_preliminary(ray)
    dr.enable_grad(ray.o)
    dr.enable_grad(ray.d)

    def forward(field, source):
        si = pi.compute_surface_interaction(ray)
        value = getattr(si, field) * 1.0
        dr.forward(source)
        return grad(value)

    assert np.allclose(forward("p", ray.o.x), [1, 0, 0], atol=1e-6)
    assert np.allclose(forward("p", ray.o.z), [0, 0, 1], atol=1e-6)
    assert np.allclose(forward("t", ray.o.y), [-1], atol=1e-6)
    assert np.allclose(forward("p", ray.d.x), [9, 0, 0], atol=1e-5)

    def forward_hit(field, source):
        dr.enable_grad(ray.o)
        si = shape.ray_intersect(ray)
        value = getattr(si, field) * 1.0
        dr.forward(source)
        return grad(value)

    # uv swapped against Mitsuba's [1 / (2 pi), 0] and [0, -2 / (2 pi)]
    assert np.allclose(forward_hit("uv", ray.o.x), [0, 1 / (2 * np.pi)], atol=1e-6)
    assert np.allclose(forward_hit("uv", ray.o.z), [-2 / (2 * np.pi), 0], atol=1e-6)
    assert np.allclose(forward_hit("n", ray.o.x), [1, 0, 0], atol=1e-6)
    assert np.allclose(forward_hit("n", ray.o.z), [0, 0, 1], atol=1e-6)


def test07_differentiable_surface_interaction_ray_backward(variant_llvm):
    """The ray (0, 0, -10) + t (0, 0, 1) hits the pole u = pi, like Mitsuba's (theta = pi).
    There t follows the limit normal, taken 1e-6 of the ranges inside (3e-6 rad off)."""
    shape = sphere()
    ray = mi.Ray3f(mi.Vector3f(0.0, 0.0, -10.0), mi.Vector3f(0.0, 0.0, 1.0))
    pi = shape.ray_intersect_preliminary(ray)
    dr.enable_grad(ray.o)

    si = pi.compute_surface_interaction(ray)
    dr.backward(si.p.x)
    assert np.allclose(grad(ray.o), [1, 0, 0], atol=1e-6)

    dr.set_grad(ray.o, 0.0)
    si = pi.compute_surface_interaction(ray)
    dr.backward(si.t)
    assert np.allclose(grad(ray.o), [0, 0, -1], atol=1e-5)


def test08_differentiable_surface_interaction_ray_forward_follow_shape(variant_llvm):
    """Tests 00 to 03 hit the pole u = pi (Mitsuba's theta = pi), test 04 the equator.
    The tolerance 1e-5 is float32's: the hit's u is the float next to pi."""
    shape = sphere()
    params = mi.traverse(shape)

    def hit(o, d, transform, flags):
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        params["to_world"] = transform(theta)
        params.update()
        si = shape.ray_intersect(mi.Ray3f(mi.Vector3f(o), mi.Vector3f(d)), flags)
        dr.forward(theta)
        return {k: grad(getattr(si, k)) for k in ("t", "p", "n", "uv")}

    # 00: DetachShape and a ray that does not move: no gradients at all
    g = hit([0, 0, -2], [0, 0, 1], lambda th: mi.Transform4f().scale(1 + th),
            mi.RayFlags.All | mi.RayFlags.DetachShape)
    for k in g:
        assert np.allclose(g[k], 0.0, atol=1e-5), k

    # 01: an inflating sphere: the hit moves back along the ray; n and uv stay
    g = hit([0, 0, -2], [0, 0, 1], lambda th: mi.Transform4f().scale(1 + th), mi.RayFlags.All)
    assert np.allclose(g["t"], -1, atol=1e-5)
    assert np.allclose(g["p"], [0, 0, -1], atol=1e-5)
    assert np.allclose(g["n"], 0, atol=1e-5)
    assert np.allclose(g["uv"], 0, atol=1e-5)

    # 02: FollowShape on a translating sphere: the point moves with the pole
    g = hit([0, 0, -2], [0, 0, 1], lambda th: mi.Transform4f().translate([th, 0.0, 0.0]),
            mi.RayFlags.All | mi.RayFlags.FollowShape)
    assert np.allclose(g["p"], [1, 0, 0], atol=1e-5)
    assert np.allclose(g["n"], 0, atol=1e-5)
    assert np.allclose(g["uv"], 0, atol=1e-5)

    # 03: FollowShape on a rotating sphere: point and normal follow the rotation
    g = hit([0, 0, -2], [0, 0, 1], lambda th: mi.Transform4f().rotate([0, 1, 0], 90 * th),
            mi.RayFlags.All | mi.RayFlags.FollowShape)
    assert np.allclose(g["p"], [-np.pi / 2, 0, 0], atol=1e-5)
    assert np.allclose(g["n"], [-np.pi / 2, 0, 0], atol=1e-5)
    assert np.allclose(g["uv"], 0, atol=1e-5)

    # 04: without FollowShape a rotating sphere moves only the uv (Mitsuba's [0, -0.5], swapped)
    g = hit([0, -2, 0], [0, 1, 0], lambda th: mi.Transform4f().rotate([1, 0, 0], 90 * th),
            mi.RayFlags.All)
    assert np.allclose(g["p"], 0, atol=1e-5)
    assert np.allclose(g["n"], 0, atol=1e-5)
    assert np.allclose(g["uv"], [-0.5, 0], atol=1e-5)


def pole_frame(si, u_pole):
    """dp_du, dp_dv and the shading frame at a pole against the closed form at the v
    the hit reports: dp_du = pi F_u(u_pole, v), dp_dv = 2 pi F_v = 0."""
    v = 2 * np.pi * float(np.array(si.uv).ravel()[1])
    fu = np.array([np.cos(u_pole) * np.cos(v), np.cos(u_pole) * np.sin(v), -np.sin(u_pole)])
    n = np.array(si.sh_frame.n).ravel()
    s, t = np.array(si.sh_frame.s).ravel(), np.array(si.sh_frame.t).ravel()
    assert np.allclose(np.array(si.dp_du).ravel(), np.pi * fu, atol=1e-5)
    assert np.allclose(np.array(si.dp_dv).ravel(), 0, atol=1e-5)
    assert np.allclose(s, fu, atol=1e-5)
    assert np.allclose(t, np.cross(n, s), atol=1e-6)
    return n


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test09_si_singularity(variant):
    """The ray from the pole u = pi (Mitsuba's theta = pi) into the sphere hits it at t = 0."""
    mi.set_variant(variant)
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE)})
    si = scene.ray_intersect(mi.Ray3f([0, 0, -1], [0, 0, 1]))
    n = pole_frame(si, np.pi)
    assert np.allclose(n, [0, 0, -1], atol=1e-5)  # the limit normal, as Mitsuba's


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test10_si_singularity_centered(variant):
    """From the centre, the ray along +z hits the pole u = 0 (Mitsuba's theta = 0) from inside."""
    mi.set_variant(variant)
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE)})
    si = scene.ray_intersect(mi.Ray3f([0, 0, 0], [0, 0, 1]))
    n = pole_frame(si, 0.0)
    assert np.allclose(n, [0, 0, 1], atol=1e-5)


def test15_differential_motion(variant_llvm):
    sphere_ = sphere()
    params = mi.traverse(sphere_)
    theta = mi.Point3f(0.0)
    dr.enable_grad(theta)
    params["to_world"] = mi.Transform4f().translate([theta.x, 2 * theta.y, 3 * theta.z])
    params.update()

    si = dr.zeros(mi.SurfaceInteraction3f)
    si.prim_index = 0
    si.p = mi.Point3f(1, 0, 0)  # doesn't matter
    si.uv = mi.Point2f(0.5, 0.5)

    p_diff = sphere_.differential_motion(si)
    dr.forward(theta)
    assert dr.allclose(p_diff, si.p)
    assert np.allclose(grad(p_diff), [1.0, 2.0, 3.0], atol=1e-6)


def test15_differential_motion_constant(variant_llvm):
    """The point of fixed uv on a sphere of radius a moves by F(u, v) / a per unit of a:
    at uv = (0.25, 0.125), (u, v) = (pi/4, pi/4), that is (1/2, 1/2, 1/sqrt(2))."""
    s = sphere()
    params = mi.traverse(s)
    dr.enable_grad(params["a"])
    params.update()
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.uv = mi.Point2f(0.25, 0.125)
    p_diff = s.differential_motion(si)
    dr.forward(params["a"])
    assert np.allclose(grad(p_diff), [0.5, 0.5, np.sqrt(0.5)], atol=1e-6)
