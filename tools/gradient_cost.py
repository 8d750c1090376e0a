#!/usr/bin/env python3
"""The cost of a gradient against a primal render, for docs/differentiable.md:
the bundled torus scene at 128 x 96, 16 spp, with direct_projective, d(mean)/dR in
reverse mode. Arguments: the configurations to time (see `configs`)."""

import sys, time, numpy as np, drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
import vecsurf
mi.set_log_level(mi.LogLevel.Error)
from vecsurf.accuracy import load_file
scene = load_file("scenes/torus.xml", resx=128, resy=96)
params = mi.traverse(scene)
configs = {"sppi 0": {"sppi": 0}, "sppi 16, guiding none": {"guiding": "none"}, "sppi 16, octree (default)": {}}
for name in sys.argv[1:]:
    integ = mi.load_dict(dict({"type": "direct_projective"}, **configs[name]))
    def primal():
        np.array(mi.render(scene, params, integrator=integ, spp=16, seed=0))
    def grad():
        dr.enable_grad(params["torus.R"]); params.update()
        img = mi.render(scene, params, integrator=integ, spp=16, seed=0)
        dr.backward(dr.mean(img)); g = float(dr.grad(params["torus.R"])[0])
        dr.disable_grad(params["torus.R"]); params.update(); return g
    primal(); grad()
    tp, tg = [], []
    for _ in range(3):
        t=time.time(); primal(); tp.append(time.time()-t)
        t=time.time(); g=grad(); tg.append(time.time()-t)
    print("%-28s primal %.2f s, primal+gradient %.2f s (%.1fx), dmean/dR %.4f" % (name, min(tp), min(tg), min(tg)/min(tp), g))
