"""The compiled formula (plugin/surfaces/compiled_formula.h): every operation of
the surface language compiles, and the hits it gives are the closed form's.

The plugin checks each compiled formula against the interpreter at 25 points
before using it (1e-9 of the size of F, F_u, F_v) and falls back to the
interpreter otherwise, saying so in str(shape): a formula reported as compiled
has passed that check. The hits are then compared with numpy's values of the
same formula.
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

# z = g(u, v) over [-0.8, 0.8]^2: each line exercises some of the operations
GRAPHS = {
    "add sub mul neg": ("u*v - u + 0.5*v - (-u)", lambda u, v: u * v - u + 0.5 * v + u),
    "div powint": ("1/(2 + u*v) + u^3 - 0.2*(1 + v*v)^-2", lambda u, v: 1 / (2 + u * v) + u**3 - 0.2 * (1 + v * v) ** -2.0),
    "pow sqrt": ("pow(2 + u, 0.5 + v^2)*0.3 + sqrt(2 + v)", lambda u, v: (2 + u) ** (0.5 + v**2) * 0.3 + np.sqrt(2 + v)),
    "sin cos (paired and alone)": ("sin(2*u)*cos(2*u) + 0.5*cos(v)", lambda u, v: np.sin(2 * u) * np.cos(2 * u) + 0.5 * np.cos(v)),
    "tan asin acos atan": ("0.3*tan(u) + 0.2*asin(0.5*v) + 0.1*acos(0.4*u) + atan(u*v)",
                           lambda u, v: 0.3 * np.tan(u) + 0.2 * np.arcsin(0.5 * v) + 0.1 * np.arccos(0.4 * u) + np.arctan(u * v)),
    "atan2": ("0.5*atan2(v + 2, u + 3)", lambda u, v: 0.5 * np.arctan2(v + 2, u + 3)),
    "sinh cosh tanh": ("0.3*sinh(u) + 0.2*cosh(v) + 0.5*tanh(u - v)",
                       lambda u, v: 0.3 * np.sinh(u) + 0.2 * np.cosh(v) + 0.5 * np.tanh(u - v)),
    "exp log": ("0.2*exp(u) + 0.3*log(2 + v)", lambda u, v: 0.2 * np.exp(u) + 0.3 * np.log(2 + v)),
    "abs min max": ("0.3*abs(u - 0.1) + 0.2*min(u, v) + 0.1*max(u, -v)",
                    lambda u, v: 0.3 * np.abs(u - 0.1) + 0.2 * np.minimum(u, v) + 0.1 * np.maximum(u, -v)),
    "a named constant": ("a*u*u + a", lambda u, v: 0.7 * u * u + 0.7),
}

POINTS = [(0.3, -0.2), (-0.55, 0.41), (0.07, 0.66), (-0.71, -0.6), (0.5, 0.12)]


def graph(z, **kw):
    return {"type": "vectorsurface", "x": "u", "y": "v", "z": z,
            "u_min": -0.8, "u_max": 0.8, "v_min": -0.8, "v_max": 0.8, "a": 0.7, **kw}


def vertical_hits(shape, points):
    """Where rays straight down through (u, v, .) meet the shape, and their uv
    (one ray at a time: the same code in scalar and JIT variants)."""
    scene = mi.load_dict({"type": "scene", "s": shape})
    valid, z, uv = [], [], []
    for u, v in points:
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(u, v, 10.0), mi.Vector3f(0, 0, -1)))
        dr.eval(si)
        valid.append(bool(np.array(si.is_valid()).ravel()[0]))
        z.append(float(np.array(si.p.z).ravel()[0]))
        uv.append([float(np.array(si.uv[i]).ravel()[0]) for i in range(2)])
    return np.array(valid), np.array(z), np.array(uv)


@pytest.mark.parametrize("name", list(GRAPHS))
def test_every_operation_compiles_and_hits_the_closed_form(variant_scalar_or_llvm, name):
    z, g = GRAPHS[name]
    shape = mi.load_dict(graph(z))
    assert "formula = compiled by LLVM" in str(shape), str(shape).splitlines()[:8]
    valid, hz, uv = vertical_hits(shape, POINTS)
    u, v = np.array(POINTS).T
    assert valid.all()
    # float32 rays: a few ulps of the height
    assert np.abs(hz - g(u, v)).max() < 2e-6 * max(1.0, np.abs(g(u, v)).max())
    assert np.abs(uv - np.stack([(u + 0.8) / 1.6, (v + 0.8) / 1.6], 1)).max() < 2e-6


def test_interpreter_on_request_gives_the_same_hits(variant_llvm):
    z, _ = GRAPHS["tan asin acos atan"]
    interpreted = mi.load_dict(graph(z, compile_formula=False))
    assert "formula = interpreted (compile_formula = false)" in str(interpreted)
    _, hz_i, uv_i = vertical_hits(interpreted, POINTS)
    _, hz_c, uv_c = vertical_hits(mi.load_dict(graph(z)), POINTS)
    assert np.abs(hz_i - hz_c).max() < 1e-6 and np.abs(uv_i - uv_c).max() < 1e-6


def test_sine_and_cosine_within_two_ulp_of_libm(variant_llvm):
    """The formulas' sin and cos (vecsurf::sincos_fma, written out the same in
    the compiled code) on 100 000 random arguments in each of three ranges,
    against Python's math (libm): at most 2 ulp apart (measured 1.0). An
    argument that is not finite, or too large to hold an angle (|x| >= 2^52),
    gives NaN, which the iteration treats as no point."""
    import ctypes
    import math
    import random

    import vecsurf
    lib = ctypes.CDLL(str(vecsurf.plugin_path("vectorsurface")))
    f = lib.vecsurf_sincos
    f.argtypes = [ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    f.restype = None
    s, c = ctypes.c_double(), ctypes.c_double()
    rng = random.Random(5)
    for width in (1.0, 10.0, 1e4):
        worst = 0.0
        for _ in range(100_000):
            x = rng.uniform(-width, width)
            f(x, ctypes.byref(s), ctypes.byref(c))
            for got, ref in ((s.value, math.sin(x)), (c.value, math.cos(x))):
                worst = max(worst, abs(got - ref) / math.ulp(ref))
        assert worst <= 2.0, (width, worst)
    for x in (0.0, math.pi / 2, -math.pi):
        f(x, ctypes.byref(s), ctypes.byref(c))
        assert abs(s.value - math.sin(x)) <= 1e-16 and abs(c.value - math.cos(x)) <= 1e-16
    for x in (float("inf"), float("-inf"), float("nan"), 2.0**52, -1e300):
        f(x, ctypes.byref(s), ctypes.byref(c))
        assert math.isnan(s.value) and math.isnan(c.value), x


def test_a_changed_constant_reaches_the_compiled_code(variant_llvm):
    """The compiled code reads the constants when it runs: an edit through
    mi.traverse moves the hits without compiling again."""
    scene = mi.load_dict({"type": "scene", "s": graph("a*u*u + a")})
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith(".a")][0]
    params[key] = 0.25
    params.update()
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(0.5, 0.2, 10.0), mi.Vector3f(0, 0, -1)))
    assert float(si.p.z[0]) == pytest.approx(0.25 * 0.25 + 0.25, abs=2e-6)


@pytest.fixture(params=["scalar_rgb", "llvm_ad_rgb"])
def variant_scalar_or_llvm(request):
    mi.set_variant(request.param)
    yield request.param
