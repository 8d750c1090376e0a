"""`python -m vecsurf bench`: render time of vector surfaces against the
alternatives a user would pick, as ratios measured side by side in one run.

- the vector sphere against Mitsuba's built-in analytic `sphere`;
- the vector torus against a triangle mesh of the same torus (64 x 32 quads,
  4 096 triangles);
- the tree's build time and memory at the default gamma, and the memory of a
  mesh with the same normal accuracy.

Times are medians of `--repeats` renders after one warm-up render (which
also compiles and caches Dr.Jit's kernels), all in this one process; the two
scenes of a comparison take turns. The helpers here (scene, timing, tree
statistics, machine) also serve `python -m vecsurf study`.
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import time

import numpy as np

import vecsurf

from vecsurf.truth import SPHERE, TORUS


def torus_mesh(nu: int, nv: int, R: float = 1.0, r: float = 0.35):
    """A torus mesh with nu x nv quads (2 nu nv triangles) and exact normals."""
    import mitsuba as mi

    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0, 2 * np.pi, nv, endpoint=False)
    U, V = np.meshgrid(u, v, indexing="ij")
    P = np.stack([(R + r * np.cos(V)) * np.cos(U), (R + r * np.cos(V)) * np.sin(U),
                  r * np.sin(V)], axis=-1).reshape(-1, 3)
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


def scene_with(shape, res: int, spp: int):
    import mitsuba as mi

    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 3},
        "sensor": {
            "type": "perspective", "fov": 35,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, -4.5, 2.2], target=[0, 0, 0],
                                                       up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": res, "height": res},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "light": {"type": "point", "position": [2, -3, 4], "intensity": {"type": "rgb", "value": 20}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.2}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1.05])
                  @ mi.ScalarTransform4f().scale(5), "bsdf": {"type": "diffuse"}},
        "shape": shape,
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


def run(args) -> int:
    import mitsuba as mi

    res, spp, rep = args.res, args.spp, args.repeats
    rows = []

    def pair(name_a, shape_a, name_b, shape_b):
        sa, sb = scene_with(shape_a, res, spp), scene_with(shape_b, res, spp)
        (ta, tb), _, _ = time_renders([sa, sb], rep)
        rows.append((f"{name_a} / {name_b}", ta, tb, ta / tb))
        print(f"{name_a:28s} {ta:7.3f} s   {name_b:28s} {tb:7.3f} s   ratio {ta / tb:5.2f}")

    print(f"vecsurf bench: {mi.variant()}, path depth 3, {res}x{res}, {spp} spp, "
          f"median of {rep}; {machine()}")
    pair("vectorsurface sphere", SPHERE, "built-in sphere", {"type": "sphere"})
    pair("vectorsurface torus", TORUS, "mesh torus 4096 tris", torus_mesh(64, 32))

    builds = []
    for k in range(3):
        t0 = time.perf_counter()
        torus = mi.load_dict(dict(TORUS))
        builds.append(time.perf_counter() - t0)
    st = tree_stats(torus)
    mem = int(st["tree_memory"])
    # A mesh whose mean normal error is under 0.1 degree needs about 262 000 triangles
    # (float32 positions and normals, uint32 indices, shared vertices)
    mesh_tris = 262_144
    mesh_bytes = (mesh_tris // 2) * 24 + mesh_tris * 12
    print(f"torus tree: build {statistics.median(builds):.3f} s (median of 3 loads), "
          f"{st['domains']:.0f} domains, memory {mem} bytes; mesh of {mesh_tris} triangles "
          f"{mesh_bytes} bytes; ratio {mem / mesh_bytes:.3f}")
    if args.output:
        with open(args.output, "w") as f:
            f.write(f"Measured by `python -m vecsurf bench` ({mi.variant()}, path depth 3, "
                    f"{res}x{res}, {spp} spp, median of {rep} after a warm-up; {machine()}).\n\n")
            f.write("| comparison | vectorsurface (s) | alternative (s) | ratio |\n|---|---|---|---|\n")
            for name, ta, tb, r in rows:
                f.write(f"| {name} | {ta:.3f} | {tb:.3f} | {r:.2f} |\n")
            f.write(f"\nTorus tree at the default gamma: build {statistics.median(builds):.3f} s, "
                    f"{st['domains']:.0f} domains, {mem} bytes; a 262 144-triangle mesh: "
                    f"{mesh_bytes} bytes (ratio {mem / mesh_bytes:.3f}).\n")
    return 0
