/*
    silhouette_curves.h -- the curves a figure's silhouettes lie on, found on
    the host in double precision (silhouette.h samples them):

    - its perimeter: the edges of the surfaces' parameter rectangles that are
      neither wrapped, nor collapsed to a point, nor shared with another edge
      of the figure;
    - its contour seen from a viewpoint V, g = n . (F - V) / |F - V| = 0,
      as chords between points of it on the edges of a grid of a surface's
      parameters (marching squares; the crossings polished by the Illinois
      method).
*/

#pragma once

#include "surfaces/surface.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace vecsurf {

/// A point of a surface's parameter rectangle.
struct UV {
    double u, v;
};

/// A chord of the contour from a to b, and its length in space.
struct Chord {
    UV a, b;
    double length;
};

// -----------------------------------------------------------------
//  The perimeter
// -----------------------------------------------------------------

/// (u, v) at the fraction t of edge e of S.
inline UV edge_point(const Surface &S, int e, double t) {
    double u = S.u_min + t * (S.u_max - S.u_min), v = S.v_min + t * (S.v_max - S.v_min);
    switch (e) {
        case Surface::UMin: return { S.u_min, v };
        case Surface::UMax: return { S.u_max, v };
        case Surface::VMin: return { u, S.v_min };
        default:            return { u, S.v_max };
    }
}

/// The length of edge e of S from a to b (4-point Gauss-Legendre).
inline double edge_length(const Surface &S, int e, const UV &a, const UV &b) {
    const double *x = GaussLegendreX, *w = GaussLegendreW;
    double length = 0;
    for (int i = 0; i < 4; ++i) {
        double t = 0.5 + 0.5 * x[i];
        SurfacePoint p = S.eval(a.u + t * (b.u - a.u), a.v + t * (b.v - a.v));
        length += w[i] * norm(e < 2 ? p.fv * (b.v - a.v) : p.fu * (b.u - a.u));
    }
    return 0.5 * length;
}

/// Is edge e of surface k a boundary of the figure: not wrapped, not
/// collapsed, and no other edge of the figure runs along it (either way)?
inline bool is_perimeter(const std::vector<Surface> &S, size_t k, int e,
                         double tolerance) {
    if ((e < 2 ? S[k].wrap_u : S[k].wrap_v) || S[k].collapsed[e]) return false;
    const int n = 7;
    auto point = [&](size_t s, int edge, double t) {
        UV q = edge_point(S[s], edge, t);
        return S[s].eval(q.u, q.v).p;
    };
    for (size_t k2 = 0; k2 < S.size(); ++k2)
        for (int e2 = 0; e2 < 4; ++e2) {
            if (k2 == k && e2 == e) continue;
            double forward = 0, backward = 0;
            for (int i = 0; i < n; ++i) {
                double t = (i + 0.5) / n;
                Vec3 p = point(k, e, t);
                forward = std::max(forward, norm(p - point(k2, e2, t)));
                backward = std::max(backward, norm(p - point(k2, e2, 1 - t)));
            }
            if (std::min(forward, backward) <= tolerance) return false;
        }
    return true;
}

// -----------------------------------------------------------------
//  The contour seen from a viewpoint
// -----------------------------------------------------------------

/// g at (u, v) of S, in double: the cosine between the normal (the limit
/// normal at a pole) and the direction from V.
inline double contour_value(const Surface &S, const Vec3 &V, double u,
                            double v) {
    Vec3 e = S.eval(u, v).p - V;
    return dot(S.normal(u, v), e) / norm(e);
}

/// The root of g between a (g = ga) and b (g = gb) of opposite signs
/// (the Illinois method).
inline UV contour_crossing(const Surface &S, const Vec3 &V, const UV &a, double ga,
                   const UV &b, double gb) {
    double t0 = 0, t1 = 1, f0 = ga, f1 = gb, t = 0.5;
    int side = 0;
    for (int it = 0; it < 60 && t1 - t0 > 1e-14; ++it) {
        t = (t0 * f1 - t1 * f0) / (f1 - f0);
        double f = contour_value(S, V, a.u + t * (b.u - a.u), a.v + t * (b.v - a.v));
        if (f == 0) break;
        if ((f > 0) == (f1 > 0)) {
            t1 = t;
            f1 = f;
            if (side == -1) f0 *= 0.5;
            side = -1;
        } else {
            t0 = t;
            f0 = f;
            if (side == 1) f1 *= 0.5;
            side = 1;
        }
    }
    return { a.u + t * (b.u - a.u), a.v + t * (b.v - a.v) };
}

/// Marching squares on a C x C grid of S's parameters: the contour's
/// chords, with their lengths in space (the sampling weights).
inline void contour_chords(const Surface &S, const Vec3 &V, int C, std::vector<Chord> &out) {
    const int G = C + 1;
    auto node = [&](int i, int j) {
        return UV{ S.u_min + (S.u_max - S.u_min) * i / C, S.v_min + (S.v_max - S.v_min) * j / C };
    };
    std::vector<double> g((size_t) G * G);
    for (int i = 0; i < G; ++i)
        for (int j = 0; j < G; ++j) {
            UV p = node(i, j);
            g[(size_t) i * G + j] = contour_value(S, V, p.u, p.v);
        }
    auto value = [&](int i, int j) { return g[(size_t) i * G + j]; };
    // The crossing on the grid's edge from node (i, j) along u (or v),
    // polished once and shared by the two cells beside it
    std::vector<UV> along[2] = { std::vector<UV>((size_t) G * G), std::vector<UV>((size_t) G * G) };
    std::vector<char> done[2] = { std::vector<char>((size_t) G * G, 0),
                                  std::vector<char>((size_t) G * G, 0) };
    auto cross = [&](int i, int j, int dir) {
        size_t id = (size_t) i * G + j;
        if (!done[dir][id]) {
            int i2 = i + (dir == 0), j2 = j + (dir == 1);
            along[dir][id] = contour_crossing(S, V, node(i, j), value(i, j), node(i2, j2), value(i2, j2));
            done[dir][id] = 1;
        }
        return along[dir][id];
    };
    auto chord = [&](const UV &a, const UV &b) {
        double length = norm(S.eval(a.u, a.v).p - S.eval(b.u, b.v).p);
        if (length > 0) out.push_back({ a, b, length });
    };
    for (int i = 0; i < C; ++i)
        for (int j = 0; j < C; ++j) {
            // Corners counter-clockwise from (i, j); edge m joins corner m to m + 1
            bool s[4] = { value(i, j) >= 0, value(i + 1, j) >= 0, value(i + 1, j + 1) >= 0,
                          value(i, j + 1) >= 0 };
            auto edge = [&](int m) {
                switch (m) {
                    case 0: return cross(i, j, 0);
                    case 1: return cross(i + 1, j, 1);
                    case 2: return cross(i, j + 1, 0);
                    default: return cross(i, j, 1);
                }
            };
            int cut[4], n = 0;
            for (int m = 0; m < 4; ++m)
                if (s[m] != s[(m + 1) % 4]) cut[n++] = m;
            if (n == 2) {
                chord(edge(cut[0]), edge(cut[1]));
            } else if (n == 4) {
                // A saddle: the centre's sign says which corners connect
                UV c = { 0.5 * (node(i, j).u + node(i + 1, j).u), 0.5 * (node(i, j).v + node(i, j + 1).v) };
                bool centre = contour_value(S, V, c.u, c.v) >= 0;
                if (centre == s[0]) {
                    chord(edge(0), edge(1));  // around corner 1
                    chord(edge(2), edge(3));  // around corner 3
                } else {
                    chord(edge(3), edge(0));  // around corner 0
                    chord(edge(1), edge(2));  // around corner 2
                }
            }
        }
}

} // namespace vecsurf
