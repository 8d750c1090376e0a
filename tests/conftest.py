"""Shared fixtures and closed-form references for the vecsurf tests."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi
import vecsurf  # noqa: F401  (registers the plugin folder)

ROOT = Path(__file__).resolve().parent.parent
FAILURES = ROOT / "tests" / "_failures"

TORUS = {
    "type": "vectorsurface",
    "x": "(R + r*cos(v)) * cos(u)",
    "y": "(R + r*cos(v)) * sin(u)",
    "z": "r*sin(v)",
    "u_min": 0.0, "u_max": "2*pi", "v_min": 0.0, "v_max": "2*pi",
    "R": 1.0, "r": 0.35,
}

# The same torus as a scene file holding only it
TORUS_XML = """<scene version="3.0.0">
    <shape type="vectorsurface">
        <string name="x" value="(R + r*cos(v)) * cos(u)"/>
        <string name="y" value="(R + r*cos(v)) * sin(u)"/>
        <string name="z" value="r*sin(v)"/>
        <string name="u_max" value="2*pi"/> <string name="v_max" value="2*pi"/>
        <float name="R" value="1"/> <float name="r" value="0.35"/>
    </shape>
</scene>"""

# Latitude-longitude sphere of radius `a` (poles at u = 0 and u = pi); with
# this order of u and v, F_u x F_v points outwards
SPHERE = {
    "type": "vectorsurface",
    "x": "a*sin(u)*cos(v)",
    "y": "a*sin(u)*sin(v)",
    "z": "a*cos(u)",
    "u_min": 0.0, "u_max": "pi", "v_min": 0.0, "v_max": "2*pi",
    "a": 1.0,
}


@pytest.fixture
def variant_llvm():
    mi.set_variant("llvm_ad_rgb")
    yield "llvm_ad_rgb"


@pytest.fixture
def variant_scalar():
    mi.set_variant("scalar_rgb")
    yield "scalar_rgb"


def run_python(code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter: a crash fails a test instead of the run."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ))


# ---------------------------------------------------------------------------
#  Rays and closed forms (float64 on the float32 rays Mitsuba traces)
# ---------------------------------------------------------------------------

def random_rays(n: int, lo, hi, rng: np.random.Generator):
    """Origins on a sphere around the box, aimed at random points of the box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = 0.5 * (lo + hi)
    radius = 1.5 * np.linalg.norm(hi - lo)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o = c + radius * dirs
    target = lo + rng.random((n, 3)) * (hi - lo)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def mi_rays(o: np.ndarray, d: np.ndarray):
    return mi.Ray3f(mi.Point3f(*[mi.Float(o[:, i]) for i in range(3)]),
                    mi.Vector3f(*[mi.Float(d[:, i]) for i in range(3)]))


def trace(scene, o, d, maxt=None):
    """Intersect rays with a scene: (valid, t, n, p, uv) as float64 numpy arrays."""
    ray = mi_rays(np.asarray(o, np.float32), np.asarray(d, np.float32))
    if maxt is not None:
        ray.maxt = mi.Float(np.asarray(maxt, np.float32))
    si = scene.ray_intersect(ray)
    vec = lambda x, k: np.stack([np.array(x[i], dtype=np.float64) for i in range(k)], axis=1)  # noqa: E731
    return (np.array(si.is_valid()), np.array(si.t, dtype=np.float64), vec(si.n, 3),
            vec(si.p, 3), vec(si.uv, 2))


def load_in_subprocess(load: str, variant: str = "scalar_rgb") -> str:
    """Run `load` (Python that loads something) in a fresh interpreter; its
    stdout ends with ALIVE if the process survived, and holds LOADED or
    ERROR: <message>. A crash fails the calling test, not the run."""
    r = run_python(textwrap.dedent(f"""
        import mitsuba as mi, vecsurf
        mi.set_variant({variant!r})
        try:
            {load}
            print('LOADED')
        except Exception as e:
            print('ERROR:', e)
        print('ALIVE')
    """))
    assert r.returncode == 0, r.stderr
    return r.stdout


def sphere_hits(o, d, radius=1.0):
    """Nearest t >= 0, the normal there, and whether there is a hit."""
    o = o.astype(np.float64)
    d = d.astype(np.float64)
    a = np.sum(d * d, axis=1)  # the float32 directions are not exactly unit
    b = np.sum(o * d, axis=1)
    c = np.sum(o * o, axis=1) - radius * radius
    disc = b * b - a * c
    hit = disc >= 0
    s = np.sqrt(np.maximum(disc, 0))
    t0, t1 = (-b - s) / a, (-b + s) / a
    t = np.where(t0 >= 0, t0, t1)
    hit &= t >= 0
    p = o + t[:, None] * d
    n = p / radius
    return hit, np.where(hit, t, np.inf), n


def torus_distance(p, R=1.0, r=0.35):
    q = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - R
    return np.abs(np.sqrt(q * q + p[:, 2] ** 2) - r)


def torus_normal(p, R=1.0):
    with np.errstate(invalid="ignore", divide="ignore"):  # points on the axis: NaN
        rho = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
        c = np.stack([p[:, 0] / rho * R, p[:, 1] / rho * R, np.zeros(len(p))], axis=1)
        n = p - c
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def torus_hits(o, d, R=1.0, r=0.35):
    """Nearest root of the torus quartic (z-axis torus at the origin)."""
    o = o.astype(np.float64)
    d = d.astype(np.float64)
    dd = np.sum(d * d, axis=1)
    od = np.sum(o * d, axis=1)
    oo = np.sum(o * o, axis=1)
    k = oo - R * R - r * r
    # (|p|^2 - R^2 - r^2)^2 + 4 R^2 (p_z^2 - r^2) = 0 with p = o + t d
    a4 = dd * dd
    a3 = 4 * dd * od
    a2 = 2 * dd * k + 4 * od * od + 4 * R * R * d[:, 2] ** 2
    a1 = 4 * k * od + 8 * R * R * o[:, 2] * d[:, 2]
    a0 = k * k + 4 * R * R * (o[:, 2] ** 2 - r * r)
    coeffs = np.stack([a3, a2, a1, a0], axis=1) / a4[:, None]
    n = len(o)
    comp = np.zeros((n, 4, 4))
    comp[:, 0, :] = -coeffs
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1
    roots = np.linalg.eigvals(comp)
    real = np.abs(roots.imag) <= 1e-6 * (1 + np.abs(roots.real))
    t = np.where(real & (roots.real >= 0), roots.real, np.inf)
    t = np.sort(t, axis=1)
    # Polish each candidate with Newton on the quartic, in float64
    for _ in range(3):
        tt = np.where(np.isfinite(t), t, 0)
        f = (((tt + coeffs[:, :1]) * tt + coeffs[:, 1:2]) * tt + coeffs[:, 2:3]) * tt + coeffs[:, 3:4]
        df = ((4 * tt + 3 * coeffs[:, :1]) * tt + 2 * coeffs[:, 1:2]) * tt + coeffs[:, 2:3]
        step = np.where(np.abs(df) > 0, f / np.where(df == 0, 1, df), 0)
        t = np.where(np.isfinite(t), t - np.clip(step, -1e-3, 1e-3), t)
    t_near = np.min(np.where(t >= 0, t, np.inf), axis=1)
    hit = np.isfinite(t_near)
    p = o + np.where(hit, t_near, 0)[:, None] * d
    return hit, t_near, torus_normal(p, R)


def angle_between(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    c = np.clip(np.sum(a * b, axis=1), -1, 1)
    s = np.linalg.norm(np.cross(a, b), axis=1)
    return np.arctan2(s, c)


def save_failure_images(name: str, images: dict) -> Path:
    """Write images (EXR and PNG) for a failed comparison; returns the folder."""
    folder = FAILURES / name
    folder.mkdir(parents=True, exist_ok=True)
    for key, img in images.items():
        bmp = mi.Bitmap(np.ascontiguousarray(np.asarray(img, dtype=np.float32)))
        bmp.write(str(folder / f"{key}.exr"))
        bmp.convert(mi.Bitmap.PixelFormat.RGB if bmp.channel_count() >= 3 else mi.Bitmap.PixelFormat.Y,
                    mi.Struct.Type.UInt8, srgb_gamma=True).write(str(folder / f"{key}.png"))
    return folder
