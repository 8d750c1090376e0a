"""CAD parts traced as they are (docs/cad.md), against Open CASCADE's own
truths: parts made here with Open CASCADE, written to STEP and read back as a
user would (`vecsurf.cad.import_step`), then rendered by vectorsurface.

- 30 000 random rays per part against OCC's fine tessellation (BRepMesh at a
  deflection of 1e-5 of the part's diagonal): no holes where the mesh is hit at
  |cos| >= 0.05, and every hit within 1e-4 of the diagonal of the mesh's
  (measured along the normal: the mesh's own chord error grows as 1 / |cos|
  along the ray), away from the 2e-5 of the diagonal next to a face's
  boundary where the mesh itself is off (the shared-edge test covers those);
- 10 000 rays aimed at points of the edges that two faces share, from the side
  of each face: every one hits;
- the trimmed area against BRepGProp's, normals out of the solid.
"""

import math
import zlib

import numpy as np
import pytest

pytest.importorskip("OCP", reason="the CAD extra is not installed: pip install .[cad]")

import mitsuba as mi  # noqa: E402

import vecsurf  # noqa: E402,F401
from vecsurf import cad, cad_parts  # noqa: E402

PARTS = ["filleted_box", "plate_with_holes", "bottle", "revolved_profile", "lofted_solid"]
RAYS = 90000  # three times the 30 000: a hunt, not only a check
EDGE_RAYS = 10000


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """Each part: its STEP file, part file, shape, OCC mesh and diagonal."""
    mi.set_variant("llvm_ad_rgb")
    root = tmp_path_factory.mktemp("parts")
    out = {}
    for name in PARTS:
        shape = cad_parts.build(name)
        step = cad_parts.write_step(shape, root / f"{name}.step")
        vsp = cad.import_step(step, root / f"{name}.vsp")
        faces = [f.shape for f in cad.step_faces(step)]
        out[name] = dict(step=step, vsp=vsp, faces=faces, diagonal=cad.faces_diagonal(faces), shape=shape)
    return out


def scene_of(info):
    return mi.load_dict({"type": "scene", "part": {"type": "vectorsurface", "filename": str(info["vsp"])}})


def mesh_scene(vertices, triangles):
    mesh = mi.Mesh("reference", len(vertices), len(triangles))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(vertices.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(triangles.astype(np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "mesh": mesh})


def random_rays(lo, hi, n, rng):
    """Rays from a sphere around the box through random points of the box."""
    centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    d = rng.normal(size=(3, n))
    o = centre[:, None] + 2.0 * radius * d / np.linalg.norm(d, axis=0)
    target = lo[:, None] + rng.random((3, n)) * (hi - lo)[:, None]
    return o, target - o


def trace(scene, o, d, prim=False):
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.astype(np.float32)), mi.Vector3f(*d.astype(np.float32))))
    out = (np.array(si.is_valid()), np.array(si.t), np.array(si.p), np.array(si.n))
    return out + (np.array(si.prim_index),) if prim else out


def boundary_distance(V, T, F, triangles, points):
    """Distance from each point (3, n) to the boundary of its face's mesh
    (the edges one triangle of the face uses), the face being that of the
    mesh triangle the point lies on."""
    out = np.full(points.shape[1], np.inf)
    for f in np.unique(F[triangles]):
        tri = T[F == f]
        edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        uniq, count = np.unique(edges, axis=0, return_counts=True)
        a, b = V[uniq[count == 1, 0]], V[uniq[count == 1, 1]]
        e = b - a
        ee = np.maximum(np.sum(e * e, axis=1), 1e-300)
        sel = np.nonzero(F[triangles] == f)[0]
        for chunk in np.array_split(sel, max(1, len(sel) * len(a) // 2_000_000)):
            p = points[:, chunk].T[:, None, :]
            s = np.clip(np.sum((p - a) * e, axis=2) / ee, 0, 1)
            out[chunk] = np.sqrt(np.min(np.sum((p - a - s[..., None] * e) ** 2, axis=2), axis=1))
    return out


@pytest.mark.parametrize("name", PARTS)
def test_part_against_fine_tessellation(parts, name):
    info = parts[name]
    diag = info["diagonal"]
    deflection = 1e-5
    V, T, F = cad_parts.reference_mesh(info["step"], deflection)
    lo, hi = V.min(axis=0), V.max(axis=0)
    o, d = random_rays(lo, hi, RAYS, np.random.default_rng(zlib.crc32(name.encode())))
    hit_m, t_m, p_m, n_m, tri = trace(mesh_scene(V, T), o, d, prim=True)
    hit_v, t_v, p_v, n_v = trace(scene_of(info), o, d)
    unit = d / np.linalg.norm(d, axis=0)
    cos_m = np.abs(np.sum(n_m * unit, axis=0))
    # Where the mesh's face ends it is off by its own chord error (a plane's
    # mesh covers a sliver of each hole's inscribed polygon): a ray that hits
    # the mesh within twice the deflection of its face's boundary is no truth
    near_edge = np.zeros(RAYS, dtype=bool)
    near_edge[hit_m] = boundary_distance(V, T, F, tri[hit_m], p_m[:, hit_m]) < 2 * deflection * diag
    clear = hit_m & (cos_m >= 0.05) & ~near_edge
    assert near_edge.mean() < 0.01
    assert clear.sum() > 0.2 * RAYS
    holes = clear & ~hit_v
    assert holes.sum() == 0, f"{name}: {holes.sum()} holes of {clear.sum()} rays"
    # Same hit, to the mesh's accuracy along the normal
    both = clear & hit_v
    gap = np.zeros(RAYS)
    gap[both] = np.abs(t_v - t_m)[both] * np.linalg.norm(d, axis=0)[both] * cos_m[both]
    far = both & (gap > 1e-4 * diag)
    # A vector hit nearer than the mesh's is right where Open CASCADE puts it on
    # the solid, within the faces' tolerance (the zone that closes the edges):
    # there the mesh has a gap or runs short of an edge
    tolerance = max(f.tolerance for f in cad.read_part(info["vsp"]).faces)
    checked = [k for k in np.nonzero(far & (t_v < t_m))[0]
               if occ_distance(info["shape"], p_v[:, k], info["faces"]) <= tolerance + 1e-6 * diag]
    far[checked] = False
    assert far.sum() == 0, (f"{name}: {far.sum()} hits off the mesh's by up to "
                            f"{gap[far].max() / diag:.2e} of the diagonal")
    # Normals out of the solid, as the mesh's (wound outwards)
    agree = np.sum(n_v * n_m, axis=0)[both & ~far]
    assert np.mean(agree > 0.9) > 0.999


def occ_distance(shape, p, faces=()):
    """Open CASCADE's distance from the point p to the solid's boundary.
    BRepExtrema projects a point onto a periodic surface in the base period
    only, so a face that winds more than once round its axis (the bottle's
    thread) reads as far where its second turn passes: for each of `faces`,
    the point's projection shifted by whole periods is also classified against
    the face's own pcurves, and an inside one counts at its distance."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
    from OCP.BRepClass import BRepClass_FaceClassifier
    from OCP.BRepExtrema import BRepExtrema_DistShapeShape
    from OCP.BRepTools import BRepTools
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
    from OCP.TopAbs import TopAbs_IN, TopAbs_ON
    from OCP.gp import gp_Pnt, gp_Pnt2d

    point = gp_Pnt(*map(float, p))
    d = BRepExtrema_DistShapeShape(BRepBuilderAPI_MakeVertex(point).Vertex(), shape)
    d.Perform()
    best = d.Value()
    for face in faces:
        surface = BRep_Tool.Surface_s(face)
        if not surface.IsUPeriodic():
            continue
        umin, umax, _, _ = BRepTools.UVBounds_s(face)
        period = surface.UPeriod()
        if umax - umin <= period:
            continue
        proj = GeomAPI_ProjectPointOnSurf(point, surface)
        if proj.NbPoints() == 0 or proj.LowerDistance() >= best:
            continue
        u, v = proj.LowerDistanceParameters()
        for k in range(math.floor((umin - u) / period), math.ceil((umax - u) / period) + 1):
            state = BRepClass_FaceClassifier(face, gp_Pnt2d(u + k * period, v), 1e-9).State()
            if state in (TopAbs_IN, TopAbs_ON):
                best = min(best, proj.LowerDistance())
    return best


def shared_edge_points(faces, n, rng):
    """Points of edges shared by two faces, with each face's outward normal there."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.BRepLProp import BRepLProp_SLProps
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    groups = []  # edges that are the same edge (IsSame), with their faces
    for k, f in enumerate(faces):
        ex = TopExp_Explorer(f, TopAbs_EDGE)
        while ex.More():
            e = TopoDS.Edge(ex.Current())
            if not BRep_Tool.Degenerated_s(e):
                for g in groups:
                    if g[0][1].IsSame(e):
                        g.append((k, e))
                        break
                else:
                    groups.append([(k, e)])
            ex.Next()
    shared = [g for g in groups if len({k for k, _ in g}) == 2]
    assert shared, "no shared edges"
    points, normals = [], []
    for _ in range(n):
        pair = shared[rng.integers(len(shared))]
        curve = BRepAdaptor_Curve(pair[0][1])
        t = curve.FirstParameter() + rng.random() * (curve.LastParameter() - curve.FirstParameter())
        p = curve.Value(t)
        ns = []
        for k, _ in pair[:2]:
            face = faces[k]
            surf = BRep_Tool.Surface_s(face)
            proj = GeomAPI_ProjectPointOnSurf(p, surf)
            u, v = proj.LowerDistanceParameters()
            props = BRepLProp_SLProps(BRepAdaptor_Surface(face), u, v, 1, 1e-9)
            nn = np.array(props.Normal().Coord()) if props.IsNormalDefined() else np.zeros(3)
            ns.append(-nn if face.Orientation() == TopAbs_REVERSED else nn)
        points.append(p.Coord())
        normals.append(ns)
    return np.array(points), np.array(normals)


@pytest.mark.parametrize("name", PARTS)
def test_shared_edges_are_closed(parts, name):
    """Rays at points within 1e-6 (of the diagonal) of shared edges, inside
    the solid, from outside each of the two faces: all hit before the point
    (a ray from outside to a point inside crosses the boundary: through a
    crack between the faces it would not).

    Half a diagonal out along a face's jittered normal is not always outside
    a part that is not convex: a ray that goes past its point is excused only
    where Open CASCADE's classifier puts its origin inside the solid, and then
    it must leave the solid where a fine mesh of it does. (The importer's face
    order, and with it the edge points the seed draws, changes from process
    to process: Open CASCADE orders a shell's faces by address. One bottle
    in 77 built in turn drew such a ray.)"""
    info = parts[name]
    diag = info["diagonal"]
    rng = np.random.default_rng(7)
    points, normals = shared_edge_points(info["faces"], EDGE_RAYS // 2, rng)
    scene = scene_of(info)
    for side in (0, 1):
        n = normals[:, side]
        ok = np.linalg.norm(n, axis=1) > 0.5
        jitter = rng.normal(size=n.shape) * 0.3
        d = -(n + jitter)
        d /= np.linalg.norm(d, axis=1)[:, None]
        inward = -(normals[:, 0] + normals[:, 1])
        inward /= np.maximum(np.linalg.norm(inward, axis=1), 1e-12)[:, None]
        target = points + inward * rng.uniform(0.1e-6, 1e-6, (len(points), 1)) * diag
        o = target - d * 0.5 * diag
        hit, t, _, _ = trace(scene, o.T, d.T)
        missed = ok & ~hit
        assert missed.sum() == 0, f"{name}: {missed.sum()} of {ok.sum()} rays at shared edges missed"
        beyond = ok & hit & (t > 0.5 * diag + 1e-4 * diag)
        starts_inside = np.zeros_like(beyond)
        starts_inside[beyond] = cad_parts.occ_inside(info["shape"], o[beyond])
        went_past = beyond & ~starts_inside
        assert went_past.sum() == 0, f"{name}: {went_past.sum()} rays at shared edges went past the edge"
        assert starts_inside.sum() <= 0.001 * ok.sum(), f"{name}: {starts_inside.sum()} rays start inside the solid"
        if starts_inside.any():  # they must leave it where the mesh does
            V, T, _ = cad_parts.reference_mesh(info["shape"], 1e-5)
            hit_m, t_m, _, _ = trace(mesh_scene(V, T), o[starts_inside].T, d[starts_inside].T)
            assert np.all(hit_m) and np.all(np.abs(t[starts_inside] - t_m) <= 1e-4 * diag), \
                f"{name}: a ray from inside the solid left it at {t[starts_inside]} against the mesh's {t_m}"


@pytest.mark.parametrize("name", PARTS)
def test_area_matches_occ(parts, name):
    info = parts[name]
    shape = scene_of(info).shapes()[0]
    area = shape.surface_area()[0]
    occ = cad_parts.occ_area(cad_parts.build(name))
    assert abs(area - occ) < 1e-4 * occ, f"{name}: {area} against Open CASCADE's {occ}"


def test_gallery_bottle_against_occ_mesh(tmp_path):
    """scenes/bottle.xml (its part file converted from scenes/bottle.step, as
    shipped) against the same scene with the bottle as Open CASCADE's mesh at
    a chord error of 1e-4 of its size: the gallery's bounds (mean relative depth
    difference <= 5e-4, <= 1.5% of the pixels off by 1% in depth or 0.05 in the
    normal), and the shipped part file is what the importer writes today."""
    from conftest import ROOT, save_failure_images

    mi.set_variant("llvm_ad_rgb")
    scenes = ROOT / "scenes"
    fresh = cad.import_step(scenes / "bottle.step", tmp_path / "bottle.vsp")
    body = lambda p: [l for l in p.read_text().splitlines() if not l.startswith("#")]  # noqa: E731
    assert body(fresh) == body(scenes / "bottle.vsp"), "scenes/bottle.vsp is stale: re-import bottle.step"
    V, T, _ = cad_parts.reference_mesh(scenes / "bottle.step", 1e-4)
    mesh = mi.Mesh("bottle", len(V), len(T))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(V.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(T.astype(np.uint32).ravel())
    params.update()
    ply = tmp_path / "bottle.ply"
    mesh.write_ply(str(ply))
    xml = (scenes / "bottle.xml").read_text()
    meshed = xml.replace('<shape type="vectorsurface" id="bottle">', '<shape type="ply" id="bottle">') \
                .replace('value="bottle.vsp"', f'value="{ply}"')
    mi.file_resolver().prepend(str(scenes))
    kw = dict(spp="4", resx="64", resy="48")
    vec = mi.load_file(str(scenes / "bottle.xml"), **kw)
    ref = mi.load_string(meshed, **kw)
    aov = mi.load_dict({"type": "aov", "aovs": "dd:depth,nn:sh_normal"})
    a = np.array(mi.render(vec, integrator=aov, seed=0), dtype=np.float64)
    b = np.array(mi.render(ref, integrator=aov, seed=0), dtype=np.float64)
    assert np.isfinite(a).all()
    rel = np.abs(a[..., 0] - b[..., 0]) / np.maximum(b[..., 0], 1e-3)
    bad = (rel > 1e-2) | (np.linalg.norm(a[..., 1:4] - b[..., 1:4], axis=2) > 0.05)
    if not (rel.mean() <= 5e-4 and bad.mean() <= 0.015):
        folder = save_failure_images("gallery_bottle", {"vectorsurface_depth": a[..., 0],
                                                        "occ_mesh_depth": b[..., 0]})
        pytest.fail(f"bottle: mean relative depth difference {rel.mean():.3g}, "
                    f"{bad.mean():.2%} of the pixels differ; images in {folder}")
