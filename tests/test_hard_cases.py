"""Hard cases that must stay numerically stable (a first set; see issue 4).

Scale and offset, thin shells seen by primary and by spawned rays, rays that
start inside a closed surface, axis-parallel rays, maxt just before and just
after the surface, and self-shadowing acne.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import TORUS, SPHERE, mi_rays, random_rays, sphere_hits, torus_hits, trace


@pytest.mark.parametrize("scale, offset", [(1e-3, 0.0), (1.0, 0.0), (1e3, 0.0), (1.0, 1e4)],
                         ids=["1e-3", "1", "1e3", "offset-1e4"])
def test_torus_at_any_scale(variant_llvm, scale, offset):
    """The same torus scaled and moved far away: relative t errors within 1e-5
    of the ray length (the bound of the closed-form tests), no holes."""
    T = mi.ScalarTransform4f().translate([offset, 0, 0]) @ mi.ScalarTransform4f().scale(scale)
    scene = mi.load_dict({"type": "scene", "s": dict(TORUS, to_world=T)})
    rng = np.random.default_rng(11)
    lo = np.array([-1.35, -1.35, -0.35]) * scale + [offset, 0, 0]
    hi = np.array([1.35, 1.35, 0.35]) * scale + [offset, 0, 0]
    o, d = random_rays(20_000, lo, hi, rng)
    valid, t, n, _, _ = trace(scene, o, d)
    o_obj = (o.astype(np.float64) - [offset, 0, 0]) / scale
    hit, tt, tn = torus_hits(o_obj, d.astype(np.float64))
    tt = tt * scale
    cos = np.abs(np.sum(d * tn, axis=1))
    must = hit & (cos >= 1e-2)
    assert np.count_nonzero(must & ~valid) == 0
    both = must & valid
    # float32 origins far from the origin carry an absolute error of about
    # 1e-7 |o|: the bound is relative to the distance travelled plus that
    err = np.abs(t[both] - tt[both]) / (tt[both] + 1e-6 * np.linalg.norm(o[both], axis=1))
    assert err.max() <= 1e-5, f"max relative t error {err.max():.3g}"


@pytest.mark.parametrize("gap", [1e-2, 1e-3])
def test_two_sheets_found_in_order(variant_llvm, gap):
    """Two spheres 1 and 1 - gap: the primary ray finds the outer one, the ray
    spawned from that hit finds the inner one at the closed-form distance."""
    outer = dict(SPHERE)
    inner = dict(SPHERE, a=1.0 - gap)
    scene = mi.load_dict({"type": "scene", "outer": outer, "inner": inner})
    rng = np.random.default_rng(12)
    n = 5000
    # rays aimed at points within 0.8 of the axis: well inside the silhouettes
    tgt = np.c_[rng.uniform(-0.55, 0.55, (n, 2)), np.zeros(n)]
    o = np.c_[tgt[:, :2], -4 * np.ones(n)].astype(np.float32)
    d = np.tile(np.array([0, 0, 1], np.float32), (n, 1))
    ray = mi_rays(o, d)
    si = scene.ray_intersect(ray)
    r2 = np.sum(tgt[:, :2] ** 2, axis=1)
    t_outer = 4 - np.sqrt(1 - r2)
    t_inner = 4 - np.sqrt((1 - gap) ** 2 - r2)
    assert np.array(si.is_valid()).all()
    assert np.abs(np.array(si.t) - t_outer).max() <= 1e-5 * 4
    ray2 = si.spawn_ray(mi.Vector3f(ray.d))
    si2 = scene.ray_intersect(ray2)
    valid2 = np.array(si2.is_valid())
    assert valid2.all(), f"{np.count_nonzero(~valid2)} spawned rays missed the inner sheet"
    p2 = np.stack([np.array(si2.p[i]) for i in range(3)], axis=1).astype(np.float64)
    assert np.abs(np.linalg.norm(p2, axis=1) - (1 - gap)).max() <= 1e-5
    # the spawned ray starts off the outer sheet: its own closed-form distance
    o2 = np.stack([np.array(ray2.o[i]) for i in range(3)], axis=1).astype(np.float64)
    d2 = np.stack([np.array(ray2.d[i]) for i in range(3)], axis=1).astype(np.float64)
    hit2, t2_true, _ = sphere_hits(o2, d2, radius=1 - gap)
    assert hit2.all()
    assert np.abs(np.array(si2.t, dtype=np.float64) - t2_true).max() <= 1e-5


def test_rays_from_inside_a_closed_surface(variant_llvm):
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE)})
    rng = np.random.default_rng(13)
    n = 20_000
    o = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    valid, t, nrm, _, _ = trace(scene, o, d)
    assert valid.all()
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    b = np.sum(o64 * d64, axis=1)
    a = np.sum(d64 * d64, axis=1)
    c = np.sum(o64 * o64, axis=1) - 1
    t_true = (-b + np.sqrt(b * b - a * c)) / a
    assert np.abs(t - t_true).max() <= 1e-5


def test_axis_parallel_rays_and_maxt(variant_llvm):
    scene = mi.load_dict({"type": "scene", "s": dict(TORUS)})
    # along x, y and z through points of the tube; zero direction components
    o, d, t_true = [], [], []
    for axis in range(3):
        for k in range(200):
            p = np.zeros(3)
            if axis == 2:  # down onto the top of the tube at radius 1 + small offsets
                p[:2] = [1 + 0.3 * (k / 200 - 0.5), 0]
                origin = p + [0, 0, 3]
                dist = 3 - np.sqrt(0.35**2 - (p[0] - 1) ** 2)
            else:
                p[axis - 1 if axis else 1] = 0  # a line through the tube's cross section
                z = 0.3 * (k / 200 - 0.5)
                origin = np.array([-3.0, 0, z]) if axis == 0 else np.array([1.0, -3, z])
                s = np.sqrt(0.35**2 - z**2)
                if axis == 0:  # along x at y = 0: the outer wall at x = -(1 + s)
                    dist = 3 - (1 + s)
                else:  # along y at x = 1, inside the tube at y = 0: enters where
                    # sqrt(1 + y^2) = 1 + s
                    dist = 3 - np.sqrt((1 + s) ** 2 - 1)
            direction = np.eye(3)[axis] * (-1 if axis == 2 else 1)
            o.append(origin)
            d.append(direction)
            t_true.append(dist)
    o = np.array(o, np.float32)
    d = np.array(d, np.float32)
    t_true = np.array(t_true)
    valid, t, _, _, _ = trace(scene, o, d)
    assert valid.all()
    assert np.abs(t - t_true).max() <= 1e-5 * 3
    # maxt just before the surface: no hit; just after: the hit
    before, _, _, _, _ = trace(scene, o, d, maxt=t_true * (1 - 1e-4))
    after, t2, _, _, _ = trace(scene, o, d, maxt=t_true * (1 + 1e-4))
    assert not before.any()
    assert after.all() and np.abs(t2 - t_true).max() <= 1e-5 * 3


def test_no_self_intersection_acne(variant_llvm):
    """Rays spawned from hits on a torus towards a light: none hits the surface
    it leaves (acne). Those that truly pass the torus again do hit it."""
    scene = mi.load_dict({"type": "scene", "s": dict(TORUS)})
    rng = np.random.default_rng(14)
    o, d = random_rays(50_000, [-1.35, -1.35, -0.35], [1.35, 1.35, 0.35], rng)
    si = scene.ray_intersect(mi_rays(o, d))
    valid = np.array(si.is_valid())
    p = np.stack([np.array(si.p[i]) for i in range(3)], axis=1).astype(np.float64)
    nrm = np.stack([np.array(si.n[i]) for i in range(3)], axis=1).astype(np.float64)
    light = rng.normal(size=(len(o), 3))
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    # leave on the side of the normal that the light is on
    w = np.where((np.sum(light * nrm, axis=1) < 0)[:, None], -light, light).astype(np.float32)
    ray2 = si.spawn_ray(mi.Vector3f(*[mi.Float(w[:, i]) for i in range(3)]))
    si2 = scene.ray_intersect(ray2)
    v2 = np.array(si2.is_valid()) & valid
    t2 = np.array(si2.t, dtype=np.float64)
    o2 = np.stack([np.array(ray2.o[i]) for i in range(3)], axis=1).astype(np.float64)
    hit_true, t_true, _ = torus_hits(o2, w.astype(np.float64))
    acne = valid & v2 & (t2 < 1e-3)
    assert acne.mean() <= 1e-4, f"acne rate {acne.mean():.2e}"
    # the torus folds back: secondary rays that truly meet it again (away from
    # grazing) are found, at the right distance
    far = valid & hit_true & (t_true > 1e-2)
    assert np.mean(v2[far]) > 0.999
    ok = far & v2
    assert np.median(np.abs(t2[ok] - t_true[ok])) <= 1e-5


def _saddle_crossings(o, w, k):
    """First t > 1e-4 where o + t w meets z = k (x^2 - y^2) over |x|, |y| <= 1
    (a quadratic in t), and the cosine with the saddle's normal there."""
    a = -k * (w[:, 0] ** 2 - w[:, 1] ** 2)
    b = w[:, 2] - 2 * k * (o[:, 0] * w[:, 0] - o[:, 1] * w[:, 1])
    c = o[:, 2] - k * (o[:, 0] ** 2 - o[:, 1] ** 2)
    t_best = np.full(len(o), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = np.sqrt(b * b - 4 * a * c)
        q = -0.5 * (b + np.copysign(disc, b))  # the stable pair of roots
        for t in (q / a, c / q, np.where(np.abs(a) < 1e-300, -c / b, np.nan)):
            x = o + t[:, None] * w
            ok = (t > 1e-4) & (np.abs(x[:, 0]) <= 1) & (np.abs(x[:, 1]) <= 1) & np.isfinite(t)
            t_best = np.where(ok & (t < t_best), t, t_best)
    x = o + np.where(np.isfinite(t_best), t_best, 0)[:, None] * w
    n = np.c_[-2 * k * x[:, 0], 2 * k * x[:, 1], np.ones(len(o))]
    cos = np.abs(np.sum(n * w, axis=1)) / np.linalg.norm(n, axis=1)
    return t_best, cos


@pytest.mark.parametrize("k", [0.5, 2.0])
def test_rays_spawned_from_a_saddle_meet_it_again(variant_llvm, k):
    """z = k (u^2 - v^2) curves up along u and down along v: a ray leaving it
    at a shallow angle meets it again a little farther (the saddle keeps to
    no side of its tangent plane, so no plane proves that crossing away).
    Against the closed form (a quadratic in t): every spawned ray that meets
    the saddle again away from grazing hits it there, and none hits it where
    it does not (at its own origin: acne)."""
    scene = mi.load_dict({"type": "scene", "s": {
        "type": "vectorsurface", "x": "u", "y": "v", "z": "k*(u*u - v*v)",
        "u_min": -1, "u_max": 1, "v_min": -1, "v_max": 1, "k": k}})
    rng = np.random.default_rng(21)
    n = 40_000
    xy = rng.uniform(-0.9, 0.9, (n, 2))
    o = np.c_[xy, np.full(n, 3.0)].astype(np.float32)
    d = np.tile(np.array([0, 0, -1], np.float32), (n, 1))
    si = scene.ray_intersect(mi_rays(o, d))
    assert np.array(si.is_valid()).all()
    nrm = np.stack([np.array(si.n[i]) for i in range(3)], axis=1).astype(np.float64)
    # directions on the normal's side, most of them shallow (1 to 30 degrees)
    tangent = np.cross(nrm, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    elevation = np.radians(np.where(rng.random(n) < 0.8, rng.uniform(1, 30, n), rng.uniform(30, 89, n)))
    w = (np.cos(elevation)[:, None] * tangent + np.sin(elevation)[:, None] * nrm).astype(np.float32)
    ray2 = si.spawn_ray(mi.Vector3f(*[mi.Float(w[:, i]) for i in range(3)]))
    si2 = scene.ray_intersect(ray2)
    valid2 = np.array(si2.is_valid())
    t2 = np.array(si2.t, dtype=np.float64)
    o2 = np.stack([np.array(ray2.o[i]) for i in range(3)], axis=1).astype(np.float64)
    w64 = np.stack([np.array(ray2.d[i]) for i in range(3)], axis=1).astype(np.float64)
    t_true, cos = _saddle_crossings(o2, w64, k)
    meets = np.isfinite(t_true)
    assert meets.mean() > 0.1  # the case is exercised
    firm = meets & (cos >= 0.05) & (t_true > 1e-3)
    missed = firm & ~valid2
    assert np.count_nonzero(missed) == 0, f"{np.count_nonzero(missed)} of {np.count_nonzero(firm)} crossings missed"
    err = np.abs(t2[firm] - t_true[firm]) / (1 + t_true[firm])
    assert err.max() <= 1e-5, f"max t error {err.max():.2e}"
    # no hit where the ray meets nothing (but grazing tangencies within float resolution)
    stray = valid2 & ~meets
    assert np.count_nonzero(stray) == 0, f"{np.count_nonzero(stray)} hits where the ray meets nothing"


KLEIN = {"type": "vectorsurface",
         "x": "(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*cos(u)",
         "y": "(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*sin(u)",
         "z": "sin(u/2)*sin(v) + cos(u/2)*sin(2*v)",
         "u_max": "2*pi", "v_max": "2*pi", "a": 2.0}


@pytest.mark.parametrize("spawned", [False, True], ids=["from-afar", "from-the-silhouette"])
def test_silhouette_rays_against_the_closed_form(variant_llvm, spawned):
    """Rays in the tangent plane of the unit sphere, passing 1e-5 to 1e-2 off it on
    either side: from afar, and spawned at the tangent point itself as the projective
    integrators cast their silhouette samples (proved at the point where they pass
    closest, domain_iteration.h). Hit or miss and t as the quadratic says, but where
    the gap is within float resolution of the rays."""
    rng = np.random.default_rng(23)
    n = 20000
    c = rng.normal(size=(n, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)          # the tangent point's normal
    d = np.cross(c, rng.normal(size=(n, 3)))
    d /= np.linalg.norm(d, axis=1, keepdims=True)          # in the tangent plane
    gap = 10.0 ** rng.uniform(-5, -2, n) * rng.choice([-1.0, 1.0], n)
    p = c * (1 + gap)[:, None]
    o = (p if spawned else p - 3 * d).astype(np.float32)
    d = d.astype(np.float32)
    scene = mi.load_dict({"type": "scene", "s": SPHERE})
    valid, t, _, _, _ = trace(scene, o, d)
    hit, t_true, _ = sphere_hits(o, d)
    # the float32 ray's own gap: the distance of its line from the centre, less 1
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    d64 /= np.linalg.norm(d64, axis=1, keepdims=True)
    along = np.sum(o64 * d64, axis=1)
    line_gap = np.linalg.norm(o64 - along[:, None] * d64, axis=1) - 1
    if spawned:  # a root within Mitsuba's spawn offset of the origin is the origin's own
        hit &= t_true > 1e-4
    clear = np.abs(line_gap) > 2e-6
    assert clear.mean() > 0.9
    assert np.count_nonzero((valid != hit) & clear) == 0
    both = valid & hit & clear
    assert both.sum() > 1000
    assert np.abs(t[both] - t_true[both]).max() < 2e-6


def test_self_intersecting_surface_nearest_hit(variant_llvm):
    """The Klein bottle's figure-8 immersion crosses itself: against a fine mesh
    of it (chord error 1e-5 of its size), the vector surface returns the nearest
    of the several hits: same distance (to the mesh's error), no holes where the
    mesh is hit away from grazing."""
    vec = mi.load_dict({"type": "scene", "s": KLEIN})
    shape = vec.shapes()[0]
    lo, hi = np.array(shape.bbox().min), np.array(shape.bbox().max)
    diag = float(np.linalg.norm(hi - lo))
    ref = mi.load_dict({"type": "scene", "s": dict(KLEIN, type="vectormesh",
                                                   chord_error=1e-5 * diag)})
    rng = np.random.default_rng(15)
    o, d = random_rays(30_000, lo, hi, rng)
    va, ta, na, _, _ = trace(vec, o, d)
    vb, tb, nb, _, _ = trace(ref, o, d)
    cos = np.abs(np.sum(d * nb, axis=1))
    must = vb & (cos >= 1e-2)
    assert must.mean() > 0.3
    assert np.count_nonzero(must & ~va) == 0, "holes in the Klein bottle"
    both = must & va
    err = np.abs(ta[both] - tb[both])
    # the mesh lies within 1e-5 diag of the surface; |cos| >= 1e-2 turns that into
    # at most 1e-3 diag along the ray
    assert np.max(err * cos[both]) <= 2e-5 * diag, f"max distance error {err.max():.3g}"
    assert np.median(err) <= 1e-5 * diag


def test_command_line_bad_input(tmp_path):
    """The render command reports a bad expression with the parameter and the
    position, exits with 2, and the interpreter is not killed."""
    import subprocess
    import sys

    xml = tmp_path / "bad.xml"
    xml.write_text("""<scene version="3.0.0">
        <shape type="vectorsurface">
            <string name="x" value="cos(u)"/> <string name="y" value="sin(u) +"/>
            <string name="z" value="v"/>
        </shape>
    </scene>""")
    r = subprocess.run([sys.executable, "-m", "vecsurf", "render", str(xml), "-o",
                        str(tmp_path / "out.exr")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "parameter 'y'" in r.stderr and "end of the expression" in r.stderr
    r = subprocess.run([sys.executable, "-m", "vecsurf", "tessellate", str(xml), "-o",
                        str(tmp_path / "out.ply")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "parameter 'y'" in r.stderr
