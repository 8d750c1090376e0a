"""The convex caps (plugin/tree/convex_caps.h): parts of a surface that lie on
one side of each of their own tangent planes, where one plane at a spawned
ray's origin settles every piece of the part.

The certificate is checked where it must fail (saddles: no cap) and where it
pays (convex surfaces: most pieces in caps); what it settles is checked
against closed forms: rays spawned from an ellipsoid at any scale and offset
meet it again exactly where the quadratic says, and nowhere else; rays
spawned from a torus, from the outer (convex) part into the hole and across
the tube, find the crossing the quartic's polished roots give.
"""

import re

import numpy as np
import pytest

import mitsuba as mi

from conftest import SPHERE, TORUS, mi_rays, random_rays, trace
from vecsurf.holes import spawn_from_hits


def caps(shape: dict) -> tuple[int, int, int]:
    """(caps, pieces in caps, pieces) from str(shape)."""
    s = str(mi.load_dict(shape))
    pieces = int(re.search(r"pieces = (\d+)", s).group(1))
    m = re.search(r"convex_caps = (\d+) \(holding (\d+) pieces\)", s)
    return int(m.group(1)), int(m.group(2)), pieces


SADDLE = {"type": "vectorsurface", "x": "u", "y": "v", "z": "u*u - v*v",
          "u_min": -1, "u_max": 1, "v_min": -1, "v_max": 1}


def ellipsoid(scale: float = 1.0, offset: float = 0.0) -> dict:
    return {"type": "vectorsurface",
            "x": "a*sin(u)*cos(v) + o", "y": "b*sin(u)*sin(v)", "z": "c*cos(u)",
            "u_min": 0.0, "u_max": "pi", "v_min": 0.0, "v_max": "2*pi",
            "a": 1.0 * scale, "b": 0.6 * scale, "c": 0.35 * scale, "o": offset}


def test_saddles_have_no_caps(variant_llvm):
    """Negative curvature everywhere: no rectangle lies on one side of its
    tangent planes, and none may be certified (a wrong cap would hide the
    crossings test_rays_spawned_from_a_saddle_meet_it_again finds)."""
    n, held, pieces = caps(SADDLE)
    assert pieces > 0 and n == 0 and held == 0


@pytest.mark.parametrize("name, shape, share", [
    ("sphere", SPHERE, 0.65), ("ellipsoid", ellipsoid(), 0.75), ("torus", TORUS, 0.3),
    ("cylinder", {"type": "vectorsurface", "x": "cos(u)", "y": "sin(u)", "z": "v",
                  "u_max": "2*pi", "v_min": -1, "v_max": 1}, 0.9),
    ("plane", {"type": "vectorsurface", "x": "u", "y": "v", "z": "0.3*u - 0.2*v",
               "u_min": -1, "u_max": 1, "v_min": -1, "v_max": 1}, 0.99),
])
def test_convex_surfaces_are_mostly_caps(variant_llvm, name, shape, share):
    """Where the surface is convex (the torus: its outer half) the pieces
    lie in caps, but for those at a pole or across a seam (the sphere's 2 x
    10 degrees around its poles and its seam hold a quarter of its pieces)."""
    n, held, pieces = caps(shape)
    assert n > 0 and held >= share * pieces, f"{name}: {n} caps hold {held} of {pieces} pieces"
    assert n <= held


def _blocked(scene, o, d):
    """scene.ray_test (the shadow rays' any-hit walk) of the rays (o, d)."""
    return np.array(scene.ray_test(mi_rays(o, d)), dtype=bool)


@pytest.mark.parametrize("scale, offset", [(1.0, 0.0), (1e-3, 0.0), (1e3, 0.0), (1.0, 1e3)],
                         ids=["1", "1e-3", "1e3", "offset-1e3"])
def test_rays_spawned_from_an_ellipsoid(variant_llvm, scale, offset):
    """Out of the ellipsoid: no hit at all. Into it: the far side, at the
    quadratic's root (relative error 1e-5), however shallow (down to 0.5
    degrees) the ray leaves; as shadow rays, blocked exactly when they go in."""
    shape = ellipsoid(scale, offset)
    scene = mi.load_dict({"type": "scene", "s": shape})
    rng = np.random.default_rng(5)
    c = np.array([offset, 0.0, 0.0])
    o, d = random_rays(20_000, c - 1.1 * scale, c + 1.1 * scale, rng)
    o2, d2, _, sign = spawn_from_hits(scene, o, d, rng)
    assert len(o2) > 5000
    valid, t, _, _, _ = trace(scene, o2, d2)
    # the quadratic in the ellipsoid's unit-sphere frame, in float64
    axes = np.array([1.0, 0.6, 0.35]) * scale
    p = (o2.astype(np.float64) - c) / axes
    q = d2.astype(np.float64) / axes
    a, b, cc = np.sum(q * q, 1), np.sum(p * q, 1), np.sum(p * p, 1) - 1
    disc = b * b - a * cc
    t_far = (-b + np.sqrt(np.maximum(disc, 0))) / a  # the larger root: the far side of a ray that went in
    skip = 1e-3 * scale
    into = (disc > 0) & (t_far > skip)
    assert np.count_nonzero(into & (sign > 0)) == 0  # (spawned to the normal's side: out)
    assert into.mean() > 0.3
    assert np.count_nonzero(valid & ~into) == 0, "hits of rays that leave the ellipsoid"
    assert np.count_nonzero(into & ~valid) == 0, "far sides missed"
    err = np.abs(t[into] - t_far[into]) / scale
    assert err.max() <= 1e-5, f"t error {err.max():.2e}"
    blocked = _blocked(scene, o2, d2)
    assert np.count_nonzero(blocked & ~into) == 0, "shadow rays that leave the ellipsoid blocked"
    assert np.count_nonzero(into & ~blocked) == 0, "shadow rays into the ellipsoid not blocked"


def _quartic_roots(o, d, R=1.0, r=0.35):
    """All real roots of the torus quartic along o + t d, polished, sorted."""
    o, d = o.astype(np.float64), d.astype(np.float64)
    dd, od, oo = np.sum(d * d, 1), np.sum(o * d, 1), np.sum(o * o, 1)
    k = oo - R * R - r * r
    coeffs = np.stack([4 * dd * od, 2 * dd * k + 4 * od * od + 4 * R * R * d[:, 2] ** 2,
                       4 * k * od + 8 * R * R * o[:, 2] * d[:, 2],
                       k * k + 4 * R * R * (o[:, 2] ** 2 - r * r)], 1) / (dd * dd)[:, None]
    comp = np.zeros((len(o), 4, 4))
    comp[:, 0, :] = -coeffs
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1
    roots = np.linalg.eigvals(comp)
    t = np.where(np.abs(roots.imag) <= 1e-6 * (1 + np.abs(roots.real)), roots.real, np.inf)
    for _ in range(4):
        tt = np.where(np.isfinite(t), t, 0)
        f = (((tt + coeffs[:, :1]) * tt + coeffs[:, 1:2]) * tt + coeffs[:, 2:3]) * tt + coeffs[:, 3:4]
        df = ((4 * tt + 3 * coeffs[:, :1]) * tt + 2 * coeffs[:, 1:2]) * tt + coeffs[:, 2:3]
        t = np.where(np.isfinite(t), t - np.clip(np.where(df != 0, f / np.where(df == 0, 1, df), 0), -1e-3, 1e-3), t)
    return np.sort(t, axis=1)


def torus_crossings(o, d):
    """Along o + t d: the torus quartic's first root beyond 1e-3 (inf: none),
    its first beyond 1e-4, and |cos| of the ray with the normal at the first."""
    roots = _quartic_roots(o, d)
    beyond = np.where(roots > 1e-3, roots, np.inf).min(axis=1)
    some = np.where(roots > 1e-4, roots, np.inf).min(axis=1)
    p = o + np.where(np.isfinite(beyond), beyond, 0)[:, None] * d
    rho = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
    n = p - np.stack([p[:, 0] / rho, p[:, 1] / rho, np.zeros(len(p))], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return beyond, some, np.abs(np.sum(n * d, 1)) / np.linalg.norm(d, axis=1)


def test_rays_spawned_from_a_torus(variant_llvm):
    """Spawned from anywhere on the torus, to either side: the first crossing
    beyond 1e-3 (the quartic's) is found where the crossing is firm (|cos| >=
    0.05), and no ray hits where the quartic has no root beyond 1e-4; as
    shadow rays, blocked where it is crossed, free where it has no root."""
    scene = mi.load_dict({"type": "scene", "s": TORUS})
    rng = np.random.default_rng(9)
    o, d = random_rays(30_000, [-1.4, -1.4, -0.4], [1.4, 1.4, 0.4], rng)
    o2, d2, _, _ = spawn_from_hits(scene, o, d, rng)
    valid, t, _, _, _ = trace(scene, o2, d2)
    beyond, some, cos = torus_crossings(o2, d2)
    firm = np.isfinite(beyond) & (cos >= 0.05) & ~(valid & (t < 1e-3))
    assert firm.sum() > 3000
    assert np.count_nonzero(firm & ~valid) == 0, "crossings missed"
    assert np.abs(t[firm] - beyond[firm]).max() <= 1e-5
    assert np.count_nonzero(valid & ~np.isfinite(some)) == 0, "hits where the torus is not"
    blocked = _blocked(scene, o2, d2)
    assert np.count_nonzero(firm & ~blocked) == 0, "shadow rays through the torus not blocked"
    assert np.count_nonzero(blocked & ~np.isfinite(some)) == 0, "shadow rays blocked where the torus is not"
