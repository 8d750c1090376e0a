"""A fuzz of the surface language (issue 17): random expressions over every
function, with random ranges (some reversed, some tiny), each loaded in a
worker process. No crash, no hang, every load within 10 s, every refusal
names the plugin and its cause, and every formula that loads runs as native
code (compiled_formula.h checked it against the interpreter). CI runs 400 of
them at a coarse gamma; the whole fuzz is `python -m vecsurf fuzz --count
10000` at the defaults."""

import re
import textwrap

import mitsuba as mi
import numpy as np
import pytest

from vecsurf.fuzz import LOAD_LIMIT, random_expression, run_fuzz


def test_random_expressions_load_or_are_refused_clearly():
    results, problems = run_fuzz(400, seed=17, gamma=2.0**-6, batch=200)
    assert len(results) == 400
    assert not problems, problems[:3]
    loaded = sum(r["status"] == "loaded" for r in results)
    # both outcomes occur: the fuzz reaches the tree builder and the refusals
    assert 40 <= loaded <= 360, loaded
    assert max(r["seconds"] for r in results) <= LOAD_LIMIT


def test_generator_covers_the_language():
    rng = np.random.default_rng(0)
    text = " ".join(random_expression(rng) for _ in range(2000))
    for name in ("sin(", "cos(", "tan(", "asin(", "acos(", "atan(", "atan2(", "sinh(", "cosh(",
                 "tanh(", "exp(", "log(", "sqrt(", "abs(", "pow(", "min(", "max(", "^", "/"):
        assert name in text, name


def test_a_curve_is_refused_by_name():
    """Found by the fuzz: x, y, z that depend on u alone trace a curve; the
    area table had no mass and Mitsuba's error named a distribution."""
    from conftest import load_in_subprocess

    out = load_in_subprocess('mi.load_dict({"type": "vectorsurface", "x": "u", '
                             '"y": "-sinh(cosh(u))", "z": "cos(acos(tan(u - u)))"})')
    assert "ALIVE" in out and "ERROR" in out
    assert "no area" in out and "curve" in out, out


def test_a_surface_flattened_below_float_is_refused_by_name():
    """Found by the fuzz: y = 0 and z about 1e-144 (a power 2 200 of 0.86): the
    area is positive in double, 1e-143, and zero in the area table's floats."""
    from conftest import load_in_subprocess

    out = load_in_subprocess(
        'mi.load_dict({"type": "vectorsurface", "x": "(e + (v / tan(tanh(v))))", '
        '"y": "sinh(asin(sin(sin(0.0))))", '
        '"z": "pow(atan2((-1.6 - atan2(v, u)), (abs(v) ^ 0)), exp((abs(u) ^ -v)))", '
        '"u_min": -3.923957406272379, "u_max": -3.881603792036851, '
        '"v_min": -1.6659589295485908, "v_max": -1.4645689601754726})')
    assert "ALIVE" in out and "ERROR" in out
    assert "no area" in out and "curve" in out, out


def test_a_sliver_whose_edges_have_no_length_loads_without_perimeter():
    """Found by the fuzz (seed 2): a sliver of u-width 2.6e-4 whose u edges
    meet (u wraps), one v edge a point (z = v^5 there for every u) and the
    other under 1e-9 of the box: every perimeter piece weighed 0 and Mitsuba's
    DiscreteDistribution found no mass. Such edges now have no perimeter
    silhouette; the interior one remains, and it renders without NaN."""
    from conftest import run_python

    r = run_python(textwrap.dedent("""
        import mitsuba as mi, vecsurf, numpy as np
        mi.set_variant('scalar_rgb')
        s = mi.load_dict({"type": "vectorsurface", "x": "6.0", "y": "tanh(v)",
                          "z": "(max(v, ((v / u) / u)) ^ 5)", "k": 0.1,
                          "u_min": -3.6633924959392363, "u_max": -3.663133846904868,
                          "v_min": -3.419976075418007, "v_max": 8.397599648254385})
        interior = int(mi.DiscontinuityFlags.InteriorType)
        print('INTERIOR ONLY', s.silhouette_discontinuity_types() == interior)
        ss = s.sample_silhouette(mi.Point3f(0.3, 0.6, 0.2), mi.DiscontinuityFlags.InteriorType)
        print('SAMPLED', ss.discontinuity_type == interior and ss.pdf > 0)
        sensor = {"type": "perspective", "film": {"type": "hdrfilm", "width": 16, "height": 16},
                  "to_world": mi.ScalarTransform4f().look_at(origin=[30, 0, 3], target=[6, 0, 0],
                                                             up=[0, 0, 1])}
        scene = mi.load_dict({"type": "scene", "s": s, "e": {"type": "constant"},
                              "i": {"type": "path"}, "sensor": sensor})
        print('NAN', int(np.isnan(np.array(mi.render(scene, spp=2))).sum()))
    """))
    assert r.returncode == 0, r.stderr
    assert "INTERIOR ONLY True" in r.stdout and "SAMPLED True" in r.stdout, r.stdout
    assert "NAN 0" in r.stdout, r.stdout


# Found by the fuzz (seed 2, the slowest loads: 13.6 s and 11.8 s on a busy
# machine): y = |sinh(-u + (u + e))| and x = atan(u / (u / pi))^-2 are
# constant but for the rounding of their evaluation, a few ulps that made
# every sample an extremum, split the octree to max_depth (2.3 million
# domains) and scattered a million pieces. Such a coordinate is now flattened.
NOISE_FLAT = {
    "y": ({"x": "atan2(abs((u + log(u))), tanh(v))", "y": "abs(sinh((-u + (u + e))))",
           "z": "(((pi + (2.641 * v)) - sinh(v)) * v)",
           "u_min": 1.8907803687012006, "u_max": 2.0093564471240497,
           "v_min": -0.5920480372342158, "v_max": -0.5806397410492143, "k": 0.93},
          lambda u, v: (np.arctan2(np.abs(u + np.log(u)), np.tanh(v)),
                        np.abs(np.sinh(np.e)) + 0 * u,
                        ((np.pi + 2.641 * v) - np.sinh(v)) * v)),
    "x": ({"x": "(atan((u / (u / pi))) ^ -2)", "y": "cosh(v)", "z": "u",
           "u_min": -2.0120964965675405, "u_max": -2.0066174335167175,
           "v_min": 2.788756025929608, "v_max": 2.79053017764381, "k": 2.733},
          lambda u, v: (np.arctan(np.pi) ** -2 + 0 * u, np.cosh(v), u)),
}


@pytest.mark.parametrize("axis", sorted(NOISE_FLAT))
def test_a_coordinate_constant_to_rounding_builds_a_small_tree(variant_llvm, axis):
    from conftest import trace

    shape, F = NOISE_FLAT[axis]
    s = mi.load_dict(dict(shape, type="vectorsurface"))
    stats = {k: int(re.search(rf"{k} = (\d+)", str(s)).group(1))
             for k in ("domains", "pieces", "max_depth_leaves")}
    assert stats["max_depth_leaves"] == 0 and stats["domains"] <= 16 and stats["pieces"] <= 8, stats
    # and no hole: rays along the flattened axis meet F(u, v) (off the border,
    # which a float32 ray origin 1e-6 of the ranges away from it may miss)
    scene = mi.load_dict({"type": "scene", "s": s})
    rng = np.random.default_rng(5)
    inside = lambda lo, hi: rng.uniform(lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo), 1000)  # noqa: E731
    u, v = inside(shape["u_min"], shape["u_max"]), inside(shape["v_min"], shape["v_max"])
    P = np.stack(F(u, v), axis=1)
    a = "xyz".index(axis)
    d = np.zeros_like(P)
    d[:, a] = -1
    o = P - d
    valid, _, _, p, _ = trace(scene, o, d)
    size = np.linalg.norm(P.max(0) - P.min(0))
    assert valid.all()
    assert np.abs(p - P).max() <= 1e-3 * size


def test_a_curve_is_refused_before_its_tree():
    """Found by the fuzz (seed 2, 19 s to refuse): x = log(k + v - -u + (-u +
    -v)) is constant to rounding, y and z depend on v alone, so the area is 0;
    the tree of its noise took seconds before the area was checked. The area
    is now checked before the tree too: with a budget of 9 samples, which the
    tree's first stage would refuse, it is still the area that is named."""
    from conftest import load_in_subprocess

    out = load_in_subprocess(
        'mi.load_dict({"type": "vectorsurface", "x": "log((((k + v) - -u) + (-u + -v)))", '
        '"y": "cos(v)", "z": "min(1.0, sqrt(sinh(-v)))", "k": 2.576, "max_samples": 9, '
        '"u_min": -3.0691764896102676, "u_max": -2.976028555459207, '
        '"v_min": -3.1461442268608453, "v_max": -3.1294840678686695})')
    assert "ALIVE" in out and "ERROR" in out
    assert "no area" in out and "curve" in out and "max_samples" not in out, out
