"""Accuracy from the scene: gamma and min_distance of each vectorsurface taken
from the scene's sensors when the shape does not give them.

The paper sets the classification tree's resolution by the viewing distance
L_min and the system's angular error gamma. A scene says both through its
cameras:

- ``min_distance`` (L_min): the smallest distance from any sensor to the
  shape's world bounding box, never below 1% of the box's diagonal (a sensor
  inside or touching the box);
- ``gamma``: the angle one pixel subtends at the centre of the image, the
  smallest over the sensors (perspective and thin-lens cameras: ``2 atan(
  tan(fov_x / 2) / width)``; orthographic: the pixel's width over L_min).

The scene is loaded twice: once with every vector surface made cheap
(``gamma`` 0.5) to read the sensors and each surface's bounds, then for real
with the derived values written into the shapes that lack them. Each shape's
``str()`` says where its values came from (``accuracy_source``), and one log
line per shape goes to the ``vecsurf`` logger. Sensors of other kinds
(radiance meters, ...) are not used; with no usable sensor the plugin's
defaults stay.
"""

from __future__ import annotations

import copy
import logging
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("vecsurf")

#: gamma of the first, cheap load (its tree is thrown away).
PROBE_GAMMA = 0.5
#: L_min is never below this fraction of the shape's bounding-box diagonal.
DISTANCE_FLOOR = 0.01
#: gamma is at most this (the plugin accepts (0, 1)).
GAMMA_CAP = 0.5
ACCURACY_KEYS = ("gamma", "min_distance")


@dataclass
class View:
    """What one sensor says about accuracy: where it is and its pixel angle."""
    index: int
    origin: np.ndarray
    pixel_angle: float | None = None  # perspective: radians per pixel
    pixel_width: float | None = None  # orthographic: world units per pixel


@dataclass
class Accuracy:
    """The values derived for one shape, and from which sensors."""
    gamma: float
    min_distance: float
    gamma_sensor: int
    distance_sensor: int
    distance: float  # before the floor

    def source(self, keys) -> str:
        parts = []
        if "gamma" in keys:
            parts.append(f"gamma from sensor {self.gamma_sensor} (angle of one pixel)")
        if "min_distance" in keys:
            floor = " (the floor: 1% of the box diagonal)" if self.min_distance > self.distance else ""
            parts.append(f"min_distance from sensor {self.distance_sensor} "
                         f"(distance {self.distance:.6g} to the surface's box){floor}")
        return "scene: " + ", ".join(parts)


def _matrix(transform) -> np.ndarray:
    return np.array(transform.matrix, dtype=np.float64).reshape(4, 4)


def sensor_views(scene) -> list[View]:
    """The sensors that set accuracy: perspective, thin-lens and orthographic."""
    import mitsuba as mi

    views = []
    for k, sensor in enumerate(scene.sensors()):
        M = _matrix(sensor.world_transform())
        width = int(sensor.film().size()[0])
        name = sensor.class_name()
        params = mi.traverse(sensor)
        if name in ("PerspectiveCamera", "ThinLensCamera") and "x_fov" in params:
            fov = math.radians(float(np.ravel(params["x_fov"])[0]))
            views.append(View(k, M[:3, 3], pixel_angle=2 * math.atan(math.tan(fov / 2) / width)))
        elif name == "OrthographicCamera":
            views.append(View(k, M[:3, 3], pixel_width=2 * np.linalg.norm(M[:3, 0]) / width))
    return views


def box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from a point to an axis-aligned box (0 inside)."""
    return float(np.linalg.norm(np.maximum(0, np.maximum(lo - p, p - hi))))


def derive(views: list[View], lo, hi) -> Accuracy | None:
    """gamma and L_min for a surface with world bounds [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if not views:
        return None
    floor = DISTANCE_FLOOR * float(np.linalg.norm(hi - lo))
    dist = [box_distance(v.origin, lo, hi) for v in views]
    near = int(np.argmin(dist))
    L = max(dist[near], floor)
    angles = [v.pixel_angle if v.pixel_angle is not None else v.pixel_width / max(d, floor)
              for v, d in zip(views, dist)]
    g = int(np.argmin(angles))
    return Accuracy(min(angles[g], GAMMA_CAP), L, views[g].index, views[near].index, dist[near])


def surface_bounds(shape) -> tuple[np.ndarray, np.ndarray]:
    m = re.search(r"surface_bounds = \[([^\]]*)\] - \[([^\]]*)\]", str(shape))
    if not m:
        raise RuntimeError("vecsurf: str(shape) of a vectorsurface lacks surface_bounds")
    return (np.array([float(x) for x in m.group(1).split(",")]),
            np.array([float(x) for x in m.group(2).split(",")]))


def probe_tags(scene) -> dict[str, object]:
    """The vector surfaces of a probe scene, by the tag their loader gave them."""
    out = {}
    for shape in scene.shapes():
        if shape.class_name() != "VectorSurface":
            continue
        m = re.search(r'accuracy_source = "probe (\d+)"', str(shape))
        if m:
            out[m.group(1)] = shape
    return out


def _with_accuracy(tree, targets_of, has, put, load, clone=copy.deepcopy):
    """Load `tree` with the accuracy each vectorsurface lacks derived from the
    sensors. targets_of(tree) lists its vectorsurfaces, has/put read and write
    one of their properties, load(tree) loads a (modified) clone(tree)."""
    import drjit as dr

    missing = [[key for key in ACCURACY_KEYS if not has(t, key)] for t in targets_of(tree)]
    if not any(missing):
        return load(tree)
    probe = clone(tree)
    for k, t in enumerate(targets_of(probe)):
        put(t, "gamma", PROBE_GAMMA)
        put(t, "accuracy_source", f"probe {k}")
    probe_scene = load(probe)
    views = sensor_views(probe_scene)
    shapes = probe_tags(probe_scene)
    accuracies = {tag: derive(views, *surface_bounds(shape)) for tag, shape in shapes.items()}
    del probe_scene, shapes
    dr.sync_thread()

    final = clone(tree)
    for k, (t, keys) in enumerate(zip(targets_of(final), missing)):
        acc = accuracies.get(str(k))
        if not keys:
            continue
        if acc is None:
            why = ("the scene has no perspective, thin-lens or orthographic sensor" if not views
                   else "it is not one of the scene's shapes (inside a shapegroup?)")
            log.info("vecsurf: vectorsurface %d: %s; gamma and min_distance keep their "
                     "defaults", k, why)
            continue
        for key in keys:
            put(t, key, float(getattr(acc, key)))
        put(t, "accuracy_source", acc.source(keys))
        used = ", ".join(f"{key} = {getattr(acc, key):.6g}" for key in keys)
        log.info("vecsurf: vectorsurface %d: %s (%s)", k, used, acc.source(keys))
    return load(final)


# ---------------------------------------------------------------------------
#  Dictionaries
# ---------------------------------------------------------------------------

def _vector_dicts(d: dict) -> list[dict]:
    out = [d] if d.get("type") == "vectorsurface" else []
    for v in d.values():
        if isinstance(v, dict):
            out += _vector_dicts(v)
    return out


def _copy_dicts(d: dict) -> dict:
    """A copy of the nested dictionaries; Mitsuba objects in them are shared."""
    return {k: _copy_dicts(v) if isinstance(v, dict) else v for k, v in d.items()}


def load_dict(scene_dict: dict, **kwargs):
    """mi.load_dict, with gamma and min_distance that a vectorsurface lacks
    derived from the scene's sensors (see the module's documentation)."""
    import mitsuba as mi

    if scene_dict.get("type") != "scene":
        return mi.load_dict(scene_dict, **kwargs)

    def put(d, key, value):
        d[key] = value

    return _with_accuracy(scene_dict, _vector_dicts, lambda d, key: key in d, put,
                          lambda tree: mi.load_dict(tree, **kwargs), _copy_dicts)


# ---------------------------------------------------------------------------
#  XML files
# ---------------------------------------------------------------------------

def _inline_includes(root: ET.Element, folder: Path, folders: list[Path]) -> None:
    """Replace <include filename=.../> by the included file's children, so that
    its shapes are seen too; its folder joins `folders`, which go on the file
    resolver, so that its relative paths still resolve."""
    for parent in list(root.iter()):
        for i, child in enumerate(list(parent)):
            if child.tag != "include":
                continue
            path = Path(child.get("filename", ""))
            if not path.is_absolute():
                path = folder / path
            sub = ET.parse(path).getroot()
            folders.append(path.resolve().parent)
            _inline_includes(sub, path.parent, folders)
            parent.remove(child)
            for j, el in enumerate(list(sub)):
                parent.insert(i + j, el)


def _vector_elements(root: ET.Element) -> list[ET.Element]:
    return [el for el in root.iter("shape") if el.get("type") == "vectorsurface"]


def _has_property(shape: ET.Element, name: str) -> bool:
    return any(c.get("name") == name for c in shape)


def _put_property(shape: ET.Element, name: str, value) -> None:
    for el in [c for c in shape if c.get("name") == name]:
        shape.remove(el)
    tag = "string" if isinstance(value, str) else "float"
    ET.SubElement(shape, tag, name=name, value=value if tag == "string" else repr(value))


def _load_xml(root: ET.Element, folders: list[Path], params: dict):
    import mitsuba as mi

    fr = mi.file_resolver()
    saved = [str(p) for p in fr]
    for folder in reversed(folders):  # the scene's own folder first
        fr.prepend(str(folder))
    try:
        return mi.load_string(ET.tostring(root, encoding="unicode"), **params)
    finally:
        fr.clear()
        for p in saved:
            fr.append(p)


def load_file(path, **params):
    """mi.load_file, with gamma and min_distance that a vectorsurface lacks
    derived from the scene's sensors (see the module's documentation).
    `params` set the scene's <default> parameters, as for mi.load_file.

    A STEP file (.step, .stp) loads as a scene showing the part
    (vecsurf.cad.part_scene); a vectorsurface of an XML scene whose filename is
    a STEP file reads the part converted from it. Conversions are cached
    (vecsurf.cad.cache_dir())."""
    import mitsuba as mi

    from vecsurf import cad

    path = Path(path)
    folder = path.resolve().parent
    if path.suffix.lower() in cad.STEP_SUFFIXES:
        root, folders = cad.part_scene(path), [folder]
    else:
        root, folders = ET.parse(path).getroot(), [folder]
        if root.tag != "scene":
            if not cad.convert_step_references(root, folders):
                return mi.load_file(str(path), **params)
            return _load_xml(root, folders, params)
        _inline_includes(root, folder, folders)
        cad.convert_step_references(root, folders)
    return _with_accuracy(root, _vector_elements, _has_property, _put_property,
                          lambda tree: _load_xml(tree, folders, params))
