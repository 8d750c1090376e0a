"""Figures for docs/scene-accuracy.md: the same torus near and far from one camera,
its tree with the accuracy derived from the scene, and the far image against
the one rendered with the near placement's (finer) tree parameters.

    .venv/bin/python tools/accuracy_figures.py   (writes docs/images/scene-accuracy/)
"""

import re
import statistics
import time
from pathlib import Path

import numpy as np

import drjit as dr
import mitsuba as mi
import vecsurf

mi.set_variant("llvm_ad_rgb")
OUT = Path(__file__).resolve().parent.parent / "docs" / "images" / "scene-accuracy"
RES, SPP = 256, 64
TORUS = {
    "type": "vectorsurface",
    "x": "(R + r*cos(v)) * cos(u)", "y": "(R + r*cos(v)) * sin(u)", "z": "r*sin(v)",
    "u_min": 0.0, "u_max": "2*pi", "v_min": 0.0, "v_max": "2*pi", "R": 1.0, "r": 0.35,
    "bsdf": {"type": "roughplastic", "alpha": 0.2,
             "diffuse_reflectance": {"type": "rgb", "value": [0.7, 0.35, 0.1]}},
}


def scene(distance, **accuracy):
    T = mi.ScalarTransform4f()
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 35,
                   "to_world": T.look_at(origin=[0, -1, 0], target=[0, 10, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES},
                   "sampler": {"type": "independent", "sample_count": SPP}},
        "sun": {"type": "directional", "direction": [-1, 1, -1],
                "irradiance": {"type": "rgb", "value": 3}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}},
        "torus": dict(TORUS, to_world=T.translate([0, distance, 0]) @ T.rotate([1, 0, 0], 70),
                      **accuracy),
    }


def stat(shape, key):
    return re.search(rf"\b{key} = ([-+0-9.e]+)", str(shape)).group(1)


def load(d, loader, repeats=5):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sc = loader(d)
        times.append(time.perf_counter() - t0)
    shape = [s for s in sc.shapes() if s.class_name() == "VectorSurface"][0]
    return sc, shape, statistics.median(times)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    rows, images = [], {}
    near_values = None
    for name, dist in (("near", 4.0), ("far", 40.0)):
        sc, shape, t = load(scene(dist), vecsurf.load_dict)
        if name == "near":
            near_values = {"gamma": float(stat(shape, "gamma")),
                           "min_distance": float(stat(shape, "min_distance"))}
        rows.append((name, dist, shape, t))
        images[name] = np.array(mi.render(sc, seed=0))
    # the far torus with the near torus' tree parameters
    sc, shape, t = load(scene(40.0, accuracy_source="near values", **near_values), mi.load_dict)
    rows.append(("far, near's parameters", 40.0, shape, t))
    images["far_fine"] = np.array(mi.render(sc, seed=0))
    dr.sync_thread()

    diff = np.abs(images["far"] - images["far_fine"])
    images["difference_x10"] = 10 * diff
    for k, img in images.items():
        mi.Bitmap(img.astype(np.float32)).convert(
            mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True).write(str(OUT / f"{k}.png"))

    print("| torus | distance | gamma | min_distance | samples | surface leaves | domains "
          "| tree build (s) | scene load (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, dist, shape, t in rows:
        print(f"| {name} | {dist:g} | {stat(shape, 'gamma')} | {stat(shape, 'min_distance')} | "
              f"{stat(shape, 'samples')} | {stat(shape, 'surface_leaves')} | "
              f"{stat(shape, 'domains')} | {float(stat(shape, 'build_time')):.3f} | {t:.3f} |")
    print(f"\nfar vs far with near's parameters: max |difference| {diff.max():.3g}, "
          f"mean {diff.mean():.3g} (mean pixel {images['far'].mean():.3g}), "
          f"pixels differing: {np.mean(diff.max(axis=2) > 0):.4%}")


if __name__ == "__main__":
    main()
