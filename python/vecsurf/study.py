"""`python -m vecsurf study`: what accuracy costs in time.

For each surface (sphere, torus, Klein bottle) the classification tree is built
at a sweep of settings: gamma (at the scene's viewing distance), L_min =
`min_distance` (at a fixed gamma), the split criterion and neighbour inclusion.
Every setting, and every alternative a user would pick instead (`vectormesh` at
a sweep of chord errors, Mitsuba's `sphere` for the sphere), is measured on the
same scene and the same rays:

- the tree: samples, dp, leaves, depth, leaves at max depth, memory;
- time: shape load (of it, the tree build), BVH build, first render, median
  render, and the render-time ratio to the reference setting measured turn
  about with it;
- accuracy on `--rays` random rays against an independent truth (closed forms
  for the sphere and torus; for other surfaces two fine meshes' hits polished
  by Newton's method on the formula in float64): hole and false-hit rates, t and
  normal errors; and the image error against the reference setting's render.

Writes vector.csv, alternatives.csv, refused.csv, study.md and three PNG plots.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vecsurf import bench, truth

# The gallery's Klein bottle (scenes/klein.xml, without its 20 degree turn),
# scaled by s to the torus's size so that one scene frames every surface
KLEIN = {
    "type": "vectorsurface",
    "x": "s*(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*cos(u)",
    "y": "s*(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*sin(u)",
    "z": "s*(sin(u/2)*sin(v) + cos(u/2)*sin(2*v))",
    "u_min": 0.0, "u_max": "2*pi", "v_min": 0.0, "v_max": "2*pi",
    "a": 2.0, "s": 0.42, "max_depth": 8,
}
SURFACES = {"sphere": truth.SPHERE, "torus": truth.TORUS, "klein": KLEIN}
#: Grid cells of the meshes whose polished hits are the truth where no closed form exists
TRUTH_CELLS = (1024, 1447)
#: bench.scene_with's camera
CAMERA = np.array([0.0, -4.5, 2.2])

FULL = dict(surfaces=["torus", "klein"], gammas=[2.0**-k for k in range(4, 15)],
            distance_gamma=2.0**-10, distance_factors=[2.0**k for k in range(6)],
            chord_errors=[10.0**(-k / 2) for k in range(4, 11)],
            rays=100_000, res=64, spp=4, repeats=3)
QUICK = dict(surfaces=["torus"], gammas=[2.0**-k for k in range(4, 8)],
             distance_gamma=2.0**-7, distance_factors=[1.0, 2.0, 4.0],
             chord_errors=[1e-2, 1e-3, 1e-4], rays=20_000, res=32, spp=2, repeats=1)

VECTOR_COLUMNS = [
    "surface", "sweep", "gamma", "log2_gamma", "min_distance", "split", "neighbors",
    "samples", "dp", "depth", "leaves", "surface_leaves", "neighbor_leaves",
    "max_depth_leaves", "domains", "tree_memory", "load_s", "tree_build_s", "bvh_s",
    "first_render_s", "render_s", "render_ratio", "rays", "must_hit", "hole_rate",
    "false_hit_rate", "t_err_mean", "t_err_max", "n_err_mean", "n_err_max", "image_error"]
ALT_COLUMNS = [
    "surface", "shape", "chord_error", "triangles", "vertices", "memory", "load_s", "bvh_s",
    "first_render_s", "render_s", "render_ratio", "rays", "must_hit", "hole_rate",
    "false_hit_rate", "t_err_mean", "t_err_max", "n_err_mean", "n_err_max", "image_error"]
REFUSED_COLUMNS = ["surface", "sweep", "gamma", "min_distance", "split", "neighbors", "note"]


@dataclass(frozen=True)
class Setting:
    sweep: str  # which sweep the setting belongs to
    gamma: float
    min_distance: float
    split: str = "extrema+normals"
    neighbors: bool = True

    def shape(self, surface: dict, max_samples) -> dict:
        out = dict(surface, gamma=self.gamma, min_distance=self.min_distance,
                   split=self.split, neighbors=self.neighbors)
        if max_samples is not None:
            out["max_samples"] = int(max_samples)
        return out


def settings(cfg: dict, view: float) -> list[Setting]:
    """The gamma sweep three times (as given, without neighbours, with the
    paper's split criterion alone) at L_min = view, then the L_min sweep."""
    out = []
    for sweep, kw in (("gamma", {}), ("neighbors", {"neighbors": False}),
                      ("split", {"split": "extrema"})):
        out += [Setting(sweep, g, view, **kw) for g in cfg["gammas"]]
    out += [Setting("min_distance", cfg["distance_gamma"], view * f) for f in cfg["distance_factors"]]
    return out


def view_distance(lo, hi) -> float:
    """The distance from the camera to the surface's bounding box: the L_min a
    user would set for this scene."""
    return float(np.linalg.norm(CAMERA - np.clip(CAMERA, lo, hi)))


# ---------------------------------------------------------------------------
#  Truth and errors
# ---------------------------------------------------------------------------

class Truth:
    """The true hits of one ray set on one surface, and the distance of a
    traced hit point to the surface."""

    def __init__(self, name: str, surface: dict, o, d):
        import mitsuba as mi

        self.o, self.d = o, d
        if name == "torus":
            self.hit, self.t, self.n = truth.torus_hits(o, d, surface["R"], surface["r"])
            self.method = "closed form (the torus quartic)"
        elif name == "sphere":
            self.hit, self.t, self.n = truth.sphere_hits(o, d, surface["a"])
            self.method = "closed form (the quadratic)"
        else:
            self.param = truth.Parametric(surface)
            # Two meshes: a ray that slips through an edge of one (about 1 in 10^5) hits the other
            self.hit, self.t, self.n = np.zeros(len(o), bool), np.full(len(o), np.inf), np.zeros((len(o), 3))
            for cells in TRUTH_CELLS:
                mesh = mi.load_dict({"type": "scene", "s": dict(surface, type="vectormesh",
                                                                 u_res=cells, v_res=cells)})
                valid, t, _, _, uv = truth.trace(mesh, o, d)
                hit, t, n = truth.polish_hits(self.param, o, d, valid, t, uv)
                nearer = hit & (t < self.t)
                self.hit |= hit
                self.t[nearer], self.n[nearer] = t[nearer], n[nearer]
            self.method = (f"the hits of vectormeshes of {' and '.join(f'{c} x {c}' for c in TRUTH_CELLS)} "
                           "cells, polished by Newton's method on F(u, v) = o + t d in float64, "
                           "the nearer of the two")
        self.name, self.surface = name, surface

    def distance(self, p, uv):
        if self.name == "torus":
            return truth.torus_distance(p, self.surface["R"], self.surface["r"])
        if self.name == "sphere":
            return np.abs(np.linalg.norm(p, axis=1) - self.surface["a"])
        return truth.distance_to_surface(self.param, p, uv)

    def errors(self, scene) -> dict:
        valid, t, n, p, uv = truth.trace(scene, self.o, self.d, shading=True)
        dist = np.zeros(len(p))
        dist[valid] = self.distance(p[valid], uv[valid])
        holes, false_hits, rel_t, ang, must = truth.compare(valid, t, n, self.hit, self.t,
                                                            self.n, self.d, dist)
        rays = len(self.o)
        return dict(rays=rays, must_hit=must, hole_rate=holes / must,
                    false_hit_rate=false_hits / rays,
                    t_err_mean=float(rel_t.mean()), t_err_max=float(rel_t.max()),
                    n_err_mean=float(ang.mean()), n_err_max=float(ang.max()))


def load_tree(props: dict):
    """(shape, None), or (None, the plugin's reason) when it refuses the
    sampling for needing more than max_samples samples."""
    import mitsuba as mi

    try:
        return mi.load_dict(props), None
    except RuntimeError as e:
        if "max_samples" not in str(e):
            raise
        return None, str(e).strip().splitlines()[-1].split("vectorsurface: ")[-1]


def image_error(img, ref) -> float:
    """Mean absolute pixel difference relative to the reference's mean value."""
    return float(np.abs(img - ref).mean() / ref.mean())


# ---------------------------------------------------------------------------
#  Measuring one shape
# ---------------------------------------------------------------------------

class Study:
    def __init__(self, args):
        self.args = args
        self.vector_rows, self.alt_rows, self.refused_rows, self.notes = [], [], [], {}

    def measure(self, shape, base_scene, ref_img, tr: Truth) -> dict:
        """BVH build, renders (turn about with the reference) and errors of a loaded shape."""
        import mitsuba as mi

        a = self.args
        t0 = time.perf_counter()
        alone = mi.load_dict({"type": "scene", "shape": shape})
        bvh = time.perf_counter() - t0
        scene = bench.scene_with(shape, a.res, a.spp)
        (t, t_base), (first, _), (img, _) = bench.time_renders([scene, base_scene], a.repeats)
        row = dict(bvh_s=bvh, first_render_s=first, render_s=t, render_ratio=t / t_base,
                   image_error=image_error(img, ref_img))
        row.update(tr.errors(alone))
        return row

    def run_surface(self, name: str, cfg: dict, progress) -> None:
        import mitsuba as mi

        a = self.args
        surface = SURFACES[name]
        coarse = mi.load_dict(dict(surface, type="vectormesh", u_res=64, v_res=64))
        box = coarse.bbox()
        lo, hi = np.array(box.min, float), np.array(box.max, float)
        pad = 0.02 * (hi - lo).max()  # a mesh is inside the surface's box; pad it
        lo, hi = lo - pad, hi + pad
        diag = float(np.linalg.norm(hi - lo))
        view = a.min_distance or view_distance(lo, hi)
        o, d = truth.random_rays(a.rays, lo, hi, np.random.default_rng(a.seed))
        tr = Truth(name, surface, o, d)

        # The reference: the finest gamma of the sweep that the plugin accepts
        todo = settings(cfg, view)
        ref_setting, base_shape = None, None
        for s in sorted((s for s in todo if s.sweep == "gamma"), key=lambda s: s.gamma):
            base_shape, _ = load_tree(s.shape(surface, a.max_samples))
            if base_shape is not None:
                ref_setting = s
                break
        if ref_setting is None:
            raise SystemExit(f"vecsurf study: the plugin refuses every gamma for {name} at "
                             f"min_distance = {view:.4g}; raise --max-samples or --gamma")
        base_scene = bench.scene_with(base_shape, a.res, a.spp)
        ref_img = bench.render_timed(base_scene, 0)[1]
        noise_img = bench.render_timed(base_scene, 1)[1]
        # Compile the kernels of the mesh and built-in shapes too before any timing
        for warm in ({"type": "sphere"}, coarse):
            bench.render_timed(bench.scene_with(warm, a.res, a.spp))
        self.notes[name] = dict(view=view, diag=diag, truth=tr.method, reference=ref_setting,
                                noise=image_error(noise_img, ref_img))

        for s in todo:
            progress.set_postfix_str(f"{name} {s.sweep} gamma=2^{math.log2(s.gamma):.0f} "
                                     f"L={s.min_distance:.3g}")
            base = dict(surface=name, sweep=s.sweep, gamma=s.gamma,
                        min_distance=s.min_distance, split=s.split, neighbors=int(s.neighbors))
            t0 = time.perf_counter()
            shape, refusal = load_tree(s.shape(surface, a.max_samples))
            load = time.perf_counter() - t0
            if shape is None:
                self.refused_rows.append(dict(base, note=refusal))
                progress.update()
                continue
            st = bench.tree_stats(shape)
            row = dict(base, log2_gamma=math.log2(s.gamma), load_s=load,
                       tree_build_s=st["build_time"], tree_memory=st["tree_memory"],
                       **{k: st[k] for k in ("samples", "dp", "depth", "leaves", "surface_leaves",
                                             "neighbor_leaves", "max_depth_leaves", "domains")})
            row.update(self.measure(shape, base_scene, ref_img, tr))
            self.vector_rows.append(row)
            progress.update()

        alts = [("vectormesh", c) for c in cfg["chord_errors"]]
        if name == "sphere":
            alts.append(("sphere", 0.0))
        for kind, c in alts:
            progress.set_postfix_str(f"{name} {kind} {c:.2g}")
            t0 = time.perf_counter()
            if kind == "sphere":
                shape = mi.load_dict({"type": "sphere", "radius": surface["a"]})
            else:
                shape = mi.load_dict(dict(surface, type="vectormesh", chord_error=c * diag))
            load = time.perf_counter() - t0
            tris = shape.face_count() if kind == "vectormesh" else 0
            verts = shape.vertex_count() if kind == "vectormesh" else 0
            # float32 positions, normals and (u, v) per vertex, uint32 indices per triangle
            row = dict(surface=name, shape=kind, chord_error=c, triangles=tris, vertices=verts,
                       memory=verts * 32 + tris * 12, load_s=load)
            row.update(self.measure(shape, base_scene, ref_img, tr))
            self.alt_rows.append(row)
            progress.update()


# ---------------------------------------------------------------------------
#  Output: CSV, Markdown, plots
# ---------------------------------------------------------------------------

def write_csv(path: Path, columns, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in columns})


def fmt(x, digits=3) -> str:
    if isinstance(x, str):
        return x
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def first_image(row) -> float:
    """Time to the first image: load the shape, build the BVH, render once."""
    return row["load_s"] + row["bvh_s"] + row["first_render_s"]


def equal_accuracy(vec_rows, alt_rows, key: str):
    """Triangles a mesh needs for the vector shape's mean error `key`, from a
    power-law fit of the meshes' errors (None if fewer than two meshes)."""
    mesh = [r for r in alt_rows if r["shape"] == "vectormesh" and r[key] > 0]
    if len(mesh) < 2 or not vec_rows:
        return None
    x = np.log([r["triangles"] for r in mesh])
    y = np.log([r[key] for r in mesh])
    slope, icpt = np.polyfit(x, y, 1)
    target = float(np.median([r[key] for r in vec_rows]))
    return target, slope, float(np.exp((math.log(target) - icpt) / slope))


def markdown(study: Study, meta: dict, images: dict, md_dir: Path) -> str:
    a = study.args
    out = [f"Measured by `{meta['command']}` on {meta['machine']}, {meta['variant']}; "
           f"{a.res}x{a.res} pixels, {a.spp} spp, path tracer of depth 3; times are medians "
           f"of {a.repeats} renders after a warm-up render, each setting's renders taking "
           f"turns with the reference setting's (render_ratio); {a.rays} rays per setting. "
           f"Kernel cache: {meta['kernel_cache']}. Total run time {meta['elapsed']:.0f} s.", ""]
    for name, note in study.notes.items():
        vec = [r for r in study.vector_rows if r["surface"] == name]
        alt = [r for r in study.alt_rows if r["surface"] == name]
        ref = note["reference"]
        out += [f"### {name}", "",
                f"- L_min of the gamma sweep: {note['view']:.4g} (the camera's distance to the "
                f"surface's bounding box); truth: {note['truth']}.",
                f"- Reference setting (timing ratios, image error): gamma = 2^{math.log2(ref.gamma):.0f}, "
                f"min_distance = {ref.min_distance:.4g}. Monte Carlo noise of the image error "
                f"(the reference rendered with another seed): {note['noise']:.3g}.", "",
                "| sweep | gamma | L_min | split | nbrs | samples | leaves | depth | max-depth leaves "
                "| tree memory (kB) | load (s) | tree build (s) | BVH (s) | first render (s) "
                "| first image (s) | render (s) | ratio | hole rate | false-hit rate "
                "| t error (mean) | normal error (mean, rad) | image error |",
                "|" + "---|" * 22]
        for r in vec:
            out.append("| " + " | ".join([
                r["sweep"], f"2^{r['log2_gamma']:.0f}", fmt(r["min_distance"]), r["split"],
                "on" if r["neighbors"] else "off", f"{r['samples']:.0f}", f"{r['leaves']:.0f}",
                f"{r['depth']:.0f}", f"{r['max_depth_leaves']:.0f}", fmt(r["tree_memory"] / 1e3),
                fmt(r["load_s"]), fmt(r["tree_build_s"]), fmt(r["bvh_s"]),
                fmt(r["first_render_s"]), fmt(first_image(r)), fmt(r["render_s"]),
                fmt(r["render_ratio"]), fmt(r["hole_rate"]), fmt(r["false_hit_rate"]),
                fmt(r["t_err_mean"]), fmt(r["n_err_mean"]), fmt(r["image_error"])]) + " |")
        refused = defaultdict(list)
        for r in study.refused_rows:
            if r["surface"] == name:
                refused[(r["gamma"], r["min_distance"], r["note"])].append(r["sweep"])
        if refused:
            out += ["", "Refused by the plugin (more samples than max_samples):", ""]
            out += [f"- gamma = 2^{math.log2(g):.0f}, min_distance = {L:.4g} ({', '.join(sweeps)} "
                    f"sweeps): {note}" for (g, L, note), sweeps in refused.items()]
        out += ["", "| alternative | chord error (x diagonal) | triangles | memory (kB) | load (s) "
                "| BVH (s) | first render (s) | first image (s) | render (s) | ratio | hole rate "
                "| false-hit rate | t error (mean) | normal error (mean, rad) | image error |",
                "|" + "---|" * 15]
        for r in alt:
            mesh = r["shape"] == "vectormesh"
            out.append("| " + " | ".join([
                r["shape"], fmt(r["chord_error"]) if mesh else "-",
                f"{r['triangles']:.0f}" if mesh else "-",
                fmt(r["memory"] / 1e3) if mesh else "-", fmt(r["load_s"]), fmt(r["bvh_s"]),
                fmt(r["first_render_s"]), fmt(first_image(r)), fmt(r["render_s"]),
                fmt(r["render_ratio"]),
                fmt(r["hole_rate"]), fmt(r["false_hit_rate"]), fmt(r["t_err_mean"]),
                fmt(r["n_err_mean"]), fmt(r["image_error"])]) + " |")
        good = [r for r in vec if r["sweep"] == "gamma"]
        out.append("")
        for key, what in (("n_err_mean", "mean normal error"), ("t_err_mean", "mean relative t error")):
            eq = equal_accuracy(good, alt, key)
            if eq:
                target, slope, tris = eq
                out.append(f"- Equal accuracy, {what}: the vector shape's is {target:.3g}; the "
                           f"meshes' falls as triangles^{slope:.2f}, so a mesh as accurate needs "
                           f"about {tris:.3g} triangles ({tris * 0.5 * 32 / 1e6 + tris * 12 / 1e6:.3g} MB).")
        out.append("")
    out += [f"![{k}]({os.path.relpath(v, md_dir)})" for k, v in images.items()]
    return "\n".join(out) + "\n"


def plots(study: Study, folder: Path) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(study.notes)
    images = {}

    fig, axes = plt.subplots(len(names), 2, figsize=(11, 4.2 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        vec = [r for r in study.vector_rows if r["surface"] == name and r["sweep"] == "gamma"]
        mesh = [r for r in study.alt_rows if r["surface"] == name and r["shape"] == "vectormesh"]
        builtin = [r for r in study.alt_rows if r["surface"] == name and r["shape"] == "sphere"]
        for ax, key, label in zip(row, ("n_err_mean", "t_err_mean"),
                                  ("mean normal error (rad)", "mean relative t error")):
            y = "render_ratio"  # measured turn about with the reference: robust to the load
            ax.plot([r[key] for r in mesh], [r[y] for r in mesh], "o-", label="vectormesh")
            for r in mesh:
                ax.annotate(f"{r['triangles']:.0f}", (r[key], r[y]), fontsize=7,
                            xytext=(3, 3), textcoords="offset points")
            ax.plot([r[key] for r in vec], [r[y] for r in vec], "s", label="vectorsurface")
            for r in vec:
                ax.annotate(f"2^{r['log2_gamma']:.0f}", (r[key], r[y]), fontsize=7,
                            xytext=(3, -9), textcoords="offset points")
            if builtin:
                ax.plot([r[key] for r in builtin], [r[y] for r in builtin], "*",
                        markersize=12, label="built-in sphere")
            ax.set_xscale("log")
            ax.set_yscale("log")
            _label(ax, label, "render time / vector reference's",
                   f"{name}: render time against error")
    _save(fig, images, "render time against error", folder / "study_tradeoff.png")

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name in names:
        vec = [r for r in study.vector_rows if r["surface"] == name and r["sweep"] == "gamma"]
        g = [r["gamma"] for r in vec]
        ax1.plot(g, [r["tree_build_s"] for r in vec], "o-", label=name)
        ax2.plot(g, [r["tree_memory"] / 1e3 for r in vec], "o-", label=f"{name} tree")
    for ax, label in ((ax1, "tree build time (s)"), (ax2, "tree memory (kB)")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.invert_xaxis()
        _label(ax, "gamma (rad)", label)
    fig.suptitle("tree build time and memory against gamma")
    _save(fig, images, "build time and memory against gamma", folder / "study_build.png")

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name in names:
        for sweep, style, label in (("gamma", "o-", "neighbours on"),
                                    ("neighbors", "x--", "neighbours off"),
                                    ("split", "^:", "paper's split criterion alone")):
            vec = [r for r in study.vector_rows if r["surface"] == name and r["sweep"] == sweep]
            ax.plot([r["gamma"] for r in vec], [r["hole_rate"] for r in vec], style,
                    label=f"{name}, {label}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("symlog", linthresh=1.0 / study.args.rays)
    top = max([r["hole_rate"] for r in study.vector_rows] + [1e-3])
    ax.set_ylim(0, 2 * top)
    ax.invert_xaxis()
    _label(ax, "gamma (rad)", "hole rate (of the rays that must hit)", "holes against gamma")
    _save(fig, images, "hole rate against gamma", folder / "study_holes.png")
    return images


def _label(ax, xlabel: str, ylabel: str, title: str = "") -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _save(fig, images: dict, key: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    images[key] = path


def kernel_cache_state() -> str:
    folder = Path.home() / ".drjit"
    count = len(list(folder.glob("*"))) if folder.is_dir() else 0
    return (f"{folder} held {count} files at the start (kernels compiled by earlier runs are "
            "loaded from it); within the run every shape kind is rendered once before any "
            "timing, and each setting's warm-up render is not timed")


def run(args) -> int:
    import mitsuba as mi
    from tqdm import tqdm

    cfg = dict(QUICK if args.quick else FULL)
    for key in cfg:
        if getattr(args, key) is None:
            setattr(args, key, cfg[key])
        cfg[key] = getattr(args, key)
    out = Path(args.output)
    images_dir = Path(args.images) if args.images else out
    out.mkdir(parents=True, exist_ok=True)
    images_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(machine=bench.machine(), variant=mi.variant(), kernel_cache=kernel_cache_state(),
                command="python -m vecsurf " + " ".join(args.argv))
    study = Study(args)
    per_surface = 3 * len(cfg["gammas"]) + len(cfg["distance_factors"]) + len(cfg["chord_errors"])
    total = per_surface * len(cfg["surfaces"]) + cfg["surfaces"].count("sphere")
    t0 = time.perf_counter()
    with tqdm(total=total, desc="vecsurf study", unit="setting", disable=args.no_progress) as bar:
        for name in cfg["surfaces"]:
            study.run_surface(name, cfg, bar)
    meta["elapsed"] = time.perf_counter() - t0
    write_csv(out / "vector.csv", VECTOR_COLUMNS, study.vector_rows)
    write_csv(out / "alternatives.csv", ALT_COLUMNS, study.alt_rows)
    write_csv(out / "refused.csv", REFUSED_COLUMNS, study.refused_rows)
    images = plots(study, images_dir)
    (out / "study.md").write_text(markdown(study, meta, images, out))
    print(f"vecsurf study: {len(study.vector_rows)} tree settings, {len(study.alt_rows)} "
          f"alternatives, {len(study.refused_rows)} refused, {meta['elapsed']:.0f} s -> {out}")
    return 0
