"""The STEP importer against Open CASCADE itself: no plugin needed.

Each test part is built with Open CASCADE, written to STEP, imported, written
as a part file and read back; the file's surfaces are then evaluated here with
numpy (the surface language translated to numpy, patches as rational Bernstein
sums) and compared with Open CASCADE's own evaluation of the faces read from
the STEP file: points, outward normals, trim loops on the boundary edges and
the trimmed area.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("OCP", reason="the CAD extra is not installed: pip install .[cad]")

from vecsurf import cad, cad_parts  # noqa: E402

PARTS = ["filleted_box", "plate_with_holes", "bottle", "revolved_profile", "lofted_solid"]
RNG_SEED = 7


# ---------------------------------------------------------------------------
#  The file's surfaces in numpy
# ---------------------------------------------------------------------------

_NUMPY = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos,
          "atan": np.arctan, "atan2": np.arctan2, "sinh": np.sinh, "cosh": np.cosh,
          "tanh": np.tanh, "exp": np.exp, "log": np.log, "sqrt": np.sqrt, "abs": np.abs,
          "pow": np.power, "min": np.minimum, "max": np.maximum, "pi": np.pi, "e": np.e}


def compile_expression(text: str):
    """The surface language as Python: '^' is '**' (both right associative and
    stronger than unary minus); only u, v and the language's names allowed."""
    for name in re.findall(r"(?<![\d.])\b[A-Za-z_]\w*", text):
        assert name in _NUMPY or name in ("u", "v"), f"unknown name {name!r} in {text!r}"
    return compile(text.replace("^", "**"), "<expression>", "eval")


class FileFace:
    """A face of the part file, evaluated with numpy."""

    def __init__(self, face: cad.Face):
        self.face = face
        self.rects = np.array([s.rect for s in face.surfaces])
        self.code = [tuple(compile_expression(e) for e in s.xyz) if s.kind == "expression" else None
                     for s in face.surfaces]

    def _one(self, k, u, v):
        s = self.face.surfaces[k]
        if s.kind == "expression":
            env = dict(_NUMPY, u=u, v=v)
            return np.stack([np.broadcast_to(eval(c, {"__builtins__": {}}, env), u.shape)
                             for c in self.code[k]], axis=-1)
        u0, u1, v0, v1 = s.rect
        m, n = s.degrees
        bs = _bernstein(m, (u - u0) / (u1 - u0))
        bt = _bernstein(n, (v - v0) / (v1 - v0))
        wp = s.points[..., :3] * s.points[..., 3:]
        num = np.einsum("ki,kj,jia->ka", bs, bt, wp)
        den = np.einsum("ki,kj,ji->k", bs, bt, s.points[..., 3])
        return num / den[:, None]

    def locate(self, u, v):
        """Which surface holds each (u, v): the first whose rectangle does."""
        r = self.rects
        slack = 1e-12 * (1 + np.abs(r).max())
        inside = ((u[:, None] >= r[:, 0] - slack) & (u[:, None] <= r[:, 1] + slack)
                  & (v[:, None] >= r[:, 2] - slack) & (v[:, None] <= r[:, 3] + slack))
        assert inside.any(axis=1).all(), \
            f"face {self.face.step_index}: points outside every surface's rectangle"
        return np.argmax(inside, axis=1)

    def eval(self, u, v, which=None):
        u, v = np.asarray(u, float), np.asarray(v, float)
        which = self.locate(u, v) if which is None else which
        out = np.empty(u.shape + (3,))
        for k in np.unique(which):
            sel = which == k
            out[sel] = self._one(k, u[sel], v[sel])
        return out

    def derivatives(self, u, v):
        """F, F_u, F_v (central differences on the surface holding each point)."""
        which = self.locate(u, v)
        hu = 1e-6 * (self.rects[which, 1] - self.rects[which, 0])
        hv = 1e-6 * (self.rects[which, 3] - self.rects[which, 2])
        fu = (self.eval(u + hu, v, which) - self.eval(u - hu, v, which)) / (2 * hu)[:, None]
        fv = (self.eval(u, v + hv, which) - self.eval(u, v - hv, which)) / (2 * hv)[:, None]
        return self.eval(u, v, which), fu, fv


def _bernstein(n, t):
    k = np.arange(n + 1)
    binom = np.array([math.comb(n, i) for i in k], float)
    return binom * t[:, None] ** k * (1 - t[:, None]) ** (n - k)


# ---------------------------------------------------------------------------
#  Open CASCADE's side
# ---------------------------------------------------------------------------

def occ_points(face, uv):
    """Points and oriented (outward) unit normals of a face at OCC parameters."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.TopAbs import TopAbs_REVERSED
    from OCP.gp import gp_Pnt, gp_Vec

    s = BRepAdaptor_Surface(face)
    sign = -1.0 if face.Orientation() == TopAbs_REVERSED else 1.0
    pts, normals = [], []
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    for u, v in uv:
        s.D1(float(u), float(v), p, du, dv)
        n = du.Crossed(dv)
        pts.append(p.Coord())
        normals.append(np.array(n.Coord()) * sign / max(n.Magnitude(), 1e-300))
    return np.array(pts), np.array(normals)


def inside_samples(face, count, rng):
    """Random (u, v) inside a face (BRepClass_FaceClassifier), OCC parameters."""
    from OCP.BRepClass import BRepClass_FaceClassifier
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_IN
    from OCP.gp import gp_Pnt2d

    u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
    out = []
    for _ in range(20):
        cand = np.column_stack([rng.uniform(u0, u1, count), rng.uniform(v0, v1, count)])
        for u, v in cand:
            if BRepClass_FaceClassifier(face, gp_Pnt2d(u, v), 1e-9).State() == TopAbs_IN:
                out.append((u, v))
        if len(out) >= count:
            break
    assert out, "no point inside the face"
    return np.array(out[:count])


def to_file_uv(ff: FileFace, uv):
    """OCC (u, v) to the file's: u mirrored on reversed faces, about the range."""
    from OCP.TopAbs import TopAbs_REVERSED

    uv = np.array(uv, float)
    if ff.face.shape_orientation == TopAbs_REVERSED:
        u0, u1 = ff.face.range[:2]
        uv[:, 0] = u0 + u1 - uv[:, 0]
    return uv


# ---------------------------------------------------------------------------
#  The trimmed area, integrated from the file
# ---------------------------------------------------------------------------

_GU = np.polynomial.legendre.leggauss(3)
_GV = np.polynomial.legendre.leggauss(8)


def trimmed_area(ff: FileFace) -> float:
    """Integral of |F_u x F_v| over the loops' even-odd inside. Strips between
    consecutive vertex u's (and the surfaces' u edges) hold straight edges, so
    at each Gauss u the inside is a union of exact v intervals, which are cut
    at the surfaces' v edges (and in eighths of the loops' v extent) and
    integrated by Gauss-Legendre."""
    loops = ff.face.loops
    a = np.concatenate(loops)
    b = np.concatenate([np.roll(loop, -1, axis=0) for loop in loops])
    lo, hi = a[:, 0].min(), a[:, 0].max()
    breaks = np.unique(np.concatenate([a[:, 0], ff.rects[:, :2].ravel(), np.linspace(lo, hi, 65)]))
    breaks = breaks[(breaks >= lo) & (breaks <= hi)]
    v_cuts = np.unique(np.concatenate([ff.rects[:, 2:].ravel(),
                                       np.linspace(a[:, 1].min(), a[:, 1].max(), 9)]))
    cells = np.concatenate([[-np.inf], v_cuts, [np.inf]])
    xu, wu = (_GU[0] + 1) / 2, _GU[1] / 2
    xv, wv = (_GV[0] + 1) / 2, _GV[1] / 2
    ea, eb = a, b
    total = 0.0
    for chunk in np.array_split(np.arange(len(breaks) - 1), max(1, (len(breaks) - 1) // 256)):
        s0, s1 = breaks[chunk], breaks[chunk + 1]
        us = (s0[:, None] + (s1 - s0)[:, None] * xu).ravel()          # Gauss u's
        ws = ((s1 - s0)[:, None] * wu).ravel()
        # half-open, as the even-odd rule counts: a line through a vertex crosses once
        cross = (ea[:, 0] <= us[:, None]) != (eb[:, 0] <= us[:, None])
        with np.errstate(divide="ignore", invalid="ignore"):  # vertical edges never cross
            f = (us[:, None] - ea[:, 0]) / (eb[:, 0] - ea[:, 0])
            vs = np.where(cross, ea[:, 1] + f * (eb[:, 1] - ea[:, 1]), np.inf)
        vs.sort(axis=1)
        count = cross.sum(axis=1)
        assert np.all(count % 2 == 0), "a vertical line crosses the loops an odd number of times"
        kmax = int(count.max())
        if kmax == 0:
            continue
        low, high = vs[:, 0:kmax:2], vs[:, 1:kmax:2]                    # (n, pairs)
        valid = np.isfinite(high)
        low, high = np.where(valid, low, 0.0), np.where(valid, high, 0.0)
        # cut each interval at the surfaces' v edges
        cl = np.clip(low[..., None], cells[:-1], cells[1:])
        ch = np.clip(high[..., None], cells[:-1], cells[1:])
        length = np.where(valid[..., None], ch - cl, 0.0)
        keep = length > 0
        iu = np.broadcast_to(np.arange(len(us))[:, None, None], keep.shape)[keep]
        start, span = cl[keep], length[keep]
        uu = np.repeat(us[iu], len(xv))
        vv = (start[:, None] + span[:, None] * xv).ravel()
        weight = np.repeat(ws[iu] * span, len(xv)) * np.tile(wv, len(span))
        _, fu, fv = ff.derivatives(uu, vv)
        total += float(np.sum(weight * np.linalg.norm(np.cross(fu, fv), axis=1)))
    return total


# ---------------------------------------------------------------------------
#  Fixtures
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """name -> (original shape, Part read from STEP, FileFaces read back from the .vsp)."""
    folder = tmp_path_factory.mktemp("cad")
    cache = {}

    def get(name):
        if name not in cache:
            shape = cad_parts.build(name)
            step = cad_parts.write_step(shape, folder / f"{name}.step")
            part = cad.read_step(step)
            vsp = folder / f"{name}.vsp"
            faces = file_faces(part, vsp)
            cache[name] = (shape, part, cad.read_part(vsp), faces)
        return cache[name]
    return get


# ---------------------------------------------------------------------------
#  The parts
# ---------------------------------------------------------------------------

EXPECTED_TYPES = {
    "filleted_box": {"plane": 6, "cylinder": 12, "sphere": 8},
    "plate_with_holes": {"plane": 6, "cylinder": 5},
    "revolved_profile": {"plane": 2, "cylinder": 1, "cone": 1, "torus": 1, "revolution": 1},
    "lofted_solid": {"plane": 2, "bspline": 4},
}


@pytest.mark.parametrize("name", PARTS)
def test_round_trip_keeps_every_face(imported, name):
    shape, part, back, _ = imported(name)
    assert len(back.faces) == len(part.faces) == len(cad.shape_faces(shape))
    assert [f.type for f in back.faces] == [f.type for f in part.faces]
    assert [f.step_index for f in back.faces] == list(range(len(part.faces)))
    if name in EXPECTED_TYPES:
        assert back.counts() == EXPECTED_TYPES[name]
    if name == "bottle":
        assert back.counts().get("bspline", 0) >= 2
    if name == "revolved_profile":
        (rev,) = [f for f in back.faces if f.type == "revolution"]
        assert len(rev.surfaces) >= 2, "the spline basis is split into Bezier spans"
        assert all("^" in s.xyz[0] for s in rev.surfaces)
    for f in back.faces:
        assert f.tolerance > 0 and all(len(loop) >= 2 for loop in f.loops)
        u0, u1, v0, v1 = f.range
        for loop in f.loops:
            assert np.all((loop[:, 0] >= u0) & (loop[:, 0] <= u1))
            assert np.all((loop[:, 1] >= v0) & (loop[:, 1] <= v1))
    np.testing.assert_allclose(back.bounds[0], part.bounds[0])
    # the STEP file keeps the faces in their order (other tests rely on it)
    built = [cad_parts.occ_area(f.shape) for f in cad.shape_faces(shape)]
    read = [cad_parts.occ_area(f.shape) for f in part.faces]
    np.testing.assert_allclose(read, built, rtol=1e-5)  # OCC integrates B-spline faces to ~1e-6


def check_points_and_normals(ff: FileFace, count: int, rng, diagonal: float, what: str):
    """At `count` random points inside the face: the file's F within 1e-9 of the
    diagonal of Open CASCADE's, and F_u x F_v along its outward normal."""
    from OCP.TopAbs import TopAbs_REVERSED

    uv = inside_samples(ff.face.shape, count, rng)
    p_occ, n_occ = occ_points(ff.face.shape, uv)
    fuv = to_file_uv(ff, uv)
    p, fu, fv = ff.derivatives(fuv[:, 0], fuv[:, 1])
    label = (f"{what} face {ff.face.step_index} ({ff.face.type}, "
             f"{'reversed' if ff.face.shape_orientation == TopAbs_REVERSED else 'forward'})")
    err = np.linalg.norm(p - p_occ, axis=1).max()
    assert err <= 1e-9 * diagonal, f"{label}: off by {err:.3g}"
    n = np.cross(fu, fv)
    size = np.linalg.norm(n, axis=1)
    ok = size > 1e-6 * size.max()      # away from poles
    cos = np.sum(n[ok] * n_occ[ok], axis=1) / size[ok]
    assert cos.min() > 1 - 1e-6, f"{label}: normal off, cos {cos.min():.6f}"


def check_area(ff: FileFace, what: str, truth=None):
    area = trimmed_area(ff)
    truth = cad_parts.occ_area(ff.face.shape) if truth is None else truth
    assert abs(area - truth) <= 1e-4 * truth, \
        f"{what} face {ff.face.step_index} ({ff.face.type}): area {area} vs {truth}"
    return area


def file_faces(part: cad.Part, path) -> list[FileFace]:
    """The part written to `path` and read back, each face given its OCC face."""
    back = cad.read_part(cad.write_part(part, path))
    for mem, rec in zip(part.faces, back.faces):
        rec.shape, rec.shape_orientation = mem.shape, mem.shape.Orientation()
    return [FileFace(rec) for rec in back.faces]


@pytest.mark.parametrize("name", PARTS)
def test_surfaces_and_normals_match_occ(imported, name):
    shape, part, back, faces = imported(name)
    rng = np.random.default_rng(RNG_SEED)
    for ff in faces:
        check_points_and_normals(ff, max(20, 400 // len(faces)), rng, part.diagonal, name)


@pytest.mark.parametrize("name", PARTS)
def test_normals_point_out_of_the_solid(imported, name):
    """A step along F_u x F_v leaves the face's solid; a step back enters it (the
    solids of the part as built: the STEP file keeps its faces in their order)."""
    from OCP.BRepClass3d import BRepClass3d_SolidClassifier
    from OCP.TopAbs import TopAbs_FACE, TopAbs_IN, TopAbs_OUT, TopAbs_SOLID
    from OCP.TopExp import TopExp
    from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as Map
    from OCP.gp import gp_Pnt

    shape, part, back, faces = imported(name)
    solids = Map()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_FACE, TopAbs_SOLID, solids)
    built = [f.shape for f in cad.shape_faces(shape)]
    rng = np.random.default_rng(RNG_SEED + 1)
    delta = 1e-4 * part.diagonal
    for ff in faces:
        owners = solids.FindFromKey(built[ff.face.step_index])
        assert owners.Size() == 1, f"{name} face {ff.face.step_index} is not in one solid"
        classifier = BRepClass3d_SolidClassifier(owners.First())
        uv = to_file_uv(ff, inside_samples(ff.face.shape, 4, rng))
        p, fu, fv = ff.derivatives(uv[:, 0], uv[:, 1])
        n = np.cross(fu, fv)
        n /= np.linalg.norm(n, axis=1)[:, None]
        for q, d in zip(p, n):
            classifier.Perform(gp_Pnt(*(q + delta * d)), 1e-9 * part.diagonal)
            assert classifier.State() == TopAbs_OUT, f"{name} face {ff.face.step_index}: not out"
            inside = []
            for step in (delta, delta / 100):  # the thread thins to nothing at its rims
                classifier.Perform(gp_Pnt(*(q - step * d)), 1e-9 * part.diagonal)
                inside.append(classifier.State() == TopAbs_IN)
            assert any(inside), f"{name} face {ff.face.step_index}: not in"


@pytest.mark.parametrize("name", PARTS)
def test_loops_lie_on_the_boundary_edges(imported, name):
    """Every loop vertex, mapped through the file's surface, is within the face's
    tolerance of one of the face's edges."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.ShapeAnalysis import ShapeAnalysis_Curve
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp, TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.gp import gp_Pnt

    shape, part, back, faces = imported(name)
    project = ShapeAnalysis_Curve()
    for ff in faces:
        curves, samples, points = [], [], []
        explorer = TopExp_Explorer(ff.face.shape, TopAbs_EDGE)
        while explorer.More():
            edge = TopoDS.Edge(explorer.Current())
            if BRep_Tool.Degenerated_s(edge):
                points.append(np.array(BRep_Tool.Pnt_s(TopExp.FirstVertex_s(edge)).Coord()))
            else:
                c = BRepAdaptor_Curve(edge)
                curves.append(c)
                ts = np.linspace(c.FirstParameter(), c.LastParameter(), 64)
                samples.append(np.array([c.Value(t).Coord() for t in ts]))
            explorer.Next()
        uv = np.concatenate(ff.face.loops)
        if len(uv) > 150:
            uv = uv[np.linspace(0, len(uv) - 1, 150).astype(int)]
        xyz = ff.eval(uv[:, 0], uv[:, 1])
        for q in xyz:
            best = min([np.linalg.norm(q - p) for p in points], default=np.inf)
            near = np.argsort([np.min(np.linalg.norm(s - q, axis=1)) for s in samples])[:2]
            for k in near:
                best = min(best, project.Project(curves[k], gp_Pnt(*q), 1e-12, gp_Pnt(), 0.0))
            assert best <= ff.face.tolerance, (f"{name} face {ff.face.step_index}: a loop vertex "
                                              f"{best:.3g} from the edges (tolerance "
                                              f"{ff.face.tolerance:.3g})")


def _nearest_on_polygons(loops, q):
    """For points q (K, 2): the nearest point of the closed polygons' edges."""
    a = np.concatenate(loops)
    b = np.concatenate([np.roll(loop, -1, axis=0) for loop in loops])
    e = b - a
    ee = np.maximum(np.sum(e * e, axis=1), 1e-300)
    s = np.clip(np.einsum("kij,ij->ki", q[:, None, :] - a, e) / ee, 0.0, 1.0)
    p = a + s[..., None] * e
    return p[np.arange(len(q)), np.argmin(np.sum((q[:, None, :] - p) ** 2, axis=2), axis=1)]


def swept_faces_with_holes():
    """A wavy B-spline wall extruded, and a B-spline vase revolved, each with a
    round hole cut through: curved pcurves (intersections) on extrusion and
    revolution faces."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakePrism, BRepPrimAPI_MakeRevol
    from OCP.TopoDS import TopoDS_Compound
    from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt, gp_Vec

    wall = cad_parts._interpolated_edge([(x, 0, 0.6 * math.sin(x)) for x in np.linspace(0, 6, 9)])
    prism = BRepPrimAPI_MakePrism(wall, gp_Vec(0, 5, 0)).Shape()
    hole = BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(3, 2.5, -3), gp_Dir(0, 0, 1)), 1.2, 6).Shape()
    vase = cad_parts._interpolated_edge([(1 + 0.3 * math.sin(2 * z), 0, z) for z in np.linspace(0, 4, 7)])
    turned = BRepPrimAPI_MakeRevol(vase, gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)), 2 * math.pi).Shape()
    bore = BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(-3, 0, 2), gp_Dir(1, 0, 0)), 0.5, 6).Shape()
    compound = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(compound)
    builder.Add(compound, BRepAlgoAPI_Cut(prism, hole).Shape())
    builder.Add(compound, BRepAlgoAPI_Cut(turned, bore).Shape())
    return compound


def flattening_error(part, rng) -> tuple[float, int, float]:
    """The certified flattening (cad._flatten_arcs) by direct evaluation: the
    largest distance in space from points of every curved pcurve, mapped through
    Open CASCADE's surface, to the polygon's nearest point mapped likewise, and
    from points of the polygons' edges to the pcurves they flatten; how many
    points; the bound."""
    from OCP.BRepAdaptor import BRepAdaptor_Curve2d, BRepAdaptor_Surface
    from OCP.Geom2dAPI import Geom2dAPI_ProjectPointOnCurve
    from OCP.GeomAbs import GeomAbs_Line
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.gp import gp_Pnt2d

    bound = cad.FLATTENING * part.diagonal * (1 + 1e-6) + 1e-12 * part.diagonal
    worst, checked = 0.0, 0
    for face in part.faces:
        surface = BRepAdaptor_Surface(face.shape)

        def space(uv):
            return np.array([surface.Value(float(u), float(v)).Coord() for u, v in uv])

        loops = face.loops
        if face.mirrored:
            s = face.range[0] + face.range[1]
            loops = [np.column_stack([s - loop[:, 0], loop[:, 1]]) for loop in loops]
        curves = []
        explorer = TopExp_Explorer(face.shape, TopAbs_EDGE)
        while explorer.More():
            c2d = BRepAdaptor_Curve2d(TopoDS.Edge(explorer.Current()), face.shape)
            if c2d.GetType() != GeomAbs_Line:
                curves.append(c2d)
            explorer.Next()
        for c2d in curves:
            ts = c2d.FirstParameter() + rng.random(16) * (c2d.LastParameter() - c2d.FirstParameter())
            q = np.array([c2d.Value(float(t)).Coord() for t in ts])
            gap = np.linalg.norm(space(q) - space(_nearest_on_polygons(loops, q)), axis=1)
            worst, checked = max(worst, float(gap.max())), checked + len(q)
        # the other way: points along polygon edges, to the nearest pcurve
        if curves:
            pts = np.concatenate(loops)
            nxt = np.concatenate([np.roll(loop, -1, axis=0) for loop in loops])
            pick = rng.integers(0, len(pts), 16)
            f = rng.random((16, 1))
            q = pts[pick] + f * (nxt[pick] - pts[pick])
            for point in q:
                best = np.inf
                for c2d in curves:
                    proj = Geom2dAPI_ProjectPointOnCurve(gp_Pnt2d(*point), c2d.Curve(),
                                                         c2d.FirstParameter(), c2d.LastParameter())
                    if proj.NbPoints():
                        on = np.array(proj.NearestPoint().Coord())
                        best = min(best, float(np.linalg.norm(space([point]) - space([on]))))
                if best < 10 * bound:  # an edge point of a line pcurve has its own exact one
                    worst, checked = max(worst, best), checked + 1
    return worst, checked, bound


@pytest.mark.parametrize("name", PARTS + ["swept_with_holes"])
def test_loops_within_the_flattening_bound(imported, name):
    """Every trim polygon within FLATTENING x the diagonal of its pcurves, in
    space, on the test parts and on extrusion and revolution faces with holes."""
    part = (cad.part_from_shape(swept_faces_with_holes(), name) if name == "swept_with_holes"
            else imported(name)[1])
    worst, checked, bound = flattening_error(part, np.random.default_rng(RNG_SEED))
    assert checked >= 16
    assert worst <= bound, f"{name}: a trim polygon {worst:.3g} from its pcurve (bound {bound:.3g})"


@pytest.mark.parametrize("name", PARTS)
def test_trimmed_area_matches_occ(imported, name):
    shape, part, back, faces = imported(name)
    areas = [check_area(ff, name) for ff in faces]
    total = cad_parts.occ_area(shape)
    assert abs(sum(areas) - total) <= 1e-4 * total


# ---------------------------------------------------------------------------
#  Reversed faces of every kind: the parts turned inside out
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["revolved_profile", "lofted_solid"])
def test_reversed_shapes_mirror_u(tmp_path, name):
    """shape.Reversed() reverses every face (B-spline patches and the spline
    spans of a revolution too): the file's F_u x F_v follows OCC's oriented
    normal, and the loops still bound the same area."""
    from OCP.TopAbs import TopAbs_REVERSED

    shape = cad_parts.build(name).Reversed()
    part = cad.part_from_shape(shape, name)
    assert all(f.mirrored == (f.shape.Orientation() == TopAbs_REVERSED) for f in part.faces)
    assert any(f.mirrored and f.type in ("bspline", "revolution") for f in part.faces)
    rng = np.random.default_rng(RNG_SEED)
    for ff in file_faces(part, tmp_path / "reversed.vsp"):
        check_points_and_normals(ff, 40, rng, part.diagonal, name)
        check_area(ff, name)


def swept_faces():
    """Faces on surfaces of revolution and extrusion of every basis the importer
    writes (line, circle, ellipse, Bezier, B-spline, a periodic B-spline whose
    face leaves its base period), each also reversed."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.GeomAPI import GeomAPI_Interpolate
    from OCP.Geom import (Geom_BezierCurve, Geom_Circle, Geom_Ellipse, Geom_Line,
                          Geom_SurfaceOfLinearExtrusion, Geom_SurfaceOfRevolution)
    from OCP.collections import Array1_gp_Pnt, HArray1_gp_Pnt
    from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt

    axis = gp_Ax1(gp_Pnt(1, -2, 0.5), gp_Dir(0.2, 0.1, 1))
    bezier_poles = Array1_gp_Pnt(1, 4)
    for i, p in enumerate([(3, 0, 0), (4, 0.5, 1), (2.5, -0.5, 2), (3.5, 0, 3)], 1):
        bezier_poles.SetValue(i, gp_Pnt(*p))
    loop = HArray1_gp_Pnt(1, 6)
    for i in range(6):
        a = 2 * math.pi * i / 6
        loop.SetValue(i + 1, gp_Pnt(2 * math.cos(a), 1.2 * math.sin(a) + 0.3 * math.cos(3 * a), 0))
    periodic = GeomAPI_Interpolate(loop, True, 1e-9)
    periodic.Perform()
    spline = periodic.Curve()
    t0, t1 = spline.FirstParameter(), spline.LastParameter()
    frame = gp_Ax2(gp_Pnt(3, 0, 1), gp_Dir(0.3, 1, 0.2), gp_Dir(1, -0.3, 0))
    cases = [
        (Geom_SurfaceOfRevolution(Geom_Line(gp_Pnt(3, 0, 0), gp_Dir(0.4, 0.3, 1)), axis), (0, 4.5, -1, 2)),
        (Geom_SurfaceOfRevolution(Geom_Circle(frame, 0.7), axis), (0, 2 * math.pi, 0, 2 * math.pi)),
        (Geom_SurfaceOfRevolution(Geom_Ellipse(frame, 0.9, 0.4), axis), (0.5, 5.0, 0.2, 5.0)),
        (Geom_SurfaceOfRevolution(Geom_BezierCurve(bezier_poles), axis), (0, 5.5, 0.1, 0.9)),
        (Geom_SurfaceOfLinearExtrusion(Geom_Ellipse(frame, 1.5, 0.6), gp_Dir(0.1, 0.2, 1)), (0, 5.9, 0, 3)),
        (Geom_SurfaceOfLinearExtrusion(Geom_Circle(frame, 1.1), gp_Dir(0, 0.3, 1)), (1, 4, -1, 1)),
        (Geom_SurfaceOfLinearExtrusion(spline, gp_Dir(0, -0.2, 1)),
         (t0 + 0.3 * (t1 - t0), t0 + 1.3 * (t1 - t0), 0, 2)),
    ]
    faces = [BRepBuilderAPI_MakeFace(surface, *map(float, bounds), 1e-7).Face() for surface, bounds in cases]
    return faces + [f.Reversed() for f in faces]


def rectangle_area(face) -> float:
    """The area of a face that is its surface's whole (u, v) rectangle, from OCC's
    derivatives by 20-point Gauss-Legendre on 16 x 4 cells."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools
    from OCP.gp import gp_Pnt, gp_Vec

    s = BRepAdaptor_Surface(face)
    u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
    x, w = np.polynomial.legendre.leggauss(20)
    us = (u0 + (u1 - u0) * (np.arange(16)[:, None] + (x + 1) / 2) / 16).ravel()
    vs = (v0 + (v1 - v0) * (np.arange(4)[:, None] + (x + 1) / 2) / 4).ravel()
    wu = np.tile(w, 16) * (u1 - u0) / 32
    wv = np.tile(w, 4) * (v1 - v0) / 8
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    total = 0.0
    for u, a in zip(us, wu):
        for v, b in zip(vs, wv):
            s.D1(float(u), float(v), p, du, dv)
            total += a * b * du.Crossed(dv).Magnitude()
    return total


def test_swept_surfaces_of_every_basis(tmp_path):
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Compound

    compound = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(compound)
    for face in swept_faces():
        builder.Add(compound, face)
    part = cad.part_from_shape(compound, "swept")
    assert part.counts() == {"revolution": 8, "extrusion": 6}
    spans = [len(f.surfaces) for f in part.faces]
    assert spans[3] == 1 and spans[6] >= 7, spans      # a Bezier: one span; the periodic spline: all, twice round
    rng = np.random.default_rng(RNG_SEED)
    # BRepGProp misjudges some of these (an extrusion of an ellipse by 3 %): the
    # truth is OCC's own F_u x F_v integrated over the face, a (u, v) rectangle
    truth = [rectangle_area(f.shape) for f in part.faces[: len(part.faces) // 2]] * 2
    for ff, area in zip(file_faces(part, tmp_path / "swept.vsp"), truth):
        check_points_and_normals(ff, 40, rng, part.diagonal, "swept")
        check_area(ff, "swept", area)


def test_trimmed_rational_and_nurbs_faces(tmp_path):
    """A rectangular trim of a cylinder is written as the cylinder; a rational
    Bezier face is one weighted patch; the filleted box and a cylinder converted
    to NURBS (BRepBuilderAPI_NurbsConvert: rational B-spline faces, the
    cylinder's side periodic) keep their points, normals and areas."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace, BRepBuilderAPI_NurbsConvert
    from OCP.Geom import Geom_BezierSurface, Geom_CylindricalSurface, Geom_RectangularTrimmedSurface
    from OCP.TopoDS import TopoDS_Compound
    from OCP.collections import Array2_double, Array2_gp_Pnt
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Ax3, gp_Dir, gp_Pnt

    trimmed = Geom_RectangularTrimmedSurface(
        Geom_CylindricalSurface(gp_Ax3(gp_Pnt(1, 2, 3), gp_Dir(0, 1, 1)), 2.0), 0.5, 2.5, -1.0, 1.5)
    poles, weights = Array2_gp_Pnt(1, 3, 1, 4), Array2_double(1, 3, 1, 4)
    for i in range(3):
        for j in range(4):
            poles.SetValue(i + 1, j + 1, gp_Pnt(2 * i, 1.5 * j, math.sin(i + 2 * j)))
            weights.SetValue(i + 1, j + 1, 1.0 + 0.5 * ((i + j) % 2))
    compound = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(compound)
    for surface in (trimmed, Geom_BezierSurface(poles, weights)):
        face = BRepBuilderAPI_MakeFace(surface, 1e-7).Face()
        builder.Add(compound, face)
        builder.Add(compound, face.Reversed())
    for solid in (cad_parts.build("filleted_box"),
                  BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(0, 0, 0), gp_Dir(1, 0, 1)), 3.0, 4.0).Shape()):
        builder.Add(compound, BRepBuilderAPI_NurbsConvert(solid, True).Shape())
    part = cad.part_from_shape(compound, "forms")
    assert [f.type for f in part.faces[:4]] == ["cylinder", "cylinder", "bezier", "bezier"]
    assert part.counts()["bspline"] == 26 + 3
    periodic = part.faces[-3]   # the cylinder's side: a periodic B-spline, all round
    assert periodic.range[1] - periodic.range[0] == pytest.approx(2 * math.pi)
    bezier = part.faces[2].surfaces[0]
    assert bezier.degrees == (2, 3) and np.ptp(bezier.points[..., 3]) == 0.5
    assert any(np.ptp(s.points[..., 3]) > 0.1 for f in part.faces[4:] for s in f.surfaces)
    # BRepGProp is 0.27 % off on the NURBS cylinder's side, 0.16 % on its caps:
    # their truths are 2 pi r h and pi r^2
    exact = [None] * (len(part.faces) - 3) + [2 * math.pi * 3 * 4] + [math.pi * 9] * 2
    rng = np.random.default_rng(RNG_SEED)
    for ff, area in zip(file_faces(part, tmp_path / "forms.vsp"), exact):
        check_points_and_normals(ff, 30, rng, part.diagonal, "forms")
        check_area(ff, "forms", area)


# ---------------------------------------------------------------------------
#  Assemblies and colours
# ---------------------------------------------------------------------------

def test_assembly_placements_and_colors(tmp_path):
    offsets = ((0.0, 0.0, 0.0), (50.0, 0.0, 5.0))
    step = cad_parts.colored_assembly(tmp_path / "assembly.step", offsets)
    part = cad.read_step(step)
    n = len(cad.shape_faces(cad_parts.build("filleted_box")))
    assert len(part.faces) == 2 * n
    np.testing.assert_allclose(part.bounds[0], [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(part.bounds[1], [80, 20, 17], atol=1e-6)
    # colours come back in linear RGB (the file holds sRGB); float precision in OCC
    assert len(part.colors) == 2
    np.testing.assert_allclose(part.colors[0], (0.9, 0.1, 0.1), atol=1e-6)
    np.testing.assert_allclose(part.colors[1], (0.1, 0.2, 0.8), atol=1e-6)
    # the first face of each instance has its own colour, the others the part's
    assert [f.color for f in part.faces] == ([0] + [1] * (n - 1)) * 2
    # the second instance is the first moved by its offset
    ff0 = FileFace(cad.read_part(cad.write_part(part, tmp_path / "a.vsp")).faces[0])
    ff1 = FileFace(cad.read_part(tmp_path / "a.vsp").faces[n])
    u0, u1, v0, v1 = ff0.face.range
    u, v = np.array([(u0 + u1) / 2]), np.array([(v0 + v1) / 2])
    np.testing.assert_allclose(ff1.eval(u, v) - ff0.eval(u, v), [offsets[1]], atol=1e-9)


def test_part_without_colors_writes_none(imported):
    _, part, back, _ = imported("filleted_box")
    assert back.colors == [] and all(f.color == -1 for f in back.faces)


# ---------------------------------------------------------------------------
#  The benchmark part and Open CASCADE's reference mesh
# ---------------------------------------------------------------------------

def test_benchmark_part_has_fifty_faces_with_bsplines(tmp_path):
    step = cad_parts.benchmark_part(tmp_path / "benchmark.step")
    out = cad.import_step(step)
    assert out == step.with_suffix(".vsp")
    counts = cad.read_part(out).counts()
    assert sum(counts.values()) >= 50 and counts.get("bspline", 0) >= 4
    assert {"plane", "cylinder", "sphere", "torus"} <= set(counts)


def test_reference_mesh_is_outward_and_in_face_order(imported, tmp_path):
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    shape, part, _, _ = imported("filleted_box")
    step = cad_parts.write_step(shape, tmp_path / "box.step")
    vertices, triangles, face = cad_parts.reference_mesh(step, 1e-4)
    assert face.shape == (len(triangles),) and set(face) == set(range(len(part.faces)))
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    # outward winding: the closed mesh's signed volume is the solid's
    volume = float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c)))) / 6
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    assert abs(volume - props.Mass()) <= 1e-3 * props.Mass()
    areas = np.bincount(face, np.linalg.norm(cross, axis=1) / 2)
    truth = [cad_parts.occ_area(f.shape) for f in part.faces]
    np.testing.assert_allclose(areas, truth, rtol=1e-2)
    v2, t2, f2 = cad_parts.reference_mesh(shape, 1e-4)
    assert len(t2) == len(triangles) and np.array_equal(f2, face)


# ---------------------------------------------------------------------------
#  Bad input
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def box_step(tmp_path_factory):
    return cad_parts.filleted_box(tmp_path_factory.mktemp("bad") / "box.step")


def _expect_error(path, *words):
    with pytest.raises(cad.CadError) as info:
        cad.import_step(path, path.with_suffix(".vsp"))
    message = str(info.value)
    assert str(path) in message, message
    for w in words:
        assert w in message, message
    assert not path.with_suffix(".vsp").exists(), "a partial output file was left"
    assert not list(path.parent.glob(".*.tmp")), "a temporary file was left"
    return message


def test_missing_file(tmp_path):
    _expect_error(tmp_path / "nothing.step", "no such file")


def test_not_a_step_file(tmp_path):
    path = tmp_path / "notes.step"
    path.write_text("solid cube\n  facet normal 0 0 1\nendsolid\n")
    _expect_error(path, "not a STEP file")


def test_truncated_step_file(tmp_path, box_step):
    path = tmp_path / "truncated.step"
    data = box_step.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _expect_error(path, "truncated")


def test_corrupted_step_file(tmp_path, box_step):
    text = box_step.read_text()
    start = text.index("DATA;") + 3000
    path = tmp_path / "garbled.step"
    path.write_text(text[:start] + "#@!$ (((garbage;\n" + text[start + 400:])
    _expect_error(path, "corrupted")


def test_step_file_with_broken_references(tmp_path, box_step):
    text = box_step.read_text()
    path = tmp_path / "dangling.step"
    path.write_text(re.sub(r"ADVANCED_FACE\('',\(#\d+\)", "ADVANCED_FACE('',(#987654321)", text,
                           count=3))
    _expect_error(path, "corrupted")


def test_step_file_without_shapes(tmp_path, box_step):
    text = box_step.read_text()
    path = tmp_path / "empty.step"
    path.write_text(text[:text.index("DATA;")] + "DATA;\nENDSEC;\nEND-ISO-10303-21;\n")
    _expect_error(path, "no shape")


def test_unconvertible_face_is_named(tmp_path):
    """An offset surface (of a Bezier patch) has no exact form here: the error
    names the face's index and type."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.Geom import Geom_BezierSurface, Geom_OffsetSurface
    from OCP.collections import Array2_gp_Pnt
    from OCP.gp import gp_Pnt

    poles = Array2_gp_Pnt(1, 3, 1, 3)
    for i in range(3):
        for j in range(3):
            poles.SetValue(i + 1, j + 1, gp_Pnt(i, j, 0.3 * ((i - 1) ** 2 - (j - 1) ** 2)))
    surface = Geom_OffsetSurface(Geom_BezierSurface(poles), 0.25)
    face = BRepBuilderAPI_MakeFace(surface, 0.0, 1.0, 0.0, 1.0, 1e-7).Face()
    path = cad_parts.write_step(face, tmp_path / "offset.step")
    message = _expect_error(path, "face 0", "OffsetSurface")
    assert "B-spline" in message


def test_missing_extra_says_how_to_install(monkeypatch, box_step, tmp_path):
    monkeypatch.setitem(sys.modules, "OCP", None)   # `import OCP` now fails
    with pytest.raises(cad.CadError) as info:
        cad.import_step(box_step, tmp_path / "box.vsp")
    assert isinstance(info.value, ImportError)
    assert "pip install .[cad]" in str(info.value)


# ---------------------------------------------------------------------------
#  The command line, the cache and STEP files as scenes
# ---------------------------------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "vecsurf", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_cli_import(box_step, tmp_path):
    out = tmp_path / "box.vsp"
    r = _cli("import", box_step, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "26 faces (6 plane, 12 cylinder, 8 sphere)" in r.stdout and str(out) in r.stdout
    assert cad.read_part(out).counts() == EXPECTED_TYPES["filleted_box"]
    bad = tmp_path / "bad.step"
    bad.write_text("not a step file\n")
    r = _cli("import", bad)
    assert r.returncode == 1 and "not a STEP file" in r.stderr and "Traceback" not in r.stderr
    assert not bad.with_suffix(".vsp").exists()


def test_conversion_is_cached_by_content(box_step, tmp_path, monkeypatch):
    monkeypatch.setenv("VECSURF_CACHE", str(tmp_path / "cache"))
    first = cad.cached_part_file(box_step)
    assert first.parent == tmp_path / "cache"
    assert first.name == f"{cad.file_sha256(box_step)}-v{cad.IMPORTER_VERSION}.vsp"
    stamp = first.stat().st_mtime_ns
    copy = tmp_path / "same.stp"
    copy.write_bytes(box_step.read_bytes())
    assert cad.cached_part_file(copy) == first and first.stat().st_mtime_ns == stamp


def test_step_scene_frames_the_part(box_step, tmp_path, monkeypatch):
    monkeypatch.setenv("VECSURF_CACHE", str(tmp_path / "cache"))
    scene = cad.part_scene(box_step)
    (shape,) = scene.iter("shape")
    assert shape.get("type") == "vectorsurface"
    (filename,) = [p for p in shape if p.get("name") == "filename"]
    assert Path(filename.get("value")) == cad.cached_part_file(box_step)
    lookat = scene.find("sensor/transform/lookat")
    origin = np.array([float(x) for x in lookat.get("origin").split(",")])
    target = np.array([float(x) for x in lookat.get("target").split(",")])
    np.testing.assert_allclose(target, [15, 10, 6], atol=1e-9)
    assert np.linalg.norm(origin - target) > 2 * 19   # outside the box's sphere
    # colours: a fixed one now; the mesh_attribute path once the plugin has face_color
    assert scene.find("shape/bsdf/rgb").get("name") == "reflectance"
    steps = cad_parts.colored_assembly(tmp_path / "asm.step")
    textured = cad.part_scene(steps, face_colors=True)
    tex = textured.find("shape/bsdf/texture")
    assert tex.get("type") == "mesh_attribute"
    assert tex.find("string").get("value") == cad.FACE_COLOR_ATTRIBUTE
    assert "face_" in cad.FACE_COLOR_ATTRIBUTE   # Mitsuba's rule for attribute names


def test_xml_scene_step_filename_is_converted(box_step, tmp_path, monkeypatch):
    import xml.etree.ElementTree as ET

    monkeypatch.setenv("VECSURF_CACHE", str(tmp_path / "cache"))
    root = ET.fromstring('<scene version="3.0.0"><shape type="vectorsurface">'
                         f'<string name="filename" value="{box_step.name}"/></shape></scene>')
    assert cad.convert_step_references(root, [box_step.parent]) == 1
    value = root.find("shape/string").get("value")
    assert Path(value) == cad.cached_part_file(box_step)
    missing = ET.fromstring('<shape type="vectorsurface"><string name="filename" '
                            'value="gone.step"/></shape>')
    with pytest.raises(cad.CadError, match="gone.step"):
        cad.convert_step_references(missing, [tmp_path])
