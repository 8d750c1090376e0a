"""Shadow rays that start inside a closed surface are blocked by parity, with
nothing traced (plugin/trace/inside_proof.h): a ray from a point where the
surface winds an odd number of times to a point outside its bounds crosses
it. The proof holds per parameter cell; the walk answers the rays of cells
it does not cover.

Checked against the nearest hit of the same rays, traced in the same kernel
(the walk, which the proof does not touch), on closed surfaces nobody tuned
it for: a star-shaped bump, random smooth star shapes and tubes, and a
spindle torus that passes through itself (where half the inside is wound
twice, so parity says nothing and the proof must not claim a hit). Rays
leave in every direction, and end at infinity, outside the bounds, or inside.
"""

import drjit as dr
import numpy as np
import pytest

import mitsuba as mi

from conftest import TORUS, random_rays
from test_convex_caps import ellipsoid


def _f(a):
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32))


def star(coeffs) -> dict:
    """A closed star-shaped surface r(u, v) = 1 + sum c sin(u) cos(k u + p) cos(l v + q)
    (one radius at each pole: the poles are points)."""
    r = "1" + "".join(f" + {c:.4f}*sin(u)*cos({k}*u + {p:.3f})*cos({l}*v + {q:.3f})" for c, k, l, p, q in coeffs)
    return {"type": "vectorsurface", "x": f"({r})*sin(u)*cos(v)", "y": f"({r})*sin(u)*sin(v)",
            "z": f"({r})*cos(u)", "u_max": "pi", "v_max": "2*pi"}


def tube(coeffs, R=1.0, r=0.35) -> dict:
    """A closed tube about the circle of radius R, its radius varying smoothly."""
    w = f"{r}*(1" + "".join(f" + {c:.4f}*cos({k}*u + {l}*v + {p:.3f})" for c, k, l, p in coeffs) + ")"
    return {"type": "vectorsurface", "x": f"({R} + {w}*cos(v))*cos(u)", "y": f"({R} + {w}*cos(v))*sin(u)",
            "z": f"{w}*sin(v)", "u_max": "2*pi", "v_max": "2*pi"}


SPINDLE = {"type": "vectorsurface", "x": "(0.3 + 0.5*cos(v))*cos(u)", "y": "(0.3 + 0.5*cos(v))*sin(u)",
           "z": "0.5*sin(v)", "u_max": "2*pi", "v_max": "2*pi"}


def _random_shapes():
    rng = np.random.default_rng(20)
    shapes = {}
    for i in range(3):
        shapes[f"star{i}"] = star([(rng.uniform(0.03, 0.12), int(rng.integers(1, 4)), int(rng.integers(0, 4)),
                                    rng.uniform(0, 6), rng.uniform(0, 6)) for _ in range(3)])
        shapes[f"tube{i}"] = tube([(rng.uniform(0.05, 0.2), int(rng.integers(0, 3)), int(rng.integers(0, 3)),
                                    rng.uniform(0, 6)) for _ in range(2)])
    return shapes


# F_u x F_v pointing inwards: W is 1 on the normal's side
INWARD = dict(ellipsoid(), y="-b*sin(u)*sin(v)")

SHAPES = dict({"ellipsoid": ellipsoid(), "inward": INWARD, "torus": TORUS, "spindle": SPINDLE,
               "bump": star([(0.2, 3, 5, 0.0, 0.0)])}, **_random_shapes())


def _proved_cells(shape, proof: str = "inside_proof") -> tuple[int, int]:
    """(proved, all) cells of a proof as str(shape) prints it."""
    line = [s for s in str(shape).splitlines() if proof in s][0]
    if "none" in line:
        return 0, 1
    words = line.split("=")[1].split()
    return int(words[0]), int(words[2])


def _shadow_rays(shape: dict, n: int, seed: int, origins: bool = True):
    """Camera rays at the shape; from their hits shadow rays either side of
    the normal, 5 to 90 degrees off the tangent plane, ending at infinity,
    beyond the shape's bounds or (a third) within them. One kernel: each
    shadow ray as ray_test (where the proof answers) and ray_intersect."""
    scene = mi.load_dict({"type": "scene", "s": dict(shape, spawn_origins=origins)})
    bbox = scene.bbox()
    lo, hi = np.array(bbox.min), np.array(bbox.max)
    size = float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(seed)
    o, d = random_rays(n, lo, hi, rng)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*[_f(o[:, i]) for i in range(3)]),
                                      mi.Vector3f(*[_f(d[:, i]) for i in range(3)])))
    g = mi.Vector3f(*[_f(rng.normal(size=n)) for _ in range(3)])
    side = dr.normalize(dr.cross(si.n, g))
    elevation = np.radians(rng.uniform(5, 90, n))
    sign = rng.choice([-1.0, 1.0], n)
    ray = si.spawn_ray(side * _f(np.cos(elevation)) + si.n * _f(sign * np.sin(elevation)))
    kind = rng.integers(0, 3, n)  # 0: to infinity, 1: 2 sizes on, 2: within the bounds
    maxt = np.where(kind == 0, np.inf, np.where(kind == 1, 2 * size, rng.uniform(0.02, 0.5, n) * size))
    ray.maxt = _f(maxt)
    blocked = scene.ray_test(ray)
    si2 = scene.ray_intersect(ray)
    dr.eval(si.is_valid(), blocked, si2.is_valid(), si2.t)
    keep = np.array(si.is_valid())
    return (np.array(blocked)[keep], np.array(si2.is_valid())[keep], np.array(si2.t, np.float64)[keep],
            maxt[keep], sign[keep], size, scene.shapes()[0])


@pytest.mark.parametrize("name", list(SHAPES))
def test_blocked_exactly_when_the_nearest_hit_says(variant_llvm, name):
    blocked, hit, t, maxt, _, size, _ = _shadow_rays(SHAPES[name], 20000, 3)
    # A root within 1e-5 of the size from the ray's end is either side of it in float
    clear = ~(hit & (np.abs(t - np.minimum(maxt, 1e30)) < 1e-5 * size))
    wrong = (blocked != hit) & clear
    assert len(blocked) > 5000
    assert np.count_nonzero(wrong) == 0, (name, np.count_nonzero(wrong & hit), np.count_nonzero(wrong & ~hit))
    # Both answers occur
    assert np.count_nonzero(blocked) > 1000 and np.count_nonzero(~blocked) > 1000


def test_the_same_without_the_lanes_origins(variant_llvm):
    """Without spawn_origins the shape does not know where a ray starts, and
    the walk answers every ray: the same answers."""
    a = _shadow_rays(SHAPES["bump"], 8000, 5, origins=True)
    b = _shadow_rays(SHAPES["bump"], 8000, 5, origins=False)
    assert np.array_equal(a[0], b[0])


@pytest.mark.parametrize("name, least", [("ellipsoid", 0.75), ("inward", 0.75), ("torus", 1.0), ("bump", 0.25), ("star0", 0.5), ("tube0", 0.75),
                                         ("spindle", 0.2)])
def test_what_the_proof_covers(variant_llvm, name, least):
    """The share of parameter cells proved (the poles' rows and where two
    sheets come close are not): closed surfaces get the proof."""
    scene = mi.load_dict({"type": "scene", "s": SHAPES[name]})
    proved, cells = _proved_cells(scene.shapes()[0])
    assert proved >= least * cells, (name, proved, cells)
    if name == "spindle":
        assert proved < cells  # the cells where the tube passes through itself prove nothing


@pytest.mark.parametrize("shape", [
    {"type": "vectorsurface", "x": "u*cos(v)", "y": "u*sin(v)", "z": "0.3*v", "u_min": 0.1, "u_max": 1,
     "v_max": "2*pi"},                                     # a helicoid: open edges
    {"type": "vectorsurface", "x": "sin(u)*cos(v)", "y": "sin(u)*sin(v)", "z": "cos(u)",
     "u_max": "pi/2", "v_max": "2*pi"},                    # a hemisphere: open at the equator
], ids=["helicoid", "hemisphere"])
def test_open_surfaces_get_no_proof(variant_llvm, shape):
    scene = mi.load_dict({"type": "scene", "s": shape})
    assert _proved_cells(scene.shapes()[0])[0] == 0
