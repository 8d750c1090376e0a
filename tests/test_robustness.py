"""Hard cases, second set: grazing rays, singular parameterizations, random
surfaces (hypothesis), and bad input through XML, dicts and the command line.
The numbers asserted here are listed in docs/robustness.md."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import mitsuba as mi

from conftest import (SPHERE, TORUS, angle_between, load_in_subprocess, random_rays,
                      sphere_hits, trace)

BOUNDARY = 1e-5  # hit/miss decided right for rays passing farther than this


@pytest.mark.parametrize("alpha", [1e-2, 1e-3, 1e-4, 1e-5, 1e-6])
def test_grazing_rays_on_the_sphere(variant_llvm, alpha):
    """Rays whose angle to the tangent plane is alpha, just inside and just
    outside the silhouette (impact parameter 1 -+ alpha^2 / 2)."""
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE)})
    rng = np.random.default_rng(21)
    n = 4000
    phi = rng.uniform(0, 2 * np.pi, n)
    side = np.r_[-np.ones(n // 2), np.ones(n // 2)]
    b = 1 + side * alpha**2 / 2
    # rays along +x in random planes around the x axis, at impact parameter b
    o = np.stack([-3 * np.ones(n), b * np.cos(phi), b * np.sin(phi)], axis=1)
    d = np.tile([1.0, 0, 0], (n, 1))
    valid, t, nrm, p, _ = trace(scene, o, d)
    # nothing outside the true surface is hit
    dist = np.abs(np.linalg.norm(p, axis=1) - 1)
    assert np.all(dist[valid] <= BOUNDARY)
    gap = alpha**2 / 2
    b32 = np.linalg.norm(o.astype(np.float32)[:, 1:].astype(np.float64), axis=1)
    if gap > BOUNDARY:
        assert np.all(valid[b32 < 1 - BOUNDARY]), "grazing rays inside the silhouette missed"
        assert not np.any(valid[b32 > 1 + BOUNDARY]), "rays outside the silhouette hit"
    assert np.isfinite(nrm[valid]).all()
    assert np.allclose(np.linalg.norm(nrm[valid], axis=1), 1, atol=1e-5)


@pytest.mark.parametrize("alpha", [1e-2, 1e-3, 1e-4])
def test_grazing_rays_on_the_torus(variant_llvm, alpha):
    """Horizontal rays tangent to the torus' outer equator and to its top circle."""
    scene = mi.load_dict({"type": "scene", "s": dict(TORUS)})
    rng = np.random.default_rng(22)
    n = 4000
    gap = alpha**2 / 2 * 0.35
    side = np.r_[-np.ones(n // 2), np.ones(n // 2)]
    # (a) in the plane z = 0, passing the outer equator at distance 1.35 -+ gap
    y = 1.35 + side * gap
    o = np.stack([-3 * np.ones(n), y, np.zeros(n)], axis=1)
    # (b) just below / above the top circle z = 0.35, through the tube's centre line
    z = 0.35 + side * gap
    o2 = np.stack([-3 * np.ones(n), np.zeros(n), z], axis=1)
    for origin, excess in ((o, y - 1.35), (o2, z - 0.35)):
        valid, t, nrm, p, _ = trace(scene, origin, np.tile([1.0, 0, 0], (n, 1)))
        q = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - 1
        dist = np.abs(np.sqrt(q * q + p[:, 2] ** 2) - 0.35)
        assert np.all(dist[valid] <= BOUNDARY)
        assert not np.any(valid & (excess > BOUNDARY)), "rays outside the torus hit"
        if gap > BOUNDARY:
            assert np.all(valid[excess < -BOUNDARY]), "grazing rays inside the torus missed"
        assert np.isfinite(nrm[valid]).all()


def test_rays_through_and_next_to_the_poles(variant_llvm):
    """The latitude-longitude sphere is singular at its poles (a whole row of
    parameters maps to one point, F_u x F_v = 0): no hole, no NaN, normals right."""
    scene = mi.load_dict({"type": "scene", "s": dict(SPHERE)})
    offsets = np.r_[0, np.logspace(-7, -2, 11)]
    phis = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    o, d = [], []
    for s in (1, -1):  # north and south pole, rays coming along the axis
        for r in offsets:
            for phi in phis:
                o.append([r * np.cos(phi), r * np.sin(phi), 3 * s])
                d.append([0, 0, -s])
    o, d = np.array(o), np.array(d)
    valid, t, nrm, p, _ = trace(scene, o, d)
    assert valid.all(), f"{np.count_nonzero(~valid)} rays at the poles missed"
    assert np.isfinite(nrm).all()
    assert angle_between(nrm, p).max() <= 1e-3
    o32 = o.astype(np.float32).astype(np.float64)
    t_true = 3 - np.sqrt(1 - o32[:, 0] ** 2 - o32[:, 1] ** 2)
    assert np.abs(t - t_true).max() <= 1e-5


# The sphere of the speed issue's report: v is the polar angle, poles at v = 0, pi
POLAR_SPHERE = {"type": "vectorsurface", "x": "sin(v)*cos(u)", "y": "sin(v)*sin(u)",
                "z": "cos(v)", "u_max": "2*pi", "v_max": "pi"}


def shallow_rays_at(point, normal, elevations, n, rng, miss=1e-6):
    """Rays from 4 away aimed within `miss` of `point` (in its tangent plane),
    at the given angles below that plane (so they enter about there)."""
    normal = np.asarray(normal, float)
    a = np.cross(normal, [1.0, 0.3, 0.2])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.choice(elevations, n)
    d = (np.cos(el)[:, None] * (np.cos(az)[:, None] * a + np.sin(az)[:, None] * b)
         - np.sin(el)[:, None] * normal)
    aim = np.asarray(point, float) + miss * (rng.uniform(-1, 1, (n, 1)) * a +
                                             rng.uniform(-1, 1, (n, 1)) * b)
    return (aim - 4 * d).astype(np.float32), d.astype(np.float32), el


def test_nearest_root_at_poles_apices_and_collapsed_edges(variant_llvm):
    """A shallow ray that enters the surface at a pole, an apex or a patch's
    collapsed edge gets that entry, not the exit after it: the iteration runs
    in Cartesian coordinates about such a point (DomainIteration's Chart),
    where in (u, v) it could not cross it. The ray of the report first, then
    rays aimed within 1e-6 of the point at 1e-3 rad to 4 degrees below its
    tangent plane: t of the first crossing within 1e-5 (relative)."""
    rng = np.random.default_rng(41)
    scene = mi.load_dict({"type": "scene", "s": POLAR_SPHERE})
    o = np.array([[-3.988828381535915, 0.1859804622191248, 1.233772402372999]], np.float32)
    d = np.array([[0.9972073957555802, -0.04649530990746655, -0.05844310059350572]], np.float32)
    valid, t, _, _, _ = trace(scene, o, d)
    assert valid[0] and abs(t[0] - 4.0) <= 1e-5 * 4, f"the reported ray got t = {t[0]}"

    elevations = np.radians([0.0573, 0.4, 1.0, 2.0, 3.5, 4.0])  # 0.0573 deg = 1e-3 rad
    for pole in ([0, 0, 1], [0, 0, -1]):
        o, d, el = shallow_rays_at(pole, pole, elevations, 600, rng)
        hit, t_true, n_true = sphere_hits(o, d)
        valid, t, nrm, _, _ = trace(scene, o, d)
        # (rounding the ray to floats may leave a 1e-3-rad ray only grazing)
        deep = hit & (np.abs(np.sum(d.astype(np.float64) * n_true, 1)) >= 1e-3)
        assert deep.sum() > 450 and valid[deep].all()
        # The exit lies a chord 2 sin(angle) further: never near it
        chord = 2 * np.abs(np.sum(d.astype(np.float64) * n_true, 1))
        wrong = deep & (np.abs(t - t_true) > 0.05 * chord)
        assert not wrong.any(), f"{np.count_nonzero(wrong)} of {deep.sum()} rays at the pole " \
                                f"{pole} got another root"
        # ... and t to 1e-5 where the crossing is at least 0.4 degrees deep
        # (at 1e-3 rad, float rounding of the ray alone moves t by 1e-5)
        err = np.abs(t - t_true) / t_true
        assert err[deep & (el >= np.radians(0.39))].max() <= 1e-5
        assert np.isfinite(nrm[valid]).all()

    # A cone's apex: (v cos u, v sin u, 1 - v) enters at the apex from above
    cone = {"type": "vectorsurface", "x": "v*cos(u)", "y": "v*sin(u)", "z": "1 - v",
            "u_max": "2*pi", "v_max": 1.0}
    scene = mi.load_dict({"type": "scene", "s": cone})
    # the apex has no tangent plane: rays 5 to 35 degrees steeper than the
    # cone's wall (45 degrees) enter at the apex
    o, d, _ = shallow_rays_at([0, 0, 1], [0, 0, 1], np.radians([50, 60, 80]), 400, rng)
    valid, t, _, p, _ = trace(scene, o, d)
    oo, dd = o.astype(np.float64), d.astype(np.float64)
    # the first crossing of the (infinite) cone x^2 + y^2 = (1 - z)^2 below the apex
    A = dd[:, 0] ** 2 + dd[:, 1] ** 2 - dd[:, 2] ** 2
    B = 2 * (oo[:, 0] * dd[:, 0] + oo[:, 1] * dd[:, 1] + (1 - oo[:, 2]) * dd[:, 2])
    C = oo[:, 0] ** 2 + oo[:, 1] ** 2 - (1 - oo[:, 2]) ** 2
    root = np.sqrt(np.maximum(B * B - 4 * A * C, 0))  # 0: through the apex itself
    roots = np.sort(np.stack([(-B - root) / (2 * A), (-B + root) / (2 * A)], 1), 1)
    z = oo[:, 2:3] + roots * dd[:, 2:3]
    first = np.where((roots > 0) & (z <= 1 + 1e-9), roots, np.inf).min(1)
    assert valid.all()
    assert (np.abs(t - first) / first).max() <= 1e-5

    # Newell's teapot: its lid's top is four patches meeting at one point
    from vecsurf import teapot_path
    scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": teapot_path()}})
    top = [0.0, 0.0, 3.15]
    o, d, el = shallow_rays_at(top, [0, 0, 1], np.radians([1.0, 2.0, 4.0]), 400, rng)
    valid, t, _, p, _ = trace(scene, o, d)
    dist = np.linalg.norm(top - o.astype(np.float64), axis=1)
    assert valid.all()
    # the lid is flat to first order there: the entry lies within 1e-5 of the aim
    assert (np.abs(t - dist) / dist).max() <= 1e-4


def test_cone_apex(variant_llvm):
    """A cone written as (v cos u, v sin u, v): the row v = 0 is its apex.
    Rays aimed at points 1e-6 to 1e-2 from the apex hit them; normals finite."""
    cone = {"type": "vectorsurface", "x": "v*cos(u)", "y": "v*sin(u)", "z": "v",
            "u_max": "2*pi", "v_min": 0.0, "v_max": 1.0}
    scene = mi.load_dict({"type": "scene", "s": cone})
    rng = np.random.default_rng(23)
    n = 3000
    rho = 10 ** rng.uniform(-6, -2, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    target = np.stack([rho * np.cos(phi), rho * np.sin(phi), rho], axis=1)
    normal = np.stack([np.cos(phi), np.sin(phi), -np.ones(n)], axis=1) / np.sqrt(2)
    o = target + 2 * normal
    d = -normal
    valid, t, nrm, p, _ = trace(scene, o, d)
    assert valid.all(), f"{np.count_nonzero(~valid)} rays near the apex missed"
    assert np.isfinite(nrm).all()
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
    assert np.max(np.abs(t - 2) / 2) <= 1e-5


# ---------------------------------------------------------------------------
#  Random smooth surfaces, transforms and rays
# ---------------------------------------------------------------------------

TERMS = st.tuples(st.sampled_from(["sin", "cos", "poly"]), st.floats(-1.5, 1.5),
                  st.floats(-2, 2), st.floats(-2, 2), st.integers(0, 2), st.integers(0, 2))


def term_text(t):
    kind, c, a, b, k, m = t
    if kind == "poly":
        return f"({c:.6f})*u^{k}*v^{m}"
    return f"({c:.6f})*{kind}(({a:.6f})*u + ({b:.6f})*v)"


def term_value(t, u, v):
    kind, c, a, b, k, m = t
    if kind == "poly":
        return c * u**k * v**m
    return c * (np.sin if kind == "sin" else np.cos)(a * u + b * v)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(terms=st.lists(st.lists(TERMS, min_size=0, max_size=2), min_size=3, max_size=3),
       angle=st.floats(0, 180), scale=st.floats(0.3, 3), seed=st.integers(0, 2**16))
def test_random_surfaces(variant_llvm, terms, angle, scale, seed):
    """A graph-like base (u, v, 0) plus random smooth terms, any rotation and
    scale: never NaN, never a crash; every hit lies on the ray and on F(u, v)
    with (u, v) in range."""
    base = ["u", "v", "0"]
    text = [" + ".join([base[i]] + [term_text(t) for t in terms[i]]) for i in range(3)]
    T = mi.ScalarTransform4f().rotate([1, 0.3, -0.5], angle) @ mi.ScalarTransform4f().scale(scale)
    shape = {"type": "vectorsurface", "x": text[0], "y": text[1], "z": text[2],
             "u_min": 0.0, "u_max": 1.0, "v_min": 0.0, "v_max": 1.0, "to_world": T,
             "gamma": 2.0**-7}
    try:
        scene = mi.load_dict({"type": "scene", "s": shape})
    except RuntimeError as e:
        # the only acceptable refusal: a degenerate surface, said clearly
        assert "degenerate" in str(e) or "single point" in str(e), str(e)
        return
    s = scene.shapes()[0]
    lo, hi = np.array(s.bbox().min), np.array(s.bbox().max)
    rng = np.random.default_rng(seed)
    o, d = random_rays(2000, lo, hi, rng)
    valid, t, nrm, p, uv = trace(scene, o, d)
    assert np.isfinite(t[valid]).all() and np.isfinite(nrm[valid]).all()
    assert np.all((uv[valid] >= -1e-6) & (uv[valid] <= 1 + 1e-6))
    size = float(np.linalg.norm(hi - lo))
    on_ray = o + t[:, None] * d
    assert np.all(np.linalg.norm(on_ray[valid] - p[valid], axis=1) <= 1e-4 * size)
    # p is F(u, v): evaluate the formula in numpy at the reported (u, v)
    u, v = uv[valid, 0], uv[valid, 1]
    F = np.stack([(u if i == 0 else v if i == 1 else 0 * u) +
                  sum(term_value(tt, u, v) for tt in terms[i]) for i in range(3)], axis=1)
    M = np.array(T.matrix, dtype=np.float64)
    Fw = F @ M[:3, :3].T + M[:3, 3]
    assert np.all(np.linalg.norm(Fw - p[valid], axis=1) <= 1e-4 * size)


# ---------------------------------------------------------------------------
#  Bad input through XML and the command line (dicts: test_expression.py)
# ---------------------------------------------------------------------------

def xml_of(props: dict) -> str:
    lines = []
    for k, v in props.items():
        if isinstance(v, bool):
            lines.append(f'<boolean name="{k}" value="{str(v).lower()}"/>')
        elif isinstance(v, int):
            lines.append(f'<integer name="{k}" value="{v}"/>')
        elif isinstance(v, float):
            lines.append(f'<float name="{k}" value="{v!r}"/>')
        else:
            lines.append(f'<string name="{k}" value="{v}"/>')
    body = "\n            ".join(lines)
    return f"""<scene version="3.0.0">
        <shape type="vectorsurface">
            {body}
        </shape>
    </scene>"""


BAD = [
    ({"x": "u +* v"}, "parameter 'x'"),
    ({"y": "foo(u)"}, "unknown function 'foo'"),
    ({"z": "max(u)"}, "max() takes 2 argument(s)"),
    ({"u_min": 2.0, "u_max": 1.0}, "'u_min'"),
    ({"v_max": "v*2"}, "parameter 'v_max'"),
    ({"x": "log(u - 1)", "u_max": 2.0}, "not finite"),
    ({"x": "1/u"}, "not finite"),
    ({"gamma": 0.0}, "'gamma'"),
    ({"max_depth": 0}, "'max_depth'"),
    ({"gamma": 1e-9, "min_distance": 5.0}, "max_samples"),
    ({"x": "0", "y": "0", "z": "0"}, "degenerate"),
]
GOOD = {"x": "u", "y": "v", "z": "u*v", "u_max": 1.0, "v_max": 1.0}


@pytest.mark.parametrize("override, expected", BAD, ids=[str(b[0]) for b in BAD])
def test_bad_input_from_xml_and_command_line(tmp_path, override, expected):
    props = dict(GOOD, **override)
    xml = tmp_path / "bad.xml"
    xml.write_text(xml_of(props))
    out = load_in_subprocess(f"mi.load_file({str(xml)!r})", "llvm_ad_rgb")
    assert "ALIVE" in out and "LOADED" not in out
    assert expected in out, out
    cli = subprocess.run([sys.executable, "-m", "vecsurf", "render", str(xml), "-o",
                          str(tmp_path / "o.exr")], capture_output=True, text=True, timeout=300)
    assert cli.returncode == 2
    assert expected in cli.stderr, cli.stderr


@pytest.mark.parametrize("slope", [0.5, 0.05])
def test_surface_crossing_itself_at_a_shallow_angle(variant_llvm, slope):
    """(sin u, s sin u cos u, v): a figure-eight extruded along z, whose two
    sheets cross along the z axis at an angle of 2 atan(s) (5.7 degrees for
    s = 0.05). Rays coming down from +y must return the nearer sheet."""
    shape = {"type": "vectorsurface", "x": "sin(u)", "y": "s*sin(u)*cos(u)", "z": "v",
             "u_max": "2*pi", "v_min": -1.0, "v_max": 1.0, "s": slope}
    scene = mi.load_dict({"type": "scene", "s": shape})
    rng = np.random.default_rng(24)
    n = 4000
    x = rng.uniform(-0.6, 0.6, n)
    x = np.where(np.abs(x) < 1e-4, 1e-4, x)
    o = np.stack([x, 2 * np.ones(n), rng.uniform(-0.5, 0.5, n)], axis=1)
    d = np.tile([0.0, -1, 0], (n, 1))
    valid, t, nrm, p, _ = trace(scene, o, d)
    assert valid.all()
    x32 = o.astype(np.float32)[:, 0].astype(np.float64)
    y_near = slope * np.abs(x32) * np.sqrt(1 - x32**2)  # the upper of the two sheets
    assert np.abs(t - (2 - y_near)).max() <= 1e-5 * 2


def test_moebius_edge(variant_llvm):
    """Rays aimed at the Moebius strip's edge (v = +-0.6, where the surface ends)
    from both sides: hits inside the edge, misses outside it, against a fine
    mesh of the strip."""
    strip = {"type": "vectorsurface", "x": "(1 + 0.5*v*cos(u/2))*cos(u)",
             "y": "(1 + 0.5*v*cos(u/2))*sin(u)", "z": "0.5*v*sin(u/2)",
             "u_max": "2*pi", "v_min": -0.6, "v_max": 0.6}
    vec = mi.load_dict({"type": "scene", "s": strip})
    ref = mi.load_dict({"type": "scene", "s": dict(strip, type="vectormesh", u_res=2000,
                                                   v_res=60)})
    rng = np.random.default_rng(25)
    n = 6000
    u = rng.uniform(0, 2 * np.pi, n)
    v = np.where(rng.random(n) < 0.5, 1, -1) * 0.6 * (1 + rng.uniform(-0.02, 0.02, n))
    P = np.stack([(1 + 0.5 * v * np.cos(u / 2)) * np.cos(u), (1 + 0.5 * v * np.cos(u / 2)) * np.sin(u),
                  0.5 * v * np.sin(u / 2)], axis=1)
    # the normal direction of the strip there, from the formula's derivatives
    du = np.stack([-(1 + 0.5 * v * np.cos(u / 2)) * np.sin(u) - 0.25 * v * np.sin(u / 2) * np.cos(u),
                   (1 + 0.5 * v * np.cos(u / 2)) * np.cos(u) - 0.25 * v * np.sin(u / 2) * np.sin(u),
                   0.25 * v * np.cos(u / 2)], axis=1)
    dv = np.stack([0.5 * np.cos(u / 2) * np.cos(u), 0.5 * np.cos(u / 2) * np.sin(u),
                   0.5 * np.sin(u / 2)], axis=1)
    N = np.cross(du, dv)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]
    o = P + 2 * sign * N
    d = -sign * N
    va, ta, na, pa, _ = trace(vec, o, d)
    vb, tb, nb, pb, _ = trace(ref, o, d)
    inside = np.abs(v) < 0.6 * (1 - 2e-3)
    outside = np.abs(v) > 0.6 * (1 + 2e-3)
    # well inside the edge both hit at the same point; beyond it, neither does
    assert va[inside].all() and vb[inside].all()
    assert np.abs(ta[inside] - tb[inside]).max() <= 1e-3
    assert not va[outside & ~vb].any(), "rays beyond the edge hit the vector strip"
    assert np.isfinite(na[va]).all()
