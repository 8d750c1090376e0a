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
    at the surfaces' v edges and integrated by Gauss-Legendre."""
    loops = ff.face.loops
    a = np.concatenate(loops)
    b = np.concatenate([np.roll(loop, -1, axis=0) for loop in loops])
    lo, hi = a[:, 0].min(), a[:, 0].max()
    breaks = np.unique(np.concatenate([a[:, 0], ff.rects[:, :2].ravel(), np.linspace(lo, hi, 65)]))
    breaks = breaks[(breaks >= lo) & (breaks <= hi)]
    v_cuts = np.unique(ff.rects[:, 2:].ravel())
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
            vsp = cad.write_part(part, folder / f"{name}.vsp")
            back = cad.read_part(vsp)
            faces = []
            for mem, rec in zip(part.faces, back.faces):
                rec.shape = mem.shape
                rec.shape_orientation = mem.shape.Orientation()
                faces.append(FileFace(rec))
            cache[name] = (shape, part, back, faces)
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


@pytest.mark.parametrize("name", PARTS)
def test_surfaces_and_normals_match_occ(imported, name):
    from OCP.TopAbs import TopAbs_REVERSED

    shape, part, back, faces = imported(name)
    rng = np.random.default_rng(RNG_SEED)
    tol = 1e-9 * part.diagonal
    per_face = max(20, 400 // len(faces))
    for ff in faces:
        uv = inside_samples(ff.face.shape, per_face, rng)
        p_occ, n_occ = occ_points(ff.face.shape, uv)
        fuv = to_file_uv(ff, uv)
        p, fu, fv = ff.derivatives(fuv[:, 0], fuv[:, 1])
        err = np.linalg.norm(p - p_occ, axis=1).max()
        assert err <= tol, f"{name} face {ff.face.step_index} ({ff.face.type}): off by {err:.3g}"
        n = np.cross(fu, fv)
        size = np.linalg.norm(n, axis=1)
        ok = size > 1e-6 * size.max()      # away from poles
        cos = np.sum(n[ok] * n_occ[ok], axis=1) / size[ok]
        assert cos.min() > 1 - 1e-6, (f"{name} face {ff.face.step_index} ({ff.face.type}, "
                                      f"{'reversed' if ff.face.shape_orientation == TopAbs_REVERSED else 'forward'}): "
                                      f"normal off, cos {cos.min():.6f}")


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
            classifier.Perform(gp_Pnt(*(q - delta * d)), 1e-9 * part.diagonal)
            assert classifier.State() == TopAbs_IN, f"{name} face {ff.face.step_index}: not in"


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


@pytest.mark.parametrize("name", PARTS)
def test_trimmed_area_matches_occ(imported, name):
    shape, part, back, faces = imported(name)
    areas = np.array([trimmed_area(ff) for ff in faces])
    truth = np.array([cad_parts.occ_area(ff.face.shape) for ff in faces])
    worst = int(np.argmax(np.abs(areas - truth) / truth))
    assert abs(areas[worst] - truth[worst]) <= 1e-4 * truth[worst], \
        f"{name} face {worst} ({faces[worst].face.type}): area {areas[worst]} vs {truth[worst]}"
    total = cad_parts.occ_area(shape)
    assert abs(areas.sum() - total) <= 1e-4 * total
