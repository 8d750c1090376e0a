/*
    lanes.h -- the value types the per-domain iteration runs on: one ray in
    double, or the rays of an Embree packet side by side in a
    dr::Packet<double, W> (one instruction serves W lanes). The iteration is
    written once, with masks; on double a mask is a bool and every select a
    branch.
*/

#pragma once

#include <drjit/math.h>
#include <drjit/packet.h>

#include <cmath>

/// Small helpers on lanes: inlined, or a packet goes through memory at each call.
#define VECSURF_INLINE inline __attribute__((always_inline))

namespace vecsurf {

namespace dr = drjit;

template <typename T> using LaneMask = dr::mask_t<T>;

VECSURF_INLINE bool lanes_any(bool m) { return m; }
VECSURF_INLINE bool lanes_all(bool m) { return m; }
VECSURF_INLINE bool lanes_none(bool m) { return !m; }
template <typename M, std::enable_if_t<dr::is_array_v<M>, int> = 0> VECSURF_INLINE bool lanes_any(const M &m) { return dr::any(m); }
template <typename M, std::enable_if_t<dr::is_array_v<M>, int> = 0> VECSURF_INLINE bool lanes_all(const M &m) { return dr::all(m); }
template <typename M, std::enable_if_t<dr::is_array_v<M>, int> = 0> VECSURF_INLINE bool lanes_none(const M &m) { return dr::none(m); }

VECSURF_INLINE double select(bool m, double a, double b) { return m ? a : b; }
VECSURF_INLINE bool select(bool m, bool a, bool b) { return m ? a : b; }
template <typename M, typename T, std::enable_if_t<dr::is_array_v<M>, int> = 0>
VECSURF_INLINE T select(const M &m, const T &a, const T &b) { return dr::select(m, a, b); }

/// Lanes set in a mask (1 or 0 on a bool), for the counters.
inline uint64_t lanes_count(bool m) { return m ? 1 : 0; }
template <typename M, std::enable_if_t<dr::is_array_v<M>, int> = 0> uint64_t lanes_count(const M &m) {
    return (uint64_t) dr::count(m);
}

/// Math on Dr.Jit types: JIT arrays (the interaction) and packets (the iteration).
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

VECSURF_INLINE double lane_sqrt(double x) { return std::sqrt(x); }
VECSURF_INLINE double lane_abs(double x) { return std::abs(x); }
VECSURF_INLINE bool lane_isfinite(double x) { return std::isfinite(x); }
template <typename T, std::enable_if_t<dr::is_array_v<T>, int> = 0> VECSURF_INLINE T lane_sqrt(const T &x) { return dr::sqrt(x); }
template <typename T, std::enable_if_t<dr::is_array_v<T>, int> = 0> VECSURF_INLINE T lane_abs(const T &x) { return dr::abs(x); }
template <typename T, std::enable_if_t<dr::is_array_v<T>, int> = 0>
VECSURF_INLINE LaneMask<T> lane_isfinite(const T &x) { return dr::isfinite(x); }

} // namespace vecsurf
