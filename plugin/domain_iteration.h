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

    All of it is written once over a lane type (lanes.h): one ray on one
    piece in double, or four (ray, piece) pairs side by side, each branch a
    mask. The pieces of a group may differ (PieceT holds each lane's); their
    surface is the same.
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
    uint64_t groups = 0, piece_groups = 0, newton_groups = 0, eval_groups = 0;  ///< side-by-side runs
};
inline Counters counters;
#define VECSURF_COUNT(x) (++vecsurf::counters.x)
#define VECSURF_COUNT_LANES(x, mask) (vecsurf::counters.x += vecsurf::lanes_count(mask))
#else
#define VECSURF_COUNT(x) ((void) 0)
#define VECSURF_COUNT_LANES(x, mask) ((void) 0)
#endif

/// A ray, or a packet of rays (T a dr::Packet<double, W>).
template <typename T> struct RayT {
    Vec3T<T> o, d;
    T maxt;
};
using RayD = RayT<double>;

template <typename T> struct HitT {
    T t = T(std::numeric_limits<double>::infinity());
    T u = T(0.0), v = T(0.0);
    T u_unwrapped = T(0.0), v_unwrapped = T(0.0);  ///< as the iteration left them
    LaneMask<T> single = false;  ///< the ray crosses the piece at most once
    LaneMask<T> settled = false; ///< no root: that crossing is known to lie outside [0, maxt]
    uint32_t domain = 0;
    LaneMask<T> valid() const { return t < std::numeric_limits<double>::infinity(); }
};
using Hit = HitT<double>;

template <typename M, typename T> VECSURF_INLINE HitT<T> select(const M &m, const HitT<T> &a, const HitT<T> &b) {
    HitT<T> r;
    r.t = select(m, a.t, b.t);
    r.u = select(m, a.u, b.u);
    r.v = select(m, a.v, b.v);
    r.u_unwrapped = select(m, a.u_unwrapped, b.u_unwrapped);
    r.v_unwrapped = select(m, a.v_unwrapped, b.v_unwrapped);
    r.single = select(m, a.single, b.single);
    r.settled = select(m, a.settled, b.settled);
    r.domain = a.domain;
    return r;
}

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

/// A box per lane.
template <typename T> struct BoxT {
    Vec3T<T> lo, hi;
    BoxT() = default;
    explicit BoxT(const Box &b) : lo(Vec3T<T>(b.lo)), hi(Vec3T<T>(b.hi)) { }
    BoxT expanded(double m) const {
        return { lo - Vec3T<T>(T(m), T(m), T(m)), hi + Vec3T<T>(T(m), T(m), T(m)) };
    }
    BoxT(const Vec3T<T> &lo, const Vec3T<T> &hi) : lo(lo), hi(hi) { }
};

/// One value per lane, read from scalars: f(k) for lane k.
template <typename T, typename F> VECSURF_INLINE T lanes_from(const F &f) {
    if constexpr (std::is_same_v<T, double>) {
        return f(0);
    } else {
        alignas(64) double tmp[dr::size_v<T>];
        for (size_t k = 0; k < dr::size_v<T>; ++k) tmp[k] = f(k);
        return dr::load_aligned<T>(tmp);
    }
}
template <typename T, typename F> VECSURF_INLINE Vec3T<T> lanes_from3(const F &f) {
    return { lanes_from<T>([&](size_t k) { return (double) f(k).x; }),
             lanes_from<T>([&](size_t k) { return (double) f(k).y; }),
             lanes_from<T>([&](size_t k) { return (double) f(k).z; }) };
}

/// What the iteration reads of a piece (classification_tree.h), one per lane.
template <typename T> struct PieceT {
    uint32_t surface;            ///< the same in every lane
    uint8_t pole;                ///< likewise (Piece::pole)
    T u0, u1, v0, v1, cu, cv;
    Vec3T<T> pc, fu, fv, fuu, fuv, fvv, n0;
    T sin_spread, kappa, h0, h1;
    LaneMask<T> singular;
    BoxT<T> aabb;

    /// Lane k holds *p[k] (all of one surface).
    explicit PieceT(const Piece *const *p) {
        surface = p[0]->surface;
        pole = p[0]->pole;
        auto f = [&](double Piece::*m) { return lanes_from<T>([&](size_t k) { return p[k]->*m; }); };
        auto g = [&](float Piece::*m) { return lanes_from<T>([&](size_t k) { return (double) (p[k]->*m); }); };
        u0 = f(&Piece::u0); u1 = f(&Piece::u1); v0 = f(&Piece::v0); v1 = f(&Piece::v1);
        cu = f(&Piece::cu); cv = f(&Piece::cv);
        pc = lanes_from3<T>([&](size_t k) { return p[k]->pc; });
        fu = lanes_from3<T>([&](size_t k) { return p[k]->fu; });
        fv = lanes_from3<T>([&](size_t k) { return p[k]->fv; });
        fuu = lanes_from3<T>([&](size_t k) { return p[k]->fuu; });
        fuv = lanes_from3<T>([&](size_t k) { return p[k]->fuv; });
        fvv = lanes_from3<T>([&](size_t k) { return p[k]->fvv; });
        n0 = lanes_from3<T>([&](size_t k) { return p[k]->n0; });
        sin_spread = g(&Piece::sin_spread); kappa = g(&Piece::kappa);
        h0 = g(&Piece::h0); h1 = g(&Piece::h1);
        singular = lanes_from<T>([&](size_t k) { return p[k]->singular ? 1.0 : 0.0; }) != 0.0;
        aabb.lo = lanes_from3<T>([&](size_t k) { return Box(p[k]->aabb).lo; });
        aabb.hi = lanes_from3<T>([&](size_t k) { return Box(p[k]->aabb).hi; });
    }
};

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
template <typename T> struct Chart {
    using Math = typename LaneMathOf<T>::type;
    bool polar = false;
    T ulo, uhi, vlo, vhi;            ///< (u, v) charts: the range of the iteration
    // Polar charts: radial parameter = edge + sign rho, angle phi = scale (a - a0) - phi_c
    bool radial_is_v = true, wraps = false;
    double edge = 0, sign = 1, a0 = 0, scale = 1, phi_c = 0, rho_max = 0, a_lo = 0, a_hi = 0;

    VECSURF_INLINE void to_param(const T &x, const T &y, T &u, T &v) const {
        if (!polar) { u = x; v = y; return; }
        T rho = lane_sqrt(x * x + y * y), a = a0 + (phi_c + Math::atan2(y, x)) * (1.0 / scale),
          r = edge + sign * rho;
        u = radial_is_v ? a : r;
        v = radial_is_v ? r : a;
    }
    VECSURF_INLINE void from_param(const T &u, const T &v, T &x, T &y) const {
        if (!polar) { x = u; y = v; return; }
        const T &a = radial_is_v ? u : v, &r = radial_is_v ? v : u;
        T rho = sign * (r - edge), phi = scale * (a - a0) - phi_c, sn, cs;
        Math::sincos(phi, sn, cs);
        x = rho * cs;
        y = rho * sn;
    }
    /// F_x, F_y from F_u, F_v at (x, y).
    VECSURF_INLINE void tangents(const T &x, const T &y, const Vec3T<T> &fu, const Vec3T<T> &fv,
                                 Vec3T<T> &fx, Vec3T<T> &fy) const {
        if (!polar) { fx = fu; fy = fv; return; }
        const Vec3T<T> &fa = radial_is_v ? fu : fv, &fr = radial_is_v ? fv : fu;
        T rho2 = x * x + y * y, rho = lane_sqrt(rho2);
        // At P itself the directions are those a hair away along phi = phi_c
        LaneMask<T> at_pole = !(rho > 0.0);
        T ix = select(at_pole, T(1.0), x / rho), iy = select(at_pole, T(0.0), y / rho);
        T inv = select(at_pole, T(0.0), 1.0 / (rho * scale));
        fx = fr * (sign * ix) - fa * (iy * inv);
        fy = fr * (sign * iy) + fa * (ix * inv);
    }
    /// (x, y) into the range of the iteration.
    VECSURF_INLINE void clamp(T &x, T &y) const {
        if (!polar) {
            x = select(x < ulo, ulo, select(x > uhi, uhi, x));
            y = select(y < vlo, vlo, select(y > vhi, vhi, y));
            return;
        }
        T rho = lane_sqrt(x * x + y * y);
        T k = select(rho > rho_max, rho_max / rho, T(1.0));
        x = x * k;
        y = y * k;
        if (wraps) return;
        T phi = phi_c + Math::atan2(y, x), lo = scale * (a_lo - a0), hi = scale * (a_hi - a0);
        LaneMask<T> out = phi < lo || phi > hi;
        if (lanes_none(out)) return;
        T sn, cs;
        Math::sincos(select(phi < lo, lo, hi) - phi_c, sn, cs);
        T r = rho * k;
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
    template <typename T> struct PreparedRay {
        RayT<T> ray;
        Vec3T<T> inv_d;
        Vec3T<T> e1, e2;   ///< unit vectors perpendicular to d
        T len_d;           ///< |d|
        T inv_dd;          ///< 1 / |d|^2
        T separation;      ///< two roots closer than this along the ray are one

        PreparedRay(const RayT<T> &r, double scale) : ray(r) {
            inv_d = Vec3T<T>(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z);
            len_d = norm(r.d);
            // Frisvad / Duff et al.'s basis around d
            T inv_len = 1.0 / len_d;
            inv_dd = inv_len * inv_len;
            Vec3T<T> n = r.d * inv_len;
            T sign = select(n.z < 0.0, T(-1.0), T(1.0));
            T a = -1.0 / (sign + n.z), b = n.x * n.y * a;
            e1 = Vec3T<T>(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x);
            e2 = Vec3T<T>(b, sign + n.y * n.y * a, -n.y);
            separation = 1e-7 * scale * inv_len;
        }
    };

    template <typename T> PreparedRay<T> prepare(const RayT<T> &ray) const {
        return PreparedRay<T>(ray, m_tree.scale);
    }

    /// The per-domain iteration on one piece of the domain's L_surf: the
    /// nearest root of o + t d = F(u, v) on piece `pc`, inside `box` (the
    /// domain's box grown by the margin), t in [0, maxt]; for one ray
    /// (T = double) or for the lanes set in `live`. A domain's nearest root is
    /// the nearest over its pieces (the walk visits each; tree_traversal.h).
    /// With `any_hit` (shadow rays) the first root found is returned.
    template <typename T>
    HitT<T> intersect_piece(const PreparedRay<T> &pr, const PieceT<T> &pc, const BoxT<T> &box,
                            bool any_hit = false, LaneMask<T> live = true) const {
        using M = LaneMask<T>;
        const RayT<T> &ray = pr.ray;
        HitT<T> h;
        VECSURF_COUNT_LANES(domains, live);
        VECSURF_COUNT(groups);
        // Cull by the piece's bounds met with the box; seed on the ray's
        // stretch in the same grown by the margin (a grazing ray's roots may
        // lie just outside the stretch through the tight bounds, where Newton
        // is poorly posed)
        T ta = T(0.0), tb = ray.maxt;
        clip_box(ray, pr.inv_d, box, ta, tb);
        T pa = ta, pb = tb;
        clip_box(ray, pr.inv_d, pc.aabb, pa, pb);
        M m = live && pa <= pb;
        if (lanes_any(m)) m = m && clip_slab(ray, pc, pa, pb);
        if (lanes_none(m)) return h;
        pa = ta;
        pb = tb;
        clip_box(ray, pr.inv_d, pc.aabb.expanded(m_tree.margin), pa, pb);
        clip_slab(ray, pc, pa, pb, m_tree.margin);
        VECSURF_COUNT_LANES(pieces, m);
        VECSURF_COUNT(piece_groups);

        Model<T> model(pr, pc);
        /* A ray steeper than the piece's normal cone crosses it at most once
           (the piece is a graph over the plane of n0): a root found outside
           the ray's range or the domain settles the piece. Only rays within
           the cone of tangency need more seeds. */
        M single = lane_abs(dot(ray.d, pc.n0)) > pc.sin_spread * pr.len_d;
        h.single = single;
        T patience = select(single, T(2.0), T(4.0));
        Outcome<T> st = newton(pr, pc, model.seed(ray, pc, 0.5 * (pa + pb)), box, h, m,
                               patience, single);
        for (const T *tseed : { &pa, &pb }) {
            M retry = m && !st.hit && (!st.elsewhere || !single);
            if (lanes_none(retry)) break;
            Outcome<T> again = newton(pr, pc, model.seed(ray, pc, *tseed), box, h, retry,
                                      patience, single);
            st.hit = select(retry, again.hit, st.hit);
            st.elsewhere = select(retry, again.elsewhere, st.elsewhere);
            st.settled = select(retry, again.settled, st.settled);
        }
        h.settled = st.settled && !st.hit;
        if (lanes_any(pc.singular)) {
            // A grazing ray that none of the seeds on it reached, on a piece
            // around a singular point (where the model is poor and Newton's
            // basins are small): seeds spread over the piece
            for (int k = 0; k < 9; ++k) {
                M retry = m && pc.singular && !st.hit && !single;
                if (lanes_none(retry)) break;
                double su = (0.5 + k % 3) / 3.0, sv = (0.5 + k / 3) / 3.0;
                std::pair<T, T> uv0{ pc.u0 + su * (pc.u1 - pc.u0), pc.v0 + sv * (pc.v1 - pc.v0) };
                Outcome<T> again = newton(pr, pc, uv0, box, h, retry, patience);
                st.hit = select(retry, again.hit, st.hit);
            }
        }
        M second = m && st.hit && !single && h.t > pa + pr.separation;
        if (!any_hit && lanes_any(second)) {
            // The ray is within the piece's normal cone of tangency, so it may
            // cross the piece again before the root found: look from the entry
            // and from halfway to that root. Seeds are projected through the
            // tangent plane at the root found: the model would send a seed
            // between two close roots to either of them.
            T t1 = h.t;
            SurfacePointT<T> at = m_s[pc.surface].eval(h.u_unwrapped, h.v_unwrapped);
            for (T ts : { pa, 0.5 * (pa + t1) }) {
                if (lanes_none(second)) break;
                HitT<T> h2;
                M found = newton(pr, pc, project(at, h, ray.o + ray.d * ts, pc), box, h2,
                                 second, patience).hit;
                M take = second && found && h2.t < t1 - pr.separation;
                h = select(take, h2, h);
                second = second && !take;
            }
        }
        return h;
    }

private:
    /// The ray's interval inside the slab h0 - grow <= n0 . x <= h1 + grow of
    /// the piece (a piece without a mean normal has n0 = 0 and h0 < 0 < h1:
    /// every ray is inside).
    template <typename T>
    VECSURF_INLINE static LaneMask<T> clip_slab(const RayT<T> &r, const PieceT<T> &pc, T &pa, T &pb,
                                                double grow = 0) {
        T ho = dot(r.o, pc.n0), hd = dot(r.d, pc.n0), inv_hd = 1.0 / hd;
        T h0 = pc.h0 - grow, h1 = pc.h1 + grow;
        T t0 = (h0 - ho) * inv_hd, t1 = (h1 - ho) * inv_hd;
        LaneMask<T> parallel = hd == 0.0, flip = t0 > t1;
        T near = select(flip, t1, t0), far = select(flip, t0, t1);
        pa = select(!parallel && near > pa, near, pa);
        pb = select(!parallel && far < pb, far, pb);
        return select(parallel, ho >= h0 && ho <= h1, pa <= pb);
    }

    /// The piece's quadratic Taylor model in the ray's frame: the seeds are
    /// found on it (cheap: no formula involved), then polished on the formula.
    template <typename T> struct Model {
        T a0[2], au[2], av[2], auu[2], auv[2], avv[2];
        T gram_a, gram_b, gram_d, gram_det;  // [F_u F_v]^T [F_u F_v] at the centre

        VECSURF_INLINE Model(const PreparedRay<T> &r, const PieceT<T> &pc) {
            gram_a = dot(pc.fu, pc.fu);
            gram_b = dot(pc.fu, pc.fv);
            gram_d = dot(pc.fv, pc.fv);
            gram_det = gram_a * gram_d - gram_b * gram_b;
            Vec3T<T> w = pc.pc - r.ray.o;
            const Vec3T<T> *e[2] = { &r.e1, &r.e2 };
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
        std::pair<T, T> seed(const RayT<T> &r, const PieceT<T> &pc, const T &t) const {
            Vec3T<T> q = r.o + r.d * t - pc.pc;
            T x = dot(q, pc.fu), y = dot(q, pc.fv);
            LaneMask<T> invertible = lane_abs(gram_det) > 0.0;
            T du = select(invertible, (gram_d * x - gram_b * y) / gram_det, T(0.0)),
              dv = select(invertible, (gram_a * y - gram_b * x) / gram_det, T(0.0));
            T hu = pc.u1 - pc.u0, hv = pc.v1 - pc.v0;
            LaneMask<T> going = true;
            for (int it = 0; it < 3; ++it) {
                T g[2], ju[2], jv[2];
                for (int k = 0; k < 2; ++k) {
                    g[k] = a0[k] + au[k] * du + av[k] * dv +
                           0.5 * (auu[k] * du * du + avv[k] * dv * dv) + auv[k] * du * dv;
                    ju[k] = au[k] + auu[k] * du + auv[k] * dv;
                    jv[k] = av[k] + auv[k] * du + avv[k] * dv;
                }
                T det = ju[0] * jv[1] - jv[0] * ju[1];
                going = going && lane_abs(det) > 0.0;
                if (lanes_none(going)) break;
                T inv_det = 1.0 / det;
                du = select(going, clamp(du - (jv[1] * g[0] - jv[0] * g[1]) * inv_det, T(-hu), hu), du);
                dv = select(going, clamp(dv - (ju[0] * g[1] - ju[1] * g[0]) * inv_det, T(-hv), hv), dv);
            }
            return { clamp(pc.cu + du, pc.u0, pc.u1), clamp(pc.cv + dv, pc.v0, pc.v1) };
        }
    };

    /// (u, v) of the point nearest to P on the tangent plane at a root.
    template <typename T>
    static std::pair<T, T> project(const SurfacePointT<T> &at, const HitT<T> &h,
                                   const Vec3T<T> &P, const PieceT<T> &pc) {
        T a = dot(at.fu, at.fu), b = dot(at.fu, at.fv), d = dot(at.fv, at.fv);
        T det = a * d - b * b;
        LaneMask<T> ok = lane_abs(det) > 0.0;
        Vec3T<T> q = P - at.p;
        T x = dot(at.fu, q), y = dot(at.fv, q);
        T du = (d * x - b * y) / det, dv = (a * y - b * x) / det;
        return { select(ok, clamp(h.u_unwrapped + du, pc.u0, pc.u1), h.u_unwrapped),
                 select(ok, clamp(h.v_unwrapped + dv, pc.v0, pc.v1), h.v_unwrapped) };
    }

    template <typename T> VECSURF_INLINE static T clamp(const T &x, const T &lo, const T &hi) {
        return select(x < lo, lo, select(x > hi, hi, x));
    }

    /// The outcome of one Newton run, per lane: a root in the domain and in
    /// [0, maxt] (hit), a root outside them (elsewhere), or neither (no root
    /// from this seed).
    template <typename T> struct Outcome {
        LaneMask<T> hit, elsewhere;
        LaneMask<T> settled;  ///< `unique` lanes whose root lies outside [0, maxt]
    };

    /// p in the box grown by `grow` (a number, or one per lane).
    template <typename T, typename G>
    VECSURF_INLINE static LaneMask<T> contains(const BoxT<T> &b, const Vec3T<T> &p, const G &grow) {
        return p.x >= b.lo.x - grow && p.x <= b.hi.x + grow && p.y >= b.lo.y - grow &&
               p.y <= b.hi.y + grow && p.z >= b.lo.z - grow && p.z <= b.hi.z + grow;
    }

    /// The chart of piece pc: the iteration may leave its rectangle by half its
    /// size (within the ranges of a parameter that does not wrap); around a
    /// collapsed edge it may go all around the point.
    template <typename T>
    static Chart<T> chart_of(const PieceT<T> &pc, const Surface &S, bool polar) {
        Chart<T> c;
        T su = 0.5 * (pc.u1 - pc.u0), sv = 0.5 * (pc.v1 - pc.v0);
        c.ulo = pc.u0 - su; c.uhi = pc.u1 + su; c.vlo = pc.v0 - sv; c.vhi = pc.v1 + sv;
        if (!S.wrap_u) { c.ulo = clamp(c.ulo, T(S.u_min), T(S.u_max)); c.uhi = clamp(c.uhi, T(S.u_min), T(S.u_max)); }
        if (!S.wrap_v) { c.vlo = clamp(c.vlo, T(S.v_min), T(S.v_max)); c.vhi = clamp(c.vhi, T(S.v_min), T(S.v_max)); }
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
        double centre = dr::slice(c.radial_is_v ? pc.cu : pc.cv, 0);
        c.phi_c = c.scale * (centre - c.a0);
        // The far side of the rectangle grown by half, within the range
        double far = c.radial_is_v ? (k == Surface::VMin ? dr::slice(c.vhi, 0) : dr::slice(c.vlo, 0))
                                   : (k == Surface::UMin ? dr::slice(c.uhi, 0) : dr::slice(c.ulo, 0));
        c.rho_max = c.sign * (far - c.edge);
        return c;
    }

    /// Newton from one seed, on the lanes set in `live`; writes `out` where it
    /// hits. `patience`: how many steps in a row may fail to lower the
    /// residual. `unique`: the ray crosses the piece at most once, so a root
    /// predicted to lie outside [0, maxt] or the domain settles the run early.
    template <typename T>
    Outcome<T> newton(const PreparedRay<T> &pr, const PieceT<T> &pc, std::pair<T, T> uv0,
                      const BoxT<T> &box, HitT<T> &out, LaneMask<T> live, const T &patience,
                      LaneMask<T> unique = false) const {
        const Surface &S = m_s[pc.surface];
        Outcome<T> st = run(pr, pc, chart_of(pc, S, false), uv0, box, out, live, patience, unique);
        if (pc.pole == NoPole) return st;
        /* On a piece that reaches a collapsed edge, a run that found nothing may
           have been stopped by the edge itself, the root lying across the
           point: the same seed again, in Cartesian coordinates about it */
        LaneMask<T> again = live && !st.hit && !st.elsewhere;
        if (lanes_none(again)) return st;
        HitT<T> across = out;
        Outcome<T> polar = run(pr, pc, chart_of(pc, S, true), uv0, box, across, again, patience,
                               unique);
        /* ... and polished in (u, v) from where it ended: only that root counts
           (at an apex the polar chart is not smooth, and its linearization
           cannot be trusted) */
        LaneMask<T> polish = again && polar.hit;
        if (lanes_none(polish)) return st;
        Outcome<T> fine = run(pr, pc, chart_of(pc, S, false),
                              { across.u_unwrapped, across.v_unwrapped }, box, out, polish,
                              patience, unique);
        st.hit = select(polish, fine.hit, st.hit);
        st.elsewhere = select(polish, fine.elsewhere, st.elsewhere);
        st.settled = select(polish, fine.settled, st.settled);
        return st;
    }

    /// One run of Newton's method in `chart`.
    template <typename T>
    Outcome<T> run(const PreparedRay<T> &pr, const PieceT<T> &pc, const Chart<T> &chart,
                   std::pair<T, T> uv0, const BoxT<T> &box, HitT<T> &out, LaneMask<T> live,
                   const T &patience, LaneMask<T> unique) const {
        const RayT<T> &r = pr.ray;
        using M = LaneMask<T>;
        VECSURF_COUNT_LANES(newton, live);
        VECSURF_COUNT(newton_groups);
        const Surface &S = m_s[pc.surface];
        T u = uv0.first, v = uv0.second, x, y;
        chart.from_param(u, v, x, y);

        const double quadratic = 1e-5 * m_tree.scale;
        SurfacePointT<T> sp;
        T ue = u, ve = v;  // where sp was evaluated
        T g = T(0.0), g_best = T(std::numeric_limits<double>::infinity()), worse = T(0.0);
        M done = !live, converged = false, elsewhere = false, diverged = false, settled = false;
        for (int it = 0; it < MaxNewtonSteps && !lanes_all(done); ++it) {
            VECSURF_COUNT_LANES(evals, !done);
            VECSURF_COUNT(eval_groups);
            M act = !done;
            chart.to_param(x, y, u, v);
            SurfacePointT<T> e = S.eval(u, v);
            Vec3T<T> fx, fy;
            chart.tangents(x, y, e.fu, e.fv, fx, fy);
            sp.p = select(act, e.p, sp.p);
            sp.fu = select(act, e.fu, sp.fu);
            sp.fv = select(act, e.fv, sp.fv);
            ue = select(act, u, ue);
            ve = select(act, v, ve);
            Vec3T<T> w = e.p - r.o;
            T g1 = dot(pr.e1, w), g2 = dot(pr.e2, w), gn = lane_sqrt(g1 * g1 + g2 * g2);
            g = select(act, gn, g);
            // A miss: the residual stops falling (Newton converges monotonically
            // near a root; away from one it wanders)
            M better = gn < g_best;
            g_best = select(act && better, gn, g_best);
            worse = select(act && !better, worse + 1.0, select(act, T(0.0), worse));
            done = done || (act && !better && worse >= patience);
            T j11 = dot(pr.e1, fx), j12 = dot(pr.e1, fy), j21 = dot(pr.e2, fx),
              j22 = dot(pr.e2, fy);
            T det = j11 * j22 - j12 * j21;
            done = done || !(lane_abs(det) > 0.0);
            act = !done;
            if (lanes_none(act)) break;
            T inv_det = 1.0 / det;
            T dx = (j12 * g2 - j22 * g1) * inv_det, dy = (j21 * g1 - j11 * g2) * inv_det;
            T step = lane_abs(dx) * norm(fx) + lane_abs(dy) * norm(fy);
            T nx = x + dx, ny = y + dy;
            chart.clamp(nx, ny);
            M free = nx == x + dx && ny == y + dy;
            M conv = act && step <= quadratic && free;
            if (lanes_any(conv)) {
                // In Newton's quadratic regime the error after this step is
                // about step^2 / scale: take it, and F by its linearization
                T nu, nv;
                chart.to_param(nx, ny, nu, nv);
                ue = select(conv, nu, ue);
                ve = select(conv, nv, ve);
                sp.p = select(conv, e.p + fx * dx + fy * dy, sp.p);
                converged = converged || conv;
                done = done || conv;
                act = !done;
            }
            M predict = act && unique && free;
            if (lanes_any(predict)) {
                /* Where the root will be: after this step Newton's error is at
                   most about kappa step^2 (kappa bounds the piece's curvature;
                   a factor 16 for safety). A root that is surely behind the
                   origin (a ray spawned from the surface), beyond maxt, or
                   outside the domain needs no more steps. */
                T err = 16.0 * pc.kappa * step * step + 1e-7 * m_tree.scale;
                Vec3T<T> p1 = e.p + fx * dx + fy * dy;
                T t1 = dot(p1 - r.o, r.d) * pr.inv_dd, tol = err / pr.len_d;
                M sure = predict && err < 0.5 * step, off_ray = t1 < -tol || t1 > r.maxt + tol;
                M away = sure && (off_ray || !contains(box, p1, err));
                settled = settled || (sure && off_ray);
                VECSURF_COUNT_LANES(beyond, away);
                elsewhere = elsewhere || away;
                done = done || away;
                act = !done;
            }
            done = done || (act && nx == x && ny == y);  // pinned at the border, no progress
            act = !done;
            x = select(act, nx, x);
            y = select(act, ny, y);
            M blown = act && !(lane_isfinite(x) && lane_isfinite(y));
            diverged = diverged || blown;
            done = done || blown;
        }
        // Not converged: accept the last evaluated point only if it lies on the
        // ray to float precision (a root found while the step stayed large)
        M ok = live && !elsewhere && !diverged;
        M failed = ok && !converged && !(g <= 1e-7 * m_tree.scale);
        VECSURF_COUNT_LANES(fails, failed);
        ok = ok && !failed;
        T t = dot(sp.p - r.o, r.d) * pr.inv_dd;
        M in_range = t >= 0.0 && t <= r.maxt;
        VECSURF_COUNT_LANES(beyond, ok && !in_range);
        M in_box = contains(box, sp.p, 0.0);
        VECSURF_COUNT_LANES(outside, ok && in_range && !in_box);
        elsewhere = elsewhere || (ok && !(in_range && in_box));
        settled = settled || (ok && unique && !in_range);
        ok = ok && in_range && in_box;
        VECSURF_COUNT_LANES(hits, ok);
        if (lanes_any(ok)) {
            out.t = select(ok, t, out.t);
            out.u_unwrapped = select(ok, ue, out.u_unwrapped);
            out.v_unwrapped = select(ok, ve, out.v_unwrapped);
            out.u = select(ok, Surface::wrap(ue, S.wrap_u, S.u_min, S.u_max), out.u);
            out.v = select(ok, Surface::wrap(ve, S.wrap_v, S.v_min, S.v_max), out.v);
        }
        return { ok, elsewhere && live, settled && live };
    }

    const std::vector<Surface> &m_s;
    const Tree &m_tree;
};

} // namespace vecsurf
