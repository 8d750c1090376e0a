"""Ray/surface intersection against closed forms on 100 000 random rays.

The bounds (from the core issue): every ray whose true hit has |cos| >= 1e-3 is
hit; no ray that passes farther than 1e-4 from the true surface is hit; the
relative error of t is at most 1e-5 and the normal is within 1e-4 rad.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import (SPHERE, TORUS, angle_between, mi_rays, random_rays, sphere_hits,
                      torus_distance, torus_hits, trace)
from vecsurf.truth import COS_MIN, MISS_DIST
from vecsurf.truth import compare as check_against_truth

N_RAYS = 100_000
T_REL = 1e-5
N_ANGLE = 1e-4


def assert_bounds(name, min_fraction, holes, false_hits, rel_t, ang, count):
    assert count > min_fraction * N_RAYS, f"too few rays must hit the {name}: {count}"
    assert holes == 0, f"{holes} of {count} rays that must hit the {name} missed it"
    assert false_hits == 0, f"{false_hits} rays hit off the {name}"
    assert rel_t.max() <= T_REL, f"max relative t error {rel_t.max():.3g}"
    assert ang.max() <= N_ANGLE, f"max normal error {ang.max():.3g} rad"


def test_sphere_closed_form(variant_llvm):
    scene = mi.load_dict({"type": "scene", "s": SPHERE})
    rng = np.random.default_rng(1)
    o, d = random_rays(N_RAYS, [-1, -1, -1], [1, 1, 1], rng)
    valid, t, n, p, _ = trace(scene, o, d)
    hit, tt, tn = sphere_hits(o, d)
    dist = np.abs(np.linalg.norm(p, axis=1) - 1.0)
    assert_bounds("sphere", 0.3, *check_against_truth(valid, t, n, hit, tt, tn, d, dist))


def torus_scene(to_world=None):
    shape = dict(TORUS)
    if to_world is not None:
        shape["to_world"] = to_world
    return mi.load_dict({"type": "scene", "s": shape})


def test_torus_closed_form(variant_llvm):
    scene = torus_scene()
    rng = np.random.default_rng(2)
    o, d = random_rays(N_RAYS, [-1.35, -1.35, -0.35], [1.35, 1.35, 0.35], rng)
    valid, t, n, p, _ = trace(scene, o, d)
    hit, tt, tn = torus_hits(o, d)
    assert_bounds("torus", 0.2, *check_against_truth(valid, t, n, hit, tt, tn, d,
                                                     torus_distance(p)))


def test_torus_affine_transform(variant_llvm):
    """Rotation, translation and a non-uniform scale with shear: the truth is the
    quartic in object space (t is invariant under the affine map)."""
    T = (mi.ScalarTransform4f().translate([0.3, -0.7, 1.1])
         @ mi.ScalarTransform4f().rotate([1, 2, 0.5], 37)
         @ mi.ScalarTransform4f().scale([1.6, 0.8, 1.3]))
    M = np.array(T.matrix, dtype=np.float64)
    # add a shear on top
    S = np.eye(4)
    S[0, 1] = 0.25
    M = M @ S
    scene = torus_scene(mi.ScalarTransform4f(M.tolist()))
    corners = np.array([[x, y, z, 1] for x in (-1.35, 1.35) for y in (-1.35, 1.35)
                        for z in (-0.35, 0.35)]) @ M.T
    rng = np.random.default_rng(3)
    o, d = random_rays(N_RAYS, corners[:, :3].min(0), corners[:, :3].max(0), rng)
    valid, t, n, p, _ = trace(scene, o, d)

    Minv = np.linalg.inv(M)
    o_obj = (np.c_[o.astype(np.float64), np.ones(len(o))] @ Minv.T)[:, :3]
    d_obj = d.astype(np.float64) @ Minv[:3, :3].T
    hit, tt, n_obj = torus_hits(o_obj, d_obj)
    # Normals transform with the inverse transpose
    tn = n_obj @ Minv[:3, :3]
    tn /= np.linalg.norm(tn, axis=1, keepdims=True)
    p_obj = (np.c_[p, np.ones(len(p))] @ Minv.T)[:, :3]
    # distance in world units, bounded through the smallest singular value
    smin = np.linalg.svd(M[:3, :3], compute_uv=False).min()
    dist = torus_distance(p_obj) * smin
    assert_bounds("transformed torus", 0.2,
                  *check_against_truth(valid, t, n, hit, tt, tn, d, dist))


def test_direct_call_matches_scene(variant_llvm):
    """shape.ray_intersect_preliminary (the tree walk) returns the Embree path's hit."""
    scene = torus_scene()
    shape = scene.shapes()[0]
    rng = np.random.default_rng(4)
    o, d = random_rays(20_000, [-1.35, -1.35, -0.35], [1.35, 1.35, 0.35], rng)
    ray = mi_rays(o, d)
    a = scene.ray_intersect_preliminary(ray)
    b = shape.ray_intersect_preliminary(ray)
    va, vb = np.array(a.is_valid()), np.array(b.is_valid())
    assert np.count_nonzero(va != vb) == 0
    ta, tb = np.array(a.t)[va], np.array(b.t)[va]
    assert np.max(np.abs(ta - tb) / ta) <= 1e-6
    assert np.array_equal(np.array(a.prim_index)[va] >= 0, np.ones(np.count_nonzero(va), bool))


def test_scalar_variant_matches_closed_form(variant_scalar):
    """The scalar variant traces through Embree's single-ray path."""
    scene = mi.load_dict({"type": "scene", "s": SPHERE})
    rng = np.random.default_rng(5)
    o, d = random_rays(2000, [-1, -1, -1], [1, 1, 1], rng)
    hit, tt, tn = sphere_hits(o, d)
    for i in range(len(o)):
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(o[i]), mi.Vector3f(d[i])))
        cos = abs(float(np.dot(d[i], tn[i])))
        if hit[i] and cos >= COS_MIN:
            assert si.is_valid(), f"ray {i} missed"
            assert abs(si.t - tt[i]) / tt[i] <= T_REL
            assert angle_between(np.array([si.n]), tn[i:i + 1])[0] <= N_ANGLE
        elif not hit[i]:
            assert not si.is_valid() or abs(np.linalg.norm(np.array(si.p)) - 1) <= MISS_DIST
