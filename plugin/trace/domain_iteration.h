/*
    domain_iteration.h -- the ray/surface intersection inside one domain
    (tree_traversal.h brings the ray to the domains).

    Inside a domain the surface is one or a few pieces, each with a parameter
    rectangle and a linearization at its centre. For a ray o + t d the
    iteration solves o + t d = F(u, v) as two equations in (u, v): the ray is
    the intersection of two planes with normals e1, e2 perpendicular to d, and
    Newton's method drives (e1 . (F - o), e2 . (F - o)) to zero (Kajiya's
    formulation), from a seed on the piece's quadratic Taylor model. What
    Newton finds is then proved the piece's nearest root, or proved absent
    (root_certificate.h), cheapest proof first: the side of the tangent plane
    at Newton's point that a convex part keeps to, then the certificate of
    the whole rectangle (Krawczyk), then a search of the rectangle that
    splits it until every part is proved.

    All of it runs on one ray at a time, in double precision: the tasks of a
    ray packet do not fill SIMD lanes (docs/performance.md says what was
    measured).
*/

#pragma once

#include "tree/classification_tree.h"
#include "surfaces/lanes.h"
#include "trace/root_certificate.h"

namespace vecsurf {

// Build with -DVECSURF_COUNTERS to count the work of the iteration (see
// docs/performance.md); str(shape) then prints the counts.
#if defined(VECSURF_COUNTERS)
struct Counters {
    uint64_t domains = 0, pieces = 0, newton = 0, evals = 0, hits = 0, fails = 0, packets = 0,
             lanes = 0, beyond = 0, outside = 0, nodes = 0, leaves = 0,  ///< packets: calls, lanes: rays; the walk's
             excluded = 0, searches = 0, boxes = 0, tiny = 0, overflow = 0, stackfull = 0,
             search_regular = 0, search_unknown_hit = 0,
             whole_unique = 0, whole_at_most_one = 0, whole_unknown = 0,
             plane_settled = 0, plane_nearest = 0, departed = 0,  ///< certificates
             trimmed_away = 0,  ///< a root outside its face's trim
             grazing = 0,       ///< settled at the point a grazing ray passes closest
             graze_miss = 0, graze_far = 0, graze_other = 0,  ///< tried there: Newton found no root, the farther, another
             closest_evals = 0,  ///< evaluations of closest_point
             cap_passed = 0, cap_skipped = 0,  ///< convex caps a ray passed; pieces not visited for it
             cap_nearest = 0,  ///< roots proved nearest by their cap's tangent plane
             deferred_into = 0,  ///< shadow rays' origin pieces left for later: the ray goes into their bend
             origin_known = 0,   ///< origins' tangent planes at the hit the ray was spawned from
             inside_proved = 0,  ///< shadow rays blocked by parity from inside a closed surface
             support_proved = 0,  ///< rays shown to miss by a supporting tangent plane
             arrived = 0;         ///< Newton's roots on saddles proved nearest by the ray run back from them
};
inline Counters counters;
#define VECSURF_COUNT(x) (++vecsurf::counters.x)
#else
#define VECSURF_COUNT(x) ((void) 0)
#endif

// Built into tools/replay.cpp only: where every Newton run starts, so that the
// harness can run the method's floor (a closed-form Newton) from the same seeds.
#if defined(VECSURF_SEED_LOG)
struct NewtonSeed {
    Vec3 o, d, e1, e2;
    double maxt, u, v;
};
inline std::vector<NewtonSeed> *newton_seeds = nullptr;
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
    bool single = false;   ///< the piece's nearest root in [0, maxt] is this hit (or none)
    bool settled = false;  ///< the piece has no root in [0, maxt]
    bool deferred = false; ///< left for after the other pieces (a shadow ray's)
    uint32_t domain = 0;
    bool valid() const { return t < std::numeric_limits<double>::infinity(); }
    /// The piece's answer, proved: its nearest root is this hit, or it has none.
    Hit &answer() {
        single = true;
        settled = !valid();
        return *this;
    }
    /// A root at t, (u, v) as the iteration left them (unwrapped) on S.
    void set(double t_, double u_, double v_, const Surface &S) {
        t = t_;
        u_unwrapped = u_;
        v_unwrapped = v_;
        u = Surface::wrap(u_, S.wrap_u, S.u_min, S.u_max);
        v = Surface::wrap(v_, S.wrap_v, S.v_min, S.v_max);
    }
};

/// Where the shape's last hit lies, for the rays Mitsuba spawns there (a
/// shadow ray, a bounce): the point of F that the iteration found, so that
/// their origin's tangent plane needs neither the model's seed nor an
/// evaluation per ray: F there is Newton's last point at the hit (RootPoint),
/// or else evaluated once (`evaluated`) for all of them.
/// Any evaluated point of a piece serves its proofs; this one is the best.
struct OriginPoint {
    static constexpr uint32_t None = (uint32_t) -1;
    uint32_t surface = None;
    double u = 0.0, v = 0.0;  ///< unwrapped, as the iteration left them
    Vec3 p;                   ///< o + t d of the hit, to know a ray starting there
    SurfacePoint at;          ///< F at (u, v) once `evaluated`
    bool evaluated = false;
};

/// The point Newton last evaluated on its way to the nearest root it found
/// for a ray (within its final step, 1e-5 of the tree's size, of the root),
/// kept for the rays spawned at that root: F, F_u, F_v at a point of the
/// piece is all their proofs ask of the origin, so it costs no evaluation.
struct RootPoint {
    double t = std::numeric_limits<double>::infinity();  ///< the root's t: which hit it belongs to
    double u = 0.0, v = 0.0;
    SurfacePoint at;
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
    static constexpr double Inf = std::numeric_limits<double>::infinity();

public:
    static constexpr int MaxNewtonSteps = 12;

    DomainIteration(const std::vector<Surface> &s, const Tree &tree) : m_s(s), m_tree(tree) { }

    const std::vector<Surface> &surfaces() const { return m_s; }

    /// F, F_u and F_v are numbers at e.
    static bool finite(const SurfacePoint &e) {
        return std::isfinite(e.p.x + e.p.y + e.p.z + e.fu.x + e.fu.y + e.fu.z + e.fv.x + e.fv.y + e.fv.z);
    }

    /// The convex caps (convex_caps.h) a ray is known to pass: the last two.
    struct PassedCaps {
        uint32_t cap[2] = { NoCap, NoCap };
        int next = 0;
        bool has(uint32_t c) const { return c != NoCap && (cap[0] == c || cap[1] == c); }
        void add(uint32_t c) {
            cap[next] = c;
            next ^= 1;
        }
    };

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
        mutable PassedCaps caps;
        OriginPoint *origin = nullptr;  ///< the hit the ray was spawned from, if known
        RootPoint *root_point = nullptr; ///< where to keep Newton's point at the nearest root (none: a shadow ray)
    };

    PreparedRay prepare(const RayD &r) const { return prepare(r, Vec3(1.0 / r.d.x, 1.0 / r.d.y, 1.0 / r.d.z)); }
    PreparedRay prepare(const RayD &r, const Vec3 &inv_d) const {
        PreparedRay p;
        p.ray = r;
        p.inv_d = inv_d;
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
    ///
    /// The answer is proved (root_certificate.h): Newton's root has no
    /// nearer one on the piece because the piece keeps to the far side of
    /// its tangent plane there, or the rectangle holds at most one root; a
    /// ray leaving the piece's convex side has none; otherwise the rectangle
    /// is split until every part is shown free of roots or to hold exactly
    /// one, nearest parts first, so that no root nearer than the one
    /// returned is left.
    ///
    /// With `defer` (a shadow ray) a piece that only the whole rectangle's
    /// certificate or a search would settle, or one the ray starts from and
    /// is not shown to leave, is left for later (Hit::deferred): a root found
    /// anywhere else on the ray answers first.
    ///
    /// On a piece of a trimmed face (a CAD part) a root counts only inside
    /// the trim (Surface::in_trim). When the root proved nearest lies outside
    /// it, the search settles the piece again, passing over the roots the
    /// trim rejects: the nearest root that counts, or none.
    Hit intersect_piece(const PreparedRay &pr, const Piece &pc, const Box &box,
                        bool any_hit = false, bool defer = false) const {
        Hit h = nearest_root(pr, pc, box, any_hit, defer);
        const Surface &S = m_s[pc.surface];
        if (!S.trim || !h.valid()) return h;
        // A piece wholly inside the trim vouches for roots on its rectangle
        // only: Newton may have run to a root elsewhere on the surface
        if (!pc.trimmed && in_rect(pc, h.u_unwrapped, h.v_unwrapped)) return h;
        if (S.in_trim(h.u, h.v)) return h;
        VECSURF_COUNT(trimmed_away);
        Hit r;
        RectCertificate whole = certify_piece(pr, pc);
        if (whole.verdict == RectCertificate::NoRoot) return r.answer();
        const Box everywhere{ Vec3(-Inf, -Inf, -Inf), Vec3(Inf, Inf, Inf) };
        search(pr, pc, everywhere, whole, r, any_hit);
        return r.answer();
    }

private:
    /// The piece's nearest root, the trim aside (intersect_piece).
    Hit nearest_root(const PreparedRay &pr, const Piece &pc, const Box &box,
                     bool any_hit, bool defer) const {
        const RayD &ray = pr.ray;
        Hit h;
        VECSURF_COUNT(domains);
        // Cull by the piece's bounds met with the box; seed on the ray's
        // stretch in the same grown by the margin
        double ta = 0.0, tb = ray.maxt;
        clip_box(ray, pr.inv_d, box, ta, tb);
        // Where along the ray the piece's box lies (every root of it is there)
        Range box_t{ 0.0, ray.maxt };
        clip_box(ray, pr.inv_d, pc.aabb, box_t.lo, box_t.hi);
        double pa = std::max(ta, box_t.lo), pb = std::min(tb, box_t.hi);
        if (!(pa <= pb) || !clip_slab(ray, pc, pa, pb)) return h;
        pa = ta;
        pb = tb;
        clip_box(ray, pr.inv_d, Box(pc.aabb).expanded(m_tree.margin), pa, pb);
        clip_slab(ray, pc, pa, pb, m_tree.margin);
        VECSURF_COUNT(pieces);

        if (defer && pa <= pr.origin_zone && pc.one_sided && Model::into_bend(pr, pc)) {
            /* A shadow ray spawned from a convex piece into the side it
               bends to (a ray into a sphere): no plane at its origin proves
               it leaves, and a root on the far side answers it first. Left
               for later, with nothing evaluated */
            VECSURF_COUNT(deferred_into);
            h.deferred = true;
            return h;
        }

        /* Newton first: most rays that reach a piece meet it where it keeps
           to one side of its tangent plane, which proves the root found the
           piece's nearest (or that a ray leaving it has none) at no cost */
        box_t.lo -= pr.separation;
        box_t.hi += pr.separation;
        Outcome at;  // F at the origin of a ray spawned from the piece
        if (pa <= pr.origin_zone && (pc.one_sided || pc.cap != NoCap)) {
            /* A ray that starts at the piece (spawned from it): the tangent
               plane at its origin shows whether the piece falls away from
               the ray there (convex), or its whole convex cap does. The
               origin is the hit it was spawned from when the shape knows it,
               else where the model puts it (one evaluation), kept to the
               cap's rectangle: it may lie on a neighbour of the piece */
            const Surface &S = m_s[pc.surface];
            if (pc.cap != NoCap) {
                const ConvexCap &cap = m_tree.caps[pc.cap];
                if (!from_origin(pr, pc, cap.u0, cap.u1, cap.v0, cap.v1, at)) {
                    std::tie(at.last_u, at.last_v) = Model(pr, pc).seed(ray, pc, 0.0, false);
                    at.last_u = clamp(at.last_u, cap.u0, cap.u1);
                    at.last_v = clamp(at.last_v, cap.v0, cap.v1);
                    VECSURF_COUNT(evals);
                    at.last = S.eval(at.last_u, at.last_v);
                    at.evaluated = true;
                }
                // (on the piece itself nearest_by_tangent_plane tries the cap first)
                const bool on_piece = pc.one_sided && in_rect(pc, at.last_u, at.last_v);
                if (!on_piece && passes_cap(pr, pc, at)) return h.answer();
                if (!pc.one_sided) at = Outcome();
                else if (!on_piece) {
                    at.last_u = clamp(at.last_u, pc.u0, pc.u1);
                    at.last_v = clamp(at.last_v, pc.v0, pc.v1);
                    VECSURF_COUNT(evals);
                    at.last = S.eval(at.last_u, at.last_v);
                }
            } else if (!from_origin(pr, pc, pc.u0, pc.u1, pc.v0, pc.v1, at)) {
                std::tie(at.last_u, at.last_v) = Model(pr, pc).seed(ray, pc, 0.0);
                VECSURF_COUNT(evals);
                at.last = S.eval(at.last_u, at.last_v);
                at.evaluated = true;
            }
            if (at.evaluated && nearest_by_tangent_plane(pr, pc, at, h, box_t)) return h;
        }
        /* A ray spawned from a piece that is not convex (a saddle), at the
           hit it was spawned from: no other root there if the piece is small
           against its curvature along the ray, without Newton */
        if (pa <= pr.origin_zone && !at.evaluated && pc.twice_differentiable &&
            from_origin(pr, pc, pc.u0, pc.u1, pc.v0, pc.v1, at) && departed(pr, pc, at, box_t)) {
            VECSURF_COUNT(departed);
            return h.answer();
        }
        const Model model(pr, pc);
        /* A ray grazing a convex piece (a silhouette ray of the projective
           integrators), first where it passes closest, on the model and then
           on F: a ray running above the tangent plane there misses the piece
           (it keeps below), without Newton, which would wander on it */
        const bool grazed = pc.one_sided && pc.twice_differentiable && grazing(pr, pc);
        Outcome near;
        bool first = grazed;  // worth it before Newton
        if (grazed && at.evaluated) {
            near = at;  // a ray spawned tangent to the piece passes closest at its origin
            /* (a shadow ray spawned from the piece, not tangent to it where it
               starts, is left for later: below) */
            const Vec3 n = cross(at.last.fu, at.last.fv);
            const double nd = dot(n, ray.d);
            first = !defer || nd * nd <= 2.5e-3 * dot(n, n) * pr.len_d * pr.len_d;
        } else if (grazed) {
            near.last_u = pc.cu();
            near.last_v = pc.cv();
            closest_on<false>(pr, pc, near.last_u, near.last_v, 2, near.last, false,
                              [&](double u, double v) { return model.at(pc, u, v); });
            first = !model.under(pr, pc, near.last);  // (a ray crossing it deep: Newton finds its root)
        }
        double t_mid = first ? closest_point(pr, pc, near) : 0.0;
        if (first) {
            Hit none;
            if (nearest_by_tangent_plane(pr, pc, near, none, box_t)) {
                VECSURF_COUNT(grazing);
                return h.answer();
            }
        }
        if (defer && pa <= pr.origin_zone) {
            /* A shadow ray spawned from the piece and not shown to leave it:
               into its concave side, where Newton finds the crossing it
               leaves; a root farther on the walk answers first */
            h.deferred = true;
            return h;
        }
        Outcome st = newton(pr, pc, model.seed(ray, pc, 0.5 * (pa + pb)), box, h, 2.0);
        if (any_hit && st.hit) return h;  // a root: the shadow ray is blocked, nearest or not
        if (nearest_on_cap(pr, pc, st, h) || nearest_by_tangent_plane(pr, pc, st, h, box_t)) return h;
        if (pc.one_sided && st.evaluated && !in_rect(pc, st.last_u, st.last_v)) {
            /* Newton left the rectangle (to a root elsewhere, or past it):
               the planes at the rectangle's point nearest to where it went
               may show the ray passing the piece (one evaluation) */
            Outcome at;
            at.last_u = clamp(st.last_u, pc.u0, pc.u1);
            at.last_v = clamp(st.last_v, pc.v0, pc.v1);
            VECSURF_COUNT(evals);
            at.last = m_s[pc.surface].eval(at.last_u, at.last_v);
            at.evaluated = true;
            Hit none = h;  // a root Newton found elsewhere stays one
            if (nearest_by_tangent_plane(pr, pc, at, none, box_t)) {
                return h.answer();
            }
        }
        /* Two roots close together on a grazed piece, Newton having found the
           farther: the nearer one, from the mirror image of Newton's root
           through the closest point, where the ray enters and its tangent
           plane proves it the nearest */
#if defined(VECSURF_COUNTERS)
        if (grazed) ++(!st.hit ? counters.graze_miss : st.t > t_mid ? counters.graze_far : counters.graze_other);
#endif
        if (grazed && st.hit && !first) t_mid = closest_point(pr, pc, near);  // (not found before)
        if (grazed && st.hit && st.t > t_mid && near.evaluated && in_rect(pc, near.last_u, near.last_v)) {
            Hit nearer;
            Outcome st2 = newton(pr, pc, { 2 * near.last_u - st.u, 2 * near.last_v - st.v }, box, nearer, 2.0);
            if (st2.hit && st2.t < st.t && nearest_by_tangent_plane(pr, pc, st2, nearer, box_t)) {
                VECSURF_COUNT(grazing);
                return nearer;
            }
        }

        // The whole rectangle, from the enclosures the piece keeps: no formula evaluated
        if (st.root && in_rect(pc, st.u, st.v) && pc.twice_differentiable && one_to_one(pr, pc)) {
            VECSURF_COUNT(whole_at_most_one);
            return take_crossing(h, st, pc, ray).answer();
        }
        if (pa <= pr.origin_zone && pc.twice_differentiable && departed(pr, pc, st, box_t)) {
            VECSURF_COUNT(departed);
            return h.answer();
        }
        if (st.root && in_rect(pc, st.u, st.v) && pc.twice_differentiable && arrived(pr, pc, st, box_t, pa)) {
            VECSURF_COUNT(arrived);
            return take_crossing(h, st, pc, ray).answer();
        }

        if (defer) {
            h.deferred = true;
            return h;
        }
        const Box everywhere{ Vec3(-Inf, -Inf, -Inf), Vec3(Inf, Inf, Inf) };
        RectCertificate whole = certify_piece(pr, pc);
        if (whole.verdict == RectCertificate::NoRoot || whole.t_hi < pr.origin_zone || whole.t_lo > ray.maxt) {
            VECSURF_COUNT(excluded);
            return h.answer();  // a root Newton found beyond the rectangle is still one
        }
        const bool single = whole.verdict != RectCertificate::Unknown;
#if defined(VECSURF_COUNTERS)
        if (whole.verdict == RectCertificate::Unique) ++counters.whole_unique;
        else if (single) ++counters.whole_at_most_one;
        else ++counters.whole_unknown;
#endif
        if (single && st.root && in_rect(pc, st.u, st.v)) return take_crossing(h, st, pc, ray).answer();
        if (whole.verdict == RectCertificate::Unique) {
            // Exactly one root, in K: the simplified Newton step contracts to it
            Hit r;
            const double hu = 0.5 * (pc.u1 - pc.u0), hv = 0.5 * (pc.v1 - pc.v0);
            if (polish(pr, pc, pc.cu(), pc.cv(), hu, hv, whole, everywhere, r) && r.t < h.t) h = r;
            return h.answer();
        }
#if defined(VECSURF_COUNTERS)
        if (single) ++counters.search_regular;
        else if (st.hit) ++counters.search_unknown_hit;
#endif
        /* Prove that nothing nearer is left in the rectangle, or find it: in
           the whole rectangle, whichever domain's box holds a root (a root is
           a root), so that the piece is done with for this ray in every
           domain that holds it */
        search(pr, pc, everywhere, whole, h, any_hit);
        return h.answer();
    }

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

        /// Which way the model bends along the piece's mean normal n0 (< 0:
        /// away from it).
        static double bend(const Piece &pc) {
            const Vec3 n0(pc.n0);
            return dot(n0, Vec3(pc.fuu)) + dot(n0, Vec3(pc.fvv));
        }

        /// The ray runs into the side the piece bends to (of the plane of
        /// its mean normal).
        static bool into_bend(const PreparedRay &r, const Piece &pc) {
            const double b = bend(pc), nd = dot(Vec3(pc.n0), r.ray.d);
            return b < 0.0 ? nd < 0.0 : b > 0.0 && nd > 0.0;
        }

        /// The ray passes under the model's point e (on the side it bends to)
        /// by more than the piece's thickness.
        static bool under(const PreparedRay &r, const Piece &pc, const SurfacePoint &e) {
            const Vec3 n0(pc.n0);
            const Vec3 w = e.p - r.ray.o;
            const double depth = dot(w - r.ray.d * (dot(w, r.ray.d) * r.inv_dd), n0);  // of the ray below e along n0
            return (bend(pc) < 0.0 ? depth : -depth) > 0.1 * (double) (pc.h1 - pc.h0);
        }

        /// F, F_u, F_v of the model (the piece's Taylor polynomial) at (u, v).
        static SurfacePoint at(const Piece &pc, double u, double v) { return pc.taylor(u - pc.cu(), v - pc.cv()); }

        /// Map the ray point at t to (u, v) through the linearization, then
        /// take three Newton steps on the model; kept to the rectangle, or
        /// with `to_rect` false to within its size of it.
        std::pair<double, double> seed(const RayD &r, const Piece &pc, double t, bool to_rect = true) const {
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
            if (!to_rect) return { pc.cu() + du, pc.cv() + dv };
            return { clamp(pc.cu() + du, pc.u0, pc.u1), clamp(pc.cv() + dv, pc.v0, pc.v1) };
        }
    };

    static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

    /// The outcome of one Newton run: a root in the domain and in [0, maxt]
    /// (hit), a root outside them (elsewhere), or neither (no root from this
    /// seed); root: it converged, to (u, v) at t (unwrapped, whether a hit
    /// or not).
    struct Outcome {
        bool hit = false, elsewhere = false, root = false;
        double u = 0.0, v = 0.0, t = 0.0;
        /// The last point evaluated (finite: `evaluated`), (u, v) there (unwrapped)
        SurfacePoint last;
        double last_u = 0.0, last_v = 0.0;
        bool evaluated = false;
    };

    struct Range { double lo, hi; };

    /// The ray crosses the piece's rectangle at most once, and Newton found
    /// that crossing (st, in the rectangle): the piece's root, whichever
    /// domain's box holds it, if it lies in [0, maxt].
    Hit &take_crossing(Hit &h, const Outcome &st, const Piece &pc, const RayD &ray) const {
        if (!st.hit && st.t >= 0.0 && st.t <= ray.maxt) h.set(st.t, st.u, st.v, m_s[pc.surface]);
        return h;
    }

    static bool in_rect(const Piece &pc, double u, double v) {
        return u >= pc.u0 && u <= pc.u1 && v >= pc.v0 && v <= pc.v1;
    }

    /**
     * Newton's root (or where it ended) settles the piece when the piece
     * keeps to one side of the tangent plane there (root_certificate.h): no
     * root of the rectangle lies nearer than that plane allows. Either none
     * is left in [origin zone, maxt] (a ray leaving a convex part), or the
     * root found is the piece's nearest (a ray entering one). No evaluation:
     * F, F_u, F_v at Newton's last point.
     */
    bool nearest_by_tangent_plane(const PreparedRay &pr, const Piece &pc, const Outcome &st, Hit &h,
                                  const Range &box_t) const {
        if (!st.root && passes_cap(pr, pc, st)) {
            h = Hit();
            h.answer();
            return true;
        }
        if (!pc.one_sided || !st.evaluated || !in_rect(pc, st.last_u, st.last_v)) return false;
        const Surface &S = m_s[pc.surface];
        const RayD &ray = pr.ray;
        const double slack = 1e-12 * m_tree.scale;
        double eu, ev;
        edge_tolerance(S, st.last, eu, ev);
        const Span span{ st.last_u - pc.u0 + eu, pc.u1 - st.last_u + eu, st.last_v - pc.v0 + ev, pc.v1 - st.last_v + ev };
        // Every root of the rectangle lies in the piece's box
        double t_lo = box_t.lo, t_hi = box_t.hi;
        bool possible = RectCertificate::tangent_plane(ray.o, ray.d, st.last, span, slack, &pc.uu_lo, t_lo, t_hi);
        if (possible && t_hi >= pr.origin_zone && !st.root) {
            /* A run that found no root ends about where the ray passes
               closest: the plane through the ray's direction there, which a
               ray passing a convex part keeps to the outer side of */
            Vec3 n = cross(st.last.fu, st.last.fv);
            n = n - ray.d * (dot(n, ray.d) * pr.inv_dd);
            t_lo = box_t.lo;
            t_hi = box_t.hi;
            possible = RectCertificate::plane_bound(n, ray.o, ray.d, st.last, span, slack, &pc.uu_lo, t_lo, t_hi);
            /* Stopped on the rectangle's border (the ray passes closest
               beyond it): the plane through the ray's direction and the
               border's tangent, which the piece, falling away from the
               border into the rectangle, keeps to one side of */
            const bool u_border = st.last_u == pc.u0 || st.last_u == pc.u1,
                       v_border = st.last_v == pc.v0 || st.last_v == pc.v1;
            for (int k = 0; k < 2 && possible && t_hi >= pr.origin_zone; ++k) {
                if (!(k == 0 ? u_border : v_border)) continue;
                possible = RectCertificate::plane_bound(cross(ray.d, k == 0 ? st.last.fv : st.last.fu), ray.o, ray.d,
                                                        st.last, span, slack, &pc.uu_lo, t_lo, t_hi);
            }
        }
        if (!possible || t_hi < pr.origin_zone || t_lo > std::min(ray.maxt, h.t)) {
            VECSURF_COUNT(plane_settled);
            if (!possible || t_hi < pr.origin_zone) h = Hit();
            h.answer();
            return true;
        }
        // The root found, with nothing nearer (but within float resolution)
        if (st.root && st.t >= pr.origin_zone && st.t <= ray.maxt && t_lo >= st.t - pr.separation) {
            VECSURF_COUNT(plane_nearest);
            if (!st.hit) h.set(st.t, st.u, st.v, S);
            h.single = true;
            h.settled = false;
            return true;
        }
        return false;
    }

    /// Newton's root st is the nearest of the piece's convex cap, hence of the
    /// piece (which the cap holds), when the ray crosses the tangent plane at
    /// st there, from the cap's free side (convex_caps.h) before it (less the
    /// roots' separation) to the bend's after it: a few dot products instead
    /// of the rectangle's bound. (A ray grazing the cap, for which Newton may
    /// take a near pass for a root, stays on one side and is not settled here.)
    bool nearest_on_cap(const PreparedRay &pr, const Piece &pc, const Outcome &st, Hit &h) const {
        const RayD &ray = pr.ray;
        if (pc.cap == NoCap || !st.root || !st.evaluated || !in_rect(pc, st.last_u, st.last_v) ||
            !(st.t >= pr.origin_zone && st.t <= ray.maxt))
            return false;
        const ConvexCap &cap = m_tree.caps[pc.cap];
        const Vec3 n = cross(st.last.fu, st.last.fv), w = ray.o - st.last.p;
        const double margin = (double) cap.excess + 1e-12 * m_tree.scale * norm(n);
        auto height = [&](double t) { return dot(n, w + ray.d * t); };  // above the plane, along n
        const double after = height(st.t + pr.separation);
        // The free side: above the planes where the cap keeps below them (bend -1)
        const double side = cap.bend < 0 ? 1.0 : cap.bend > 0 ? -1.0 : (after < 0.0 ? 1.0 : -1.0);
        if (!(side * after < -margin)) return false;
        double t0 = 0.0, t1 = st.t - pr.separation;
        clip_box(ray, pr.inv_d, Box(cap.box), t0, t1);
        // (the ray outside the cap's box before st: nothing of it there)
        if (t0 <= t1 && !(side * height(t0) > margin && side * height(t1) > margin)) return false;
        VECSURF_COUNT(cap_nearest);
        if (!st.hit) h.set(st.t, st.u, st.v, m_s[pc.surface]);
        h.single = true;
        h.settled = false;
        return true;
    }

    /// The hit the ray was spawned from, as `at`, if it lies on the piece's
    /// surface in [u0, u1] x [v0, v1]; F there is evaluated once per hit.
    bool from_origin(const PreparedRay &pr, const Piece &pc, double u0, double u1, double v0, double v1,
                     Outcome &at) const {
        OriginPoint *o = pr.origin;
        if (!o || o->surface != pc.surface || !(o->u >= u0 && o->u <= u1 && o->v >= v0 && o->v <= v1))
            return false;
        if (!o->evaluated) {
            VECSURF_COUNT(evals);
            o->at = m_s[pc.surface].eval(o->u, o->v);
            o->evaluated = finite(o->at);
            if (!o->evaluated) return false;
        }
        VECSURF_COUNT(origin_known);
        at.last_u = o->u;
        at.last_v = o->v;
        at.last = o->at;
        at.evaluated = true;
        return true;
    }

    /**
     * The ray passes the piece's convex cap (convex_caps.h): it keeps to the
     * free side of the tangent plane at st's last point, a point of the cap's
     * rectangle H, wherever it is inside the cap's box, so that no point of
     * F(H) lies on it. The cap is then passed for the rest of the walk.
     */
    bool passes_cap(const PreparedRay &pr, const Piece &pc, const Outcome &st) const {
        if (pc.cap == NoCap || !st.evaluated) return false;
        const ConvexCap &cap = m_tree.caps[pc.cap];
        if (!(st.last_u >= cap.u0 && st.last_u <= cap.u1 && st.last_v >= cap.v0 && st.last_v <= cap.v1))
            return false;
        const RayD &ray = pr.ray;
        double t0 = 0.0, t1 = ray.maxt;
        clip_box(ray, pr.inv_d, Box(cap.box), t0, t1);
        bool passed = !(t0 <= t1);  // not in the box on [0, maxt]
        if (!passed) {
            const Vec3 n = cross(st.last.fu, st.last.fv), w = ray.o - st.last.p;
            const double h0 = dot(n, w + ray.d * t0), h1 = dot(n, w + ray.d * t1),
                         margin = (double) cap.excess + 1e-12 * m_tree.scale * norm(n);
            // bend -1: F(H) keeps below each plane, the ray must run above it
            passed = (cap.bend <= 0 && h0 > margin && h1 > margin) || (cap.bend >= 0 && h0 < -margin && h1 < -margin);
        }
        if (!passed) return false;
        VECSURF_COUNT(cap_passed);
        pr.caps.add(pc.cap);
        return true;
    }

    /// The ray runs within 20 degrees of the plane of the piece's mean
    /// normal (whose own normals stay within max_normal_angle of it).
    static bool grazing(const PreparedRay &pr, const Piece &pc) {
        const Vec3 n0(pc.n0);
        const double nd = dot(pr.ray.d, n0);
        return dot(n0, n0) > 0.5 && nd * nd < 0.117 * pr.len_d * pr.len_d;
    }

    /**
     * Where the ray passes closest to the piece: the point of the rectangle
     * whose tangent plane holds the ray's direction and whose normal meets
     * the ray, H = (N . d, (F - o) . (N x d)) = 0 with N = F_u x F_v, by
     * Newton (closest_on) kept in the rectangle, from (at.last_u,
     * at.last_v) (where at.last holds F if at.evaluated). Writes F there to
     * `at` (no root: `at.root` false) and returns the ray's t at its foot. Any point serves the proofs that
     * follow (they bound F over the whole rectangle from it); this one makes
     * them hold for rays down to rounding off the surface.
     */
    double closest_point(const PreparedRay &pr, const Piece &pc, Outcome &at) const {
        const Surface &S = m_s[pc.surface];
        auto eval = [&](double u, double v) {
            VECSURF_COUNT(evals);
            VECSURF_COUNT(closest_evals);
            return S.eval(u, v);
        };
        if (!closest_on<true>(pr, pc, at.last_u, at.last_v, 8, at.last, at.evaluated, eval)) at.last = eval(at.last_u, at.last_v);
        at.evaluated = finite(at.last);
        return dot(at.last.p - pr.ray.o, pr.ray.d) * pr.inv_dd;
    }

    /// The iteration of closest_point, up to `steps` evaluations of `eval`
    /// (F or the piece's model), from (u, v) (where `e` holds F if
    /// `evaluated`). True: converged, (u, v) where `e` holds F; false: (u,
    /// v) the last step's end, not evaluated. F'' in the Jacobian starts as
    /// the piece's and follows each step's change of F_u, F_v (the symmetric
    /// secant update of Powell, coordinate by coordinate): away from the
    /// centre it converges all the same.
    template <bool Secant, typename Eval>
    bool closest_on(const PreparedRay &pr, const Piece &pc, double &u, double &v, int steps, SurfacePoint &e,
                    bool evaluated, Eval &&eval) const {
        const Vec3 &d = pr.ray.d;
        Vec3 fuu(pc.fuu), fuv(pc.fuv), fvv(pc.fvv);
        const double curvature = (norm(fuu) + norm(fvv)) / (dot(pc.fu, pc.fu) + dot(pc.fv, pc.fv));
        SurfacePoint prev;
        double su = 0.0, sv = 0.0;  // the last step
        for (int it = 0; it < steps; ++it) {
            if (it > 0 || !evaluated) e = eval(u, v);
            if (Secant && it > 0) {
                // F'' s = (F_u, F_v) change along the step s, met by the least change of F''
                const double ss = su * su + sv * sv;
                if (ss > 0.0) {
                    const Vec3 ru = e.fu - prev.fu - fuu * su - fuv * sv, rv = e.fv - prev.fv - fuv * su - fvv * sv;
                    const Vec3 rs = (ru * su + rv * sv) * (1.0 / (ss * ss));
                    const double inv = 1.0 / ss;
                    fuu = fuu + ru * (2.0 * su * inv) - rs * (su * su);
                    fuv = fuv + (ru * sv + rv * su) * inv - rs * (su * sv);
                    fvv = fvv + rv * (2.0 * sv * inv) - rs * (sv * sv);
                }
            }
            prev = e;
            const Vec3 n = cross(e.fu, e.fv), nu = cross(fuu, e.fv) + cross(e.fu, fuv),
                       nv = cross(fuv, e.fv) + cross(e.fu, fvv), w = e.p - pr.ray.o, nxd = cross(n, d);
            const double h1 = dot(n, d), h2 = dot(w, nxd);
            const double j11 = dot(nu, d), j12 = dot(nv, d), j21 = dot(e.fu, nxd) + dot(w, cross(nu, d)),
                         j22 = dot(e.fv, nxd) + dot(w, cross(nv, d)), det = j11 * j22 - j12 * j21;
            if (!(std::abs(det) > 0.0)) return true;  // (no step to take)
            const double du = (j12 * h2 - j22 * h1) / det, dv = (j21 * h1 - j11 * h2) / det;
            const double nu_ = clamp(u + du, pc.u0, pc.u1), nv_ = clamp(v + dv, pc.v0, pc.v1);
            // Close enough when the step is small against the ray's distance
            // from F, or its square times the curvature is (the planes' proofs
            // meet the tilt a step leaves with the curvature: they lose about
            // that square)
            const double step = std::abs(nu_ - u) * norm(e.fu) + std::abs(nv_ - v) * norm(e.fv),
                         dist = norm(cross(w, d)) / pr.len_d;
            if (step <= 1e-3 * dist + 1e-13 * m_tree.scale || step * step * curvature <= 0.01 * dist)
                return true;
            su = nu_ - u;
            sv = nv_ - v;
            u = nu_;
            v = nv_;
        }
        return false;
    }

    /// A ray that starts at the piece (spawned from it, where Newton's last
    /// point lies: a saddle too) has no other root in it: the piece is small
    /// against its curvature along the ray (RectCertificate::departure).
    bool departed(const PreparedRay &pr, const Piece &pc, const Outcome &st, const Range &box_t) const {
        if (!st.evaluated || !in_rect(pc, st.last_u, st.last_v)) return false;
        const double t1 = std::min(box_t.hi, pr.ray.maxt);
        if (!(t1 >= pr.origin_zone)) return true;  // nothing of the piece in range
        return departs(pc, pr.ray.o, pr.ray.d, st, 1e-12 * m_tree.scale, pr.origin_zone, t1);
    }

    /// RectCertificate::departure over the piece for the ray o + t d that
    /// starts near F at `at`, a point of the piece: no root with t in [t0, t1].
    bool departs(const Piece &pc, const Vec3 &o, const Vec3 &d, const Outcome &at, double slack, double t0,
                 double t1) const {
        const Surface &S = m_s[pc.surface];
        const double hu = 0.5 * (pc.u1 - pc.u0), hv = 0.5 * (pc.v1 - pc.v0);
        double eu, ev;
        edge_tolerance(S, at.last, eu, ev);
        const double rho = std::max((std::max(at.last_u - pc.u0, pc.u1 - at.last_u) + eu) / hu,
                                    (std::max(at.last_v - pc.v0, pc.v1 - at.last_v) + ev) / hv);
        Vec3 muu, muv, mvv;
        second_magnitudes(pc, muu, muv, mvv);
        const Vec3 rem = (muu * (hu * hu) + muv * (2.0 * hu * hv) + mvv * (hv * hv)) * (0.5 * (1 + 1e-12));
        return RectCertificate::departure(o, d, at.last, hu, hv, rho, rem, &pc.uu_lo, slack, t0, t1);
    }

    /**
     * Newton's root on a piece that no plane settles (a saddle) is the
     * piece's nearest when the ray, run back from the root, departs from the
     * piece (RectCertificate::departure, t reversed) over the stretch before
     * it: from where the ray enters the piece's box, or leaves the origin
     * zone of a ray spawned from the piece, to a separation short of the root.
     */
    bool arrived(const PreparedRay &pr, const Piece &pc, const Outcome &st, const Range &box_t, double pa) const {
        if (!st.evaluated || !in_rect(pc, st.last_u, st.last_v)) return false;
        const RayD &ray = pr.ray;
        const double start = std::max(box_t.lo, pa <= pr.origin_zone ? pr.origin_zone : 0.0), t1 = st.t - start;
        if (!(t1 > pr.separation)) return false;
        const Vec3 o = ray.o + ray.d * st.t;
        // (the root's point on the ray carries the rounding of o + t d)
        const double slack = 1e-12 * m_tree.scale +
                             1e-15 * (RectCertificate::l1(ray.o) + RectCertificate::l1(ray.d) * std::abs(st.t));
        return departs(pc, o, ray.d * -1.0, st, slack, pr.separation, t1);
    }

    /// What is known of F over X = [mu +- hu] x [mv +- hv] of piece pc
    /// (root_certificate.h): F, F_u, F_v at the middle (`at`, when the
    /// caller has it) with the piece's bounds of the second derivatives; on
    /// a surface that is not twice differentiable, enclosures of F_u, F_v
    /// over X by interval arithmetic.
    LocalModel local_model(const Piece &pc, double mu, double mv, double hu, double hv,
                           const SurfacePoint *at) const {
        const Surface &S = m_s[pc.surface];
        LocalModel x;
        x.mu = mu; x.mv = mv; x.hu = hu; x.hv = hv;
        x.slack = 1e-12 * m_tree.scale;
        if (pc.twice_differentiable) {
            x.at = at ? *at : S.eval(mu, mv);
            edge_tolerance(x, S);
            x.second = pc.one_sided ? &pc.uu_lo : nullptr;  // the tangent plane's proof: worth trying
            const double uu = hu * hu, uv = 2.0 * hu * hv, vv = hv * hv;
            Vec3 muu, muv, mvv;
            second_magnitudes(pc, muu, muv, mvv);
            x.ru = muu * hu + muv * hv;
            x.rv = muv * hu + mvv * hv;
            for (int a = 0; a < 3; ++a) {
                // (F_uu du^2 + 2 F_uv du dv + F_vv dv^2) / 2 with du^2 in [0, hu^2]
                const double lo = 0.5 * (std::min(pc.uu_lo[a], 0.0f) * uu - muv[a] * uv + std::min(pc.vv_lo[a], 0.0f) * vv),
                             hi = 0.5 * (std::max(pc.uu_hi[a], 0.0f) * uu + muv[a] * uv + std::max(pc.vv_hi[a], 0.0f) * vv);
                x.sag[a] = 0.5 * (lo + hi);
                x.rem[a] = 0.5 * (hi - lo) + 1e-12 * (std::abs(lo) + std::abs(hi));
            }
            return x;
        }
        RectBounds rb = S.bound(mu - hu, mu + hu, mv - hv, mv + hv);
        x.at.p = at ? at->p : S.eval(mu, mv).p;
        for (int a = 0; a < 3; ++a) {
            x.at.fu[a] = rb.fu[a].mid();
            x.at.fv[a] = rb.fv[a].mid();
            x.ru[a] = 0.5 * rb.fu[a].width() * (1 + 1e-12);
            x.rv[a] = 0.5 * rb.fv[a].width() * (1 + 1e-12);
            if (!std::isfinite(x.ru[a]) || !std::isfinite(x.rv[a]))
                x.ru[a] = x.rv[a] = std::numeric_limits<double>::infinity();
        }
        x.rem = x.ru * hu + x.rv * hv;
        edge_tolerance(x, S);
        return x;
    }

    /// Roots within float resolution (1e-7 of the tree's size) beyond a
    /// part count as the part's, in parameter units at its middle (at most a
    /// millionth of the range, where F_u or F_v vanishes).
    void edge_tolerance(LocalModel &x, const Surface &S) const { edge_tolerance(S, x.at, x.eu, x.ev); }
    void edge_tolerance(const Surface &S, const SurfacePoint &e, double &eu, double &ev) const {
        const double res = 1e-7 * m_tree.scale;
        eu = std::min(1e-6 * (S.u_max - S.u_min), res / (norm(e.fu) + 1e-300));
        ev = std::min(1e-6 * (S.v_max - S.v_min), res / (norm(e.fv) + 1e-300));
    }

    /// |F_uu|, |F_uv|, |F_vv| over the piece, coordinate by coordinate.
    static void second_magnitudes(const Piece &pc, Vec3 &muu, Vec3 &muv, Vec3 &mvv) {
        for (int a = 0; a < 3; ++a) {
            muu[a] = std::max(-pc.uu_lo[a], pc.uu_hi[a]);
            muv[a] = std::max(-pc.uv_lo[a], pc.uv_hi[a]);
            mvv[a] = std::max(-pc.vv_lo[a], pc.vv_hi[a]);
        }
    }

    RectCertificate certify(const PreparedRay &pr, const LocalModel &x) const {
        return RectCertificate::certify(pr.ray.o, pr.ray.d, pr.e1, pr.e2, pr.inv_dd, x);
    }

    /// The certificate of the piece's whole rectangle: from what the piece
    /// keeps, no formula evaluated (on a surface with second derivatives).
    RectCertificate certify_piece(const PreparedRay &pr, const Piece &pc) const {
        SurfacePoint at{ pc.pc, pc.fu, pc.fv };
        return certify(pr, local_model(pc, pc.cu(), pc.cv(), 0.5 * (pc.u1 - pc.u0), 0.5 * (pc.v1 - pc.v0), &at));
    }

    /// The piece's whole rectangle holds at most one root of the ray.
    bool one_to_one(const PreparedRay &pr, const Piece &pc) const {
        const double hu = 0.5 * (pc.u1 - pc.u0), hv = 0.5 * (pc.v1 - pc.v0);
        Vec3 muu, muv, mvv;
        second_magnitudes(pc, muu, muv, mvv);
        return RectCertificate::one_to_one(pr.e1, pr.e2, pc.fu, pc.fv, muu * hu + muv * hv, muv * hu + mvv * hv);
    }

    /// A part of a piece's rectangle: m +- (hu, hv), and a lower bound of t over it.
    struct SearchPart { double mu, mv, hu, hv, t; };

    /// Parts of the rectangle the search may hold at once, and visit in all.
    static constexpr int SearchStack = 256, MaxBoxes = 2048;

    /**
     * Search of the piece's rectangle for a root nearer than h, depth first
     * and front to back: take a part; drop it if it proves no root
     * (or none before h, in [0, maxt] or in the box); polish its root if it
     * proves exactly one; otherwise split it across its longer side (as F
     * maps it). A part smaller than float resolution that proves nothing (at
     * a point where F_u x F_v = 0: a pinch point, a cusp, an apex) counts as
     * a hit at its middle. A part that begins beyond the nearest root found
     * is dropped unseen; when none is left, that root is the piece's nearest.
     */
    void search(const PreparedRay &pr, const Piece &pc, const Box &box, const RectCertificate &whole,
                Hit &h, bool any_hit) const {
        using Part = SearchPart;
        VECSURF_COUNT(searches);
        const Surface &S = m_s[pc.surface];
        const RayD &ray = pr.ray;
        const double resolution = 1e-7 * m_tree.scale;
        Part parts[SearchStack];
        int n = 0, visited = 0;
        Part X{ pc.cu(), pc.cv(), 0.5 * (pc.u1 - pc.u0), 0.5 * (pc.v1 - pc.v0), whole.t_lo };
        RectCertificate c = whole;
        SurfacePoint m{ pc.pc, pc.fu, pc.fv };
        LocalModel x = local_model(pc, X.mu, X.mv, X.hu, X.hv, &m);
        for (;;) {
            // What this part proves
            const double limit = std::min(ray.maxt, h.t);
            // (a part wholly nearer than the origin zone can only hold the
            // surface a spawned ray leaves: a grazing one would be split to
            // float resolution there for nothing)
            bool drop = c.verdict == RectCertificate::NoRoot || c.t_hi < pr.origin_zone || c.t_lo > limit;
            for (int a = 0; a < 3 && !drop; ++a)
                drop = m.p[a] + c.size < box.lo[a] || m.p[a] - c.size > box.hi[a];
            if (!drop && c.verdict == RectCertificate::Unique) {
                drop = true;
                if (!(h.valid() && std::abs(h.u_unwrapped - X.mu) <= X.hu &&
                      std::abs(h.v_unwrapped - X.mv) <= X.hv)) {  // else the root known already
                    Hit r;
                    if (polish(pr, pc, X.mu, X.mv, X.hu, X.hv, c, box, r) && r.t < h.t &&
                        (!pc.trimmed || S.in_trim(r.u, r.v))) {
                        h = r;
                        if (any_hit) return;
                    }
                }
            }
            if (!drop && c.size <= resolution) {
                drop = true;
                VECSURF_COUNT(tiny);
                double t = dot(m.p - ray.o, ray.d) * pr.inv_dd;
                if (t >= 0.0 && t <= limit && contains(box, m.p, resolution)) {
                    Hit r;
                    r.set(t, X.mu, X.mv, S);
                    if (!pc.trimmed || S.in_trim(r.u, r.v)) {
                        h = r;
                        if (any_hit) return;
                    }
                }
            }
            if (!drop) {
                if (c.verdict == RectCertificate::AtMostOne &&
                    std::max(0.0, std::min(X.hu, c.kr[0]) ) * std::min(X.hv, c.kr[1]) < 0.25 * X.hu * X.hv) {
                    // Krawczyk narrowed the part: its root, if any, is in K met with X
                    double u0 = std::max(X.mu - X.hu, X.mu + c.kc[0] - c.kr[0]),
                           u1 = std::min(X.mu + X.hu, X.mu + c.kc[0] + c.kr[0]),
                           v0 = std::max(X.mv - X.hv, X.mv + c.kc[1] - c.kr[1]),
                           v1 = std::min(X.mv + X.hv, X.mv + c.kc[1] + c.kr[1]);
                    /* Met with X, K is empty only by rounding (the test above
                       allows for it): its root lies on X's border, as where
                       two patches share an edge; keep that point */
                    if (u0 > u1) u0 = u1 = clamp(X.mu + c.kc[0], X.mu - X.hu, X.mu + X.hu);
                    if (v0 > v1) v0 = v1 = clamp(X.mv + c.kc[1], X.mv - X.hv, X.mv + X.hv);
                    if (n < SearchStack)
                        parts[n++] = { 0.5 * (u0 + u1), 0.5 * (v0 + v1), 0.5 * (u1 - u0), 0.5 * (v1 - v0), c.t_lo };
                    else
                        VECSURF_COUNT(stackfull);
                } else if (n + 2 <= SearchStack) {
                    // Split across the side along which F spans more (F_u,
                    // F_v as bounded over the part: at a pole F_v vanishes
                    // at the middle, not across the part)
                    double lu = 0.0, lv = 0.0;
                    for (int a = 0; a < 3; ++a) {
                        lu = std::max(lu, std::abs(m.fu[a]) + x.ru[a]);
                        lv = std::max(lv, std::abs(m.fv[a]) + x.rv[a]);
                    }
                    double hu = X.hu, hv = X.hv;
                    // Nearer child on top (depth first, front to back): its
                    // middle's t on the linear model decides
                    bool along_u = (lu + 1e-300) * hu >= (lv + 1e-300) * hv;
                    double slope = dot(ray.d, along_u ? m.fu : m.fv);
                    double sign = slope > 0 ? 1.0 : -1.0;  // the far child lies this way
                    Part far_part = along_u ? Part{ X.mu + sign * 0.5 * hu, X.mv, 0.5 * hu, hv, c.t_lo }
                                            : Part{ X.mu, X.mv + sign * 0.5 * hv, hu, 0.5 * hv, c.t_lo };
                    Part near_part = along_u ? Part{ X.mu - sign * 0.5 * hu, X.mv, 0.5 * hu, hv, c.t_lo }
                                             : Part{ X.mu, X.mv - sign * 0.5 * hv, hu, 0.5 * hv, c.t_lo };
                    // A half the part's own model already clears costs no evaluation
                    if (!cleared(pr, m, x, far_part, limit)) parts[n++] = far_part;
                    if (!cleared(pr, m, x, near_part, limit)) parts[n++] = near_part;
                } else {
                    VECSURF_COUNT(stackfull);
                }
            }
            // The next part (depth first); one that begins beyond the nearest root is done
            do {
                if (n == 0) return;
                X = parts[--n];
            } while (X.t > std::min(ray.maxt, h.t));
            if (++visited > MaxBoxes) {
                VECSURF_COUNT(overflow);
                return;
            }
            VECSURF_COUNT(boxes);
            x = local_model(pc, X.mu, X.mv, X.hu, X.hv, nullptr);
            m = x.at;
            if (!pc.twice_differentiable) m = S.eval(X.mu, X.mv);  // F_u, F_v at the middle for the split, not the enclosures'
            c = certify(pr, x);
            /* Where t alone cannot drop the part (it reaches back to the
               origin, or past the nearest root found), the side of its
               tangent plane may */
            if (x.second && c.verdict != RectCertificate::NoRoot &&
                (c.t_lo < pr.origin_zone || (h.valid() && c.t_hi >= h.t && c.t_lo < h.t)) &&
                !RectCertificate::tangent_plane(ray.o, ray.d, x.at, Span::around(X.hu + x.eu, X.hv + x.ev), x.slack, x.second,
                                                c.t_lo, c.t_hi))
                c.verdict = RectCertificate::NoRoot;
            /* A part the ray passes by, where F keeps to one side of the
               plane through the ray parallel to the tangent plane at the
               middle (a ray passing a convex part near its silhouette) */
            if (x.second && c.verdict == RectCertificate::Unknown) {
                Vec3 n = cross(x.at.fu, x.at.fv);
                n = n - ray.d * (dot(n, ray.d) * pr.inv_dd);
                double t_lo = c.t_lo, t_hi = c.t_hi;
                if (!RectCertificate::plane_bound(n, ray.o, ray.d, x.at, Span::around(X.hu + x.eu, X.hv + x.ev), x.slack, x.second,
                                                  t_lo, t_hi))
                    c.verdict = RectCertificate::NoRoot;
            }
        }
    }

    /**
     * Does the model of a part (F, F_u, F_v at its middle m, its remainder
     * rem) already show that its sub-part Y holds no root, or none in
     * [origin zone, limit]? For x in Y, G(x) = G(m) + J(m) (x - m) + R with
     * |R| bounded by the part's remainder: if that cannot reach 0 (or t
     * cannot reach the range), Y is cleared without evaluating F.
     */
    bool cleared(const PreparedRay &pr, const SurfacePoint &m, const LocalModel &x,
                 const SearchPart &Y, double limit) const {
        const double du = Y.mu - x.mu, dv = Y.mv - x.mv;
        const Vec3 *rows[3] = { &pr.e1, &pr.e2, &pr.ray.d };
        const Vec3 w = m.p - pr.ray.o;
        for (int r = 0; r < 3; ++r) {
            const Vec3 &n = *rows[r];
            const Vec3 an = RectCertificate::abs3(n);
            const double s = RectCertificate::l1(n);
            const double ju = dot(n, m.fu), jv = dot(n, m.fv);
            const double g = dot(n, w) + ju * du + jv * dv + dot(n, x.sag);
            const double spread = (std::abs(ju) * (Y.hu + x.eu) + std::abs(jv) * (Y.hv + x.ev) + dot(an, x.rem)) *
                                      (1 + RectCertificate::Round) +
                                  x.slack * s +
                                  RectCertificate::Round * (std::abs(g) + s * (norm(w) + std::abs(ju * du) + std::abs(jv * dv)) +
                                                            dot(an, RectCertificate::abs3(x.sag)));
            if (r < 2) {
                if (std::abs(g) > spread) return true;
            } else {
                double t_lo = (g - spread) * pr.inv_dd, t_hi = (g + spread) * pr.inv_dd;
                if (t_hi < pr.origin_zone || t_lo > limit) return true;
            }
        }
        return false;
    }

    /// The one root of a part that proves exactly one: Newton from the
    /// middle of K, kept in the part, then the simplified Newton step
    /// x - Y G(x), a contraction there. A hit if it lies in [0, maxt] and the box.
    bool polish(const PreparedRay &pr, const Piece &pc, double mu, double mv, double hu, double hv,
                const RectCertificate &c, const Box &box, Hit &out) const {
        const Surface &S = m_s[pc.surface];
        const RayD &r = pr.ray;
        const double u0 = mu - hu, u1 = mu + hu, v0 = mv - hv, v1 = mv + hv;
        double u = clamp(mu + c.kc[0], u0, u1), v = clamp(mv + c.kc[1], v0, v1);
        const double tol = 1e-9 * m_tree.scale;
        bool converged = false;
        SurfacePoint e;
        for (int it = 0; it < 48 && !converged; ++it) {
            VECSURF_COUNT(evals);
            e = S.eval(u, v);
            Vec3 w = e.p - r.o;
            double g1 = dot(pr.e1, w), g2 = dot(pr.e2, w), du, dv;
            double j11 = dot(pr.e1, e.fu), j12 = dot(pr.e1, e.fv), j21 = dot(pr.e2, e.fu),
                   j22 = dot(pr.e2, e.fv), det = j11 * j22 - j12 * j21;
            if (it < 8 && std::abs(det) > 0.0) {
                du = (j12 * g2 - j22 * g1) / det;
                dv = (j21 * g1 - j11 * g2) / det;
            } else {
                du = -(c.Y[0][0] * g1 + c.Y[0][1] * g2);
                dv = -(c.Y[1][0] * g1 + c.Y[1][1] * g2);
            }
            double nu = clamp(u + du, u0, u1), nv = clamp(v + dv, v0, v1);
            converged = std::abs(nu - u) * norm(e.fu) + std::abs(nv - v) * norm(e.fv) <= tol;
            u = nu;
            v = nv;
        }
        if (!converged) return false;
        e = S.eval(u, v);
        double t = dot(e.p - r.o, r.d) * pr.inv_dd;
        if (!(t >= 0.0 && t <= r.maxt) || !contains(box, e.p, 0.0)) return false;
        out.set(t, u, v, S);
        return true;
    }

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
        c.phi_c = c.scale * ((c.radial_is_v ? pc.cu() : pc.cv()) - c.a0);
        // The far side of the rectangle grown by half, within the range
        double far = c.radial_is_v ? (k == Surface::VMin ? c.vhi : c.vlo)
                                   : (k == Surface::UMin ? c.uhi : c.ulo);
        c.rho_max = c.sign * (far - c.edge);
        return c;
    }

    /// Newton from one seed; writes `out` where it hits. `patience`: how many
    /// steps in a row may fail to lower the residual.
    Outcome newton(const PreparedRay &pr, const Piece &pc, std::pair<double, double> uv0,
                   const Box &box, Hit &out, double patience) const {
        const Surface &S = m_s[pc.surface];
        Outcome st = run(pr, pc, chart_of(pc, S, false), uv0, box, out, patience);
        if (pc.pole == NoPole || st.hit || st.elsewhere) return st;
        /* On a piece that reaches a collapsed edge, a run that found nothing may
           have been stopped by the edge itself, the root lying across the
           point: the same seed again, in Cartesian coordinates about it, and
           polished in (u, v) from where it ended: only that root counts (at an
           apex the polar chart is not smooth, and its linearization cannot be
           trusted) */
        Hit across = out;
        if (!run(pr, pc, chart_of(pc, S, true), uv0, box, across, patience).hit) return st;
        return run(pr, pc, chart_of(pc, S, false), { across.u_unwrapped, across.v_unwrapped }, box,
                   out, patience);
    }

    /// One run of Newton's method in `chart`.
    Outcome run(const PreparedRay &pr, const Piece &pc, const Chart &chart,
                std::pair<double, double> uv0, const Box &box, Hit &out, double patience) const {
        const RayD &r = pr.ray;
        VECSURF_COUNT(newton);
#if defined(VECSURF_SEED_LOG)
        if (newton_seeds) newton_seeds->push_back({ r.o, r.d, pr.e1, pr.e2, r.maxt, uv0.first, uv0.second });
#endif
        const Surface &S = m_s[pc.surface];
        double u = uv0.first, v = uv0.second, x, y;
        chart.from_param(u, v, x, y);

        const double quadratic = 1e-5 * m_tree.scale;
        SurfacePoint last;
        double last_u = u, last_v = v;
        Vec3 p;                 // the last point evaluated (or its linearization)
        double ue = u, ve = v;  // where p was evaluated
        double g = 0.0, g_best = std::numeric_limits<double>::infinity(), worse = 0.0;
        double t_last = std::numeric_limits<double>::quiet_NaN(), dt_last = t_last;
        int linear_steps = 0;  // steps in a row that closed in on a tangency linearly
        bool converged = false, elsewhere = false, diverged = false;
        for (int it = 0; it < MaxNewtonSteps; ++it) {
            VECSURF_COUNT(evals);
            chart.to_param(x, y, u, v);
            SurfacePoint e = S.eval(u, v);
            last = e;
            last_u = u;
            last_v = v;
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
            {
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
        o.last = last;
        o.last_u = last_u;
        o.last_v = last_v;
        o.evaluated = finite(last);
        // Not converged: accept the last evaluated point only if it lies on the
        // ray to float precision (a root found while the step stayed large)
        if (elsewhere || diverged) return o;
        if (!converged && !(g <= 1e-7 * m_tree.scale)) {
            VECSURF_COUNT(fails);
            return o;
        }
        double t = dot(p - r.o, r.d) * pr.inv_dd;
        bool in_range = t >= 0.0 && t <= r.maxt, in_box = contains(box, p, 0.0);
        if (in_range && pr.root_point && t < pr.root_point->t) *pr.root_point = { t, last_u, last_v, last };
        if (!in_range) VECSURF_COUNT(beyond);
        else if (!in_box) VECSURF_COUNT(outside);
        o.elsewhere = !(in_range && in_box);
        o.root = true;
        o.u = ue;
        o.v = ve;
        o.t = t;
        if (o.elsewhere) return o;
        VECSURF_COUNT(hits);
        o.hit = true;
        out.set(t, ue, ve, S);
        return o;
    }

    const std::vector<Surface> &m_s;
    const Tree &m_tree;
};

} // namespace vecsurf
