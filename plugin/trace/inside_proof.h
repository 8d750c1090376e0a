/*
    inside_proof.h -- a shadow ray that starts inside a closed surface is
    blocked, with nothing traced. Mitsuba's path tracer tests the visibility
    of a light before the BSDF says it lies behind the surface, so half the
    sky's shadow rays from a sphere or a torus start a hair inside it; each
    used to walk the tree to the far side and run Newton there.

    The proof is by parity. For a closed surface S (every parameter wraps or
    collapses at both ends) the number of crossings of a path with S is, mod
    2, fixed by its two ends: W(x) = parity of the crossings from x to any
    point outside S's bounds. A ray from o with W(o) = 1 whose end lies
    outside the bounds (or at infinity) meets S at some t in (0, maxt).

    W(o) comes from a grid of parameter cells C, each proved at build time:
     - R = the bounds of F(C) grown by `Reach`; every cell whose bounds meet
       R lies in one parameter rectangle D around C (unwrapped, at most
       `Span` cells on each side), so S meets R only in F(D);
     - over D the projection of F onto the plane normal to an axis a has a
       nonsingular interval Jacobian (D is convex, so F is one-to-one there:
       S in R is a graph over that plane, with slope at most L from the
       interval normal), and its smallest singular value times C's distance
       to D's border exceeds Reach (the graph covers the disc of radius
       Reach around any point of F(C));
     - W just above F(C) (along +a) is counted on two rays to infinity by
       the tracer's own proved nearest hits, every crossing transversal;
       the two counts agree.
    At run time a ray whose origin o lies within Reach of q = F(u0, v0), the
    hit it was spawned from, is on the +a side of the graph when
    (o - q) . a > L |(o - q) off a| (and on the -a side when the reverse):
    the segment from q to o then never meets the graph, and W(o) is the
    cell's count (or its complement). Cells near a pole (the Jacobian
    singular) or where sheets come close prove nothing and leave the ray to
    the walk.
*/

#pragma once

#include "trace/domain_iteration.h"
#include "tree/parallel.h"

#include <chrono>
#include <cmath>
#include <vector>

namespace vecsurf {

class InsideProof {
public:
    static constexpr int Cells = 32;   ///< per parameter
    static constexpr int Span = 3;     ///< D's cells beyond C, at most, each way

    /// Cell k of a grid over S's parameters: the axis, the graph's slope
    /// bound, and W on the +a side (or no proof).
    struct Cell {
        float a[3] = { 0, 0, 0 };  ///< used as axis() normalizes it, at build and run time alike
        float slope = -1;          ///< < 0: nothing proved here (rounded up)
        int8_t above = 0;          ///< W just above the graph along +a
        Vec3 axis() const {
            Vec3 x(a[0], a[1], a[2]);
            return x * (1.0 / norm(x));
        }
    };

    bool active() const { return !m_cells.empty(); }
    uint64_t memory_bytes() const { return m_cells.size() * sizeof(Cell); }
    double build_seconds() const { return m_seconds; }
    size_t proved_cells() const {
        size_t n = 0;
        for (const Cell &c : m_cells) n += c.slope >= 0;
        return n;
    }

    /// Build for a one-surface closed figure; `trace(ray)` is the tree
    /// walk's nearest hit.
    template <typename Trace>
    void build(const std::vector<Surface> &surfaces, double scale, int threads, const Trace &trace) {
        const auto t0 = std::chrono::steady_clock::now();
        struct Clock {  // the build's seconds, whichever way it returns
            const std::chrono::steady_clock::time_point &t0;
            double &out;
            ~Clock() { out = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count(); }
        } clock{ t0, m_seconds };
        m_cells.clear();
        if (surfaces.size() != 1) return;
        const Surface &S = surfaces[0];
        if (S.trim) return;  // a trimmed face is not closed
        auto closed = [&](bool wraps, int lo, int hi) { return wraps || (S.collapsed[lo] && S.collapsed[hi]); };
        if (!closed(S.wrap_u, Surface::UMin, Surface::UMax) || !closed(S.wrap_v, Surface::VMin, Surface::VMax))
            return;
        m_s = &S;
        m_reach = 1e-3 * scale;
        const int G = Cells;
        m_du = (S.u_max - S.u_min) / G;
        m_dv = (S.v_max - S.v_min) / G;
        // The bounds of F over every cell, and of S
        std::vector<Box> box((size_t) G * G);
        std::vector<RectBounds> bounds((size_t) G * G);
        std::vector<char> finite_box((size_t) G * G, 0);
        parallel_for((uint32_t) (G * G), threads, [&](uint32_t b, uint32_t e) {
            for (uint32_t k = b; k < e; ++k) {
                const RectBounds &r = bounds[k] = S.bound(cu(k % G), cu(k % G + 1), cv(k / G), cv(k / G + 1));
                Box &x = box[k];
                bool ok = true;
                for (int a = 0; a < 3; ++a) {
                    x.lo[a] = r.p[a].lo;
                    x.hi[a] = r.p[a].hi;
                    ok = ok && r.p[a].finite();
                }
                finite_box[k] = ok;
            }
        });
        for (size_t k = 0; k < box.size(); ++k) {
            if (!finite_box[k]) return;  // S unbounded somewhere: no parity
            m_bounds = k == 0 ? box[0] : join(m_bounds, box[k]);
        }
        m_cells.assign((size_t) G * G, Cell());
        parallel_for((uint32_t) (G * G), threads, [&](uint32_t b, uint32_t e) {
            for (uint32_t k = b; k < e; ++k) m_cells[k] = prove(S, (int) (k % G), (int) (k / G), box, bounds, scale, trace);
        });
        if (proved_cells() == 0) m_cells.clear();
    }

    /**
     * Is a shadow ray that starts at the hit `o` was spawned from (when o
     * says so) certainly blocked by S? False when nothing is proved.
     */
    bool blocks(const RayD &ray, OriginPoint &o) const {
        if (m_cells.empty() || o.surface != 0) return false;
        if (ray.maxt < std::numeric_limits<double>::infinity() && m_bounds.contains(ray.o + ray.d * ray.maxt))
            return false;  // the ray may end inside S
        const Surface &S = *m_s;
        double u = Surface::wrap(o.u, S.wrap_u, S.u_min, S.u_max),
               v = Surface::wrap(o.v, S.wrap_v, S.v_min, S.v_max);
        int i = (int) std::floor((u - S.u_min) / m_du), j = (int) std::floor((v - S.v_min) / m_dv);
        if (i < 0 || j < 0 || i >= Cells || j >= Cells) return false;
        const Cell &c = m_cells[(size_t) j * Cells + i];
        if (c.slope < 0) return false;
        // (u, v) must lie in the cell's closed rectangle, as the proof has it
        if (!(u >= cu(i) && u <= cu(i + 1) && v >= cv(j) && v <= cv(j + 1))) return false;
        if (!o.evaluated) {
            o.at = S.eval(o.u, o.v);
            o.evaluated = DomainIteration::finite(o.at);
            if (!o.evaluated) return false;
        }
        const Vec3 w = ray.o - o.at.p, a = c.axis();
        if (dot(w, w) > m_reach * m_reach) return false;
        const double wa = dot(w, a);
        const Vec3 off = w - a * wa;
        // (the slack covers F's rounding at (u, v): 1e-12 of the reach)
        const double lateral = c.slope * norm(off) * (1 + 1e-9) + 1e-12 * m_reach;
        int side = wa > lateral ? 1 : wa < -lateral ? -1 : 0;
        return side != 0 && (side > 0 ? c.above : 1 - c.above) == 1;
    }

private:
    double cu(int i) const { return m_s->u_min + i * m_du; }
    double cv(int j) const { return m_s->v_min + j * m_dv; }

    template <typename Trace>
    Cell prove(const Surface &S, int i, int j, const std::vector<Box> &box, const std::vector<RectBounds> &bounds,
               double scale,
               const Trace &trace) const {
        const int G = Cells;
        Cell none;
        const Box R = box[(size_t) j * G + i].expanded(m_reach);
        // The cells whose bounds meet R, as offsets from C (unwrapped)
        int di0 = 0, di1 = 0, dj0 = 0, dj1 = 0;
        auto meets = [](const Box &x, const Box &y) {
            return x.lo.x <= y.hi.x && y.lo.x <= x.hi.x && x.lo.y <= y.hi.y && y.lo.y <= x.hi.y &&
                   x.lo.z <= y.hi.z && y.lo.z <= x.hi.z;
        };
        auto offset = [&](int d, bool wraps) {
            if (wraps) {
                d = ((d % G) + G) % G;
                if (d > G / 2) d -= G;
            }
            return d;
        };
        for (int jj = 0; jj < G; ++jj)
            for (int ii = 0; ii < G; ++ii) {
                if (!meets(box[(size_t) jj * G + ii], R)) continue;
                int di = offset(ii - i, S.wrap_u), dj = offset(jj - j, S.wrap_v);
                if (std::abs(di) > Span || std::abs(dj) > Span) return none;  // another sheet nearby
                di0 = std::min(di0, di); di1 = std::max(di1, di);
                dj0 = std::min(dj0, dj); dj1 = std::max(dj1, dj);
            }
        // D: those cells' rectangle, unwrapped around C. The axis: the normal at C's centre
        const double uc = cu(i) + 0.5 * m_du, vc = cv(j) + 0.5 * m_dv;
        const SurfacePoint pc = S.eval(uc, vc);
        Vec3 n = cross(pc.fu, pc.fv);
        const double ln = norm(n);
        if (!(ln > 0) || !DomainIteration::finite(pc)) return none;
        Cell c;
        for (int k = 0; k < 3; ++k) c.a[k] = (float) (n[k] / ln);
        const Vec3 a = c.axis();  // (the axis the run-time test reads)
        Vec3 e1 = cross(a, std::abs(a.x) < 0.6 ? Vec3(1, 0, 0) : Vec3(0, 1, 0));
        e1 = e1 * (1.0 / norm(e1));
        const Vec3 e2 = cross(a, e1);
        auto along = [](const Interval *x, const Vec3 &e) { return x[0] * e.x + x[1] * e.y + x[2] * e.z; };
        /* Over D, cell by cell (tighter than one enclosure of all of D): the
           hull of the projection's Jacobian [F_u . e, F_v . e], and the
           largest |N off a| / |N . a|, N . a of one sign */
        Interval j11, j12, j21, j22;
        double slope = 0;
        int sign = 0;
        for (int dj = dj0; dj <= dj1; ++dj)
            for (int di = di0; di <= di1; ++di) {
                const int ii = ((i + di) % G + G) % G, jj = ((j + dj) % G + G) % G;
                const RectBounds &r = bounds[(size_t) jj * G + ii];
                const Interval k11 = along(r.fu, e1), k12 = along(r.fv, e1), k21 = along(r.fu, e2),
                               k22 = along(r.fv, e2);
                const bool first = di == di0 && dj == dj0;
                j11 = first ? k11 : hull(j11, k11);
                j12 = first ? k12 : hull(j12, k12);
                j21 = first ? k21 : hull(j21, k21);
                j22 = first ? k22 : hull(j22, k22);
                const Interval N[3] = { r.fu[1] * r.fv[2] - r.fu[2] * r.fv[1], r.fu[2] * r.fv[0] - r.fu[0] * r.fv[2],
                                        r.fu[0] * r.fv[1] - r.fu[1] * r.fv[0] };
                const Interval na = along(N, a), n1 = along(N, e1), n2 = along(N, e2);
                if (!na.finite() || na.contains(0.0)) return none;
                const int s = na.lo > 0 ? 1 : -1;
                if (sign != 0 && s != sign) return none;
                sign = s;
                slope = std::max(slope, std::sqrt(n1.mag() * n1.mag() + n2.mag() * n2.mag()) /
                                            std::min(std::abs(na.lo), std::abs(na.hi)));
            }
        // Nonsingular over the hull: F is one-to-one on D (convex)
        const Interval det = j11 * j22 - j12 * j21;
        if (!det.finite() || det.contains(0.0)) return none;
        const double det_min = std::min(std::abs(det.lo), std::abs(det.hi));
        const double frob = std::sqrt(j11.mag() * j11.mag() + j12.mag() * j12.mag() + j21.mag() * j21.mag() +
                                      j22.mag() * j22.mag());
        // The graph covers the disc of Reach around F(C): sigma_min times C's
        // distance to D's border (in the parameters) exceeds it
        const double gap = std::min(std::min(-di0 * m_du, di1 * m_du), std::min(-dj0 * m_dv, dj1 * m_dv));
        if (!(det_min / frob * gap > 1.01 * m_reach)) return none;
        slope *= 1 + 1e-12;
        c.slope = std::nextafter((float) slope, std::numeric_limits<float>::infinity());
        if (!std::isfinite(c.slope) || !(c.slope >= slope)) return none;
        // W just above F(uc, vc), on two rays
        const Vec3 start = pc.p + a * (1e-7 * scale);
        int count[2];
        const Vec3 dirs[2] = { a, (a + e1) * (1.0 / std::sqrt(2.0)) };
        for (int k = 0; k < 2; ++k) {
            count[k] = crossings(S, start, dirs[k], scale, trace);
            if (count[k] < 0) return none;
        }
        if ((count[0] & 1) != (count[1] & 1)) return none;
        c.above = count[0] & 1;
        return c;
    }

    /// Crossings of the ray from o along d with S, each the walk's proved
    /// nearest root and crossed at an angle, the ray restarted 1e-6 of the
    /// scale past each (two sheets nearer than that are one, as everywhere
    /// in the tracer's resolution); -1 if one grazes (or too many).
    template <typename Trace>
    int crossings(const Surface &S, Vec3 o, const Vec3 &d, double scale, const Trace &trace) const {
        for (int n = 0; n < 64; ++n) {
            RayD ray;
            ray.o = o;
            ray.d = d;
            ray.maxt = std::numeric_limits<double>::infinity();
            Hit h = trace(ray);
            if (!h.valid()) return n;
            const Vec3 nrm = S.normal(h.u, h.v);
            if (!(std::abs(dot(nrm, d)) >= 0.1)) return -1;
            o = o + d * (h.t + 1e-6 * scale);
        }
        return -1;
    }

    std::vector<Cell> m_cells;
    const Surface *m_s = nullptr;
    double m_du = 0, m_dv = 0, m_reach = 0, m_seconds = 0;
    Box m_bounds;
};

} // namespace vecsurf
