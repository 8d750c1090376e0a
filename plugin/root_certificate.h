/*
    root_certificate.h -- what the per-domain iteration can prove about a ray
    and a parameter rectangle X of a piece (interval Newton in Krawczyk's
    form, as Toth (1985) applies it to parametric surfaces).

    The ray o + t d is the meet of two planes with unit normals e1, e2
    perpendicular to d, so its crossings with F on X are the roots of
        G(u, v) = (e1 . (F - o), e2 . (F - o)).
    X has middle m and half sizes (hu, hv). What is known of F on X is a
    local model: F, F_u, F_v at m (fu, fv) and radii ru, rv that bound how
    far each coordinate of F_u, F_v strays from fu, fv over X, and rem that
    bounds how far F strays from its linearization at m. Two sources give
    them (domain_iteration.h): bounds of the second derivatives over the
    piece (ru = M_uu hu + M_uv hv, rem = (M_uu hu^2 + 2 M_uv hu hv +
    M_vv hv^2) / 2, coordinate by coordinate: Taylor's theorem), or interval enclosures of F_u, F_v
    over X (the mean-value theorem), for surfaces that are not twice
    differentiable everywhere (abs, min, max).

    The Jacobian J of G over X then lies in an interval matrix, and with Y
    the inverse of its middle the Krawczyk operator
        K = m - Y G(m) + (I - Y J) (X - m)
    holds every root of G in X. So:
      - |G(m) + J(m) (x - m)| cannot reach 0 on X, or K misses X: no root;
      - the determinant of J's interval matrix excludes 0 (or ||I - Y J|| < 1):
        every matrix of J is regular, so G is one-to-one on X (mean-value
        theorem) and the ray crosses X at most once;
      - that, and K inside X: exactly one root, in K, to which the
        simplified Newton step x - Y G(x) contracts.
    Every number that decides is a bound, with the rounding of the doubles
    allowed for; nothing here is a heuristic.
*/

#pragma once

#include "interval.h"
#include "surface.h"

#include <cmath>

namespace vecsurf {

/// What is known of F over a rectangle X = m +- (hu, hv).
struct LocalModel {
    double mu, mv, hu, hv;
    SurfacePoint at;         ///< F, F_u, F_v at m (or the middles of their enclosures)
    Vec3 ru, rv, rem;        ///< the radii above, coordinate by coordinate
    double slack;            ///< the error of `at`'s F
    /// How far beyond X (in u, v) a root still counts as X's: a root off the
    /// rectangle by less than float resolution of the hit (where two patches
    /// share an edge each may see it a hair outside)
    double eu = 0.0, ev = 0.0;
};

struct RectCertificate {
    enum Verdict : uint8_t {
        NoRoot,     ///< G has no root in X
        Unique,     ///< exactly one root, in K
        AtMostOne,  ///< G is one-to-one on X; a root, if any, is in K
        Unknown     ///< none of these proved: split X
    };
    Verdict verdict = Unknown;
    double kc[2] = { 0, 0 }, kr[2] = { 0, 0 };  ///< K = m + kc +- kr
    double t_lo = 0, t_hi = 0;                  ///< t = d . (F - o) / |d|^2 over X
    double size = 0;                            ///< the largest half side of F's box over X
    double Y[2][2] = { { 0, 0 }, { 0, 0 } };

    /// Relative error allowed for a dot product of doubles (far above 3 ulps).
    static constexpr double Round = 1e-13;

    static RectCertificate certify(const Vec3 &o, const Vec3 &d, const Vec3 &e1, const Vec3 &e2,
                                   double inv_dd, const LocalModel &x) {
        RectCertificate c;
        const Vec3 &fu = x.at.fu, &fv = x.at.fv;
        const Vec3 w = x.at.p - o;
        const Vec3 *rows[3] = { &e1, &e2, &d };
        double gm[3], gerr[3], jm[2][2], jr[2][2], grem[2];
        for (int r = 0; r < 3; ++r) {
            const Vec3 &n = *rows[r];
            const double s = std::abs(n.x) + std::abs(n.y) + std::abs(n.z);
            const double g = dot(n, w), ju = dot(n, fu), jv = dot(n, fv);
            const double err = x.slack * s + Round * (std::abs(g) + s * (norm(w) + 1e-300));
            // |G_r - G_r(m)| over X: the linear part plus the remainder
            const Vec3 an(std::abs(n.x), std::abs(n.y), std::abs(n.z));
            const double spread = (std::abs(ju) * (x.hu + x.eu) + std::abs(jv) * (x.hv + x.ev) + dot(an, x.rem)) * (1 + Round);
            if (r < 2 && std::abs(g) > spread + err) {
                c.verdict = NoRoot;
                return c;
            }
            gm[r] = g;
            gerr[r] = err;
            if (r < 2) {
                grem[r] = dot(an, x.rem) * (1 + Round);
                jm[r][0] = ju;
                jm[r][1] = jv;
                jr[r][0] = dot(an, x.ru) * (1 + Round) + Round * s * norm(fu);
                jr[r][1] = dot(an, x.rv) * (1 + Round) + Round * s * norm(fv);
            } else {
                c.t_lo = (g - spread - err) * inv_dd;
                c.t_hi = (g + spread + err) * inv_dd;
                c.t_lo -= std::abs(c.t_lo) * Round;
                c.t_hi += std::abs(c.t_hi) * Round;
            }
        }
        for (int a = 0; a < 3; ++a)
            c.size = std::max(c.size, std::abs(fu[a]) * x.hu + std::abs(fv[a]) * x.hv + x.rem[a]);

        // Krawczyk, Y the inverse of J's middle
        const double det = jm[0][0] * jm[1][1] - jm[0][1] * jm[1][0];
        if (!(std::abs(det) > 0.0) || !std::isfinite(det)) return c;
        const double id = 1.0 / det;
        c.Y[0][0] = jm[1][1] * id;  c.Y[0][1] = -jm[0][1] * id;
        c.Y[1][0] = -jm[1][0] * id; c.Y[1][1] = jm[0][0] * id;
        double norm_a = 0.0;
        const double h[2] = { x.hu, x.hv }, he[2] = { x.hu + x.eu, x.hv + x.ev };
        for (int r = 0; r < 2; ++r) {
            const double ay0 = std::abs(c.Y[r][0]), ay1 = std::abs(c.Y[r][1]);
            // I - Y J(m) is zero up to rounding (the conditioning allowed for)
            const double cond = Round * (ay0 * (std::abs(jm[0][0]) + std::abs(jm[0][1])) +
                                         ay1 * (std::abs(jm[1][0]) + std::abs(jm[1][1])));
            double ar[2], row = 0.0;
            for (int k = 0; k < 2; ++k) {
                ar[k] = ay0 * jr[0][k] + ay1 * jr[1][k] + cond;
                row += ar[k];
            }
            norm_a = std::max(norm_a, row);
            c.kc[r] = -(c.Y[r][0] * gm[0] + c.Y[r][1] * gm[1]);
            /* The Newton step from m on the linear model, off by at most
               Y applied to the remainder: no root of G in X unless that box
               meets X (Taylor's form: half the mean-value form's width) */
            const double taylor = (ay0 * (gerr[0] + grem[0]) + ay1 * (gerr[1] + grem[1]) +
                                   Round * std::abs(c.kc[r])) * (1 + Round) + cond * h[r];
            if (std::abs(c.kc[r]) - taylor > he[r] && std::isfinite(taylor)) {
                c.verdict = NoRoot;
                return c;
            }
            // Every root in X lies within both boxes: keep the narrower
            c.kr[r] = std::min(c.kr[r], taylor);
            c.kr[r] = ((ay0 * gerr[0] + ay1 * gerr[1]) + ar[0] * x.hu + ar[1] * x.hv +
                       Round * std::abs(c.kc[r])) * (1 + Round);
            if (std::abs(c.kc[r]) - c.kr[r] > he[r] && std::isfinite(c.kr[r])) {
                c.verdict = NoRoot;  // K misses X
                return c;
            }
        }
        /* Every matrix of the interval matrix J is regular when its
           determinant's enclosure excludes 0 (for 2 x 2 exactly the set's
           range: each entry appears once); then G is one-to-one on X */
        const Interval j00(jm[0][0] - jr[0][0], jm[0][0] + jr[0][0]), j01(jm[0][1] - jr[0][1], jm[0][1] + jr[0][1]),
                       j10(jm[1][0] - jr[1][0], jm[1][0] + jr[1][0]), j11(jm[1][1] - jr[1][1], jm[1][1] + jr[1][1]);
        const Interval dj = j00 * j11 - j01 * j10;
        if (!(norm_a < 1.0) && dj.contains(0.0)) return c;
        const bool inside = std::abs(c.kc[0]) + c.kr[0] < x.hu && std::abs(c.kc[1]) + c.kr[1] < x.hv;
        c.verdict = inside ? Unique : AtMostOne;
        return c;
    }
};

} // namespace vecsurf
