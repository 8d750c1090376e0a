"""Issue 20's "translate occluder, area light" (Mitsuba's AD-integrator suite):
d(mean image)/dx of a sphere occluder moving along x, built-in `sphere` against a
vector sphere, by the projective integrators (backward and forward) and by
central differences of `path` renders.

    python tools/shadow_gradient.py [--res 32] [--spp 128] [--guiding octree]
        [--integrator direct_projective] [--shapes builtin,vector] [--fd-spp 2048]

The scene is the suite's (a unit `rectangle` at z = 0, the occluder of radius 0.25
at (2, 0, 2), a light of radius 0.05 at (4, 0, 4) with radiance 1000, the camera
at (0, 0, 4) looking at the origin, box filter); the light is a built-in sphere
(the suite's is a mesh of one) for both occluders, or a vector sphere where LIGHT
says so (tools/gradient_case.py).
"""

import argparse
import gc
import time

import drjit as dr
import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")
import vecsurf  # noqa: E402,F401

T = mi.ScalarTransform4f
CENTRE = (2.0, 0.0, 2.0)
RADIUS = 0.25


def occluder(kind):
    if kind == "builtin":
        return {"type": "sphere", "to_world": T().translate(list(CENTRE)) @ T().scale(RADIUS)}
    r = RADIUS
    return {"type": "vectorsurface", "x": f"{r}*sin(u)*cos(v)", "y": f"{r}*sin(u)*sin(v)",
            "z": f"{r}*cos(u)", "u_max": "pi", "v_max": "2*pi",
            "to_world": T().translate(list(CENTRE))}


LIGHT = "builtin"  # the light's kind (tools/gradient_case.py sets it)


def light(kind):
    """The suite's light: a sphere of radius 0.05 at (4, 0, 4), radiance 1000."""
    c, r = [4.0, 0.0, 4.0], 0.05
    em = {"type": "area", "radiance": {"type": "rgb", "value": 1000.0}}
    if kind == "builtin":
        return {"type": "sphere", "center": c, "radius": r, "emitter": em}
    return {"type": "vectorsurface", "x": f"{r}*sin(u)*cos(v)", "y": f"{r}*sin(u)*sin(v)",
            "z": f"{r}*cos(u)", "u_max": "pi", "v_max": "2*pi",
            "to_world": T().translate(c), "emitter": em}


def scene(kind, res):
    return mi.load_dict({
        "type": "scene",
        "plane": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
        "occluder": occluder(kind),
        "light": light(LIGHT),
        "sensor": {"type": "perspective",
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "rfilter": {"type": "box"}, "width": res,
                            "height": res, "sample_border": True, "pixel_format": "rgb"}},
    }, optimize=False)


def mover(kind, sc):
    """A function setting the occluder's x offset, as the suite's update() does."""
    params = mi.traverse(sc)
    key = "occluder.to_world"
    base = mi.Transform4f(params[key])

    def set_x(x):
        params[key] = mi.Transform4f().translate(mi.Vector3f(x, 0, 0)) @ base
        params.update()
    set_x.params = params
    return set_x


ONLY_INDIRECT = False
LEAF_SAMPLES = 0
X_SLICES = 0


def integrator(name, guiding, seed_spp, only_indirect=False):
    d = {"type": name, "max_depth": 2, "guiding": guiding}
    if only_indirect:  # the occluder is out of view: only indirect visibility moves
        d.update(sppc=0, sppp=0)
    it = mi.load_dict(d)
    if seed_spp:
        it.proj_seed_spp = seed_spp
    if LEAF_SAMPLES:  # the octree's uniform samples per leaf (256)
        it.octree_extra_leaf_sample = LEAF_SAMPLES
    if X_SLICES:  # the octree's first cut along the direction (100 slices)
        it.octree_highres_x_slices = X_SLICES
    return it


def attached(kind, res, name, guiding, seed_spp):
    """The scene with the occluder's offset attached, the integrator, the offset
    and the scene's parameters (returned, not kept: a scene kept alive is
    traced into every later kernel of the process)."""
    sc = scene(kind, res)
    set_x = mover(kind, sc)
    it = integrator(name, guiding, seed_spp, ONLY_INDIRECT)
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    set_x(theta)
    return sc, it, theta, set_x.params


def backward(kind, res, spp, name, guiding, seed, seed_spp):
    sc, it, theta, _ = attached(kind, res, name, guiding, seed_spp)
    grad_in = 0.001
    adj = dr.full(mi.TensorXf, grad_in, (res, res, 3))
    it.render_backward(sc, grad_in=adj, seed=seed, spp=spp, params=theta)
    return float(dr.grad(theta)[0]) / (res * res * 3) / grad_in


def forward(kind, res, spp, name, guiding, seed, seed_spp):
    # An earlier call's scene lives on in reference cycles until collected,
    # and its attached variables are edges that mi.render's forward pass
    # meets outside its dr.isolate_grad() scope (a RuntimeError)
    gc.collect()
    sc, it, theta, params = attached(kind, res, name, guiding, seed_spp)
    # through mi.render's custom op (render_forward after dr.forward(theta,
    # ClearEdges), as the suite calls it, fails here on an edge outside its
    # dr.isolate_grad() scope, the built-in sphere alike)
    img = mi.render(sc, params=params, integrator=it, seed=seed, spp=spp)
    dr.forward(theta)
    return np.array(dr.grad(img), dtype=np.float64)


def central(kind, res, spp, h, seed):
    sc = scene(kind, res)
    set_x = mover(kind, sc)
    path = mi.load_dict({"type": "path", "max_depth": 2})
    sides = []
    for x in (h, -h):
        set_x(mi.Float(x))
        sides.append(np.array(path.render(sc, seed=seed, spp=spp), dtype=np.float64))
    set_x(mi.Float(0.0))
    return (sides[0] - sides[1]) / (2 * h)


def main():
    global ONLY_INDIRECT, LEAF_SAMPLES, X_SLICES
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--spp", type=int, default=128)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--guiding", default="octree")
    ap.add_argument("--integrator", default="direct_projective")
    ap.add_argument("--shapes", default="builtin,vector")
    ap.add_argument("--seed-spp", type=int, default=0, help="proj_seed_spp (0: the integrator's)")
    ap.add_argument("--fd-spp", type=int, default=0, help="0: no central differences")
    ap.add_argument("--h", type=float, default=0.01)
    ap.add_argument("--forward", action="store_true")
    ap.add_argument("--only-indirect", action="store_true", help="sppc = sppp = 0")
    ap.add_argument("--leaf-samples", type=int, default=0, help="octree_extra_leaf_sample (0: 256)")
    ap.add_argument("--x-slices", type=int, default=0, help="octree_highres_x_slices (0: 100)")
    ap.add_argument("--threads", type=int, default=0,
                    help="Dr.Jit's threads (0: all cores; 1 leaves a shared machine's other core free)")
    a = ap.parse_args()
    if a.threads:
        # here, not at import: the test suite imports this module, and one thread
        # for the whole suite leaves Mitsuba's EXR writer waiting forever
        dr.set_thread_count(a.threads)
    ONLY_INDIRECT, LEAF_SAMPLES, X_SLICES = a.only_indirect, a.leaf_samples, a.x_slices
    for kind in a.shapes.split(","):
        modes = [("bwd", backward)] + ([("fwd", lambda *x: forward(*x).mean())] if a.forward else [])
        for mode, run in modes:
            t0 = time.time()
            g = [run(kind, a.res, a.spp, a.integrator, a.guiding, s, a.seed_spp)
                 for s in range(a.seeds)]
            err = np.std(g, ddof=1) / np.sqrt(len(g)) if len(g) > 1 else float("nan")
            print(f"{kind:8s} {a.integrator} guiding={a.guiding} {mode} d(mean)/dx = "
                  f"{np.mean(g):.5f} +- {err:.5f}  "
                  f"({' '.join(f'{x:.5f}' for x in g)}; {time.time() - t0:.0f} s)", flush=True)
        if a.fd_spp:
            t0 = time.time()
            fd = [central(kind, a.res, a.fd_spp, a.h, 100 + s).mean() for s in range(2)]
            print(f"{kind:8s} central differences (h {a.h}, {a.fd_spp} spp) = "
                  f"{np.mean(fd):.5f} ({fd[0]:.5f} {fd[1]:.5f}; {time.time() - t0:.0f} s)",
                  flush=True)


if __name__ == "__main__":
    main()
