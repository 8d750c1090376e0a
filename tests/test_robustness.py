"""Hard cases, second set: grazing rays, singular parameterizations, random
surfaces (hypothesis), and bad input through XML, dicts and the command line.
The numbers asserted here are listed in docs/robustness.md."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import mitsuba as mi

from conftest import SPHERE, TORUS, angle_between, load_in_subprocess, random_rays, trace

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
