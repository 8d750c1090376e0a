"""`python -m vecsurf bench`: render time of vector surfaces against the
alternatives a user would pick, as ratios measured side by side in one run.

- the vector sphere against Mitsuba's built-in analytic `sphere`;
- the vector torus against triangle meshes of the same torus: 64 x 32 quads
  (4 096 triangles) and 1024 x 512 (1 048 576);
- Newell's teapot (32 Bezier patches in one tree) against `vectormesh`
  tessellations of the same patches at two chord errors;
- 1, 4 and 16 tori side by side against as many 4 096-triangle meshes (the
  tori share one tree);
- `traversal_only` rows: the walk of the tree alone, every domain reporting
  no hit (the floor of the walk);
- "floor of the method" rows (from a checkout, `--floor` alone): the shape's
  callback on the rays of the bench's scene (`tools/replay.cpp`, built here)
  against the method's floor on the same rays: the walk alone plus one
  hand-written Newton on the closed-form torus (sphere) from the seeds the
  iteration started Newton from;
- the trees' build time and memory against the memory of the meshes
  (positions and indices, and all Mitsuba keeps of a mesh), the load of the
  16 tori and of an exponential shell;
- a CAD part (`cad_parts.benchmark_part`: 55 faces, B-spline ones among them)
  imported from STEP, against Open CASCADE's meshes of it at chord errors 1e-3
  and 1e-4 of its diagonal: render time, the tree's memory against the
  meshes', the import and the load (tree build) against the meshing. `--cad`
  runs this row alone; without the cad extra it is skipped, saying so.

With `--on-demand`: the cost of computing interaction fields nobody asked
for. The vector torus in a diffuse, untextured scene and in a textured,
normal-mapped one, each rendered as is (the interaction fills only what the
ray flags ask for) and with `compute_all` (every field, second derivatives
included, as if every ray asked for everything).

Times are medians of `--repeats` renders after one warm-up render (which
also compiles and caches Dr.Jit's kernels), all in this one process; the
scenes of a comparison take turns. The helpers here (scene, timing, tree
statistics, machine) also serve `python -m vecsurf study`.
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import time
from pathlib import Path

import numpy as np

import vecsurf

from vecsurf.truth import SPHERE, TORUS


#: Bounding-box diagonal of Newell's teapot (x -3..3.525, y -2..2, z 0..3.15)
TEAPOT_DIAGONAL = 8.3


def torus_mesh(nu: int, nv: int, R: float = 1.0, r: float = 0.35, center=(0.0, 0.0, 0.0)):
    """A torus mesh with nu x nv quads (2 nu nv triangles) and exact normals."""
    import mitsuba as mi

    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0, 2 * np.pi, nv, endpoint=False)
    U, V = np.meshgrid(u, v, indexing="ij")
    P = np.stack([(R + r * np.cos(V)) * np.cos(U), (R + r * np.cos(V)) * np.sin(U),
                  r * np.sin(V)], axis=-1).reshape(-1, 3) + np.asarray(center)
    N = np.stack([np.cos(V) * np.cos(U), np.cos(V) * np.sin(U), np.sin(V)],
                 axis=-1).reshape(-1, 3)
    idx = lambda i, j: (i % nu) * nv + (j % nv)  # noqa: E731
    faces = []
    for i in range(nu):
        for j in range(nv):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            faces += [(a, b, c), (a, c, d)]
    F = np.array(faces, dtype=np.uint32)
    mesh = mi.Mesh("torus_mesh", len(P), len(F), has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(P.astype(np.float32).ravel())
    params["vertex_normals"] = mi.Float(N.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(F.ravel())
    params.update()
    return mesh


def scene_with(shape, res: int, spp: int, origin=(0, -4.5, 2.2), shapes=None, floor=5.0):
    """The bench's stage (path depth 3, a point light, a constant sky, a floor
    of half-width `floor`) with `shape`, or with the dict `shapes` of several,
    seen from `origin`."""
    import mitsuba as mi

    more = shapes if shapes is not None else {"shape": shape}
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 3},
        "sensor": {
            "type": "perspective", "fov": 35,
            "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=[0, 0, 0],
                                                       up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": res, "height": res},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "light": {"type": "point", "position": [2, -3, 4], "intensity": {"type": "rgb", "value": 20}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.2}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1.05])
                  @ mi.ScalarTransform4f().scale(floor), "bsdf": {"type": "diffuse"}},
        **more,
    })


def render_timed(scene, seed: int = 0):
    """One render, waited for: (seconds, image as a float64 array)."""
    import drjit as dr
    import mitsuba as mi

    t0 = time.perf_counter()
    img = mi.render(scene, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return time.perf_counter() - t0, np.array(img, dtype=np.float64)


def time_renders(scenes, repeats: int):
    """Median render time of each scene after one warm-up render of each (which
    traces the kernels and compiles them or loads them from Dr.Jit's cache).
    The scenes take turns, so a change in the machine's load hits all of them
    alike. Returns the medians, the warm-up times and the warm-up images (seed 0)."""
    first = [render_timed(scene, 0) for scene in scenes]
    times = [[] for _ in scenes]
    for k in range(repeats):
        for scene, out in zip(scenes, times):
            out.append(render_timed(scene, k + 1)[0])
    return ([statistics.median(t) for t in times], [f[0] for f in first],
            [f[1] for f in first])


def time_alternating(scene_a, scene_b, repeats: int) -> tuple[float, float, float]:
    """Median times of two scenes rendered in turns, and the median of the
    per-turn ratios (a load on the machine that comes and goes hits both)."""
    import drjit as dr
    import mitsuba as mi

    def once(scene, seed):
        t0 = time.perf_counter()
        dr.eval(mi.render(scene, seed=seed))
        dr.sync_thread()
        return time.perf_counter() - t0

    once(scene_a, 0), once(scene_b, 0)  # warm-up: traces and compiles the kernels
    ta, tb = [], []
    for k in range(repeats):
        ta.append(once(scene_a, k + 1))
        tb.append(once(scene_b, k + 1))
    return (statistics.median(ta), statistics.median(tb),
            statistics.median(a / b for a, b in zip(ta, tb)))


def tree_stats(shape) -> dict:
    """The numeric fields of str(shape) of a vectorsurface (samples, dp, depth,
    leaves, ..., build_time in seconds, tree_memory in bytes)."""
    out = {}
    for line in str(shape).splitlines():
        m = re.match(r"\s*(\w+) = ([-+]?[0-9][-+0-9.e]*)", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}"


def textured(shape: dict) -> dict:
    """The shape with a checkerboard bitmap under a bumpy normal map."""
    import mitsuba as mi

    n = 256
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    checker = ((np.floor(16 * x) + np.floor(8 * y)) % 2)[..., None] * [0.6, 0.3, 0.1] + 0.2
    k = 2 * np.pi * 24
    normal = np.stack([0.3 * np.cos(k * x), 0.3 * np.cos(k * y), np.ones_like(x)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return dict(shape, bsdf={
        "type": "normalmap",
        "normalmap": {"type": "bitmap", "raw": True,
                      "bitmap": mi.Bitmap((0.5 * normal + 0.5).astype(np.float32))},
        "bsdf": {"type": "diffuse", "reflectance": {
            "type": "bitmap", "bitmap": mi.Bitmap(checker.astype(np.float32))}},
    })


def time_interaction(shape: dict, flags, n: int, repeats: int) -> float:
    """Median time of compute_surface_interaction alone, every field
    evaluated, for n camera rays that hit the shape (llvm variants)."""
    import drjit as dr
    import mitsuba as mi

    scene = mi.load_dict({"type": "scene", "shape": shape})
    side = int(np.sqrt(n))
    x, y = np.meshgrid(np.linspace(-0.6, 0.6, side), np.linspace(-0.6, 0.6, side))
    d = np.stack([x.ravel(), np.ones(x.size), y.ravel() - 0.45], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(0, -4.5, 2.2), mi.Vector3f(*[mi.Float(d[:, i]) for i in range(3)]))
    pi = scene.ray_intersect_preliminary(ray, coherent=True)
    dr.eval(pi)
    dr.sync_thread()
    times = []
    for k in range(repeats + 1):  # the first compiles the kernel
        t0 = time.perf_counter()
        si = pi.compute_surface_interaction(ray, int(flags))
        dr.eval(si)
        dr.sync_thread()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def run_on_demand(args) -> int:
    import mitsuba as mi

    res, spp, rep = args.res, args.spp, args.repeats
    print(f"vecsurf bench --on-demand: {mi.variant()}, path depth 3, {res}x{res}, {spp} spp, "
          f"median of {rep}; {machine()}")
    rows = []
    diffuse = dict(TORUS, bsdf={"type": "diffuse"})
    for name, shape in (("diffuse, untextured", diffuse), ("textured, normal-mapped", textured(TORUS))):
        t_need, t_all, ratio = time_alternating(
            scene_with(shape, res, spp), scene_with(dict(shape, compute_all=True), res, spp), rep)
        rows.append((name, t_need, t_all, ratio))
        print(f"{name:26s} on demand {t_need:7.3f} s   compute_all {t_all:7.3f} s   "
              f"ratio {ratio:5.2f}")
    inter = []
    if mi.variant().startswith("llvm"):
        F = mi.RayFlags
        n = 1 << 20
        for label, flags, extra in (
                ("Minimal (p, n, uv)", F.Minimal, {}),
                ("All (+ dp_du, dp_dv, shading frame): what integrators ask", F.All, {}),
                ("All + dNSdUV + dNGdUV (+ second derivatives)", F.All | F.dNSdUV | F.dNGdUV, {}),
                ("Minimal with compute_all", F.Minimal, {"compute_all": True})):
            t = time_interaction(dict(TORUS, **extra), flags, n, rep)
            inter.append((label, t))
            print(f"interaction alone, {n} hits, {label:60s} {t:7.4f} s")
    if args.output:
        with open(args.output, "w") as f:
            f.write(f"Measured by `python -m vecsurf bench --on-demand --variant {mi.variant()}` "
                    f"(path depth 3, {res}x{res}, {spp} spp, median of {rep} after a warm-up; "
                    f"{machine()}; the two renders of a scene alternate, the ratio is the median of "
                    "the per-turn ratios).\n\n")
            f.write("| scene | on demand (s) | compute_all (s) | ratio |\n|---|---|---|---|\n")
            for name, a, b, r in rows:
                f.write(f"| {name} | {a:.3f} | {b:.3f} | {r:.2f} |\n")
            if inter:
                f.write("\n`compute_surface_interaction` alone (every field of the result "
                        "evaluated, the preliminary intersections computed before):\n\n"
                        "| ray flags | time (s) | against Minimal |\n|---|---|---|\n")
                for label, t in inter:
                    f.write(f"| {label} | {t:.4f} | {t / inter[0][1]:.2f} |\n")
    return 0


#: The exponential shell of the speed issue (curvature grows 90x along v)
SHELL = {"type": "vectorsurface", "x": "exp(v/4)*(1.2 + cos(u))*cos(v)",
         "y": "exp(v/4)*(1.2 + cos(u))*sin(v)", "z": "exp(v/4)*(sin(u) - 1.5) + 0.3*v",
         "u_max": "2*pi", "v_min": -12.0, "v_max": 6.0}


def tori(n: int, shape=None):
    """n = 1, 4 or 16 tori on a square grid 3 apart, centred: copies of the
    vectorsurface dict `shape`, or (None) 4 096-triangle meshes."""
    import mitsuba as mi

    side = int(round(n ** 0.5))
    out = {}
    for i in range(n):
        c = (3.0 * (i % side - (side - 1) / 2), 3.0 * (i // side - (side - 1) / 2), 0.0)
        out[f"torus{i}"] = (torus_mesh(64, 32, center=c) if shape is None else
                            dict(shape, to_world=mi.ScalarTransform4f().translate(list(c))))
    return out


def mesh_bytes(vertices: int, triangles: int, uv: bool = True) -> tuple[int, int]:
    """A mesh's positions and indices (float32, uint32), and all Mitsuba keeps
    of it here (positions, normals and, with `uv`, texture coordinates per vertex)."""
    return vertices * 12 + triangles * 12, vertices * (32 if uv else 24) + triangles * 12


def load_time(shape: dict) -> tuple[float, object]:
    import mitsuba as mi

    t0 = time.perf_counter()
    loaded = mi.load_dict(dict(shape))
    return time.perf_counter() - t0, loaded


# ---------------------------------------------------------------------------
#  A CAD part against its tessellations (`bench --cad`, and the bench's last row)
# ---------------------------------------------------------------------------

#: Open CASCADE's chord errors (BRepMesh's linear deflection) of the meshes the
#: part is raced against, as fractions of the part's bounding-box diagonal
CAD_CHORDS = (1e-3, 1e-4)

CAD_SKIP = "CAD row skipped: the cad extra is not installed: pip install .[cad]"


def cad_available() -> bool:
    from vecsurf import cad

    try:
        cad.require_occ()
    except cad.CadExtraMissing:
        return False
    return True


def triangle_mesh(vertices, triangles, normals: bool = False, name: str = "mesh"):
    """A Mitsuba mesh of (N, 3) vertices and (M, 3) triangles; with `normals`,
    vertex normals that Mitsuba computes from the triangles (smooth across the
    triangles sharing a vertex, so sharp where the vertices are not shared)."""
    import mitsuba as mi

    mesh = mi.Mesh(name, len(vertices), len(triangles), has_vertex_normals=normals)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(triangles, np.uint32).ravel())
    params.update()
    if normals:
        mesh.recompute_vertex_normals()
    return mesh


def fit_box(lo, hi, width: float = 2.4, bottom: float = -0.6) -> tuple[float, np.ndarray]:
    """(scale, offset) such that x -> scale x + offset puts the box lo..hi in the
    bench's frame (where the torus and the teapot stand): centred on the z axis,
    its larger horizontal side `width` long, its bottom at z = `bottom`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    scale = width / max(hi[0] - lo[0], hi[1] - lo[1])
    centre = 0.5 * (lo + hi)
    return scale, np.array([-scale * centre[0], -scale * centre[1], bottom - scale * lo[2]])


def cad_row(res: int, spp: int, repeats: int, folder=None, part: str = "benchmark_part") -> dict:
    """The CAD row, measured: `part` of vecsurf.cad_parts written to STEP (in
    `folder`, else a temporary one), imported, loaded as a vectorsurface, and
    Open CASCADE's meshes of it at CAD_CHORDS; the three rendered in turns in
    the bench's scene (`repeats` timed renders each after a warm-up).

    Returns a dict: the part's faces and surfaces, `step_read` and `import`
    seconds, `vector` (load and tree-build seconds, tree bytes and domains,
    median render seconds) and `meshes` (per chord: triangles, vertices, the
    seconds of Open CASCADE's meshing (STEP read included, as the import's)
    and of making the Mitsuba mesh, bytes as mesh_bytes counts them, median
    render seconds, vector / mesh ratio)."""
    import tempfile

    import mitsuba as mi

    from vecsurf import cad, cad_parts

    cad.require_occ()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(folder if folder is not None else tmp)
        step = cad_parts.write_step(cad_parts.build(part), root / f"{part}.step")
        t0 = time.perf_counter()
        cad.step_faces(step)
        step_read = time.perf_counter() - t0
        # the import as `python -m vecsurf import` does it: read, convert, write
        t0 = time.perf_counter()
        imported = cad.read_step(step)
        vsp = cad.write_part(imported, root / f"{part}.vsp")
        import_s = time.perf_counter() - t0

        lo, hi = cad.read_part_header(vsp)[0]
        scale, offset = fit_box(lo, hi)
        fit = mi.ScalarTransform4f().translate(offset.tolist()) @ mi.ScalarTransform4f().scale(float(scale))
        # gamma nudged off the default: a tree of its own, so the load builds it
        # (the plugin shares trees of the same content and settings)
        vector = {"type": "vectorsurface", "filename": str(vsp), "to_world": fit,
                  "gamma": 2.0**-10 * (1 + 3e-9)}
        load_s, loaded = load_time(vector)
        st = tree_stats(loaded)
        scenes = [scene_with(vector, res, spp)]
        del loaded
        meshes = []
        for chord in CAD_CHORDS:
            t0 = time.perf_counter()
            V, T, _ = cad_parts.reference_mesh(step, chord)
            mesh_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            mesh = triangle_mesh(scale * V + offset, T, normals=True, name=f"occ_{chord:g}")
            mitsuba_s = time.perf_counter() - t0
            scenes.append(scene_with(mesh, res, spp))
            meshes.append(dict(chord=chord, triangles=len(T), vertices=len(V), mesh_s=mesh_s,
                               mitsuba_s=mitsuba_s, bytes=mesh_bytes(len(V), len(T), uv=False)))
        times, _, _ = time_renders(scenes, repeats)
    for m, t in zip(meshes, times[1:]):
        m.update(render_s=t, ratio=times[0] / t)
    return dict(part=part, faces=len(imported.faces), face_types=imported.counts(),
                surfaces=sum(len(f.surfaces) for f in imported.faces), step_read=step_read,
                import_s=import_s, res=res, spp=spp, repeats=repeats,
                vector=dict(load_s=load_s, build_s=st["build_time"], tree_bytes=int(st["tree_memory"]),
                            domains=int(st["domains"]), render_s=times[0]),
                meshes=meshes)


def _chord(x: float) -> str:
    return f"{x:.0e}".replace("e-0", "e-")


def cad_report(row: dict) -> tuple[list, list]:
    """The CAD row as bench prints it: (table rows (name, vector s, mesh s,
    ratio), sentences on loads and memory)."""
    v = row["vector"]
    name_a = f"vectorsurface part {row['faces']} faces"
    table, lines = [], []
    for m in row["meshes"]:
        name_b = f"mesh part {m['triangles']} tris ({_chord(m['chord'])})"
        table.append((f"{name_a} / {name_b}", v["render_s"], m["render_s"], m["ratio"]))
        print(f"{name_a:30s} {v['render_s']:7.3f} s   {name_b:34s} {m['render_s']:7.3f} s   "
              f"ratio {m['ratio']:5.2f}")
    kinds = ", ".join(f"{n} {t}" for t, n in row["face_types"].items())
    lines.append(f"CAD part ({row['part']}: {row['faces']} faces, {kinds}; {row['surfaces']} surfaces): "
                 f"STEP read {row['step_read']:.2f} s, import {row['import_s']:.2f} s, load "
                 f"{v['load_s']:.2f} s (tree build {v['build_s']:.3f} s), tree {v['domains']} "
                 f"domains, {v['tree_bytes']} bytes")
    for m in row["meshes"]:
        lines.append(f"CAD part mesh at chord error {_chord(m['chord'])} of the diagonal: {m['triangles']} "
                     f"tris, {m['vertices']} vertices; Open CASCADE's meshing {m['mesh_s']:.2f} s "
                     f"(STEP read included), Mitsuba mesh {m['mitsuba_s']:.3f} s; positions + indices "
                     f"{m['bytes'][0]} bytes (tree / mesh {v['tree_bytes'] / m['bytes'][0]:.1f}), "
                     f"all Mitsuba keeps {m['bytes'][1]} bytes")
    for line in lines:
        print(line)
    return table, lines


def cad_section(res: int, spp: int, repeats: int) -> tuple[list, list]:
    """The CAD row measured and printed, or the line saying why it is skipped."""
    if not cad_available():
        print(CAD_SKIP)
        return [], [CAD_SKIP]
    return cad_report(cad_row(res, spp, repeats))


def run_cad(args) -> int:
    """`bench --cad`: the CAD row alone."""
    import mitsuba as mi

    res, spp, rep = args.res, args.spp, args.repeats
    print(f"vecsurf bench --cad: {mi.variant()}, path depth 3, {res}x{res}, {spp} spp, "
          f"median of {rep}; {machine()}", flush=True)
    table, lines = cad_section(res, spp, rep)
    if args.output:
        with open(args.output, "w") as f:
            f.write(f"Measured by `python -m vecsurf bench --cad` ({mi.variant()}, path depth 3, "
                    f"{res}x{res}, {spp} spp, median of {rep} after a warm-up, the three scenes "
                    f"in turns; {machine()}).\n\n")
            _write_table(f, table)
            f.write("\n" + _bullets(lines))
    return 0


FLOOR_SKIP = ("floor of the method: skipped (it builds tools/replay.cpp: run the bench from "
              "a checkout of vecsurf, with cmake and ninja installed)")


def replay_binary() -> Path | None:
    """tools/replay.cpp built in the checkout's build-replay/ (configured and
    built here when missing or older than the plugin's sources), or None
    outside a checkout."""
    import shutil
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    source = root / "tools" / "replay.cpp"
    if not source.is_file() or not shutil.which("cmake") or not shutil.which("ninja"):
        return None
    build = root / "build-replay"
    binary = build / "vecsurf_replay"
    if not (build / "build.ninja").is_file():
        subprocess.run(["cmake", "-S", str(root), "-B", str(build), "-G", "Ninja",
                        "-DCMAKE_BUILD_TYPE=Release", "-DVECSURF_REPLAY=ON",
                        f"-DPython_EXECUTABLE={sys.executable}"],
                       check=True, stdout=subprocess.DEVNULL)
    subprocess.run(["ninja", "-C", str(build), "vecsurf_replay"], check=True,
                   stdout=subprocess.DEVNULL)
    return binary


def parse_replay(text: str) -> dict:
    """The figures of one `vecsurf_replay` run (ms over all its rays)."""
    def number(pattern):
        m = re.search(pattern, text)
        if m is None:
            raise RuntimeError(f"vecsurf bench: vecsurf_replay printed no {pattern!r}:\n{text}")
        return float(m.group(1))
    return {"rays": number(r": (\d+) rays, tree"), "callback": number(r"all rays ([\d.]+) ms"),
            "walk": number(r"the walk alone .* ([\d.]+) ms"),
            "newton": number(r"closed-form Newton .* ([\d.]+) ms"),
            "seeds": number(r"from the iteration's (\d+) seeds")}


def floor_section(repeats: int) -> tuple[list, list]:
    """The vector torus's and sphere's callback against the floor of the method,
    measured by vecsurf_replay on the bench's rays (one thread)."""
    import subprocess

    binary = replay_binary()
    if binary is None:
        print(FLOOR_SKIP)
        return [], [FLOOR_SKIP]
    rows, lines = [], []
    for name in ("torus", "sphere"):
        out = subprocess.run([str(binary), name, str(max(3, repeats))], check=True,
                             capture_output=True, text=True).stdout
        f = parse_replay(out)
        floor = f["walk"] + f["newton"]
        rows.append((f"vector {name} callback / floor of the method (one replay of the "
                     f"bench's rays)", f["callback"] * 1e-3, floor * 1e-3, f["callback"] / floor))
        line = (f"vector {name}: callback {f['callback']:.1f} ms on {f['rays']:.0f} rays; "
                f"floor {floor:.1f} ms = walk alone {f['walk']:.1f} + closed-form Newton "
                f"{f['newton']:.1f} from {f['seeds']:.0f} seeds; ratio {f['callback'] / floor:.2f}, "
                f"iteration (callback - walk) / Newton floor "
                f"{(f['callback'] - f['walk']) / f['newton']:.2f}")
        lines.append(line)
        print(line, flush=True)
    return rows, lines


def run_floor(args) -> int:
    """`bench --floor`: the floor rows alone."""
    rows, lines = floor_section(args.repeats)
    if args.output:
        with open(args.output, "w") as f:
            f.write(f"Measured by `python -m vecsurf bench --floor` ({machine()}).\n\n")
            _write_table(f, rows)
            f.write("\n" + _bullets(lines))
    return 0


def _write_table(f, rows) -> None:
    f.write("| comparison | vectorsurface (s) | alternative (s) | ratio |\n|---|---|---|---|\n")
    for name, ta, tb, r in rows:
        f.write(f"| {name} | {ta:.3f} | {tb:.3f} | {r:.2f} |\n")


def _bullets(lines) -> str:
    return "\n".join(f"- {l[0].upper() + l[1:]}." for l in lines) + "\n"


def run(args) -> int:
    import mitsuba as mi

    if getattr(args, "on_demand", False):
        return run_on_demand(args)
    if getattr(args, "stages", False):
        from vecsurf import stages
        return stages.run(args)
    if getattr(args, "cad", False):
        return run_cad(args)
    if getattr(args, "floor", False):
        return run_floor(args)
    res, spp, rep = args.res, args.spp, args.repeats
    rows, floors = [], []

    def pair(name_a, scene_a, name_b, scene_b, floor_scene=None):
        """Render time of a against b, rendering in turns; with `floor_scene`
        (a with traversal_only) also the walk alone."""
        scenes = [scene_a, scene_b] + ([floor_scene] if floor_scene is not None else [])
        times, _, _ = time_renders(scenes, rep)
        ta, tb = times[:2]
        rows.append((f"{name_a} / {name_b}", ta, tb, ta / tb))
        line = f"{name_a:30s} {ta:7.3f} s   {name_b:34s} {tb:7.3f} s   ratio {ta / tb:5.2f}"
        if floor_scene is not None:
            floors.append((f"{name_a} / {name_b}", times[2], times[2] / tb))
            line += f"   (walk alone {times[2]:.3f} s, ratio {times[2] / tb:.2f})"
        print(line, flush=True)

    def one(shape, **kw):
        return scene_with(shape, res, spp, **kw)

    print(f"vecsurf bench: {mi.variant()}, path depth 3, {res}x{res}, {spp} spp, "
          f"median of {rep}; {machine()}")
    pair("vectorsurface sphere", one(SPHERE), "built-in sphere", one({"type": "sphere"}),
         one(dict(SPHERE, traversal_only=True)))
    pair("vectorsurface torus", one(TORUS), "mesh torus 4096 tris", one(torus_mesh(64, 32)),
         one(dict(TORUS, traversal_only=True)))
    pair("vectorsurface torus", one(TORUS), "mesh torus 1048576 tris", one(torus_mesh(1024, 512)))

    # The teapot, scaled into the same frame as the torus
    fit = {"to_world": mi.ScalarTransform4f().translate([0, 0, -0.6]) @
           mi.ScalarTransform4f().scale(0.4)}
    teapot = {"type": "vectorsurface", "filename": vecsurf.teapot_path(), **fit}
    meshes = []
    for chord in (1e-3, 1e-4):
        mesh = {"type": "vectormesh", "filename": vecsurf.teapot_path(), **fit,
                "chord_error": chord * TEAPOT_DIAGONAL * 0.4}
        ms = tree_stats(mi.load_dict(dict(mesh)))
        meshes.append((chord, int(ms["face_count"]), int(ms["vertex_count"])))
        pair("vectorsurface teapot", one(teapot), f"mesh teapot {meshes[-1][1]} tris", one(mesh))

    # Many tori side by side, seen from (0, -12, 8): one tree for all of them
    for n in (1, 4, 16):
        far = dict(origin=(0, -12, 8), floor=10.0)
        pair(f"{n} vectorsurface tori", one(None, shapes=tori(n, TORUS), **far),
             f"{n} mesh tori 4096 tris", one(None, shapes=tori(n), **far))

    # Trees: build (the first load: the cache shares later ones), memory
    print()
    memory = []
    st = tree_stats(mi.load_dict(dict(TORUS, gamma=2.0**-10 * (1 + 1e-9))))  # its own tree
    memory.append(("torus", st, None))
    st_teapot = tree_stats(mi.load_dict(dict(teapot, gamma=2.0**-10 * (1 + 1e-9))))
    chord, tris, verts = meshes[1]
    memory.append(("teapot", st_teapot, (f"teapot mesh {tris} tris", *mesh_bytes(verts, tris))))
    t16, scene16 = load_time({"type": "scene", **tori(16, dict(TORUS, gamma=2.0**-10 * (1 - 1e-9)))})
    t_shell, shell = load_time(SHELL)
    st_shell = tree_stats(shell)
    memory.append(("exponential shell", st_shell, None))
    # A torus mesh whose mean normal error is under 0.1 degree: about 262 000 triangles
    torus_mesh_pi = mesh_bytes(131_072, 262_144)
    memory[0] = ("torus", memory[0][1], ("torus mesh 262144 tris", *torus_mesh_pi))
    lines = []
    for name, s_, m in memory:
        line = (f"{name} tree: {s_['domains']:.0f} domains, {s_['tree_memory']:.0f} bytes, "
                f"build {s_['build_time']:.3f} s")
        if m is not None:
            line += (f"; {m[0]}: positions + indices {m[1]} bytes (ratio "
                     f"{s_['tree_memory'] / m[1]:.2f}), all Mitsuba keeps {m[2]} bytes")
        lines.append(line)
        print(line)
    lines.append(f"16 tori: load {t16:.2f} s (one tree, shared by "
                 f"{tree_stats(scene16.shapes()[0])['tree_shared_by']:.0f} shapes); "
                 f"exponential shell: load {t_shell:.2f} s")
    print(lines[-1])
    print()
    floor_table, floor_lines = floor_section(rep)
    rows += floor_table
    lines += floor_lines
    print()
    cad_table, cad_lines = cad_section(res, spp, rep)
    rows += cad_table
    lines += cad_lines
    if args.output:
        with open(args.output, "w") as f:
            f.write(f"Measured by `python -m vecsurf bench` ({mi.variant()}, path depth 3, "
                    f"{res}x{res}, {spp} spp, median of {rep} after a warm-up; {machine()}).\n\n")
            _write_table(f, rows)
            f.write("\nThe same renders with `traversal_only` (every ray walks the tree, every "
                    "domain reports no hit: the floor of the walk):\n\n"
                    "| comparison | walk alone (s) | ratio |\n|---|---|---|\n")
            for name, tf, r in floors:
                f.write(f"| {name} | {tf:.3f} | {r:.2f} |\n")
            f.write("\n" + _bullets(lines))
    return 0
