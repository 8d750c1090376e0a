"""Rays that leave the figure's hull from a point of it miss the whole figure,
with nothing traced (plugin/trace/support_proof.h): where every point of the
figure lies on one side of the tangent plane at q (proved per parameter cell),
a ray whose stretch inside the bounds stays on the other side meets nothing.

Checked against the walk on the same rays (`support_proof = false`: the tree's
own proved answers, which the proof does not touch) and, for a sphere, against
the closed form, on surfaces nobody tuned it for: random smooth star shapes and
tubes, a self-crossing spindle torus, a Klein bottle, a cross cap and a Bohemian
dome (where no tangent plane of a saddle supports the figure). The rays are the kinds the
proof answers: the projective integrators' silhouette rays (spawned from the
outline along the tangent plane) and rays spawned from hits tangent to the
surface, a hair above or below it, and outwards and inwards.
"""

import re

import drjit as dr
import numpy as np
import pytest

import mitsuba as mi
from vecsurf.holes import CATALOG

from conftest import TORUS, random_rays
from test_convex_caps import ellipsoid
from test_inside_proof import SPINDLE, _proved_cells, _random_shapes, star

# The occluder: a sphere of radius 0.25 at (2, 0, 2)
SPHERE = {"type": "vectorsurface", "x": "0.25*sin(u)*cos(v) + 2", "y": "0.25*sin(u)*sin(v)",
          "z": "0.25*cos(u) + 2", "u_max": "pi", "v_max": "2*pi"}
KLEIN = dict(CATALOG["klein_bottle"], type="vectorsurface")
CROSS_CAP = dict(CATALOG["cross_cap"], type="vectorsurface")
DOME = dict(CATALOG["bohemian_dome"], type="vectorsurface")

SHAPES = dict({"sphere": SPHERE, "ellipsoid": ellipsoid(), "torus": TORUS, "spindle": SPINDLE,
               "klein": KLEIN, "cross_cap": CROSS_CAP, "dome": DOME, "bump": star([(0.2, 3, 5, 0.0, 0.0)])},
              **_random_shapes())


def _f(a):
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32))


def _cells(shape) -> tuple[int, int]:
    return _proved_cells(shape, "support_proof")


def _scenes(shape: dict):
    """The shape with the proof and without it (spawn origins off: every ray
    finds its origin itself, as in a kernel of silhouette rays)."""
    return [mi.load_dict({"type": "scene", "s": dict(shape, spawn_origins=False, support_proof=p)})
            for p in (True, False)]


def _spawned_rays(scene, n: int, seed: int):
    """Camera rays at the shape; from their hits rays tangent to the surface
    (tilted by up to 1e-2 either way), a hair off it either side, and rays out
    and in at random: Mitsuba's spawn_ray offsets each from the surface."""
    bbox = scene.bbox()
    lo, hi = np.array(bbox.min), np.array(bbox.max)
    r = np.linalg.norm(hi - lo) / 2
    rng = np.random.default_rng(seed)
    o, d = random_rays(n, lo, hi, rng)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*[_f(o[:, k]) for k in range(3)]),
                                      mi.Vector3f(*[_f(d[:, k]) for k in range(3)])))
    valid = np.array(si.is_valid())
    nrm = np.array(si.n)[:, valid].T
    p = np.array(si.p)[:, valid].T
    m = len(p)
    t = np.cross(nrm, rng.normal(size=(m, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    kind = rng.integers(0, 3, m)
    tilt = np.where(kind == 0, rng.choice([0.0, 1e-6, -1e-6, 1e-4, -1e-4, 1e-2, -1e-2], m),
                    np.where(kind == 1, rng.uniform(0.05, 1.0, m), -rng.uniform(0.05, 1.0, m)))
    w = t + tilt[:, None] * nrm
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    # Offsets off the surface as Mitsuba spawns them, either side for the tangent ones
    side = np.where(kind == 0, rng.choice([1.0, -1.0], m), np.sign(tilt))
    eps = rng.choice([1e-6, 1e-5, 1e-4], m) * r
    q = p + (side * eps)[:, None] * nrm
    return q, w


def _silhouette_rays(scene, n: int, seed: int):
    """The projective integrators' silhouette rays of the shape, as their guiding
    samples them (points and directions in the tangent plane)."""
    shape = scene.shapes()[0]
    rng = mi.PCG32(n, seed)
    sample = mi.Point3f(rng.next_float32(), rng.next_float32(), rng.next_float32())
    flags = mi.DiscontinuityFlags.AllTypes.value | mi.DiscontinuityFlags.DirectionSphere
    ss = shape.sample_silhouette(sample, flags)
    ray = ss.spawn_ray()
    valid = np.array(ss.is_valid())
    return np.array(ray.o)[:, valid].T, np.array(ray.d)[:, valid].T


def _trace(scene, o, d):
    ray = mi.Ray3f(mi.Point3f(*[_f(o[:, k]) for k in range(3)]), mi.Vector3f(*[_f(d[:, k]) for k in range(3)]))
    pi = scene.ray_intersect_preliminary(ray)
    blocked = scene.ray_test(ray)
    dr.eval(pi.t, pi.is_valid(), blocked)
    return np.array(pi.is_valid()), np.array(pi.t), np.array(blocked)


def _compare(name, o, d):
    with_proof, without = _scenes(SHAPES[name])
    h1, t1, b1 = _trace(with_proof, o, d)
    h0, t0, b0 = _trace(without, o, d)
    assert (h1 != h0).sum() == 0, f"{name}: {(h1 != h0).sum()} of {len(o)} rays hit or miss differently"
    assert (b1 != b0).sum() == 0, f"{name}: {(b1 != b0).sum()} of {len(o)} shadow rays differ"
    both = h1 & h0
    assert np.all(np.abs(t1[both] - t0[both]) <= 1e-5 * (1 + np.abs(t0[both])))
    return h1


@pytest.mark.parametrize("name", list(SHAPES))
def test_spawned_rays_the_same_as_the_walk(variant_llvm, name):
    scene = _scenes(SHAPES[name])[1]
    o, d = _spawned_rays(scene, 6_000, seed=sum(map(ord, name)))
    assert len(o) > 1_000
    _compare(name, o, d)


@pytest.mark.parametrize("name", ["sphere", "ellipsoid", "star0", "star1", "klein"])
def test_silhouette_rays_the_same_as_the_walk(variant_llvm, name):
    scene = _scenes(SHAPES[name])[1]
    o, d = _silhouette_rays(scene, 20_000, seed=3)
    assert len(o) > 10_000
    _compare(name, o, d)


def test_silhouette_rays_of_the_sphere_against_the_closed_form(variant_llvm):
    """A ray misses the sphere when its line passes farther than the radius
    from the centre; the rays within 1e-6 of the radius (below the tracer's
    resolution of tangency) are left out."""
    scene = _scenes(SPHERE)[0]
    o, d = _silhouette_rays(scene, 50_000, seed=5)
    c = np.array([2.0, 0.0, 2.0])
    w = o.astype(np.float64) - c
    dd = d.astype(np.float64)
    dd /= np.linalg.norm(dd, axis=1, keepdims=True)
    tc = -(w * dd).sum(1)
    closest = np.linalg.norm(w + tc[:, None] * dd, axis=1)
    inside = np.linalg.norm(w, axis=1) < 0.25
    # The nearest root ahead: from outside only if the line comes within the radius ahead
    hits_sphere = inside | ((closest < 0.25) & (tc > 0))
    clear = np.abs(closest - 0.25) > 1e-6 * 0.25
    hit, _, blocked = _trace(scene, o, d)
    # The scene holds the sphere alone: a hit is the sphere's
    assert (hit[clear] != hits_sphere[clear]).sum() == 0
    assert (blocked[clear] != hits_sphere[clear]).sum() == 0
    # Almost every silhouette ray leaves the sphere: the proof's case
    assert (~hits_sphere[clear]).mean() > 0.9


def _area(shape) -> float:
    """The share of the figure's area in proved cells, as str(shape) prints it."""
    line = [s for s in str(shape).splitlines() if "support_proof" in s][0]
    return 0.0 if "none" in line else float(re.search(r"([0-9.]+)% of the area", line).group(1)) / 100


# The sphere's unproved area is a cap at each pole, 0.03% of the area (within 0.025
# rad of a pole; with even rows it was 1%, 0.14 rad); the torus's inner half holds
# the saddles
@pytest.mark.parametrize("name, least", [("sphere", 0.999), ("ellipsoid", 0.999), ("torus", 0.55), ("star1", 0.99),
                                         ("klein", 0.65)])
def test_what_the_proof_covers(variant_llvm, name, least):
    shape = mi.load_dict(SHAPES[name])
    proved = _cells(shape)[0]
    assert proved > 0
    assert _area(shape) >= least


@pytest.mark.parametrize("name", ["enneper", "monkey", "helicoid"])
def test_saddles_get_no_proof(variant_llvm, name):
    shape = {"enneper": {"type": "vectorsurface", "x": "u - u^3/3 + u*v^2", "y": "v - v^3/3 + v*u^2",
                         "z": "u^2 - v^2", "u_min": -1, "u_max": 1, "v_min": -1, "v_max": 1},
             "monkey": {"type": "vectorsurface", "x": "u", "y": "v", "z": "u^3 - 3*u*v^2",
                        "u_min": -1, "u_max": 1, "v_min": -1, "v_max": 1},
             "helicoid": {"type": "vectorsurface", "x": "u*cos(v)", "y": "u*sin(v)", "z": "0.3*v",
                          "u_min": -1, "u_max": 1, "v_max": "2*pi"}}[name]
    assert _cells(mi.load_dict(shape))[0] == 0
