"""The classification tree: str(shape) statistics, their consistency, and the
behaviour the method prescribes (more samples and leaves as gamma shrinks,
neighbour inclusion adds leaves, max_depth stops singular domains)."""

import re

import numpy as np
import pytest

import mitsuba as mi

from conftest import SPHERE, TORUS, random_rays, trace
from vecsurf.bench import tree_stats as stats

FIELDS = ["samples", "dp", "depth", "nodes", "leaves", "surface_leaves", "neighbor_leaves",
          "max_depth_leaves", "domains", "pieces", "build_time", "tree_memory"]


def load(variant, **kw):
    mi.set_variant(variant)
    return mi.load_dict(dict(TORUS, **kw))


def test_stats_present_and_consistent(variant_scalar):
    shape = mi.load_dict(dict(TORUS))
    s = stats(shape)
    for f in FIELDS:
        assert f in s, f"str(shape) lacks '{f}'"
    # Leaves with samples plus the ones added by neighbour inclusion are the domains
    assert s["surface_leaves"] + s["neighbor_leaves"] == s["domains"]
    assert shape.primitive_count() == 1  # the shape walks the domains itself
    assert s["surface_leaves"] <= s["leaves"]
    # An octree: every internal node has 8 children
    assert s["nodes"] == 1 + 8 * ((s["nodes"] - s["leaves"]))
    assert s["max_depth_leaves"] <= s["surface_leaves"]
    assert 0 < s["build_time"] < 120
    # memory: at least the domains' boxes, at most a few kB per domain
    assert 48 * s["domains"] <= s["tree_memory"] <= 4096 * s["domains"]
    # dp from (8): L_min gamma / max(|F_u| + |F_v|), with max = (R + r) + r enlarged by 10%
    L = float(re.search(r"min_distance = ([0-9.e+-]+)", str(shape)).group(1))
    assert s["dp"] == pytest.approx(L * 2.0**-10 / (1.1 * (1.35 + 0.35)), rel=1e-3)


def test_smaller_gamma_more_samples_and_leaves(variant_scalar):
    coarse = stats(mi.load_dict(dict(TORUS, gamma=2.0**-6, min_distance=3.0)))
    fine = stats(mi.load_dict(dict(TORUS, gamma=2.0**-9, min_distance=3.0)))
    # samples grow as 1/gamma^2: a factor 64 for 3 halvings (rounding aside)
    assert 50 < fine["samples"] / coarse["samples"] < 80
    assert fine["surface_leaves"] >= coarse["surface_leaves"]


def test_neighbor_inclusion_adds_domains(variant_scalar):
    on = stats(mi.load_dict(dict(TORUS, gamma=2.0**-7)))
    off = stats(mi.load_dict(dict(TORUS, gamma=2.0**-7, neighbors=False)))
    assert off["neighbor_leaves"] == 0
    assert on["neighbor_leaves"] > 0
    assert on["domains"] == off["domains"] + on["neighbor_leaves"]


def test_paper_criterion_alone_stops_early(variant_scalar):
    """With the paper's criterion alone a torus stops at a shallow depth: a
    domain holds at most one extremum of x, y and z (counted as connected
    sets of extremum samples), which the 8 octants of the root already satisfy
    for most of it."""
    s = stats(mi.load_dict(dict(TORUS, gamma=2.0**-7, split="extrema")))
    both = stats(mi.load_dict(dict(TORUS, gamma=2.0**-7)))
    assert 1 <= s["depth"] <= 4
    assert s["surface_leaves"] < both["surface_leaves"]


def test_cone_apex_stops_at_max_depth(variant_scalar):
    cone = {"type": "vectorsurface", "x": "v*cos(u)", "y": "v*sin(u)", "z": "v",
            "u_max": "2*pi", "v_min": 0.0, "v_max": 1.0, "max_depth": 7, "gamma": 2.0**-7}
    s = stats(mi.load_dict(cone))
    assert s["depth"] == 7
    assert s["max_depth_leaves"] >= 1


def test_surface_area(variant_scalar):
    torus = mi.load_dict(dict(TORUS, gamma=2.0**-6))
    assert float(torus.surface_area()[0] if hasattr(torus.surface_area(), "__len__")
                 else torus.surface_area()) == pytest.approx(4 * np.pi**2 * 0.35, rel=1e-6)
    sphere = mi.load_dict(dict(SPHERE, a=2.0, gamma=2.0**-6))
    area = sphere.surface_area()
    area = float(area[0] if hasattr(area, "__len__") else area)
    assert area == pytest.approx(16 * np.pi, rel=1e-6)


def test_default_min_distance_keeps_to_the_sample_budget(variant_scalar):
    s = stats(mi.load_dict(dict(TORUS)))
    assert s["samples"] <= 2**21 * 1.01
    # the default is the bounding box diagonal (3.88 for this torus) or larger
    L = float(re.search(r"min_distance = ([0-9.e+-]+)", str(mi.load_dict(dict(TORUS)))).group(1))
    assert L >= 3.88


def test_sample_limit_error(variant_scalar):
    with pytest.raises(RuntimeError) as e:
        mi.load_dict(dict(TORUS, gamma=2.0**-16, min_distance=4.0))
    msg = str(e.value)
    assert "samples" in msg and "gamma" in msg and "min_distance" in msg


def test_to_world_update_rebuilds(variant_llvm):
    shape = mi.load_dict(dict(TORUS, gamma=2.0**-7))
    before = np.array(shape.bbox().max)
    params = mi.traverse(shape)
    params["to_world"] = mi.Transform4f().translate([5, 0, 0])
    params.update()
    after = np.array(shape.bbox().max)
    assert after[0] == pytest.approx(before[0] + 5, abs=1e-3)
    assert shape.bbox(0).min[0] > 3


# The exponential shell of the speed issue: curvature and derivatives grow
# by e^(18/4) = 90 from one end to the other
SHELL = {"type": "vectorsurface", "x": "exp(v/4)*(1.2 + cos(u))*cos(v)",
         "y": "exp(v/4)*(1.2 + cos(u))*sin(v)", "z": "exp(v/4)*(sin(u) - 1.5) + 0.3*v",
         "u_max": "2*pi", "v_min": -12.0, "v_max": 6.0}


def test_tree_follows_the_surface_not_its_worst_corner(variant_llvm):
    """The shell's coiled small end no longer splits to max_depth: there the
    normal criterion is not judged in domains below 16 margins (the
    paper's criterion still is), so the tree is under 2 MB (it was 6.6 MB,
    24 000 domains). It stays hole-free: 60 000 random rays against hits of
    a 1.6M-triangle mesh polished by Newton on F in float64 (an evaluator of
    its own, vecsurf.truth.Parametric): every ray whose polished hit has
    |cos| >= 0.05 is hit, at that t (1e-5 relative)."""
    from vecsurf.truth import Parametric, polish_hits
    scene = mi.load_dict({"type": "scene", "s": dict(SHELL)})
    (shape,) = scene.shapes()
    s = stats(shape)
    assert s["tree_memory"] < 2 * 2**20, s["tree_memory"]
    assert s["max_depth_leaves"] == 0
    mesh = mi.load_dict({"type": "scene", "s": dict(SHELL, type="vectormesh", u_res=200, v_res=4000)})
    bb = shape.bbox()
    rng = np.random.default_rng(31)
    o, d = random_rays(60_000, np.array(bb.min), np.array(bb.max), rng)
    valid, t, n, p, uv = trace(scene, o, d)
    m_valid, m_t, _, _, m_uv = trace(mesh, o, d)
    F = Parametric(SHELL)
    hit, t_true, n_true = polish_hits(F, o, d, m_valid, m_t, m_uv)
    cos = np.abs(np.sum(d.astype(np.float64) * n_true, axis=1))
    steady = hit & (cos >= 0.05)
    assert steady.sum() > 10_000
    holes = steady & ~valid
    assert holes.sum() == 0, f"{holes.sum()} holes of {steady.sum()}"
    # Every hit of the shape is a root (it polishes to itself), and none is
    # farther than the mesh's: the mesh may miss a thin coil before it
    own, t_own, _ = polish_hits(F, o, d, valid, t, uv)
    assert own[valid].all()
    assert (np.abs(t_own[valid] - t[valid]) <= 1e-5 * t[valid]).all()
    assert (t[steady] <= t_true[steady] * (1 + 1e-5)).all()
