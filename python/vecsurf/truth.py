"""Independent truths for ray hits on vector surfaces, shared by the tests and
`python -m vecsurf study`.

- closed forms for the sphere and the torus (float64 on the float32 rays that
  Mitsuba traces);
- for any other surface, hits polished by Newton's method on F(u, v) = o + t d
  in float64, from the (u, v, t) of a fine mesh: the answer of the formula,
  not of the classification tree;
- the hole and false-hit counts and the t and normal errors of a traced hit set.
"""

from __future__ import annotations

import math
import re

import numpy as np

TORUS = {
    "type": "vectorsurface",
    "x": "(R + r*cos(v)) * cos(u)",
    "y": "(R + r*cos(v)) * sin(u)",
    "z": "r*sin(v)",
    "u_min": 0.0, "u_max": "2*pi", "v_min": 0.0, "v_max": "2*pi",
    "R": 1.0, "r": 0.35,
}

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

#: A hit whose true hit has |cos(ray, normal)| below this may be missed.
COS_MIN = 1e-3
#: A hit farther than this from the true surface is a false hit.
MISS_DIST = 1e-4


# ---------------------------------------------------------------------------
#  Rays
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
    import mitsuba as mi

    return mi.Ray3f(mi.Point3f(*[mi.Float(o[:, i]) for i in range(3)]),
                    mi.Vector3f(*[mi.Float(d[:, i]) for i in range(3)]))


def trace(scene, o, d, maxt=None, shading=False):
    """Intersect rays with a scene: (valid, t, n, p, uv) as float64 numpy arrays;
    n is the geometric normal, or the shading normal with `shading` (a mesh's
    interpolated one). Read while `scene` is alive: Mitsuba evaluates lazily."""
    import drjit as dr
    import mitsuba as mi

    ray = mi_rays(np.asarray(o, np.float32), np.asarray(d, np.float32))
    if maxt is not None:
        ray.maxt = mi.Float(np.asarray(maxt, np.float32))
    si = scene.ray_intersect(ray)
    n = si.sh_frame.n if shading else si.n
    valid = si.is_valid()
    # one kernel for all outputs: converting them one by one would trace the rays again each time
    dr.eval(valid, si.t, n, si.p, si.uv)
    dr.sync_thread()
    vec = lambda x, k: np.stack([np.array(x[i], dtype=np.float64) for i in range(k)], axis=1)  # noqa: E731
    return (np.array(valid), np.array(si.t, dtype=np.float64), vec(n, 3), vec(si.p, 3),
            vec(si.uv, 2))


def angle_between(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    c = np.clip(np.sum(a * b, axis=1), -1, 1)
    s = np.linalg.norm(np.cross(a, b), axis=1)
    return np.arctan2(s, c)


# ---------------------------------------------------------------------------
#  Closed forms
# ---------------------------------------------------------------------------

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


# ---------------------------------------------------------------------------
#  Any surface: F in numpy, and Newton on o + t d = F(u, v) in float64
# ---------------------------------------------------------------------------

_NUMPY_NAMES = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos,
    "atan": np.arctan, "atan2": np.arctan2, "sinh": np.sinh, "cosh": np.cosh,
    "tanh": np.tanh, "exp": np.exp, "log": np.log, "sqrt": np.sqrt, "abs": np.abs,
    "pow": np.power, "min": np.minimum, "max": np.maximum, "pi": math.pi, "e": math.e,
}


class Parametric:
    """F(u, v) of a vectorsurface dict (no to_world), evaluated by numpy in
    float64: an evaluator independent of the plugin's expression compiler."""

    def __init__(self, shape: dict):
        names = dict(_NUMPY_NAMES)
        names.update({k: float(v) for k, v in shape.items()
                      if isinstance(v, (int, float)) and not isinstance(v, bool)})
        self._names = names
        # the plugin's ^ is a power; Python's is **
        self._code = [compile(re.sub(r"\^", "**", shape[c]), c, "eval") for c in "xyz"]
        self.u_range = (self._const(shape.get("u_min", 0.0)), self._const(shape.get("u_max", 1.0)))
        self.v_range = (self._const(shape.get("v_min", 0.0)), self._const(shape.get("v_max", 1.0)))

    def _const(self, value) -> float:
        if isinstance(value, str):
            return float(eval(compile(value, "range", "eval"), {"__builtins__": {}}, self._names))
        return float(value)

    def __call__(self, u, v) -> np.ndarray:
        env = dict(self._names, u=np.asarray(u, np.float64), v=np.asarray(v, np.float64))
        out = [np.broadcast_to(eval(c, {"__builtins__": {}}, env), env["u"].shape) for c in self._code]
        return np.stack(out, axis=-1)

    def derivatives(self, u, v, h=1e-6):
        """F, F_u, F_v (central differences: errors near 1e-10)."""
        return (self(u, v), (self(u + h, v) - self(u - h, v)) / (2 * h),
                (self(u, v + h) - self(u, v - h)) / (2 * h))

    def from_uv01(self, uv):
        """(u, v) from Mitsuba's uv in [0, 1]^2."""
        (u0, u1), (v0, v1) = self.u_range, self.v_range
        return u0 + uv[:, 0] * (u1 - u0), v0 + uv[:, 1] * (v1 - v0)


def polish_hits(surface: Parametric, o, d, valid, t, uv, iterations=8):
    """Newton on F(u, v) - o - t d = 0 from approximate hits (a fine mesh's):
    (hit, t, n) where the iteration converged to a residual below 1e-9."""
    with np.errstate(all="ignore"):  # rays that do not converge may overflow: not hits
        return _polish(surface, o.astype(np.float64), d.astype(np.float64), valid, t, uv,
                       iterations)


def _polish(surface, o, d, valid, t, uv, iterations):
    u, v = surface.from_uv01(uv)
    t = np.where(valid, t, 0.0).astype(np.float64)
    for _ in range(iterations):
        F, Fu, Fv = surface.derivatives(u, v)
        g = F - o - t[:, None] * d
        J = np.stack([Fu, Fv, -d], axis=2)
        ok = np.abs(np.linalg.det(J)) > 1e-300
        J[~ok] = np.eye(3)
        step = np.linalg.solve(J, g[..., None])[..., 0]
        u, v, t = u - step[:, 0], v - step[:, 1], t - step[:, 2]
    F, Fu, Fv = surface.derivatives(u, v)
    residual = np.linalg.norm(F - o - t[:, None] * d, axis=1)
    hit = valid & (residual < 1e-9) & (t > 0)
    n = np.cross(Fu, Fv)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return hit, np.where(hit, t, np.inf), n


def distance_to_surface(surface: Parametric, p, uv, iterations=6):
    """Distance from points p to F, by Gauss-Newton on |F(u, v) - p|^2 started
    at the (u, v) the shape reported for p."""
    u, v = surface.from_uv01(uv)
    for _ in range(iterations):
        F, Fu, Fv = surface.derivatives(u, v)
        r = F - p
        a, b, c = np.sum(Fu * Fu, 1), np.sum(Fu * Fv, 1), np.sum(Fv * Fv, 1)
        gu, gv = np.sum(Fu * r, 1), np.sum(Fv * r, 1)
        det = a * c - b * b
        det = np.where(np.abs(det) > 1e-300, det, 1.0)
        u, v = u - (c * gu - b * gv) / det, v - (a * gv - b * gu) / det
    return np.linalg.norm(surface(u, v) - p, axis=1)


# ---------------------------------------------------------------------------
#  Comparing a traced hit set with the truth
# ---------------------------------------------------------------------------

def compare(valid, t, n, truth_hit, truth_t, truth_n, d, dist_of_hit):
    """Holes (rays whose true hit has |cos| >= COS_MIN but that miss), false
    hits (hits farther than MISS_DIST from the surface on rays that truly
    miss), the relative t errors and normal angles where both hit, and the
    number of rays that must hit."""
    d = d.astype(np.float64)
    cos = np.abs(np.sum(d * truth_n, axis=1))
    must_hit = truth_hit & (cos >= COS_MIN)
    holes = np.count_nonzero(must_hit & ~valid)
    false_hits = np.count_nonzero(valid & ~truth_hit & (dist_of_hit > MISS_DIST))
    both = must_hit & valid
    rel_t = np.abs(t[both] - truth_t[both]) / truth_t[both]
    ang = angle_between(n[both], truth_n[both])
    return holes, false_hits, rel_t, ang, np.count_nonzero(must_hit)
