"""Figures of several surfaces in one tree: Newell's teapot (32 bicubic Bezier
patches) and several expression surfaces in one shape.

Truths: a direct de Casteljau evaluation of the patches (written here, from the
file), a 96 x 96-cell-per-patch vectormesh of the same patches (590k triangles),
and the closed-form ray-sphere intersection.
"""

from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi
import drjit as dr
import vecsurf

from conftest import ROOT, angle_between, mi_rays, random_rays, sphere_hits

TEAPOT = vecsurf.PLUGIN_DIR / "data" / "teapot.bpt"


def read_patches(path=TEAPOT):
    """Control nets P[patch, i, j] (i along u), read as the plugin documents:
    a row of the file runs along u."""
    tok = Path(path).read_text().split()
    n, pos, nets = int(tok[0]), 1, []
    for _ in range(n):
        m, k = int(tok[pos]), int(tok[pos + 1])
        pos += 2
        pts = np.array(tok[pos:pos + 3 * (m + 1) * (k + 1)], float).reshape(k + 1, m + 1, 3)
        pos += 3 * (m + 1) * (k + 1)
        nets.append(pts.transpose(1, 0, 2))  # [j, i] -> [i, j]
    return np.array(nets)


def de_casteljau(b, t):
    """Value and derivative of the Bezier curve with control points b[..., k, :]
    at t (broadcast over the leading axes), by repeated linear interpolation."""
    t = np.asarray(t)[..., None, None]
    n = b.shape[-2] - 1
    while b.shape[-2] > 2:
        b = (1 - t) * b[..., :-1, :] + t * b[..., 1:, :]
    q0, q1 = b[..., 0, :], b[..., 1, :]
    tt = t[..., 0, :]
    return (1 - tt) * q0 + tt * q1, n * (q1 - q0)


def patch_point(nets, k, u, v):
    """F, F_u, F_v of patches k at (u, v) (arrays of the same length): each row
    reduced along v, then the rows along u."""
    net = nets[k]                                                        # (N, 4, 4, 3)
    rows, rows_v = de_casteljau(net, np.repeat(v[:, None], net.shape[1], 1))  # (N, 4, 3)
    p, fu = de_casteljau(rows, u)
    fv, _ = de_casteljau(rows_v, u)
    return p, fu, fv


@pytest.fixture(scope="module")
def nets():
    return read_patches()


def teapot(**kw):
    return mi.load_dict({"type": "vectorsurface", "filename": str(TEAPOT), **kw})


def interactions(shape, uv):
    """eval_parameterization at each uv (one by one in the scalar variants)."""
    keys = ("p", "n", "dp_du", "dp_dv", "dn_du", "dn_dv")
    if not mi.variant().startswith("scalar"):
        si = shape.eval_parameterization(mi.Point2f(mi.Float(uv[:, 0]), mi.Float(uv[:, 1])),
                                         mi.RayFlags.All | mi.RayFlags.dNSdUV)
        get = lambda x: np.stack([np.array(x[i], dtype=np.float64) for i in range(3)], 1)  # noqa: E731
        out = {k: get(getattr(si, k)) for k in keys}
        out["prim_index"] = np.array(si.prim_index)
        return out
    out = {k: [] for k in keys + ("prim_index",)}
    for a, b in uv:
        si = shape.eval_parameterization(mi.Point2f(float(a), float(b)), mi.RayFlags.All | mi.RayFlags.dNSdUV)
        for k in keys:
            out[k].append(list(getattr(si, k)))
        out["prim_index"].append(si.prim_index)
    return {k: np.array(v, dtype=np.float64 if k != "prim_index" else np.int64)
            for k, v in out.items()}


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_patch_evaluation_matches_de_casteljau(variant, nets):
    """F, F_u, F_v of every patch at random (u, v) against de Casteljau: position
    within 1e-5, derivatives within 1e-4 relative; dn_du/dn_dv (from the exact
    second derivatives) against central differences of the de Casteljau normal."""
    mi.set_variant(variant)
    rng = np.random.default_rng(1)
    N = len(nets)
    k = rng.integers(0, N, 2000)
    u, v = rng.uniform(0.02, 0.98, (2, 2000))
    shape = teapot()
    uv = np.stack([(k + u) / N, v], 1).astype(np.float32)
    # the float32 uv is what the plugin sees: compare at it
    u = uv[:, 0].astype(np.float64) * N - k
    v = uv[:, 1].astype(np.float64)
    si = interactions(shape, uv)
    p = np.zeros((len(k), 3))
    fu = np.zeros_like(p)
    fv = np.zeros_like(p)
    for j in range(N):
        m = k == j
        p[m], fu[m], fv[m] = patch_point(nets, np.full(m.sum(), j), u[m], v[m])
    assert (si["prim_index"] == k).all()
    assert np.abs(si["p"] - p).max() <= 1e-5
    scale = np.linalg.norm(fu, axis=1).max()
    # uv spans N patches along u: d/du of si.uv is N d/du of the patch
    assert np.abs(si["dp_du"] / N - fu).max() <= 1e-4 * scale
    assert np.abs(si["dp_dv"] - fv).max() <= 1e-4 * scale
    n_ref = np.cross(fu, fv)
    good = np.linalg.norm(n_ref, axis=1) > 1e-3 * scale ** 2  # away from the collapsed rows
    assert good.mean() > 0.9
    assert angle_between(si["n"][good], n_ref[good]).max() <= 1e-4

    h = 1e-4

    def normal_at(du, dv):
        out = np.zeros_like(p)
        for j in range(N):
            m = k == j
            _, a, b = patch_point(nets, np.full(m.sum(), j), u[m] + du, v[m] + dv)
            c = np.cross(a, b)
            out[m] = c / np.linalg.norm(c, axis=1, keepdims=True)
        return out

    dn_du = (normal_at(h, 0) - normal_at(-h, 0)) / (2 * h)
    dn_dv = (normal_at(0, h) - normal_at(0, -h)) / (2 * h)
    err_u = np.linalg.norm(si["dn_du"][good] / N - dn_du[good], axis=1)
    err_v = np.linalg.norm(si["dn_dv"][good] - dn_dv[good], axis=1)
    ref = 1 + np.linalg.norm(dn_du[good], axis=1) + np.linalg.norm(dn_dv[good], axis=1)
    assert np.quantile(err_u / ref, 0.99) <= 1e-3 and np.quantile(err_v / ref, 0.99) <= 1e-3


def trace_all(scene, o, d):
    """Hits as numpy arrays: valid, t, n, p, uv, prim (the surface hit)."""
    if mi.variant().startswith("scalar"):
        rows = []
        for oo, dd in zip(o, d):
            si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, oo)),
                                              mi.Vector3f(*map(float, dd))))
            rows.append((si.is_valid(), si.t, list(si.n), list(si.p), list(si.uv),
                         si.prim_index))
        cols = list(zip(*rows))
        return dict(valid=np.array(cols[0], bool), t=np.array(cols[1], np.float64),
                    n=np.array(cols[2], np.float64), p=np.array(cols[3], np.float64),
                    uv=np.array(cols[4], np.float64), prim=np.array(cols[5], np.int64))
    si = scene.ray_intersect(mi_rays(o, d))
    get = lambda x, k=3: np.stack([np.array(x[i], dtype=np.float64) for i in range(k)], 1)  # noqa: E731
    res = dict(valid=np.array(si.is_valid()), t=np.array(si.t, dtype=np.float64), n=get(si.n),
               p=get(si.p), uv=get(si.uv, 2), prim=np.array(si.prim_index))
    dr.sync_thread()
    return res


def test_random_rays_against_fine_mesh(variant_llvm, nets):
    """1e5 random rays at the teapot and at a 96 x 96-cell-per-patch mesh of it.
    Away from silhouettes (|cos| >= 0.05 on the mesh) every mesh hit is a
    vector hit at the same t (within 2e-3, the mesh's own error); no vector
    hit away from silhouettes lacks a mesh hit; and every vector hit lies on
    its patch: de Casteljau at the reported (patch, u, v) is within 1e-4 of
    the ray's point. (With split="extrema" the same rays find 3 holes: the
    paper's criterion alone leaves pieces a ray may cross several times.)"""
    vec = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": str(TEAPOT)}})
    mesh = mi.load_dict({"type": "scene", "s": {"type": "vectormesh", "filename": str(TEAPOT),
                                                "u_res": 96, "v_res": 96}})
    bb = vec.bbox()
    rng = np.random.default_rng(7)
    o, d = random_rays(100_000, np.array(bb.min), np.array(bb.max), rng)
    a = trace_all(vec, o, d)
    b = trace_all(mesh, o, d)
    cos_b = np.abs(np.sum(b["n"] * d, axis=1))
    cos_a = np.abs(np.sum(a["n"] * d, axis=1))
    steady = b["valid"] & (cos_b >= 0.05)
    assert steady.sum() > 20_000
    holes = steady & ~a["valid"]
    assert holes.sum() == 0, f"{holes.sum()} holes, e.g. o={o[holes][:2]} d={d[holes][:2]}"
    dt = np.abs(a["t"][steady] - b["t"][steady])
    assert np.quantile(dt, 0.999) <= 2e-3, np.sort(dt)[-5:]
    false = a["valid"] & ~b["valid"] & (cos_a >= 0.05)
    assert false.sum() == 0, f"{false.sum()} vector hits where the mesh sees nothing"

    # every vector hit is a root of its patch
    N = len(nets)
    hit = a["valid"]
    k = a["prim"][hit]
    u = np.clip(a["uv"][hit, 0] * N - k, 0, 1)
    v = a["uv"][hit, 1]
    q = np.zeros((hit.sum(), 3))
    for j in range(N):
        m = k == j
        q[m] = patch_point(nets, np.full(m.sum(), j), u[m], v[m])[0]
    ray_p = o[hit].astype(np.float64) + a["t"][hit, None] * d[hit].astype(np.float64)
    assert np.linalg.norm(q - ray_p, axis=1).max() <= 1e-4


def boundary_points(nets, per_edge=9):
    """Points on every patch's four edges (corners included), with the
    outward normal taken just inside the patch."""
    N = len(nets)
    s = np.linspace(0, 1, per_edge)
    pts, nrm, which = [], [], []
    for k in range(N):
        for uu, vv in ((np.zeros_like(s), s), (np.ones_like(s), s), (s, np.zeros_like(s)),
                       (s, np.ones_like(s))):
            p, _, _ = patch_point(nets, np.full(len(s), k), uu, vv)
            ui = 0.5 + 0.998 * (uu - 0.5)
            vi = 0.5 + 0.998 * (vv - 0.5)
            _, a, b = patch_point(nets, np.full(len(s), k), ui, vi)
            c = np.cross(a, b)
            pts.append(p)
            nrm.append(c / np.linalg.norm(c, axis=1, keepdims=True))
            which.append(np.full(len(s), k))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(which)


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_rays_at_patch_edges_and_collapsed_points(variant, nets):
    """Rays aimed exactly at points of the patches' shared edges and at the
    collapsed rows (lid top, bottom centre), from 8 directions within 60
    degrees of the outward normal: each ray hits at the point or before it
    (no crack), with a finite unit normal that faces the ray where it hits
    the point. Straight down on the lid's top and up at the bottom's centre:
    the hit is the point itself and the normal +-z within 1e-3 rad."""
    mi.set_variant(variant)
    scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": str(TEAPOT)}})
    P, Nrm, K = boundary_points(nets)
    rng = np.random.default_rng(3)
    o_all, d_all, P_all, N_all, K_all = [], [], [], [], []
    for _ in range(8):
        w = rng.normal(size=P.shape)
        w -= np.sum(w * Nrm, 1, keepdims=True) * Nrm
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        ang = rng.uniform(0, np.radians(60), len(P))[:, None]
        dirn = np.cos(ang) * Nrm + np.sin(ang) * w
        o_all.append(P + 2.0 * dirn)
        d_all.append(-dirn)
        P_all.append(P)
        N_all.append(Nrm)
        K_all.append(K)
    o = np.concatenate(o_all).astype(np.float32)
    d = np.concatenate(d_all).astype(np.float32)
    P, Nrm, K = np.concatenate(P_all), np.concatenate(N_all), np.concatenate(K_all)
    r = trace_all(scene, o, d)
    dist = np.linalg.norm(P - o.astype(np.float64), axis=1) / np.linalg.norm(d, axis=1)
    assert r["valid"].all(), f"{(~r['valid']).sum()} of {len(o)} rays at patch edges missed"
    assert (r["t"] <= dist + 1e-4).all()
    assert np.isfinite(r["n"]).all()
    assert np.abs(np.linalg.norm(r["n"], axis=1) - 1).max() <= 1e-4
    # Hits at the aimed point of the aimed patch: the normal is that patch's
    # (not flipped, not a collapsed row's noise). Elsewhere another patch may
    # be hit first, e.g. from inside the body where the handle meets it.
    at_point = (r["t"] >= dist - 1e-4) & (r["prim"] == K)
    assert at_point.mean() > 0.3
    err = angle_between(r["n"][at_point], Nrm[at_point])
    assert err.max() <= 0.05, f"normal off by {err.max():.3g} rad at {P[at_point][err.argmax()]}"

    # the collapsed rows: lid top (0, 0, 3.15) and bottom centre (0, 0, 0)
    o = np.array([[0, 0, 5], [0, 0, -2], [1e-3, 0, 5], [0, 1e-3, -2]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, 1], [0, 0, -1], [0, 0, 1]], np.float32)
    r = trace_all(scene, o, d)
    assert r["valid"].all()
    assert np.abs(r["p"][:, 2] - [3.15, 0, 3.15, 0]).max() <= 1e-4
    assert angle_between(r["n"], [[0, 0, 1], [0, 0, -1], [0, 0, 1], [0, 0, -1]]).max() <= 1e-3


def test_tree_lists_patches(variant_scalar):
    """One tree for all patches: str(shape) reports 32 surfaces, and a leaf that
    holds several patches is several primitives (domains >= leaves holding
    the figure)."""
    import re
    text = str(teapot())
    assert "surfaces = 32 Bezier patches" in text
    field = lambda name: int(re.search(rf"\b{name} = (\d+)", text).group(1))  # noqa: E731
    assert field("domains") > field("surface_leaves") + field("neighbor_leaves")


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_several_expression_surfaces(variant):
    """Two spheres as surfaces 0 and 1 of one figure (x, y, z and x1, y1, z1):
    every ray gets the nearer sphere's closed-form hit and the right
    prim_index; si.uv lays the two side by side along u."""
    mi.set_variant(variant)
    sph = lambda c, s="": {f"x{s}": f"a*sin(u)*cos(v) + {c}", f"y{s}": "a*sin(u)*sin(v)",  # noqa: E731
                           f"z{s}": "a*cos(u)", f"u_max{s}": "pi", f"v_max{s}": "2*pi",
                           f"u_min{s}": 0.0, f"v_min{s}": 0.0}
    scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "a": 1.0,
                                                 **sph(-1.5), **sph(1.5, "1")}})
    shape = scene.shapes()[0]
    assert "surfaces = 2" in str(shape)
    rng = np.random.default_rng(5)
    o, d = random_rays(20_000 if variant.startswith("llvm") else 3_000, [-2.5, -1, -1],
                       [2.5, 1, 1], rng)
    h0, t0, _ = sphere_hits(o - np.float32([-1.5, 0, 0]), d)
    h1, t1, _ = sphere_hits(o - np.float32([1.5, 0, 0]), d)
    r = trace_all(scene, o, d)
    t_ref = np.minimum(t0, t1)
    hit_ref = h0 | h1
    with np.errstate(invalid="ignore"):  # inf - inf where both miss
        sure = hit_ref & (np.abs(t0 - t1) > 1e-3)
    assert (r["valid"] == hit_ref)[sure].all()
    assert np.abs(r["t"][sure] - t_ref[sure]).max() <= 1e-5 * t_ref[sure].max()
    want = np.where(t0 < t1, 0, 1)
    assert (r["prim"][sure] == want[sure]).all()
    assert ((r["uv"][sure, 0] >= 0.5) == (want[sure] == 1)).all()


def test_bad_patch_files(variant_scalar, tmp_path):
    """A malformed patch file names the file, the line and what was expected."""
    cases = {
        "count.bpt": ("x\n", "line 1"),
        "short.bpt": ("1\n3 3\n0 0 0\n", "the file ends"),
        "degree.bpt": ("1\n0 3\n", "degree"),
        "coords.bpt": ("1\n1 1\n0 0 0\n1 0\n0 1 0\n1 1 0\n", "line 4"),
        "extra.bpt": ("1\n1 1\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n5\n", "after the last patch"),
    }
    for name, (text, expect) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(Exception) as e:
            mi.load_dict({"type": "vectorsurface", "filename": str(path)})
        assert "filename" in str(e.value) and expect in str(e.value), str(e.value)
    with pytest.raises(Exception, match="does not exist"):
        mi.load_dict({"type": "vectorsurface", "filename": str(tmp_path / "nope.bpt")})
    with pytest.raises(Exception, match="not both"):
        mi.load_dict({"type": "vectorsurface", "filename": str(TEAPOT), "x": "u"})


def test_vectormesh_tessellates_patches(variant_scalar, nets):
    """vectormesh of the patch file: (4 + 1)^2 vertices per patch at de Casteljau's
    points of the 4 x 4 parameter grid, texture coordinates as vectorsurface's uv."""
    mesh = mi.load_dict({"type": "vectormesh", "filename": str(TEAPOT), "u_res": 4, "v_res": 4})
    params = mi.traverse(mesh)
    P = np.array(params["vertex_positions"], np.float64).reshape(-1, 3)
    UV = np.array(params["vertex_texcoords"], np.float64).reshape(-1, 2)
    N = len(nets)
    assert len(P) == N * 25
    g = np.linspace(0, 1, 5)
    U, V = np.meshgrid(g, g, indexing="ij")
    for k in range(N):
        ref = patch_point(nets, np.full(25, k), U.ravel(), V.ravel())[0]
        assert np.abs(P[25 * k:25 * (k + 1)] - ref).max() <= 1e-5
        assert np.abs(UV[25 * k:25 * (k + 1), 0] - (k + U.ravel()) / N).max() <= 1e-6


@pytest.mark.parametrize("variant", ["scalar_rgb", "llvm_ad_rgb"])
def test_patches_of_mixed_degrees(variant, tmp_path):
    """Patches of degrees (1, 1), (2, 3), (5, 2) and (3, 3) in one file: the
    interaction (which raises every patch to the highest degrees) and the tree
    (which evaluates each at its own) agree with de Casteljau; rays aimed at
    points of each patch along its normal hit them."""
    mi.set_variant(variant)
    rng = np.random.default_rng(11)
    degrees = [(1, 1), (2, 3), (5, 2), (3, 3)]
    nets, lines = [], [str(len(degrees))]
    for k, (m, n) in enumerate(degrees):
        i, j = np.meshgrid(np.linspace(0, 1, m + 1), np.linspace(0, 1, n + 1), indexing="ij")
        net = np.stack([i + 2.5 * k, j, 0.3 * rng.uniform(-1, 1, i.shape)], axis=-1)
        nets.append(net)
        lines.append(f"{m} {n}")
        lines += [" ".join(repr(float(x)) for x in net[a, b])  # a row runs along u
                  for b in range(n + 1) for a in range(m + 1)]
    path = tmp_path / "mixed.bpt"
    path.write_text("\n".join(lines) + "\n")
    scene = mi.load_dict({"type": "scene", "s": {"type": "vectorsurface", "filename": str(path)}})
    shape = scene.shapes()[0]
    N = len(degrees)
    u, v = rng.uniform(0.05, 0.95, (2, 200))
    for k, net in enumerate(nets):
        uv = np.stack([(k + u) / N, v], 1).astype(np.float32)
        uu = uv[:, 0].astype(np.float64) * N - k
        vv = uv[:, 1].astype(np.float64)
        rows, rows_v = de_casteljau(np.broadcast_to(net, (len(uu),) + net.shape),
                                    np.repeat(vv[:, None], net.shape[0], 1))
        p, fu = de_casteljau(rows, uu)
        fv, _ = de_casteljau(rows_v, uu)
        si = interactions(shape, uv)
        assert (si["prim_index"] == k).all()
        assert np.abs(si["p"] - p).max() <= 1e-5
        assert np.abs(si["dp_du"] / N - fu).max() <= 1e-4 * (1 + np.abs(fu).max())
        assert np.abs(si["dp_dv"] - fv).max() <= 1e-4 * (1 + np.abs(fv).max())
        nrm = np.cross(fu, fv)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        o = (p + 0.5 * nrm).astype(np.float32)
        r = trace_all(scene, o, (-nrm).astype(np.float32))
        assert r["valid"].all()
        assert np.abs(r["t"] - 0.5).max() <= 1e-4
        assert (r["prim"] == k).all()
