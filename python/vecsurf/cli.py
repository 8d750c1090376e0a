"""Command-line tools: ``python -m vecsurf {plugin-dir,render,import,tessellate,bench,study,fit}``."""

from __future__ import annotations

import argparse
import math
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
    _log_to_stdout()
    t0 = time.perf_counter()
    try:
        # gamma and min_distance a vectorsurface lacks come from the scene's sensors
        scene = vecsurf.load_file(str(scene_path), **params)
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
    exr, png = write_images(image, Path(args.output or Path(scene_path).stem + ".exr"))
    print(f"load {t_load:.2f} s, render {t_render:.2f} s -> {exr}, {png}")
    if bad:
        print(f"vecsurf: warning: {bad} non-finite pixel values", file=sys.stderr)
        return 1
    return 0


def _log_to_stdout() -> None:
    """Show the package's log lines (the accuracy derived for each surface)."""
    import logging

    logger = logging.getLogger("vecsurf")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def _summary(shape) -> str:
    s = str(shape)
    keep = ("gamma", "min_distance", "samples", "depth", "surface_leaves", "neighbor_leaves", "max_depth_leaves",
            "build_time", "tree_memory")
    lines = [ln.strip().rstrip(",") for ln in s.splitlines()
             if ln.strip().split(" ")[0] in keep]
    return "vectorsurface: " + "; ".join(lines)


def as_meshes(xml_text: str, chord_error=None, res=None) -> str:
    """The same scene or shape with every vectorsurface swapped for a vectormesh."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml_text)
    for el in root.iter("shape"):
        if el.get("type") != "vectorsurface":
            continue
        el.set("type", "vectormesh")
        if res is not None:
            ET.SubElement(el, "integer", name="u_res", value=str(res[0]))
            ET.SubElement(el, "integer", name="v_res", value=str(res[1]))
        elif chord_error is not None:
            ET.SubElement(el, "float", name="chord_error", value=repr(float(chord_error)))
    return ET.tostring(root, encoding="unicode")


def cmd_tessellate(args) -> int:
    import mitsuba as mi

    _set_variant(args.variant)
    path = Path(args.input)
    if not path.exists():
        print(f"vecsurf: no such file: {path}", file=sys.stderr)
        return 2
    mi.file_resolver().prepend(str(path.resolve().parent))
    try:
        obj = mi.load_string(as_meshes(path.read_text(), args.chord_error, args.res))
    except Exception as e:
        print(f"vecsurf: could not load {path}:\n{e}", file=sys.stderr)
        return 2
    shapes = obj.shapes() if isinstance(obj, mi.Scene) else [obj]
    meshes = [s for s in shapes if s.class_name() == "VectorMesh"]
    if not meshes:
        print(f"vecsurf: {path} holds no vectorsurface or vectormesh shape", file=sys.stderr)
        return 2
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    for k, mesh in enumerate(meshes):
        target = out if len(meshes) == 1 else out.with_name(f"{out.stem}_{k}{out.suffix}")
        mesh.write_ply(str(target))
        print(f"{target}: {mesh.face_count()} triangles, {mesh.vertex_count()} vertices")
    return 0


def cmd_import(args) -> int:
    from vecsurf import cad

    source = Path(args.step)
    target = Path(args.output) if args.output else source.with_suffix(".vsp")
    t0 = time.perf_counter()
    try:
        part = cad.read_step(source)
        cad.write_part(part, target)
    except cad.CadError as e:
        print(e, file=sys.stderr)
        return 1
    counts = ", ".join(f"{n} {t}" for t, n in part.counts().items())
    surfaces = sum(len(f.surfaces) for f in part.faces)
    print(f"{source}: {len(part.faces)} faces ({counts}), {surfaces} surfaces, "
          f"{len(part.colors)} colours")
    print(f"wrote {target} ({time.perf_counter() - t0:.2f} s)")
    return 0


def cmd_bench(args) -> int:
    from vecsurf import bench

    _set_variant(args.variant)
    return bench.run(args)


def cmd_holes(args) -> int:
    from vecsurf import holes

    _set_variant(args.variant)
    return holes.run(args)


def cmd_fuzz(args) -> int:
    from vecsurf import fuzz

    return fuzz.run(args)


def cmd_study(args) -> int:
    from vecsurf import study

    _set_variant(args.variant)
    return study.run(args)


def cmd_fit(args) -> int:
    from vecsurf import fit

    if "_ad_" not in args.variant:
        raise SystemExit(f"vecsurf fit: --variant {args.variant} has no automatic "
                         "differentiation; use an *_ad_* variant (e.g. llvm_ad_rgb)")
    _set_variant(args.variant)
    return fit.run(args)


def _number(kind: str, low: float, high: float = math.inf, closed_low: bool = False):
    """An argparse type: a number in (low, high) (or [low, high)); `2^-k` allowed."""
    def parse(text: str) -> float:
        try:
            value = 2.0 ** float(text[2:]) if text.startswith("2^") else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a number ({kind})")
        if not (value >= low if closed_low else value > low) or not value < high:
            lo = "[" if closed_low else "("
            raise argparse.ArgumentTypeError(f"{text} is outside {lo}{low:g}, {high:g}) ({kind})")
        return value
    return parse


def _count(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a whole number")
        if value < low:
            raise argparse.ArgumentTypeError(f"{text} is less than {low}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vecsurf",
                                description="Vector-defined analytic surfaces for Mitsuba 3.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("plugin-dir", help="print the folder to pass to `mitsuba -a`")
    s.set_defaults(func=cmd_plugin_dir)

    s = sub.add_parser("render", help="render a scene (default: the bundled torus) to EXR and PNG",
                       description="Render a scene to EXR and PNG. A vectorsurface without "
                       "gamma or min_distance gets them from the scene's sensors: L_min the "
                       "closest sensor's distance to its bounding box, gamma the angle of one "
                       "pixel (see docs/scene-accuracy.md).")
    s.add_argument("scene", nargs="?", help="scene XML or STEP file (default: the bundled torus scene)")
    s.add_argument("-o", "--output",
                   help="output file; the PNG is written beside it (default: the scene's name "
                        "with .exr, in the current folder: torus.exr for the bundled scene)")
    s.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    s.add_argument("--spp", type=int, help="samples per pixel (sets the scene's $spp)")
    s.add_argument("--res", type=int, nargs=2, metavar=("W", "H"),
                   help="image size (sets the scene's $resx, $resy)")
    s.add_argument("--seed", type=int, default=0, help="sampler seed (default: 0)")
    s.add_argument("-D", "--define", action="append", default=[], metavar="KEY=VALUE",
                   help="set a scene <default> parameter; may repeat")
    s.add_argument("-v", "--verbose", action="store_true", help="print the full tree statistics")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("import", help="convert a STEP file to a part file (.vsp) for vectorsurface",
                       description="Read a STEP file (AP203, AP214, AP242) with Open CASCADE and "
                       "write its faces as exact trimmed surfaces, the part file of docs/cad.md. "
                       "Needs the CAD extra: pip install .[cad].")
    s.add_argument("step", help="the STEP file (.step, .stp)")
    s.add_argument("-o", "--output", help="the part file (default: beside the input, with .vsp)")
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("tessellate", help="write the surfaces of a scene or shape XML as PLY meshes")
    s.add_argument("input", help="scene or shape XML holding vectorsurface (or vectormesh) shapes")
    s.add_argument("-o", "--output", default="surface.ply",
                   help="PLY file; with several surfaces, _0, _1, ... are appended")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--chord-error", type=float,
                   help="target distance mesh to surface, world units (default: 0.001 x diagonal)")
    g.add_argument("--res", type=int, nargs=2, metavar=("U", "V"), help="grid cells along u and v")
    s.add_argument("--variant", default="scalar_rgb", help="Mitsuba variant (default: scalar_rgb)")
    s.set_defaults(func=cmd_tessellate)

    s = sub.add_parser("bench", help="render-time ratios against the built-in sphere and a mesh")
    s.add_argument("--variant", default="llvm_ad_rgb")
    s.add_argument("--res", type=int, default=256, help="image side in pixels (default: 256)")
    s.add_argument("--spp", type=int, default=16, help="samples per pixel (default: 16)")
    s.add_argument("--repeats", type=int, default=5, help="timed repetitions (default: 5)")
    s.add_argument("--output", help="also write the results as Markdown to this file")
    s.add_argument("--on-demand", action="store_true",
                   help="instead: diffuse and textured, normal-mapped scenes rendered with the "
                   "interaction computed on demand against compute_all (every field always)")
    s.add_argument("--stages", action="store_true",
                   help="instead: where a frame's time goes (walk, iteration, Embree, the JIT kernel, "
                   "the rest), vector sphere and torus against the built-in sphere and a mesh; "
                   "needs Linux perf")
    s.add_argument("--cad", action="store_true",
                   help="instead: only the CAD row (the last of the full bench): a 55-face part "
                   "with B-spline faces against Open CASCADE's meshes at chord errors 1e-3 and "
                   "1e-4 of its diagonal; render time, memory, import and load; needs the cad extra")
    s.add_argument("--floor", action="store_true",
                   help="instead: only the floor rows: the shape's callback on the bench's rays "
                   "against the walk alone plus a closed-form Newton from the same seeds "
                   "(builds tools/replay.cpp; needs a checkout, cmake and ninja)")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser(
        "holes", help="hunt for holes: random rays against fine meshes of a catalog of hard "
        "surfaces and of random smooth ones",
        description="For every catalog surface (pinch points, crossing sheets, cusps, apices, "
        "poles, minimal and one-sided surfaces), random rays against a fine mesh made by numpy "
        "and polished by Newton in float64. A hole: a firm truth hit (|cos| >= 0.05) that the "
        "shape misses or hits farther by more than 1e-4 of the diagonal. With the cad extra, "
        "also CAD parts imported from STEP, against Open CASCADE's mesh of them. Exit status 1 "
        "if any.")
    s.add_argument("--rays", type=_count(1), default=30_000, help="rays per catalog surface (default: 30000)")
    s.add_argument("--mesh-res", type=_count(16), default=1000, help="mesh cells per side (default: 1000)")
    s.add_argument("--only", nargs="*", help="catalog names (default: all; none with --random alone)")
    s.add_argument("--parts", action="store_true",
                   help="only the CAD parts (filleted_box, plate_with_holes, bottle, revolved_profile, "
                   "lofted_solid; with --only, its names too): each written to STEP, imported and "
                   "hunted against Open CASCADE's mesh at 1e-5 of its diagonal; needs the cad extra "
                   "(the default run holds them when it is installed)")
    s.add_argument("--random", type=_count(0), default=0,
                   help="also this many random smooth surfaces, 2 000 rays each against 700 x 700 meshes")
    s.add_argument("--spawned", action="store_true",
                   help="rays spawned from the shape's own hits (as Mitsuba spawns bounces and shadow "
                   "rays), in random directions to either side, against the mesh's first crossing beyond "
                   "1e-3 of the diagonal; a hit nearer than 1e-6 of it where the ray left counts as acne (the CAD parts "
                   "are hunted from afar still)")
    s.add_argument("--seed", type=_count(0), default=0)
    s.add_argument("--markdown", help="also write the catalog's table (Markdown) to this file")
    s.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    s.set_defaults(func=cmd_holes)

    s = sub.add_parser(
        "fuzz", help="load random expressions and ranges: no crash, no hang, clear refusals",
        description="Random surfaces of the surface language (every function, random ranges, "
        "some reversed), each loaded in a worker process: every load must end within 10 s "
        "with a tree or with an error that names the cause. Exit status 1 otherwise.")
    s.add_argument("--count", type=_count(1), default=10_000, help="expressions (default: 10000)")
    s.add_argument("--seed", type=_count(0), default=0)
    s.add_argument("--gamma", type=float, help="gamma of every shape (default: the shape's default)")
    s.set_defaults(func=cmd_fuzz)

    s = sub.add_parser(
        "study", help="what accuracy costs in time: tree settings against meshes, as CSV, "
        "Markdown and plots",
        description="Sweep gamma, min_distance, the split criterion and neighbour inclusion "
        "for a surface, and vectormesh at a sweep of chord errors (and, for the sphere, "
        "Mitsuba's sphere), on one scene and one ray set; write vector.csv, alternatives.csv, "
        "refused.csv, study.md and PNG plots.")
    s.add_argument("--surface", nargs="+", choices=["sphere", "torus", "klein"], dest="surfaces",
                   help="surfaces to study (default: torus klein; --quick: torus)")
    gamma = _number("gamma, radians", 0.0, 1.0)
    s.add_argument("--gamma", nargs="+", type=gamma, dest="gammas", metavar="G",
                   help="gammas of the gamma sweep, e.g. 2^-6 or 0.01 "
                        "(default: 2^-4 ... 2^-14; --quick: 2^-4 ... 2^-7)")
    s.add_argument("--min-distance", type=_number("min_distance, world units", 0.0),
                   help="L_min of the gamma sweep (default: the camera's distance to the "
                        "surface's bounding box)")
    s.add_argument("--distance-gamma", type=gamma, metavar="G",
                   help="gamma of the min_distance sweep (default: 2^-10; --quick: 2^-7)")
    s.add_argument("--distance-factors", nargs="+", type=_number("min_distance factor", 0.0),
                   metavar="F", help="the min_distance sweep as multiples of the gamma sweep's "
                                     "L_min (default: 1 2 4 ... 32; --quick: 1 2 4)")
    s.add_argument("--chord-error", nargs="+", type=_number("chord error, x diagonal", 0.0, 1.0),
                   dest="chord_errors", metavar="C",
                   help="vectormesh chord errors as fractions of the bounding-box diagonal "
                        "(default: 1e-2 ... 1e-5, 10^0.5 apart; --quick: 1e-2 1e-3 1e-4)")
    s.add_argument("--rays", type=_count(1000),
                   help="random rays for the hole, false-hit and error rates "
                        "(default: 100000; --quick: 20000)")
    s.add_argument("--res", type=_count(8), help="image side in pixels (default: 64; --quick: 32)")
    s.add_argument("--spp", type=_count(1), help="samples per pixel (default: 4; --quick: 2)")
    s.add_argument("--repeats", type=_count(1),
                   help="timed renders per setting (default: 3; --quick: 1)")
    s.add_argument("--max-samples", type=_count(9),
                   help="vectorsurface's max_samples: settings needing more are recorded in "
                        "refused.csv (default: the plugin's, 16777216)")
    s.add_argument("--seed", type=int, default=1, help="seed of the random rays (default: 1)")
    s.add_argument("--quick", action="store_true",
                   help="a small sweep of the torus (the test suite runs it)")
    s.add_argument("-o", "--output", default="study",
                   help="folder for the CSV files and study.md (default: study)")
    s.add_argument("--images", help="folder for the PNG plots (default: the output folder)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    s.set_defaults(func=cmd_study)

    s = sub.add_parser(
        "fit", help="inverse rendering: fit a torus's R, r and translation to reference images",
        description="Render reference images of a torus (R = 1, r = 0.35, translation "
        "(0.15, -0.1, 0.05)) from two cameras, start 20% off (R x 1.2, r x 0.8, the "
        "translation moved by 0.2 R along (1, 1, -1)/sqrt(3)) and fit R, r and the "
        "translation back with Adam and the direct_projective integrator. Converged when "
        "|R - R*|/R*, |r - r*|/r* and |t - t*|/R* are all within 1% (exit status 1 "
        "otherwise). Writes reference.exr, history.csv and result.json to the output folder and "
        "fit_loss.png, fit_reference.png, fit_before.png, fit_after.png to the images folder.")
    s.add_argument("--quick", action="store_true",
                   help="a small run (the test suite runs it): 50 iterations at 32x32")
    s.add_argument("-o", "--output", default="fit",
                   help="folder for reference.exr, history.csv and result.json (default: fit)")
    s.add_argument("--images", help="folder for the PNG plot and images (default: the output folder)")
    s.add_argument("--iterations", type=_count(1),
                   help="Adam steps (default: 100; --quick: 50)")
    s.add_argument("--res", type=_count(8), help="image side per camera in pixels "
                                                 "(default: 64; --quick: 32)")
    s.add_argument("--spp", type=_count(1),
                   help="primal samples per pixel of each iteration's images (default: 32)")
    s.add_argument("--sppc", type=_count(0), help="gradient samples per pixel, interior "
                                                  "(direct_projective's sppc; default: 8)")
    s.add_argument("--sppp", type=_count(0), help="gradient samples per pixel, primary "
                                                  "silhouettes (direct_projective's sppp; default: 1)")
    s.add_argument("--ref-spp", type=_count(1),
                   help="samples per pixel of the reference (default: 512; --quick: 256)")
    s.add_argument("--lr", type=_number("learning rate", 0.0, 1.0),
                   help="Adam's learning rate for R and the translation, held for half the run "
                        "and then lowered to lr/20; r's is 0.35 of it (default: 0.02)")
    s.add_argument("--offset", type=_number("start offset, a fraction", 0.0, 0.5), default=0.2,
                   help="how far off the start is, as a fraction (default: 0.2); the settings "
                        "were tuned at 0.2")
    s.add_argument("--seed", type=_count(0), default=0, help="seed of the iterations' samples "
                                                             "(default: 0)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    s.set_defaults(func=cmd_fit)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    return args.func(args)
