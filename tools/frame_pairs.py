"""The bench's frame ratios measured in turns: a vector shape's scene and its
reference's (the 1M-triangle torus mesh, the teapot's 130k-triangle vectormesh,
the built-in sphere) rendered one after the other in one process, so that both see
the same hour of the machine; the ratio of the medians.

    python tools/frame_pairs.py [torus,teapot,sphere] [--turns 25] [--res 256] [--spp 16]

Each scene renders once to compile its kernel, then `--turns` times in turns with
the other (a new seed each turn). `python -m vecsurf bench` times each scene's
frames in a block of its own; this is the firmer figure where the reference's frame
wanders (the 1M mesh's does by 5 to 15% here).
"""

import argparse
import statistics
import time

import drjit as dr
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")
import vecsurf  # noqa: E402
from vecsurf.bench import SPHERE, TEAPOT_DIAGONAL, TORUS, scene_with, torus_mesh  # noqa: E402

FIT = {"to_world": mi.ScalarTransform4f().translate([0, 0, -0.6]) @ mi.ScalarTransform4f().scale(0.4)}


def pairs():
    return {
        "torus": (TORUS, torus_mesh(1024, 512)),
        "teapot": ({"type": "vectorsurface", "filename": vecsurf.teapot_path(), **FIT},
                   {"type": "vectormesh", "filename": vecsurf.teapot_path(), **FIT,
                    "chord_error": 1e-4 * TEAPOT_DIAGONAL * 0.4}),
        "sphere": (SPHERE, {"type": "sphere"}),
    }


def frame(scene, seed):
    t0 = time.perf_counter()
    dr.eval(mi.render(scene, seed=seed))
    dr.sync_thread()
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("which", nargs="?", default="torus", help="comma-separated: torus, teapot, sphere")
    ap.add_argument("--turns", type=int, default=25)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    a = ap.parse_args()
    table = pairs()
    for name in a.which.split(","):
        if name not in table:
            ap.error(f"which: '{name}' is none of {', '.join(table)}")
        vector, reference = (scene_with(s, a.res, a.spp) for s in table[name])
        frame(vector, 0)
        frame(reference, 0)
        tv, tr = [], []
        for k in range(a.turns):
            tv.append(frame(vector, k + 1))
            tr.append(frame(reference, k + 1))
        mv, mr = statistics.median(tv), statistics.median(tr)
        print(f"{name}: vector {mv:.3f} s (range {min(tv):.3f}-{max(tv):.3f}), reference {mr:.3f} s "
              f"(range {min(tr):.3f}-{max(tr):.3f}), ratio of the medians {mv / mr:.3f}", flush=True)


if __name__ == "__main__":
    main()
