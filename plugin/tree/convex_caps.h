/*
    convex_caps.h -- groups of pieces that one proof settles together.

    A ray spawned from the surface (a bounce, a shadow ray) meets the piece
    it starts from and, near its origin, the neighbouring pieces, and each
    proves its own miss (an evaluation of F and its planes). On a part of the
    surface that lies on one side of every one of its tangent planes, the
    plane at the ray's origin settles the whole part at once.

    The certificate, for a parameter rectangle H of one surface, N = F_u x F_v:
    for r, x in H, with delta = x - r (H is convex, so r + s delta stays in H),

        N(r) . (F(x) - F(r)) = int_0^1 (1 - s) N(r) . F''(r + s delta)[delta, delta] ds

    (N(r) . F_u(r) = N(r) . F_v(r) = 0). If the quadratic form N(r) . F''(y)
    is semi-definite of one sign for all r and y in H, F(H) lies on one side
    of the tangent plane at every point of H. It is shown by interval
    arithmetic on a grid of H's parts: N over each part, F'' over each part,
    every pair. What the forms exceed zero by (rounding, a plane's zero
    curvature) is kept as `excess`, which the ray's test adds to its margin.

    The caps are found per surface by halving the set of its pieces (at the
    median of their centres, across the longer side) until the bounding
    rectangle of a set passes: large caps where the surface is convex
    (sphere, torus outside, cylinder, plane), none on saddles.
*/

#pragma once

#include "tree/classification_tree.h"

#include <algorithm>
#include <numeric>

namespace vecsurf {

class ConvexCaps {
public:
    ConvexCaps(const std::vector<Surface> &surfaces, Tree &tree) : m_s(surfaces), m_tree(tree) { }

    void find_caps() {
        auto &T = m_tree;
        T.caps.clear();
        for (uint32_t g = 0; g < (uint32_t) m_s.size(); ++g) {
            const Surface &S = m_s[g];
            std::vector<uint32_t> list;
            for (uint32_t p = 0; p < (uint32_t) T.pieces.size(); ++p) {
                const Piece &pc = T.pieces[p];
                // Not across a seam (H is a rectangle of the parameter range), not at a pole (no normal there)
                if (pc.surface != g || !pc.twice_differentiable || pc.pole != NoPole || pc.u0 < S.u_min ||
                    pc.u1 > S.u_max || pc.v0 < S.v_min || pc.v1 > S.v_max)
                    continue;
                list.push_back(p);
            }
            if (!list.empty()) split(S, list.data(), list.data() + list.size());
        }
        T.stats.caps = T.caps.size();
        T.stats.capped_pieces = 0;
        for (const Piece &pc : T.pieces) T.stats.capped_pieces += pc.cap != NoCap;
    }

private:
    /// Parts of H per side for the certificate (Grid^2 parts, Grid^4 pairs)
    static constexpr int Grid = 3;
    /// Normals of a set further apart than this (cosine) cannot make a cap
    static constexpr double MinCosine = 0.3;

    /// The sign of the form N . F'' of the piece's model at its centre (0:
    /// flat), or 2 where it is indefinite (a saddle: no cap holds it).
    static int bend_of(const Piece &pc) {
        const Vec3 n = cross(pc.fu, pc.fv);
        const double a = dot(n, Vec3(pc.fuu)), b = dot(n, Vec3(pc.fuv)), c = dot(n, Vec3(pc.fvv)),
                     scale = norm(n) * (norm(Vec3(pc.fuu)) + norm(Vec3(pc.fuv)) + norm(Vec3(pc.fvv)));
        if (a * c - b * b < -1e-6 * scale * scale) return 2;
        if (std::abs(a) + std::abs(c) <= 1e-9 * scale) return 0;
        return a + c < 0 ? -1 : 1;
    }

    void split(const Surface &S, uint32_t *b, uint32_t *e) {
        auto &P = m_tree.pieces;
        double u0 = 1e300, u1 = -1e300, v0 = 1e300, v1 = -1e300;
        Vec3 mean(0.0, 0.0, 0.0);
        int bend = 0;
        bool worth = true;  // cheap necessary conditions first: one bend, normals within a cone
        for (uint32_t *p = b; p < e; ++p) {
            const Piece &pc = P[*p];
            u0 = std::min(u0, pc.u0); u1 = std::max(u1, pc.u1);
            v0 = std::min(v0, pc.v0); v1 = std::max(v1, pc.v1);
            mean = mean + Vec3(pc.n0);
            const int k = bend_of(pc);
            worth &= k != 2 && (k == 0 || bend == 0 || k == bend);
            if (k != 0) bend = k;
        }
        worth &= norm(mean) > 0.0;
        for (uint32_t *p = b; p < e && worth; ++p)
            worth = dot(Vec3(P[*p].n0), mean) >= MinCosine * norm(mean);
        ConvexCap cap;
        if (worth && m_tree.caps.size() < NoCap && certify(S, u0, u1, v0, v1, cap)) {
            for (uint32_t *p = b; p < e; ++p) P[*p].cap = (uint32_t) m_tree.caps.size();
            m_tree.caps.push_back(cap);
            return;
        }
        if (e - b < 2) return;
        // Across the longer side of H (in world lengths), at the median centre
        const SurfacePoint c = S.eval(0.5 * (u0 + u1), 0.5 * (v0 + v1));
        const bool along_u = (u1 - u0) * norm(c.fu) >= (v1 - v0) * norm(c.fv);
        uint32_t *m = b + (e - b) / 2;
        std::nth_element(b, m, e, [&](uint32_t x, uint32_t y) {
            return along_u ? P[x].cu() < P[y].cu() : P[x].cv() < P[y].cv();
        });
        split(S, b, m);
        split(S, m, e);
    }

    static void cross_intervals(const Interval a[3], const Interval b[3], Interval n[3]) {
        n[0] = a[1] * b[2] - a[2] * b[1];
        n[1] = a[2] * b[0] - a[0] * b[2];
        n[2] = a[0] * b[1] - a[1] * b[0];
    }

    /// H = [u0, u1] x [v0, v1] is a convex cap: its bend and excess, and F's box over it.
    bool certify(const Surface &S, double u0, double u1, double v0, double v1, ConvexCap &cap) const {
        Interval N[Grid * Grid][3], uu[Grid * Grid][3], uv[Grid * Grid][3], vv[Grid * Grid][3];
        Box box{ Vec3(1e300, 1e300, 1e300), Vec3(-1e300, -1e300, -1e300) };
        double nmag = 0.0;
        for (int i = 0; i < Grid; ++i)
            for (int j = 0; j < Grid; ++j) {
                const double a0 = u0 + (u1 - u0) * i / Grid, a1 = i + 1 == Grid ? u1 : u0 + (u1 - u0) * (i + 1) / Grid,
                             b0 = v0 + (v1 - v0) * j / Grid, b1 = j + 1 == Grid ? v1 : v0 + (v1 - v0) * (j + 1) / Grid;
                const int k = i * Grid + j;
                RectBounds rb = S.bound(a0, a1, b0, b1);
                RectBounds2 r2 = S.second_bounds(a0, a1, b0, b1);
                cross_intervals(rb.fu, rb.fv, N[k]);
                for (int a = 0; a < 3; ++a) {
                    if (!(rb.p[a].finite() && N[k][a].finite() && r2.uu[a].finite() && r2.uv[a].finite() &&
                          r2.vv[a].finite()))
                        return false;
                    uu[k][a] = r2.uu[a];
                    uv[k][a] = r2.uv[a];
                    vv[k][a] = r2.vv[a];
                    box.lo[a] = std::min(box.lo[a], rb.p[a].lo);
                    box.hi[a] = std::max(box.hi[a], rb.p[a].hi);
                    nmag = std::max(nmag, N[k][a].mag());
                }
            }
        // Over every pair (N's part, F'''s part): how far each form can rise above 0 (below)
        // and sink under it (above), for |delta u| <= W_u, |delta v| <= W_v
        const double wu = u1 - u0, wv = v1 - v0;
        double over_below = 0.0, over_above = 0.0;
        for (int k = 0; k < Grid * Grid; ++k)
            for (int l = 0; l < Grid * Grid; ++l) {
                Interval a(0.0), b(0.0), c(0.0);
                for (int x = 0; x < 3; ++x) {
                    a += N[k][x] * uu[l][x];
                    b += N[k][x] * uv[l][x];
                    c += N[k][x] * vv[l][x];
                }
                over_below = std::max(over_below, excess(a.hi, c.hi, b.mag(), wu, wv));
                over_above = std::max(over_above, excess(-a.lo, -c.lo, b.mag(), wu, wv));
            }
        // Accepted when what is left is below rounding against |N| times H's size
        const double size = norm(box.extent()), tol = 1e-12 * m_tree.scale * nmag;
        if (!(size < 1e300)) return false;
        const bool below = over_below <= tol, above = over_above <= tol;
        if (!below && !above) return false;
        cap.bend = below && above ? 0 : below ? -1 : 1;
        // The integral's weight (1 - s) halves the form; rounded up with room
        const double ex = 0.5 * (below && above ? std::max(over_below, over_above) : below ? over_below : over_above);
        cap.excess = round_up(ex * (1 + 1e-6) + 1e-300);
        cap.u0 = round_up(u0); cap.u1 = round_down(u1);
        cap.v0 = round_up(v0); cap.v1 = round_down(v1);
        const double slack = 1e-12 * m_tree.scale;
        cap.box = Boxf(box.expanded(slack));
        return true;
    }

    /// The most a x^2 + 2 b' x y + c y^2 (a <= a_hi, c <= c_hi, |b'| <= b)
    /// exceeds 0 over |x| <= wx, |y| <= wy: 0 when it is negative semi-definite.
    static double excess(double a_hi, double c_hi, double b, double wx, double wy) {
        if (a_hi <= 0.0 && c_hi <= 0.0 && b * b * (1 + 1e-12) <= a_hi * c_hi) return 0.0;
        return std::max(a_hi, 0.0) * wx * wx + 2.0 * b * wx * wy + std::max(c_hi, 0.0) * wy * wy;
    }

    const std::vector<Surface> &m_s;
    Tree &m_tree;
};

} // namespace vecsurf
