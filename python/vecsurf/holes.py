"""The hole hunt: random rays against a vector surface and against a fine mesh
of the same formulas made by an independent evaluator (numpy, `truth.Parametric`),
each mesh hit polished by Newton on F in float64.

A *hole* is a ray that the truth hits firmly (|cos| >= COS_FIRM at the hit) and
that the shape misses, or hits farther than the truth by more than FAR_TOL of
the bounding box's diagonal (a farther root: the wrong sheet). A hit *off the
surface* is one whose point lies farther than FAR_TOL of the diagonal from F.

CAD parts (the test parts of `cad_parts`, with the cad extra) are hunted
against Open CASCADE's own mesh of them instead (`hunt_part`).

With `spawned` the rays start on the surface, as Mitsuba spawns bounces and
shadow rays (`spawn_ray` from the shape's own hits), in random directions to
either side, a third of them within 15 degrees of the tangent plane. The truth
is then the mesh's first crossing beyond SPAWN_SKIP of the diagonal (nearer,
the mesh meets its own chords); a hit of the shape nearer than ACNE of the
diagonal at the (u, v) the ray was spawned from (within 1e-3 of the ranges)
is acne, counted with the holes. (Nearer hits elsewhere are real: at Dini's
cuspidal edge two sheets lie 1e-4 apart.)

`python -m vecsurf holes` runs the whole catalog (`--rays`, `--only NAME`,
`--parts` for the CAD parts alone, `--random N` for random smooth surfaces);
the tests run a subset.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .truth import Parametric, distance_to_surface, polish_hits, random_rays

COS_FIRM = 0.05
FAR_TOL = 1e-4
SPAWN_SKIP = 1e-3
ACNE = 1e-6

# A catalog of classic surfaces, chosen for what breaks ray tracers: pinch
# points and crossing sheets (immersions), cusps and cuspidal edges, apices
# and poles, derivatives that grow toward one end, minimal and one-sided
# surfaces. Each is a vectorsurface dict without a BSDF.
CATALOG: dict[str, dict] = {
    "bohemian_dome": dict(x="a*cos(u)", y="b*cos(v) + a*sin(u)", z="sin(v)", a=0.5, b=1.5,
                          u_max="2*pi", v_max="2*pi"),
    "random_issue17": dict(x="1.041*sin(2*u)*sin(3*v)", y="-0.726*exp(-0.156*cos(u))*sin(3*v)",
                           z="-0.699*sin(2*u)*sin(3*v) + 0.941*sin(u)*cos(2*v) + 0.202*cos(2*u)*cos(2*v)",
                           u_min=-1.0, u_max=1.0, v_max="pi"),
    "whitney_umbrella": dict(x="u*v", y="u", z="v^2", u_min=-1.0, u_max=1.0, v_min=-1.0, v_max=1.0),
    "cross_cap": dict(x="cos(u)*sin(2*v)", y="sin(u)*sin(2*v)", z="cos(v)^2 - cos(u)^2*sin(v)^2",
                      u_max="2*pi", v_max="pi/2"),
    "roman_surface": dict(x="sin(2*u)*cos(v)^2", y="sin(u)*sin(2*v)", z="cos(u)*sin(2*v)",
                          u_max="pi", v_min="-pi/2", v_max="pi/2"),
    "klein_figure8": dict(x="(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*cos(u)",
                          y="(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*sin(u)",
                          z="sin(u/2)*sin(v) + cos(u/2)*sin(2*v)", a=2.0,
                          u_max="2*pi", v_max="2*pi"),
    "klein_bottle": dict(x="(2.5 - 1.5*cos(v))*cos(u)", y="(2.5 - 1.5*cos(v))*sin(u)",
                         z="-2.5*sin(v)", u_max="2*pi", v_max="pi"),
    "mobius": dict(x="(1 + 0.5*v*cos(u/2))*cos(u)", y="(1 + 0.5*v*cos(u/2))*sin(u)",
                   z="0.5*v*sin(u/2)", u_max="2*pi", v_min=-0.6, v_max=0.6),
    "cone": dict(x="v*cos(u)", y="v*sin(u)", z="v", u_max="2*pi", v_min=0.0, v_max=1.0),
    "double_cone": dict(x="v*cos(u)", y="v*sin(u)", z="0.7*v", u_max="2*pi", v_min=-1.0, v_max=1.0),
    "sphere": dict(x="sin(u)*cos(v)", y="sin(u)*sin(v)", z="cos(u)", u_max="pi", v_max="2*pi"),
    "horn_torus": dict(x="(1 + cos(v))*cos(u)", y="(1 + cos(v))*sin(u)", z="sin(v)",
                       u_max="2*pi", v_max="2*pi"),
    "spindle_torus": dict(x="(0.6 + cos(v))*cos(u)", y="(0.6 + cos(v))*sin(u)", z="sin(v)",
                          u_max="2*pi", v_max="2*pi"),
    "enneper": dict(x="u - u^3/3 + u*v^2", y="v - v^3/3 + v*u^2", z="u^2 - v^2",
                    u_min=-2.0, u_max=2.0, v_min=-2.0, v_max=2.0),
    "helicoid": dict(x="v*cos(u)", y="v*sin(u)", z="0.3*u", u_min="-pi", u_max="pi",
                     v_min=-1.0, v_max=1.0),
    "catenoid": dict(x="cosh(v)*cos(u)", y="cosh(v)*sin(u)", z="v", u_max="2*pi",
                     v_min=-1.0, v_max=1.0),
    "scherk": dict(x="u", y="v", z="log(cos(v)/cos(u))", u_min=-1.4, u_max=1.4, v_min=-1.4, v_max=1.4),
    "seashell": dict(x="2*(1 - exp(u/(6*pi)))*cos(u)*cos(v/2)^2",
                     y="2*(exp(u/(6*pi)) - 1)*sin(u)*cos(v/2)^2",
                     z="1 - exp(u/(3*pi)) - sin(v) + exp(u/(6*pi))*sin(v)",
                     u_max="6*pi", v_max="2*pi"),
    "dini": dict(x="cos(u)*sin(v)", y="sin(u)*sin(v)", z="cos(v) + log(tan(v/2)) + 0.2*u",
                 u_max="4*pi", v_min=0.1, v_max=2.0),
    "pseudosphere": dict(x="cos(u)/cosh(v)", y="sin(u)/cosh(v)", z="v - tanh(v)",
                         u_max="2*pi", v_min=-2.5, v_max=2.5),
    "cuspidal_edge": dict(x="u^2", y="u^3", z="v", u_min=-1.0, u_max=1.0, v_min=-1.0, v_max=1.0),
    "monkey_saddle": dict(x="u", y="v", z="u^3 - 3*u*v^2", u_min=-1.0, u_max=1.0, v_min=-1.0, v_max=1.0),
}


class PatchSet:
    """Bezier patches of a BPT file (`bezier.h` says the layout), read and
    evaluated by numpy: F, F_u, F_v by the Bernstein basis, independent of
    the plugin. Patch k's (u, v) are [0, 1]^2."""

    def __init__(self, path: str):
        tok = open(path).read().split()
        count, pos, self.patches = int(tok[0]), 1, []
        for _ in range(count):
            m, n = int(tok[pos]), int(tok[pos + 1])
            pos += 2
            k = (m + 1) * (n + 1)
            P = np.array(tok[pos:pos + 3 * k], float).reshape(n + 1, m + 1, 3)  # [j][i]: a row runs along u
            pos += 3 * k
            self.patches.append(P.transpose(1, 0, 2))  # [i along u][j along v]

    @staticmethod
    def _basis(n, t):
        from math import comb
        t = np.asarray(t, float)[..., None]
        i = np.arange(n + 1)
        c = np.array([comb(n, k) for k in i], float)
        b = c * t ** i * (1 - t) ** (n - i)
        # B' = n (B_{i-1}^{n-1} - B_i^{n-1})
        if n == 0:
            return b, np.zeros_like(b)
        c1 = np.array([comb(n - 1, k) for k in range(n)], float)
        j = np.arange(n)
        b1 = c1 * t ** j * (1 - t) ** (n - 1 - j)
        pad = np.zeros(b1.shape[:-1] + (1,))
        d = n * (np.concatenate([pad, b1], -1) - np.concatenate([b1, pad], -1))
        return b, d

    def derivatives(self, k, u, v):
        P = self.patches[k]
        bu, du = self._basis(P.shape[0] - 1, u)
        bv, dv = self._basis(P.shape[1] - 1, v)
        F = np.einsum("...i,...j,ijc->...c", bu, bv, P)
        Fu = np.einsum("...i,...j,ijc->...c", du, bv, P)
        Fv = np.einsum("...i,...j,ijc->...c", bu, dv, P)
        return F, Fu, Fv


def _teapot() -> str:
    from . import teapot_path
    return teapot_path()


#: Patch sets: Newell's teapot (32 bicubic patches, the lid's and the body's
#: rows collapsed to points, the spout and the handle crossing the body).
PATCH_CATALOG = {"teapot": _teapot}


@dataclass
class HuntResult:
    name: str
    rays: int
    firm: int = 0
    holes: int = 0
    misses: int = 0
    farther: int = 0
    off_surface: int = 0
    acne: int = 0
    tree_mb: float = 0.0
    load_seconds: float = 0.0
    worst: list = field(default_factory=list)  # (o, d, true t, shape's t) of some holes

    def row(self) -> str:
        return (f"{self.name:18s} tree {self.tree_mb:6.2f} MB  load {self.load_seconds:6.2f} s  "
                f"rays {self.rays:6d}  firm {self.firm:6d}  holes {self.holes:4d} "
                f"(misses {self.misses}, farther {self.farther}, acne {self.acne})  off-surface {self.off_surface}")


def _mesh(surface: Parametric, n: int):
    """An n x n grid mesh of F, texcoords the normalised (u, v)."""
    import mitsuba as mi

    (u0, u1), (v0, v1) = surface.u_range, surface.v_range
    s = np.linspace(0, 1, n + 1)
    uu, vv = np.meshgrid(s, s, indexing="ij")
    P = surface(u0 + uu * (u1 - u0), v0 + vv * (v1 - v0)).reshape(-1, 3)
    idx = np.arange((n + 1) * (n + 1)).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = mi.Mesh("truth", P.shape[0], F.shape[0], has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(P.astype(np.float32).ravel())
    params["faces"] = mi.UInt(F.astype(np.uint32).ravel())
    params["vertex_texcoords"] = mi.Float(np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32).ravel())
    params.update()
    return mesh, P


def _patch_mesh(ps: PatchSet, n: int):
    import mitsuba as mi

    s = np.linspace(0, 1, n + 1)
    uu, vv = np.meshgrid(s, s, indexing="ij")
    idx = np.arange((n + 1) * (n + 1)).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F1 = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    Ps, Fs = [], []
    for k in range(len(ps.patches)):
        Ps.append(ps.derivatives(k, uu.ravel(), vv.ravel())[0])
        Fs.append(F1 + k * (n + 1) ** 2)
    P, F = np.concatenate(Ps), np.concatenate(Fs)
    mesh = mi.Mesh("truth", P.shape[0], F.shape[0], has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(P.astype(np.float32).ravel())
    params["faces"] = mi.UInt(F.astype(np.uint32).ravel())
    uv = np.tile(np.stack([uu.ravel(), vv.ravel()], 1), (len(ps.patches), 1))
    params["vertex_texcoords"] = mi.Float(uv.astype(np.float32).ravel())
    params.update()
    return mesh, P, 2 * n * n


def hunt_patches(name: str, path: str, rays: int = 30_000, mesh_res: int = 300, seed: int = 0,
                 keep: int = 5, spawned: bool = False) -> HuntResult:
    """The hunt on a Bezier patch file: each mesh hit polished by Newton on
    its own patch, each hit of the shape checked to lie on the patch it names
    (`spawned`: as in hunt)."""
    import drjit as dr
    import mitsuba as mi

    from .bench import tree_stats
    from .truth import mi_rays

    ps = PatchSet(path)
    mesh, P, per_patch = _patch_mesh(ps, mesh_res)
    lo, hi = P.min(0), P.max(0)
    diag = float(np.linalg.norm(hi - lo))
    res = HuntResult(name, rays)
    t0 = time.perf_counter()
    scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": path}})
    res.load_seconds = time.perf_counter() - t0
    res.tree_mb = tree_stats(scene.shapes()[0]).get("tree_memory", 0.0) / 2**20
    mesh_scene = mi.load_dict({"type": "scene", "m": mesh})
    rng = np.random.default_rng(seed)
    o, d = random_rays(rays, lo, hi, rng)
    skip = 0.0
    if spawned:
        o, d, uv0, _, spawned_hits = spawn_from_hits(scene, o, d, rng, traced=True)
        rays = res.rays = len(o)
        skip = SPAWN_SKIP * diag
    len_d = np.linalg.norm(d.astype(np.float64), axis=1)
    o_mesh = (o.astype(np.float64) + (skip / len_d)[:, None] * d).astype(np.float32)
    si = mesh_scene.ray_intersect(mi_rays(o_mesh, d))
    dr.eval(si.t, si.uv, si.prim_index)
    mv = np.array(si.is_valid())
    mt = np.array(si.t, np.float64) + skip / len_d
    uv = np.stack([np.array(si.uv[0], np.float64), np.array(si.uv[1], np.float64)], 1)
    patch = np.array(si.prim_index) // per_patch
    # Newton on F(u, v) - o - t d = 0 per patch, in float64
    od, dd = o.astype(np.float64), d.astype(np.float64)
    u, v, t = uv[:, 0].copy(), uv[:, 1].copy(), np.where(mv, mt, 0.0)
    for _ in range(8):
        F = np.zeros((rays, 3)); Fu = np.zeros((rays, 3)); Fv = np.zeros((rays, 3))
        for k in np.unique(patch[mv]):
            sel = mv & (patch == k)
            F[sel], Fu[sel], Fv[sel] = ps.derivatives(int(k), u[sel], v[sel])
        g = F - od - t[:, None] * dd
        J = np.stack([Fu, Fv, -dd], axis=2)
        ok = mv & (np.abs(np.linalg.det(J)) > 1e-300)
        J[~ok] = np.eye(3)
        step = np.linalg.solve(J, np.where(ok[:, None], g, 0)[..., None])[..., 0]
        u, v, t = np.clip(u - step[:, 0], 0, 1), np.clip(v - step[:, 1], 0, 1), t - step[:, 2]
    F = np.zeros((rays, 3)); N = np.zeros((rays, 3))
    for k in np.unique(patch[mv]):
        sel = mv & (patch == k)
        F[sel], Fu, Fv = ps.derivatives(int(k), u[sel], v[sel])
        N[sel] = np.cross(Fu, Fv)
    good = mv & (np.linalg.norm(F - od - t[:, None] * dd, axis=1) < 1e-9 * diag) & (t > 0)
    tt = np.where(good, t, np.where(mv, mt, np.inf))
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    cos = np.abs(np.sum(dd * N, axis=1))
    firm = good & (cos >= COS_FIRM)
    if spawned:
        sv, st, sp, suv, prim = spawned_hits
        firm &= ~(sv & (st * len_d < skip))
        acne = sv & (st * len_d < ACNE * diag) & _at(suv, uv0)
    else:
        si2 = scene.ray_intersect(mi_rays(o, d))
        dr.eval(si2.t, si2.p, si2.uv, si2.prim_index)
        sv, st = np.array(si2.is_valid()), np.array(si2.t, np.float64)
        sp = np.stack([np.array(si2.p[i], np.float64) for i in range(3)], 1)
        suv = np.stack([np.array(si2.uv[i], np.float64) for i in range(2)], axis=1)
        prim = np.array(si2.prim_index)
        acne = np.zeros_like(sv)
    miss = firm & ~sv
    far = firm & sv & (st > tt + FAR_TOL * diag)
    res.firm, res.misses, res.farther = int(firm.sum()), int(miss.sum()), int(far.sum())
    res.acne = int(acne.sum())
    res.holes = res.misses + res.farther + res.acne
    # every hit of the shape on its patch: (prim_index, uv) name the patch and
    # its (u, v) as the figure encodes them; Gauss-Newton from there to F
    k = prim.astype(np.int64)
    su = suv[:, 0] * len(ps.patches) - k
    svv = suv[:, 1]
    dist = np.zeros(rays)
    for kk in np.unique(k[sv]):
        sel = sv & (k == kk)
        u, v, p = np.clip(su[sel], 0, 1), np.clip(svv[sel], 0, 1), sp[sel]
        for _ in range(6):
            F, Fu, Fv = ps.derivatives(int(kk), u, v)
            r = F - p
            a, b, c = np.sum(Fu * Fu, 1), np.sum(Fu * Fv, 1), np.sum(Fv * Fv, 1)
            gu, gv = np.sum(Fu * r, 1), np.sum(Fv * r, 1)
            det = np.where(np.abs(a * c - b * b) > 1e-300, a * c - b * b, 1.0)
            u, v = np.clip(u - (c * gu - b * gv) / det, 0, 1), np.clip(v - (a * gv - b * gu) / det, 0, 1)
        dist[sel] = np.linalg.norm(ps.derivatives(int(kk), u, v)[0] - p, axis=1)
    off = sv & ~(dist <= FAR_TOL * diag)
    res.off_surface = int(np.count_nonzero(off))
    bad = np.flatnonzero(miss | far | off | acne)[:keep]
    res.worst = [(o[i].tolist(), d[i].tolist(), float(tt[i]), float(st[i]) if sv[i] else None)
                 for i in bad]
    return res


def spawn_from_hits(scene, o, d, rng, traced=False):
    """Rays spawned from the hits of (o, d) on `scene` (Mitsuba's spawn_ray):
    their origins and directions (float32), the hits' uv and the side each
    leaves to (+1: the normal's), for the rays that hit. With `traced`, also
    what the spawned rays hit, (valid, t, p, uv, prim_index), traced in the
    same kernel as the first hits, as a frame traces a path (each packet
    lane's spawned ray meets the hit it starts from: OriginLanes)."""
    import drjit as dr
    import mitsuba as mi

    from .truth import mi_rays

    si = scene.ray_intersect(mi_rays(np.asarray(o, np.float32), np.asarray(d, np.float32)))
    n = np.stack([np.array(si.n[i], dtype=np.float64) for i in range(3)], axis=1)
    keep = np.array(si.is_valid()) & np.all(np.isfinite(n), axis=1)
    k = len(o)
    side = np.cross(n, rng.normal(size=(k, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True) + 1e-300
    shallow = rng.random(k) < 1 / 3
    elevation = np.radians(np.where(shallow, rng.uniform(0.5, 15, k), rng.uniform(15, 90, k)))
    sign = rng.choice([-1.0, 1.0], k)
    w = np.cos(elevation)[:, None] * side + (sign * np.sin(elevation))[:, None] * n
    ray = si.spawn_ray(mi.Vector3f(*[mi.Float(w[:, i].astype(np.float32)) for i in range(3)]))
    if traced:
        si2 = scene.ray_intersect(ray)
        dr.eval(ray.o, ray.d, si.uv, si2.t, si2.p, si2.uv, si2.prim_index)
    else:
        dr.eval(ray.o, ray.d, si.uv)
    vec = lambda x, k: np.stack([np.array(x[i], dtype=np.float64) for i in range(k)], axis=1)  # noqa: E731
    o2, d2 = vec(ray.o, 3).astype(np.float32), vec(ray.d, 3).astype(np.float32)
    uv = vec(si.uv, 2)
    out = (o2[keep], d2[keep], uv[keep], sign[keep])
    if not traced:
        return out
    hits = (np.array(si2.is_valid())[keep], np.array(si2.t, np.float64)[keep], vec(si2.p, 3)[keep],
            vec(si2.uv, 2)[keep], np.array(si2.prim_index)[keep])
    return out + (hits,)


def _at(uv, uv0, tol=1e-3):
    """uv within tol of uv0 (coordinates in [0, 1], either way round)."""
    g = np.abs(uv - uv0)
    return np.all(np.minimum(g, 1 - g) <= tol, axis=1)


def hunt(name: str, shape: dict, rays: int = 30_000, mesh_res: int = 1000, seed: int = 0,
         keep: int = 5, spawned: bool = False) -> HuntResult:
    """Random rays against `shape` (a vectorsurface dict) and its truth; with
    `spawned`, rays spawned from the shape's hits of them (module docstring)."""
    import mitsuba as mi

    from .truth import trace

    surface = Parametric(shape)
    mesh, P = _mesh(surface, mesh_res)
    lo, hi = P.min(0), P.max(0)
    diag = float(np.linalg.norm(hi - lo))
    res = HuntResult(name, rays)
    t0 = time.perf_counter()
    scene = mi.load_dict({"type": "scene", "s": dict(shape, type="vectorsurface")})
    res.load_seconds = time.perf_counter() - t0
    from .bench import tree_stats
    res.tree_mb = tree_stats(scene.shapes()[0]).get("tree_memory", 0.0) / 2**20
    mesh_scene = mi.load_dict({"type": "scene", "m": mesh})
    rng = np.random.default_rng(seed)
    o, d = random_rays(rays, lo, hi, rng)
    skip = 0.0
    if spawned:
        o, d, uv0, _, spawned_hits = spawn_from_hits(scene, o, d, rng, traced=True)
        res.rays = len(o)
        skip = SPAWN_SKIP * diag
    len_d = np.linalg.norm(d.astype(np.float64), axis=1)  # (t is in units of d)
    o_mesh = (o.astype(np.float64) + (skip / len_d)[:, None] * d).astype(np.float32)
    mv, mt, _, _, muv = trace(mesh_scene, o_mesh, d)
    mt = mt + skip / len_d
    th, tt, tn = polish_hits(surface, o, d, mv, mt, muv)
    # where polishing failed the mesh's own hit is the truth (its chord error is tiny)
    tt = np.where(th, tt, np.where(mv, mt, np.inf))
    truth_hit = mv
    dd = d.astype(np.float64)
    cos = np.abs(np.sum(dd * tn, axis=1))
    firm = truth_hit & th & (cos >= COS_FIRM)
    if spawned:
        sv, st, sp, suv, _ = spawned_hits
        # a crossing the truth did not look at (nearer than the skip) answers for itself
        firm &= ~(sv & (st * len_d < skip))
    else:
        sv, st, _, sp, suv = trace(scene, o, d)
    miss = firm & ~sv
    far = firm & sv & (st > tt + FAR_TOL * diag)
    acne = sv & (st * len_d < ACNE * diag) & _at(suv, uv0) if spawned else np.zeros_like(sv)
    res.firm = int(firm.sum())
    res.misses = int(miss.sum())
    res.farther = int(far.sum())
    res.acne = int(acne.sum())
    res.holes = res.misses + res.farther + res.acne
    if sv.any():
        dist = distance_to_surface(surface, sp[sv], suv[sv])
        res.off_surface = int(np.count_nonzero(~(dist <= FAR_TOL * diag)))
    bad = np.flatnonzero(miss | far | acne)[:keep]
    res.worst = [(o[i].tolist(), d[i].tolist(), float(tt[i]), float(st[i]) if sv[i] else None)
                 for i in bad]
    return res


# ---------------------------------------------------------------------------
#  CAD parts (the cad extra): trimmed faces against Open CASCADE's mesh
# ---------------------------------------------------------------------------

#: The test parts of vecsurf.cad_parts, hunted when Open CASCADE is installed
PARTS = ("filleted_box", "plate_with_holes", "bottle", "revolved_profile", "lofted_solid")

#: Open CASCADE's chord error of the truth mesh, a fraction of the part's diagonal
PART_DEFLECTION = 1e-5

PARTS_SKIP = "CAD parts skipped: the cad extra is not installed: pip install .[cad]"


def hunt_part(name: str, rays: int = 30_000, seed: int = 0, keep: int = 5,
              deflection: float = PART_DEFLECTION) -> HuntResult:
    """The hunt on a test part of vecsurf.cad_parts, written to STEP and
    imported as a user would, against Open CASCADE's mesh of the same STEP
    file. No polishing: the mesh's chord error (1e-5 of the diagonal) is
    well inside the tolerance. A hole is a ray that the mesh hits at
    |cos| >= COS_FIRM and the part misses; a hit off the surface is one of
    those rays that both hit whose hits lie farther apart along the mesh's
    normal than FAR_TOL of the diagonal (along the ray the mesh's error grows
    as 1 / |cos|). `farther` stays 0: a farther sheet is off the surface."""
    import tempfile

    import mitsuba as mi

    from . import cad, cad_parts
    from .bench import tree_stats, triangle_mesh
    from .truth import trace

    with tempfile.TemporaryDirectory() as tmp:
        step = cad_parts.write_step(cad_parts.build(name), f"{tmp}/{name}.step")
        vsp = cad.import_step(step, f"{tmp}/{name}.vsp")
        V, T, _ = cad_parts.reference_mesh(step, deflection)
        lo, hi = V.min(0), V.max(0)
        diag = float(np.linalg.norm(hi - lo))
        res = HuntResult(name, rays)
        t0 = time.perf_counter()
        scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": str(vsp)}})
        res.load_seconds = time.perf_counter() - t0
    res.tree_mb = tree_stats(scene.shapes()[0]).get("tree_memory", 0.0) / 2**20
    mesh_scene = mi.load_dict({"type": "scene", "m": triangle_mesh(V, T, name="truth")})
    o, d = random_rays(rays, lo, hi, np.random.default_rng(seed))
    mv, mt, mn, _, _ = trace(mesh_scene, o, d)
    cos = np.abs(np.sum(d.astype(np.float64) * mn, axis=1))
    firm = mv & (cos >= COS_FIRM)
    sv, st, _, _, _ = trace(scene, o, d)
    miss = firm & ~sv
    both = firm & sv
    gap = np.zeros(rays)
    gap[both] = np.abs(st[both] - mt[both]) * cos[both]  # not where t is inf (a miss)
    off = both & (gap > FAR_TOL * diag)
    res.firm, res.misses = int(firm.sum()), int(miss.sum())
    res.holes, res.off_surface = res.misses, int(off.sum())
    bad = np.flatnonzero(miss | off)[:keep]
    res.worst = [(o[i].tolist(), d[i].tolist(), float(mt[i]), float(st[i]) if sv[i] else None)
                 for i in bad]
    return res


# ---------------------------------------------------------------------------
#  Random smooth surfaces (the fuzz's smooth part)
# ---------------------------------------------------------------------------

def random_smooth_surface(rng: np.random.Generator) -> dict:
    """Each coordinate a sum of one to three terms like c sin(a u + b v),
    c cos(a u) sin(b v), c exp(k cos u) sin(b v), c u^i v^j."""
    def term():
        c = round(float(rng.uniform(-1.2, 1.2)), 3)
        a, b = int(rng.integers(0, 4)), int(rng.integers(0, 4))
        k = round(float(rng.uniform(-0.5, 0.5)), 3)
        kind = int(rng.integers(0, 4))
        if kind == 0:
            return f"{c}*sin({a}*u + {b}*v)"
        if kind == 1:
            return f"{c}*cos({a}*u)*sin({b}*v)"
        if kind == 2:
            return f"{c}*exp({k}*cos(u))*sin({b}*v)"
        return f"{c}*u^{int(rng.integers(0, 3))}*v^{int(rng.integers(0, 3))}"

    shape = {c: " + ".join(term() for _ in range(int(rng.integers(1, 4)))) for c in "xyz"}
    lo = round(float(rng.uniform(-1.5, 0.0)), 3)
    shape.update(u_min=lo, u_max=round(lo + float(rng.uniform(0.8, 2.5)), 3),
                 v_min=0.0, v_max=round(float(rng.uniform(0.8, math.pi)), 3))
    return shape


def degenerate(shape: dict) -> bool:
    """A surface that is (nearly) a curve or a point: no firm hits to test."""
    s = Parametric(shape)
    (u0, u1), (v0, v1) = s.u_range, s.v_range
    g = np.linspace(0, 1, 24)
    uu, vv = np.meshgrid(u0 + g * (u1 - u0), v0 + g * (v1 - v0), indexing="ij")
    P, Fu, Fv = s.derivatives(uu.ravel(), vv.ravel())
    n = np.linalg.norm(np.cross(Fu, Fv), axis=1)
    ext = np.ptp(P, axis=0)
    return not (np.all(np.isfinite(P)) and np.median(n) > 1e-3 * max(ext.max(), 1e-9) ** 2
                and np.sort(ext)[1] > 1e-3 * ext.max())


def run(args) -> int:
    """`python -m vecsurf holes`: the whole catalog, then --random surfaces."""
    from .bench import cad_available

    occ = cad_available()
    parts_only = getattr(args, "parts", False)
    spawned = getattr(args, "spawned", False)
    if args.only is None and not parts_only:
        names = list(CATALOG) + list(PATCH_CATALOG) + (list(PARTS) if occ else [])
        if not occ:
            print(PARTS_SKIP, flush=True)
    else:
        names = list(args.only or []) + [p for p in PARTS if parts_only and p not in (args.only or [])]
    for name in names:
        if name not in CATALOG and name not in PATCH_CATALOG and name not in PARTS:
            raise SystemExit(f"vecsurf holes: --only: no catalog surface named '{name}' "
                             f"(known: {', '.join([*CATALOG, *PATCH_CATALOG, *PARTS])})")
    if not occ and any(name in PARTS for name in names):
        raise SystemExit("vecsurf holes: the CAD parts need the cad extra: pip install .[cad]")
    total = 0
    rows = []
    for name in names:
        if name in PARTS:
            r = hunt_part(name, args.rays, args.seed)
        elif name in PATCH_CATALOG:
            r = hunt_patches(name, PATCH_CATALOG[name](), args.rays, max(args.mesh_res // 3, 16), args.seed,
                             spawned=spawned)
        else:
            r = hunt(name, CATALOG[name], args.rays, args.mesh_res, args.seed, spawned=spawned)
        total += r.holes + r.off_surface
        rows.append(r)
        print(r.row(), flush=True)
        for w in r.worst:
            print("    hole: o", w[0], "d", w[1], "true t", w[2], "shape's t", w[3])
    if getattr(args, "markdown", None):
        with open(args.markdown, "w") as f:
            f.write("| surface | tree | load | rays | firm rays | holes | off the surface |\n"
                    "|---|---|---|---|---|---|---|\n")
            for r in rows:
                holes = f"{r.holes} (acne {r.acne})" if spawned else f"{r.holes}"
                f.write(f"| {r.name.replace('_', ' ')} | {r.tree_mb:.2f} MB | {r.load_seconds:.2f} s | "
                        f"{r.rays} | {r.firm} | {holes} | {r.off_surface} |\n")
    rng = np.random.default_rng(args.seed)
    done = 0
    while done < args.random:
        shape = random_smooth_surface(rng)
        if degenerate(shape):
            continue
        r = hunt(f"random {done}", shape, 2000, 700, args.seed + done, spawned=spawned)
        done += 1
        total += r.holes + r.off_surface
        print(r.row(), flush=True)
        if r.holes:
            print("    ", {k: shape[k] for k in ("x", "y", "z", "u_min", "u_max", "v_min", "v_max")})
            for w in r.worst:
                print("    hole: o", w[0], "d", w[1], "true t", w[2], "shape's t", w[3])
    print(f"{total} holes and off-surface hits in all")
    return 0 if total == 0 else 1
