"""The projective integrators' silhouette rays on issue 20's occluder (a sphere of
radius 0.25 at (2, 0, 2); tools/shadow_gradient.py builds the scene): the rays the
octree guiding traces from the occluder's outline, timed per ray, built-in `sphere`
against the vector sphere; and the 16 px backward pass they dominate.

    python tools/silhouette_rays.py [--rays 20] [--repeats 5] [--backward]

Each kernel is `ss.spawn_ray()` of `scene.sample_silhouette(sample, AllTypes |
DirectionSphere)` on 2^rays PCG32 samples (the guiding's flags), traced as
`ray_intersect_preliminary` and as `ray_test`; medians of the repeats after a first
run that compiles it. The vector sphere's rays are also split by their origin's angle
from the pole (the rows beside the poles are where the supporting-plane proof does
not reach). `--backward`: the kernels' execution time (`dr.kernel_history()`) of
`shadow_gradient.backward(kind, 16, 128, "direct_projective", "octree", seed, 0)`,
the fastest of two seeds after a call that compiled them.
"""

import argparse
import sys
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")
import vecsurf  # noqa: E402,F401

sys.path.insert(0, str(Path(__file__).resolve().parent))
import shadow_gradient as sg  # noqa: E402

FLAGS = mi.DiscontinuityFlags.AllTypes.value | mi.DiscontinuityFlags.DirectionSphere


def silhouette_rays(sc, n):
    rng = mi.PCG32(n)
    ss = sc.sample_silhouette(mi.Point3f(rng.next_float32(), rng.next_float32(), rng.next_float32()), FLAGS)
    ray, valid = ss.spawn_ray(), ss.is_valid()
    dr.eval(ray, valid)
    return ray, valid


def per_ray(f, n, repeats):
    x = f()
    dr.eval(x)
    dr.sync_thread()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x = f()
        dr.eval(x)
        dr.sync_thread()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) / n * 1e9


def rays(kind, n, repeats):
    sc = sg.attached(kind, 16, "direct_projective", "octree", 0)[0]
    ray, valid = silhouette_rays(sc, n)
    near = per_ray(lambda: sc.ray_intersect_preliminary(ray, active=valid).t, n, repeats)
    test = per_ray(lambda: sc.ray_test(ray, active=valid), n, repeats)
    print(f"{kind:8s} {dr.count(valid)[0]} silhouette rays: nearest {near:.0f} ns, any hit {test:.0f} ns per ray")
    if kind != "vector":
        return
    o, d, v = np.array(ray.o), np.array(ray.d), np.array(valid)
    c = o - np.array(sg.CENTRE)[:, None]
    polar = np.arccos(np.clip(c[2] / np.linalg.norm(c, axis=0), -1, 1))
    for lo, hi in ((0, 0.49), (0.49, np.pi - 0.49), (np.pi - 0.49, np.pi)):
        m = v & (polar >= lo) & (polar < hi)
        k = int(m.sum())
        part = mi.Ray3f(mi.Point3f(*[mi.Float(o[a][m]) for a in range(3)]),
                        mi.Vector3f(*[mi.Float(d[a][m]) for a in range(3)]))
        t = per_ray(lambda: sc.ray_intersect_preliminary(part).t, k, repeats)
        print(f"  from polar angle [{lo:.2f}, {hi:.2f}): {k} rays ({100 * k / v.sum():.1f}%), nearest {t:.0f} ns")


def backward(kind):
    sg.backward(kind, 16, 128, "direct_projective", "octree", 0, 0)
    best, g = float("inf"), 0.0
    for seed in (1, 2):
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        g = sg.backward(kind, 16, 128, "direct_projective", "octree", seed, 0)
        ex = sum(k.get("execution_time", 0) for k in dr.kernel_history()) / 1000.0
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        best = min(best, ex)
    print(f"{kind:8s} backward pass, 16 px, 128 spp: kernels {best:.2f} s (fastest of 2 seeds), d(mean)/dx {g:.5f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=20, help="2^rays silhouette samples (default 20)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backward", action="store_true", help="also time the 16 px backward pass")
    a = ap.parse_args()
    for kind in ("builtin", "vector"):
        rays(kind, 1 << a.rays, a.repeats)
    if a.backward:
        for kind in ("builtin", "vector"):
            backward(kind)


if __name__ == "__main__":
    main()
