/*
    domain_iteration.h -- the ray/surface intersection inside one domain, and
    a walk of the whole classification tree (for direct calls from Python).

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
*/

#pragma once

#include "classification_tree.h"

namespace vecsurf {

// Build with -DVECSURF_COUNTERS to count the work of the iteration (see
// docs/performance.md); str(shape) then prints the counts.
#if defined(VECSURF_COUNTERS)
struct Counters {
    uint64_t domains = 0, pieces = 0, newton = 0, evals = 0, hits = 0, fails = 0, packets = 0,
             lanes = 0, beyond = 0, outside = 0;
};
inline Counters counters;
#define VECSURF_COUNT(x) (++counters.x)
#else
#define VECSURF_COUNT(x) ((void) 0)
#endif

struct RayD {
    Vec3 o, d;
    double maxt;
};

struct Hit {
    double t = std::numeric_limits<double>::infinity();
    double u = 0, v = 0;
    double u_unwrapped = 0, v_unwrapped = 0;  ///< as the iteration left them
    uint32_t domain = 0;
    bool valid() const { return t < std::numeric_limits<double>::infinity(); }
};

/// Ray against box; returns the parameter interval, empty if tmin > tmax.
inline void clip_box(const RayD &r, const Vec3 &inv_d, const Box &b, double &tmin, double &tmax) {
    for (int a = 0; a < 3; ++a) {
        double inv = inv_d[a];
        double t0 = (b.lo[a] - r.o[a]) * inv, t1 = (b.hi[a] - r.o[a]) * inv;
        if (inv < 0) std::swap(t0, t1);
        // NaN (origin on a face of a zero direction component) keeps the interval
        tmin = t0 > tmin ? t0 : tmin;
        tmax = t1 < tmax ? t1 : tmax;
    }
}

class DomainIteration {
public:
    static constexpr int MaxNewtonSteps = 12;

    DomainIteration(const std::vector<Surface> &s, const Tree &tree) : m_s(s), m_tree(tree) { }

    /// The nearest root of o + t d = F(u, v) inside domain `index`, t in [0, maxt].
    /// With `any_hit` (shadow rays) the first root found is returned.
    Hit intersect_domain(const RayD &ray, uint32_t index, bool any_hit = false) const {
        Hit best;
        VECSURF_COUNT(domains);
        const Domain &dom = m_tree.domains[index];
        double ta = 0, tb = ray.maxt;
        Box box = dom.box.expanded(m_tree.margin);
        Vec3 inv_d(1.0 / ray.d.x, 1.0 / ray.d.y, 1.0 / ray.d.z);
        clip_box(ray, inv_d, box, ta, tb);
        if (!(ta <= tb)) return best;

        Frame f;
        bool have_frame = false;  // built for the first piece the ray reaches
        double len_d = norm(ray.d), separation = 1e-7 * m_tree.scale / len_d;
        for (uint32_t q = 0; q < dom.piece_count; ++q) {
            const Piece &pc = m_tree.pieces[m_tree.piece_index[dom.piece_begin + q]];
            // Cull by the piece's bounds; seed on the ray's stretch in the bounds
            // grown by the margin (a grazing ray's roots may lie just outside
            // the stretch through the tight bounds, where Newton is poorly posed)
            double pa = ta, pb = std::min(tb, best.t);
            clip_box(ray, inv_d, Box(pc.aabb), pa, pb);
            if (!(pa <= pb) || !clip_slab(ray, pc, pa, pb)) continue;
            pa = ta;
            pb = std::min(tb, best.t);
            clip_box(ray, inv_d, Box(pc.aabb).expanded(m_tree.margin), pa, pb);
            clip_slab(ray, pc, pa, pb, m_tree.margin);
            VECSURF_COUNT(pieces);

            if (!have_frame) {
                f = frame(ray.d);
                have_frame = true;
            }
            Model model(ray, f, pc);
            Hit h;
            /* A ray steeper than the piece's normal cone crosses it at most once
               (the piece is a graph over the plane of n0): a root found outside
               the ray's range or the domain settles the piece. Only rays within
               the cone of tangency need more seeds. */
            bool single = std::abs(dot(ray.d, pc.n0)) > (double) pc.sin_spread * len_d;
            int patience = single ? 2 : 4;
            Status st = newton(ray, f, pc, model.seed(ray, pc, 0.5 * (pa + pb)), box, h, patience,
                               single);
            if (st == Status::Diverged || (st == Status::Elsewhere && !single)) {
                st = newton(ray, f, pc, model.seed(ray, pc, pa), box, h, patience, single);
                if (st == Status::Diverged || (st == Status::Elsewhere && !single))
                    st = newton(ray, f, pc, model.seed(ray, pc, pb), box, h, patience, single);
            }
            if (st != Status::Hit && !single && pc.singular) {
                // A grazing ray that none of the seeds on it reached, on a piece
                // around a singular point (where the model is poor and Newton's
                // basins are small): seeds spread over the piece
                for (int k = 0; k < 9 && st != Status::Hit; ++k) {
                    double su = (0.5 + k % 3) / 3.0, sv = (0.5 + k / 3) / 3.0;
                    st = newton(ray, f, pc, { pc.u0 + su * (pc.u1 - pc.u0),
                                              pc.v0 + sv * (pc.v1 - pc.v0) }, box, h, patience);
                }
            }
            bool found = st == Status::Hit;
            if (found && !any_hit && h.t > pa + separation && !single) {
                // The ray is within the piece's normal cone of tangency, so it may
                // cross the piece again before the root found: look from the entry
                // and from halfway to that root. Seeds are projected through the
                // tangent plane at the root found: the model would send a seed
                // between two close roots to either of them.
                Hit h2;
                double t1 = h.t;
                SurfacePoint at = m_s[pc.surface].eval(h.u_unwrapped, h.v_unwrapped);
                for (double ts : { pa, 0.5 * (pa + t1) })
                    if (newton(ray, f, pc, project(at, h, ray.o + ray.d * ts, pc), box, h2,
                               patience) == Status::Hit &&
                        h2.t < t1 - separation) {
                        h = h2;
                        break;
                    }
            }
            if (h.t < best.t) {
                best = h;
                best.domain = index;
                if (any_hit) break;
            }
        }
        return best;
    }

    /// The nearest hit over all domains: a descent of the tree, pruned by the
    /// nearest hit so far.
    Hit intersect_tree(const RayD &ray) const {
        Hit best;
        walk(ray, 0, m_tree.root, best);
        return best;
    }

private:
    struct Frame {
        Vec3 e1, e2;
    };
    friend struct Model;

    static Frame frame(const Vec3 &d) {
        // Two unit vectors perpendicular to d (Frisvad/Duff et al. basis)
        double len = norm(d);
        Vec3 n = d * (1.0 / len);
        double sign = std::copysign(1.0, n.z);
        double a = -1.0 / (sign + n.z), b = n.x * n.y * a;
        return { Vec3(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
                 Vec3(b, sign + n.y * n.y * a, -n.y) };
    }

    /// The ray's interval inside the slab h0 - grow <= n0 . x <= h1 + grow of the piece.
    static bool clip_slab(const RayD &r, const Piece &pc, double &pa, double &pb,
                          double grow = 0) {
        if (pc.n0.x == 0 && pc.n0.y == 0 && pc.n0.z == 0) return true;
        double ho = dot(r.o, pc.n0), hd = dot(r.d, pc.n0);
        double h0 = pc.h0 - grow, h1 = pc.h1 + grow;
        if (hd == 0) return ho >= h0 && ho <= h1;
        double t0 = (h0 - ho) / hd, t1 = (h1 - ho) / hd;
        if (t0 > t1) std::swap(t0, t1);
        pa = std::max(pa, t0);
        pb = std::min(pb, t1);
        return pa <= pb;
    }

    /// The piece's quadratic Taylor model in the ray's frame: the seeds are
    /// found on it (cheap: no formula involved), then polished on the formula.
    struct Model {
        double a0[2], au[2], av[2], auu[2], auv[2], avv[2];
        double gram_a, gram_b, gram_d, gram_det;  // [F_u F_v]^T [F_u F_v] at the centre

        Model(const RayD &r, const Frame &f, const Piece &pc) {
            gram_a = dot(pc.fu, pc.fu);
            gram_b = dot(pc.fu, pc.fv);
            gram_d = dot(pc.fv, pc.fv);
            gram_det = gram_a * gram_d - gram_b * gram_b;
            Vec3 w = pc.pc - r.o;
            const Vec3 *e[2] = { &f.e1, &f.e2 };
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
            double x = dot(pc.fu, q), y = dot(pc.fv, q), du = 0, dv = 0;
            if (std::abs(gram_det) > 0) {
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
                if (!(std::abs(det) > 0)) break;
                du = clamp(du - (jv[1] * g[0] - jv[0] * g[1]) / det, -hu, hu);
                dv = clamp(dv - (-ju[1] * g[0] + ju[0] * g[1]) / det, -hv, hv);
            }
            return { clamp(pc.cu + du, pc.u0, pc.u1), clamp(pc.cv + dv, pc.v0, pc.v1) };
        }
    };

    /// (u, v) of the point nearest to P on the tangent plane at a root.
    static std::pair<double, double> project(const SurfacePoint &at, const Hit &h, const Vec3 &P,
                                             const Piece &pc) {
        double a = dot(at.fu, at.fu), b = dot(at.fu, at.fv), d = dot(at.fv, at.fv);
        double det = a * d - b * b;
        if (!(std::abs(det) > 0)) return { h.u_unwrapped, h.v_unwrapped };
        Vec3 q = P - at.p;
        double x = dot(at.fu, q), y = dot(at.fv, q);
        double du = (d * x - b * y) / det, dv = (a * y - b * x) / det;
        return { clamp(h.u_unwrapped + du, pc.u0, pc.u1), clamp(h.v_unwrapped + dv, pc.v0, pc.v1) };
    }

    static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

    /// The outcome of one Newton run.
    enum class Status { Hit, Elsewhere, Diverged };

    /// Newton from one seed. Hit: a root in the domain and in [0, maxt];
    /// Elsewhere: a root, but outside them; Diverged: no root from this seed.
    /// `patience`: how many steps in a row may fail to lower the residual.
    /// `unique`: the ray crosses the piece at most once, so a root predicted
    /// to lie outside [0, maxt] or the domain settles the run early.
    Status newton(const RayD &r, const Frame &f, const Piece &pc, std::pair<double, double> uv0,
                  const Box &box, Hit &out, int patience, bool unique = false) const {
        VECSURF_COUNT(newton);
        const Surface &S = m_s[pc.surface];
        auto [u, v] = uv0;
        // The iteration may leave the piece's rectangle by half its size
        double su = 0.5 * (pc.u1 - pc.u0), sv = 0.5 * (pc.v1 - pc.v0);
        double ulo = pc.u0 - su, uhi = pc.u1 + su, vlo = pc.v0 - sv, vhi = pc.v1 + sv;
        if (!S.wrap_u) { ulo = std::max(ulo, S.u_min); uhi = std::min(uhi, S.u_max); }
        if (!S.wrap_v) { vlo = std::max(vlo, S.v_min); vhi = std::min(vhi, S.v_max); }

        const double quadratic = 1e-5 * m_tree.scale;
        SurfacePoint sp;
        double ue = u, ve = v;      // where sp was evaluated
        double g = 0, g_best = std::numeric_limits<double>::infinity();
        int worse = 0;
        bool converged = false;
        for (int it = 0; it < MaxNewtonSteps; ++it) {
            VECSURF_COUNT(evals);
            sp = S.eval(u, v);
            ue = u;
            ve = v;
            Vec3 w = sp.p - r.o;
            double g1 = dot(f.e1, w), g2 = dot(f.e2, w);
            g = std::sqrt(g1 * g1 + g2 * g2);
            // A miss: the residual stops falling (Newton converges monotonically
            // near a root; away from one it wanders)
            if (g < g_best) { g_best = g; worse = 0; }
            else if (++worse >= patience) break;
            double j11 = dot(f.e1, sp.fu), j12 = dot(f.e1, sp.fv),
                   j21 = dot(f.e2, sp.fu), j22 = dot(f.e2, sp.fv);
            double det = j11 * j22 - j12 * j21;
            if (!(std::abs(det) > 0)) break;
            double du = -(j22 * g1 - j12 * g2) / det, dv = -(-j21 * g1 + j11 * g2) / det;
            double step = std::abs(du) * norm(sp.fu) + std::abs(dv) * norm(sp.fv);
            double nu = clamp(u + du, ulo, uhi), nv = clamp(v + dv, vlo, vhi);
            if (step <= quadratic && nu == u + du && nv == v + dv) {
                // In Newton's quadratic regime the error after this step is
                // about step^2 / scale: take it, and F by its linearization
                ue = nu;
                ve = nv;
                sp.p = sp.p + sp.fu * du + sp.fv * dv;
                converged = true;
                break;
            }
            if (unique && nu == u + du && nv == v + dv) {
                /* Where the root will be: after this step Newton's error is at
                   most about kappa step^2 (kappa bounds the piece's curvature;
                   a factor 16 for safety). A root that is surely behind the
                   origin (a ray spawned from the surface), beyond maxt, or
                   outside the domain needs no more steps. */
                double err = 16.0 * (double) pc.kappa * step * step + 1e-7 * m_tree.scale;
                Vec3 p1 = sp.p + sp.fu * du + sp.fv * dv;
                double dd = dot(r.d, r.d), t1 = dot(p1 - r.o, r.d) / dd,
                       tol = err / std::sqrt(dd);
                if (err < 0.5 * step &&
                    (t1 < -tol || t1 > r.maxt + tol || !box.expanded(err).contains(p1))) {
                    VECSURF_COUNT(beyond);
                    return Status::Elsewhere;
                }
            }
            if (nu == u && nv == v) break;  // pinned at the border, no progress
            u = nu;
            v = nv;
            if (!std::isfinite(u) || !std::isfinite(v)) return Status::Diverged;
        }
        // Not converged: accept the last evaluated point only if it lies on the
        // ray to float precision (a root found while the step stayed large)
        if (!converged && !(g <= 1e-7 * m_tree.scale)) {
            VECSURF_COUNT(fails);
            return Status::Diverged;
        }
        u = ue;
        v = ve;
        double t = dot(sp.p - r.o, r.d) / dot(r.d, r.d);
        if (!(t >= 0 && t <= r.maxt)) { VECSURF_COUNT(beyond); return Status::Elsewhere; }
        if (!box.contains(sp.p)) { VECSURF_COUNT(outside); return Status::Elsewhere; }
        VECSURF_COUNT(hits);
        out.t = t;
        out.u_unwrapped = u;
        out.v_unwrapped = v;
        out.u = S.wrap_u_value(u);
        out.v = S.wrap_v_value(v);
        return Status::Hit;
    }

    void walk(const RayD &ray, uint32_t node, const Box &box, Hit &best) const {
        const Node &nd = m_tree.nodes[node];
        double ta = 0, tb = std::min(ray.maxt, best.t);
        Vec3 inv_d(1.0 / ray.d.x, 1.0 / ray.d.y, 1.0 / ray.d.z);
        clip_box(ray, inv_d, box.expanded(m_tree.margin), ta, tb);
        if (!(ta <= tb)) return;
        if (nd.first_child < 0) {
            for (uint32_t q = 0; nd.domain >= 0 && q < nd.domain_count; ++q) {
                RayD r = ray;
                r.maxt = std::min(ray.maxt, best.t);
                Hit h = intersect_domain(r, (uint32_t) nd.domain + q);
                if (h.t < best.t) best = h;
            }
            return;
        }
        for (int c = 0; c < 8; ++c)
            walk(ray, (uint32_t) nd.first_child + c, child_box(box, c), best);
    }

    const std::vector<Surface> &m_s;
    const Tree &m_tree;
};

} // namespace vecsurf
