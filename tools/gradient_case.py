"""Issue 20's whole case, timed stage by stage: the "translate occluder, area
light" configuration of Mitsuba's AD-integrator suite at 32 x 32 pixels with the
integrators' defaults (octree guiding), built-in spheres against vector spheres
(occluder and light alike, as the issue measured it):

    python tools/gradient_case.py [--res 32] [--integrator direct_projective]
        [--shapes builtin,vector] [--light same|builtin] [--fd-spp 1200]
        [--fwd-spp 1676] [--bwd-spp 128]

Stages, each by wall clock, compilations included (as the suite pays them):
three `path` renders for central differences (x = 0, +h, -h), one forward
gradient render (`mi.render` then `dr.forward`), one backward
(`render_backward`). Dr.Jit keeps compiled kernels on disk (~/.drjit), so a
second run of the same command times the kernels without their compilation:
`--kernels` prints, per stage, the LLVM compile time and the execution time of
its kernels (`dr.kernel_history()`) and the largest kernel by execution.
"""

import argparse
import time

import drjit as dr
import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")
import vecsurf  # noqa: E402,F401

import shadow_gradient as sg  # noqa: E402


def kernels():
    """(LLVM compile s, execution s, the largest kernel's execution s and ops)
    of the kernels since the last call."""
    h = dr.kernel_history((dr.KernelType.JIT,))
    big = max(h, key=lambda k: k["execution_time"]) if h else {"execution_time": 0, "operation_count": 0}
    return (sum(k["backend_time"] for k in h) / 1e3, sum(k["execution_time"] for k in h) / 1e3,
            big["execution_time"] / 1e3, big["operation_count"])


def case(occ, lit, res, name, fd_spp, fwd_spp, bwd_spp, h, seed):
    kept = sg.LIGHT
    sg.LIGHT = lit
    try:
        out = {}
        dr.kernel_history_clear()
        t0 = time.time()
        sc = sg.scene(occ, res)
        set_x = sg.mover(occ, sc)
        path = mi.load_dict({"type": "path", "max_depth": 2})
        imgs = []
        for x in (0.0, h, -h):
            set_x(mi.Float(x))
            imgs.append(np.array(path.render(sc, seed=seed, spp=fd_spp), dtype=np.float64))
        set_x(mi.Float(0.0))
        fd = (imgs[1] - imgs[2]) / (2 * h)
        del sc, set_x
        out["fd"] = (time.time() - t0, fd.mean(), kernels())
        t0 = time.time()
        g = sg.forward(occ, res, fwd_spp, name, "octree", seed, 0)
        out["fwd"] = (time.time() - t0, g.mean(), kernels())
        t0 = time.time()
        b = sg.backward(occ, res, bwd_spp, name, "octree", seed, 0)
        out["bwd"] = (time.time() - t0, b, kernels())
        return out
    finally:
        sg.LIGHT = kept


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--integrator", default="direct_projective")
    ap.add_argument("--shapes", default="builtin,vector")
    ap.add_argument("--light", default="same", help="same (the occluder's kind) or builtin")
    ap.add_argument("--fd-spp", type=int, default=1200)
    ap.add_argument("--fwd-spp", type=int, default=1676)
    ap.add_argument("--bwd-spp", type=int, default=128)
    ap.add_argument("--h", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kernels", action="store_true", help="compile and execution time per stage")
    a = ap.parse_args()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    rows = {}
    for kind in a.shapes.split(","):
        lit = kind if a.light == "same" else a.light
        r = case(kind, lit, a.res, a.integrator, a.fd_spp, a.fwd_spp, a.bwd_spp, a.h, a.seed)
        rows[kind] = r
        tot = sum(v[0] for v in r.values())
        print(f"{kind:8s} light {lit:8s} {a.integrator}: "
              + "  ".join(f"{k} {v[0]:.1f} s ({v[1]:.5f})" for k, v in r.items())
              + f"  total {tot:.1f} s", flush=True)
        if a.kernels:
            for k, v in r.items():
                c, e, b, ops = v[2]
                print(f"    {k}: compile {c:.1f} s, kernels {e:.1f} s, the largest {b:.1f} s ({ops} ops)")
    if len(rows) == 2:
        b, v = rows.get("builtin"), rows.get("vector")
        if b and v:
            print("ratio   " + "  ".join(f"{k} {v[k][0] / b[k][0]:.2f}x" for k in b)
                  + f"  total {sum(x[0] for x in v.values()) / sum(x[0] for x in b.values()):.2f}x")


if __name__ == "__main__":
    main()
