"""How a ray reaches the domains: the shape is one Embree primitive and walks
its own tree, so every way of asking it traces the whole surface (direct calls
in every variant, instances of a shapegroup), and shapes that differ only by
a translation share one tree.

The truths are the closed-form sphere and torus of vecsurf.truth; the bounds
are those of test_intersection (t within 1e-5 relative, every ray that must
hit does)."""

import gc
import re

import numpy as np
import pytest

import mitsuba as mi

from conftest import SPHERE, TORUS, mi_rays, sphere_hits, torus_hits, trace

T_REL = 1e-5


def sphere_rays(n, rng):
    """Rays from a sphere of radius 4 aimed at points of the unit sphere's
    inner half-radius ball: every one must hit."""
    o = rng.normal(size=(n, 3))
    o *= 4.0 / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.uniform(-0.5, 0.5, size=(n, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_direct_calls_trace_the_whole_surface(variant):
    """shape.ray_intersect and shape.ray_test, called on the shape itself (not
    through a scene), find the nearest root over the whole tree: 308 rays at a
    unit sphere all hit, with t of the closed form. (With one Embree primitive
    per domain a scalar direct call asked domain 0 only: 3 of 308 hit.)"""
    mi.set_variant(variant)
    shape = mi.load_dict(dict(SPHERE))
    rng = np.random.default_rng(308)
    o, d = sphere_rays(308, rng)
    hit, t_true, _ = sphere_hits(o, d)
    assert hit.all()
    if variant.startswith("scalar"):
        t, tested = [], []
        for k in range(len(o)):
            ray = mi.Ray3f(mi.Point3f(*o[k]), mi.Vector3f(*d[k]))
            si = shape.ray_intersect(ray)
            t.append(si.t if si.is_valid() else np.inf)
            tested.append(bool(shape.ray_test(ray)))
        t, tested = np.array(t), np.array(tested)
    else:
        ray = mi_rays(o, d)
        si = shape.ray_intersect(ray)
        t = np.where(np.array(si.is_valid()), np.array(si.t), np.inf)
        tested = np.array(shape.ray_test(ray))
    assert np.isfinite(t).all(), f"{np.count_nonzero(~np.isfinite(t))} of 308 direct calls missed"
    assert tested.all()
    assert (np.abs(t - t_true) / t_true).max() <= T_REL


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_instances_trace_the_whole_surface(variant):
    """Two instances of a shapegroup holding a torus, moved apart: rays at
    each hit it where the closed-form torus at that place is hit."""
    mi.set_variant(variant)
    moves = [[-2.0, 0.0, 0.0], [2.0, 0.5, 0.0]]
    scene = mi.load_dict({
        "type": "scene",
        "group": {"type": "shapegroup", "torus": dict(TORUS)},
        **{f"instance{k}": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
                            "to_world": mi.ScalarTransform4f().translate(m)}
           for k, m in enumerate(moves)},
    })
    rng = np.random.default_rng(7)
    for m in moves:
        o = np.tile(np.array(m) + [0.0, 0.0, 3.0], (2000, 1))
        d = np.stack([rng.uniform(-0.4, 0.4, 2000), rng.uniform(-0.4, 0.4, 2000),
                      -np.ones(2000)], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o, d = o.astype(np.float32), d.astype(np.float32)
        hit, t_true, _ = torus_hits(o - np.float32(m), d)
        valid, t = trace_scene(scene, o, d)
        assert hit.sum() > 500
        assert (valid == hit).all(), f"{np.count_nonzero(valid != hit)} rays disagree on a hit"
        assert (np.abs(t[hit] - t_true[hit]) / t_true[hit]).max() <= T_REL


def trace_scene(scene, o, d):
    """(valid, t) of the scene's hits, in any variant."""
    if mi.variant().startswith("scalar"):
        t = np.array([scene.ray_intersect(mi.Ray3f(mi.Point3f(*a), mi.Vector3f(*b))).t
                      for a, b in zip(o, d)], dtype=np.float64)
        return np.isfinite(t), t
    valid, t, _, _, _ = trace(scene, o, d)
    return valid, t


def stats(shape):
    out = {}
    for key in ("tree_shared_by", "build_time", "domains"):
        out[key] = float(re.search(rf"{key} = ([0-9.e+-]+)", str(shape)).group(1))
    return out


def test_a_scene_loaded_again_finds_its_tree(variant_llvm):
    """A shape gone, the same definition loaded again takes the kept tree
    (tree_cache.h: the last few trees used outlive their shapes), held by
    the new shape alone; another definition builds its own."""
    torus = dict(TORUS, R=1.05)  # (no other test's shape holds this tree)
    first = mi.load_dict({"type": "scene", "t": torus})
    assert 'tree_source = "built"' in str(first.shapes()[0])
    kept = stats(first.shapes()[0])["build_time"]
    del first
    gc.collect()
    again = mi.load_dict({"type": "scene", "t": torus}).shapes()[0]
    assert 'tree_source = "shared"' in str(again)
    assert stats(again)["build_time"] == kept and stats(again)["tree_shared_by"] == 1
    other = mi.load_dict(dict(TORUS, R=1.06))
    assert 'tree_source = "built"' in str(other)


def test_translated_copies_share_one_tree(variant_llvm):
    """Sixteen tori 3 apart: one tree for all (tree_shared_by = 16), and each
    is hit where its own closed form is hit. A rotated or scaled torus, or one
    with another radius, gets a tree of its own."""
    tori = {f"t{i}": dict(TORUS, to_world=mi.ScalarTransform4f().translate(
        [3.0 * (i % 4) - 4.5, 3.0 * (i // 4) - 4.5, 0.0])) for i in range(16)}
    scene = mi.load_dict({"type": "scene", **tori})
    shapes = scene.shapes()
    assert len(shapes) == 16
    # (shapes of other tests still alive may hold the same tree too)
    assert all(stats(s)["tree_shared_by"] >= 16 for s in shapes)
    assert len({stats(s)["build_time"] for s in shapes}) == 1
    rng = np.random.default_rng(16)
    for i in (0, 5, 15):
        c = np.array([3.0 * (i % 4) - 4.5, 3.0 * (i // 4) - 4.5, 0.0])
        o = np.tile(c + [0.3, -0.2, 4.0], (1000, 1))
        d = np.stack([rng.uniform(-0.25, 0.25, 1000), rng.uniform(-0.25, 0.25, 1000),
                      -np.ones(1000)], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o, d = o.astype(np.float32), d.astype(np.float32)
        hit, t_true, _ = torus_hits(o - c.astype(np.float32), d)
        valid, t, _, _, _ = trace(scene, o, d)
        assert hit.sum() > 200
        assert (valid == hit).all()
        assert (np.abs(t[hit] - t_true[hit]) / t_true[hit]).max() <= T_REL

    others = mi.load_dict({
        "type": "scene",
        "a": dict(TORUS, to_world=mi.ScalarTransform4f().rotate([1, 0, 0], 30)),
        "b": dict(TORUS, to_world=mi.ScalarTransform4f().scale(1.5)),
        "c": dict(TORUS, R=1.2),
    })
    assert all(stats(s)["tree_shared_by"] == 1 for s in others.shapes())
