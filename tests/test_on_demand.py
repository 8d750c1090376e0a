"""compute_surface_interaction fills only what the ray flags ask for; with
`compute_all` it fills everything. Truths: the sphere of radius a has
dn_du = dp_du / a (and the same for v), and the fields it does fill do not
depend on the flags."""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, mi_rays

F = mi.RayFlags


def interactions(variant, flags, **shape):
    mi.set_variant(variant)
    # a coarse tree (gamma 2^-7) loads fast; hits are exact whatever the tree
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE, a=2.0, gamma=2.0**-7, **shape)})
    rng = np.random.default_rng(4)
    n = 64 if variant.startswith("scalar") else 2000
    o = np.tile([[0.0, 0.0, 6.0]], (n, 1))
    d = np.stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.25, 0.25, n), -np.ones(n)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def field(si, name):
        x = getattr(si, name)
        return np.array([[x[i] for i in range(len(x))]]) if variant.startswith("scalar") \
            else np.stack([np.array(x[i]) for i in range(len(x))], axis=1)

    names = ("p", "n", "uv", "dp_du", "dp_dv", "dn_du", "dn_dv")
    if variant.startswith("scalar"):
        rows = []
        for k in range(n):
            si = scene.ray_intersect(mi.Ray3f(mi.Point3f(o[k]), mi.Vector3f(d[k])), int(flags), False)
            assert si.is_valid()
            rows.append({m: field(si, m) for m in names})
        return {m: np.concatenate([r[m] for r in rows]) for m in names}
    si = scene.ray_intersect(mi_rays(o.astype(np.float32), d.astype(np.float32)), int(flags), False)
    assert np.all(np.array(si.is_valid()))
    out = {m: field(si, m) for m in names}
    dr.sync_thread()
    return out


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_fields_follow_the_flags(variant):
    minimal = interactions(variant, F.Minimal)
    everything = interactions(variant, F.All | F.dNSdUV | F.dNGdUV)
    for name in ("p", "n", "uv"):  # always there, the same whatever the flags
        assert np.array_equal(minimal[name], everything[name]), name
    for name in ("dp_du", "dp_dv", "dn_du", "dn_dv"):
        assert np.all(minimal[name] == 0), f"{name} computed without being asked for"
    assert np.allclose(everything["dn_du"], everything["dp_du"] / 2, atol=1e-4)
    assert np.allclose(everything["dn_dv"], everything["dp_dv"] / 2, atol=1e-4)

    default = interactions(variant, F.All)  # what integrators ask: no normal derivatives
    assert np.array_equal(default["dp_du"], everything["dp_du"])
    assert np.all(default["dn_du"] == 0)


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_compute_all_fills_everything(variant):
    forced = interactions(variant, F.Minimal, compute_all=True)
    everything = interactions(variant, F.All | F.dNSdUV | F.dNGdUV)
    for name in ("p", "n", "uv", "dp_du", "dp_dv", "dn_du", "dn_dv"):
        assert np.allclose(forced[name], everything[name], atol=1e-6), name


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_traversal_only_reports_no_hit(variant):
    """`traversal_only` (the bench's floor): the same tree and the same walk,
    every ray that hits the shape without it misses with it, through the scene
    and through a direct call of the shape (which walks the whole tree)."""
    mi.set_variant(variant)
    rng = np.random.default_rng(5)
    n = 64 if variant.startswith("scalar") else 2000
    o = np.tile([[0.0, 0.0, 6.0]], (n, 1))
    # within 16 degrees of the axis: all aim at the sphere (19.5 degrees wide from there)
    d = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), -np.ones(n)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    counts = {}
    for only in (False, True):
        scene = mi.load_dict({"type": "scene",
                              "s": dict(SPHERE, a=2.0, gamma=2.0**-7, traversal_only=only)})
        shape = scene.shapes()[0]
        if variant.startswith("scalar"):
            hits, direct = 0, 0
            for k in range(n):
                ray = mi.Ray3f(mi.Point3f(o[k]), mi.Vector3f(d[k]))
                hits += bool(scene.ray_test(ray))
                direct += bool(shape.ray_test(ray))
        else:
            ray = mi_rays(o.astype(np.float32), d.astype(np.float32))
            hits = int(np.sum(np.array(scene.ray_intersect_preliminary(ray).is_valid())))
            hits += int(np.sum(np.array(scene.ray_test(ray))))
            direct = int(np.sum(np.array(shape.ray_intersect_preliminary(ray).is_valid())))
            dr.sync_thread()
        counts[only] = (hits, direct)
    scalar = variant.startswith("scalar")
    assert counts[False] == ((1 if scalar else 2) * n, n)
    assert counts[True] == (0, 0)
