/*
    bezier.h -- tensor-product Bézier patches, polynomial and rational:
    Bernstein evaluation with exact first and second derivatives, and the BPT
    text layout polynomial ones come in.

    F(u, v) = sum_i sum_j P_ij B_i^m(u) B_j^n(v),  u, v in [0, 1], or, with
    weights w_ij > 0 (the faces of a CAD part, docs/cad.md),
    F(u, v) = sum w_ij P_ij B_i^m B_j^n / sum w_ij B_i^m B_j^n.
    A rational patch keeps homogeneous control points (w P, w): subdivision
    and degree elevation are the polynomial ones in four coordinates.
    A BPT file lists P_ij row by row, a row running along u:

        <number of patches>
        <m> <n>
        (m + 1) (n + 1) lines "x y z": P_00 P_10 .. P_m0, P_01 .. P_m1, ...
        ... for every patch

    (With this reading Newell's teapot has F_u x F_v pointing outwards.)
*/

#pragma once

#include <cmath>
#if defined(__AVX2__)
#include <immintrin.h>
#endif
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace vecsurf {

/// Highest degree per direction (the basis lives on the stack).
constexpr int MaxBezierDegree = 15;

struct BezierPatch {
    int deg_u = 0, deg_v = 0;
    bool rational = false;
    /// P_ij at dim() ((deg_v + 1) i + j), i along u: x, y, z, or for a
    /// rational patch w x, w y, w z, w
    std::vector<double> control;

    size_t points() const { return (size_t) (deg_u + 1) * (deg_v + 1); }
    int dim() const { return rational ? 4 : 3; }
};

/// B_i^n(t) and its first (with Order 2: second) derivatives, i = 0..n
/// (1 <= n <= MaxBezierDegree), by the recurrence B_i^k = (1 - t) B_i^{k-1} +
/// t B_{i-1}^{k-1}; the derivatives come from the bases of degree n - 1 and
/// n - 2 met on the way: B' = n (B_{i-1}^{n-1} - B_i^{n-1}),
/// B'' = n (n-1) (B_{i-2}^{n-2} - 2 B_{i-1}^{n-2} + B_i^{n-2}).
/// N > 0 fixes the degree at compile time (the loops unroll); N = 0 reads n.
template <int Order, int N = 0, typename T>
void bernstein(int n_, const T &t, T *b, T *d1, T *d2) {
    const int n = N > 0 ? N : n_;
    T s = T(1.0) - t;
    T lower1[MaxBezierDegree + 1], lower2[MaxBezierDegree + 1];  // degrees n - 1, n - 2
    b[0] = T(1.0);
    for (int k = 1; k <= n + 1; ++k) {
        if (Order == 2 && k - 1 == n - 2)
            for (int i = 0; i < k; ++i) lower2[i] = b[i];
        if (k - 1 == n - 1)
            for (int i = 0; i < k; ++i) lower1[i] = b[i];
        if (k > n) break;
        // Raise b from degree k - 1 to degree k, from the top down
        b[k] = t * b[k - 1];
        for (int i = k - 1; i >= 1; --i)
            b[i] = s * b[i] + t * b[i - 1];
        b[0] = s * b[0];
    }
    auto at = [](const T *x, int i, int deg) { return i >= 0 && i <= deg ? x[i] : T(0.0); };
    for (int i = 0; i <= n; ++i) {
        d1[i] = T((double) n) * (at(lower1, i - 1, n - 1) - at(lower1, i, n - 1));
        if constexpr (Order == 2)
            d2[i] = n >= 2 ? T((double) (n * (n - 1))) *
                                 (at(lower2, i - 2, n - 2) - T(2.0) * at(lower2, i - 1, n - 2) +
                                  at(lower2, i, n - 2))
                           : T(0.0);
    }
}

/**
 * F, F_u, F_v (and with Order 2 F_uu, F_uv, F_vv) of one patch, object space.
 * `P(k, axis)` returns coordinate `axis` of control point k (a double, or a
 * per-lane value gathered by the caller); `out` are Jet-like: v, du, dv
 * (uu, uv, vv).
 */
template <int Order, int NU, int NV, int Dim = 3, typename T, typename Jet, typename Control>
void evaluate_bezier_n(int deg_u_, int deg_v_, const Control &P, const T &u, const T &v, Jet out[Dim]) {
    const int deg_u = NU > 0 ? NU : deg_u_, deg_v = NV > 0 ? NV : deg_v_;
    T bu[MaxBezierDegree + 1], du[MaxBezierDegree + 1], duu[MaxBezierDegree + 1];
    T bv[MaxBezierDegree + 1], dv[MaxBezierDegree + 1], dvv[MaxBezierDegree + 1];
    bernstein<Order, NU>(deg_u, u, bu, du, duu);
    bernstein<Order, NV>(deg_v, v, bv, dv, dvv);
    for (int a = 0; a < Dim; ++a) {
        out[a].v = out[a].du = out[a].dv = T(0.0);
        if constexpr (Order == 2) out[a].uu = out[a].uv = out[a].vv = T(0.0);
    }
    for (int i = 0; i <= deg_u; ++i) {
        // Contract along v first: one row's point and its v-derivatives
        T r[Dim], rv[Dim], rvv[Dim];
        for (int a = 0; a < Dim; ++a) r[a] = rv[a] = rvv[a] = T(0.0);
        for (int j = 0; j <= deg_v; ++j) {
            int k = i * (deg_v + 1) + j;
            for (int a = 0; a < Dim; ++a) {
                T p = T(P(k, a));
                r[a] = r[a] + bv[j] * p;
                rv[a] = rv[a] + dv[j] * p;
                if constexpr (Order == 2) rvv[a] = rvv[a] + dvv[j] * p;
            }
        }
        for (int a = 0; a < Dim; ++a) {
            out[a].v = out[a].v + bu[i] * r[a];
            out[a].du = out[a].du + du[i] * r[a];
            out[a].dv = out[a].dv + bu[i] * rv[a];
            if constexpr (Order == 2) {
                out[a].uu = out[a].uu + duu[i] * r[a];
                out[a].uv = out[a].uv + du[i] * rv[a];
                out[a].vv = out[a].vv + bu[i] * rvv[a];
            }
        }
    }
}

template <int Order, int Dim = 3, typename T, typename Jet, typename Control>
void evaluate_bezier(int deg_u, int deg_v, const Control &P, const T &u, const T &v, Jet out[Dim]) {
    if (deg_u == 3 && deg_v == 3)  // the bicubic patches of most files, unrolled
        evaluate_bezier_n<Order, 3, 3, Dim>(deg_u, deg_v, P, u, v, out);
    else
        evaluate_bezier_n<Order, 0, 0, Dim>(deg_u, deg_v, P, u, v, out);
}

/// F, F_u, F_v of a polynomial bicubic patch in world space, x, y, z in
/// one vector (the loop above runs scalar: a quarter of the teapot's replay
/// instructions were evaluations). P holds the 16 points (3 doubles each,
/// as BezierPatch::control), M the 3 x 4 placement; out: F, F_u, F_v.
/// Returns false where the build has no AVX2 (the caller takes the loop).
inline bool evaluate_bicubic_world(const double *P, const double M[3][4], double u, double v,
                                   double out[3][3]) {
#if defined(__AVX2__) && defined(__FMA__)
    const double su = 1.0 - u, sv = 1.0 - v;
    const double bu[4] = { su * su * su, 3.0 * su * su * u, 3.0 * su * u * u, u * u * u },
                 du[4] = { -3.0 * su * su, 3.0 * su * (su - 2.0 * u), 3.0 * u * (2.0 * su - u), 3.0 * u * u },
                 bv[4] = { sv * sv * sv, 3.0 * sv * sv * v, 3.0 * sv * v * v, v * v * v },
                 dv[4] = { -3.0 * sv * sv, 3.0 * sv * (sv - 2.0 * v), 3.0 * v * (2.0 * sv - v), 3.0 * v * v };
    const __m256i xyz = _mm256_setr_epi64x(-1, -1, -1, 0);  // the fourth lane is never read
    __m256d f = _mm256_setzero_pd(), fu = f, fv = f;
    for (int i = 0; i < 4; ++i) {
        __m256d r = _mm256_setzero_pd(), rv = r;  // row i contracted along v
        for (int j = 0; j < 4; ++j) {
            __m256d p = _mm256_maskload_pd(P + 3 * (4 * i + j), xyz);
            r = _mm256_fmadd_pd(_mm256_set1_pd(bv[j]), p, r);
            rv = _mm256_fmadd_pd(_mm256_set1_pd(dv[j]), p, rv);
        }
        f = _mm256_fmadd_pd(_mm256_set1_pd(bu[i]), r, f);
        fu = _mm256_fmadd_pd(_mm256_set1_pd(du[i]), r, fu);
        fv = _mm256_fmadd_pd(_mm256_set1_pd(bu[i]), rv, fv);
    }
    // Placement: column c of M times coordinate c, for the three vectors
    const __m256d c0 = _mm256_setr_pd(M[0][0], M[1][0], M[2][0], 0.0),
                  c1 = _mm256_setr_pd(M[0][1], M[1][1], M[2][1], 0.0),
                  c2 = _mm256_setr_pd(M[0][2], M[1][2], M[2][2], 0.0),
                  t = _mm256_setr_pd(M[0][3], M[1][3], M[2][3], 0.0);
    auto place = [&](__m256d a, __m256d base) {
        base = _mm256_fmadd_pd(c0, _mm256_permute4x64_pd(a, 0x00), base);
        base = _mm256_fmadd_pd(c1, _mm256_permute4x64_pd(a, 0x55), base);
        return _mm256_fmadd_pd(c2, _mm256_permute4x64_pd(a, 0xAA), base);
    };
    _mm256_maskstore_pd(out[0], xyz, place(f, t));
    _mm256_maskstore_pd(out[1], xyz, place(fu, _mm256_setzero_pd()));
    _mm256_maskstore_pd(out[2], xyz, place(fv, _mm256_setzero_pd()));
    return true;
#else
    (void) P; (void) M; (void) u; (void) v; (void) out;
    return false;
#endif
}

/// F = N / W and its derivatives from the homogeneous sums h = (N, W) (the
/// quotient rule: F_u = (N_u - F W_u) / W, F_uu = (N_uu - 2 F_u W_u - F W_uu) / W, ...).
template <int Order, typename T, typename Jet>
void project_homogeneous(const Jet h[4], Jet out[3]) {
    const Jet &W = h[3];
    T r = T(1.0) / W.v;
    for (int a = 0; a < 3; ++a) {
        const Jet &N = h[a];
        Jet &F = out[a];
        F.v = N.v * r;
        F.du = (N.du - F.v * W.du) * r;
        F.dv = (N.dv - F.v * W.dv) * r;
        if constexpr (Order == 2) {
            F.uu = (N.uu - T(2.0) * F.du * W.du - F.v * W.uu) * r;
            F.uv = (N.uv - F.du * W.dv - F.dv * W.du - F.v * W.uv) * r;
            F.vv = (N.vv - T(2.0) * F.dv * W.dv - F.v * W.vv) * r;
        }
    }
}

/// F, F_u, F_v (Order 2: and F_uu, F_uv, F_vv) of a polynomial or rational
/// patch; `P(k, a)` reads coordinate a of control point k as the patch stores
/// it (homogeneous when rational).
template <int Order, typename T, typename Jet, typename Control>
void evaluate_patch(int deg_u, int deg_v, bool rational, const Control &P, const T &u, const T &v,
                    Jet out[3]) {
    if (!rational) {
        evaluate_bezier<Order, 3>(deg_u, deg_v, P, u, v, out);
        return;
    }
    Jet h[4];
    evaluate_bezier<Order, 4>(deg_u, deg_v, P, u, v, h);
    project_homogeneous<Order, T>(h, out);
}

/// The control points of the part [a, b] of a Bezier curve of degree n
/// (0 <= a < b <= 1; `c` and `out` hold n + 1 values, `stride` apart): de
/// Casteljau at b keeps [0, b], then at a / b keeps [a, b].
inline void bezier_segment(int n, const double *c, int stride, double a, double b, double *out) {
    double w[MaxBezierDegree + 1], left[MaxBezierDegree + 1];
    for (int i = 0; i <= n; ++i) w[i] = c[i * stride];
    for (int k = 0; k <= n; ++k) {  // left[k]: first point of level k at b
        left[k] = w[0];
        for (int i = 0; i < n - k; ++i) w[i] = (1 - b) * w[i] + b * w[i + 1];
    }
    double s = b > 0 ? a / b : 0.0;
    for (int i = 0; i <= n; ++i) w[i] = left[i];
    for (int k = 0; k <= n; ++k) {  // right part: last point of each level at s
        out[(n - k) * stride] = w[n - k];
        for (int i = 0; i < n - k; ++i) w[i] = (1 - s) * w[i] + s * w[i + 1];
    }
}

/// The control net of the part [u0, u1] x [v0, v1] of a patch (object
/// space, laid out as BezierPatch::control, homogeneous when rational): its
/// points' hull holds F there, and their differences hold F_u and F_v.
inline std::vector<double> bezier_subpatch(const BezierPatch &p, double u0, double u1, double v0,
                                           double v1) {
    const int m = p.deg_u, n = p.deg_v, D = p.dim(), row = D * (n + 1);
    std::vector<double> q(p.control);
    std::vector<double> tmp(q.size());
    for (int j = 0; j <= n; ++j)      // along u: points i = 0..m of column j
        for (int a = 0; a < D; ++a) bezier_segment(m, q.data() + D * j + a, row, u0, u1, tmp.data() + D * j + a);
    for (int i = 0; i <= m; ++i)      // along v: points j = 0..n of row i
        for (int a = 0; a < D; ++a) bezier_segment(n, tmp.data() + i * row + a, D, v0, v1, q.data() + i * row + a);
    return q;
}

/// The same patch at degrees (m, n) >= its own, by degree elevation (exact):
/// Q_i = i/(m+1) P_{i-1} + (1 - i/(m+1)) P_i, once per added degree.
inline BezierPatch elevate(const BezierPatch &p, int m, int n) {
    BezierPatch q = p;
    auto raise = [](const BezierPatch &a, bool along_u) {
        BezierPatch b;
        const int D = a.dim();
        b.rational = a.rational;
        b.deg_u = a.deg_u + (along_u ? 1 : 0);
        b.deg_v = a.deg_v + (along_u ? 0 : 1);
        b.control.assign(D * b.points(), 0.0);
        int d = along_u ? a.deg_u + 1 : a.deg_v + 1;  // the new degree
        for (int i = 0; i <= b.deg_u; ++i)
            for (int j = 0; j <= b.deg_v; ++j) {
                int r = along_u ? i : j;
                double w = (double) r / d;
                for (int c = 0; c < D; ++c) {
                    auto P = [&](int ii, int jj) {
                        return a.control[D * (ii * (a.deg_v + 1) + jj) + c];
                    };
                    double lo = 0, hi = 0;
                    if (along_u) {
                        if (i > 0) lo = P(i - 1, j);
                        if (i < d) hi = P(i, j);
                    } else {
                        if (j > 0) lo = P(i, j - 1);
                        if (j < d) hi = P(i, j);
                    }
                    b.control[D * (i * (b.deg_v + 1) + j) + c] = w * lo + (1 - w) * hi;
                }
            }
        return b;
    };
    while (q.deg_u < m) q = raise(q, true);
    while (q.deg_v < n) q = raise(q, false);
    return q;
}

struct BezierError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

/// Read patches in the BPT text layout; errors name the file and the line.
inline std::vector<BezierPatch> read_bpt(std::istream &in, const std::string &name) {
    std::vector<BezierPatch> patches;
    std::string line;
    size_t line_no = 0;
    auto fail = [&](const std::string &what) {
        std::ostringstream oss;
        oss << name << ", line " << line_no << ": " << what;
        throw BezierError(oss.str());
    };
    // The next line that is not blank, split into numbers
    auto numbers = [&](size_t expected, const char *what) {
        std::vector<double> values;
        while (std::getline(in, line)) {
            ++line_no;
            std::istringstream ls(line);
            std::string tok;
            values.clear();
            while (ls >> tok) {
                char *end = nullptr;
                double x = std::strtod(tok.c_str(), &end);
                if (end == tok.c_str() || *end != '\0')
                    fail("'" + tok + "' is not a number (expected " + what + ")");
                values.push_back(x);
            }
            if (values.empty()) continue;
            if (values.size() != expected) {
                std::ostringstream oss;
                oss << "expected " << expected << " number" << (expected > 1 ? "s" : "")
                    << " (" << what << "), found " << values.size();
                fail(oss.str());
            }
            return values;
        }
        fail(std::string("the file ends where ") + what + " should follow");
        return values;
    };
    double count = numbers(1, "the number of patches")[0];
    if (!(count >= 1 && count <= 1e6 && count == std::floor(count)))
        fail("the number of patches must be a whole number >= 1");
    for (size_t p = 0; p < (size_t) count; ++p) {
        std::vector<double> deg = numbers(2, "the degrees in u and v of a patch");
        BezierPatch patch;
        for (int a = 0; a < 2; ++a)
            if (!(deg[a] >= 1 && deg[a] <= MaxBezierDegree && deg[a] == std::floor(deg[a])))
                fail("a patch's degree must be a whole number from 1 to " +
                     std::to_string(MaxBezierDegree));
        patch.deg_u = (int) deg[0];
        patch.deg_v = (int) deg[1];
        // A row of the file runs along u (m + 1 points); rows follow each other along v
        patch.control.assign(3 * patch.points(), 0.0);
        for (size_t k = 0; k < patch.points(); ++k) {
            std::vector<double> xyz = numbers(3, "a control point x y z");
            size_t i = k % (size_t) (patch.deg_u + 1), j = k / (size_t) (patch.deg_u + 1);
            for (int a = 0; a < 3; ++a) {
                if (!std::isfinite(xyz[a])) fail("a control point is not finite");
                patch.control[3 * (i * (patch.deg_v + 1) + j) + a] = xyz[a];
            }
        }
        patches.push_back(std::move(patch));
    }
    while (std::getline(in, line)) {
        ++line_no;
        if (line.find_first_not_of(" \t\r") != std::string::npos)
            fail("text after the last patch (the count at the top says " +
                 std::to_string((size_t) count) + ")");
    }
    return patches;
}

inline std::vector<BezierPatch> read_bpt_file(const std::string &path) {
    std::ifstream in(path);
    if (!in) throw BezierError("cannot open " + path);
    return read_bpt(in, path);
}

} // namespace vecsurf
