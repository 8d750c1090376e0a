/*
    interval.h -- interval arithmetic for the certificates of the per-domain
    iteration (root_certificate.h): an enclosure [lo, hi] of every value a
    quantity takes over a parameter box.

    Run through the expression evaluator as its number type (IntervalMath),
    the same program that gives F, F_u, F_v at a point gives enclosures of
    them over a rectangle of (u, v): forward-mode derivatives of intervals
    enclose the derivatives (Moore; Toth 1985 uses the same for ray
    tracing parametric surfaces).

    Rounding: every result is computed to nearest and then widened outwards
    by more than its rounding error (2^-52 relative for + - * /, a few ulps
    for the elementary functions, which glibc gives within one), so that the
    enclosure holds in floating point too.
*/

#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

namespace vecsurf {

struct Interval {
    double lo = 0.0, hi = 0.0;

    Interval() = default;
    Interval(double x) : lo(x), hi(x) { }  // NOLINT: a number is a point interval
    Interval(double a, double b) : lo(a), hi(b) { }

    static Interval entire() {
        return { -std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity() };
    }
    double mid() const { return 0.5 * (lo + hi); }
    double width() const { return hi - lo; }
    /// Largest |x| in the interval.
    double mag() const { return std::max(std::abs(lo), std::abs(hi)); }
    bool contains(double x) const { return lo <= x && x <= hi; }
    bool finite() const { return std::isfinite(lo) && std::isfinite(hi); }
};

namespace interval_detail {
constexpr double Rel = 2.3e-16;   ///< > 2^-52: one rounding of a basic operation
constexpr double RelFn = 1e-15;   ///< elementary functions: a few ulps
constexpr double Tiny = 1e-300;   ///< covers underflow to zero and subnormal results

inline double down(double x, double rel = Rel) { return x - (std::abs(x) * rel + Tiny); }
inline double up(double x, double rel = Rel) { return x + (std::abs(x) * rel + Tiny); }
/// [a, b] widened; NaN (0 * inf, inf - inf) makes the whole line.
inline Interval out(double a, double b, double rel = Rel) {
    if (!(a <= b)) return Interval::entire();
    return { down(a, rel), up(b, rel) };
}
} // namespace interval_detail

inline Interval operator+(const Interval &a, const Interval &b) {
    return interval_detail::out(a.lo + b.lo, a.hi + b.hi);
}
inline Interval operator-(const Interval &a, const Interval &b) {
    return interval_detail::out(a.lo - b.hi, a.hi - b.lo);
}
inline Interval operator-(const Interval &a) { return { -a.hi, -a.lo }; }
inline Interval operator*(const Interval &a, const Interval &b) {
    double p0 = a.lo * b.lo, p1 = a.lo * b.hi, p2 = a.hi * b.lo, p3 = a.hi * b.hi;
    double lo = std::min(std::min(p0, p1), std::min(p2, p3)),
           hi = std::max(std::max(p0, p1), std::max(p2, p3));
    if (p0 != p0 || p1 != p1 || p2 != p2 || p3 != p3) {
        // 0 * inf: the product of a finite bound with zero is zero
        if (!a.finite() || !b.finite()) return Interval::entire();
    }
    return interval_detail::out(lo, hi);
}
inline Interval operator*(const Interval &a, double s) {
    return s >= 0 ? interval_detail::out(a.lo * s, a.hi * s)
                  : interval_detail::out(a.hi * s, a.lo * s);
}
inline Interval operator*(double s, const Interval &a) { return a * s; }
inline Interval reciprocal(const Interval &b) {
    if (b.lo <= 0.0 && b.hi >= 0.0) return Interval::entire();
    return interval_detail::out(1.0 / b.hi, 1.0 / b.lo);
}
inline Interval operator/(const Interval &a, const Interval &b) { return a * reciprocal(b); }
inline Interval &operator+=(Interval &a, const Interval &b) { return a = a + b; }

inline Interval hull(const Interval &a, const Interval &b) {
    return { std::min(a.lo, b.lo), std::max(a.hi, b.hi) };
}
/// The part common to both (empty when lo > hi).
inline Interval meet(const Interval &a, const Interval &b) {
    return { std::max(a.lo, b.lo), std::min(a.hi, b.hi) };
}

/// x^k: even powers are >= 0 (repeated multiplication would not know it).
inline Interval pow_int(const Interval &x, int k) {
    if (k == 0) return Interval(1.0);
    if (k < 0) return reciprocal(pow_int(x, -k));
    double a = std::pow(x.lo, k), b = std::pow(x.hi, k);
    if (k % 2 == 1) return interval_detail::out(a, b, interval_detail::RelFn);
    if (x.lo >= 0) return interval_detail::out(a, b, interval_detail::RelFn);
    if (x.hi <= 0) return interval_detail::out(b, a, interval_detail::RelFn);
    return { 0.0, interval_detail::up(std::max(a, b), interval_detail::RelFn) };
}

/// The math the expression evaluator calls, on intervals.
struct IntervalMath {
    using T = Interval;
    static constexpr double Pi = 3.141592653589793, TwoPi = 6.283185307179586;

    /// Does [a, b] hold a point c + 2 pi k?
    static bool holds(double a, double b, double c) {
        double k = std::ceil((a - c) / TwoPi);
        return c + k * TwoPi <= b;
    }
    static T fn(double a, double b) { return interval_detail::out(a, b, interval_detail::RelFn); }

    static T sin(const T &x) {
        if (!x.finite() || x.width() >= TwoPi) return { -1.0, 1.0 };
        double a = std::sin(x.lo), b = std::sin(x.hi);
        double lo = std::min(a, b), hi = std::max(a, b);
        if (holds(x.lo, x.hi, 0.5 * Pi)) hi = 1.0;
        if (holds(x.lo, x.hi, -0.5 * Pi)) lo = -1.0;
        T r = fn(lo, hi);
        return { std::max(r.lo, -1.0), std::min(r.hi, 1.0) };
    }
    static T cos(const T &x) {
        if (!x.finite() || x.width() >= TwoPi) return { -1.0, 1.0 };
        double a = std::cos(x.lo), b = std::cos(x.hi);
        double lo = std::min(a, b), hi = std::max(a, b);
        if (holds(x.lo, x.hi, 0.0)) hi = 1.0;
        if (holds(x.lo, x.hi, Pi)) lo = -1.0;
        T r = fn(lo, hi);
        return { std::max(r.lo, -1.0), std::min(r.hi, 1.0) };
    }
    static void sincos(const T &x, T &s, T &c) { s = sin(x); c = cos(x); }
    static T tan(const T &x) {
        // increasing between the poles pi/2 + k pi
        if (!x.finite() || x.width() >= Pi) return T::entire();
        double k = std::ceil((x.lo - 0.5 * Pi) / Pi);
        if (0.5 * Pi + k * Pi <= x.hi) return T::entire();
        return fn(std::tan(x.lo), std::tan(x.hi));
    }
    /// [a, b] met with [-1, 1] (asin, acos are undefined outside).
    static T unit(const T &x) { return { std::max(x.lo, -1.0), std::min(x.hi, 1.0) }; }
    static T asin(const T &x) {
        T y = unit(x);
        if (!(y.lo <= y.hi)) return T::entire();
        return fn(std::asin(y.lo), std::asin(y.hi));
    }
    static T acos(const T &x) {
        T y = unit(x);
        if (!(y.lo <= y.hi)) return T::entire();
        return fn(std::acos(y.hi), std::acos(y.lo));
    }
    static T atan(const T &x) { return fn(std::atan(x.lo), std::atan(x.hi)); }
    static T atan2(const T &y, const T &x) {
        // Over a box off the origin and off the branch cut (x < 0, y = 0)
        // the angle is extreme at corners
        bool origin = x.contains(0.0) && y.contains(0.0);
        bool cut = x.lo < 0.0 && y.contains(0.0);
        if (origin || cut || !x.finite() || !y.finite()) return { -Pi - 1e-15, Pi + 1e-15 };
        double c[4] = { std::atan2(y.lo, x.lo), std::atan2(y.lo, x.hi), std::atan2(y.hi, x.lo),
                        std::atan2(y.hi, x.hi) };
        return fn(std::min({ c[0], c[1], c[2], c[3] }), std::max({ c[0], c[1], c[2], c[3] }));
    }
    static T sinh(const T &x) { return fn(std::sinh(x.lo), std::sinh(x.hi)); }
    static T cosh(const T &x) {
        double a = std::cosh(x.lo), b = std::cosh(x.hi);
        if (x.contains(0.0)) return { 1.0, interval_detail::up(std::max(a, b), interval_detail::RelFn) };
        return fn(std::min(a, b), std::max(a, b));
    }
    static T tanh(const T &x) { return fn(std::tanh(x.lo), std::tanh(x.hi)); }
    static T exp(const T &x) {
        T r = fn(std::exp(x.lo), std::exp(x.hi));
        r.lo = std::max(r.lo, 0.0);
        return r;
    }
    static T log(const T &x) {
        if (!(x.hi > 0.0)) return T::entire();
        double a = x.lo > 0.0 ? std::log(x.lo) : -std::numeric_limits<double>::infinity();
        return fn(a, std::log(x.hi));
    }
    static T sqrt(const T &x) {
        if (!(x.hi >= 0.0)) return T::entire();
        double a = x.lo > 0.0 ? std::sqrt(x.lo) : 0.0;
        T r = fn(a, std::sqrt(x.hi));
        r.lo = std::max(r.lo, 0.0);
        return r;
    }
    static T abs(const T &x) {
        if (x.lo >= 0) return x;
        if (x.hi <= 0) return -x;
        return { 0.0, std::max(-x.lo, x.hi) };
    }
    static T sign(const T &x) {
        if (x.lo >= 0) return T(1.0);
        if (x.hi < 0) return T(-1.0);
        return { -1.0, 1.0 };
    }
    /// a < b ? x : y, for every value of a and b in their intervals.
    static T select_lt(const T &a, const T &b, const T &x, const T &y) {
        if (a.hi < b.lo) return x;
        if (a.lo >= b.hi) return y;
        return hull(x, y);
    }
};

} // namespace vecsurf
