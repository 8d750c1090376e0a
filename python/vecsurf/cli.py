"""Command-line tools: ``python -m vecsurf {plugin-dir,render,bench}``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import vecsurf


def _set_variant(name: str) -> None:
    import mitsuba as mi

    if name.startswith("cuda_"):
        raise SystemExit(
            f"vecsurf: variant '{name}' cannot trace vector surfaces: Mitsuba 3.9.1 has no "
            "OptiX program for a shape built outside Mitsuba. Use one of: "
            + ", ".join(vecsurf.CPU_VARIANTS))
    if name not in mi.variants():
        raise SystemExit(f"vecsurf: unknown variant '{name}'; this Mitsuba has: "
                         + ", ".join(mi.variants()))
    mi.set_variant(name)


def _parse_defines(pairs: list[str]) -> dict[str, str]:
    out = {}
    for item in pairs:
        if "=" not in item:
            raise SystemExit(f"vecsurf: -D expects KEY=VALUE, got '{item}'")
        k, v = item.split("=", 1)
        out[k] = v
    return out


def write_images(image, output: Path) -> tuple[Path, Path]:
    """Write an EXR (linear) and a PNG (sRGB, 8 bit) beside it."""
    import mitsuba as mi

    output = Path(output)
    exr = output.with_suffix(".exr")
    png = output.with_suffix(".png")
    exr.parent.mkdir(parents=True, exist_ok=True)
    bmp = mi.Bitmap(image)
    bmp.write(str(exr))
    bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True).write(str(png))
    return exr, png


def vector_shapes(scene):
    return [s for s in scene.shapes() if s.class_name() == "VectorSurface"]


def cmd_plugin_dir(args) -> int:
    print(vecsurf.plugin_dir())
    return 0


def cmd_render(args) -> int:
    import mitsuba as mi
    import numpy as np

    _set_variant(args.variant)
    scene_path = args.scene or vecsurf.default_scene()
    params = _parse_defines(args.define)
    if args.spp is not None:
        params["spp"] = str(args.spp)
    if args.res is not None:
        params["resx"], params["resy"] = str(args.res[0]), str(args.res[1])
    t0 = time.perf_counter()
    try:
        scene = mi.load_file(str(scene_path), **params)
    except Exception as e:  # Mitsuba reports parse and plugin errors as RuntimeError
        print(f"vecsurf: could not load {scene_path}:\n{e}", file=sys.stderr)
        return 2
    t_load = time.perf_counter() - t0
    for shape in vector_shapes(scene):
        print(shape if args.verbose else _summary(shape))
    t0 = time.perf_counter()
    image = mi.render(scene, seed=args.seed)
    arr = np.array(image)
    t_render = time.perf_counter() - t0
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    exr, png = write_images(image, Path(args.output))
    print(f"load {t_load:.2f} s, render {t_render:.2f} s -> {exr}, {png}")
    if bad:
        print(f"vecsurf: warning: {bad} non-finite pixel values", file=sys.stderr)
        return 1
    return 0


def _summary(shape) -> str:
    s = str(shape)
    keep = ("samples", "depth", "surface_leaves", "neighbor_leaves", "max_depth_leaves",
            "build_time", "tree_memory")
    lines = [ln.strip().rstrip(",") for ln in s.splitlines()
             if ln.strip().split(" ")[0] in keep]
    return "vectorsurface: " + "; ".join(lines)


def cmd_bench(args) -> int:
    from vecsurf import bench

    _set_variant(args.variant)
    return bench.run(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vecsurf",
                                description="Vector-defined analytic surfaces for Mitsuba 3.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("plugin-dir", help="print the folder to pass to `mitsuba -a`")
    s.set_defaults(func=cmd_plugin_dir)

    s = sub.add_parser("render", help="render a scene (default: the bundled torus) to EXR and PNG")
    s.add_argument("scene", nargs="?", help="scene XML (default: the bundled torus scene)")
    s.add_argument("-o", "--output", default="torus.exr",
                   help="output file; the PNG is written beside it (default: torus.exr)")
    s.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    s.add_argument("--spp", type=int, help="samples per pixel (sets the scene's $spp)")
    s.add_argument("--res", type=int, nargs=2, metavar=("W", "H"),
                   help="image size (sets the scene's $resx, $resy)")
    s.add_argument("--seed", type=int, default=0, help="sampler seed (default: 0)")
    s.add_argument("-D", "--define", action="append", default=[], metavar="KEY=VALUE",
                   help="set a scene <default> parameter; may repeat")
    s.add_argument("-v", "--verbose", action="store_true", help="print the full tree statistics")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("bench", help="render-time ratios against the built-in sphere and a mesh")
    s.add_argument("--variant", default="llvm_ad_rgb")
    s.add_argument("--res", type=int, default=256, help="image side in pixels (default: 256)")
    s.add_argument("--spp", type=int, default=16, help="samples per pixel (default: 16)")
    s.add_argument("--repeats", type=int, default=5, help="timed repetitions (default: 5)")
    s.add_argument("--output", help="also write the results as Markdown to this file")
    s.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
