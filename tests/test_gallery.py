"""Every gallery scene against its vectormesh reference, in the same scene.

Geometry without noise: the `aov` integrator (depth and shading normal, the same
seed and pixel samples) on the vector surface and on a mesh whose chord error
is 2e-4 of the surface's size. Bounds: the mean relative depth difference is at
most 5e-4, and at most 1.5% of the pixels (silhouettes, where a pixel's samples
fall on different sides of an edge) differ by more than 1% in depth or 0.05 in
the normal. (Measured: 1e-5 to 8e-5, and at most 0.3% of the pixels.) Shading: one `path` render of each, mean absolute difference within
5% of the mean pixel value. On failure the images and their difference are
written as EXR and PNG to tests/_failures/<scene>.
"""

from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi

from conftest import ROOT, save_failure_images
from vecsurf.cli import as_meshes

SCENES = ["sphere", "ellipsoid", "torus", "mobius", "klein", "helicoid", "seashell", "teapot"]
AOV = {"type": "aov", "aovs": "dd:depth,nn:sh_normal"}


def load_pair(name, chord=2e-4, **params):
    mi.file_resolver().prepend(str(ROOT / "scenes"))
    path = ROOT / "scenes" / f"{name}.xml"
    params = {k: str(v) for k, v in params.items()}
    vec = mi.load_file(str(path), **params)
    shape = [s for s in vec.shapes() if s.class_name() == "VectorSurface"][0]
    diag = float(np.linalg.norm(np.array(shape.bbox().max) - np.array(shape.bbox().min)))
    mesh = mi.load_string(as_meshes(path.read_text(), chord_error=chord * diag), **params)
    # the reference really is a mesh
    assert [s.class_name() for s in mesh.shapes()].count("VectorMesh") == 1
    return vec, mesh


def render(scene, integrator=None, seed=0):
    img = mi.render(scene, integrator=mi.load_dict(integrator) if integrator else None,
                    seed=seed)
    img = np.array(img, dtype=np.float64)
    assert np.isfinite(img).all(), "the render has NaN or Inf values"
    return img


@pytest.mark.parametrize("name", SCENES)
def test_geometry_matches_mesh(variant_llvm, name):
    vec, mesh = load_pair(name, spp=4, resx=64, resy=48)
    a, b = render(vec, AOV), render(mesh, AOV)
    depth_a, depth_b = a[..., 0], b[..., 0]
    rel = np.abs(depth_a - depth_b) / np.maximum(depth_b, 1e-3)
    normal_diff = np.linalg.norm(a[..., 1:4] - b[..., 1:4], axis=2)
    bad = (rel > 1e-2) | (normal_diff > 0.05)
    ok = rel.mean() <= 5e-4 and bad.mean() <= 0.015
    if not ok:
        folder = save_failure_images(f"gallery_{name}", {
            "vectorsurface_depth": depth_a, "vectormesh_depth": depth_b,
            "difference": np.abs(depth_a - depth_b)})
        pytest.fail(f"{name}: mean relative depth difference {rel.mean():.3g}, "
                    f"{bad.mean():.2%} of the pixels differ; images in {folder}")


@pytest.mark.parametrize("name", SCENES)
def test_shading_matches_mesh(variant_llvm, name):
    vec, mesh = load_pair(name, spp=16, resx=48, resy=36)
    a, b = render(vec), render(mesh)
    mae = np.abs(a - b).mean()
    if not mae <= 0.05 * b.mean():
        folder = save_failure_images(f"gallery_path_{name}",
                                     {"vectorsurface": a, "vectormesh": b,
                                      "difference": np.abs(a - b)})
        pytest.fail(f"{name}: mean absolute difference {mae:.4g} against a mean of "
                    f"{b.mean():.4g}; images in {folder}")


def test_image_error_converges_with_mesh_resolution(variant_llvm):
    """Depth error of torus meshes against the vector torus at three resolutions:
    the chord error falls 4x per halving of the cells, and so does the error."""
    path = ROOT / "scenes" / "torus.xml"
    mi.file_resolver().prepend(str(ROOT / "scenes"))
    params = dict(spp="4", resx="96", resy="72")
    ref_img = render(mi.load_file(str(path), **params), AOV)
    ref = ref_img[..., 0]
    # pixels on the torus: not the background, not the floor (normal exactly +z)
    on_torus = (ref > 0) & (np.abs(ref_img[..., 3] - 1) > 1e-6)
    assert on_torus.mean() > 0.1
    errors = []
    for res in (12, 24, 48):
        mesh = mi.load_string(as_meshes(path.read_text(), res=(2 * res, res)), **params)
        assert [s.class_name() for s in mesh.shapes()].count("VectorMesh") == 1
        d = render(mesh, AOV)[..., 0]
        # the median ignores silhouette pixels, where the mesh's inset shows the floor
        errors.append(np.median(np.abs(d - ref)[on_torus]))
    r1, r2 = errors[0] / errors[1], errors[1] / errors[2]
    assert 2.5 < r1 < 6 and 2.5 < r2 < 6, f"depth errors {errors}, ratios {r1:.2f} {r2:.2f}"
