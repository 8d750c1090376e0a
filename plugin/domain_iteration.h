/*
    domain_iteration.h -- the ray/surface intersection inside one domain
    (tree_traversal.h brings the ray to the domains).

    Inside a domain the surface is one or a few pieces, each with a parameter
    rectangle and a linearization at its centre. For a ray o + t d the
    iteration solves o + t d = F(u, v) as two equations in (u, v): the ray is
    the intersection of two planes with normals e1, e2 perpendicular to d, and
    Newton's method drives (e1 . (F - o), e2 . (F - o)) to zero (Kajiya's
    formulation). Seeds are points of the ray inside the piece's bounds,
    mapped to (u, v) on the piece's quadratic Taylor model: the middle first,
    then the entry or the exit when that run fails. A ray steeper than the
    piece's normal cone crosses it at most once; other rays get up to three
    roots, looking for a nearer one after each. The nearest root inside the
    domain and the ray's [0, maxt] is kept.

    All of it runs on one ray at a time, in double precision: the tasks of a
    ray packet do not fill SIMD lanes (docs/performance.md says what was
    measured).
*/

#pragma once

#include "classification_tree.h"
#include "lanes.h"

namespace vecsurf {

// Build with -DVECSURF_COUNTERS to count the work of the iteration (see
// docs/performance.md); str(shape) then prints the counts.
#if defined(VECSURF_COUNTERS)
struct Counters {
    uint64_t domains = 0, pieces = 0, newton = 0, evals = 0, hits = 0, fails = 0, packets = 0,
             lanes = 0, beyond = 0, outside = 0, nodes = 0;  ///< packets: calls, lanes: rays
};
inline Counters counters;
#define VECSURF_COUNT(x) (++vecsurf::counters.x)
#else
#define VECSURF_COUNT(x) ((void) 0)
#endif

/// A ray (T = double; the walk's boxes see it as floats).
template <typename T> struct RayT {
    Vec3T<T> o, d;
    T maxt;
};
using RayD = RayT<double>;

struct Hit {
    double t = std::numeric_limits<double>::infinity();
    double u = 0.0, v = 0.0;
    double u_unwrapped = 0.0, v_unwrapped = 0.0;  ///< as the iteration left them
    bool single = false;   ///< the ray crosses the piece at most once
    bool settled = false;  ///< no root: that crossing is known to lie outside [0, maxt]
    uint32_t domain = 0;
    bool valid() const { return t < std::numeric_limits<double>::infinity(); }
};

/// Ray against box (a Box, or a Boxf for rays in single precision): narrows
/// [tmin, tmax]; empty if tmin > tmax afterwards.
template <typename T, typename B>
VECSURF_INLINE void clip_box(const RayT<T> &r, const Vec3T<T> &inv_d, const B &b, T &tmin, T &tmax) {
    for (int a = 0; a < 3; ++a) {
        T inv = inv_d[a];
        T t0 = (b.lo[a] - r.o[a]) * inv, t1 = (b.hi[a] - r.o[a]) * inv;
        LaneMask<T> flip = inv < 0.0;
        T near = select(flip, t1, t0), far = select(flip, t0, t1);
        // NaN (origin on a face of a zero direction component) keeps the interval
        tmin = select(near > tmin, near, tmin);
        tmax = select(far < tmax, far, tmax);
    }
}

/**
 * The coordinates Newton runs in on a piece: (u, v) themselves, or, on a
 * piece that reaches an edge collapsed to a point P (a pole, an apex, a
 * patch's degenerate row), Cartesian coordinates about P: (x, y) = rho (cos
 * phi, sin phi), rho the distance from the edge in the parameter that leaves
 * it, phi the other parameter scaled to the angle it sweeps around P and
 * measured from the piece's centre. A straight line of P's tangent plane
 * through P is a curve in (u, v) that turns back at the edge, where Newton's
 * steps cannot follow it; in (x, y) it is nearly straight.
 */
struct Chart {
    using Math = ScalarMath;
    bool polar = false;
    double ulo, uhi, vlo, vhi;            ///< (u, v) charts: the range of the iteration
    // Polar charts: radial parameter = edge + sign rho, angle phi = scale (a - a0) - phi_c
    bool radial_is_v = true, wraps = false;
    double edge = 0, sign = 1, a0 = 0, scale = 1, phi_c = 0, rho_max = 0, a_lo = 0, a_hi = 0;

    VECSURF_INLINE void to_param(const double &x, const double &y, double &u, double &v) const {
        if (!polar) { u = x; v = y; return; }
        double rho = std::sqrt(x * x + y * y), a = a0 + (phi_c + Math::atan2(y, x)) * (1.0 / scale),
          r = edge + sign * rho;
        u = radial_is_v ? a : r;
        v = radial_is_v ? r : a;
    }
    VECSURF_INLINE void from_param(const double &u, const double &v, double &x, double &y) const {
        if (!polar) { x = u; y = v; return; }
        const double &a = radial_is_v ? u : v, &r = radial_is_v ? v : u;
        double rho = sign * (r - edge), phi = scale * (a - a0) - phi_c, sn, cs;
        Math::sincos(phi, sn, cs);
        x = rho * cs;
        y = rho * sn;
    }
    /// F_x, F_y from F_u, F_v at (x, y).
    VECSURF_INLINE void tangents(const double &x, const double &y, const Vec3 &fu, const Vec3 &fv,
                                 Vec3 &fx, Vec3 &fy) const {
        if (!polar) { fx = fu; fy = fv; return; }
        const Vec3 &fa = radial_is_v ? fu : fv, &fr = radial_is_v ? fv : fu;
        double rho2 = x * x + y * y, rho = std::sqrt(rho2);
        // At P itself the directions are those a hair away along phi = phi_c
        bool at_pole = !(rho > 0.0);
        double ix = select(at_pole, double(1.0), x / rho), iy = select(at_pole, double(0.0), y / rho);
        double inv = select(at_pole, double(0.0), 1.0 / (rho * scale));
        fx = fr * (sign * ix) - fa * (iy * inv);
        fy = fr * (sign * iy) + fa * (ix * inv);
    }
    /// (x, y) into the range of the iteration.
    VECSURF_INLINE void clamp(double &x, double &y) const {
        if (!polar) {
            x = select(x < ulo, ulo, select(x > uhi, uhi, x));
            y = select(y < vlo, vlo, select(y > vhi, vhi, y));
            return;
        }
        double rho = std::sqrt(x * x + y * y);
        double k = select(rho > rho_max, rho_max / rho, double(1.0));
        x = x * k;
        y = y * k;
        if (wraps) return;
        double phi = phi_c + Math::atan2(y, x), lo = scale * (a_lo - a0), hi = scale * (a_hi - a0);
        bool out = phi < lo || phi > hi;
        if (!(out)) return;
        double sn, cs;
        Math::sincos(select(phi < lo, lo, hi) - phi_c, sn, cs);
        double r = rho * k;
        x = select(out, r * cs, x);
        y = select(out, r * sn, y);
    }
};

class DomainIteration {
public:
    static constexpr int MaxNewtonSteps = 12;

    DomainIteration(const std::vector<Surface> &s, const Tree &tree) : m_s(s), m_tree(tree) { }

    /// A ray with what every piece it meets reads: 1 / d and the two planes
    /// through it (built once per ray, when it first reaches a piece).
    struct PreparedRay {
        RayD ray;
        Vec3 inv_d;
        Vec3 e1, e2;        ///< unit vectors perpendicular to d
        double len_d;       ///< |d|
        double inv_dd;      ///< 1 / |d|^2
        double separation;  ///< two roots closer than this along the ray are one
        double origin_zone; ///< a root nearer than this along the ray is the origin's own surface
    };

    PreparedRay prepare(const RayD &r) const {
        PreparedRay p;
        p.ray = r;
        p.inv_d = Vec3(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
        p.len_d = norm(r.d);
        // Frisvad / Duff et al.'s basis around d
        double inv_len = 1.0 / p.len_d;
        p.inv_dd = inv_len * inv_len;
        Vec3 n = r.d * inv_len;
        double sign = n.z < 0.0 ? -1.0 : 1.0;
        double a = -1.0 / (sign + n.z), b = n.x * n.y * a;
        p.e1 = Vec3(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x);
        p.e2 = Vec3(b, sign + n.y * n.y * a, -n.y);
        p.separation = 1e-7 * m_tree.scale * inv_len;
        // Mitsuba spawns rays 1e-6 to 1e-4 (relative) off the surface they leave
        p.origin_zone = 1e-4 * m_tree.scale * inv_len;
        return p;
    }

    /// The per-domain iteration on one piece of the domain's L_surf: the
    /// nearest root of o + t d = F(u, v) on piece `pc`, inside `box` (the
    /// domain's box grown by the margin), t in [0, maxt]. A domain's nearest
    /// root is the nearest over its pieces (the walk visits each;
    /// tree_traversal.h). With `any_hit` (shadow rays) the first root found.
    Hit intersect_piece(const PreparedRay &pr, const Piece &pc, const Box &box,
                        bool any_hit = false) const {
        const RayD &ray = pr.ray;
        Hit h;
        VECSURF_COUNT(domains);
        // Cull by the piece's bounds met with the box; seed on the ray's
        // stretch in the same grown by the margin (a grazing ray's roots may
        // lie just outside the stretch through the tight bounds, where Newton
        // is poorly posed)
        double ta = 0.0, tb = ray.maxt;
        clip_box(ray, pr.inv_d, box, ta, tb);
        double pa = ta, pb = tb;
        clip_box(ray, pr.inv_d, pc.aabb, pa, pb);
        if (!(pa <= pb) || !clip_slab(ray, pc, pa, pb)) return h;
        pa = ta;
        pb = tb;
        clip_box(ray, pr.inv_d, Box(pc.aabb).expanded(m_tree.margin), pa, pb);
        clip_slab(ray, pc, pa, pb, m_tree.margin);
        VECSURF_COUNT(pieces);

        Model model(pr, pc);
        /* A ray steeper than the piece's normal cone crosses it at most once
           (the piece is a graph over the plane of n0): a root found outside
           the ray's range or the domain settles the piece. Only rays within
           the cone of tangency need more seeds. */
        const bool single = std::abs(dot(ray.d, pc.n0)) > pc.sin_spread * pr.len_d;
        const double patience = single ? 2.0 : 4.0;
        h.single = single;
        Outcome st = newton(pr, pc, model.seed(ray, pc, 0.5 * (pa + pb)), box, h, patience, single);
        for (double ts : { pa, pb }) {
            if (st.hit || (st.elsewhere && single)) break;
            st = newton(pr, pc, model.seed(ray, pc, ts), box, h, patience, single);
        }
        h.settled = st.settled && !st.hit;
        if (pc.singular && !single) {
            // A grazing ray that none of the seeds on it reached, on a piece
            // around a singular point (where the model is poor and Newton's
            // basins are small): seeds spread over the piece
            for (int k = 0; k < 9 && !st.hit; ++k) {
                double su = (0.5 + k % 3) / 3.0, sv = (0.5 + k / 3) / 3.0;
                st.hit = newton(pr, pc, { pc.u0 + su * (pc.u1 - pc.u0), pc.v0 + sv * (pc.v1 - pc.v0) },
                                box, h, patience, false).hit;
            }
        }
        if (!any_hit && st.hit && !single && h.t > pa + pr.separation) {
            // The ray is within the piece's normal cone of tangency, so it may
            // cross the piece again before the root found: look from the entry
            // and from halfway to that root. Seeds are projected through the
            // tangent plane at the root found: the model would send a seed
            // between two close roots to either of them.
            const double t1 = h.t;
            SurfacePoint at = m_s[pc.surface].eval(h.u_unwrapped, h.v_unwrapped);
            for (double ts : { pa, 0.5 * (pa + t1) }) {
                Hit h2;
                bool found = newton(pr, pc, project(at, h, ray.o + ray.d * ts, pc), box, h2,
                                    patience, false).hit;
                if (found && h2.t < t1 - pr.separation) {
                    h = h2;
                    break;
                }
            }
        }
        return h;
    }

private:
    /// The ray's interval inside the slab h0 - grow <= n0 . x <= h1 + grow of
    /// the piece (a piece without a mean normal has n0 = 0 and h0 < 0 < h1:
    /// every ray is inside).
    static bool clip_slab(const RayD &r, const Piece &pc, double &pa, double &pb, double grow = 0) {
        double ho = dot(r.o, pc.n0), hd = dot(r.d, pc.n0);
        double h0 = pc.h0 - grow, h1 = pc.h1 + grow;
        if (hd == 0.0) return ho >= h0 && ho <= h1;
        double inv_hd = 1.0 / hd, t0 = (h0 - ho) * inv_hd, t1 = (h1 - ho) * inv_hd;
        pa = std::max(pa, std::min(t0, t1));
        pb = std::min(pb, std::max(t0, t1));
        return pa <= pb;
    }

    /// The piece's quadratic Taylor model in the ray's frame: the seeds are
    /// found on it (cheap: no formula involved), then polished on the formula.
    struct Model {
        double a0[2], au[2], av[2], auu[2], auv[2], avv[2];
        double gram_a, gram_b, gram_d, gram_det;  // [F_u F_v]^T [F_u F_v] at the centre

        Model(const PreparedRay &r, const Piece &pc) {
            gram_a = dot(pc.fu, pc.fu);
            gram_b = dot(pc.fu, pc.fv);
            gram_d = dot(pc.fv, pc.fv);
            gram_det = gram_a * gram_d - gram_b * gram_b;
            Vec3 w = pc.pc - r.ray.o;
            const Vec3 *e[2] = { &r.e1, &r.e2 };
            for (int k = 0; k < 2; ++k) {
                a0[k] = dot(*e[k], w);
                au[k] = dot(*e[k], pc.fu);
                av[k] = dot(*e[k], pc.fv);
                auu[k] = dot(*e[k], pc.fuu);
                auv[k] = dot(*e[k], pc.fuv);
                avv[k] = dot(*e[k], pc.fvv);
            }
        }

        /// Map the ray point at t to (u, v) through the linearization, then
        /// take three Newton steps on the model.
        std::pair<double, double> seed(const RayD &r, const Piece &pc, double t) const {
            Vec3 q = r.o + r.d * t - pc.pc;
            double x = dot(q, pc.fu), y = dot(q, pc.fv), du = 0.0, dv = 0.0;
            if (std::abs(gram_det) > 0.0) {
                du = (gram_d * x - gram_b * y) / gram_det;
                dv = (gram_a * y - gram_b * x) / gram_det;
            }
            double hu = pc.u1 - pc.u0, hv = pc.v1 - pc.v0;
            for (int it = 0; it < 3; ++it) {
                double g[2], ju[2], jv[2];
                for (int k = 0; k < 2; ++k) {
                    g[k] = a0[k] + au[k] * du + av[k] * dv +
                           0.5 * (auu[k] * du * du + avv[k] * dv * dv) + auv[k] * du * dv;
                    ju[k] = au[k] + auu[k] * du + auv[k] * dv;
                    jv[k] = av[k] + auv[k] * du + avv[k] * dv;
                }
                double det = ju[0] * jv[1] - jv[0] * ju[1];
                if (!(std::abs(det) > 0.0)) break;
                double inv_det = 1.0 / det;
                du = clamp(du - (jv[1] * g[0] - jv[0] * g[1]) * inv_det, -hu, hu);
                dv = clamp(dv - (ju[0] * g[1] - ju[1] * g[0]) * inv_det, -hv, hv);
            }
            return { clamp(pc.cu + du, pc.u0, pc.u1), clamp(pc.cv + dv, pc.v0, pc.v1) };
        }
    };

    /// (u, v) of the point nearest to P on the tangent plane at a root.
    static std::pair<double, double> project(const SurfacePoint &at, const Hit &h, const Vec3 &P,
                                             const Piece &pc) {
        double a = dot(at.fu, at.fu), b = dot(at.fu, at.fv), d = dot(at.fv, at.fv);
        double det = a * d - b * b;
        if (!(std::abs(det) > 0.0)) return { h.u_unwrapped, h.v_unwrapped };
        Vec3 q = P - at.p;
        double x = dot(at.fu, q), y = dot(at.fv, q);
        double du = (d * x - b * y) / det, dv = (a * y - b * x) / det;
        return { clamp(h.u_unwrapped + du, pc.u0, pc.u1), clamp(h.v_unwrapped + dv, pc.v0, pc.v1) };
    }

    static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

    /// The outcome of one Newton run: a root in the domain and in [0, maxt]
    /// (hit), a root outside them (elsewhere), or neither (no root from this
    /// seed); settled: `unique`, and its root lies outside [0, maxt].
    struct Outcome {
        bool hit = false, elsewhere = false, settled = false;
    };

    /// p in the box grown by `grow`.
    static bool contains(const Box &b, const Vec3 &p, double grow) {
        return p.x >= b.lo.x - grow && p.x <= b.hi.x + grow && p.y >= b.lo.y - grow &&
               p.y <= b.hi.y + grow && p.z >= b.lo.z - grow && p.z <= b.hi.z + grow;
    }

    /// The chart of piece pc: the iteration may leave its rectangle by half its
    /// size (within the ranges of a parameter that does not wrap); around a
    /// collapsed edge it may go all around the point.
    static Chart chart_of(const Piece &pc, const Surface &S, bool polar) {
        Chart c;
        double su = 0.5 * (pc.u1 - pc.u0), sv = 0.5 * (pc.v1 - pc.v0);
        c.ulo = pc.u0 - su; c.uhi = pc.u1 + su; c.vlo = pc.v0 - sv; c.vhi = pc.v1 + sv;
        if (!S.wrap_u) { c.ulo = std::max(c.ulo, S.u_min); c.uhi = std::min(c.uhi, S.u_max); }
        if (!S.wrap_v) { c.vlo = std::max(c.vlo, S.v_min); c.vhi = std::min(c.vhi, S.v_max); }
        if (!polar) return c;
        const int k = pc.pole;
        c.polar = true;
        c.radial_is_v = k >= Surface::VMin;
        const double ends[4] = { S.u_min, S.u_max, S.v_min, S.v_max };
        c.edge = ends[k];
        c.sign = k % 2 == 0 ? 1.0 : -1.0;
        c.a_lo = c.radial_is_v ? S.u_min : S.v_min;
        c.a_hi = c.radial_is_v ? S.u_max : S.v_max;
        c.wraps = c.radial_is_v ? S.wrap_u : S.wrap_v;
        c.a0 = c.a_lo;
        c.scale = S.sweep[k] / (c.a_hi - c.a_lo);
        c.phi_c = c.scale * ((c.radial_is_v ? pc.cu : pc.cv) - c.a0);
        // The far side of the rectangle grown by half, within the range
        double far = c.radial_is_v ? (k == Surface::VMin ? c.vhi : c.vlo)
                                   : (k == Surface::UMin ? c.uhi : c.ulo);
        c.rho_max = c.sign * (far - c.edge);
        return c;
    }

    /// Newton from one seed; writes `out` where it hits. `patience`: how many
    /// steps in a row may fail to lower the residual. `unique`: the ray
    /// crosses the piece at most once, so a root predicted to lie outside
    /// [0, maxt] or the domain settles the run early.
    Outcome newton(const PreparedRay &pr, const Piece &pc, std::pair<double, double> uv0,
                   const Box &box, Hit &out, double patience, bool unique) const {
        const Surface &S = m_s[pc.surface];
        Outcome st = run(pr, pc, chart_of(pc, S, false), uv0, box, out, patience, unique);
        if (pc.pole == NoPole || st.hit || st.elsewhere) return st;
        /* On a piece that reaches a collapsed edge, a run that found nothing may
           have been stopped by the edge itself, the root lying across the
           point: the same seed again, in Cartesian coordinates about it, and
           polished in (u, v) from where it ended: only that root counts (at an
           apex the polar chart is not smooth, and its linearization cannot be
           trusted) */
        Hit across = out;
        if (!run(pr, pc, chart_of(pc, S, true), uv0, box, across, patience, unique).hit) return st;
        return run(pr, pc, chart_of(pc, S, false), { across.u_unwrapped, across.v_unwrapped }, box,
                   out, patience, unique);
    }

    /// One run of Newton's method in `chart`.
    Outcome run(const PreparedRay &pr, const Piece &pc, const Chart &chart,
                std::pair<double, double> uv0, const Box &box, Hit &out, double patience,
                bool unique) const {
        const RayD &r = pr.ray;
        VECSURF_COUNT(newton);
        const Surface &S = m_s[pc.surface];
        double u = uv0.first, v = uv0.second, x, y;
        chart.from_param(u, v, x, y);

        const double quadratic = 1e-5 * m_tree.scale;
        Vec3 p;                 // the last point evaluated (or its linearization)
        double ue = u, ve = v;  // where p was evaluated
        double g = 0.0, g_best = std::numeric_limits<double>::infinity(), worse = 0.0;
        double t_last = std::numeric_limits<double>::quiet_NaN(), dt_last = t_last;
        int linear_steps = 0;  // steps in a row that closed in on a tangency linearly
        bool converged = false, elsewhere = false, diverged = false, settled = false;
        for (int it = 0; it < MaxNewtonSteps; ++it) {
            VECSURF_COUNT(evals);
            chart.to_param(x, y, u, v);
            SurfacePoint e = S.eval(u, v);
            Vec3 fx, fy;
            chart.tangents(x, y, e.fu, e.fv, fx, fy);
            p = e.p;
            ue = u;
            ve = v;
            Vec3 w = e.p - r.o;
            double g1 = dot(pr.e1, w), g2 = dot(pr.e2, w);
            g = std::sqrt(g1 * g1 + g2 * g2);
            // A miss: the residual stops falling (Newton converges monotonically
            // near a root; away from one it wanders). A fall of less than a
            // tenth is no progress: a ray passing a hair off the surface has
            // the residual hover at that distance
            bool stalled = !(g < 0.9 * g_best);
            if (!stalled) {
                g_best = g;
                worse = 0.0;
            } else {
                g_best = std::min(g_best, g);
                if (++worse >= patience) break;
            }
            double j11 = dot(pr.e1, fx), j12 = dot(pr.e1, fy), j21 = dot(pr.e2, fx),
                   j22 = dot(pr.e2, fy);
            double det = j11 * j22 - j12 * j21;
            if (!(std::abs(det) > 0.0)) break;
            double inv_det = 1.0 / det;
            double dx = (j12 * g2 - j22 * g1) * inv_det, dy = (j21 * g1 - j11 * g2) * inv_det;
            double step = std::abs(dx) * norm(fx) + std::abs(dy) * norm(fy);
            // Stalled at a near tangency: the residual no longer falls while
            // the Jacobian, nearly singular, asks for steps far larger than
            // it: the ray passes a hair off the surface here
            if (stalled && step > 100.0 * g) break;
            double nx = x + dx, ny = y + dy;
            chart.clamp(nx, ny);
            bool free = nx == x + dx && ny == y + dy;
            if (step <= quadratic && free) {
                // In Newton's quadratic regime the error after this step is
                // about step^2 / scale: take it, and F by its linearization
                chart.to_param(nx, ny, ue, ve);
                p = e.p + fx * dx + fy * dy;
                converged = true;
                break;
            }
            if (unique && free) {
                /* Where the root will be: after this step Newton's error is at
                   most about kappa step^2 (kappa bounds the piece's curvature;
                   a factor 16 for safety). A root that is surely behind the
                   origin (a ray spawned from the surface), beyond maxt, or
                   outside the domain needs no more steps. */
                double err = 16.0 * pc.kappa * step * step + 1e-7 * m_tree.scale;
                Vec3 p1 = e.p + fx * dx + fy * dy;
                double t1 = dot(p1 - r.o, r.d) * pr.inv_dd, tol = err / pr.len_d;
                bool off_ray = t1 < -tol || t1 > r.maxt + tol;
                if (err < 0.5 * step && (off_ray || !contains(box, p1, err))) {
                    VECSURF_COUNT(beyond);
                    elsewhere = true;
                    settled = off_ray;
                    break;
                }
            }
            if (!unique) {
                /* Within the cone of tangency Newton may close in on a tangency
                   only linearly (the Jacobian turns singular there), about
                   halving its error per step: a ray spawned from the surface
                   in a grazing direction, or one passing a hair off it. Where
                   the root it closes in on (extrapolated from three such
                   unclamped steps in a row) lies at the ray's origin or
                   behind it, no root in range follows: stop. */
                double t1 = dot(e.p + fx * dx + fy * dy - r.o, r.d) * pr.inv_dd;
                double dt = t1 - t_last, ratio = dt / dt_last;
                bool linear = free && ratio >= 0.25 && ratio <= 0.75;
                linear_steps = linear ? linear_steps + 1 : 0;
                if (linear_steps >= 2 && t1 + dt * ratio / (1.0 - ratio) < pr.origin_zone) {
                    VECSURF_COUNT(beyond);
                    break;
                }
                dt_last = dt;
                t_last = t1;
            }
            if (nx == x && ny == y) break;  // pinned at the border, no progress
            x = nx;
            y = ny;
            if (!(std::isfinite(x) && std::isfinite(y))) {
                diverged = true;
                break;
            }
        }
        Outcome o;
        o.elsewhere = elsewhere;
        o.settled = settled;
        // Not converged: accept the last evaluated point only if it lies on the
        // ray to float precision (a root found while the step stayed large)
        if (elsewhere || diverged) return o;
        if (!converged && !(g <= 1e-7 * m_tree.scale)) {
            VECSURF_COUNT(fails);
            return o;
        }
        double t = dot(p - r.o, r.d) * pr.inv_dd;
        bool in_range = t >= 0.0 && t <= r.maxt, in_box = contains(box, p, 0.0);
        if (!in_range) VECSURF_COUNT(beyond);
        else if (!in_box) VECSURF_COUNT(outside);
        o.elsewhere = !(in_range && in_box);
        o.settled = unique && !in_range;
        if (o.elsewhere) return o;
        VECSURF_COUNT(hits);
        o.hit = true;
        out.t = t;
        out.u_unwrapped = ue;
        out.v_unwrapped = ve;
        out.u = Surface::wrap(ue, S.wrap_u, S.u_min, S.u_max);
        out.v = Surface::wrap(ve, S.wrap_v, S.v_min, S.v_max);
        return o;
    }

    const std::vector<Surface> &m_s;
    const Tree &m_tree;
};

} // namespace vecsurf
