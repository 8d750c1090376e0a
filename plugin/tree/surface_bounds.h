/*
    surface_bounds.h -- the figure's own bounding box, what bbox() reports
    (the scene's bounds, Mitsuba's tests): not the tree's conservative box,
    which the traversal keeps.

    Each coordinate's extremes over a surface are found on a grid and then
    polished by Newton's method on that coordinate over the parameter
    rectangle: a smooth coordinate's extremum is a root of its gradient or
    lies on the rectangle's border, and Newton reaches it to rounding from
    the grid sample next to it.
*/

#pragma once

#include "tree/classification_tree.h"
#include "surfaces/surface.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace vecsurf {

class SurfaceBounds {
public:
    /// Grid samples per parameter: one surface alone, or each surface of a figure.
    static constexpr int GridAlone = 65, GridInFigure = 17;
    /// Grid maxima polished per coordinate and sign (several may be nearly equal).
    static constexpr size_t Candidates = 8;

    /// The bounds of every surface of the figure; false if F is not finite on a grid.
    static bool figure(const std::vector<Surface> &surfaces, Box &out) {
        out = { Vec3(1e300, 1e300, 1e300), Vec3(-1e300, -1e300, -1e300) };
        int G = surfaces.size() > 1 ? GridInFigure : GridAlone;
        for (const Surface &s : surfaces) {
            SurfaceBounds b(s, G);
            if (!b.m_finite) return false;
            for (int a = 0; a < 3; ++a) {
                out.lo[a] = std::min(out.lo[a], -b.maximum(a, -1.0));
                out.hi[a] = std::max(out.hi[a], b.maximum(a, 1.0));
            }
        }
        return true;
    }

private:
    SurfaceBounds(const Surface &s, int G) : m_s(s), m_G(G), m_p((size_t) G * G) {
        for (int i = 0; i < G; ++i)
            for (int j = 0; j < G; ++j) {
                Vec3 p = s.eval(u_of(i), v_of(j)).p;
                m_finite &= std::isfinite(p.x + p.y + p.z);
                m_p[(size_t) i * G + j] = p;
            }
    }

    double u_of(int i) const { return m_s.u_min + (m_s.u_max - m_s.u_min) * i / (m_G - 1); }
    double v_of(int j) const { return m_s.v_min + (m_s.v_max - m_s.v_min) * j / (m_G - 1); }

    /// max over the surface of sigma * F_a: the best of the grid's local maxima,
    /// each polished by Newton.
    double maximum(int a, double sigma) const {
        const int G = m_G;
        auto f = [&](int i, int j) { return sigma * m_p[(size_t) i * G + j][a]; };
        std::vector<std::pair<double, int>> peaks;
        for (int i = 0; i < G; ++i)
            for (int j = 0; j < G; ++j) {
                bool peak = true;
                for (int di = -1; di <= 1 && peak; ++di)
                    for (int dj = -1; dj <= 1 && peak; ++dj) {
                        int k = i + di, l = j + dj;
                        if (k >= 0 && k < G && l >= 0 && l < G) peak = f(k, l) <= f(i, j);
                    }
                if (peak) peaks.emplace_back(f(i, j), i * G + j);
            }
        size_t n = std::min(peaks.size(), Candidates);
        std::partial_sort(peaks.begin(), peaks.begin() + n, peaks.end(),
                          [](const auto &x, const auto &y) { return x.first > y.first; });
        double best = peaks[0].first;
        for (size_t k = 0; k < n; ++k)
            best = std::max(best, polish(a, sigma, u_of(peaks[k].second / G),
                                         v_of(peaks[k].second % G), peaks[k].first));
        return best;
    }

    /// Newton's method on the gradient of sigma * F_a from a grid sample, in a
    /// trust region of one grid cell (halved when a step does not rise); a
    /// parameter that does not wrap is held at its bound when the gradient
    /// points out of the rectangle. Only rising steps are taken, so the result
    /// is never below the sample's value f0.
    double polish(int a, double sigma, double u, double v, double f0) const {
        const double range_u = m_s.u_max - m_s.u_min, range_v = m_s.v_max - m_s.v_min;
        double ru = range_u / (m_G - 1), rv = range_v / (m_G - 1), f = f0;
        for (int iter = 0; iter < 60 && (ru > 1e-15 * range_u || rv > 1e-15 * range_v); ++iter) {
            SurfacePoint2 q = m_s.eval2(u, v);
            double gu = sigma * q.fu[a], gv = sigma * q.fv[a];
            double huu = sigma * q.fuu[a], huv = sigma * q.fuv[a], hvv = sigma * q.fvv[a];
            bool hold_u = !m_s.wrap_u && ((u <= m_s.u_min && gu < 0) || (u >= m_s.u_max && gu > 0));
            bool hold_v = !m_s.wrap_v && ((v <= m_s.v_min && gv < 0) || (v >= m_s.v_max && gv > 0));
            if (hold_u) gu = huv = 0;
            if (hold_v) gv = huv = 0;
            // The top of the concave model H - mu I: Newton where H is concave
            // (mu ~ 0), and one step up a ridge, where one curvature is zero
            double mid = 0.5 * (huu + hvv), half = 0.5 * (huu - hvv);
            double top = hold_u ? hvv : hold_v ? huu : mid + std::sqrt(half * half + huv * huv);
            double mu = std::max(0.0, top) +
                        1e-9 * (std::abs(huu) + std::abs(hvv) + std::abs(huv)) +
                        1e-3 * (std::abs(gu) / ru + std::abs(gv) / rv) + 1e-300;
            double auu = huu - mu, avv = hvv - mu, det = auu * avv - huv * huv;
            double du = hold_u ? 0 : hold_v ? -gu / auu : (huv * gv - avv * gu) / det;
            double dv = hold_v ? 0 : hold_u ? -gv / avv : (huv * gu - auu * gv) / det;
            double scale = std::max({ std::abs(du) / ru, std::abs(dv) / rv, 1.0 });
            double un = u + du / scale, vn = v + dv / scale;
            if (!m_s.wrap_u) un = std::clamp(un, m_s.u_min, m_s.u_max);
            if (!m_s.wrap_v) vn = std::clamp(vn, m_s.v_min, m_s.v_max);
            if (un == u && vn == v) break;
            double fn = sigma * m_s.eval(un, vn).p[a];
            if (fn > f) {
                f = fn;
                u = un;
                v = vn;
            } else {
                ru *= 0.5;
                rv *= 0.5;
            }
        }
        return f;
    }

    const Surface &m_s;
    int m_G;
    std::vector<Vec3> m_p;  ///< F on the grid, row by row along v
    bool m_finite = true;
};

} // namespace vecsurf
