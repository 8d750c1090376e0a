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
