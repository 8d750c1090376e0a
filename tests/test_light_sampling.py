"""A vector surface as a light, sampled by solid angle (plugin/sampling/
solid_angle.h): exact densities, unbiased images, and noise against Mitsuba's
built-in sphere light, which samples its visible cap uniformly in solid angle.

The configuration is the one of Mitsuba's AD-integrator suite that issue 20
quotes ("translate occluder, area light"): a plane, a sphere occluder of radius
0.25 at (2, 0, 2), a sphere light of radius 0.05 at (4, 0, 4), radiance 1000.
CI runs it at 32 x 32 pixels, 64 spp, 4 seeds; `VECSURF_FULL=1 python -m pytest
tests/test_light_sampling.py` runs the issue's 2 048 spp (docs/surfaces.md
quotes both).
"""

import os

import numpy as np
import pytest

import mitsuba as mi
import drjit as dr

import vecsurf  # noqa: F401

FULL = os.environ.get("VECSURF_FULL") == "1"


@pytest.fixture(autouse=True)
def llvm():
    mi.set_variant("llvm_ad_rgb")


def T():
    return mi.ScalarTransform4f()


def vector_sphere(r, c, emit=None, sampling="solid_angle"):
    d = {"type": "vectorsurface", "x": f"{r}*sin(u)*cos(v)", "y": f"{r}*sin(u)*sin(v)",
         "z": f"{r}*cos(u)", "u_max": "pi", "v_max": "2*pi", "to_world": T().translate(list(c)),
         "emitter_sampling": sampling}
    if emit is not None:
        d["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": emit}}
    return d


def builtin_sphere(r, c, emit=None):
    d = {"type": "sphere", "center": list(c), "radius": r}
    if emit is not None:
        d["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": emit}}
    return d


def occluder_scene(light, spp, res):
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 2},
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": T().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "plane": {"type": "rectangle", "to_world": T().scale(2)},
        "occluder": builtin_sphere(0.25, (2, 0, 2)),
        "light": light})


def noise_and_mean(scene, seeds):
    imgs = np.array([np.array(mi.render(scene, seed=s))[..., 0] for s in range(seeds)])
    return np.mean(np.std(imgs, axis=0)), imgs.mean(), imgs.mean(axis=(1, 2)).std() / np.sqrt(seeds)


@pytest.mark.parametrize("distance", [0.3, 1.0, 5.0, 50.0])
def test_sphere_light_density_is_exact(distance):
    """From points at several distances, 1 / pdf over the samples that face the
    point integrates the visible cap's solid angle (closed form), pdf_direction
    returns the sample's own density, and the estimate is nearly constant
    (relative spread under 0.1; area sampling's is about 1)."""
    r, c = 0.05, np.array([4.0, 0.0, 4.0])
    shape = mi.load_dict(vector_sphere(r, c, emit=1.0))
    area = mi.load_dict(vector_sphere(r, c, emit=1.0, sampling="area"))
    n = 100000
    direction = -c / np.linalg.norm(c)
    x = c + direction * (r + distance)
    it = dr.zeros(mi.SurfaceInteraction3f, n)
    it.p = mi.Point3f(*[float(a) for a in x])
    sample = mi.Point2f(np.random.default_rng(1).random((2, n)))
    d = r + distance
    omega = 2 * np.pi * (1 - np.sqrt(1 - (r / d) ** 2))
    spreads = {}
    for name, s in (("solid_angle", shape), ("area", area)):
        ds = s.sample_direction(it, sample)
        front = np.array(dr.dot(ds.n, -ds.d)) > 0
        pdf = np.array(ds.pdf)
        v = np.where(front & (pdf > 0), 1 / np.maximum(pdf, 1e-30), 0)
        assert abs(v.mean() - omega) < 4 * v.std() / np.sqrt(n) + 1e-4 * omega, name
        assert np.quantile(np.abs(np.array(s.pdf_direction(it, ds))[front] / pdf[front] - 1), 0.999) < 1e-4
        spreads[name] = v.std() / v.mean()
    assert spreads["solid_angle"] < 0.1, spreads
    assert spreads["area"] > 0.5, spreads


def test_small_light_noise_against_the_builtin_sphere():
    """Issue 20's configuration: the vector sphere light's image has the
    built-in sphere light's mean (within noise) and at most 1.5 times its
    per-pixel noise at equal spp (it was 11.7 times with area sampling)."""
    spp, res, seeds = (2048, 32, 2) if FULL else (64, 32, 4)
    b_noise, b_mean, b_err = noise_and_mean(occluder_scene(builtin_sphere(0.05, (4, 0, 4), 1000), spp, res), seeds)
    v_noise, v_mean, v_err = noise_and_mean(occluder_scene(vector_sphere(0.05, (4, 0, 4), 1000), spp, res), seeds)
    a_noise, _, _ = noise_and_mean(occluder_scene(vector_sphere(0.05, (4, 0, 4), 1000, "area"), spp, res), seeds)
    assert abs(v_mean - b_mean) < 4 * np.hypot(v_err, b_err) + 1e-3 * b_mean
    assert v_noise < 1.5 * b_noise, f"noise {v_noise:.3g} against the built-in's {b_noise:.3g}"
    assert a_noise > 4 * b_noise  # the configuration is the hard one it was


LIGHTS = {
    "torus": {"type": "vectorsurface", "x": "(1+0.3*cos(v))*cos(u)", "y": "(1+0.3*cos(v))*sin(u)",
              "z": "0.3*sin(v)", "u_max": "2*pi", "v_max": "2*pi", "to_world": [0, 0, 1.2]},
    "teapot": {"type": "vectorsurface", "filename": vecsurf.teapot_path(), "to_world": [0, 0, 0.6], "scale": 0.4},
    "big sphere": {"type": "vectorsurface", "x": "sin(u)*cos(v)", "y": "sin(u)*sin(v)", "z": "cos(u)",
                   "u_max": "pi", "v_max": "2*pi", "to_world": [0, 0, 1.5]},
}


@pytest.mark.parametrize("name", list(LIGHTS))
def test_never_worse_than_area_sampling(name):
    """Large lights close to what they light (where solid angle gains least):
    the same mean as area sampling, and no more noise (measured: 0.40 to 0.54
    of area sampling's)."""
    out = {}
    for sampling in ("area", "solid_angle"):
        light = dict(LIGHTS[name])
        scale = light.pop("scale", 1.0)
        light["to_world"] = T().translate(light["to_world"]) @ T().scale(scale)
        light["emitter_sampling"] = sampling
        light["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": 20}}
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "sensor": {"type": "perspective", "fov": 70,
                       "to_world": T().look_at([0, -4, 3], [0, 0, 0.5], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 32, "height": 32},
                       "sampler": {"type": "independent", "sample_count": 16}},
            "plane": {"type": "rectangle", "to_world": T().scale(4)},
            "light": light})
        out[sampling] = noise_and_mean(scene, 4)
    (a_noise, a_mean, a_err), (s_noise, s_mean, s_err) = out["area"], out["solid_angle"]
    assert abs(a_mean - s_mean) < 4 * np.hypot(a_err, s_err) + 2e-3 * a_mean
    assert s_noise < a_noise, f"{name}: solid angle {s_noise:.3g}, area {a_noise:.3g}"


def test_emitter_sampling_parameter_is_checked():
    with pytest.raises(RuntimeError, match="emitter_sampling"):
        mi.load_dict(vector_sphere(1.0, (0, 0, 0), emit=1.0, sampling="cosine"))


def _largest_kernel_ops(sampling: str) -> int:
    """Operations of the largest kernel of a small `path` render lit by the
    vector light (Dr.Jit's kernel history)."""
    scene = occluder_scene(vector_sphere(0.05, (4, 0, 4), 1000.0, sampling), 4, 8)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        dr.eval(mi.render(scene, seed=1))
        history = dr.kernel_history((dr.KernelType.JIT,))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return max(k["operation_count"] for k in history)


def test_solid_angle_walk_is_a_loop_in_the_kernel():
    """The walk down the quadtree is a symbolic loop that holds one node's
    importance: unrolled over its 8 levels and 4 children it added 6 444
    operations to this kernel, and LLVM took seconds to compile it (docs/
    differentiable.md, "The whole case"); a loop over levels with the four
    children inline added 1 769. Now it adds 723."""
    extra = _largest_kernel_ops("solid_angle") - _largest_kernel_ops("area")
    assert 0 < extra < 1500, extra
