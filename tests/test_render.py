"""Renders of the vector sphere and of Mitsuba's built-in `sphere` in one scene.

Same scene, same seed, same sampler: the only difference is the shape's
intersection routine, so the images agree up to Monte Carlo noise (the two
shapes' hit points differ by float rounding, which decorrelates some paths).
Bounds: the mean absolute difference is within 2% of the mean pixel value,
and fewer than 0.5% of the pixels differ by more than 6 standard errors of
their own Monte Carlo estimate (estimated from two seeds).
"""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, save_failure_images

RES, SPP = 96, 64


def scene(shape, integrator):
    return mi.load_dict({
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective", "fov": 40,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0.5, -4, 1.5], target=[0, 0, 0],
                                                       up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": SPP},
        },
        "light": {"type": "point", "position": [2, -3, 4], "intensity": {"type": "rgb", "value": 25}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}},
        "floor": {"type": "rectangle",
                  "to_world": mi.ScalarTransform4f().translate([0, 0, -1.0]) @ mi.ScalarTransform4f().scale(4),
                  "bsdf": {"type": "diffuse"}},
        "shape": dict(shape, bsdf={"type": "roughplastic", "alpha": 0.2}),
    })


def render(sc, seed):
    img = np.array(mi.render(sc, seed=seed), dtype=np.float64)
    assert np.isfinite(img).all(), "the render has NaN or Inf pixels"
    return img


@pytest.mark.parametrize("integrator", [{"type": "path", "max_depth": 4},
                                        {"type": "direct"}], ids=["path", "direct"])
def test_vector_sphere_matches_builtin_sphere(variant_llvm, integrator):
    vec = scene(SPHERE, integrator)
    ref = scene({"type": "sphere"}, integrator)
    a0, a1 = render(vec, 0), render(vec, 1)
    b0, b1 = render(ref, 0), render(ref, 1)
    # Per-pixel standard error of one render, from the two seeds of both shapes
    sigma = np.sqrt(((a0 - a1) ** 2 + (b0 - b1) ** 2) / 4) + 1e-3
    diff = np.abs(a0 - b0)
    mae = diff.mean()
    outliers = np.mean(np.max(diff / sigma, axis=2) > 6)
    ok = mae <= 0.02 * b0.mean() and outliers < 0.005
    if not ok:
        folder = save_failure_images(f"sphere_vs_builtin_{integrator['type']}",
                                     {"vectorsurface": a0, "sphere": b0, "difference": diff})
        pytest.fail(f"mean abs difference {mae:.4g} (mean {b0.mean():.4g}), "
                    f"outlier fraction {outliers:.4g}; images in {folder}")


def test_depth_and_normals_match_builtin_sphere(variant_llvm):
    """Geometry without noise: depth and shading normals from the aov integrator."""
    aov = {"type": "aov", "aovs": "dd:depth,nn:sh_normal"}
    vec = render(scene(SPHERE, aov), 0)
    ref = render(scene({"type": "sphere"}, aov), 0)
    # box filter, one sample per pixel centre is not guaranteed: compare where both
    # images see the sphere in every sample (depth well below the floor's)
    depth_v, depth_r = vec[..., 0], ref[..., 0]
    inside = (depth_r > 0) & (depth_r < 3.6) & (depth_v > 0) & (depth_v < 3.6)
    assert inside.mean() > 0.1
    rel = np.abs(depth_v - depth_r)[inside] / depth_r[inside]
    coverage_diff = np.mean(np.abs(depth_v - depth_r) > 1e-3 * np.maximum(depth_r, 1))
    assert np.median(rel) <= 1e-5
    assert coverage_diff <= 0.02, f"{coverage_diff:.3%} of the pixels differ in depth"
