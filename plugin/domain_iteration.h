/*
    domain_iteration.h -- the ray/surface intersection inside one domain, and
    a front-to-back walk of the whole classification tree.

    Inside a domain the surface is one or a few pieces, each with a parameter
    rectangle and a linearization at its centre. For a ray o + t d the
    iteration solves o + t d = F(u, v) as two equations in (u, v): the ray is
    the intersection of two planes with normals e1, e2 perpendicular to d, and
    Newton's method drives (e1 . (F - o), e2 . (F - o)) to zero (Kajiya's
    formulation). Seeds are the points of the ray inside the piece's bounds,
    mapped to (u, v) through the linearization: the middle first, then the
    entry (a nearer root) or, failing that, the exit. Up to three roots per
    piece; the nearest one inside the domain and the ray's [0, maxt] is kept.
*/

#pragma once

#include "classification_tree.h"

namespace vecsurf {

struct RayD {
    Vec3 o, d;
    double maxt;
};

struct Hit {
    double t = std::numeric_limits<double>::infinity();
    double u = 0, v = 0;
    uint32_t domain = 0;
    bool valid() const { return t < std::numeric_limits<double>::infinity(); }
};

/// Ray against box; returns the parameter interval, empty if tmin > tmax.
inline void clip_box(const RayD &r, const Box &b, double &tmin, double &tmax) {
    for (int a = 0; a < 3; ++a) {
        double inv = 1.0 / r.d[a];
        double t0 = (b.lo[a] - r.o[a]) * inv, t1 = (b.hi[a] - r.o[a]) * inv;
        if (inv < 0) std::swap(t0, t1);
        // NaN (origin on a face of a zero direction component) keeps the interval
        tmin = t0 > tmin ? t0 : tmin;
        tmax = t1 < tmax ? t1 : tmax;
    }
}

class DomainIteration {
public:
    static constexpr int MaxNewtonSteps = 16;

    DomainIteration(const Surface &s, const Tree &tree) : m_s(s), m_tree(tree) { }

    /// The nearest root of o + t d = F(u, v) inside domain `index`, t in [0, maxt].
    Hit intersect_domain(const RayD &ray, uint32_t index) const {
        Hit best;
        const Domain &dom = m_tree.domains[index];
        double ta = 0, tb = ray.maxt;
        Box box = dom.box.expanded(m_tree.margin);
        clip_box(ray, box, ta, tb);
        if (!(ta <= tb)) return best;

        Frame f = frame(ray.d);
        for (uint32_t q = 0; q < dom.piece_count; ++q) {
            const Piece &pc = m_tree.pieces[m_tree.piece_index[dom.piece_begin + q]];
            double pa = ta, pb = std::min(tb, best.t);
            clip_box(ray, pc.aabb, pa, pb);
            if (!(pa <= pb) || !clip_slab(ray, pc, pa, pb)) continue;

            Hit h;
            if (!newton(ray, f, pc, seed(ray, pc, 0.5 * (pa + pb)), box, h)) {
                Hit h2;
                if (newton(ray, f, pc, seed(ray, pc, pa), box, h2)) h = h2;
                else if (newton(ray, f, pc, seed(ray, pc, pb), box, h2)) h = h2;
            } else if (h.t > pa + root_separation(ray)) {
                Hit h2;  // a nearer root between the entry and the one found
                if (newton(ray, f, pc, seed(ray, pc, pa), box, h2) && h2.t < h.t) h = h2;
            }
            if (h.t < best.t) {
                best = h;
                best.domain = index;
            }
        }
        return best;
    }

    /// The nearest hit over all domains (the paper's own descent of the tree).
    Hit intersect_tree(const RayD &ray) const {
        Hit best;
        walk(ray, 0, best);
        return best;
    }

private:
    struct Frame {
        Vec3 e1, e2;
    };

    static Frame frame(const Vec3 &d) {
        // Two unit vectors perpendicular to d (Frisvad/Duff et al. basis)
        double len = norm(d);
        Vec3 n = d * (1.0 / len);
        double sign = std::copysign(1.0, n.z);
        double a = -1.0 / (sign + n.z), b = n.x * n.y * a;
        return { Vec3(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
                 Vec3(b, sign + n.y * n.y * a, -n.y) };
    }

    /// The ray's interval inside the slab h0 <= n0 . x <= h1 of the piece.
    static bool clip_slab(const RayD &r, const Piece &pc, double &pa, double &pb) {
        if (pc.n0.x == 0 && pc.n0.y == 0 && pc.n0.z == 0) return true;
        double ho = dot(pc.n0, r.o), hd = dot(pc.n0, r.d);
        if (hd == 0) return ho >= pc.h0 && ho <= pc.h1;
        double t0 = (pc.h0 - ho) / hd, t1 = (pc.h1 - ho) / hd;
        if (t0 > t1) std::swap(t0, t1);
        pa = std::max(pa, t0);
        pb = std::min(pb, t1);
        return pa <= pb;
    }

    /// Map the ray point at t to (u, v) through the piece's linearization.
    static std::pair<double, double> seed(const RayD &r, const Piece &pc, double t) {
        Vec3 q = r.o + r.d * t - pc.pc;
        double u = pc.cu + pc.pinv[0][0] * q.x + pc.pinv[0][1] * q.y + pc.pinv[0][2] * q.z;
        double v = pc.cv + pc.pinv[1][0] * q.x + pc.pinv[1][1] * q.y + pc.pinv[1][2] * q.z;
        return { clamp(u, pc.u0, pc.u1), clamp(v, pc.v0, pc.v1) };
    }

    static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

    /// Two roots closer than this along the ray are one root.
    double root_separation(const RayD &r) const { return 1e-7 * m_tree.scale / norm(r.d); }

    bool newton(const RayD &r, const Frame &f, const Piece &pc, std::pair<double, double> uv0,
                const Box &box, Hit &out) const {
        auto [u, v] = uv0;
        // The iteration may leave the piece's rectangle by half its size
        double su = 0.5 * (pc.u1 - pc.u0), sv = 0.5 * (pc.v1 - pc.v0);
        double ulo = pc.u0 - su, uhi = pc.u1 + su, vlo = pc.v0 - sv, vhi = pc.v1 + sv;
        if (!m_s.wrap_u) { ulo = std::max(ulo, m_s.u_min); uhi = std::min(uhi, m_s.u_max); }
        if (!m_s.wrap_v) { vlo = std::max(vlo, m_s.v_min); vhi = std::min(vhi, m_s.v_max); }

        const double tol = 1e-10 * m_tree.scale;
        SurfacePoint sp;
        double g1 = 0, g2 = 0;
        bool converged = false;
        for (int it = 0; it < MaxNewtonSteps; ++it) {
            sp = m_s.eval(u, v);
            Vec3 w = sp.p - r.o;
            g1 = dot(f.e1, w);
            g2 = dot(f.e2, w);
            double j11 = dot(f.e1, sp.fu), j12 = dot(f.e1, sp.fv),
                   j21 = dot(f.e2, sp.fu), j22 = dot(f.e2, sp.fv);
            double det = j11 * j22 - j12 * j21;
            if (!(std::abs(det) > 0)) break;
            double du = -(j22 * g1 - j12 * g2) / det, dv = -(-j21 * g1 + j11 * g2) / det;
            double step = std::abs(du) * norm(sp.fu) + std::abs(dv) * norm(sp.fv);
            double nu = clamp(u + du, ulo, uhi), nv = clamp(v + dv, vlo, vhi);
            if (std::hypot(g1, g2) <= tol && step <= tol) {
                converged = true;
                break;
            }
            if (nu == u && nv == v) break;  // pinned at the border, no progress
            u = nu;
            v = nv;
            if (!std::isfinite(u) || !std::isfinite(v)) return false;
        }
        if (!converged) {
            // Accept the last iterate if it lies on the ray to float precision
            sp = m_s.eval(u, v);
            Vec3 w = sp.p - r.o;
            g1 = dot(f.e1, w);
            g2 = dot(f.e2, w);
            if (!(std::hypot(g1, g2) <= 1e-7 * m_tree.scale)) return false;
        }
        double t = dot(sp.p - r.o, r.d) / dot(r.d, r.d);
        if (!(t >= 0 && t <= r.maxt) || !box.contains(sp.p)) return false;
        out.t = t;
        out.u = m_s.wrap_u_value(u);
        out.v = m_s.wrap_v_value(v);
        return true;
    }

    void walk(const RayD &ray, uint32_t node, Hit &best) const {
        const Node &nd = m_tree.nodes[node];
        double ta = 0, tb = std::min(ray.maxt, best.t);
        clip_box(ray, nd.box.expanded(m_tree.margin), ta, tb);
        if (!(ta <= tb)) return;
        if (nd.first_child < 0) {
            if (nd.domain >= 0) {
                RayD r = ray;
                r.maxt = std::min(ray.maxt, best.t);
                Hit h = intersect_domain(r, (uint32_t) nd.domain);
                if (h.t < best.t) best = h;
            }
            return;
        }
        for (int c = 0; c < 8; ++c) walk(ray, (uint32_t) nd.first_child + c, best);
    }

    const Surface &m_s;
    const Tree &m_tree;
};

} // namespace vecsurf
