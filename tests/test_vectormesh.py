"""vectormesh: the same surface, from the same parameters, as a triangle mesh.

Vertices against the closed form, normals at poles, closed seams, the chord
error bound, second-order convergence of ray distances, swapping the type in a
scene, and the `tessellate` command.
"""

import subprocess
import sys

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from conftest import SPHERE, TORUS, TORUS_XML, angle_between, mi_rays, random_rays, torus_distance, torus_hits, torus_normal


def mesh(shape, **kw):
    return mi.load_dict(dict(shape, type="vectormesh", **kw))


def arrays(m):
    p = mi.traverse(m)
    return (np.array(p["vertex_positions"], dtype=np.float64).reshape(-1, 3),
            np.array(p["vertex_normals"], dtype=np.float64).reshape(-1, 3),
            np.array(p["vertex_texcoords"], dtype=np.float64).reshape(-1, 2),
            np.array(p["faces"]).reshape(-1, 3))


def test_vertices_and_normals_exact(variant_scalar):
    P, N, UV, F = arrays(mesh(TORUS, u_res=48, v_res=24))
    assert torus_distance(P).max() < 1e-6
    assert angle_between(N, torus_normal(P)).max() < 1e-5
    assert UV.min() >= 0 and UV.max() <= 1
    # triangles wind like F_u x F_v: geometric normals agree with the vertex normals
    g = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    assert np.all(np.sum(g * N[F[:, 0]], axis=1) > 0)


def test_poles_have_finite_unit_normals(variant_scalar):
    m = mesh(SPHERE, u_res=16, v_res=32)
    P, N, UV, F = arrays(m)
    assert np.isfinite(N).all()
    assert np.allclose(np.linalg.norm(N, axis=1), 1, atol=1e-6)
    poles = np.abs(np.abs(P[:, 2]) - 1) < 1e-6
    assert poles.sum() == 2 * 33
    assert np.allclose(N[poles], P[poles], atol=1e-3)  # the pole normal is +-z
    # zero-area triangles at the poles are left out: 2 x 16 x 32 - 2 x 32
    assert m.face_count() == 2 * 16 * 32 - 2 * 32


def test_seam_is_closed(variant_llvm):
    """Rays along the normal onto the seam u = 0 of the torus (the half-plane
    y = 0, x > 0), tilted by up to 30 degrees: none falls through the mesh."""
    scene = mi.load_dict({"type": "scene", "s": mesh(TORUS, u_res=40, v_res=20)})
    rng = np.random.default_rng(7)
    n = 20_000
    v = rng.uniform(0, 2 * np.pi, n)
    target = np.stack([1 + 0.35 * np.cos(v), np.zeros(n), 0.35 * np.sin(v)], axis=1)
    normal = torus_normal(target)
    tilt = rng.normal(size=(n, 3))
    tilt -= np.sum(tilt * normal, axis=1, keepdims=True) * normal
    tilt *= (np.tan(np.radians(30)) * rng.random(n) / np.linalg.norm(tilt, axis=1))[:, None]
    o = target + 2 * (normal + tilt)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    si = scene.ray_intersect(mi_rays(o.astype(np.float32), d.astype(np.float32)))
    assert np.all(np.array(si.is_valid())), "a ray through the seam fell through the mesh"


def test_chord_error_bound(variant_scalar):
    eps = 2e-3
    P, N, UV, F = arrays(mesh(TORUS, chord_error=eps))
    # centroids and edge midpoints: the farthest points of a flat triangle from the surface
    c = (P[F[:, 0]] + P[F[:, 1]] + P[F[:, 2]]) / 3
    mids = np.concatenate([(P[F[:, i]] + P[F[:, (i + 1) % 3]]) / 2 for i in range(3)])
    assert torus_distance(c).max() <= eps
    assert torus_distance(mids).max() <= eps
    # and not wastefully fine: the error is within a factor 10 of the target
    assert torus_distance(c).max() > eps / 10


def test_distance_error_converges_at_second_order(variant_llvm):
    """Mean |t_mesh - t_true| at three resolutions: halving the cells quarters it."""
    rng = np.random.default_rng(8)
    o, d = random_rays(50_000, [-1.35, -1.35, -0.35], [1.35, 1.35, 0.35], rng)
    hit, tt, tn = torus_hits(o, d)
    cos = np.abs(np.sum(d * tn, axis=1))
    keep = hit & (cos > 0.3)
    ts = []
    for res in (16, 32, 64):
        scene = mi.load_dict({"type": "scene", "s": mesh(TORUS, u_res=2 * res, v_res=res)})
        si = scene.ray_intersect(mi_rays(o, d))
        valid = np.array(si.is_valid())
        assert valid[keep].mean() > 0.99
        keep &= valid
        ts.append(np.array(si.t, dtype=np.float64))
    errors = [np.mean(np.abs(t[keep] - tt[keep])) for t in ts]
    r1, r2 = errors[0] / errors[1], errors[1] / errors[2]
    assert 3.0 < r1 < 5.5 and 3.0 < r2 < 5.5, f"errors {errors}, ratios {r1:.2f}, {r2:.2f}"


def test_swapping_the_type_is_all_it_takes(variant_scalar):
    """Every vectorsurface parameter, the tree's included, is accepted."""
    shape = dict(TORUS, gamma=2.0**-8, min_distance=5.0, max_depth=8, neighbors=False,
                 split="extrema", max_normal_angle=0.3, max_samples=1 << 20)
    assert mi.load_dict(shape).class_name() == "VectorSurface"
    m = mi.load_dict(dict(shape, type="vectormesh"))
    assert m.class_name() == "VectorMesh" and m.face_count() > 100


def test_tessellate_command(tmp_path):
    xml = tmp_path / "torus.xml"
    xml.write_text(TORUS_XML)
    out = tmp_path / "torus.ply"
    r = subprocess.run([sys.executable, "-m", "vecsurf", "tessellate", str(xml), "-o", str(out),
                        "--res", "20", "10"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "400 triangles" in r.stdout
    mi.set_variant("scalar_rgb")
    ply = mi.load_dict({"type": "ply", "filename": str(out)})
    assert ply.face_count() == 400
    P = np.array(mi.traverse(ply)["vertex_positions"]).reshape(-1, 3)
    assert torus_distance(P.astype(np.float64)).max() < 1e-6
