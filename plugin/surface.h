/*
    surface.h -- a vector-defined surface F(u, v) placed in the world.

    Holds the compiled expression program, the parameter ranges, the object
    to world transform and the periodicity of each parameter, and evaluates
    F, F_u, F_v in world space in double precision for the classification
    tree and the per-domain iteration.
*/

#pragma once

#include "expression.h"

#include <limits>
#include <vector>

namespace vecsurf {

struct Vec3 {
    double x = 0, y = 0, z = 0;
    Vec3() = default;
    Vec3(double x, double y, double z) : x(x), y(y), z(z) { }
    double operator[](int i) const { return (&x)[i]; }
    double &operator[](int i) { return (&x)[i]; }
    Vec3 operator+(const Vec3 &b) const { return { x + b.x, y + b.y, z + b.z }; }
    Vec3 operator-(const Vec3 &b) const { return { x - b.x, y - b.y, z - b.z }; }
    Vec3 operator*(double s) const { return { x * s, y * s, z * s }; }
};
inline double dot(const Vec3 &a, const Vec3 &b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/// Single-precision storage for what the tree keeps per piece (bounds are
/// rounded outwards when stored, so they stay conservative).
struct Vec3f {
    float x = 0, y = 0, z = 0;
    Vec3f() = default;
    explicit Vec3f(const Vec3 &v) : x((float) v.x), y((float) v.y), z((float) v.z) { }
    operator Vec3() const { return { x, y, z }; }
};
inline double dot(const Vec3 &a, const Vec3f &b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline float round_down(double x) {
    float f = (float) x;
    return (double) f > x ? std::nextafter(f, -std::numeric_limits<float>::infinity()) : f;
}
inline float round_up(double x) {
    float f = (float) x;
    return (double) f < x ? std::nextafter(f, std::numeric_limits<float>::infinity()) : f;
}
inline Vec3 cross(const Vec3 &a, const Vec3 &b) {
    return { a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x };
}
inline double norm(const Vec3 &a) { return std::sqrt(dot(a, a)); }

/// F and its first derivatives at one parameter point, in world space.
struct SurfacePoint {
    Vec3 p, fu, fv;
};

struct Surface {
    Program program;
    double u_min = 0, u_max = 1, v_min = 0, v_max = 1;
    double to_world[3][4] = { { 1, 0, 0, 0 }, { 0, 1, 0, 0 }, { 0, 0, 1, 0 } };
    bool wrap_u = false, wrap_v = false;  ///< F(u_min, v) == F(u_max, v), ...

    using ScalarJet = Jet<double, 1, ScalarMath>;

    /// Map a parameter into its range when it wraps around.
    static double wrap(double x, double lo, double hi) {
        double period = hi - lo;
        x = lo + std::fmod(x - lo, period);
        if (x < lo) x += period;
        if (x >= hi) x -= period;
        return x;
    }

    double wrap_u_value(double u) const {
        return wrap_u && (u < u_min || u >= u_max) ? wrap(u, u_min, u_max) : u;
    }
    double wrap_v_value(double v) const {
        return wrap_v && (v < v_min || v >= v_max) ? wrap(v, v_min, v_max) : v;
    }

    /// Object-space F, F_u, F_v (registers supplied by the caller).
    void eval_object(double u, double v, ScalarJet *regs, ScalarJet out[3]) const {
        evaluate<1, ScalarMath>(program, wrap_u_value(u), wrap_v_value(v), regs, out);
    }

    /// World-space F, F_u, F_v at (u, v).
    SurfacePoint eval(double u, double v) const {
        thread_local std::vector<ScalarJet> regs;
        if (regs.size() < program.size())
            regs.resize(program.size());
        return eval(u, v, regs.data());
    }

    /// The same, with registers supplied by the caller.
    SurfacePoint eval(double u, double v, ScalarJet *regs) const {
        ScalarJet out[3];
        eval_object(u, v, regs, out);
        SurfacePoint s;
        for (int i = 0; i < 3; ++i) {
            const double *m = to_world[i];
            s.p[i] = m[0] * out[0].v + m[1] * out[1].v + m[2] * out[2].v + m[3];
            s.fu[i] = m[0] * out[0].du + m[1] * out[1].du + m[2] * out[2].du;
            s.fv[i] = m[0] * out[0].dv + m[1] * out[1].dv + m[2] * out[2].dv;
        }
        return s;
    }
};

} // namespace vecsurf
