/*
    root_certificate.h -- what the per-domain iteration can prove about a ray
    and a parameter rectangle X of a piece (interval Newton in Krawczyk's
    form, as Toth (1985) applies it to parametric surfaces).

    The ray o + t d is the meet of two planes with unit normals e1, e2
    perpendicular to d, so its crossings with F on X are the roots of
        G(u, v) = (e1 . (F - o), e2 . (F - o)).
    X has middle m and half sizes (hu, hv). What is known of F on X is a
    local model: F, F_u, F_v at m (fu, fv) and radii ru, rv that bound how
    far each coordinate of F_u, F_v strays from fu, fv over X, and sag +- rem
    that holds F less its linearization at m. Two sources give them
    (domain_iteration.h): signed bounds of the second derivatives over the
    piece (ru = M_uu hu + M_uv hv, and (F_uu du^2 + 2 F_uv du dv + F_vv dv^2)
    / 2 with du^2 in [0, hu^2], coordinate by coordinate: Taylor's theorem),
    or interval enclosures of F_u, F_v over X (the mean-value theorem), for
    surfaces that are not twice differentiable everywhere (abs, min, max).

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

#include "surfaces/interval.h"
#include "surfaces/surface.h"

#include <cmath>

namespace vecsurf {

/// What is known of F over a rectangle X = m +- (hu, hv).
struct LocalModel {
    double mu, mv, hu, hv;
    SurfacePoint at;         ///< F, F_u, F_v at m (or the middles of their enclosures)
    Vec3 ru, rv;             ///< the radii above, coordinate by coordinate
    /// F less its linearization at m lies in sag +- rem over X (coordinate
    /// by coordinate): where a second derivative keeps a sign, the sag of
    /// the part is on one side, and the radius is half the symmetric bound's
    Vec3 sag, rem;
    double slack;            ///< the error of `at`'s F
    /// How far beyond X (in u, v) a root still counts as X's: a root off the
    /// rectangle by less than float resolution of the hit (where two patches
    /// share an edge each may see it a hair outside)
    double eu = 0.0, ev = 0.0;
    /// Enclosures of F_uu, F_uv, F_vv over X, coordinate by coordinate (lo,
    /// hi each: six in a row), or none
    const Vec3f *second = nullptr;
};

/// Where X lies about a point p: u - p_u in [-u_lo, u_hi], v - p_v in
/// [-v_lo, v_hi] (all >= 0; a point on X's border has one of them 0).
struct Span {
    double u_lo, u_hi, v_lo, v_hi;
    static Span around(double hu, double hv) { return { hu, hu, hv, hv }; }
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

    static Vec3 abs3(const Vec3 &a) { return Vec3(std::abs(a.x), std::abs(a.y), std::abs(a.z)); }
    static double l1(const Vec3 &a) { return std::abs(a.x) + std::abs(a.y) + std::abs(a.z); }

    /**
     * The side of a tangent plane that F keeps to over X. At a point p of X
     * where F, F_u, F_v are known (e), with n = F_u x F_v there,
     * n . (F - F(p)) over X is the linear term (zero but for rounding) plus
     * half the quadratic form of n . F'' (Taylor, coordinate by coordinate),
     * which has a sign where n . F'' is definite over X (a convex or concave
     * part). A root has n . (F - o) = t n . d, so this bounds t over every
     * root in X: a ray leaving a convex part from its outer side (a spawned
     * ray, however grazing) misses it, and a ray entering it meets nothing
     * nearer than the root at p. Narrows [t_lo, t_hi]; false if X can hold
     * no root at all.
     */
    static bool tangent_plane(const Vec3 &o, const Vec3 &d, const SurfacePoint &e, const Span &x, double slack,
                              const Vec3f *second, double &t_lo, double &t_hi) {
        return plane_bound(cross(e.fu, e.fv), o, d, e, x, slack, second, t_lo, t_hi);
    }

    /// Enclosures of n . F_uu, n . F_uv, n . F_vv over X (from the
    /// coordinates' enclosures), and whether every quadratic form they allow
    /// is negative (below) or positive (above) semidefinite.
    static void curvature(const Vec3 &n, const Vec3f *second, Interval q[3], bool &below, bool &above) {
        for (int k = 0; k < 3; ++k) {
            const Vec3f &lo = second[2 * k], &hi = second[2 * k + 1];
            double top = 0.0, bottom = 0.0, mag = 0.0;
            for (int a = 0; a < 3; ++a) {
                const double x = n[a] * lo[a], y = n[a] * hi[a];
                top += std::max(x, y);
                bottom += std::min(x, y);
                mag += std::max(std::abs(x), std::abs(y));
            }
            const double err = Round * mag;
            q[k] = Interval(bottom - err, top + err);
        }
        const double b = q[1].mag();
        below = q[0].hi <= 0.0 && q[2].hi <= 0.0 && q[0].hi * q[2].hi >= b * b * (1 + Round);
        above = q[0].lo >= 0.0 && q[2].lo >= 0.0 && q[0].lo * q[2].lo >= b * b * (1 + Round);
    }

    /// The same for the planes of any normal n (its sign is free): the bound
    /// on n . (F - o) over X from the Taylor model at p bounds t.
    static bool plane_bound(Vec3 n, const Vec3 &o, const Vec3 &d, const SurfacePoint &e, const Span &x,
                            double slack, const Vec3f *second, double &t_lo, double &t_hi) {
        double nd = dot(n, d);
        if (nd < 0.0) {
            n = n * -1.0;
            nd = -nd;
        }
        const Vec3 an = abs3(n);
        const double s = l1(n);
        Interval q[3];
        bool below, above;
        curvature(n, second, q, below, above);
        const double du = std::max(x.u_lo, x.u_hi), dv = std::max(x.v_lo, x.v_hi);
        const double uu = du * du, vv = dv * dv;
        // (u - p_u) (v - p_v) over X, times the bounds of n . F_uv
        const double p_hi = std::max(x.u_lo * x.v_lo, x.u_hi * x.v_hi), p_lo = -std::max(x.u_lo * x.v_hi, x.u_hi * x.v_lo);
        const double b_hi = std::max(std::max(q[1].lo * p_lo, q[1].lo * p_hi), std::max(q[1].hi * p_lo, q[1].hi * p_hi)),
                     b_lo = std::min(std::min(q[1].lo * p_lo, q[1].lo * p_hi), std::min(q[1].hi * p_lo, q[1].hi * p_hi));
        // max and min over X of (a du^2 + 2 b du dv + c dv^2) / 2, a, b, c in q
        const double q_hi = below ? 0.0 : 0.5 * (std::max(q[0].hi, 0.0) * uu + 2.0 * b_hi + std::max(q[2].hi, 0.0) * vv);
        const double q_lo = above ? 0.0 : 0.5 * (std::min(q[0].lo, 0.0) * uu + 2.0 * b_lo + std::min(q[2].lo, 0.0) * vv);
        // The linear term over X (zero for the tangent plane but for rounding)
        const double cu = dot(n, e.fu), cv = dot(n, e.fv);
        const double lin_hi = std::max(-cu * x.u_lo, cu * x.u_hi) + std::max(-cv * x.v_lo, cv * x.v_hi),
                     lin_lo = std::min(-cu * x.u_lo, cu * x.u_hi) + std::min(-cv * x.v_lo, cv * x.v_hi);
        /* Where the form is definite the linear term is met by it: over the
           whole plane, c_u du + c_v dv + (a du^2 + 2 b du dv + c dv^2) / 2
           keeps within c_u^2 / 2A + c_v^2 / 2C of 0 for a, b, c in q, with
           |2 b du dv| <= |b| (k du^2 + dv^2 / k), A = |a| - |b| k, C = |c| -
           |b| / k at k = sqrt(|a| / |c|): a point of X off the place where
           the plane is tangent (a grazing ray's) loses only the square of
           the tilt */
        double lin_sq_hi = lin_hi, lin_sq_lo = lin_lo;
        if (below || above) {
            const double a = below ? -q[0].hi : q[0].lo, c = below ? -q[2].hi : q[2].lo, b = q[1].mag();
            const double root = std::sqrt(a * c) * (1 - Round), k = std::sqrt(a / c);
            if (root > b && c > 0.0) {
                const double A = k * (root - b), C = (root - b) / k;
                const double m = (cu * cu / A + cv * cv / C) * (0.5 + Round);
                if (below) lin_sq_hi = std::min(lin_hi, m);
                else lin_sq_lo = std::max(lin_lo, -m);
            }
        }
        const Vec3 w = e.p - o;
        const double g = dot(n, w);
        // (L1 norms: bounds of the Euclidean ones without a square root)
        const double err = slack * s + Round * (std::abs(g) + s * (l1(w) + l1(e.fu) * du + l1(e.fv) * dv) +
                                                std::abs(q_lo) + std::abs(q_hi));
        double hi = g + lin_sq_hi + q_hi + err, lo = g + lin_sq_lo + q_lo - err;
        hi += std::abs(hi) * Round;
        lo -= std::abs(lo) * Round;
        if (!(nd > 0.0)) return lo <= 0.0 && hi >= 0.0;
        const double th = hi / nd, tl = lo / nd;
        t_hi = std::min(t_hi, th + std::abs(th) * Round);
        t_lo = std::max(t_lo, tl - std::abs(tl) * Round);
        return t_lo <= t_hi;
    }

    /// The determinant of J's interval matrix (middle jm, radii jr) excludes
    /// 0: every matrix of it is regular (for 2 x 2 exactly the set's range:
    /// each entry appears once), so G is one-to-one on X (mean-value theorem).
    static bool regular(const double jm[2][2], const double jr[2][2]) {
        const Interval j00(jm[0][0] - jr[0][0], jm[0][0] + jr[0][0]), j01(jm[0][1] - jr[0][1], jm[0][1] + jr[0][1]),
                       j10(jm[1][0] - jr[1][0], jm[1][0] + jr[1][0]), j11(jm[1][1] - jr[1][1], jm[1][1] + jr[1][1]);
        return !(j00 * j11 - j01 * j10).contains(0.0);
    }

    /// The ray crosses X at most once, from F_u, F_v at m and their radii
    /// over X alone: all a caller that holds a root in X needs to know.
    static bool one_to_one(const Vec3 &e1, const Vec3 &e2, const Vec3 &fu, const Vec3 &fv, const Vec3 &ru,
                           const Vec3 &rv) {
        const Vec3 *rows[2] = { &e1, &e2 };
        const double nfu = l1(fu), nfv = l1(fv);
        double jm[2][2], jr[2][2];
        for (int r = 0; r < 2; ++r) {
            const Vec3 &n = *rows[r], an = abs3(n);
            const double s = l1(n);
            jm[r][0] = dot(n, fu);
            jm[r][1] = dot(n, fv);
            jr[r][0] = dot(an, ru) * (1 + Round) + Round * s * nfu;
            jr[r][1] = dot(an, rv) * (1 + Round) + Round * s * nfv;
        }
        return regular(jm, jr);
    }

    /**
     * A ray that starts at the surface (o near F(p), p in X) has no other
     * root in X with t in [t0, t1], whatever the part's shape (a saddle
     * too), when X is small against its curvature along the ray. With
     * Delta = (u - p_u, v - p_v) = D s (D = diag(hu, hv), rho = |s|_inf <=
     * rho_max over X) and F(x) = F(p) + J Delta + R, |R_a| <= rem_a rho^2,
     * a root o + t d = F(x) has
     *   - in the tangent plane: s = (A J D)^-1 A (w + t d - R), A = D^-1 J^+,
     *     w = o - F(p): rho <= alpha + beta t + gamma rho^2, so rho <= k (alpha
     *     + beta t) while the other branch of that quadratic lies beyond rho_max;
     *   - along the normal n: t |n . d| <= -sigma n . w + lambda rho + kappa rho^2,
     *     sigma the sign of n . d (an origin above the plane on the ray's side
     *     helps).
     * Both hold only if f(t) = nu + lambda k c + kappa k^2 c^2 - t |n . d| >= 0,
     * c = alpha + beta t: f is convex, so f(t0) < 0 and f(t1) < 0 leave no
     * root in [t0, t1]. F, F_u, F_v at p: e; rho_max, rem as above.
     */
    static bool departure(const Vec3 &o, const Vec3 &d, const SurfacePoint &e, double hu, double hv, double rho_max,
                          const Vec3 &rem, const Vec3f *second, double slack, double t0, double t1) {
        const Vec3 &fu = e.fu, &fv = e.fv;
        const double a = dot(fu, fu), b = dot(fu, fv), c = dot(fv, fv), det = a * c - b * b;
        if (!(det > 0.0) || !(hu > 0.0) || !(hv > 0.0)) return false;
        // A: rows of the left inverse (J^T J)^-1 J^T, scaled by D^-1
        const Vec3 A0 = (fu * c - fv * b) * (1.0 / (det * hu)), A1 = (fv * a - fu * b) * (1.0 / (det * hv));
        // A J D = I up to rounding: its distance from I, allowed for
        const double m00 = dot(A0, fu) * hu, m01 = dot(A0, fv) * hv, m10 = dot(A1, fu) * hu, m11 = dot(A1, fv) * hv;
        const double off = std::max(std::abs(m00 - 1.0) + std::abs(m01), std::abs(m10) + std::abs(m11 - 1.0)) + 1e-12;
        if (!(off < 0.5)) return false;
        const double grow = (1.0 + Round) / (1.0 - off);
        const Vec3 w = o - e.p, aA0 = abs3(A0), aA1 = abs3(A1);
        const double s0 = l1(A0), s1 = l1(A1);
        const double alpha = (std::max(std::abs(dot(A0, w)) + s0 * slack, std::abs(dot(A1, w)) + s1 * slack) +
                              Round * std::max(s0, s1) * norm(w)) * grow,
                     beta = std::max(std::abs(dot(A0, d)), std::abs(dot(A1, d))) * grow +
                            Round * std::max(s0, s1) * norm(d),
                     gamma = std::max(dot(aA0, rem), dot(aA1, rem)) * grow;
        // The other branch, rho >= (1 + sqrt(disc)) / (2 gamma), beyond X for every t <= t1
        const double disc = 1.0 - 4.0 * gamma * (alpha + beta * t1);
        if (!(disc > 0.0)) return false;
        const double root_disc = std::sqrt(disc) * (1 - 1e-12);
        if (!(1.0 + root_disc > 2.0 * gamma * rho_max * (1 + 1e-12))) return false;
        const double k = 2.0 / (1.0 + root_disc);
        // Along the normal
        const Vec3 n = cross(fu, fv), an = abs3(n);
        const double sn = l1(n), nd = std::abs(dot(n, d)) * (1 - Round) - Round * sn * norm(d);
        if (!(nd > 0.0)) return false;
        Interval q[3];
        bool below, above;
        curvature(n, second, q, below, above);
        const double kappa = 0.5 * (q[0].mag() * hu * hu + 2.0 * q[1].mag() * hu * hv + q[2].mag() * hv * hv) * (1 + Round) +
                             dot(an, rem) * Round;
        const double lambda = (std::abs(dot(n, fu)) * hu + std::abs(dot(n, fv)) * hv) * (1 + Round) +
                              Round * sn * (norm(fu) * hu + norm(fv) * hv);
        /* The normal component, on the side the ray goes (sigma = sign n . d):
           sigma n . w + t |n . d| = sigma n . (J Delta + R), so an origin
           above the plane on that side (as Mitsuba spawns it) counts against
           a root */
        const double nw = dot(n, w) * (dot(n, d) < 0.0 ? -1.0 : 1.0);
        const double nu = -nw + std::abs(nw) * Round + sn * slack * (1 + Round) + Round * sn * norm(w);
        auto f = [&](double t) {
            const double cc = (alpha + beta * t) * k;
            return nu + lambda * cc + kappa * cc * cc - t * nd;
        };
        const double f0 = f(t0), f1 = f(t1);
        return f0 < -Round * std::abs(t0 * nd) && f1 < -Round * std::abs(t1 * nd);
    }

    static RectCertificate certify(const Vec3 &o, const Vec3 &d, const Vec3 &e1, const Vec3 &e2,
                                   double inv_dd, const LocalModel &x) {
        RectCertificate c;
        const Vec3 &fu = x.at.fu, &fv = x.at.fv;
        const Vec3 w = x.at.p - o;
        const Vec3 *rows[3] = { &e1, &e2, &d };
        double gm[3], gerr[3], jm[2][2], jr[2][2];
        const double nw = norm(w) + 1e-300, nfu = norm(fu), nfv = norm(fv);
        for (int r = 0; r < 3; ++r) {
            const Vec3 &n = *rows[r];
            const double s = l1(n);
            const double g = dot(n, w), ju = dot(n, fu), jv = dot(n, fv), gs = g + dot(n, x.sag);
            const Vec3 an = abs3(n);
            const double err = x.slack * s + Round * (std::abs(g) + s * nw + dot(an, abs3(x.sag)));
            // G_r over X: G_r(m) and the sag, the linear part and the remainder's radius around them
            const double spread = (std::abs(ju) * (x.hu + x.eu) + std::abs(jv) * (x.hv + x.ev) + dot(an, x.rem)) * (1 + Round);
            if (r < 2 && std::abs(gs) > spread + err) {
                c.verdict = NoRoot;
                return c;
            }
            gm[r] = g;
            gerr[r] = err;
            if (r < 2) {
                jm[r][0] = ju;
                jm[r][1] = jv;
                jr[r][0] = dot(an, x.ru) * (1 + Round) + Round * s * nfu;
                jr[r][1] = dot(an, x.rv) * (1 + Round) + Round * s * nfv;
            } else {
                c.t_lo = (gs - spread - err) * inv_dd;
                c.t_hi = (gs + spread + err) * inv_dd;
                c.t_lo -= std::abs(c.t_lo) * Round;
                c.t_hi += std::abs(c.t_hi) * Round;
            }
        }
        for (int a = 0; a < 3; ++a)
            c.size = std::max(c.size, std::abs(fu[a]) * x.hu + std::abs(fv[a]) * x.hv + std::abs(x.sag[a]) + x.rem[a]);


        // Krawczyk, Y the inverse of J's middle
        const double det = jm[0][0] * jm[1][1] - jm[0][1] * jm[1][0];
        if (!(std::abs(det) > 0.0) || !std::isfinite(det)) return c;
        const double id = 1.0 / det;
        c.Y[0][0] = jm[1][1] * id;  c.Y[0][1] = -jm[0][1] * id;
        c.Y[1][0] = -jm[1][0] * id; c.Y[1][1] = jm[0][0] * id;
        /* Bounds of Y (J(X) - J(m)) and of Y applied to the remainder, with
           q_i = Y_i0 e1 + Y_i1 e2 met with F's coordinates once: tighter than
           |Y| times each row's bound where Y's entries cancel (oblique rays) */
        const double h[2] = { x.hu, x.hv }, he[2] = { x.hu + x.eu, x.hv + x.ev };
        const double s1 = l1(e1), s2 = l1(e2);
        double B[2][2], kk[2], kc[2];
        for (int r = 0; r < 2; ++r) {
            const double y0 = c.Y[r][0], y1 = c.Y[r][1], ay0 = std::abs(y0), ay1 = std::abs(y1);
            const Vec3 q = e1 * y0 + e2 * y1;
            const Vec3 aq(std::abs(q.x) + Round * (ay0 * std::abs(e1.x) + ay1 * std::abs(e2.x)),
                          std::abs(q.y) + Round * (ay0 * std::abs(e1.y) + ay1 * std::abs(e2.y)),
                          std::abs(q.z) + Round * (ay0 * std::abs(e1.z) + ay1 * std::abs(e2.z)));
            // I - Y J(m) is zero up to rounding (the conditioning allowed for),
            // and J(m) itself is rounded
            const double cond = Round * (ay0 * (std::abs(jm[0][0]) + std::abs(jm[0][1])) +
                                         ay1 * (std::abs(jm[1][0]) + std::abs(jm[1][1])));
            const double rounded = Round * (ay0 * s1 + ay1 * s2);
            B[r][0] = (dot(aq, x.ru) + rounded * nfu) * (1 + Round) + cond;
            B[r][1] = (dot(aq, x.rv) + rounded * nfv) * (1 + Round) + cond;
            kc[r] = -(y0 * gm[0] + y1 * gm[1]);
            const double gerr_y = ay0 * gerr[0] + ay1 * gerr[1];
            /* The Newton step from m on the linear model with the sag, off by
               at most Y applied to the remainder's radius: no root of G in X
               unless that box meets X (Taylor's form: half the mean-value
               form's width, or less) */
            const double tc = kc[r] - dot(q, x.sag);
            const double taylor = (gerr_y + dot(aq, x.rem) + Round * (std::abs(kc[r]) + dot(aq, abs3(x.sag)))) * (1 + Round) +
                                  cond * h[r];
            if (std::abs(tc) - taylor > he[r] && std::isfinite(taylor)) {
                c.verdict = NoRoot;
                return c;
            }
            const double krawczyk = (gerr_y + B[r][0] * x.hu + B[r][1] * x.hv + Round * std::abs(kc[r])) * (1 + Round);
            if (std::abs(kc[r]) - krawczyk > he[r] && std::isfinite(krawczyk)) {
                c.verdict = NoRoot;  // K misses X
                return c;
            }
            // Every root in X lies within both boxes: keep what they share
            double lo = std::max(kc[r] - krawczyk, tc - taylor), hi = std::min(kc[r] + krawczyk, tc + taylor);
            if (!(lo <= hi)) {
                if (std::isfinite(taylor)) {
                    c.verdict = NoRoot;
                    return c;
                }
                lo = kc[r] - krawczyk;
                hi = kc[r] + krawczyk;
            }
            c.kc[r] = 0.5 * (lo + hi);
            c.kr[r] = 0.5 * (hi - lo) * (1 + Round) + Round * std::abs(c.kc[r]);
            kk[r] = krawczyk;
        }
        /* |I - Y J| <= B entry by entry over X: every matrix of J is regular
           when B's spectral radius is below 1 (for 2 x 2: 1 - b00, 1 - b11
           and their product less b01 b10 all positive) */
        const double m00 = 1.0 - B[0][0], m11 = 1.0 - B[1][1];
        const bool contracts = m00 > 1e-9 && m11 > 1e-9 && m00 * m11 * (1 - 1e-12) > B[0][1] * B[1][0] * (1 + 1e-12);
        if (!contracts && !regular(jm, jr)) return c;
        // K itself (not the Taylor box, which bounds roots, not K's image) inside X: Brouwer
        const bool inside = std::abs(kc[0]) + kk[0] < x.hu && std::abs(kc[1]) + kk[1] < x.hv;
        c.verdict = inside ? Unique : AtMostOne;
        return c;
    }
};

} // namespace vecsurf
