"""Image gradients with Mitsuba's `direct_projective`: the derivative of a rendered
image with respect to a vector surface's constant (a torus's R) and to its
translation (a sphere's), primary visibility included, against central
differences of renders; the built-in `sphere` in the same scene as the reference
for what Mitsuba itself achieves.

Each gradient is rendered as K independent estimates (seeds): the spread of their
sums measures the noise, and the sums of AD and of the finite differences must
agree within it. The scenes are lit by a `constant` background only: with a floor
and its shadows the indirect visibility (`sppi`) needs more samples (docs/differentiable.md says why), except in the one test of a floor
under a sphere, lit by the background: there the shadow's part of the gradient is
indirect visibility, and without it (`sppi = 0`) the estimate is wrong. (The same
scene with a built-in `sphere` is off by a quarter even with `sppi`: its derivative
with respect to its scale under an area light is, measured, 40% off the finite
differences; docs/differentiable.md.)
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, TORUS

SIZE = 48       # pixels per side
SPP = 64        # per AD estimate (continuous and primary-silhouette samples)
K = 4           # AD estimates
FD_SPP = 512    # per finite-difference render
H = 0.02        # finite-difference step


def scene_with(shape, eye, up, target=(0, 0, 0), floor=None, sppi=0,
               integrator="direct_projective"):
    """The shape before a constant background; or, with `floor` (its height), above a
    floor and lit by a square area light instead, which casts its shadow."""
    shape = dict(shape, bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.4, 0.2]}})
    extra = {"emitter": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}}
    if floor is not None:
        extra = {
            "floor": {"type": "rectangle",
                      "to_world": mi.ScalarTransform4f().translate([0, 0, floor]).scale(6),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.7}}},
            "light": {"type": "rectangle",
                      "to_world": mi.ScalarTransform4f().translate([0.5, 0.3, 4]).scale(1.5)
                      .rotate([1, 0, 0], 180),
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}}},
        }
    return mi.load_dict({
        "type": "scene",
        # guiding "none": the octree guiding of indirect visibility works (the
        # shape projects its silhouettes) but costs minutes on this shape
        "integrator": dict({"type": integrator, "sppc": SPP, "sppp": SPP, "sppi": sppi,
                            "guiding": "none"},
                           **({"max_depth": 3} if integrator == "prb_projective" else {})),
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(eye, target, up),
                   "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "pixel_format": "rgb",
                            "rfilter": {"type": "box"}, "sample_border": True},
                   "sampler": {"type": "independent", "sample_count": SPP}},
        "shape": shape,
        **extra,
    })


def gradient_images(scene, set_theta, spp=SPP):
    """K forward-mode estimates of d(image)/d(theta) at theta = 0 (grey, per pixel)."""
    params = mi.traverse(scene)
    out = []
    for k in range(K):
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        set_theta(params, theta)
        image = mi.render(scene, params, spp=spp, seed=10 + k)
        dr.forward(theta)
        out.append(np.array(dr.grad(image), dtype=np.float64).mean(-1))
    set_theta(params, 0.0)
    return np.stack(out)


def central_differences(scene, set_theta, seeds=(1, 2)):
    """Two estimates (seeds) of (I(h) - I(-h)) / 2h, each side with the same seed."""
    params = mi.traverse(scene)
    out = []
    for seed in seeds:
        sides = []
        for x in (H, -H):
            set_theta(params, x)
            sides.append(np.array(mi.render(scene, params, spp=FD_SPP, seed=seed), dtype=np.float64).mean(-1))
        out.append((sides[0] - sides[1]) / (2 * H))
    set_theta(params, 0.0)
    return np.stack(out)


def compare(ad, fd):
    """Sums and their noise (standard error of each mean), per-pixel correlation and slope."""
    s_ad, s_fd = ad.sum((1, 2)), fd.sum((1, 2))
    noise = np.hypot(s_ad.std(ddof=1) / np.sqrt(len(s_ad)), s_fd.std(ddof=1) / np.sqrt(len(s_fd)))
    a, f = ad.mean(0).ravel(), fd.mean(0).ravel()
    return dict(sum_ad=s_ad.mean(), sum_fd=s_fd.mean(), noise=noise,
                corr=np.corrcoef(a, f)[0, 1], slope=(a @ f) / (f @ f))


def set_R(params, x):
    params["shape.R"] = 1.0 + x
    params.update()


def translate_x(params, x):
    params["shape.to_world"] = mi.Transform4f().translate([x, 0, 0])
    params.update()


@pytest.mark.parametrize("integrator", ["direct_projective", "prb_projective"])
def test_torus_dR_matches_central_differences(variant_llvm, integrator):
    """prb_projective (depth 3: the torus also lit by itself): measured -422 +- 20
    against -424."""
    scene = scene_with(TORUS, eye=[0, -3.5, 3.5], up=[0, 0, 1], integrator=integrator)
    c = compare(gradient_images(scene, set_R), central_differences(scene, set_R))
    # The silhouettes grow with R: the image darkens by a sum of about -450
    assert c["sum_fd"] < -100
    assert abs(c["sum_ad"] - c["sum_fd"]) <= 4 * c["noise"]
    assert abs(c["sum_ad"] / c["sum_fd"] - 1) < 0.15  # noise: about 5% (measured)
    # per pixel, as far as 4 x 64 spp allow (measured 0.96)
    assert c["corr"] > 0.93
    assert 0.9 < c["slope"] < 1.15


def test_sphere_translation_matches_central_differences_and_builtin_sphere(variant_llvm):
    vector = scene_with(SPHERE, eye=[0, 0, 5], up=[0, 1, 0])
    builtin = scene_with({"type": "sphere"}, eye=[0, 0, 5], up=[0, 1, 0])
    ad = gradient_images(vector, translate_x)
    c = compare(ad, central_differences(vector, translate_x))
    ref_ad = gradient_images(builtin, translate_x)
    ref = compare(ref_ad, central_differences(builtin, translate_x))
    # Moving sideways, the image gains on one edge what it loses on the other:
    # the sums vanish (by symmetry) within the noise
    assert abs(c["sum_ad"] - c["sum_fd"]) <= 4 * c["noise"]
    assert c["corr"] > 0.97 and ref["corr"] > 0.97
    assert 0.9 < c["slope"] < 1.15
    # and the vector sphere's gradient image is the built-in sphere's
    a, b = ad.mean(0).ravel(), ref_ad.mean(0).ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.98
    assert abs((a @ b) / (b @ b) - 1) < 0.05
    # a sharp image: the edge pixels carry the gradient, the inside none
    assert np.abs(ad.mean(0)).max() > 5


def scale_by(params, x):
    params["shape.to_world"] = mi.Transform4f().scale(1.0 + x)
    params.update()


def test_floor_shadow_needs_indirect_visibility(variant_llvm):
    """A sphere above a floor, under an area light: growing, it widens its shadow.
    With indirect visibility (sppi) AD meets the finite differences (measured:
    -137 against -136); without it the shadow's share is missing (+15)."""
    view = dict(eye=[0, -5, 2], up=[0, 0, 1], target=[0, 0, -0.3], floor=-1.5)
    fd = central_differences(scene_with(SPHERE, **view), scale_by)
    with_indirect = compare(gradient_images(scene_with(SPHERE, sppi=4 * SPP, **view), scale_by), fd)
    without = compare(gradient_images(scene_with(SPHERE, sppi=0, **view), scale_by), fd)
    assert with_indirect["sum_fd"] < -100
    assert abs(with_indirect["sum_ad"] - with_indirect["sum_fd"]) <= 4 * with_indirect["noise"]
    assert abs(with_indirect["sum_ad"] / with_indirect["sum_fd"] - 1) < 0.1
    assert without["sum_ad"] - without["sum_fd"] > 8 * without["noise"]
    assert with_indirect["corr"] > 0.8


def test_checked_case_reverse_mode(variant_llvm):
    """The speed issue's checked case: a unit sphere 5 away before a constant
    background (fov 40, 48 x 48, box filter), d(mean image)/d(scale) in reverse mode.
    Measured at 512 spp: -0.2913 vector, -0.2911 built-in, -0.2921 central differences."""
    means = {}
    for name, shape in (("vector", SPHERE), ("builtin", {"type": "sphere"})):
        scene = scene_with(shape, eye=[0, 0, 5], up=[0, 1, 0])
        params = mi.traverse(scene)
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        scale_by(params, theta)
        dr.backward(dr.mean(mi.render(scene, params, spp=4 * SPP, seed=3)))
        means[name] = float(dr.grad(theta)[0])
        scale_by(params, 0.0)
        if name == "vector":
            fd = central_differences(scene, scale_by, seeds=(4,))
            means["fd"] = float(fd.mean())
    assert means["fd"] < -0.2
    assert abs(means["vector"] / means["fd"] - 1) < 0.02
    assert abs(means["vector"] / means["builtin"] - 1) < 0.02
