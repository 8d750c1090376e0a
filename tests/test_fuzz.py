"""A fuzz of the surface language (issue 17): random expressions over every
function, with random ranges (some reversed, some tiny), each loaded in a
worker process. No crash, no hang, every load within 10 s, and every refusal
names the plugin and its cause. CI runs 400 of them at a coarse gamma; the
whole fuzz is `python -m vecsurf fuzz --count 10000` at the defaults."""

from vecsurf.fuzz import LOAD_LIMIT, random_expression, run_fuzz

import numpy as np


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
