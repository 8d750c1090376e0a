"""Rays spawned where the shape's last hit lies (`spawn_origins`,
OriginLanes in plugin/trace/tree_traversal.h): each thread keeps the last hit
of every lane of its ray packets, and the shadow rays and bounces that a
path spawns there start from F at that hit: Newton's last point there
(RootPoint), or F evaluated once.

A path is traced as Mitsuba's frame kernel traces it: the camera ray, a
shadow ray and a bounce from its hit, and a second bounce from the bounce's
hit, all in ONE kernel (nothing evaluated in between), so that each lane's
spawned rays meet the hit that lane left. What they find is checked against
closed forms (the ellipsoid's quadratic, the torus's quartic) and against the
same kernel with `spawn_origins` off.
"""

import drjit as dr
import numpy as np
import pytest

import mitsuba as mi

from conftest import TORUS, random_rays
from test_convex_caps import ellipsoid, torus_crossings


def _f(a):
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32))


def _np3(v):
    return np.stack([np.array(v[i], dtype=np.float64) for i in range(3)], axis=1)


def _spawn(si, rng):
    """Directions at si's hits, to either side of the normal, 0.5 to 90
    degrees off the tangent plane, made in the kernel from si.n."""
    k = dr.width(si.t)
    g = mi.Vector3f(*[_f(rng.normal(size=k)) for _ in range(3)])
    side = dr.normalize(dr.cross(si.n, g))
    elevation = np.radians(np.where(rng.random(k) < 1 / 3, rng.uniform(0.5, 15, k), rng.uniform(15, 90, k)))
    sign = rng.choice([-1.0, 1.0], k)
    w = side * _f(np.cos(elevation)) + si.n * _f(sign * np.sin(elevation))
    return si.spawn_ray(w)


def _paths(shape: dict, lo, hi, n: int, seed: int, origins: bool):
    """Camera rays at the shape; from their hits a shadow ray and a bounce;
    from the bounces' hits a second bounce. One kernel for all of it."""
    scene = mi.load_dict({"type": "scene", "s": dict(shape, spawn_origins=origins)})
    rng = np.random.default_rng(seed)
    o, d = random_rays(n, lo, hi, rng)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*[_f(o[:, i]) for i in range(3)]),
                                      mi.Vector3f(*[_f(d[:, i]) for i in range(3)])))
    ray2 = _spawn(si, rng)
    blocked = scene.ray_test(ray2)
    si2 = scene.ray_intersect(ray2)
    ray3 = _spawn(si2, rng)
    si3 = scene.ray_intersect(ray3)
    out = dict(hit=si.is_valid(), o2=ray2.o, d2=ray2.d, blocked=blocked, hit2=si2.is_valid(), t2=si2.t,
               o3=ray3.o, d3=ray3.d, hit3=si3.is_valid(), t3=si3.t)
    dr.eval(*out.values())
    res = {}
    for k, v in out.items():
        res[k] = _np3(v) if k[0] in "od" else np.array(v)
    return res


def _ellipsoid_far(o, d, axes, c):
    """The far root of the ellipsoid's quadratic along o + t d, and whether
    the ray goes in (a root beyond 1e-3 of the scale)."""
    p, q = (o - c) / axes, d / axes
    a, b, cc = np.sum(q * q, 1), np.sum(p * q, 1), np.sum(p * p, 1) - 1
    disc = b * b - a * cc
    t_far = (-b + np.sqrt(np.maximum(disc, 0))) / a
    return t_far, (disc > 0) & (t_far > 1e-3 * axes.max())


@pytest.mark.parametrize("scale, offset", [(1.0, 0.0), (1e-3, 0.0), (1.0, 1e3)], ids=["1", "1e-3", "offset-1e3"])
def test_paths_in_one_kernel_on_an_ellipsoid(variant_llvm, scale, offset):
    """Every spawned ray of a path, shadow ray or bounce, from the camera
    ray's hit and from the bounce's: blocked, or hitting the far side at the
    quadratic's root (relative error 1e-5), exactly when it goes in; the same
    answers as with every origin found anew."""
    shape = ellipsoid(scale, offset)
    c = np.array([offset, 0.0, 0.0])
    axes = np.array([1.0, 0.6, 0.35]) * scale
    on, off = (_paths(shape, c - 1.1 * scale, c + 1.1 * scale, 20_000, 3, origins) for origins in (True, False))
    for r in (on, off):
        t_far, into = _ellipsoid_far(r["o2"][r["hit"]], r["d2"][r["hit"]], axes, c)
        assert into.mean() > 0.3 and len(into) > 5000
        assert np.array_equal(r["blocked"][r["hit"]], into), "shadow rays blocked where they leave, or free where they go in"
        assert np.array_equal(r["hit2"][r["hit"]], into), "bounces hit where they leave, or miss where they go in"
        err = np.abs(r["t2"][r["hit"]][into] - t_far[into]) / scale
        assert err.max() <= 1e-5, f"bounce t error {err.max():.2e}"
        # the second bounce, from the far side's hit
        sel = r["hit2"]
        t_far3, into3 = _ellipsoid_far(r["o3"][sel], r["d3"][sel], axes, c)
        assert np.array_equal(r["hit3"][sel], into3), "second bounces hit where they leave, or miss where they go in"
        assert (np.abs(r["t3"][sel][into3] - t_far3[into3]) / scale).max() <= 1e-5
    for k in ("blocked", "hit2", "hit3"):
        assert np.array_equal(on[k], off[k]), k
    both = on["hit2"] & off["hit2"]
    assert np.abs(on["t2"][both] - off["t2"][both]).max() <= 1e-6 * scale


def test_paths_in_one_kernel_on_a_torus(variant_llvm):
    """On the torus (convex outside, saddles inside): a spawned ray's first
    crossing beyond 1e-3 (the quartic's) is found where it is firm (|cos| >=
    0.05), shadow rays are blocked there, and nothing is hit where the
    quartic has no root beyond 1e-4; the same with every origin found anew."""
    on, off = (_paths(TORUS, [-1.4, -1.4, -0.4], [1.4, 1.4, 0.4], 30_000, 8, origins) for origins in (True, False))
    for r in (on, off):
        for o_key, d_key, sel, hit, t, blocked in (
                ("o2", "d2", r["hit"], r["hit2"], r["t2"], r["blocked"]),
                ("o3", "d3", r["hit2"], r["hit3"], r["t3"], None)):
            beyond, some, cos = torus_crossings(r[o_key][sel], r[d_key][sel])
            h, tt = hit[sel], t[sel]
            firm = np.isfinite(beyond) & (cos >= 0.05) & ~(h & (tt < 1e-3))
            assert firm.sum() > 1000
            assert np.count_nonzero(firm & ~h) == 0, f"{o_key}: crossings missed"
            assert np.abs(tt[firm] - beyond[firm]).max() <= 1e-5
            assert np.count_nonzero(h & ~np.isfinite(some)) == 0, f"{o_key}: hits where the torus is not"
            if blocked is not None:
                b = blocked[sel]
                assert np.count_nonzero(firm & ~b) == 0, "shadow rays through the torus not blocked"
                assert np.count_nonzero(b & ~np.isfinite(some)) == 0, "shadow rays blocked where the torus is not"
    for k in ("blocked", "hit2"):
        assert np.array_equal(on[k], off[k]), k


def test_paths_one_ray_at_a_time(variant_scalar):
    """In scalar variants every call traces one ray, the lane is the thread's
    one: a path's rays, camera ray, shadow ray and bounce, traced in turn,
    find what the ellipsoid's quadratic says."""
    shape = ellipsoid()
    scene = mi.load_dict({"type": "scene", "s": shape})
    rng = np.random.default_rng(4)
    o, d = random_rays(1500, [-1.1] * 3, [1.1] * 3, rng)
    axes, c = np.array([1.0, 0.6, 0.35]), np.zeros(3)
    n_in = n_rays = 0
    for i in range(len(o)):
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o[i].astype(np.float32)), mi.Vector3f(*d[i].astype(np.float32))))
        if not si.is_valid():
            continue
        for _ in range(2):
            g = rng.normal(size=3)
            nn = np.array(si.n, dtype=np.float64)
            side = np.cross(nn, g)
            side /= np.linalg.norm(side)
            e = np.radians(rng.uniform(0.5, 90)) * rng.choice([-1.0, 1.0])
            ray = si.spawn_ray(mi.Vector3f(*(np.cos(e) * side + np.sin(e) * nn).astype(np.float32)))
            ro, rd = np.array(ray.o, dtype=np.float64)[None], np.array(ray.d, dtype=np.float64)[None]
            t_far, into = _ellipsoid_far(ro, rd, axes, c)
            assert bool(scene.ray_test(ray)) == bool(into[0])
            si2 = scene.ray_intersect(ray)
            assert bool(si2.is_valid()) == bool(into[0])
            if into[0]:
                assert abs(si2.t - t_far[0]) <= 1e-5
                n_in += 1
                si = si2  # the next ray leaves the far side
            n_rays += 1
    assert n_rays > 600 and n_in > 150, (n_rays, n_in)
