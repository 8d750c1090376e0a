"""CAD parts from STEP files: every face an exact vector surface trimmed by loops.

``import_step("part.step")`` reads a STEP file (AP203, AP214, AP242: solids,
shells, compounds and assemblies with their placements) with Open CASCADE and
writes the part file (``.vsp``, docs/cad.md) that ``vectorsurface`` traces:

- planes, cylinders, cones, spheres and tori become ``expression`` surfaces in
  the face's own (u, v) parameters, as Open CASCADE defines them (ElSLib), so
  that the face's pcurves are exact in them;
- surfaces of revolution and of linear extrusion likewise, their basis curve
  written directly when it is a line, circle or ellipse, and as one expression
  surface per rational Bezier span (the Bernstein form written out) when it is
  a B-spline or Bezier curve;
- B-spline and Bezier faces become rational Bezier ``patch`` surfaces, split
  at the knots;
- each wire of a face becomes a polygon in (u, v), flattened so that, mapped
  through the surface, it stays within 1e-7 of the part's diagonal of the true
  boundary.

Faces that the STEP file reverses have u mirrored (u -> u_min + u_max - u) so
that F_u x F_v points out of the solid. Open CASCADE comes from the ``cad``
extra (``pip install .[cad]``, the ``cadquery-ocp-novtk`` wheel); this module
imports without it and says so when a function needs it.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Bumped whenever the importer writes different files for the same STEP
#: input: it is part of the cache key of converted files.
IMPORTER_VERSION = "2"

#: The part file's format version (its first line).
FORMAT_VERSION = 1

#: How far the trim polygons may stray from the true boundary, in space, as a
#: fraction of the part's bounding-box diagonal.
FLATTENING = 1e-7

STEP_SUFFIXES = (".step", ".stp")

FACE_TYPES = ("plane", "cylinder", "cone", "sphere", "torus", "revolution", "extrusion",
              "bspline", "bezier")


class CadError(ValueError):
    """A STEP file that cannot be imported: the message names the file and what to do."""


class CadExtraMissing(CadError, ImportError):
    """Open CASCADE (the ``cad`` extra) is not installed."""


def require_occ() -> None:
    """Raise CadExtraMissing unless Open CASCADE's Python wheel (OCP) imports."""
    try:
        import OCP  # noqa: F401
        from OCP.STEPCAFControl import STEPCAFControl_Reader  # noqa: F401
    except ImportError as e:
        raise CadExtraMissing(
            "vecsurf: reading STEP files needs Open CASCADE, which is not installed "
            f"({e}); install the CAD extra: pip install .[cad] "
            "(or pip install cadquery-ocp-novtk)") from e


@contextlib.contextmanager
def quiet_occ():
    """Keep Open CASCADE's readers and writers from printing to stdout: their
    messages go to the default messenger's printers, removed for the while."""
    from OCP.Message import Message

    messenger = Message.DefaultMessenger_s()
    printers = messenger.Printers()
    saved = [printers.Value(i) for i in range(1, printers.Size() + 1)]
    for p in saved:
        messenger.RemovePrinter(p)
    try:
        yield
    finally:
        for p in saved:
            messenger.AddPrinter(p)


# ---------------------------------------------------------------------------
#  The part in memory
# ---------------------------------------------------------------------------

@dataclass
class Surface:
    """One surface of a face: an expression (x, y, z in u, v) or a rational
    Bezier patch, over `rect` = (u0, u1, v0, v1) of the face's parameters."""
    kind: str                                  # "expression" or "patch"
    rect: tuple[float, float, float, float]
    xyz: tuple[str, str, str] = ("", "", "")   # expression
    points: np.ndarray | None = None           # patch: (n + 1, m + 1, 4), [j, i] = x y z w

    @property
    def degrees(self) -> tuple[int, int]:
        """(m, n): the patch's degrees along u and v."""
        return self.points.shape[1] - 1, self.points.shape[0] - 1


@dataclass
class Face:
    """A face record of the part file. `shape` (the located TopoDS_Face it came
    from) and `mirrored` (u mirrored: the face is reversed) are not written."""
    type: str
    step_index: int
    color: int
    tolerance: float
    range: tuple[float, float, float, float]
    loops: list[np.ndarray] = field(repr=False)        # each (M, 2): u v
    surfaces: list[Surface] = field(repr=False)
    mirrored: bool = False
    shape: object = field(default=None, repr=False)


@dataclass
class Part:
    colors: list[tuple[float, float, float]]
    faces: list[Face]
    source: str = ""
    bounds: tuple[np.ndarray, np.ndarray] | None = None   # the part's bounding box

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    def counts(self) -> dict[str, int]:
        """Faces by type, in FACE_TYPES order (types with no face left out)."""
        out = {}
        for t in FACE_TYPES:
            n = sum(1 for f in self.faces if f.type == t)
            if n:
                out[t] = n
        return out


@dataclass
class SourceFace:
    """A face as the STEP file gives it: located in part coordinates, with its
    colour (linear RGB) or None."""
    shape: object
    color: tuple[float, float, float] | None = None


# ---------------------------------------------------------------------------
#  Reading STEP
# ---------------------------------------------------------------------------

def _check_step_file(path: Path) -> None:
    if not path.exists():
        raise CadError(f"vecsurf: {path}: no such file; give the path of a STEP file "
                       "(.step or .stp)")
    if not path.is_file():
        raise CadError(f"vecsurf: {path} is not a file; give the path of a STEP file")
    with open(path, "rb") as fh:
        head = fh.read(256).lstrip(b"\xef\xbb\xbf \t\r\n")
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - 4096))
        tail = fh.read()
    if not head.upper().startswith(b"ISO-10303-21"):
        raise CadError(f"vecsurf: {path} is not a STEP file (it does not begin with "
                       "ISO-10303-21;); export the part as STEP AP203, AP214 or AP242")
    if b"END-ISO-10303-21" not in tail.upper():
        raise CadError(f"vecsurf: {path} is truncated (no END-ISO-10303-21; at its end); "
                       "export or copy the STEP file again")


def _read_document(path: Path):
    """The XCAF document of a STEP file, colours and names included."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPCAFControl import STEPCAFControl_Reader
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document

    _check_step_file(path)
    again = "the file is corrupted or truncated; export it again from the CAD tool"
    with quiet_occ():
        reader = STEPCAFControl_Reader()
        reader.SetColorMode(True)
        reader.SetNameMode(True)
        reader.SetLayerMode(False)
        status = reader.ReadFile(str(path))
        if status != IFSelect_RetDone:
            raise CadError(f"vecsurf: {path}: Open CASCADE could not read this STEP file "
                           f"({status.name}); {again}")
        step = reader.ChangeReader()
        roots = step.NbRootsForTransfer()
        if roots == 0:
            raise CadError(f"vecsurf: {path} holds no shape to transfer (no product with a "
                           f"shape representation); {again}")
        doc = TDocStd_Document(TCollection_ExtendedString("XmlXCAF"))
        if not reader.Transfer(doc):
            raise CadError(f"vecsurf: {path}: Open CASCADE could not transfer the STEP "
                           f"file's shapes; {again}")
        if step.NbShapes() < roots:
            raise CadError(f"vecsurf: {path}: {roots - step.NbShapes()} of its {roots} root "
                           f"shapes could not be transferred; {again}")
        fail = _first_failure(step.WS().ModelCheckList())
        if fail:
            raise CadError(f"vecsurf: {path}: the STEP reader failed: {fail}; {again}")
    return doc


def _first_failure(checks) -> str | None:
    """The first failure in a reader's check list: its message, and the entity's
    number in the model when it is one entity's."""
    if checks.IsEmpty(True):
        return None
    checks.Start()
    while checks.More():
        check = checks.Value()
        if check.NbFails():
            where = f" (entity {checks.Number()} of the model)" if checks.Number() > 0 else ""
            return str(check.CFail(1, True)).strip() + where
        checks.Next()
    return "a failed check"


def _color_of(style):
    if style is None or not style.IsSetColorSurf():
        return None
    from OCP.Quantity import Quantity_TOC_RGB

    # Quantity_Color holds linear RGB (the STEP reader converts the file's sRGB)
    r, g, b = style.GetColorSurf().Values(Quantity_TOC_RGB)
    return (float(r), float(g), float(b))


def _document_faces(doc) -> list[SourceFace]:
    """The faces of every leaf of the document's assembly tree, in depth-first
    order, each placed by its instance's accumulated location; within a leaf,
    TopExp_Explorer's face order. A face's colour is its own, else that of the
    smallest styled sub-shape holding it (shell, solid), else the instance's
    or its part's."""
    import OCP.XCAFPrs as xp
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher as TopTools_IndexedMapOfShape
    from OCP.TopExp import TopExp
    from OCP.TopoDS import TopoDS
    from OCP.XCAFDoc import XCAFDoc_ShapeTool
    from OCP.collections import IndexedDataMap_TopoDS_Shape_XCAFPrs_Style_TopTools_ShapeMapHasher

    faces = []
    walk = xp.XCAFPrs_DocumentExplorer(doc, xp.XCAFPrs_DocumentExplorerFlags_OnlyLeafNodes)
    while walk.More():
        node = walk.Current()
        prototype = XCAFDoc_ShapeTool.GetShape_s(node.RefLabel)
        inherited = _color_of(node.Style)
        if not prototype.IsNull():
            keys = TopTools_IndexedMapOfShape()
            TopExp.MapShapes_s(prototype, TopAbs_FACE, keys)
            own: list = [None] * (keys.Size() + 1)
            rank = [-1] * (keys.Size() + 1)
            styles = IndexedDataMap_TopoDS_Shape_XCAFPrs_Style_TopTools_ShapeMapHasher()
            xp.XCAFPrs.CollectStyleSettings_s(node.RefLabel, TopLoc_Location(), styles)
            for i in range(1, styles.Size() + 1):
                color = _color_of(styles.FindFromIndex(i))
                sub = styles.FindKey(i)
                if color is None:
                    continue
                level = int(sub.ShapeType())  # larger: smaller shape (FACE > SHELL > SOLID)
                inner = TopExp_Explorer(sub, TopAbs_FACE)
                while inner.More():
                    k = keys.FindIndex(inner.Current())
                    if k and level > rank[k]:
                        own[k], rank[k] = color, level
                    inner.Next()
            explorer = TopExp_Explorer(prototype, TopAbs_FACE)
            while explorer.More():
                face = TopoDS.Face(explorer.Current())
                k = keys.FindIndex(face)
                color = own[k] if k and own[k] is not None else inherited
                faces.append(SourceFace(TopoDS.Face(face.Moved(node.Location)), color))
                explorer.Next()
        walk.Next()
    return faces


def step_faces(path) -> list[SourceFace]:
    """The faces of a STEP file in the importer's order, located, with colours."""
    require_occ()
    path = Path(path)
    faces = _document_faces(_read_document(path))
    if not faces:
        raise CadError(f"vecsurf: {path} holds no faces (only points, curves or empty "
                       "shapes); export the part's solids or surfaces")
    return faces


def shape_faces(shape) -> list[SourceFace]:
    """The faces of an Open CASCADE shape, in TopExp_Explorer's order, no colours."""
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    out = []
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        out.append(SourceFace(TopoDS.Face(explorer.Current())))
        explorer.Next()
    return out


def faces_bounds(faces) -> tuple[np.ndarray, np.ndarray]:
    """The tight bounding box of faces (TopoDS_Face), without their tolerances."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    for face in faces:
        BRepBndLib.AddOptimal_s(face, box, False, False)
    return np.array(box.CornerMin().Coord()), np.array(box.CornerMax().Coord())


def faces_diagonal(faces) -> float:
    lo, hi = faces_bounds(faces)
    return float(np.linalg.norm(hi - lo))


# ---------------------------------------------------------------------------
#  Expressions
# ---------------------------------------------------------------------------

def _num(x: float) -> str:
    """A number of the surface language, 17 significant digits; negative ones
    in parentheses so that they can follow any operator."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"vecsurf.cad: a coefficient is not finite ({x})")
    s = f"{x:.17g}"
    return f"({s})" if s.startswith("-") else s


def _sum(terms) -> str:
    """c0 + c1*f1 + ...: terms are (coefficient, factor or None); zeros dropped."""
    parts = []
    for c, f in terms:
        if c == 0:
            continue
        if f is None:
            parts.append(_num(c))
        elif c == 1:
            parts.append(f)
        else:
            parts.append(f"{_num(c)}*{f}")
    return " + ".join(parts) if parts else "0"


def _vec(v) -> np.ndarray:
    return np.array(v.Coord(), dtype=np.float64)


def _frame(ax) -> tuple[np.ndarray, list[np.ndarray]]:
    """Origin and X, Y, main directions of an Ax2/Ax3. Y is taken as stored, so
    a left-handed Ax3 (Y = -(main x X)) comes out right."""
    return _vec(ax.Location()), [_vec(ax.XDirection()), _vec(ax.YDirection()), _vec(ax.Direction())]


def _in_frame(origin, axes, local) -> tuple[str, str, str]:
    """x, y, z of origin + sum_a local[a] * axes[a] (local: expressions or None)."""
    return tuple(_sum([(origin[k], None)] + [(axes[a][k], f"({e})")
                                              for a, e in enumerate(local) if e is not None])
                 for k in range(3))


@dataclass
class _CurveForm:
    """A space curve as expressions in a parameter: P(t) = origin + (sum_j
    vectors[j] g_j(t)) / denominator (None: 1)."""
    origin: np.ndarray
    terms: list[tuple[np.ndarray, str]]
    denominator: str | None = None

    def local(self, origin, axes) -> list[str]:
        """The curve's coordinates along `axes` about `origin`, as expressions."""
        out = []
        for e in axes:
            c = float(np.dot(self.origin - origin, e))
            if self.denominator is None:
                out.append(_sum([(c, None)] + [(float(np.dot(v, e)), f"({g})")
                                               for v, g in self.terms]))
            else:
                num = _sum([(float(np.dot(v, e)), g) for v, g in self.terms])
                out.append(f"{_num(c)} + ({num})/({self.denominator})")
        return out


def _conic_form(curve, t: str) -> _CurveForm | None:
    """Lines, circles and ellipses (a GeomAdaptor_Curve) in their own parameter."""
    from OCP.GeomAbs import GeomAbs_Circle, GeomAbs_Ellipse, GeomAbs_Line

    kind = curve.GetType()
    if kind == GeomAbs_Line:
        line = curve.Line()
        return _CurveForm(_vec(line.Location()), [(_vec(line.Direction()), t)])
    if kind == GeomAbs_Circle:
        c = curve.Circle()
        o, (x, y, _) = _frame(c.Position())
        return _CurveForm(o, [(c.Radius() * x, f"cos({t})"), (c.Radius() * y, f"sin({t})")])
    if kind == GeomAbs_Ellipse:
        e = curve.Ellipse()
        o, (x, y, _) = _frame(e.Position())
        return _CurveForm(o, [(e.MajorRadius() * x, f"cos({t})"),
                              (e.MinorRadius() * y, f"sin({t})")])
    return None


def _bernstein_form(points, weights, a: float, b: float, t: str) -> _CurveForm:
    """A rational Bezier span over [a, b] of the parameter t, written out:
    sum_i w_i P_i C(n,i) s^i (1-s)^(n-i) / sum_i w_i C(n,i) s^i (1-s)^(n-i), with
    s = (t - a)/(b - a) and 1 - s = (b - t)/(b - a) (no cancellation near b)."""
    n = len(points) - 1
    h = b - a
    s, r = f"(({t} - {_num(a)})/{_num(h)})", f"(({_num(b)} - {t})/{_num(h)})"

    def basis(i):
        factors = [f"{s}^{i}" if i > 1 else s if i == 1 else None,
                   f"{r}^{n - i}" if n - i > 1 else r if n - i == 1 else None]
        return "*".join(f for f in factors if f) or "1"

    rational = np.ptp(weights) > 1e-15 * np.max(weights)
    scale = weights if rational else np.ones(len(weights))
    origin = points[0]
    # P = P_0 + sum_i (P_i - P_0) w_i B_i / sum_i w_i B_i: the same curve, as sum_i w_i B_i / W = 1
    terms = [((points[i] - origin) * scale[i] * math.comb(n, i), basis(i)) for i in range(1, n + 1)]
    if not rational:
        return _CurveForm(origin, terms)
    den = _sum([(scale[i] * math.comb(n, i), basis(i)) for i in range(n + 1)])
    return _CurveForm(origin, terms, den)


# ---------------------------------------------------------------------------
#  Knot spans and patches
# ---------------------------------------------------------------------------

def _copies(breaks, lo: float, hi: float, period: float | None):
    """(index, shift) of every interval [breaks[i], breaks[i+1]] + shift that
    overlaps (lo, hi): shift 0, or multiples of `period` for a periodic one."""
    eps = 1e-12 * max(1.0, abs(lo), abs(hi), abs(breaks[-1] - breaks[0]))
    shifts = [0.0]
    if period:
        k0 = math.floor((lo - breaks[-1]) / period)
        k1 = math.ceil((hi - breaks[0]) / period)
        shifts = [k * period for k in range(k0, k1 + 1)]
    out = []
    for shift in shifts:
        for i in range(len(breaks) - 1):
            a, b = breaks[i] + shift, breaks[i + 1] + shift
            if b > lo + eps and a < hi - eps:
                out.append((i, shift))
    return sorted(out, key=lambda p: breaks[p[0]] + p[1])


def _non_periodic_curve(curve):
    """A non-periodic B-spline copy of a B-spline or Bezier adaptor's curve, and
    its period (None when not periodic)."""
    from OCP.GeomAbs import GeomAbs_BezierCurve
    from OCP.GeomConvert import GeomConvert

    if curve.GetType() == GeomAbs_BezierCurve:
        return GeomConvert.CurveToBSplineCurve_s(curve.Bezier()), None
    bs = curve.BSpline().Copy()  # OCP hands back the derived type
    period = bs.Period() if bs.IsPeriodic() else None
    if period:
        bs.SetNotPeriodic()
    return bs, period


def _curve_spans(curve, lo: float, hi: float, t: str):
    """A B-spline or Bezier curve over (lo, hi) of its parameter: a list of
    ((a, b), _CurveForm), one per rational Bezier span."""
    from OCP.GeomConvert import GeomConvert_BSplineCurveToBezierCurve
    from OCP.collections import Array1_double as TColStd_Array1OfReal

    bs, period = _non_periodic_curve(curve)
    conv = GeomConvert_BSplineCurveToBezierCurve(bs)
    knots = TColStd_Array1OfReal(1, conv.NbArcs() + 1)
    conv.Knots(knots)
    breaks = [knots.Value(i) for i in range(1, conv.NbArcs() + 2)]
    spans = []
    for i, shift in _copies(breaks, lo, hi, period):
        arc = conv.Arc(i + 1)
        # a periodic curve repeats its poles: a shifted copy differs only in its interval
        pts = np.array([_vec(arc.Pole(k)) for k in range(1, arc.NbPoles() + 1)])
        w = np.array([arc.Weight(k) for k in range(1, arc.NbPoles() + 1)])
        a, b = breaks[i] + shift, breaks[i + 1] + shift
        spans.append(((a, b), _bernstein_form(pts, w, a, b, t)))
    return spans


def _bezier_patches(face_surface, bounds):
    """A B-spline or Bezier surface (adaptor) as (rect, points (n+1, m+1, 4))
    rational Bezier patches, those overlapping the face's UV bounds."""
    from OCP.GeomAbs import GeomAbs_BezierSurface
    from OCP.GeomConvert import GeomConvert_BSplineSurfaceToBezierSurface
    from OCP.collections import Array1_double as TColStd_Array1OfReal

    umin, umax, vmin, vmax = bounds
    if face_surface.GetType() == GeomAbs_BezierSurface:
        patch = face_surface.Bezier()
        return [((0.0, 1.0, 0.0, 1.0), _patch_points(patch))]
    bs = face_surface.BSpline().Copy()  # OCP hands back the derived type
    uperiod = bs.UPeriod() if bs.IsUPeriodic() else None
    vperiod = bs.VPeriod() if bs.IsVPeriodic() else None
    if uperiod:
        bs.SetUNotPeriodic()
    if vperiod:
        bs.SetVNotPeriodic()
    conv = GeomConvert_BSplineSurfaceToBezierSurface(bs)
    nu, nv = conv.NbUPatches(), conv.NbVPatches()
    uk, vk = TColStd_Array1OfReal(1, nu + 1), TColStd_Array1OfReal(1, nv + 1)
    conv.UKnots(uk)
    conv.VKnots(vk)
    ub = [uk.Value(i) for i in range(1, nu + 2)]
    vb = [vk.Value(i) for i in range(1, nv + 2)]
    out = []
    for i, su in _copies(ub, umin, umax, uperiod):
        for j, sv in _copies(vb, vmin, vmax, vperiod):
            rect = (ub[i] + su, ub[i + 1] + su, vb[j] + sv, vb[j + 1] + sv)
            out.append((rect, _patch_points(conv.Patch(i + 1, j + 1))))
    return out


def _patch_points(patch) -> np.ndarray:
    """A Geom_BezierSurface's poles and weights as [j, i] = x y z w (i along u)."""
    m, n = patch.NbUPoles(), patch.NbVPoles()
    pts = np.empty((n, m, 4))
    for i in range(1, m + 1):
        for j in range(1, n + 1):
            pts[j - 1, i - 1, :3] = patch.Pole(i, j).Coord()
            pts[j - 1, i - 1, 3] = patch.Weight(i, j)
    return pts


# ---------------------------------------------------------------------------
#  Surfaces of a face
# ---------------------------------------------------------------------------

def _type_names():
    from OCP import GeomAbs as g

    return {
        g.GeomAbs_Plane: "plane", g.GeomAbs_Cylinder: "cylinder", g.GeomAbs_Cone: "cone",
        g.GeomAbs_Sphere: "sphere", g.GeomAbs_Torus: "torus",
        g.GeomAbs_SurfaceOfRevolution: "revolution", g.GeomAbs_SurfaceOfExtrusion: "extrusion",
        g.GeomAbs_BSplineSurface: "bspline", g.GeomAbs_BezierSurface: "bezier",
    }


def _elementary(kind: str, s, U: str, V: str) -> tuple[str, str, str]:
    """Planes, cylinders, cones, spheres and tori (ElSLib's parametrizations)."""
    if kind == "plane":
        o, axes = _frame(s.Plane().Position())
        return _in_frame(o, axes, [U, V, None])
    if kind == "cylinder":
        c = s.Cylinder()
        o, axes = _frame(c.Position())
        r = _num(c.Radius())
        return _in_frame(o, axes, [f"{r}*cos({U})", f"{r}*sin({U})", V])
    if kind == "cone":
        c = s.Cone()
        o, axes = _frame(c.Position())
        ang = c.SemiAngle()
        radius = f"({_sum([(c.RefRadius(), None), (math.sin(ang), V)])})"
        return _in_frame(o, axes, [f"{radius}*cos({U})", f"{radius}*sin({U})",
                                   _sum([(math.cos(ang), V)])])
    if kind == "sphere":
        c = s.Sphere()
        o, axes = _frame(c.Position())
        r = _num(c.Radius())
        return _in_frame(o, axes, [f"{r}*cos({V})*cos({U})", f"{r}*cos({V})*sin({U})",
                                   f"{r}*sin({V})"])
    if kind == "torus":
        c = s.Torus()
        o, axes = _frame(c.Position())
        radius = f"({_num(c.MajorRadius())} + {_num(c.MinorRadius())}*cos({V}))"
        return _in_frame(o, axes, [f"{radius}*cos({U})", f"{radius}*sin({U})",
                                   f"{_num(c.MinorRadius())}*sin({V})"])
    raise AssertionError(kind)


def _revolved(axis_origin, axis_dir, form: _CurveForm, U: str) -> tuple[str, str, str]:
    """The curve `form` (in v) turned by the angle U about the axis:
    (a cos U - b sin U) X + (a sin U + b cos U) Y + c A about the axis' origin,
    with (a, b, c) the curve's coordinates in a frame X, Y = A x X, A."""
    a_dir = axis_dir / np.linalg.norm(axis_dir)
    helper = np.eye(3)[int(np.argmin(np.abs(a_dir)))]
    x_dir = np.cross(helper, a_dir)
    x_dir /= np.linalg.norm(x_dir)
    y_dir = np.cross(a_dir, x_dir)
    a, b, c = form.local(axis_origin, [x_dir, y_dir, a_dir])
    return _in_frame(axis_origin, [x_dir, y_dir, a_dir],
                     [f"({a})*cos({U}) - ({b})*sin({U})", f"({a})*sin({U}) + ({b})*cos({U})", c])


def _swept(kind: str, s, U: str, V: str, rng, bounds, index: int, source: str):
    """Surfaces of revolution and extrusion: a list of (rect, xyz), one for a
    line, circle or ellipse basis, one per Bezier span of a spline basis."""
    from OCP.GeomAbs import GeomAbs_BezierCurve, GeomAbs_BSplineCurve

    curve = s.BasisCurve()
    # the basis curve runs along v for a revolution, along u for an extrusion
    t, lo, hi = (V, bounds[2], bounds[3]) if kind == "revolution" else (U, bounds[0], bounds[1])
    rlo, rhi = (rng[2], rng[3]) if kind == "revolution" else (rng[0], rng[1])

    def surface(form):
        if kind == "revolution":
            ax = s.AxeOfRevolution()
            return _revolved(_vec(ax.Location()), _vec(ax.Direction()), form, U)
        d = _vec(s.Direction())
        base = form.local(np.zeros(3), list(np.eye(3)))
        return tuple(_sum([(1.0, f"({base[k]})"), (d[k], V)]) for k in range(3))

    def rect(a, b):
        return (rng[0], rng[1], a, b) if kind == "revolution" else (a, b, rng[2], rng[3])

    form = _conic_form(curve, t)
    if form is not None:
        return [(rect(rlo, rhi), surface(form))]
    if curve.GetType() not in (GeomAbs_BSplineCurve, GeomAbs_BezierCurve):
        raise CadError(f"vecsurf: {source}: face {index} is a surface of {kind} whose basis "
                       f"curve is a {curve.GetType().name[7:]}, which the importer cannot "
                       "write exactly (it takes lines, circles, ellipses, B-spline and Bezier "
                       "curves); convert the face to B-spline in the CAD tool and export again")
    spans = _curve_spans(curve, lo, hi, t)
    out = []
    for k, ((a, b), span) in enumerate(spans):
        # the outermost spans reach the range's grown edges (a Bezier extends smoothly)
        a = rlo if k == 0 else max(a, rlo)
        b = rhi if k == len(spans) - 1 else min(b, rhi)
        out.append((rect(a, b), surface(span)))
    return out


def _face_surfaces(kind, s, bounds, rng, mirror_sum, index, source) -> list[Surface]:
    """The face's surfaces in its (mirrored when reversed) parameters."""
    U = "u" if mirror_sum is None else f"({_num(mirror_sum)} - u)"
    V = "v"

    def mirrored(rect):
        if mirror_sum is None:
            return rect
        u0, u1, v0, v1 = rect
        return (mirror_sum - u1, mirror_sum - u0, v0, v1)

    if kind in ("plane", "cylinder", "cone", "sphere", "torus"):
        return [Surface("expression", mirrored(rng), _elementary(kind, s, U, V))]
    if kind in ("revolution", "extrusion"):
        return [Surface("expression", mirrored(r), xyz)
                for r, xyz in _swept(kind, s, U, V, rng, bounds, index, source)]
    out = []
    for rect, pts in _bezier_patches(s, bounds):
        if mirror_sum is not None:
            pts = pts[:, ::-1].copy()
        out.append(Surface("patch", mirrored(rect), points=pts))
    return out


def _unwrapped_surface(face):
    """The face's surface, located in part coordinates, with rectangular trims
    taken off (GeomAdaptor_Surface takes the basis of a RectangularTrimmedSurface)."""
    from OCP.BRep import BRep_Tool
    from OCP.GeomAdaptor import GeomAdaptor_Surface

    return GeomAdaptor_Surface(BRep_Tool.Surface_s(face))


# ---------------------------------------------------------------------------
#  Trim loops
# ---------------------------------------------------------------------------

def _bezier_speed(p: np.ndarray, w: np.ndarray, axis: int) -> float:
    """A bound of |dF/ds| over a rational Bezier curve or patch (control points
    p, weights w > 0) along `axis` of its net, s in [0, 1]. The curves along
    that axis have their control points in the net's hull and their weights in
    [w_min, w_max], so by the quotient rule (N' - F W' = m sum B (w_i+1 (P_i+1 -
    F) - w_i (P_i - F))) |F_s| <= 2 m (w_max / w_min) D, D the net's diameter;
    m max |dP| when the weights are equal."""
    m = p.shape[axis] - 1
    if m == 0:
        return 0.0
    if np.ptp(w) <= 1e-12 * w.max():
        return m * float(np.max(np.linalg.norm(np.diff(p, axis=axis), axis=-1)))
    flat = p.reshape(-1, 3)
    diameter = float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))
    return 2 * m * float(w.max() / w.min()) * diameter


def _curve_bound(curve, lo: float, hi: float, centre: np.ndarray) -> tuple[float, float]:
    """For a basis curve (GeomAdaptor_Curve) over [lo, hi] of its parameter:
    bounds of |C - centre| and of |C'| (for splines over the whole curve, all
    its Bezier arcs: a superset)."""
    from OCP.GeomAbs import GeomAbs_BezierCurve, GeomAbs_BSplineCurve, GeomAbs_Circle, \
        GeomAbs_Ellipse, GeomAbs_Line
    from OCP.GeomConvert import GeomConvert_BSplineCurveToBezierCurve
    from OCP.collections import Array1_double as TColStd_Array1OfReal

    kind = curve.GetType()
    if kind == GeomAbs_Line:  # unit speed; |C - centre| is convex: largest at an end
        return max(float(np.linalg.norm(_vec(curve.Value(t)) - centre)) for t in (lo, hi)), 1.0
    if kind in (GeomAbs_Circle, GeomAbs_Ellipse):
        c = curve.Circle() if kind == GeomAbs_Circle else curve.Ellipse()
        r = c.Radius() if kind == GeomAbs_Circle else c.MajorRadius()
        return float(np.linalg.norm(_vec(c.Location()) - centre)) + r, r
    if kind not in (GeomAbs_BSplineCurve, GeomAbs_BezierCurve):
        return math.inf, math.inf  # the importer refuses these faces itself
    bs, _ = _non_periodic_curve(curve)
    conv = GeomConvert_BSplineCurveToBezierCurve(bs)
    knots = TColStd_Array1OfReal(1, conv.NbArcs() + 1)
    conv.Knots(knots)
    reach = speed = 0.0
    for i in range(1, conv.NbArcs() + 1):
        arc = conv.Arc(i)
        pts = np.array([_vec(arc.Pole(k)) for k in range(1, arc.NbPoles() + 1)])
        w = np.array([arc.Weight(k) for k in range(1, arc.NbPoles() + 1)])
        if not np.all(w > 0):
            return math.inf, math.inf
        reach = max(reach, float(np.max(np.linalg.norm(pts - centre, axis=1))))
        speed = max(speed, _bezier_speed(pts, w, 0) / (knots.Value(i + 1) - knots.Value(i)))
    return reach, speed


def _speed_bound(kind: str, s, box) -> float:
    """A bound of |DF| (the operator norm of (F_u F_v)) over the (u, v) box of
    the face's surface (the adaptor s): how far the surface moves in space per
    unit of its parameters. Elementary surfaces and revolutions have F_u and F_v
    orthogonal (the larger length bounds it): plane 1, cylinder max(r, 1), cone
    max(|R + v sin a|, 1), sphere R, torus R + r, revolution max(|C - A|, |C'|)
    (A on the axis). Extrusions: sqrt(|C'|^2 + 1). Spline faces: their rational
    Bezier patches, F_u = F_s / (u1 - u0)."""
    u0, u1, v0, v1 = box
    if kind == "plane":
        return 1.0
    if kind == "cylinder":
        return max(s.Cylinder().Radius(), 1.0)
    if kind == "cone":
        c = s.Cone()
        return max(abs(c.RefRadius() + v * math.sin(c.SemiAngle())) for v in (v0, v1, 1.0))
    if kind == "sphere":
        return s.Sphere().Radius()
    if kind == "torus":
        t = s.Torus()
        return abs(t.MajorRadius()) + abs(t.MinorRadius())
    if kind == "revolution":
        reach, speed = _curve_bound(s.BasisCurve(), v0, v1, _vec(s.AxeOfRevolution().Location()))
        return max(reach, speed)
    if kind == "extrusion":
        _, speed = _curve_bound(s.BasisCurve(), u0, u1, np.zeros(3))
        return math.hypot(speed, 1.0)
    out = 0.0
    for rect, pts in _bezier_patches(s, (s.FirstUParameter(), s.LastUParameter(),
                                         s.FirstVParameter(), s.LastVParameter())):
        w = pts[..., 3]
        if not np.all(w > 0):
            return math.inf
        fu = _bezier_speed(pts[..., :3], w, 1) / (rect[1] - rect[0])
        fv = _bezier_speed(pts[..., :3], w, 0) / (rect[3] - rect[2])
        out = max(out, math.hypot(fu, fv))
    return out


def _pcurve_arcs(c2d, t0: float, t1: float) -> np.ndarray:
    """The pcurve from t0 < t1 as rational Bezier arcs, (N, k + 1, 3) homogeneous
    control points (w u, w v, w), in order along the curve (Open CASCADE's exact
    conversion of lines, conics and splines)."""
    from OCP.Geom2d import Geom2d_TrimmedCurve
    from OCP.Geom2dConvert import Geom2dConvert, Geom2dConvert_BSplineCurveToBezierCurve

    bs = Geom2dConvert.CurveToBSplineCurve_s(Geom2d_TrimmedCurve(c2d.Curve(), t0, t1))
    conv = Geom2dConvert_BSplineCurveToBezierCurve(bs)
    arcs = []
    for i in range(1, conv.NbArcs() + 1):
        arc = conv.Arc(i)
        k = arc.NbPoles()
        h = np.empty((k, 3))
        for j in range(1, k + 1):
            w = arc.Weight(j)
            h[j - 1] = (w * arc.Pole(j).X(), w * arc.Pole(j).Y(), w)
        arcs.append(h)
    degree = max(len(h) for h in arcs)
    return np.stack([_elevated(h, degree) for h in arcs])


def _elevated(h: np.ndarray, count: int) -> np.ndarray:
    """A Bezier arc's homogeneous control points raised to `count` points."""
    while len(h) < count:
        k = len(h)
        a = np.arange(1, k)[:, None] / k
        h = np.concatenate([h[:1], a * h[:-1] + (1 - a) * h[1:], h[-1:]])
    return h


def _chord_errors(h: np.ndarray) -> np.ndarray:
    """For arcs (N, k + 1, 3): the largest distance in (u, v) from a control point
    to the chord between the arc's ends. The arc lies in the hull of its control
    points (positive weights) and the distance to a segment is convex, so no point
    of the arc is farther from the chord; and each point of the chord has a point
    of the arc over it (the arc runs from end to end), no farther than that."""
    p = h[..., :2] / h[..., 2:]
    a, e = p[:, :1], p[:, -1:] - p[:, :1]
    ee = np.maximum(np.sum(e * e, axis=2), 1e-300)
    s = np.clip(np.sum((p - a) * e, axis=2) / ee, 0.0, 1.0)
    return np.sqrt(np.max(np.sum((p - a - s[..., None] * e) ** 2, axis=2), axis=1))


def _halves(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """De Casteljau at the middle, in homogeneous coordinates."""
    left, right, q = [h[:, 0]], [h[:, -1]], h
    for _ in range(h.shape[1] - 1):
        q = 0.5 * (q[:, :-1] + q[:, 1:])
        left.append(q[:, 0])
        right.append(q[:, -1])
    return np.stack(left, axis=1), np.stack(right[::-1], axis=1)


def _flatten_arcs(h: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Arcs (in order) cut in halves until each is within delta of its chord in
    (u, v): the polygon's points (the last end left out) and the largest distance."""
    done_key, done_pts, worst = [], [], 0.0
    key = np.arange(len(h), dtype=np.float64)  # the arc's place along the curve
    width = 1.0
    for _ in range(60):
        err = _chord_errors(h)
        ok = err <= delta
        done_key.append(key[ok])
        done_pts.append(h[ok, 0, :2] / h[ok, 0, 2:])
        worst = max(worst, float(err[ok].max(initial=0.0)))
        if ok.all():
            break
        h, key, width = h[~ok], key[~ok], 0.5 * width
        left, right = _halves(h)
        h = np.concatenate([left, right])
        key = np.concatenate([key, key + width])
    else:
        raise ValueError("a pcurve that does not flatten")
    order = np.argsort(np.concatenate(done_key), kind="stable")
    return np.concatenate(done_pts)[order], worst


def _trim_loops(face, kind: str, s, eps: float, index: int, source: str):
    """The face's wires as closed polygons in (u, v), in Open CASCADE's
    parameters; the bound of their flattening error in space; the largest edge
    tolerance. Every pcurve's polygon is within eps / L of it in (u, v), L a bound
    of |DF| over the face's bounds (grown by 1%), so within eps of it in space."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Curve2d
    from OCP.BRepTools import BRepTools, BRepTools_WireExplorer
    from OCP.GeomAbs import GeomAbs_Line
    from OCP.TopAbs import TopAbs_REVERSED, TopAbs_WIRE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    umin, umax, vmin, vmax = BRepTools.UVBounds_s(face)
    du, dv = 0.01 * (umax - umin) + 1e-9, 0.01 * (vmax - vmin) + 1e-9
    speed = _speed_bound(kind, s, (umin - du, umax + du, vmin - dv, vmax + dv))
    if not (math.isfinite(speed) and speed > 0):
        raise CadError(f"vecsurf: {source}: face {index} ({kind}) has a surface whose "
                       "weights are not positive; repair the part in the CAD tool")
    delta = eps / speed
    loops, worst, edge_tol = [], 0.0, 0.0
    wires = TopExp_Explorer(face, TopAbs_WIRE)
    while wires.More():
        wire = TopoDS.Wire(wires.Current())
        pts: list = []
        edges = BRepTools_WireExplorer(wire, face)
        while edges.More():
            edge = edges.Current()
            edge_tol = max(edge_tol, BRep_Tool.Tolerance_s(edge))
            c2d = BRepAdaptor_Curve2d(edge, face)
            t0, t1 = c2d.FirstParameter(), c2d.LastParameter()
            if c2d.GetType() == GeomAbs_Line:
                # a line in (u, v): the polygon of its ends is the pcurve itself
                seg = np.array([c2d.Value(t).Coord() for t in (t0, t1)])
            elif BRep_Tool.Degenerated_s(edge):
                # a pole: one point in space, so only its (u, v) shape matters
                seg = np.array([c2d.Value(t0 + (t1 - t0) * k / 32).Coord() for k in range(33)])
            else:
                seg, err = _flatten_arcs(_pcurve_arcs(c2d, t0, t1), delta)
                seg = np.concatenate([seg, [c2d.Value(t1).Coord()]])
                worst = max(worst, speed * err)
            if edge.Orientation() == TopAbs_REVERSED:
                seg = seg[::-1]
            pts.extend(seg[:-1])
            edges.Next()
        wires.Next()
        poly = _dedupe(np.array(pts, dtype=np.float64))
        if len(poly) < 2:
            raise CadError(f"vecsurf: {source}: face {index} has a wire with no usable "
                           "edges (no curves on its surface); repair the part in the CAD tool")
        loops.append(poly)
    if not loops:
        raise CadError(f"vecsurf: {source}: face {index} has no boundary wire; export the "
                       "part's faces trimmed")
    return loops, worst, edge_tol


def _dedupe(poly: np.ndarray) -> np.ndarray:
    """Drop points repeating their predecessor (edges meeting end to start), and a
    last point equal to the first (the file closes each loop itself)."""
    if len(poly) == 0:
        return poly
    scale = max(1.0, float(np.max(np.abs(poly))))
    keep = np.ones(len(poly), bool)
    keep[1:] = np.any(np.abs(np.diff(poly, axis=0)) > 1e-14 * scale, axis=1)
    poly = poly[keep]
    if len(poly) > 1 and np.all(np.abs(poly[-1] - poly[0]) <= 1e-14 * scale):
        poly = poly[:-1]
    return poly


def _grown_range(face, loops, bounds, tolerance):
    """The face's UV bounds grown, in each direction that does not span a full
    period, by the parameter step that moves the surface by 2 x tolerance at the
    boundary (|F_u|, |F_v| at the loops' points; near-zero ones, at poles, left
    out)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.gp import gp_Pnt, gp_Vec

    surface = BRepAdaptor_Surface(face)
    pts = np.concatenate(loops)
    if len(pts) > 400:
        pts = pts[np.linspace(0, len(pts) - 1, 400).astype(int)]
    speeds = []
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    for u, v in pts:
        surface.D1(float(u), float(v), p, du, dv)
        speeds.append((du.Magnitude(), dv.Magnitude()))
    speeds = np.array(speeds)
    umin, umax, vmin, vmax = bounds
    out = list(bounds)
    for axis, (lo, hi, periodic, period) in enumerate([
            (umin, umax, surface.IsUPeriodic(), surface.UPeriod() if surface.IsUPeriodic() else 0),
            (vmin, vmax, surface.IsVPeriodic(), surface.VPeriod() if surface.IsVPeriodic() else 0)]):
        if periodic and hi - lo >= period * (1 - 1e-12):
            continue
        speed = speeds[:, axis]
        usable = speed[speed > 1e-3 * max(float(speed.max()), 1e-300)]
        if not len(usable):
            continue
        step = min(2 * tolerance / float(usable.min()), hi - lo)
        out[2 * axis] -= step
        out[2 * axis + 1] += step
    return tuple(out)


# ---------------------------------------------------------------------------
#  Faces and parts
# ---------------------------------------------------------------------------

def _surface_kind(s, index: int, source: str) -> str:
    kind = _type_names().get(s.GetType())
    if kind is None:
        name = s.GetType().name[7:]  # GeomAbs_OffsetSurface -> OffsetSurface
        raise CadError(
            f"vecsurf: {source}: face {index} is a {name} (Open CASCADE's GeomAbs_{name}), "
            "which the importer cannot convert exactly; it converts planes, cylinders, cones, "
            "spheres, tori, surfaces of revolution and extrusion, B-spline and Bezier "
            "surfaces. Convert the face to B-spline in the CAD tool (or with Open CASCADE's "
            "BRepBuilderAPI_NurbsConvert) and export again")
    return kind


def convert_face(source_face: SourceFace, index: int, color: int, diagonal: float,
                 source: str = "shape") -> Face:
    """One face record: its surfaces, trim loops, tolerance and range."""
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_REVERSED

    face = source_face.shape
    s = _unwrapped_surface(face)
    kind = _surface_kind(s, index, source)
    eps = FLATTENING * diagonal
    loops, worst, edge_tol = _trim_loops(face, kind, s, eps, index, source)
    tolerance = edge_tol + max(eps, worst)
    bounds = tuple(BRepTools.UVBounds_s(face))
    rng = _grown_range(face, loops, bounds, tolerance)
    mirrored = face.Orientation() == TopAbs_REVERSED
    # the growth is symmetric, so u_min + u_max is the same for the bounds and the range
    mirror_sum = rng[0] + rng[1] if mirrored else None
    surfaces = _face_surfaces(kind, s, bounds, rng, mirror_sum, index, source)
    if mirrored:
        loops = [np.column_stack([mirror_sum - loop[:, 0], loop[:, 1]]) for loop in loops]
    return Face(kind, index, color, tolerance, rng, loops, surfaces, mirrored, face)


def _build_part(faces: list[SourceFace], source: str) -> Part:
    colors: list[tuple[float, float, float]] = []
    index_of: dict = {}
    bounds = faces_bounds([f.shape for f in faces])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    if not diagonal > 0:
        raise CadError(f"vecsurf: {source}: the part has an empty bounding box")
    out = []
    for k, f in enumerate(faces):
        c = -1
        if f.color is not None:
            c = index_of.setdefault(f.color, len(colors))
            if c == len(colors):
                colors.append(f.color)
        out.append(convert_face(f, k, c, diagonal, source))
    return Part(colors, out, source, bounds)


def read_step(path) -> Part:
    """The part of a STEP file, converted face by face (see the module's documentation)."""
    path = Path(path)
    return _build_part(step_faces(path), str(path))


def part_from_shape(shape, source: str = "shape") -> Part:
    """The part of an Open CASCADE shape (no colours), as read_step converts it."""
    require_occ()
    faces = shape_faces(shape)
    if not faces:
        raise CadError(f"vecsurf: {source} holds no faces")
    return _build_part(faces, source)


# ---------------------------------------------------------------------------
#  The part file
# ---------------------------------------------------------------------------

def _g(x: float) -> str:
    return f"{float(x):.17g}"


_BOUNDS = "# bounds "


def _bounds_comment(line: str):
    """The bounding box of an importer's '# bounds x0 y0 z0 x1 y1 z1' line."""
    vals = np.array([float(x) for x in line[len(_BOUNDS):].split()])
    return vals[:3], vals[3:]


def _part_lines(part: Part):
    yield f"vecsurf-part {FORMAT_VERSION}"
    yield f"# from {part.source} by the vecsurf STEP importer {IMPORTER_VERSION}"
    if part.bounds is not None:
        yield _BOUNDS + " ".join(_g(x) for x in np.concatenate(part.bounds))
    yield f"colors {len(part.colors)}"
    for c in part.colors:
        yield " ".join(_g(x) for x in c)
    yield f"faces {len(part.faces)}"
    for f in part.faces:
        yield f"face {f.type} {f.step_index} {len(f.surfaces)}"
        yield f"color {f.color}"
        yield f"tolerance {_g(f.tolerance)}"
        yield "range " + " ".join(_g(x) for x in f.range)
        yield f"loops {len(f.loops)}"
        for loop in f.loops:
            yield f"loop {len(loop)}"
            for u, v in loop:
                yield f"{_g(u)} {_g(v)}"
        for s in f.surfaces:
            if s.kind == "expression":
                yield "expression " + " ".join(_g(x) for x in s.rect)
                for name, e in zip("xyz", s.xyz):
                    yield f"{name} {e}"
            else:
                m, n = s.degrees
                yield f"patch {m} {n} " + " ".join(_g(x) for x in s.rect)
                for row in s.points:
                    for x, y, z, w in row:
                        yield f"{_g(x)} {_g(y)} {_g(z)} {_g(w)}"
    yield "end"


def write_part(part: Part, out_path) -> Path:
    """Write the part file; through a temporary name in the same folder, so that
    a failure leaves no partial file at out_path."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            for line in _part_lines(part):
                fh.write(line)
                fh.write("\n")
        # mkstemp makes the file private; a converted part is as readable as
        # any file the user writes
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, out_path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return out_path


def read_part(path) -> Part:
    """Read a part file back (faces without their Open CASCADE shapes)."""
    path = Path(path)
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()]
    bounds = None
    body = []
    for ln in lines:
        s = ln.strip()
        if s.startswith(_BOUNDS):
            bounds = _bounds_comment(s)
        elif s and not s.startswith("#"):
            body.append(s)
    pos = 0

    def take(word=None):
        nonlocal pos
        if pos >= len(body):
            raise CadError(f"vecsurf: {path}: the part file ends early (wanted {word or 'a line'})")
        line = body[pos]
        pos += 1
        if word is not None and line.split(" ", 1)[0] != word:
            raise CadError(f"vecsurf: {path}: expected '{word}', found '{line[:40]}'")
        return line.split(" ", 1)[1] if word is not None and " " in line else line

    if take().split() != ["vecsurf-part", str(FORMAT_VERSION)]:
        raise CadError(f"vecsurf: {path} is not a vecsurf part file (version {FORMAT_VERSION})")
    colors = [tuple(float(x) for x in take().split()) for _ in range(int(take("colors")))]
    faces = []
    for _ in range(int(take("faces"))):
        kind, idx, count = take("face").split()
        color = int(take("color"))
        tol = float(take("tolerance"))
        rng = tuple(float(x) for x in take("range").split())
        loops = []
        for _ in range(int(take("loops"))):
            m = int(take("loop"))
            loops.append(np.array([[float(x) for x in take().split()] for _ in range(m)]).reshape(m, 2))
        surfaces = []
        for _ in range(int(count)):
            head = take().split()
            if head[0] == "expression":
                rect = tuple(float(x) for x in head[1:5])
                xyz = tuple(take(name) for name in "xyz")
                surfaces.append(Surface("expression", rect, xyz))
            elif head[0] == "patch":
                m, n = int(head[1]), int(head[2])
                rect = tuple(float(x) for x in head[3:7])
                pts = np.array([[float(x) for x in take().split()] for _ in range((m + 1) * (n + 1))])
                surfaces.append(Surface("patch", rect, points=pts.reshape(n + 1, m + 1, 4)))
            else:
                raise CadError(f"vecsurf: {path}: unknown surface '{head[0]}'")
        faces.append(Face(kind, int(idx), color, tol, rng, loops, surfaces))
    if take() != "end":
        raise CadError(f"vecsurf: {path}: the part file does not end with 'end'")
    return Part(colors, faces, str(path), bounds)


def import_step(path, out_path=None) -> Path:
    """Convert a STEP file to a part file (default: beside it, with .vsp)."""
    path = Path(path)
    out_path = path.with_suffix(".vsp") if out_path is None else Path(out_path)
    return write_part(read_step(path), out_path)


# ---------------------------------------------------------------------------
#  The conversion cache
# ---------------------------------------------------------------------------

def cache_dir() -> Path:
    """Where converted STEP files are kept: $VECSURF_CACHE, else ~/.cache/vecsurf."""
    env = os.environ.get("VECSURF_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "vecsurf"


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cached_part_file(step_path) -> Path:
    """The part file of a STEP file, converted once per content and importer
    version (the cache key: the file's sha256 and IMPORTER_VERSION)."""
    step_path = Path(step_path)
    _check_step_file(step_path)
    target = cache_dir() / f"{file_sha256(step_path)}-v{IMPORTER_VERSION}.vsp"
    if not target.exists():
        import_step(step_path, target)
    return target


def read_part_header(path) -> tuple[tuple[np.ndarray, np.ndarray] | None, list]:
    """The bounding box (the importer's '# bounds' comment, None without it) and
    the colours of a part file, read without its faces."""
    bounds, colors = None, []
    with open(path, encoding="utf-8") as fh:
        first = fh.readline().split()
        if first[:1] != ["vecsurf-part"]:
            raise CadError(f"vecsurf: {path} is not a vecsurf part file")
        for line in fh:
            s = line.strip()
            if s.startswith(_BOUNDS):
                bounds = _bounds_comment(s)
            elif s.startswith("colors "):
                colors = [tuple(float(x) for x in fh.readline().split())
                          for _ in range(int(s.split()[1]))]
                break
    return bounds, colors


# ---------------------------------------------------------------------------
#  A scene showing a part
# ---------------------------------------------------------------------------

#: The shape attribute through which vectorsurface gives each face's colour to
#: Mitsuba's mesh_attribute texture (whose name must hold "face_" or "vertex_").
FACE_COLOR_ATTRIBUTE = "face_color"

#: Whether the plugin exposes FACE_COLOR_ATTRIBUTE. Until it does, part_scene
#: gives a part with colours one colour (its first face's); switch this (or
#: pass face_colors=True) once it does.
PLUGIN_FACE_COLORS = True

#: The colour of a part without colours (linear RGB).
DEFAULT_COLOR = (0.55, 0.57, 0.6)


def _bsdf(colors, face_colors: bool):
    import xml.etree.ElementTree as ET

    bsdf = ET.Element("bsdf", type="diffuse")
    if face_colors and colors:
        tex = ET.SubElement(bsdf, "texture", type="mesh_attribute", name="reflectance")
        ET.SubElement(tex, "string", name="name", value=FACE_COLOR_ATTRIBUTE)
    else:
        rgb = colors[0] if colors else DEFAULT_COLOR
        ET.SubElement(bsdf, "rgb", name="reflectance", value=", ".join(_g(c) for c in rgb))
    return bsdf


def part_scene(step_path, face_colors: bool | None = None):
    """A Mitsuba scene (an XML element) showing a STEP part: a perspective camera
    framing its bounding box from above the front right, z up, a constant and a
    directional emitter, and the part as a vectorsurface reading its (cached)
    part file, diffuse in its faces' colours. Its defaults spp, resx and resy
    are the scene parameters of `python -m vecsurf render`."""
    import xml.etree.ElementTree as ET

    vsp = cached_part_file(step_path)
    bounds, colors = read_part_header(vsp)
    if bounds is None:
        raise CadError(f"vecsurf: {vsp} has no '# bounds' line; delete it from the cache "
                       f"({cache_dir()}) so that it is converted again")
    lo, hi = bounds
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-9)
    fov_x, aspect = 35.0, 480 / 640
    half = math.atan(math.tan(math.radians(fov_x) / 2) * aspect)  # the narrower, vertical
    view = np.array([1.0, -1.3, 0.8])
    origin = centre + view / np.linalg.norm(view) * 1.1 * radius / math.sin(half)

    def vec(p):
        return ", ".join(_g(x) for x in p)

    scene = ET.Element("scene", version="3.0.0")
    for name, value in (("spp", "64"), ("resx", "640"), ("resy", "480")):
        ET.SubElement(scene, "default", name=name, value=value)
    integrator = ET.SubElement(scene, "integrator", type="path")
    ET.SubElement(integrator, "integer", name="max_depth", value="6")
    sensor = ET.SubElement(scene, "sensor", type="perspective")
    ET.SubElement(sensor, "float", name="fov", value=_g(fov_x))
    to_world = ET.SubElement(sensor, "transform", name="to_world")
    ET.SubElement(to_world, "lookat", origin=vec(origin), target=vec(centre), up="0, 0, 1")
    sampler = ET.SubElement(sensor, "sampler", type="independent")
    ET.SubElement(sampler, "integer", name="sample_count", value="$spp")
    film = ET.SubElement(sensor, "film", type="hdrfilm")
    ET.SubElement(film, "integer", name="width", value="$resx")
    ET.SubElement(film, "integer", name="height", value="$resy")
    ambient = ET.SubElement(scene, "emitter", type="constant")
    ET.SubElement(ambient, "rgb", name="radiance", value="0.3")
    sun = ET.SubElement(scene, "emitter", type="directional")
    ET.SubElement(sun, "vector", name="direction", value=vec(-np.array([0.6, -0.3, 1.0])))
    ET.SubElement(sun, "rgb", name="irradiance", value="2.5")
    shape = ET.SubElement(scene, "shape", type="vectorsurface")
    ET.SubElement(shape, "string", name="filename", value=str(vsp))
    shape.append(_bsdf(colors, PLUGIN_FACE_COLORS if face_colors is None else face_colors))
    return scene


def convert_step_references(root, folders) -> int:
    """Point every vectorsurface of an XML tree whose filename is a STEP file at
    its converted part file (resolved in `folders`, the scene's first); returns
    how many were converted."""
    count = 0
    for shape in root.iter("shape"):
        if shape.get("type") != "vectorsurface":
            continue
        for prop in shape:
            value = prop.get("value", "")
            if prop.get("name") != "filename" or not value.lower().endswith(STEP_SUFFIXES):
                continue
            path = Path(value)
            candidates = [path] if path.is_absolute() else [Path(f) / path for f in folders]
            found = next((c for c in candidates if c.exists()), None)
            if found is None:
                raise CadError(f"vecsurf: vectorsurface filename '{value}': no such STEP file "
                               "(looked in " + ", ".join(str(f) for f in folders) + ")")
            prop.set("value", str(cached_part_file(found)))
            count += 1
    return count
