/*
    lanes.h -- what the geometry is written over: double (the tree and the
    iteration) and Dr.Jit's types (the JIT arrays of the interaction, whose
    lanes are the rays of a kernel): select on both, and DrMath, the math the
    expression evaluator runs on Dr.Jit's types.
*/

#pragma once

#include <drjit/math.h>

#include <cmath>

/// Small helpers of the hot paths, always inlined.
#define VECSURF_INLINE inline __attribute__((always_inline))

namespace vecsurf {

namespace dr = drjit;

template <typename T> using LaneMask = dr::mask_t<T>;

VECSURF_INLINE double select(bool m, double a, double b) { return m ? a : b; }
VECSURF_INLINE bool select(bool m, bool a, bool b) { return m ? a : b; }
template <typename M, typename T, std::enable_if_t<dr::is_array_v<M>, int> = 0>
VECSURF_INLINE T select(const M &m, const T &a, const T &b) { return dr::select(m, a, b); }

/// Math on Dr.Jit types.
template <typename Float_> struct DrMath {
    using T = Float_;
    static T sin(const T &x) { return dr::sin(x); }
    static T cos(const T &x) { return dr::cos(x); }
    static void sincos(const T &x, T &s, T &c) { std::tie(s, c) = dr::sincos(x); }
    static T tan(const T &x) { return dr::tan(x); }
    static T asin(const T &x) { return dr::asin(x); }
    static T acos(const T &x) { return dr::acos(x); }
    static T atan(const T &x) { return dr::atan(x); }
    static T atan2(const T &y, const T &x) { return dr::atan2(y, x); }
    static T sinh(const T &x) { return dr::sinh(x); }
    static T cosh(const T &x) { return dr::cosh(x); }
    static T tanh(const T &x) { return dr::tanh(x); }
    static T exp(const T &x) { return dr::exp(x); }
    static T log(const T &x) { return dr::log(x); }
    static T sqrt(const T &x) { return dr::sqrt(x); }
    static T abs(const T &x) { return dr::abs(x); }
    static T sign(const T &x) { return dr::select(x < 0.f, T(-1.f), T(1.f)); }
    static T select_lt(const T &a, const T &b, const T &x, const T &y) {
        return dr::select(a < b, x, y);
    }
};

} // namespace vecsurf
