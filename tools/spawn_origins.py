"""Frames with the lanes' last hits (`spawn_origins`, the default) against
the same scene with every spawned ray finding its origin itself, rendered in
turns in one process: the bench's scenes (llvm_ad_rgb, path depth 3).

    .venv/bin/python tools/spawn_origins.py [--res 256] [--spp 16] [--repeats 7]
"""

import argparse

import mitsuba as mi


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    mi.set_variant("llvm_ad_rgb")
    import vecsurf
    from vecsurf.bench import scene_with, time_alternating, tori
    from vecsurf.truth import SPHERE, TORUS

    vecsurf.register()
    fit = {"to_world": mi.ScalarTransform4f().translate([0, 0, -0.6]) @ mi.ScalarTransform4f().scale(0.4)}
    teapot = {"type": "vectorsurface", "filename": vecsurf.teapot_path(), **fit}
    print("| scene | spawn_origins (s) | off (s) | ratio (median of turns) |\n|---|---|---|---|")
    for name, make in (("sphere", lambda on: scene_with(dict(SPHERE, spawn_origins=on), args.res, args.spp)),
                       ("torus", lambda on: scene_with(dict(TORUS, spawn_origins=on), args.res, args.spp)),
                       ("teapot", lambda on: scene_with(dict(teapot, spawn_origins=on), args.res, args.spp)),
                       ("16 tori", lambda on: scene_with(None, args.res, args.spp, origin=(0, -12, 8), floor=10.0,
                                                         shapes=tori(16, dict(TORUS, spawn_origins=on))))):
        a, b, r = time_alternating(make(True), make(False), args.repeats)
        print(f"| {name} | {a:.3f} | {b:.3f} | {r:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
