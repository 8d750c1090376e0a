"""Where a frame's time goes, stage by stage: ``python -m vecsurf bench --stages``.

Renders the bench's scenes (the vector sphere against Mitsuba's ``sphere``, the
vector torus against a 4 096-triangle mesh) under Linux ``perf``, attached to
this process, and sorts its samples by where the CPU was:

- the walk of the octree (``TreeTraversal``) and the per-domain iteration with
  its certificates (the rest of the shape's callback), in ``vectorsurface.so``;
- the built-in shape's own callback (``libmitsuba``: ``Sphere``);
- Embree's traversal (``libembree3``: its BVH, and the mesh's triangles);
- the render kernel Dr.Jit compiled (JIT code: the surface interaction, BSDF,
  emitters, sampler and film, fused into one kernel);
- the rest: tracing the kernel each frame (Dr.Jit, Mitsuba, Python), threads.

The vector sphere and the built-in one are the same geometry, so their frames
shade the same paths: a difference in the kernel is the interaction's. Times
are CPU seconds per frame over Dr.Jit's threads (wall time is also shown).
"""

from __future__ import annotations

import os
import shutil
import signal
import statistics
import subprocess
import tempfile
import time

#: Stages in the table's order, with what they hold
STAGES = (
    ("walk", "octree walk (TreeTraversal) and the callback's entry"),
    ("iteration", "per-domain Newton, certificates, searches, evaluations of F"),
    ("shape callback", "the built-in shape's intersection (Sphere)"),
    ("embree", "BVH traversal, triangles"),
    ("kernel", "one JIT kernel: interaction, BSDF, emitters, sampler, film"),
    ("rest", "tracing that kernel each frame, Python, threads, the OS"),
)

FREQUENCY = 1999  # samples per second and thread (odd: no beat with timers)


def stage_of(dso: str, symbol: str) -> str:
    """The stage of one perf sample's shared object and symbol."""
    if dso.startswith("vectorsurface"):
        # The callback's entry (rays out of Embree's packet) counts with the walk
        return "walk" if "TreeTraversal" in symbol or "VectorSurface<" in symbol else "iteration"
    if dso.startswith("libembree"):
        return "embree"
    if dso.startswith("[JIT]") or dso.startswith("[unknown]") or dso.startswith("//anon"):
        return "kernel"
    if dso.startswith("sphere.so") or ("Sphere<" in symbol and "ray_" in symbol):
        return "shape callback"
    return "rest"


def parse_report(text: str) -> dict[str, int]:
    """Samples per stage from ``perf report -F sample,dso,sym -t TAB``."""
    out = {name: 0 for name, _ in STAGES}
    for line in text.splitlines():
        parts = line.split("\t")
        if len(parts) < 3:
            continue
        try:
            count = int(parts[0].strip())
        except ValueError:
            continue
        symbol = parts[2].strip()
        if symbol[:3] in ("[.]", "[k]"):
            symbol = symbol[3:].strip()
        out[stage_of(parts[1].strip(), symbol)] += count
    return out


def perf_binary() -> str:
    perf = shutil.which("perf")
    if perf is None:
        raise SystemExit("bench --stages: needs Linux perf on the PATH (Debian: apt install linux-perf); "
                         "it samples where the CPU is during the renders")
    return perf


def profile(scene, frames: int, perf: str) -> tuple[dict[str, float], float]:
    """CPU seconds per frame in each stage, and the median wall time of a
    frame, over `frames` renders of `scene` (after a warm-up render)."""
    import drjit as dr
    import mitsuba as mi

    def once(seed):
        t0 = time.perf_counter()
        dr.eval(mi.render(scene, seed=seed))
        dr.sync_thread()
        return time.perf_counter() - t0

    once(0)  # traces and compiles the kernel
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        rec = subprocess.Popen([perf, "record", "-q", "-F", str(FREQUENCY), "-p", str(os.getpid()),
                                "-o", data], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(0.5)  # perf attaches to every thread
        if rec.poll() is not None:
            raise SystemExit("bench --stages: perf record failed: " + rec.stderr.read().decode().strip()
                             + " (as root, or with /proc/sys/kernel/perf_event_paranoid <= 1)")
        walls = [once(k + 1) for k in range(frames)]
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
        report = subprocess.run([perf, "report", "-i", data, "--stdio", "-q", "--no-children",
                                 "--sort", "dso,sym", "-F", "sample,dso,sym", "-g", "none", "-t", "\t"],
                                capture_output=True, text=True, check=True).stdout
    samples = parse_report(report)
    # (perf counts CPU time: the half second before the frames, asleep, adds nothing)
    return {k: v / FREQUENCY / frames for k, v in samples.items()}, statistics.median(walls)


def run(args) -> int:
    import mitsuba as mi

    from vecsurf.bench import SPHERE, TORUS, machine, scene_with, torus_mesh

    perf = perf_binary()
    res, spp, frames = args.res, args.spp, args.repeats
    pairs = (("vector sphere", SPHERE, "built-in sphere", {"type": "sphere"}),
             ("vector torus", TORUS, "mesh torus 4096 tris", torus_mesh(64, 32)))
    print(f"vecsurf bench --stages: {mi.variant()}, path depth 3, {res}x{res}, {spp} spp, "
          f"{frames} frames under perf at {FREQUENCY} Hz; {machine()}")
    lines = [f"Measured by `python -m vecsurf bench --stages` ({mi.variant()}, path depth 3, "
             f"{res}x{res}, {spp} spp, {frames} frames; {machine()}). CPU seconds per frame "
             "over Dr.Jit's threads; wall time per frame below.\n"]
    for name_a, a, name_b, b in pairs:
        cost_a, wall_a = profile(scene_with(a, res, spp), frames, perf)
        cost_b, wall_b = profile(scene_with(b, res, spp), frames, perf)
        head = f"| stage | {name_a} (s) | {name_b} (s) | difference (s) | share of the difference |"
        lines += ["", head, "|---|---|---|---|---|"]
        print(f"\n{'stage':16s} {name_a:>16s} {name_b:>22s} {'difference':>11s}  share")
        total_a, total_b = sum(cost_a.values()), sum(cost_b.values())
        gap = total_a - total_b
        for key, what in STAGES:
            d = cost_a[key] - cost_b[key]
            share = d / gap if gap > 0 else float("nan")
            print(f"{key:16s} {cost_a[key]:16.3f} {cost_b[key]:22.3f} {d:11.3f}  {share:5.0%}")
            lines.append(f"| {key}: {what} | {cost_a[key]:.3f} | {cost_b[key]:.3f} | {d:+.3f} | {share:.0%} |")
        print(f"{'all':16s} {total_a:16.3f} {total_b:22.3f} {gap:11.3f}")
        print(f"{'wall per frame':16s} {wall_a:16.3f} {wall_b:22.3f}   ratio {wall_a / wall_b:.2f}")
        lines.append(f"| all (CPU) | {total_a:.3f} | {total_b:.3f} | {gap:+.3f} | |")
        lines.append(f"| wall per frame | {wall_a:.3f} | {wall_b:.3f} | ratio {wall_a / wall_b:.2f} | |")
    if args.output:
        with open(args.output, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0
