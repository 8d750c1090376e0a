"""Test parts for the STEP importer, built with Open CASCADE and written as STEP.

Each builder takes an output path, writes an AP214 STEP file there and returns
the path; ``build(name)`` gives the shape itself. Between them the parts hold
every kind of face the importer converts:

- ``filleted_box``: planes, cylinders and sphere corners;
- ``plate_with_holes``: planes with inner loops, full cylinders with seams;
- ``bottle``: the Open CASCADE "MakeBottle" tutorial (fillets, a hollowed
  body, a B-spline thread);
- ``revolved_profile``: a profile of lines, arcs and one spline revolved about
  z: planes, cylinders, cones, tori and a surface of revolution of a B-spline;
- ``lofted_solid``: a loft through non-circular sections (B-spline faces);
- ``benchmark_part``: a filleted box with holes and a lofted boss (more than 50
  faces, B-spline ones among them).

``reference_mesh`` meshes a part with Open CASCADE's mesher, in the importer's
face order, and ``occ_area`` is Open CASCADE's area of a shape: the
independent truths the importer's tests compare against.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vecsurf import cad


# ---------------------------------------------------------------------------
#  Small helpers
# ---------------------------------------------------------------------------

def _edges(shape):
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp
    from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher as TopTools_IndexedMapOfShape
    from OCP.TopoDS import TopoDS

    edges = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_EDGE, edges)
    return [TopoDS.Edge(edges.FindKey(i)) for i in range(1, edges.Size() + 1)]


def _fillet(shape, radius: float, edges=None):
    from OCP.BRepFilletAPI import BRepFilletAPI_MakeFillet

    maker = BRepFilletAPI_MakeFillet(shape)
    for edge in _edges(shape) if edges is None else edges:
        maker.Add(radius, edge)
    maker.Build()
    if not maker.IsDone():
        raise RuntimeError(f"vecsurf.cad_parts: filleting with radius {radius} failed")
    return maker.Shape()


def _checked(shape, what: str):
    from OCP.BRepCheck import BRepCheck_Analyzer

    if shape.IsNull() or not BRepCheck_Analyzer(shape).IsValid():
        raise RuntimeError(f"vecsurf.cad_parts: the {what} built is not a valid shape")
    return shape


def _cut(shape, *tools):
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut

    for tool in tools:
        shape = BRepAlgoAPI_Cut(shape, tool).Shape()
    return shape


def _fuse(shape, *tools):
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse

    for tool in tools:
        shape = BRepAlgoAPI_Fuse(shape, tool).Shape()
    return shape


def _pnt(p):
    from OCP.gp import gp_Pnt

    return gp_Pnt(*map(float, p))


def _interpolated_edge(points, periodic: bool = False):
    """A B-spline edge through `points` (GeomAPI_Interpolate)."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge
    from OCP.GeomAPI import GeomAPI_Interpolate
    from OCP.collections import HArray1_gp_Pnt as TColgp_HArray1OfPnt

    arr = TColgp_HArray1OfPnt(1, len(points))
    for i, p in enumerate(points, 1):
        arr.SetValue(i, _pnt(p))
    interp = GeomAPI_Interpolate(arr, periodic, 1e-9)
    interp.Perform()
    return BRepBuilderAPI_MakeEdge(interp.Curve()).Edge()


def _wire(*edges):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeWire

    maker = BRepBuilderAPI_MakeWire()
    for e in edges:
        maker.Add(e)
    return maker.Wire()


def _segment(a, b):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge

    return BRepBuilderAPI_MakeEdge(_pnt(a), _pnt(b)).Edge()


def _arc(a, mid, b):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge
    from OCP.GC import GC_MakeArcOfCircle

    return BRepBuilderAPI_MakeEdge(GC_MakeArcOfCircle(_pnt(a), _pnt(mid), _pnt(b)).Value()).Edge()


# ---------------------------------------------------------------------------
#  The parts
# ---------------------------------------------------------------------------

def filleted_box_shape(size=(30.0, 20.0, 12.0), radius: float = 3.0):
    """A box with all twelve edges filleted: 6 planes, 12 cylinders, 8 spheres."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox

    return _checked(_fillet(BRepPrimAPI_MakeBox(*size).Shape(), radius), "filleted box")


def plate_with_holes_shape():
    """A 60 x 40 x 5 plate with five through holes of three radii."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    plate = BRepPrimAPI_MakeBox(60.0, 40.0, 5.0).Shape()
    holes = [BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(x, y, -1.0), gp_Dir(0, 0, 1)), r, 7.0).Shape()
             for x, y, r in [(10, 10, 3), (50, 10, 3), (10, 30, 4), (50, 30, 4), (30, 20, 7.5)]]
    return _checked(_cut(plate, *holes), "plate with holes")


def bottle_shape(width: float = 50.0, height: float = 70.0, thickness: float = 30.0):
    """Open CASCADE's MakeBottle tutorial: a filleted, hollowed prism with a neck,
    and its thread (two B-spline faces lofted between curves on cylinders)."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse
    from OCP.BRepBuilderAPI import (BRepBuilderAPI_MakeEdge, BRepBuilderAPI_MakeFace,
                                    BRepBuilderAPI_MakeWire, BRepBuilderAPI_Transform)
    from OCP.BRepLib import BRepLib
    from OCP.BRepOffsetAPI import BRepOffsetAPI_MakeThickSolid, BRepOffsetAPI_ThruSections
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakePrism
    from OCP.Geom import Geom_CylindricalSurface
    from OCP.Geom2d import Geom2d_Ellipse, Geom2d_Line, Geom2d_TrimmedCurve
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.GeomAbs import GeomAbs_Plane
    from OCP.collections import List_TopoDS_Shape as TopTools_ListOfShape
    from OCP.TopoDS import TopoDS, TopoDS_Compound
    from OCP.gp import gp, gp_Ax2, gp_Ax2d, gp_Ax3, gp_Dir2d, gp_Pnt, gp_Pnt2d, gp_Trsf, gp_Vec

    w, h, t = width, height, thickness
    e1 = _segment((-w / 2, 0, 0), (-w / 2, -t / 4, 0))
    e2 = _arc((-w / 2, -t / 4, 0), (0, -t / 2, 0), (w / 2, -t / 4, 0))
    e3 = _segment((w / 2, -t / 4, 0), (w / 2, 0, 0))
    half = _wire(e1, e2, e3)
    mirror = gp_Trsf()
    mirror.SetMirror(gp.OX_s())
    other = TopoDS.Wire(BRepBuilderAPI_Transform(half, mirror).Shape())
    profile = BRepBuilderAPI_MakeWire()
    profile.Add(half)
    profile.Add(other)
    body = BRepPrimAPI_MakePrism(BRepBuilderAPI_MakeFace(profile.Wire()).Face(),
                                 gp_Vec(0, 0, h)).Shape()
    body = _fillet(body, t / 12)

    neck_axis = gp_Ax2(gp_Pnt(0, 0, h), gp.DZ_s())
    neck_r, neck_h = t / 4, h / 10
    body = BRepAlgoAPI_Fuse(body, BRepPrimAPI_MakeCylinder(neck_axis, neck_r, neck_h).Shape()).Shape()

    # hollow it, opening the top face of the neck
    top, top_z = None, -math.inf
    for source in cad.shape_faces(body):
        surface = BRepAdaptor_Surface(source.shape)
        if surface.GetType() == GeomAbs_Plane and surface.Plane().Location().Z() > top_z:
            top, top_z = source.shape, surface.Plane().Location().Z()
    closing = TopTools_ListOfShape()
    closing.Append(top)
    thick = BRepOffsetAPI_MakeThickSolid()
    thick.MakeThickSolidByJoin(body, closing, -t / 50, 1e-3)
    body = thick.Shape()

    # the thread: two half-ellipses on two coaxial cylinders, lofted
    cyl1 = Geom_CylindricalSurface(gp_Ax3(neck_axis), neck_r * 0.99)
    cyl2 = Geom_CylindricalSurface(gp_Ax3(neck_axis), neck_r * 1.05)
    axis2d = gp_Ax2d(gp_Pnt2d(2 * math.pi, neck_h / 2), gp_Dir2d(2 * math.pi, neck_h / 4))
    major, minor = 2 * math.pi, neck_h / 10
    ellipse1 = Geom2d_Ellipse(axis2d, major, minor)
    ellipse2 = Geom2d_Ellipse(axis2d, major, minor / 4)
    arc1 = Geom2d_TrimmedCurve(ellipse1, 0, math.pi)
    arc2 = Geom2d_TrimmedCurve(ellipse2, 0, math.pi)
    p0, p1 = ellipse1.Value(0), ellipse1.Value(math.pi)
    chord = Geom2d_TrimmedCurve(Geom2d_Line(p0, gp_Dir2d(p1.X() - p0.X(), p1.Y() - p0.Y())),
                                0, p0.Distance(p1))
    wire1 = _wire(BRepBuilderAPI_MakeEdge(arc1, cyl1).Edge(), BRepBuilderAPI_MakeEdge(chord, cyl1).Edge())
    wire2 = _wire(BRepBuilderAPI_MakeEdge(arc2, cyl2).Edge(), BRepBuilderAPI_MakeEdge(chord, cyl2).Edge())
    BRepLib.BuildCurves3d_s(wire1)
    BRepLib.BuildCurves3d_s(wire2)
    loft = BRepOffsetAPI_ThruSections(True)
    loft.AddWire(wire1)
    loft.AddWire(wire2)
    loft.CheckCompatibility(False)
    thread = loft.Shape()

    compound = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(compound)
    builder.Add(compound, body)
    builder.Add(compound, thread)
    return _checked(compound, "bottle")


def revolved_profile_shape():
    """A profile in the xz plane revolved a full turn about z: a disc (plane), a
    cylinder, a torus (a fillet arc), a cone, a B-spline span (a surface of
    revolution of a B-spline) and a top disc."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeRevol
    from OCP.gp import gp_Ax1, gp_Dir, gp_Pnt

    c = 1 - 1 / math.sqrt(2)  # the arc's midpoint, 45 degrees round
    pts = [(0, 0, 0), (20, 0, 0), (20, 0, 10), (16, 0, 14), (12, 0, 20), (9, 0, 30), (0, 0, 30)]
    edges = [
        _segment(pts[0], pts[1]),                                   # bottom: plane
        _segment(pts[1], pts[2]),                                   # side: cylinder
        _arc(pts[2], (16 + 4 * (1 - c), 0, 10 + 4 * (1 - c)), pts[3]),  # fillet: torus
        _segment(pts[3], pts[4]),                                   # shoulder: cone
        _interpolated_edge([pts[4], (10, 0, 23), (11, 0, 26), pts[5]]),  # spline: revolution
        _segment(pts[5], pts[6]),                                   # top: plane
        _segment(pts[6], pts[0]),                                   # on the axis
    ]
    face = BRepBuilderAPI_MakeFace(_wire(*edges)).Face()
    solid = BRepPrimAPI_MakeRevol(face, gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1))).Shape()
    return _checked(solid, "revolved profile")


def _section(z: float, a: float, b: float, exponent: float, turn: float):
    """A closed wire of four interpolated B-spline edges around a superellipse
    |x/a|^p + |y/b|^p = 1 at height z, turned by `turn` about z."""
    quarters = []
    for q in range(4):
        points = []
        for k in range(7):
            phi = (q + k / 6) * math.pi / 2
            cx, cy = math.cos(phi), math.sin(phi)
            x = a * math.copysign(abs(cx) ** (2 / exponent), cx)
            y = b * math.copysign(abs(cy) ** (2 / exponent), cy)
            ct, st = math.cos(turn), math.sin(turn)
            points.append((ct * x - st * y, st * x + ct * y, z))
        quarters.append(points)
    for q in range(4):  # the quarters share their end points exactly
        quarters[q][-1] = quarters[(q + 1) % 4][0]
    return _wire(*[_interpolated_edge(points) for points in quarters])


def lofted_solid_shape():
    """A loft through four non-circular sections: four B-spline sides, two caps."""
    from OCP.BRepOffsetAPI import BRepOffsetAPI_ThruSections

    loft = BRepOffsetAPI_ThruSections(True, False, 1e-6)
    for z, a, b, p, turn in [(0, 14, 9, 3.0, 0.0), (10, 10, 7, 2.5, 0.25),
                             (20, 12, 10, 4.0, 0.5), (30, 8, 6, 2.2, 0.7)]:
        loft.AddWire(_section(z, a, b, p, turn))
    loft.CheckCompatibility(False)
    loft.Build()
    return _checked(loft.Shape(), "lofted solid")


def benchmark_shape():
    """A filleted box with twelve holes, their top rims filleted, and a lofted boss
    on top: planes, cylinders, spheres, tori and B-splines, more than 50 faces."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.BRepOffsetAPI import BRepOffsetAPI_ThruSections
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.TopoDS import TopoDS
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec

    height = 14.0
    box = filleted_box_shape((80.0, 40.0, height), 3.0)
    centres = [(x, y) for x in (7.0, 17.0, 63.0, 73.0) for y in (8.0, 20.0, 32.0)]
    holes = [BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(x, y, -1.0), gp_Dir(0, 0, 1)), 2.5,
                                      height + 2).Shape() for x, y in centres]
    part = _cut(box, *holes)
    # the holes' top rims: circles at the box's top face
    rims = [e for e in _edges(part) if _is_circle_at(e, height, centres)]
    part = _fillet(part, 0.8, rims)
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(40, 20, 0))
    loft = BRepOffsetAPI_ThruSections(True, False, 1e-6)
    for z, a, b, p, turn in [(height - 1, 12, 8, 3.0, 0.0), (20, 9, 6, 2.5, 0.3), (28, 7, 7, 4.0, 0.6)]:
        loft.AddWire(TopoDS.Wire(BRepBuilderAPI_Transform(_section(z, a, b, p, turn), move).Shape()))
    loft.CheckCompatibility(False)
    loft.Build()
    return _checked(_fuse(part, loft.Shape()), "benchmark part")


def _is_circle_at(edge, z: float, centres) -> bool:
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.GeomAbs import GeomAbs_Circle

    c = BRepAdaptor_Curve(edge)
    if c.GetType() != GeomAbs_Circle:
        return False
    o = c.Circle().Location()
    return abs(o.Z() - z) < 1e-7 and any(abs(o.X() - x) + abs(o.Y() - y) < 1e-7 for x, y in centres)


BUILDERS = {
    "filleted_box": filleted_box_shape,
    "plate_with_holes": plate_with_holes_shape,
    "bottle": bottle_shape,
    "revolved_profile": revolved_profile_shape,
    "lofted_solid": lofted_solid_shape,
    "benchmark_part": benchmark_shape,
}


def build(name: str):
    """The shape of the test part `name` (one of BUILDERS)."""
    if name not in BUILDERS:
        raise ValueError(f"vecsurf.cad_parts: no part named {name!r}; the parts are "
                         + ", ".join(BUILDERS))
    cad.require_occ()
    return BUILDERS[name]()


def write_step(shape, path) -> Path:
    """Write `shape` to an AP214 STEP file at `path` (STEPControl_Writer)."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with cad.quiet_occ():
        writer = STEPControl_Writer()
        Interface_Static.SetCVal_s("write.step.schema", "AP214IS")
        if writer.Transfer(shape, STEPControl_AsIs) != IFSelect_RetDone \
                or writer.Write(str(path)) != IFSelect_RetDone:
            raise RuntimeError(f"vecsurf.cad_parts: could not write the STEP file {path}")
    return path


def _writer(name: str):
    def write(path) -> Path:
        return write_step(build(name), path)
    write.__name__ = name
    write.__doc__ = f"Write the {name.replace('_', ' ')} (see {BUILDERS[name].__name__}) to STEP at `path`."
    return write


filleted_box = _writer("filleted_box")
plate_with_holes = _writer("plate_with_holes")
bottle = _writer("bottle")
revolved_profile = _writer("revolved_profile")
lofted_solid = _writer("lofted_solid")
benchmark_part = _writer("benchmark_part")


def colored_assembly(path, offsets=((0.0, 0.0, 0.0), (50.0, 0.0, 0.0)),
                     part_color=(0.1, 0.2, 0.8), face_color=(0.9, 0.1, 0.1)) -> Path:
    """An assembly of one part, the filleted box, placed at each of `offsets`:
    the part coloured `part_color` (linear RGB), its first face `face_color`.
    Written with the XCAF writer (STEPCAFControl_Writer, AP214), which keeps
    colours and placements."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.Quantity import Quantity_Color, Quantity_TOC_RGB
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_AsIs
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_ColorType, XCAFDoc_DocumentTool
    from OCP.gp import gp_Trsf, gp_Vec

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    box = build("filleted_box")
    doc = TDocStd_Document(TCollection_ExtendedString("XmlXCAF"))
    shapes = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    colors = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    surf = XCAFDoc_ColorType.XCAFDoc_ColorSurf
    assembly = shapes.NewShape()
    part = shapes.AddShape(box, False)
    colors.SetColor(part, Quantity_Color(*part_color, Quantity_TOC_RGB), surf)
    first = shapes.AddSubShape(part, cad.shape_faces(box)[0].shape)
    colors.SetColor(first, Quantity_Color(*face_color, Quantity_TOC_RGB), surf)
    for offset in offsets:
        move = gp_Trsf()
        move.SetTranslation(gp_Vec(*offset))
        shapes.AddComponent(assembly, part, TopLoc_Location(move))
    shapes.UpdateAssemblies()
    with cad.quiet_occ():
        writer = STEPCAFControl_Writer()
        writer.SetColorMode(True)
        if not writer.Transfer(doc, STEPControl_AsIs) or writer.Write(str(path)) != IFSelect_RetDone:
            raise RuntimeError(f"vecsurf.cad_parts: could not write the STEP file {path}")
    return path


# ---------------------------------------------------------------------------
#  Truths: Open CASCADE's own mesh and area
# ---------------------------------------------------------------------------

def occ_area(shape) -> float:
    """The area of all faces of `shape` (BRepGProp.SurfaceProperties_s)."""
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    props = GProp_GProps()
    BRepGProp.SurfaceProperties_s(shape, props)
    return props.Mass()


def occ_inside(shape, points, tolerance: float = 1e-9) -> np.ndarray:
    """Whether each point (N, 3) lies strictly inside the solid `shape`, by
    Open CASCADE's classifier (BRepClass3d_SolidClassifier; a point on the
    boundary, within `tolerance`, is not inside)."""
    from OCP.BRepClass3d import BRepClass3d_SolidClassifier
    from OCP.TopAbs import TopAbs_IN

    classifier = BRepClass3d_SolidClassifier(shape)
    out = np.zeros(len(points), dtype=bool)
    for k, p in enumerate(np.asarray(points, dtype=float)):
        classifier.Perform(_pnt(p), tolerance)
        out[k] = classifier.State() == TopAbs_IN
    return out


def reference_mesh(step_or_shape, rel_deflection: float = 1e-3):
    """Open CASCADE's mesh of a part (BRepMesh_IncrementalMesh, linear
    deflection rel_deflection x the part's bounding-box diagonal): vertices
    (N, 3), triangles (M, 3) wound so that their normals point out of the
    solid, and each triangle's face index in the importer's face order."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopAbs import TopAbs_REVERSED
    from OCP.TopLoc import TopLoc_Location

    if isinstance(step_or_shape, (str, Path)):
        faces = [f.shape for f in cad.step_faces(step_or_shape)]
    else:
        faces = [f.shape for f in cad.shape_faces(step_or_shape)]
    diagonal = cad.faces_diagonal(faces)
    vertices, triangles, face_index = [], [], []
    count = 0
    for k, face in enumerate(faces):
        BRepMesh_IncrementalMesh(face, rel_deflection * diagonal, False, 0.5, False)
        loc = TopLoc_Location()
        mesh = BRep_Tool.Triangulation_s(face, loc)
        if mesh is None:
            raise RuntimeError(f"vecsurf.cad_parts: Open CASCADE did not mesh face {k}")
        trsf = loc.Transformation()
        nodes = np.array([mesh.Node(i).Transformed(trsf).Coord() for i in range(1, mesh.NbNodes() + 1)])
        tris = np.array([mesh.Triangle(i).Get() for i in range(1, mesh.NbTriangles() + 1)]) - 1
        if face.Orientation() == TopAbs_REVERSED:
            tris = tris[:, ::-1]
        vertices.append(nodes)
        triangles.append(tris + count)
        face_index.append(np.full(len(tris), k))
        count += len(nodes)
    return (np.concatenate(vertices), np.concatenate(triangles).astype(np.int64),
            np.concatenate(face_index).astype(np.int64))
