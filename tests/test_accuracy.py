"""Accuracy from the scene: vecsurf.load_dict / load_file (and `render`) give a
vectorsurface without gamma or min_distance the values its sensors call for.

Truths: L_min is the distance from the camera's origin to the torus' box
[-1.35, 1.35]^2 x [-0.35, 0.35] (closed form), gamma the angle of the centre
pixel, 2 atan(tan(fov / 2) / width)."""

import math
import re
import subprocess
import sys

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
import vecsurf

from conftest import TORUS, TORUS_XML


def camera(origin, target, fov, width, height=None):
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target,
                                                       up=[0, 0, 1] if origin[2] == 0 else [0, 1, 0]),
            "film": {"type": "hdrfilm", "width": width, "height": height or width,
                     "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1}}


def torus_scene(*cameras, **shape):
    d = {"type": "scene", "torus": dict(TORUS, **shape)}
    for k, c in enumerate(cameras):
        d[f"sensor{k}"] = c
    return d


def values(shape) -> dict:
    s = str(shape)
    out = {k: float(re.search(rf"\b{k} = ([-+0-9.e]+)", s).group(1))
           for k in ("gamma", "min_distance", "samples", "surface_leaves")}
    m = re.search(r'accuracy_source = "([^"]*)"', s)
    out["source"] = m.group(1) if m else None
    out["default"] = "min_distance = " in s and "(default)" in s.split("min_distance = ")[1].splitlines()[0]
    return out


def vector_surface(scene):
    (shape,) = [s for s in scene.shapes() if s.class_name() == "VectorSurface"]
    return shape


def pixel_angle(fov_deg, width):
    return 2 * math.atan(math.tan(math.radians(fov_deg) / 2) / width)


def test_nearest_sensor_and_smallest_pixel(variant_scalar):
    near = camera([0, -6, 0], [0, 0, 0], 40, 64)  # 6 - 1.35 from the box
    fine = camera([0, 0, 10], [0, 0, 0], 20, 128)  # 10 - 0.35, but smaller pixels
    v = values(vector_surface(vecsurf.load_dict(torus_scene(near, fine))))
    assert v["min_distance"] == pytest.approx(6 - 1.35, rel=1e-5)
    assert v["gamma"] == pytest.approx(min(pixel_angle(40, 64), pixel_angle(20, 128)), rel=1e-5)
    assert "gamma from sensor 1" in v["source"] and "min_distance from sensor 0" in v["source"]


def test_given_values_are_kept(variant_scalar):
    cam = camera([0, -6, 0], [0, 0, 0], 40, 64)
    v = values(vector_surface(vecsurf.load_dict(torus_scene(cam, gamma=0.002))))
    assert v["gamma"] == pytest.approx(0.002)
    assert v["min_distance"] == pytest.approx(4.65, rel=1e-5)
    assert "gamma" not in v["source"]
    both = values(vector_surface(vecsurf.load_dict(torus_scene(cam, gamma=0.002, min_distance=7.0))))
    assert both["source"] is None and both["min_distance"] == pytest.approx(7.0)


def test_sensor_inside_the_box_takes_the_floor(variant_scalar):
    """A camera at the centre of the torus: L_min would be 0; it is 1% of the
    box diagonal, then raised (like the default) to fit 2^21 samples."""
    cam = camera([0, 0, 0], [1, 0, 0], 40, 64)
    v = values(vector_surface(vecsurf.load_dict(torus_scene(cam))))
    assert "floor" in v["source"]
    floor = 0.01 * np.linalg.norm([2.7, 2.7, 0.7])
    assert v["min_distance"] >= floor * (1 - 1e-4) and v["samples"] <= 2**21
    assert f"raised from {floor:.4f}" in str(vector_surface(vecsurf.load_dict(torus_scene(cam))))


def test_plain_mitsuba_keeps_the_defaults(variant_scalar):
    cam = camera([0, -6, 0], [0, 0, 0], 40, 64)
    v = values(vector_surface(mi.load_dict(torus_scene(cam))))
    assert v["source"] is None and v["default"]
    assert v["gamma"] == pytest.approx(2.0**-10)


def test_far_surface_builds_a_smaller_tree_and_the_same_image(variant_llvm):
    """The same camera, the torus 4 and 40 units away: the far one derives a
    tenfold L_min and a much smaller tree; its depth image is the one that the
    plugin's (finer) defaults give, pixel for pixel (hits are exact whatever
    the tree; a too coarse tree would lose hits)."""
    cam = camera([0, -4, 0], [0, 0, 0], 30, 96)
    far = [0, 36, 0]

    def scene(loader, offset):
        # the torus faces the camera: its box is 0.7 deep along y
        d = torus_scene(cam, to_world=mi.ScalarTransform4f().translate(offset)
                        @ mi.ScalarTransform4f().rotate([1, 0, 0], 90))
        d["integrator"] = {"type": "aov", "aovs": "dd:depth"}
        return loader(d)

    near_v = values(vector_surface(scene(vecsurf.load_dict, [0, 0, 0])))
    far_scene = scene(vecsurf.load_dict, far)
    far_v = values(vector_surface(far_scene))
    assert near_v["min_distance"] == pytest.approx(4 - 0.35, rel=1e-5)
    assert far_v["min_distance"] == pytest.approx(40 - 0.35, rel=1e-5)
    assert far_v["samples"] * 20 < near_v["samples"]
    assert far_v["surface_leaves"] < 0.7 * near_v["surface_leaves"]

    img = np.array(mi.render(far_scene, seed=0))[..., 0]
    ref = np.array(mi.render(scene(mi.load_dict, far), seed=0))[..., 0]
    dr.sync_thread()
    seen = ref > 0
    assert seen.sum() > 50  # the far torus covers about 1% of the image
    assert np.array_equal(img > 0, seen)
    assert np.max(np.abs(img - ref)[seen] / ref[seen]) < 1e-5


SCENE_XML = """<scene version="3.0.0">
    <default name="res" value="32"/>
    <default name="spp" value="4"/>
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"> <lookat origin="0, -6, 0" target="0, 0, 0" up="0, 0, 1"/> </transform>
        <film type="hdrfilm"> <integer name="width" value="$res"/> <integer name="height" value="$res"/> </film>
        <sampler type="independent"> <integer name="sample_count" value="$spp"/> </sampler>
    </sensor>
    <include filename="parts/torus.xml"/>
    <shape type="ply"> <string name="filename" value="meshes/floor.ply"/> </shape>
</scene>"""


def write_scene(tmp_path):
    (tmp_path / "parts").mkdir()
    (tmp_path / "meshes").mkdir()
    (tmp_path / "parts" / "torus.xml").write_text(TORUS_XML)
    mi.load_dict({"type": "rectangle"}).write_ply(str(tmp_path / "meshes" / "floor.ply"))
    (tmp_path / "scene.xml").write_text(SCENE_XML)
    return tmp_path / "scene.xml"


def test_load_file_sees_included_shapes_and_keeps_relative_paths(variant_scalar, tmp_path):
    path = write_scene(tmp_path)
    scene = vecsurf.load_file(path, res="48")
    assert sorted(s.class_name() for s in scene.shapes()) == ["PLYMesh", "VectorSurface"]
    v = values(vector_surface(scene))
    assert v["min_distance"] == pytest.approx(6 - 1.35, rel=1e-5)
    assert v["gamma"] == pytest.approx(pixel_angle(40, 48), rel=1e-5)
    assert values(vector_surface(mi.load_file(str(path))))["default"]


def test_render_command_reports_the_derived_values(tmp_path):
    path = write_scene(tmp_path)
    r = subprocess.run([sys.executable, "-m", "vecsurf", "render", str(path), "--spp", "1",
                        "-o", str(tmp_path / "out.exr")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    g = pixel_angle(40, 32)
    assert re.search(rf"vectorsurface 0: gamma = {g:.6g}, min_distance = 4\.65\b", r.stdout), r.stdout
    assert "min_distance from sensor 0" in r.stdout
