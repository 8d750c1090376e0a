"""tools/wavefront.py -- the wavefront route of issue 19, measured.

Upstream Mitsuba (after 3.9.1, PR 1967) traces a shape's
ray_intersect_preliminary through Dr.Jit, so that it runs wavefront-wide. This
script measures what that route could give the vector surface: the walk over
the same wide octree nodes and the per-domain Newton, written as Dr.Jit code
and run as ONE LLVM kernel over the bench scene's rays, against the callback
(`tools/replay.cpp`, one thread) on the same rays.

    .venv/bin/python tools/wavefront.py [--repeats 7] [--threads 1 2]

It builds tools/replay.cpp (build-replay/), runs `vecsurf_replay torus R
--dump FILE` (the callback's, the walk's and the floor's times, then the rays,
the tree and the callback's t per ray), and traces the kernel: a symbolic
loop per ray that pops a small fixed-size stack (Dr.Jit local memory), tests
the eight children of a wide node against the ray in single precision (the
callback's slabs and rounding slack), pushes the ones it enters sorted (the
nearest on top), skips boxes beyond the nearest root so far; at a leaf, in an
inner loop of its own, the piece's seed (the callback's: the ray's stretch in
the piece's box and slab, the centre's linearization and three steps on its
quadratic model) and Newton on the torus's closed form with `newton_floor`'s
residual, quadratic exit and stall rule. A root counts in [0, min(maxt,
nearest)] and inside the domain's box grown by the margin; a shadow ray stops
at its first. NO certificate, no search, no chart: this is the route's floor,
not a port of the certified iteration.

Times: the kernel's compile (the first evaluation, Dr.Jit's codegen and LLVM
backend), then the median of `--repeats` evaluations (dr.eval +
dr.sync_thread; the Python trace of the graph timed apart), at each of
`--threads` Dr.Jit threads; agreement with the callback kind by kind (same hit
or miss; max |dt| over common hits of closest-hit rays: a shadow ray stops at
whichever root it finds first, in either). Beside it, on the same rays, the
kernel's walk alone (every leaf entered, no piece tried), Newton in lanes from
the floor's logged seeds, and the kernel on rays sorted by origin cell and
direction and with one ray in every lane of a packet (what divergence costs).
docs/performance.md, "The wavefront route, measured", has the figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("camera", "bounce from shape", "bounce from floor", "shadow from shape",
         "shadow from floor", "sky from shape", "sky from floor", "below from shape")
MAX_NEWTON_STEPS = 12  # DomainIteration::MaxNewtonSteps
ROUNDING_SLACK = np.float32(1 + 2 * (3 * 5.96046448e-8) / (1 - 3 * 5.96046448e-8))  # TreeTraversal's
EMPTY = -2**31  # an empty child slot
PIECE_FIELDS = 33  # a piece's row in the dump (replay.cpp's dump())


def checkout_bench():
    """The checkout's python/vecsurf/bench.py (its replay build and parser),
    whichever vecsurf is installed."""
    spec = importlib.util.spec_from_file_location("_checkout_bench", ROOT / "python" / "vecsurf" / "bench.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_dump(path: str | Path) -> dict[str, np.ndarray]:
    """The named arrays `vecsurf_replay --dump` wrote."""
    data = Path(path).read_bytes()
    types = {"f4": "<f4", "f8": "<f8", "i4": "<i4", "u1": "u1"}
    out, i = {}, 0
    while i < len(data):
        j = data.index(b"\0", i)
        k = data.index(b"\0", j + 1)
        name, dtype = data[i:j].decode(), data[j + 1:k].decode()
        n = int.from_bytes(data[k + 1:k + 9], "little")
        out[name] = np.frombuffer(data, types[dtype], n, k + 9)
        i = k + 9 + out[name].nbytes
    return out


def run_replay(repeats: int, dump: Path) -> tuple[dict, dict]:
    """The callback's figures (ms over all rays, and ns per ray kind by kind)
    and the dump, from one run of vecsurf_replay."""
    bench = checkout_bench()
    binary = bench.replay_binary()
    if binary is None:
        raise RuntimeError("tools/wavefront.py needs a checkout with cmake and ninja (it builds tools/replay.cpp)")
    text = subprocess.run([str(binary), "torus", str(repeats), "--dump", str(dump)], check=True,
                          capture_output=True, text=True).stdout
    figures = bench.parse_replay(text)
    figures["kinds"] = {m.group(1): float(m.group(2))
                        for m in re.finditer(r"^(\w[\w ]*?)\s+\d+ rays\s+\d+ hits\s+([\d.]+)$", text, re.M)}
    return figures, load_dump(dump)


def tree_depth(child: np.ndarray, root: int) -> int:
    """Levels of wide nodes below and with the root."""
    depth, level = 0, [root]
    while level:
        depth += 1
        kids = child.reshape(-1, 8)[level].ravel()
        level = list(kids[kids >= 0])
    return depth


class Kernel:
    """The walk and Newton as Dr.Jit code over the dumped tree (torus only)."""

    def __init__(self, dump: dict):
        import drjit as dr
        from drjit.llvm import Float, Float64, Int

        self.dr, self.Float, self.Float64, self.Int = dr, Float, Float64, Int
        child = dump["node_child"]
        self.root = int(dump["root"][0])
        # The stack: at most the 7 siblings of each level, and the one popped
        self.stack = 7 * tree_depth(child, self.root) + 1
        self.bound, self.child = self.own(Float, dump["node_bound"]), self.own(Int, child)
        # Each leaf's domain box (grown by the margin) and its piece's row, side by side
        piece = dump["piece"].reshape(-1, PIECE_FIELDS)[dump["leaf_piece"]]
        rows = np.hstack([dump["leaf_box"].reshape(-1, 6), piece])
        self.leaf_fields = 40  # 6 + 33, padded to whole packets of 8
        rows = np.hstack([rows, np.zeros((len(rows), self.leaf_fields - rows.shape[1]))])
        self.leaf = self.own(Float64, rows.ravel())
        dr.eval(self.bound, self.child, self.leaf)
        self.packets = True  # packet gathers (JitFlag.PacketOps) for the node and leaf records
        self.margin, self.scale = (float(x) for x in dump["margin_scale"])

    def own(self, dtype, a: np.ndarray):
        """`a` in memory a Dr.Jit kernel wrote: an array made from a numpy buffer
        may keep the buffer's alignment, and Dr.Jit then turns packet gathers
        from it into plain gathers (it did so in some processes, not others)."""
        dr = self.dr
        out = dr.gather(dtype, dtype(a), dr.arange(self.Int, len(a)))
        dr.eval(out)
        return out

    def rays(self, dump: dict, which: np.ndarray):
        from drjit.llvm import Array3f64, Bool
        F64 = self.Float64
        o, d = dump["ray_o"].reshape(-1, 3)[which], dump["ray_d"].reshape(-1, 3)[which]
        return (Array3f64(F64(o[:, 0]), F64(o[:, 1]), F64(o[:, 2])),
                Array3f64(F64(d[:, 0]), F64(d[:, 1]), F64(d[:, 2])),
                F64(dump["ray_maxt"][which]), Bool(dump["ray_any_hit"][which].astype(bool)))

    def round_up(self, x):
        """The least float >= x (x >= 0), as the walk's bounds want it."""
        dr, Float = self.dr, self.Float
        f = Float(x)
        up = dr.reinterpret_array(Float, dr.reinterpret_array(self.Int, f) + 1)
        return dr.select(self.Float64(f) < x, up, f)

    def newton(self, o, e1, e2, u, v, active):
        """Newton on the torus's closed form from (u, v), newton_floor's
        residual, quadratic exit and stall rule: whether it converged, the
        root, the steps it took."""
        dr, Float64, Int = self.dr, self.Float64, self.Int
        vec = type(o)
        quadratic = 1e-5 * self.scale

        def step(u, v, g_best, worse, it, alive, converged, p):
            su, cu = dr.sincos(u)
            sv, cv = dr.sincos(v)
            rho = 1 + 0.35 * cv
            p = vec(rho * cu, rho * su, 0.35 * sv)
            Fu = vec(-rho * su, rho * cu, 0.0)
            Fv = vec(-0.35 * sv * cu, -0.35 * sv * su, 0.35 * cv)
            w = p - o
            g1, g2 = dr.dot(e1, w), dr.dot(e2, w)
            g = dr.sqrt(g1 * g1 + g2 * g2)
            better = g < 0.9 * g_best
            g_best = dr.select(better, g, g_best)
            worse = dr.select(better, 0, worse + 1)
            j11, j12, j21, j22 = dr.dot(e1, Fu), dr.dot(e1, Fv), dr.dot(e2, Fu), dr.dot(e2, Fv)
            det = j11 * j22 - j12 * j21
            stop = (worse >= 2) | ~(dr.abs(det) > 0)
            du, dv = (j12 * g2 - j22 * g1) / det, (j21 * g1 - j11 * g2) / det
            u = dr.select(stop, u, u + du)
            v = dr.select(stop, v, v + dv)
            done = ~stop & (dr.abs(du) * dr.norm(Fu) + dr.abs(dv) * dr.norm(Fv) <= quadratic)
            converged |= done
            # The root: F by its linearization after the last step (as the iteration takes it)
            p = dr.select(done, p + Fu * du + Fv * dv, p)
            it += 1
            alive = ~stop & ~done & (it < MAX_NEWTON_STEPS)
            return u, v, g_best, worse, it, alive, converged, p

        n = dr.width(u)
        state = (u, v, dr.full(Float64, np.inf, n), dr.zeros(Int, n), dr.zeros(Int, n), active,
                 dr.zeros(dr.mask_t(Float64), n), vec(dr.zeros(Float64, n)))
        _, _, _, _, it, _, converged, p = dr.while_loop(state, lambda *s: s[5], step)
        return converged, p, it

    def newton_floor(self, seed):
        """newton_floor in lanes: Newton from the iteration's logged seeds;
        the roots in range."""
        dr = self.dr
        o, d, e1, e2 = seed[0], seed[1], seed[2], seed[3]
        converged, p, _ = self.newton(o, e1, e2, seed[5], seed[6], dr.full(dr.mask_t(self.Float64), True, dr.width(seed[4])))
        t = dr.dot(p - o, d) / dr.squared_norm(d)
        return dr.select(converged & (t >= 0) & (t <= seed[4]), t, np.inf)

    def seeds(self, dump: dict):
        from drjit.llvm import Array3f64
        F64 = self.Float64
        s = dump["seed"].reshape(-1, 15)
        vecs = [Array3f64(F64(s[:, k]), F64(s[:, k + 1]), F64(s[:, k + 2])) for k in (0, 3, 6, 9)]
        return (*vecs, F64(s[:, 12]), F64(s[:, 13]), F64(s[:, 14]))

    def trace(self, o, d, maxt, any_hit, count: bool = False, pieces: bool = True):
        """t of the nearest root per ray (inf: none); with `count`, also per
        ray the nodes, leaves and Newton steps it took."""
        dr, Float, Float64, Int = self.dr, self.Float, self.Float64, self.Int
        # The ray as the iteration prepares it: 1 / d, the planes through it
        inv_d = 1.0 / d
        inv_dd = 1.0 / dr.squared_norm(d)
        n = d * dr.sqrt(inv_dd)
        sign = dr.select(n.z < 0, -1.0, 1.0)
        a = -1.0 / (sign + n.z)
        b = n.x * n.y * a
        e1 = type(d)(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x)
        e2 = type(d)(b, sign + n.y * n.y * a, -n.y)
        # ... and as the walk sees it, in single precision
        of = [Float(o[k]) for k in range(3)]
        df = [Float(d[k]) for k in range(3)]
        df = [dr.select(x == 0, dr.copysign(Float(1e-30), x), x) for x in df]
        rcp = [1.0 / x for x in df]
        neg = [x < 0 for x in df]  # the box is entered through its hi face along that axis
        from drjit.llvm import ArrayXf, ArrayXi, ArrayXf64

        # (Full-width values: a local written with a width-1 value outside the loop
        # keeps it in one lane only)
        lanes = dr.width(maxt)
        stack_ref = dr.alloc_local(Int, self.stack, dr.full(Int, EMPTY, lanes))
        stack_t = dr.alloc_local(Float, self.stack, dr.zeros(Float, lanes))
        stack_ref[0] = dr.full(Int, self.root, lanes)
        top = dr.full(Int, 1 if self.root != EMPTY else 0, lanes)
        best = dr.full(Float64, np.inf, dr.width(maxt))
        limit = self.round_up(maxt)
        nodes, leaves, steps = Int(0), Int(0), Int(0)

        def walk(top, leaf, nodes, limit, stack_ref, stack_t):
            """Pop until a leaf that begins before `limit`, or the stack is empty."""
            def body(top, leaf, nodes, stack_ref, stack_t):
                active = (top > 0) & (leaf < 0)
                top = dr.select(active, top - 1, top)
                ref, t = stack_ref.read(top, active), stack_t.read(top, active)
                live = active & (t <= limit)  # else it begins beyond the nearest root so far
                leaf = dr.select(live & (ref < 0), -1 - ref, leaf)
                node = live & (ref >= 0)
                if count:
                    nodes += dr.select(node, 1, 0)
                if self.packets:  # the node's 48 bounds and 8 children as packet loads
                    bound = dr.gather(ArrayXf, self.bound, ref, node, shape=(48, lanes))
                    kids = dr.gather(ArrayXi, self.child, ref, node, shape=(8, lanes))
                else:
                    bound = [dr.gather(Float, self.bound, ref * 48 + k, node) for k in range(48)]
                    kids = [dr.gather(Int, self.child, ref * 8 + c, node) for c in range(8)]
                tn, hit, kid = [], [], []
                for c in range(8):
                    lo, hi = Float(0), Float(limit)
                    for k in range(3):
                        b0, b1 = bound[8 * k + c], bound[8 * (3 + k) + c]
                        t0 = (dr.select(neg[k], b1, b0) - of[k]) * rcp[k]
                        t1 = (dr.select(neg[k], b0, b1) - of[k]) * rcp[k]
                        lo, hi = dr.maximum(lo, t0), dr.minimum(hi, t1)
                    tn.append(lo)
                    hit.append(node & (lo <= hi * ROUNDING_SLACK))
                    kid.append(kids[c])
                # Sorted onto the stack, farthest lowest: the nearest is popped next
                pushed = Int(0)
                for c in range(8):
                    rank = Int(0)
                    for j in range(8):
                        if j != c:
                            later = (tn[j] > tn[c]) | ((tn[j] == tn[c]) & (j > c))
                            rank += dr.select(hit[j] & later, 1, 0)
                    slot = top + rank
                    ok = hit[c] & (slot < self.stack)
                    stack_ref.write(kid[c], slot, ok)
                    stack_t.write(tn[c], slot, ok)
                    pushed += dr.select(hit[c], 1, 0)
                top = dr.minimum(top + pushed, self.stack)
                return top, leaf, nodes, stack_ref, stack_t

            return dr.while_loop((top, leaf, nodes, stack_ref, stack_t),
                                 lambda top, leaf, *_: (top > 0) & (leaf < 0), body)

        def piece_root(leaf, best):
            """The root Newton finds on the leaf's piece, or inf."""
            has = leaf >= 0
            if self.packets:
                row = dr.gather(ArrayXf64, self.leaf, leaf, has, shape=(self.leaf_fields, lanes))
            else:
                row = [dr.gather(Float64, self.leaf, leaf * self.leaf_fields + k, has)
                       for k in range(self.leaf_fields)]

            def field(k):
                return row[k]

            def vec(k):
                return type(d)(field(k), field(k + 1), field(k + 2))

            box_lo, box_hi = vec(0), vec(3)
            u0, u1, v0, v1 = field(6), field(7), field(8), field(9)
            pc, fu, fv, fuu, fuv, fvv = (vec(10 + 3 * k) for k in range(6))
            n0, h0, h1 = vec(28), field(31), field(32)
            aabb_lo, aabb_hi = vec(33), vec(36)
            tmax = dr.minimum(maxt, best)

            def clip(lo, hi, ta, tb):
                for k in range(3):
                    t0, t1 = (lo[k] - o[k]) * inv_d[k], (hi[k] - o[k]) * inv_d[k]
                    flip = inv_d[k] < 0
                    tnear, tfar = dr.select(flip, t1, t0), dr.select(flip, t0, t1)
                    ta = dr.select(tnear > ta, tnear, ta)
                    tb = dr.select(tfar < tb, tfar, tb)
                return ta, tb

            def slab(pa, pb, grow):
                ho, hd = dr.dot(o, n0), dr.dot(d, n0)
                t0, t1 = (h0 - grow - ho) / hd, (h1 + grow - ho) / hd
                flat = hd == 0
                pa = dr.select(flat, pa, dr.maximum(pa, dr.minimum(t0, t1)))
                pb = dr.select(flat, pb, dr.minimum(pb, dr.maximum(t0, t1)))
                inside = dr.select(flat, (ho >= h0 - grow) & (ho <= h1 + grow), pa <= pb)
                return pa, pb, inside

            ta, tb = clip(box_lo, box_hi, Float64(0), tmax)
            pa, pb = clip(aabb_lo, aabb_hi, ta, tb)
            _, _, inside = slab(pa, pb, 0.0)
            go = has & (pa <= pb) & inside
            m = self.margin
            pa, pb = clip(aabb_lo - m, aabb_hi + m, ta, tb)
            pa, pb, _ = slab(pa, pb, m)
            # The seed: the linearization at the centre, then three steps on the quadratic model
            q = o + d * (0.5 * (pa + pb)) - pc
            ga, gb, gd = dr.dot(fu, fu), dr.dot(fu, fv), dr.dot(fv, fv)
            gdet = ga * gd - gb * gb
            x, y = dr.dot(q, fu), dr.dot(q, fv)
            regular = dr.abs(gdet) > 0
            du = dr.select(regular, (gd * x - gb * y) / gdet, 0.0)
            dv = dr.select(regular, (ga * y - gb * x) / gdet, 0.0)
            w = pc - o
            model = [(dr.dot(e, w), dr.dot(e, fu), dr.dot(e, fv), dr.dot(e, fuu), dr.dot(e, fuv), dr.dot(e, fvv))
                     for e in (e1, e2)]
            hu, hv = u1 - u0, v1 - v0
            for _ in range(3):
                g, ju, jv = [], [], []
                for a0, au, av, auu, auv, avv in model:
                    g.append(a0 + au * du + av * dv + 0.5 * (auu * du * du + avv * dv * dv) + auv * du * dv)
                    ju.append(au + auu * du + auv * dv)
                    jv.append(av + auv * du + avv * dv)
                det = ju[0] * jv[1] - jv[0] * ju[1]
                ok = dr.abs(det) > 0
                du = dr.select(ok, dr.clip(du - (jv[1] * g[0] - jv[0] * g[1]) / det, -hu, hu), du)
                dv = dr.select(ok, dr.clip(dv - (ju[0] * g[1] - ju[1] * g[0]) / det, -hv, hv), dv)
            u = dr.clip(0.5 * (u0 + u1) + du, u0, u1)
            v = dr.clip(0.5 * (v0 + v1) + dv, v0, v1)

            converged, p, it = self.newton(o, e1, e2, u, v, go)
            t = dr.dot(p - o, d) * inv_dd
            inside = dr.all((p >= box_lo) & (p <= box_hi))
            found = go & converged & (t >= 0) & (t <= tmax) & inside
            return dr.select(found, t, np.inf), it

        def body(top, best, limit, nodes, leaves, steps, stack_ref, stack_t):
            top, leaf, nodes, stack_ref, stack_t = walk(top, Int(-1), nodes, limit, stack_ref, stack_t)
            if not pieces:  # the walk alone: every leaf entered, no piece tried (counted, to keep the work)
                leaves += dr.select(leaf >= 0, 1, 0)
                return top, best, limit, nodes, leaves, steps, stack_ref, stack_t
            t, it = piece_root(leaf, best)
            if count:
                leaves += dr.select(leaf >= 0, 1, 0)
                steps += it
            better = t < best
            best = dr.select(better, t, best)
            limit = dr.select(better, dr.minimum(limit, self.round_up(t)), limit)
            top = dr.select(better & any_hit, 0, top)  # a shadow ray: the first root answers
            return top, best, limit, nodes, leaves, steps, stack_ref, stack_t

        state = dr.while_loop((top, best, limit, nodes, leaves, steps, stack_ref, stack_t),
                              lambda top, *_: top > 0, body)
        return state[1], state[3:6]


def agreement(t_kernel: np.ndarray, t_callback: np.ndarray, any_hit: np.ndarray, kind: np.ndarray,
              tolerance: float = 1e-6) -> dict:
    """Per kind and over all rays: rays, those hit by one and missed by the other,
    the closest-hit rays both hit, those of them more than `tolerance` apart
    (another root: the kernel has no certificate), and the largest |dt| over
    the rest (nan: none). A shadow ray stops at whichever root it finds first."""
    out = {}
    for k, name in list(enumerate(KINDS)) + [(None, "all rays")]:
        sel = np.ones_like(kind, bool) if k is None else kind == k
        hk, hc = np.isfinite(t_kernel[sel]), np.isfinite(t_callback[sel])
        both = hk & hc & ~any_hit[sel]
        dt = np.abs(t_kernel[sel][both] - t_callback[sel][both])
        near = dt[dt <= tolerance]
        out[name] = (int(sel.sum()), int((hk != hc).sum()), int(both.sum()),
                     int((dt > tolerance).sum()), float(near.max()) if near.size else float("nan"))
    return out


def coherent_order(dump: dict, order: np.ndarray) -> np.ndarray:
    """`order` (kind by kind) sorted within each kind by the cell of the ray's
    origin (a Morton code, 64 per axis), then its direction (16 per axis): what
    a wavefront renderer that sorts its rays would hand the kernel."""
    o, d = dump["ray_o"].reshape(-1, 3), dump["ray_d"].reshape(-1, 3)

    def morton(q, bits):
        code = np.zeros(len(q), np.int64)
        for b in range(bits):
            for a in range(3):
                code |= ((q[:, a] >> b) & 1).astype(np.int64) << (3 * b + a)
        return code

    lo, hi = o.min(0), o.max(0)
    cell = morton(((o - lo) / (hi - lo + 1e-12) * 63.999).astype(np.int64), 6)
    octant = morton(((d / np.linalg.norm(d, axis=1)[:, None] + 1) * 7.999).astype(np.int64), 4)
    key = (cell << 12) | octant
    return order[np.lexsort((key[order], dump["ray_kind"][order]))]


def measure(dr, graph, repeats: int) -> dict:
    """The first evaluation of `graph()` (which compiles its kernel), then the
    median of `repeats` evaluations; the result of the first."""
    traces, runs, first, result = [], [], None, None
    for r in range(repeats + 1):
        dr.kernel_history_clear()
        t0 = time.perf_counter()
        out = graph()
        t1 = time.perf_counter()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.eval(out)
            dr.sync_thread()
            t2 = time.perf_counter()
            history = [h for h in dr.kernel_history() if h["type"] == dr.KernelType.JIT]
        if r == 0:
            first = {"wall": t2 - t1, "backend": sum(h["backend_time"] for h in history) * 1e-3,
                     "disk": any(h.get("cache_disk", False) for h in history),
                     "ops": sum(h.get("operation_count", 0) for h in history)}
            result = out.numpy()
        else:
            traces.append(t1 - t0)
            runs.append(t2 - t1)
    return {"first": first, "trace": statistics.median(traces), "run": statistics.median(runs), "out": result}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dump", help="use this dump (from `vecsurf_replay torus R --dump FILE`) instead of running the replay")
    args = ap.parse_args(argv)

    import drjit as dr

    with tempfile.TemporaryDirectory() as tmp:
        if args.dump:
            figures, dump = None, load_dump(args.dump)
        else:
            figures, dump = run_replay(max(3, args.repeats), Path(tmp) / "torus.bin")
    n = len(dump["ray_maxt"])
    kind, any_hit, t_cb = dump["ray_kind"], dump["ray_any_hit"].astype(bool), dump["callback_t"]
    # Kind after kind (as the replay and a wavefront renderer take them), each in the order traced
    order = np.argsort(kind, kind="stable")
    kernel = Kernel(dump)
    print(f"torus: {n} rays, {len(dump['node_child']) // 8} wide nodes, stack of {kernel.stack}")
    if figures:
        print(f"callback (vecsurf_replay, one thread): {figures['callback'] / n * 1e6:.1f} ns per ray "
              f"({figures['callback']:.1f} ms); walk alone {figures['walk'] / n * 1e6:.1f}; floor (walk alone + "
              f"closed-form Newton from {figures['seeds']:.0f} seeds) {(figures['walk'] + figures['newton']) / n * 1e6:.1f}")
    rays = kernel.rays(dump, order)
    seeds = kernel.seeds(dump)
    dr.eval(rays, seeds)
    results = {}
    for threads in args.threads:
        dr.set_thread_count(threads)
        results[threads] = m = measure(dr, lambda: kernel.trace(*rays)[0], args.repeats)
        walk = measure(dr, lambda: kernel.trace(*rays, pieces=False)[1][1], args.repeats)
        newton = measure(dr, lambda: kernel.newton_floor(seeds), args.repeats)
        f = m["first"]
        print(f"wavefront kernel, {threads} thread(s): {m['run'] / n * 1e9:.1f} ns per ray ({m['run'] * 1e3:.1f} ms, "
              f"median of {args.repeats}); the walk alone {walk['run'] / n * 1e9:.1f}; Newton from the seeds "
              f"{newton['run'] / n * 1e9:.1f}; Python trace {m['trace'] * 1e3:.1f} ms; first evaluation "
              f"{f['wall']:.2f} s (LLVM {f['backend']:.2f} s{', from the disk cache' if f['disk'] else ''}; "
              f"{f['ops']} IR operations)", flush=True)
    # How much of it is the lanes' divergence: the same kernel on rays sorted
    # by where they start and go, and on packets that hold one ray in every lane
    dr.set_thread_count(args.threads[0])
    lanes = 16 if "avx512f" in Path("/proc/cpuinfo").read_text() else 8  # Dr.Jit's LLVM packet width
    for name, which in (("sorted by origin cell and direction", coherent_order(dump, order)),
                        (f"one ray in all {lanes} lanes of a packet", np.repeat(order[::lanes], lanes))):
        r = kernel.rays(dump, which)
        dr.eval(r)
        m = measure(dr, lambda: kernel.trace(*r)[0], args.repeats)
        w = measure(dr, lambda: kernel.trace(*r, pieces=False)[1][1], args.repeats)
        print(f"  rays {name}, {args.threads[0]} thread(s): {m['run'] / len(which) * 1e9:.1f} ns per ray, "
              f"the walk alone {w['run'] / len(which) * 1e9:.1f}", flush=True)
    t_k = np.empty(n)
    t_k[order] = results[args.threads[0]]["out"]
    print("agreement with the callback: rays, hit by one only, closest hits in both, of them another root "
          "(|dt| > 1e-6), max |dt| over the rest")
    for name, (count, differ, both, other, dt) in agreement(t_k, t_cb, any_hit, kind).items():
        print(f"  {name:18s} {count:7d} {differ:5d} {both:6d} {other:4d} {dt:9.2e}")
    # What the lanes did (a kernel of its own, with counters)
    _, (nodes, leaves, steps) = kernel.trace(*rays, count=True)
    nodes, leaves, steps = nodes.numpy(), leaves.numpy(), steps.numpy()
    print(f"per ray: {nodes.mean():.2f} wide nodes, {leaves.mean():.3f} leaves, {steps.mean():.3f} Newton steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
