"""A vectorsurface as an area emitter: positions sampled by area, emitted power
against the closed form, renders lit only by it against its vectormesh, and
no sampling table on a shape that does not emit.

Monte Carlo bounds: an estimate is accepted within 5 standard errors (its
own sample standard deviation over sqrt(n)) of the truth, plus the
quadrature error of the area (below 1e-6 relative for the torus).
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import TORUS, save_failure_images

R, r = 1.0, 0.35
AREA = 4 * np.pi**2 * R * r  # the torus' area, closed form
RADIANCE = 2.0


def emitting_torus(**kw):
    return dict(TORUS, emitter={"type": "area", "radiance": {"type": "rgb", "value": RADIANCE}},
                **kw)


def uniform(rng, n):
    return mi.Point2f(rng.random(n), rng.random(n))


def within_mc(samples, truth, k=5.0):
    samples = np.asarray(samples, dtype=np.float64)
    se = samples.std(ddof=1) / np.sqrt(len(samples))
    return abs(samples.mean() - truth) <= k * se + 1e-6 * abs(truth), samples.mean(), se


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_emitted_power_is_radiance_area_pi(variant):
    """The mean weight of emitter.sample_ray is the emitted power L A pi."""
    mi.set_variant(variant)
    shape = mi.load_dict(emitting_torus())
    emitter = shape.emitter()
    rng = np.random.default_rng(1)
    n = 200_000 if variant.startswith("llvm") else 4_000
    if variant.startswith("llvm"):
        _, w = emitter.sample_ray(0.0, 0.5, uniform(rng, n), uniform(rng, n))
        weights = np.array(w[0], dtype=np.float64)
    else:
        weights = [emitter.sample_ray(0.0, 0.5, mi.Point2f(*rng.random(2)),
                                      mi.Point2f(*rng.random(2)))[1][0] for _ in range(n)]
    ok, mean, se = within_mc(weights, RADIANCE * AREA * np.pi)
    assert ok, f"power {mean:.5g} +- {se:.2g}, closed form {RADIANCE * AREA * np.pi:.5g}"


def test_pdf_position_agrees_with_sample_position(variant_llvm):
    shape = mi.load_dict(emitting_torus())
    rng = np.random.default_rng(2)
    n = 200_000
    ps = shape.sample_position(0.0, uniform(rng, n))
    pdf = np.array(ps.pdf, dtype=np.float64)
    again = np.array(shape.pdf_position(ps), dtype=np.float64)
    p = np.stack([np.array(ps.p[i], dtype=np.float64) for i in range(3)], axis=1)
    uv = np.stack([np.array(ps.uv[i], dtype=np.float64) for i in range(2)], axis=1)
    # On the torus, with unit normals pointing away from the tube's centre line
    rho = np.hypot(p[:, 0], p[:, 1])
    assert np.abs(np.hypot(rho - R, p[:, 2]) - r).max() < 1e-5
    # pdf_position reads ps.uv and finds the same density (a point rounded across
    # a cell border takes its neighbour's probability, a few percent apart)
    rel = np.abs(again / pdf - 1)
    assert np.mean(rel < 1e-4) > 0.999 and rel.max() < 0.1
    # The integral of 1/pdf over the samples is the area
    ok, mean, se = within_mc(1 / pdf, AREA)
    assert ok, f"E[1/pdf] = {mean:.6g} +- {se:.2g}, area {AREA:.6g}"
    # Uniform by area: the outer half of the tube (cos v > 0) holds the fraction
    # (pi R + 2 r) / (2 pi R) of the area
    outer = np.cos(2 * np.pi * uv[:, 1]) > 0
    f = (np.pi * R + 2 * r) / (2 * np.pi * R)
    assert abs(outer.mean() - f) <= 5 * np.sqrt(f * (1 - f) / n)


def test_non_emitting_shape_builds_no_table(variant_scalar):
    coarse = {"gamma": 2.0**-6}  # the tree does not matter here
    plain = mi.load_dict(dict(TORUS, **coarse))
    assert "area_sampling = none (not an emitter)" in str(plain)
    assert "area_sampling = table of 4096 parameter cells" in str(mi.load_dict(emitting_torus(**coarse)))
    with pytest.raises(RuntimeError, match="emitter"):
        plain.sample_position(0.0, mi.Point2f(0.5, 0.5))


def test_textured_radiance_samples_through_eval_parameterization(variant_llvm):
    """A spatially varying radiance samples uv from the texture and maps it with
    eval_parameterization: the power of a 2 x 2 checkerboard of 0 and 2 over the
    parameter square is the integral of L over the area, times pi."""
    tiles = np.zeros((2, 2, 3), dtype=np.float32)
    tiles[0, 1] = tiles[1, 0] = RADIANCE
    shape = mi.load_dict(dict(TORUS, emitter={"type": "area", "radiance": {
        "type": "bitmap", "bitmap": mi.Bitmap(tiles), "filter_type": "nearest", "raw": True}}))
    rng = np.random.default_rng(3)
    n = 200_000
    _, w = shape.emitter().sample_ray(0.0, 0.5, uniform(rng, n), uniform(rng, n))
    # 2 fills two opposite tiles of the 2 x 2 checkerboard in uv; the area
    # element r (R + r cos v) does not depend on u and is symmetric about v = pi,
    # so each colour holds half of the area
    ok, mean, se = within_mc(np.array(w[0], dtype=np.float64), 0.5 * RADIANCE * AREA * np.pi)
    assert ok, f"power {mean:.5g} +- {se:.2g}, expected {0.5 * RADIANCE * AREA * np.pi:.5g}"


# ---------------------------------------------------------------------------
#  A floor and a sphere lit only by the torus, against its vectormesh
# ---------------------------------------------------------------------------

RES, SPP = 64, 64


@pytest.fixture(scope="module")
def lit_scene():
    """One scene per variant and shape type, the integrators passed to mi.render;
    released with the module (a live emitter is traced into every later kernel)."""
    scenes = {}

    def get(shape_type):
        key = (mi.variant(), shape_type)
        if key not in scenes:
            scenes[key] = make_lit_scene(shape_type)
        return scenes[key]
    yield get
    scenes.clear()


def make_lit_scene(shape_type):
    fine = {"chord_error": 2e-4} if shape_type == "vectormesh" else {}
    torus = emitting_torus(type=shape_type, **fine,
                           to_world=mi.ScalarTransform4f().translate([0, 0, 1.2])
                           @ mi.ScalarTransform4f().rotate([1, 0, 0], 50))
    return mi.load_dict({
        "type": "scene",
        "sensor": {
            "type": "perspective", "fov": 45,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, -5, 3], target=[0, 0, 0.5],
                                                       up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": SPP},
        },
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}},
        "ball": {"type": "sphere", "to_world": mi.ScalarTransform4f().translate([1.2, 0.6, 0.5])
                 @ mi.ScalarTransform4f().scale(0.5), "bsdf": {"type": "diffuse"}},
        "torus": torus,
    })


def render(sc, seed, integrator):
    img = np.array(mi.render(sc, seed=seed, integrator=integrator), dtype=np.float64)
    dr.sync_thread()
    assert np.isfinite(img).all(), "the render has NaN or Inf pixels"
    return img


INTEGRATORS = [{"type": "path", "max_depth": 3}, {"type": "direct"},
               {"type": "ptracer", "max_depth": 3}]


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "scalar_rgb"])
@pytest.mark.parametrize("integrator", INTEGRATORS, ids=[i["type"] for i in INTEGRATORS])
def test_lit_by_vectorsurface_matches_vectormesh(integrator, variant, lit_scene):
    """The mesh (chord error 2e-4, a fortieth of a pixel here) differs from the
    surface by far less than the noise; the particle tracer samples different
    points of the two emitters, so its renders are independent. Compared on
    8 x 8-pixel blocks: each block's mean difference within 6 standard errors
    (from the per-pixel variance of two seeds of each render, pooled over the
    block) plus 1% of the image mean; the image means within 5 standard errors."""
    mi.set_variant(variant)
    vec, ref = lit_scene("vectorsurface"), lit_scene("vectormesh")
    integrator = mi.load_dict(integrator)
    a0, a1 = render(vec, 0, integrator), render(vec, 1, integrator)
    b0, b1 = render(ref, 0, integrator), render(ref, 1, integrator)
    assert b0.mean() > 0.05, "the scene is not lit"
    var = ((a0 - a1) ** 2 + (b0 - b1) ** 2) / 2  # var(a0) + var(b0), per pixel
    B = 8
    blocks = lambda x: x.reshape(RES // B, B, RES // B, B, -1).sum(axis=(1, 3)) / B**2  # noqa: E731
    diff = blocks(a0 - b0)
    se = np.sqrt(blocks(var) / B**2)
    worst = np.max(np.abs(diff) / (6 * se + 0.01 * b0.mean()))
    se_mean = np.sqrt(var.mean() / var[..., 0].size)
    mean_ok = abs(a0.mean() - b0.mean()) <= 5 * se_mean
    if not (worst <= 1 and mean_ok):
        folder = save_failure_images(f"emitter_{variant}_{integrator['type']}",
                                     {"vectorsurface": a0, "vectormesh": b0,
                                      "difference": np.abs(a0 - b0)})
        pytest.fail(f"worst block at {worst:.3g} of its bound; means {a0.mean():.5g} and "
                    f"{b0.mean():.5g} (standard error {se_mean:.2g}); images in {folder}")


def test_emitting_figure(variant_llvm):
    """A figure emits as a whole: two spheres of radii 1 and 0.5 (surfaces 0 and
    1 of one shape) emit L (4 pi (1 + 0.25)) pi, their samples split 4 : 1 by
    area, every sample lies on its sphere, and pdf_position (which reads the
    surface from uv) gives the density the sample was drawn with."""
    sph = lambda a, c, s="": {f"x{s}": f"{a}*sin(u)*cos(v) + {c}", f"y{s}": f"{a}*sin(u)*sin(v)",  # noqa: E731
                              f"z{s}": f"{a}*cos(u)", f"u_max{s}": "pi", f"v_max{s}": "2*pi"}
    shape = mi.load_dict({"type": "vectorsurface", **sph(1.0, -1.5), **sph(0.5, 1.5, "1"),
                          "emitter": {"type": "area",
                                      "radiance": {"type": "rgb", "value": RADIANCE}}})
    area = 4 * np.pi * (1 + 0.25)
    rng = np.random.default_rng(4)
    n = 200_000
    _, w = shape.emitter().sample_ray(0.0, 0.5, uniform(rng, n), uniform(rng, n))
    ok, mean, se = within_mc(np.array(w[0], dtype=np.float64), RADIANCE * area * np.pi)
    assert ok, f"power {mean:.5g} +- {se:.2g}, closed form {RADIANCE * area * np.pi:.5g}"
    ps = shape.sample_position(0.0, uniform(rng, n))
    p = np.stack([np.array(ps.p[i], dtype=np.float64) for i in range(3)], axis=1)
    second = np.array(ps.uv[0]) >= 0.5
    radius = np.where(second, 0.5, 1.0)
    centre = np.where(second, 1.5, -1.5)
    dist = np.linalg.norm(p - np.stack([centre, 0 * centre, 0 * centre], 1), axis=1)
    assert np.abs(dist - radius).max() < 1e-5
    f = 0.25 / 1.25
    assert abs(second.mean() - f) <= 5 * np.sqrt(f * (1 - f) / n)
    pdf = np.array(ps.pdf, dtype=np.float64)
    again = np.array(shape.pdf_position(ps), dtype=np.float64)
    assert np.mean(np.abs(again / pdf - 1) < 1e-4) > 0.999
