"""The surface language: exact derivatives, constants, ranges, and clear errors.

Derivatives are read back from compute_surface_interaction (dp_du, dp_dv, dn_du)
at hits of rays aimed at known parameters, and compared with closed forms.
"""


import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import load_in_subprocess

ALL_FLAGS = mi.RayFlags.All | mi.RayFlags.dNSdUV | mi.RayFlags.dNGdUV


def hit(shape, o, d, flags=None):
    scene = mi.load_dict({"type": "scene", "s": shape})
    ray = mi.Ray3f(mi.Point3f(o), mi.Vector3f(d))
    si = scene.ray_intersect(ray) if flags is None else scene.ray_intersect(ray, flags, True)
    # Evaluate while the scene lives: a JIT kernel traced against it calls the
    # shape when it runs (Mitsuba keeps no reference to the scene in the kernel)
    dr.eval(si)
    dr.sync_thread()
    return si


def vec(x):
    return np.array([float(np.array(x[i]).ravel()[0]) for i in range(len(x))])


def test_derivatives_are_exact(variant_llvm):
    """A paraboloid z = a (x^2 + y^2) written with ^, pow, sqrt, exp and log."""
    shape = {"type": "vectorsurface",
             "x": "u", "y": "v",
             "z": "a*(u^2 + pow(v, 2)) + 0*sqrt(exp(log(1 + u*u)))",
             "u_min": -1.0, "u_max": 1.0, "v_min": -1.0, "v_max": 1.0, "a": 0.5}
    u0, v0 = 0.3, -0.2
    si = hit(shape, [u0, v0, 5.0], [0, 0, -1], ALL_FLAGS)
    assert bool(np.array(si.is_valid())[0])
    # uv in [0, 1]^2, dp_du = F_u * (u_max - u_min)
    assert vec(si.uv) == pytest.approx([(u0 + 1) / 2, (v0 + 1) / 2], abs=1e-6)
    assert vec(si.dp_du) == pytest.approx(np.array([1, 0, 2 * 0.5 * u0]) * 2, abs=1e-5)
    assert vec(si.dp_dv) == pytest.approx(np.array([0, 1, 2 * 0.5 * v0]) * 2, abs=1e-5)
    n = np.array([-u0, -v0, 1.0])
    assert vec(si.n) == pytest.approx(n / np.linalg.norm(n), abs=1e-6)
    assert vec(si.p) == pytest.approx([u0, v0, 0.5 * (u0**2 + v0**2)], abs=1e-6)


def test_second_derivatives_give_dn(variant_llvm):
    """On a sphere of radius a, dn/du = dp/du / a (the Weingarten map is I / a)."""
    a = 2.0
    shape = {"type": "vectorsurface", "x": "a*sin(u)*cos(v)", "y": "a*sin(u)*sin(v)",
             "z": "a*cos(u)", "u_max": "pi", "v_max": "2*pi", "a": a}
    si = hit(shape, [0.3, -6.0, 0.5], [0, 1, 0], ALL_FLAGS)
    assert bool(np.array(si.is_valid())[0])
    assert vec(si.dn_du) == pytest.approx(vec(si.dp_du) / a, abs=1e-4)
    assert vec(si.dn_dv) == pytest.approx(vec(si.dp_dv) / a, abs=1e-4)


@pytest.mark.parametrize("fn, inverse", [("sinh", "asinh"), ("tanh", "atanh"), ("atan", "tan")])
def test_functions_through_a_graph(variant_llvm, fn, inverse):
    """z = f(u) on a strip: the normal's slope equals f'(u) evaluated in numpy."""
    shape = {"type": "vectorsurface", "x": "u", "y": "v", "z": f"0.5*{fn}(u)",
             "u_min": -1.0, "u_max": 1.0, "v_min": -1.0, "v_max": 1.0}
    u0 = 0.4
    si = hit(shape, [u0, 0.1, 3.0], [0, 0, -1])
    d = {"sinh": np.cosh(u0), "tanh": 1 - np.tanh(u0) ** 2, "atan": 1 / (1 + u0**2)}[fn] * 0.5
    n = vec(si.n)
    assert -n[0] / n[2] == pytest.approx(d, rel=1e-5)


def test_power_right_associative_and_unary_minus(variant_scalar):
    # 2^3^2 = 2^9 = 512; -u^2 = -(u^2); so z(u = 1) = 512 - 1
    shape = {"type": "vectorsurface", "x": "u", "y": "v", "z": "(2^3^2 - u^2)/512",
             "u_min": 0.0, "u_max": 1.0, "v_min": 0.0, "v_max": 1.0}
    si = hit(shape, [0.999, 0.5, 5.0], [0, 0, -1])
    assert si.is_valid()
    assert si.p[2] == pytest.approx((512 - 0.999**2) / 512, abs=1e-5)


def test_ranges_accept_constant_expressions(variant_scalar):
    s = mi.load_dict({"type": "vectorsurface", "x": "cos(u)", "y": "sin(u)", "z": "v",
                      "u_min": "-pi/2", "u_max": "k*pi/2", "v_min": 0, "v_max": "h",
                      "k": 1.0, "h": 2.0})
    text = str(s)
    assert "u = [-1.5708, 1.5708]" in text
    assert "v = [0, 2]" in text


# ---------------------------------------------------------------------------
#  Errors: each names the parameter, the offending text and what to do; the
#  process survives (run in a subprocess so that a crash fails the test)
# ---------------------------------------------------------------------------

ERRORS = [
    ({"x": "u +* v"}, ["parameter 'x'", "unexpected '*'", "position 4"]),
    ({"y": "(R + r*cos(v)) * son(u)"}, ["parameter 'y'", "unknown function 'son'", "position 18"]),
    ({"z": "q*sin(v)"}, ["parameter 'z'", "unknown identifier 'q'", "<float>"]),
    ({"x": "atan2(u)"}, ["parameter 'x'", "atan2() takes 2 argument(s), 1 given"]),
    ({"x": "(u + v"}, ["parameter 'x'", "expected ')'"]),
    ({"x": ""}, ["parameter 'x'", "empty"]),
    ({"u_max": "2*pi*u"}, ["parameter 'u_max'", "not allowed in a constant expression"]),
    ({"u_min": 3.0, "u_max": 1.0}, ["'u_min'", "'u_max'", "smaller"]),
    ({"gamma": -1.0}, ["'gamma'"]),
    ({"min_distance": 0.0}, ["'min_distance'"]),
    ({"max_depth": 40}, ["'max_depth'", "[1, 20]"]),
    ({"split": "normals"}, ["'split'", "extrema+normals"]),
    ({"x": "sqrt(u - 1)", "u_min": 0.0, "u_max": 2.0}, ["not finite", "u_min"]),
]


@pytest.mark.parametrize("override, expected", ERRORS, ids=[str(e[0]) for e in ERRORS])
def test_bad_input_clear_error(override, expected):
    shape = {"type": "vectorsurface", "x": "(R + r*cos(v)) * cos(u)",
             "y": "(R + r*cos(v)) * sin(u)", "z": "r*sin(v)", "u_max": "2*pi",
             "v_max": "2*pi", "R": 1.0, "r": 0.35}
    shape.update(override)
    out = load_in_subprocess(f"mi.load_dict({shape!r})")
    assert "ALIVE" in out and "LOADED" not in out
    for piece in expected:
        assert piece in out, f"'{piece}' not in: {out}"


def test_missing_coordinate(variant_scalar):
    with pytest.raises(RuntimeError, match="parameter 'z' is missing"):
        mi.load_dict({"type": "vectorsurface", "x": "u", "y": "v"})
