/*
    surface.h -- a vector-defined surface F(u, v) placed in the world.

    A surface is either an expression program (x, y, z in u and v) or a
    Bézier patch. Holds the parameter ranges, the object to world transform
    and the periodicity of each parameter, and evaluates F, F_u, F_v in world
    space in double precision for the classification tree and the per-domain
    iteration. A figure is a list of surfaces sharing one tree.
*/

#pragma once

#include "surfaces/bezier.h"
#include "surfaces/expression.h"
#include "surfaces/interval.h"
#include "surfaces/lanes.h"
#include "surfaces/trims.h"

#include <algorithm>
#include <limits>
#include <memory>
#include <vector>

namespace vecsurf {

/// A point or vector (T = double).
template <typename T> struct Vec3T {
    T x = T(0.0), y = T(0.0), z = T(0.0);
    Vec3T() = default;
    VECSURF_INLINE Vec3T(const T &x, const T &y, const T &z) : x(x), y(y), z(z) { }
    template <typename S, std::enable_if_t<!std::is_same_v<S, T>, int> = 0>
    VECSURF_INLINE explicit Vec3T(const Vec3T<S> &a) : x(a.x), y(a.y), z(a.z) { }  // broadcast
    T operator[](int i) const { return (&x)[i]; }
    T &operator[](int i) { return (&x)[i]; }
    VECSURF_INLINE Vec3T operator+(const Vec3T &b) const { return { x + b.x, y + b.y, z + b.z }; }
    VECSURF_INLINE Vec3T operator-(const Vec3T &b) const { return { x - b.x, y - b.y, z - b.z }; }
    VECSURF_INLINE Vec3T operator*(const T &s) const { return { x * s, y * s, z * s }; }
};
using Vec3 = Vec3T<double>;
template <typename T> VECSURF_INLINE T dot(const Vec3T<T> &a, const Vec3T<T> &b) {
    return a.x * b.x + a.y * b.y + a.z * b.z;
}
template <typename T, std::enable_if_t<!std::is_same_v<T, double>, int> = 0>
VECSURF_INLINE T dot(const Vec3T<T> &a, const Vec3 &b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
template <typename T, std::enable_if_t<!std::is_same_v<T, double>, int> = 0>
VECSURF_INLINE T dot(const Vec3 &a, const Vec3T<T> &b) { return dot(b, a); }
template <typename M, typename T>
VECSURF_INLINE Vec3T<T> select(const M &m, const Vec3T<T> &a, const Vec3T<T> &b) {
    return { select(m, a.x, b.x), select(m, a.y, b.y), select(m, a.z, b.z) };
}

/// Single-precision storage for what the tree keeps per piece (bounds are
/// rounded outwards when stored, so they stay conservative).
struct Vec3f {
    float x = 0, y = 0, z = 0;
    Vec3f() = default;
    explicit Vec3f(const Vec3 &v) : x((float) v.x), y((float) v.y), z((float) v.z) { }
    operator Vec3() const { return { x, y, z }; }
    float operator[](int i) const { return (&x)[i]; }
};
template <typename T> VECSURF_INLINE T dot(const Vec3T<T> &a, const Vec3f &b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline float round_down(double x) {
    float f = (float) x;
    return (double) f > x ? std::nextafter(f, -std::numeric_limits<float>::infinity()) : f;
}
inline float round_up(double x) {
    float f = (float) x;
    return (double) f < x ? std::nextafter(f, std::numeric_limits<float>::infinity()) : f;
}
template <typename T> VECSURF_INLINE Vec3T<T> cross(const Vec3T<T> &a, const Vec3T<T> &b) {
    return { a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x };
}
template <typename T> VECSURF_INLINE T norm(const Vec3T<T> &a) { return std::sqrt(dot(a, a)); }

/// The 4-point Gauss-Legendre rule on [-1, 1] (exact to degree 7): the areas
/// of parameter cells and the lengths of perimeter edges integrate with it.
inline constexpr double GaussLegendreX[4] = { -0.8611363115940526, -0.3399810435848563,
                                              0.3399810435848563, 0.8611363115940526 };
inline constexpr double GaussLegendreW[4] = { 0.3478548451374538, 0.6521451548625461,
                                              0.6521451548625461, 0.3478548451374538 };

/// F_u x F_v counts as vanishing (a pole, an apex) below this fraction of
/// |F_u| |F_v|; the normal is then taken this fraction of the ranges inside.
constexpr double SingularRatio = 1e-6;
constexpr double SingularNudge = 1e-6;
/// ... and so it does where F_u or F_v is this small against the other: on an
/// edge collapsed to one point that derivative is rounding noise, and so is
/// the direction of F_u x F_v (double evaluations; the single-precision
/// interaction uses SingularLengthFloat).
constexpr double SingularLength = 1e-9;
constexpr double SingularLengthFloat = 1e-5;

inline bool is_singular(const Vec3 &fu, const Vec3 &fv) {
    double a = norm(fu), b = norm(fv), len = norm(cross(fu, fv));
    return !(len > SingularRatio * a * b) || len == 0 ||
           std::min(a, b) <= SingularLength * std::max(a, b);
}

/// F and its first derivatives at one parameter point (per lane), in world space.
template <typename T> struct SurfacePointT {
    Vec3T<T> p, fu, fv;
};
using SurfacePoint = SurfacePointT<double>;


/// Enclosures of F, F_u, F_v over a parameter rectangle, in world space.
struct RectBounds {
    Interval p[3], fu[3], fv[3];
};

/// ... and of F_uu, F_uv, F_vv.
struct RectBounds2 {
    Interval uu[3], uv[3], vv[3];
};

/// ... and its second derivatives.
struct SurfacePoint2 : SurfacePoint {
    Vec3 fuu, fuv, fvv;
};

/// Control point k's coordinate a, as evaluate_patch reads it (dim 3, or 4
/// homogeneous coordinates for a rational patch).
struct ControlPoints {
    const double *c;
    int dim;
    double operator()(int k, int a) const { return c[dim * k + a]; }
};

struct Surface {
    Program program;                      ///< x, y, z; unused for a patch
    BezierPatch patch;                    ///< control points; used when is_patch
    bool is_patch = false;
    double u_min = 0, u_max = 1, v_min = 0, v_max = 1;
    double to_world[3][4] = { { 1, 0, 0, 0 }, { 0, 1, 0, 0 }, { 0, 0, 1, 0 } };
    bool wrap_u = false, wrap_v = false;  ///< F(u_min, v) == F(u_max, v), ...
    /// F_u and F_v agree across the seam of a wrapping parameter (F is C^1
    /// there: the certificates' Taylor bounds may cross it)
    bool seam_smooth_u = true, seam_smooth_v = true;
    /// Edges collapsed to one point (a pole, an apex, a patch's degenerate
    /// row), numbered as Edge; and the angle the other parameter sweeps there
    /// (about its tangent plane: 2 pi at a sphere's pole, pi/2 at a patch's
    /// quarter of a lid)
    bool collapsed[4] = { false, false, false, false };
    double sweep[4] = { 0, 0, 0, 0 };
    enum Edge { UMin = 0, UMax = 1, VMin = 2, VMax = 3 };

    /// A face of a CAD part (docs/cad.md): the region of the face's
    /// parameters that counts (none: the whole rectangle), and where this
    /// surface's (u, v) lie in them: (face_u0 + face_su u, face_v0 + face_sv v)
    std::shared_ptr<const Trim> trim;
    double face_u0 = 0, face_su = 1, face_v0 = 0, face_sv = 1;
    uint32_t face = 0;       ///< the part's face this surface belongs to
    double trim_scale = 1;   ///< world units per part unit (the tolerance is in part units)

    /// Does the point (u, v) count, F_u, F_v (world space) being those there?
    bool in_trim(double u, double v, const Vec3 &fu, const Vec3 &fv) const {
        if (!trim) return true;
        Vec3 gu = fu * (1.0 / face_su), gv = fv * (1.0 / face_sv);
        return trim->accepts(face_u0 + face_su * u, face_v0 + face_sv * v, dot(gu, gu), dot(gu, gv),
                             dot(gv, gv), trim->tolerance * trim_scale);
    }
    bool in_trim(double u, double v) const {
        if (!trim) return true;
        SurfacePoint p = eval(u, v);
        return in_trim(u, v, p.fu, p.fv);
    }
    /// [u0, u1] x [v0, v1] of this surface against the face's region.
    Trim::Class trim_class(double u0, double u1, double v0, double v1) const {
        if (!trim) return Trim::Inside;
        double a = face_u0 + face_su * u0, b = face_u0 + face_su * u1,
               c = face_v0 + face_sv * v0, d = face_v0 + face_sv * v1;
        return trim->classify(std::min(a, b), std::max(a, b), std::min(c, d), std::max(c, d));
    }

    using ScalarJet = Jet<double, 1, ScalarMath>;
    using ScalarJet2 = Jet<double, 2, ScalarMath>;

    /// Map a parameter into its range when it wraps around.
    static double wrap(double x, double lo, double hi) {
        double period = hi - lo;
        x = lo + std::fmod(x - lo, period);
        if (x < lo) x += period;
        if (x >= hi) x -= period;
        return x;
    }

    double wrap_u_value(double u) const { return wrap(u, wrap_u, u_min, u_max); }
    double wrap_v_value(double v) const { return wrap(v, wrap_v, v_min, v_max); }

    /// The same for a parameter that may not wrap (then x as it is).
    static double wrap(double x, bool wraps, double lo, double hi) {
        return wraps && (x < lo || x >= hi) ? wrap(x, lo, hi) : x;
    }

    /// Object-space F, F_u, F_v (registers supplied by the caller).
    template <typename T, typename M>
    void eval_object(const T &u, const T &v, Jet<T, 1, M> *regs, Jet<T, 1, M> out[3]) const {
        if (is_patch)
            evaluate_patch<1, T>(patch.deg_u, patch.deg_v, patch.rational,
                                 ControlPoints{ patch.control.data(), patch.dim() }, u, v, out);
        else
            evaluate<1, M>(program, wrap(u, wrap_u, u_min, u_max), wrap(v, wrap_v, v_min, v_max),
                           regs, out);
    }

    /// World-space F, F_u, F_v at (u, v).
    SurfacePoint eval(double u, double v) const {
        if (program.native) return eval_native(u, v);
        if (bicubic()) return eval_bicubic(u, v);
        using J = ScalarJet;
        J out[3];
        if (program.size() <= StackRegisters) {
            J regs[StackRegisters];  // the common case: no thread-local lookup
            eval_object(u, v, regs, out);
        } else {
            thread_local std::vector<J> regs;
            if (regs.size() < program.size())
                regs.resize(program.size());
            eval_object(u, v, regs.data(), out);
        }
        return to_world_point(out);
    }
    static constexpr size_t StackRegisters = 48;

    /// A polynomial bicubic patch, evaluated in vector lanes (bezier.h)?
    bool bicubic() const {
#if defined(__AVX2__) && defined(__FMA__)
        return is_patch && patch.deg_u == 3 && patch.deg_v == 3 && !patch.rational;
#else
        return false;
#endif
    }
    SurfacePoint eval_bicubic(double u, double v) const {
        double out[3][3];
        evaluate_bicubic_world(patch.control.data(), to_world, u, v, out);
        SurfacePoint s;
        s.p = Vec3(out[0][0], out[0][1], out[0][2]);
        s.fu = Vec3(out[1][0], out[1][1], out[1][2]);
        s.fv = Vec3(out[2][0], out[2][1], out[2][2]);
        return s;
    }

    /// The same through the compiled formula (compiled_formula.h).
    SurfacePoint eval_native(double u, double v) const {
        double out[9];
        program.native(wrap(u, wrap_u, u_min, u_max), wrap(v, wrap_v, v_min, v_max), program.params.data(),
                       &to_world[0][0], out);
        SurfacePoint s;
        for (int a = 0; a < 3; ++a) {
            s.p[a] = out[a];
            s.fu[a] = out[3 + a];
            s.fv[a] = out[6 + a];
        }
        return s;
    }

    /// Enclosures of F, F_u, F_v over [u0, u1] x [v0, v1] (unwrapped: a
    /// rectangle across the seam of a wrapping parameter is evaluated in its
    /// two parts, each mapped into the range).
    RectBounds bound(double u0, double u1, double v0, double v1) const {
        Interval us[2], vs[2];
        int nu = wrapped_parts(u0, u1, wrap_u, u_min, u_max, us),
            nv = wrapped_parts(v0, v1, wrap_v, v_min, v_max, vs);
        RectBounds r;
        bool first = true;
        for (int i = 0; i < nu; ++i)
            for (int j = 0; j < nv; ++j) {
                RectBounds b = bound_in_range(us[i], vs[j]);
                for (int a = 0; a < 3; ++a) {
                    r.p[a] = first ? b.p[a] : hull(r.p[a], b.p[a]);
                    r.fu[a] = first ? b.fu[a] : hull(r.fu[a], b.fu[a]);
                    r.fv[a] = first ? b.fv[a] : hull(r.fv[a], b.fv[a]);
                }
                first = false;
            }
        return r;
    }

    /// [lo, hi] as one or two intervals inside [mn, mx] (when it wraps).
    static int wrapped_parts(double lo, double hi, bool wraps, double mn, double mx, Interval out[2]) {
        if (!wraps) {
            out[0] = { std::max(lo, mn), std::min(hi, mx) };
            return 1;
        }
        double period = mx - mn;
        if (hi - lo >= period) { out[0] = { mn, mx }; return 1; }
        double k = std::floor((lo - mn) / period);
        lo -= k * period;
        hi -= k * period;
        if (hi <= mx) { out[0] = { lo, hi }; return 1; }
        out[0] = { lo, mx };
        out[1] = { mn, std::min(mx, hi - period) };
        return 2;
    }

    RectBounds bound_in_range(const Interval &u, const Interval &v) const {
        using J = Jet<Interval, 1, IntervalMath>;
        J out[3];
        if (is_patch) return bound_patch(u, v);
        if (program.size() <= StackRegisters) {
            J regs[StackRegisters];
            evaluate<1, IntervalMath>(program, u, v, regs, out);
        } else {
            thread_local std::vector<J> regs;
            if (regs.size() < program.size()) regs.resize(program.size());
            evaluate<1, IntervalMath>(program, u, v, regs.data(), out);
        }
        RectBounds r;
        for (int i = 0; i < 3; ++i) {
            const double *m = to_world[i];
            r.p[i] = out[0].v * m[0] + out[1].v * m[1] + out[2].v * m[2] + Interval(m[3]);
            r.fu[i] = out[0].du * m[0] + out[1].du * m[1] + out[2].du * m[2];
            r.fv[i] = out[0].dv * m[0] + out[1].dv * m[1] + out[2].dv * m[2];
        }
        return r;
    }

    /// Enclosures of F_uu, F_uv, F_vv, coordinate by coordinate, over
    /// [u0, u1] x [v0, v1]; the whole line where F is not twice
    /// differentiable (abs, min, max) or they cannot be bounded.
    RectBounds2 second_bounds(double u0, double u1, double v0, double v1) const {
        RectBounds2 r;
        for (int a = 0; a < 3; ++a) r.uu[a] = r.uv[a] = r.vv[a] = Interval::entire();
        if (!is_patch && !program.smooth()) return r;
        Interval us[2], vs[2];
        int nu = wrapped_parts(u0, u1, wrap_u, u_min, u_max, us),
            nv = wrapped_parts(v0, v1, wrap_v, v_min, v_max, vs);
        auto hull = [](Interval &h, const Interval &x, bool first) {
            if (!x.finite()) h = Interval::entire();
            else if (first) h = x;
            else if (h.finite()) h = { std::min(h.lo, x.lo), std::max(h.hi, x.hi) };
        };
        for (int i = 0; i < nu; ++i)
            for (int j = 0; j < nv; ++j) {
                RectBounds2 b = is_patch ? bound2_patch(us[i], vs[j]) : bound2_program(us[i], vs[j]);
                for (int a = 0; a < 3; ++a) {
                    hull(r.uu[a], b.uu[a], i + j == 0);
                    hull(r.uv[a], b.uv[a], i + j == 0);
                    hull(r.vv[a], b.vv[a], i + j == 0);
                }
            }
        return r;
    }

    RectBounds2 to_world2(const Interval uu[3], const Interval uv[3], const Interval vv[3]) const {
        RectBounds2 r;
        for (int i = 0; i < 3; ++i) {
            const double *m = to_world[i];
            r.uu[i] = uu[0] * m[0] + uu[1] * m[1] + uu[2] * m[2];
            r.uv[i] = uv[0] * m[0] + uv[1] * m[1] + uv[2] * m[2];
            r.vv[i] = vv[0] * m[0] + vv[1] * m[1] + vv[2] * m[2];
        }
        return r;
    }

    RectBounds2 bound2_program(const Interval &u, const Interval &v) const {
        using J = Jet<Interval, 2, IntervalMath>;
        J out[3];
        thread_local std::vector<J> regs;
        if (regs.size() < program.size()) regs.resize(program.size());
        evaluate<2, IntervalMath>(program, u, v, regs.data(), out);
        Interval uu[3] = { out[0].uu, out[1].uu, out[2].uu }, uv[3] = { out[0].uv, out[1].uv, out[2].uv },
                 vv[3] = { out[0].vv, out[1].vv, out[2].vv };
        return to_world2(uu, uv, vv);
    }

    /// A patch's second derivatives over a part: hulls of the second
    /// differences of the part's control net.
    RectBounds2 bound2_patch(const Interval &u, const Interval &v) const {
        if (patch.rational) return bound2_rational(u, v);
        const int m = patch.deg_u, n = patch.deg_v, row = 3 * (n + 1);
        std::vector<double> q = bezier_subpatch(patch, u.lo, u.hi, v.lo, v.hi);
        const double wu = std::max(u.hi - u.lo, 1e-300), wv = std::max(v.hi - v.lo, 1e-300);
        const double suu = m * (m - 1) / (wu * wu), suv = m * n / (wu * wv), svv = n * (n - 1) / (wv * wv);
        Interval uu[3], uv[3], vv[3];
        double mag = 0;
        for (double x : q) mag = std::max(mag, std::abs(x));
        for (int a = 0; a < 3; ++a) {
            double lo[3] = { 0, 0, 0 }, hi[3] = { 0, 0, 0 };
            bool first[3] = { true, true, true };
            auto add = [&](int k, double x) {
                lo[k] = first[k] ? x : std::min(lo[k], x);
                hi[k] = first[k] ? x : std::max(hi[k], x);
                first[k] = false;
            };
            auto Q = [&](int i, int j) { return q[i * row + 3 * j + a]; };
            for (int i = 0; i <= m; ++i)
                for (int j = 0; j <= n; ++j) {
                    if (i + 2 <= m) add(0, (Q(i + 2, j) - 2 * Q(i + 1, j) + Q(i, j)) * suu);
                    if (i + 1 <= m && j + 1 <= n)
                        add(1, (Q(i + 1, j + 1) - Q(i + 1, j) - Q(i, j + 1) + Q(i, j)) * suv);
                    if (j + 2 <= n) add(2, (Q(i, j + 2) - 2 * Q(i, j + 1) + Q(i, j)) * svv);
                }
            // the subdivision's roundings, far below this
            double e[3] = { 1e-12 * mag * suu, 1e-12 * mag * suv, 1e-12 * mag * svv };
            uu[a] = { lo[0] - e[0], hi[0] + e[0] };
            uv[a] = { lo[1] - e[1], hi[1] + e[1] };
            vv[a] = { lo[2] - e[2], hi[2] + e[2] };
        }
        return to_world2(uu, uv, vv);
    }

    /// A patch over [u] x [v]: the hulls of the part's control net and of its
    /// differences (tighter than intervals through the Bernstein basis).
    RectBounds bound_patch(const Interval &u, const Interval &v) const {
        if (patch.rational) return bound_rational(u, v);
        const int m = patch.deg_u, n = patch.deg_v, row = 3 * (n + 1);
        std::vector<double> q = bezier_subpatch(patch, u.lo, u.hi, v.lo, v.hi);
        Interval p[3], fu[3], fv[3];
        const double su = m / std::max(u.hi - u.lo, 1e-300), sv = n / std::max(v.hi - v.lo, 1e-300);
        for (int a = 0; a < 3; ++a) {
            p[a] = Interval(q[a]);
            fu[a] = Interval(m > 0 ? (q[row + a] - q[a]) * su : 0.0);
            fv[a] = Interval(n > 0 ? (q[3 + a] - q[a]) * sv : 0.0);
        }
        for (int i = 0; i <= m; ++i)
            for (int j = 0; j <= n; ++j)
                for (int a = 0; a < 3; ++a) {
                    double x = q[i * row + 3 * j + a];
                    p[a] = hull(p[a], Interval(x));
                    if (i < m) fu[a] = hull(fu[a], Interval((q[(i + 1) * row + 3 * j + a] - x) * su));
                    if (j < n) fv[a] = hull(fv[a], Interval((q[i * row + 3 * (j + 1) + a] - x) * sv));
                }
        // The subdivision's roundings: far below this
        double mag = 0;
        for (int a = 0; a < 3; ++a) mag = std::max({ mag, p[a].mag() });
        double e = 1e-13 * mag + 1e-300, eu = e * su * 2, ev = e * sv * 2;
        RectBounds r;
        for (int i = 0; i < 3; ++i) {
            const double *M = to_world[i];
            r.p[i] = Interval(M[3]);
            r.fu[i] = r.fv[i] = Interval(0.0);
            for (int a = 0; a < 3; ++a) {
                r.p[i] += Interval(p[a].lo - e, p[a].hi + e) * M[a];
                r.fu[i] += (m > 0 ? Interval(fu[a].lo - eu, fu[a].hi + eu) : Interval(0.0)) * M[a];
                r.fv[i] += (n > 0 ? Interval(fv[a].lo - ev, fv[a].hi + ev) : Interval(0.0)) * M[a];
            }
        }
        return r;
    }

    /// A rational patch over a part, from the part's homogeneous net (N, W):
    /// F lies in the hull of the projected points N / W (the weights are
    /// positive), N's and W's derivatives in the hulls of the net's
    /// differences (and second differences), and the quotient rule bounds
    /// F_u = (N_u - F W_u) / W, F_uu = (N_uu - 2 F_u W_u - F W_uu) / W, ...
    /// in interval arithmetic.
    struct RationalNet {
        Interval F[3], N1[2][4], N2[3][4], W;  ///< N1: d/du, d/dv; N2: uu, uv, vv
        bool ok = true;
    };
    RationalNet rational_net(const Interval &u, const Interval &v, bool second) const {
        const int m = patch.deg_u, n = patch.deg_v, D = 4, row = D * (n + 1);
        std::vector<double> q = bezier_subpatch(patch, u.lo, u.hi, v.lo, v.hi);
        const double wu = std::max(u.hi - u.lo, 1e-300), wv = std::max(v.hi - v.lo, 1e-300);
        const double su = m / wu, sv = n / wv, suu = m * (m - 1) / (wu * wu),
                     suv = m * n / (wu * wv), svv = n * (n - 1) / (wv * wv);
        RationalNet r;
        auto add = [](Interval &h, double x, bool &f) { h = f ? Interval(x) : hull(h, Interval(x)); f = false; };
        auto Q = [&](int i, int j, int a) { return q[i * row + D * j + a]; };
        double mag = 0, wmag = 0;
        bool first_w = true, first_f[3] = { true, true, true };
        for (int i = 0; i <= m; ++i)
            for (int j = 0; j <= n; ++j) {
                double w = Q(i, j, 3);
                if (!(w > 0)) r.ok = false;
                add(r.W, w, first_w);
                wmag = std::max(wmag, std::abs(w));
                for (int a = 0; a < 3; ++a) {
                    add(r.F[a], Q(i, j, a) / w, first_f[a]);
                    mag = std::max(mag, std::abs(Q(i, j, a)));
                }
            }
        for (int a = 0; a < 4; ++a) {
            bool f[5] = { true, true, true, true, true };
            for (int i = 0; i <= m; ++i)
                for (int j = 0; j <= n; ++j) {
                    if (i < m) add(r.N1[0][a], (Q(i + 1, j, a) - Q(i, j, a)) * su, f[0]);
                    if (j < n) add(r.N1[1][a], (Q(i, j + 1, a) - Q(i, j, a)) * sv, f[1]);
                    if (!second) continue;
                    if (i + 2 <= m) add(r.N2[0][a], (Q(i + 2, j, a) - 2 * Q(i + 1, j, a) + Q(i, j, a)) * suu, f[2]);
                    if (i < m && j < n)
                        add(r.N2[1][a], (Q(i + 1, j + 1, a) - Q(i + 1, j, a) - Q(i, j + 1, a) + Q(i, j, a)) * suv, f[3]);
                    if (j + 2 <= n) add(r.N2[2][a], (Q(i, j + 2, a) - 2 * Q(i, j + 1, a) + Q(i, j, a)) * svv, f[4]);
                }
            if (f[0]) r.N1[0][a] = Interval(0.0);
            if (f[1]) r.N1[1][a] = Interval(0.0);
            for (int k = 0; k < 3; ++k)
                if (second && f[2 + k]) r.N2[k][a] = Interval(0.0);
        }
        // The subdivision's and the projection's roundings: far below this
        const double e = 1e-12 * (mag + wmag) + 1e-300;
        auto grow = [](Interval &x, double g) { x = Interval(x.lo - g, x.hi + g); };
        double fmag = 0;
        for (int a = 0; a < 3; ++a) fmag = std::max(fmag, r.F[a].mag());
        for (int a = 0; a < 3; ++a) grow(r.F[a], 1e-12 * fmag + 1e-300);
        grow(r.W, e);
        for (int a = 0; a < 4; ++a) {
            grow(r.N1[0][a], 2 * e * su); grow(r.N1[1][a], 2 * e * sv);
            if (second) { grow(r.N2[0][a], 4 * e * suu); grow(r.N2[1][a], 4 * e * suv); grow(r.N2[2][a], 4 * e * svv); }
        }
        return r;
    }

    RectBounds bound_rational(const Interval &u, const Interval &v) const {
        RationalNet r = rational_net(u, v, false);
        Interval p[3], fu[3], fv[3];
        for (int a = 0; a < 3; ++a) {
            p[a] = r.F[a];
            fu[a] = (r.N1[0][a] - r.F[a] * r.N1[0][3]) / r.W;
            fv[a] = (r.N1[1][a] - r.F[a] * r.N1[1][3]) / r.W;
            if (!r.ok) p[a] = fu[a] = fv[a] = Interval::entire();
        }
        RectBounds b;
        for (int i = 0; i < 3; ++i) {
            const double *M = to_world[i];
            b.p[i] = Interval(M[3]);
            b.fu[i] = b.fv[i] = Interval(0.0);
            for (int a = 0; a < 3; ++a) {
                b.p[i] += p[a] * M[a];
                b.fu[i] += fu[a] * M[a];
                b.fv[i] += fv[a] * M[a];
            }
        }
        return b;
    }

    RectBounds2 bound2_rational(const Interval &u, const Interval &v) const {
        RationalNet r = rational_net(u, v, true);
        Interval uu[3], uv[3], vv[3];
        for (int a = 0; a < 3; ++a) {
            Interval fu = (r.N1[0][a] - r.F[a] * r.N1[0][3]) / r.W,
                     fv = (r.N1[1][a] - r.F[a] * r.N1[1][3]) / r.W;
            uu[a] = (r.N2[0][a] - 2.0 * fu * r.N1[0][3] - r.F[a] * r.N2[0][3]) / r.W;
            uv[a] = (r.N2[1][a] - fu * r.N1[1][3] - fv * r.N1[0][3] - r.F[a] * r.N2[1][3]) / r.W;
            vv[a] = (r.N2[2][a] - 2.0 * fv * r.N1[1][3] - r.F[a] * r.N2[2][3]) / r.W;
            if (!r.ok) uu[a] = uv[a] = vv[a] = Interval::entire();
        }
        return to_world2(uu, uv, vv);
    }

    /// Rows of constant u: begin_row(u) once, then eval_in_row(v) for each v
    /// (the parts of F that do not depend on v are computed once).
    /// (A program without mark_dependencies() is evaluated whole each time.)
    void begin_row(double u, ScalarJet *regs) const {
        if (is_patch || program.uses_v.size() != program.size()) return;
        ScalarJet out[3];
        evaluate<1, ScalarMath>(program, wrap_u_value(u), 0.0, regs, out, Pass::WithoutV);
    }
    SurfacePoint eval_in_row(double u, double v, ScalarJet *regs) const {
        if (is_patch || program.uses_v.size() != program.size()) return eval(u, v, regs);
        ScalarJet out[3];
        evaluate<1, ScalarMath>(program, wrap_u_value(u), wrap_v_value(v), regs, out,
                                Pass::WithV);
        return to_world_point(out);
    }

    /// The same, with registers supplied by the caller (the samples' path:
    /// a patch by the loop, so that the tree does not change with the
    /// last bits of its evaluation).
    SurfacePoint eval(double u, double v, ScalarJet *regs) const {
        if (program.native) return eval_native(u, v);
        ScalarJet out[3];
        eval_object(u, v, regs, out);
        return to_world_point(out);
    }

    template <typename T, int Order, typename M>
    SurfacePointT<T> to_world_point(const Jet<T, Order, M> out[3]) const {
        SurfacePointT<T> s;
        for (int i = 0; i < 3; ++i) {
            const double *m = to_world[i];
            s.p[i] = m[0] * out[0].v + m[1] * out[1].v + m[2] * out[2].v + m[3];
            s.fu[i] = m[0] * out[0].du + m[1] * out[1].du + m[2] * out[2].du;
            s.fv[i] = m[0] * out[0].dv + m[1] * out[1].dv + m[2] * out[2].dv;
        }
        return s;
    }

    /// Decide whether the ends of each parameter range map to the same points
    /// (then that parameter wraps around: no seam in the tree or the mesh),
    /// and which edges collapse to one point (and the angle swept there).
    void detect_edges() {
        wrap_u = wrap_v = false;  // evaluate the true ends
        const int n = 33;
        double gap_u = 0, gap_v = 0, spread[4] = { 0, 0, 0, 0 };
        Vec3 lo(1e300, 1e300, 1e300), hi(-1e300, -1e300, -1e300);
        SurfacePoint first[4], last[4];
        for (int i = 0; i < n; ++i) {
            double t = (double) i / (n - 1);
            double u = u_min + t * (u_max - u_min), v = v_min + t * (v_max - v_min);
            SurfacePoint e[4] = { eval(u_min, v), eval(u_max, v), eval(u, v_min), eval(u, v_max) };
            gap_u = std::max(gap_u, norm(e[0].p - e[1].p));
            gap_v = std::max(gap_v, norm(e[2].p - e[3].p));
            for (int k = 0; k < 4; ++k) {
                if (i == 0) first[k] = e[k];
                else {
                    spread[k] = std::max(spread[k], norm(e[k].p - first[k].p));
                    // The angle between successive directions in which the
                    // surface leaves the edge (F_u at a u edge, F_v at a v edge)
                    const Vec3 &a = k < 2 ? last[k].fu : last[k].fv,
                               &b = k < 2 ? e[k].fu : e[k].fv;
                    double c = dot(a, b) / (norm(a) * norm(b));
                    sweep[k] += std::acos(std::max(-1.0, std::min(1.0, c)));
                }
                last[k] = e[k];
                for (int c = 0; c < 3; ++c) {
                    lo[c] = std::min(lo[c], e[k].p[c]);
                    hi[c] = std::max(hi[c], e[k].p[c]);
                }
            }
        }
        double diag = norm(hi - lo);
        wrap_u = gap_u <= 1e-9 * diag;
        wrap_v = gap_v <= 1e-9 * diag;
        seam_smooth_u = seam_smooth_v = true;
        for (int i = 0; i < n; ++i) {
            double t = (double) i / (n - 1);
            double u = u_min + t * (u_max - u_min), v = v_min + t * (v_max - v_min);
            SurfacePoint a = eval(u_min, v), b = eval(u_max, v), c = eval(u, v_min), d = eval(u, v_max);
            auto same = [](const Vec3 &x, const Vec3 &y) {
                return norm(x - y) <= 1e-6 * (norm(x) + norm(y)) + 1e-300;
            };
            seam_smooth_u &= same(a.fu, b.fu) && same(a.fv, b.fv);
            seam_smooth_v &= same(c.fu, d.fu) && same(c.fv, d.fv);
        }
        for (int k = 0; k < 4; ++k) {
            collapsed[k] = spread[k] <= 1e-9 * diag && std::isfinite(sweep[k]) && sweep[k] > 0;
            if (!collapsed[k]) sweep[k] = 0;
        }
    }

    /// Bounds of F on a G x G grid over the ranges; false if F is not finite
    /// somewhere on it.
    bool grid_bounds(int G, Vec3 &lo, Vec3 &hi) const {
        lo = Vec3(1e300, 1e300, 1e300);
        hi = Vec3(-1e300, -1e300, -1e300);
        for (int i = 0; i < G; ++i)
            for (int j = 0; j < G; ++j) {
                Vec3 p = eval(u_min + (u_max - u_min) * i / (G - 1),
                              v_min + (v_max - v_min) * j / (G - 1)).p;
                if (!std::isfinite(p.x + p.y + p.z)) return false;
                for (int a = 0; a < 3; ++a) {
                    lo[a] = std::min(lo[a], p[a]);
                    hi[a] = std::max(hi[a], p[a]);
                }
            }
        return true;
    }

    /// Unit normal F_u x F_v; where it vanishes (a pole, an apex) the normal a
    /// hair inside the parameter domain, as vectorsurface's interaction does.
    Vec3 normal(double u, double v) const {
        SurfacePoint s = eval(u, v);
        Vec3 n = cross(s.fu, s.fv);
        double len = norm(n);
        if (is_singular(s.fu, s.fv)) {
            double cu = 0.5 * (u_min + u_max), cv = 0.5 * (v_min + v_max);
            double eu = SingularNudge * (u_max - u_min), ev = SingularNudge * (v_max - v_min);
            SurfacePoint t = eval(u + (u < cu ? eu : -eu), v + (v < cv ? ev : -ev));
            n = cross(t.fu, t.fv);
            len = norm(n);
        }
        return len > 0 ? n * (1.0 / len) : Vec3(0, 0, 1);
    }

    /// World-space F with first and second derivatives (for tessellation bounds).
    SurfacePoint2 eval2(double u, double v) const {
        thread_local std::vector<ScalarJet2> regs;
        if (regs.size() < program.size())
            regs.resize(program.size());
        ScalarJet2 out[3];
        if (is_patch)
            evaluate_patch<2, double>(patch.deg_u, patch.deg_v, patch.rational,
                                      ControlPoints{ patch.control.data(), patch.dim() }, u, v, out);
        else
            evaluate<2, ScalarMath>(program, wrap_u_value(u), wrap_v_value(v), regs.data(), out);
        SurfacePoint2 s;
        for (int i = 0; i < 3; ++i) {
            const double *m = to_world[i];
            auto lin = [&](double ScalarJet2::*f) {
                return m[0] * (out[0].*f) + m[1] * (out[1].*f) + m[2] * (out[2].*f);
            };
            s.p[i] = lin(&ScalarJet2::v) + m[3];
            s.fu[i] = lin(&ScalarJet2::du);
            s.fv[i] = lin(&ScalarJet2::dv);
            s.fuu[i] = lin(&ScalarJet2::uu);
            s.fuv[i] = lin(&ScalarJet2::uv);
            s.fvv[i] = lin(&ScalarJet2::vv);
        }
        return s;
    }
};

/// Bounds of a figure on a grid per surface (65 x 65 for a single surface, 17 x 17
/// per surface of a figure); false if F is not finite somewhere on them.
inline bool figure_bounds(const std::vector<Surface> &surfaces, Vec3 &lo, Vec3 &hi) {
    lo = Vec3(1e300, 1e300, 1e300);
    hi = Vec3(-1e300, -1e300, -1e300);
    for (const Surface &s : surfaces) {
        Vec3 a, b;
        if (!s.grid_bounds(surfaces.size() > 1 ? 17 : 65, a, b)) return false;
        for (int k = 0; k < 3; ++k) {
            lo[k] = std::min(lo[k], a[k]);
            hi[k] = std::max(hi[k], b[k]);
        }
    }
    return true;
}

} // namespace vecsurf
