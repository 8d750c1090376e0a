/*
    pieces.h -- what the per-domain iteration starts from. Inside a leaf the
    samples fall into connected pieces of surface (grid-connected, across
    wrapped parameters); each keeps its parameter rectangle, a quadratic
    Taylor model at its centre (the seeds), and conservative bounds (a box
    and a slab around its mean normal) that reject rays before iterating.
    A convex piece whose bounds of F'' do not show it is halved (refine):
    the iteration's cheapest proof needs them to.
*/

#pragma once

#include "tree/extremum_octree.h"
#include "trace/root_certificate.h"

namespace vecsurf {

class PieceMaker {
public:
    PieceMaker(const std::vector<Surface> &surfaces, const SampleGrid &grid,
               const ExtremumOctree &octree, const TreeParameters &params, Tree &tree)
        : m_s(surfaces), m_g(grid), m_o(octree), m_p(params), m_tree(tree) { }

    void make_pieces() {
        auto &D = m_tree.domains;
        // For every sample: its domain and its position in that domain's list
        std::vector<uint32_t> local((size_t) m_g.samples());
        std::vector<uint32_t> leaf_of((size_t) m_g.samples());
        parallel_for((uint32_t) D.size(), m_p.threads, [&](uint32_t db, uint32_t de) {
            for (uint32_t d = db; d < de; ++d)
                for (size_t s = m_o.sample_ranges()[d].first; s < m_o.sample_ranges()[d].second; ++s) {
                    leaf_of[m_o.sample_order()[s]] = d;
                    local[m_o.sample_order()[s]] = (uint32_t) (s - m_o.sample_ranges()[d].first);
                }
        });
        std::vector<std::vector<Piece>> per_domain(D.size());
        parallel_for((uint32_t) D.size(), m_p.threads, [&](uint32_t db, uint32_t de) {
            std::vector<uint32_t> parent;
            for (uint32_t d = db; d < de; ++d) {
                auto [b, e] = m_o.sample_ranges()[d];
                const uint32_t *idx = m_o.sample_order().data() + b;
                size_t n = e - b;
                parent.resize(n);
                std::iota(parent.begin(), parent.end(), 0u);
                auto find = [&](uint32_t x) {
                    while (parent[x] != x) x = parent[x] = parent[parent[x]];
                    return x;
                };
                const int dk[4] = { 1, 0, 1, 1 }, dl[4] = { 0, 1, 1, -1 };
                for (uint32_t s = 0; s < n; ++s) {
                    SampleGrid::Where w = m_g.locate(idx[s]);
                    for (int q = 0; q < 4; ++q) {
                        uint32_t j;
                        if (!m_g.neighbour(w.g, w.k, w.l, dk[q], dl[q], j) || leaf_of[j] != d)
                            continue;
                        parent[find(s)] = find(local[j]);
                    }
                }
                std::vector<std::vector<uint32_t>> comps;
                std::vector<int32_t> comp_of(n, -1);
                for (uint32_t s = 0; s < n; ++s) {
                    uint32_t r = find(s);
                    if (comp_of[r] < 0) {
                        comp_of[r] = (int32_t) comps.size();
                        comps.emplace_back();
                    }
                    comps[comp_of[r]].push_back(idx[s]);
                }
                for (auto &comp : comps)
                    refine(make_piece(comp), 0, per_domain[d]);
            }
        });
        for (size_t d = 0; d < D.size(); ++d) {
            D[d].piece_begin = (uint32_t) m_tree.piece_index.size();
            D[d].piece_count = (uint32_t) per_domain[d].size();
            for (auto &p : per_domain[d]) {
                m_tree.piece_index.push_back((uint32_t) m_tree.pieces.size());
                m_tree.pieces.push_back(p);
            }
        }
    }

    /// Smallest interval (in grid steps) covering indices on a ring of size n.
    static void ring_extent(const std::vector<uint32_t> &vals, uint32_t n, bool wraps,
                            int64_t &lo, int64_t &hi) {
        lo = *std::min_element(vals.begin(), vals.end());
        hi = *std::max_element(vals.begin(), vals.end());
        if (!wraps || lo == hi) return;
        // Leave out the largest gap between occupied indices around the ring
        std::vector<uint8_t> used(n, 0);
        for (uint32_t x : vals) used[x] = 1;
        int64_t best_gap = lo + (int64_t) n - hi, prev = lo, best_lo = lo, best_hi = hi;
        for (int64_t x = lo + 1; x <= hi; ++x) {
            if (!used[x]) continue;
            if (x - prev > best_gap) {
                best_gap = x - prev;
                best_lo = x;
                best_hi = prev + n;
            }
            prev = x;
        }
        lo = best_lo;
        hi = best_hi;
    }

    /// A piece from connected samples (all of one surface: grids of different
    /// surfaces are not joined).
    Piece make_piece(const std::vector<uint32_t> &samples) const {
        std::vector<uint32_t> ks, ls;
        ks.reserve(samples.size());
        ls.reserve(samples.size());
        Vec3 nsum;
        const uint32_t g = m_g.locate(samples[0]).g;
        const Surface &S = m_s[g];
        const SampleGrid::Grid &gr = m_g.grid(g);
        for (uint32_t i : samples) {
            ks.push_back((uint32_t) ((i - gr.offset) / gr.nv));
            ls.push_back((uint32_t) ((i - gr.offset) % gr.nv));
            for (int a = 0; a < 3; ++a) nsum[a] += m_g.normal(i)[a];
        }
        int64_t k0, k1, l0, l1;
        ring_extent(ks, gr.nu, S.wrap_u, k0, k1);
        ring_extent(ls, gr.nv, S.wrap_v, l0, l1);

        // One grid step around the samples: the surface between them and the next
        double u0 = S.u_min + gr.du * (k0 - 1), u1 = S.u_min + gr.du * (k1 + 1),
               v0 = S.v_min + gr.dv * (l0 - 1), v1 = S.v_min + gr.dv * (l1 + 1);
        if (!S.wrap_u) { u0 = std::max(u0, S.u_min); u1 = std::min(u1, S.u_max); }
        if (!S.wrap_v) { v0 = std::max(v0, S.v_min); v1 = std::min(v1, S.v_max); }
        double len = norm(nsum);
        return piece_over(g, u0, u1, v0, v1, len > 0 ? nsum * (1.0 / len) : Vec3());
    }

    /* Refinement. The iteration proves a root the nearest with one plane,
       the tangent plane at the root, where n . F'' (n the root's normal) is
       definite over the piece's enclosures of F''. On a convex or concave
       surface those enclosures can still fail it: at a pole F_vv vanishes
       while F_uv does not, and a wide rectangle decorrelates F_uu, F_uv,
       F_vv. Such a piece costs a search per ray (the sphere's caps: 80% of
       its searches). It is halved, across the side F maps longer, up to
       RefineLevels times, where the halves show the proof at a fifth more
       of a grid of points than the piece did; elsewhere (a parabolic line
       inside it) it stays whole, so the tree does not grow for nothing. */
    static constexpr int RefineLevels = 2;
    static constexpr int ProofGrid = 5;  ///< points per side where the proof is tried

    void refine(const Piece &pc, int level, std::vector<Piece> &out) const {
        const SampleGrid::Grid &gr = m_g.grid(pc.surface);
        const bool along_u = norm(pc.fu) * (pc.u1 - pc.u0) >= norm(pc.fv) * (pc.v1 - pc.v0);
        // Halves no narrower than two grid steps (the samples' resolution)
        const bool splittable = (along_u ? pc.u1 - pc.u0 : pc.v1 - pc.v0) >= 4.0 * (along_u ? gr.du : gr.dv);
        double before = 1.0;
        if (level >= RefineLevels || !splittable || !pc.twice_differentiable || !definite_at_centre(pc) ||
            (before = shown_fraction(pc)) >= 0.8) {
            out.push_back(pc);
            return;
        }
        const Surface &S = m_s[pc.surface];
        std::vector<Piece> halves;
        for (int half = 0; half < 2; ++half) {
            double u0 = pc.u0, u1 = pc.u1, v0 = pc.v0, v1 = pc.v1;
            if (along_u) (half ? u0 : u1) = pc.cu();
            else (half ? v0 : v1) = pc.cv();
            SurfacePoint c = S.eval(0.5 * (u0 + u1), 0.5 * (v0 + v1));
            Vec3 n = cross(c.fu, c.fv), n0(pc.n0);
            double len = norm(n);
            n = len > 0 ? n * ((dot(n, n0) < 0 ? -1.0 : 1.0) / len) : n0;
            refine(piece_over(pc.surface, u0, u1, v0, v1, n), level + 1, halves);
        }
        double after = 0;
        for (const Piece &h : halves) after += shown_fraction(h) / (double) halves.size();
        if (after >= before + 0.2) out.insert(out.end(), halves.begin(), halves.end());
        else out.push_back(pc);
    }

    /// Of a ProofGrid x ProofGrid grid of the piece's points, the share where
    /// n . F'' is definite over its enclosures, n the normal there (a point at
    /// a pole has no normal and asks nothing).
    double shown_fraction(const Piece &pc) const {
        const Surface &S = m_s[pc.surface];
        int shown = 0, asked = 0;
        for (int i = 0; i < ProofGrid; ++i)
            for (int j = 0; j < ProofGrid; ++j) {
                const double a = i / (ProofGrid - 1.0), b = j / (ProofGrid - 1.0);
                SurfacePoint c = S.eval(pc.u0 + a * (pc.u1 - pc.u0), pc.v0 + b * (pc.v1 - pc.v0));
                Vec3 n = cross(c.fu, c.fv);
                double len = norm(n);
                if (!(len > 0)) continue;
                Interval q[3];
                bool below, above;
                RectCertificate::curvature(n * (1.0 / len), &pc.uu_lo, q, below, above);
                ++asked;
                shown += below || above;
            }
        return asked ? shown / (double) asked : 1.0;
    }

    /// n0 . F'' of the centre's Taylor model is definite, with room to spare.
    static bool definite_at_centre(const Piece &pc) {
        const Vec3 n(pc.n0);
        const double a = dot(n, Vec3(pc.fuu)), b = dot(n, Vec3(pc.fuv)), c = dot(n, Vec3(pc.fvv));
        return a * c > 4.0 * b * b && a * c > 0.0;
    }

    /// A piece over the rectangle [u0, u1] x [v0, v1] of surface g, with mean
    /// normal n0 (unit, or zero where undefined).
    Piece piece_over(uint32_t g, double u0, double u1, double v0, double v1, const Vec3 &mean_normal) const {
        const Surface &S = m_s[g];
        Piece pc;
        pc.surface = g;
        pc.u0 = u0;
        pc.u1 = u1;
        pc.v0 = v0;
        pc.v1 = v1;
        // A piece not wholly inside its face's trim tests its roots against it
        pc.trimmed = S.trim_class(u0, u1, v0, v1) != Trim::Inside;
        // Around an edge collapsed to a point the iteration works in polar
        // coordinates about it (DomainIteration::PolarChart)
        pc.pole = NoPole;
        pc.cap = NoCap;  // (convex_caps.h names it)
        const bool reaches[4] = { pc.u0 <= S.u_min, pc.u1 >= S.u_max, pc.v0 <= S.v_min,
                                  pc.v1 >= S.v_max };
        for (int k = 0; k < 4 && pc.pole == NoPole; ++k)
            if (S.collapsed[k] && reaches[k]) pc.pole = (uint8_t) k;
        SurfacePoint c = S.eval(pc.cu(), pc.cv());
        pc.pc = c.p;
        pc.fu = c.fu;
        pc.fv = c.fv;
        // Second derivatives by central differences of the exact first ones
        // (a model for seeding only: the iteration itself uses the formula)
        double hu = 0.25 * (pc.u1 - pc.u0), hv = 0.25 * (pc.v1 - pc.v0);
        SurfacePoint a = S.eval(pc.cu() + hu, pc.cv()), b = S.eval(pc.cu() - hu, pc.cv());
        SurfacePoint e = S.eval(pc.cu(), pc.cv() + hv), f = S.eval(pc.cu(), pc.cv() - hv);
        pc.fuu = Vec3f((a.fu - b.fu) * (0.5 / hu));
        pc.fvv = Vec3f((e.fv - f.fv) * (0.5 / hv));
        pc.fuv = Vec3f(((a.fv - b.fv) * (0.5 / hu) + (e.fu - f.fu) * (0.5 / hv)) * 0.5);

        pc.n0 = Vec3f(mean_normal);
        Vec3 n0 = pc.n0;  // the stored (rounded) direction: the slab must hold for it
        /* Enclosures over the piece's whole rectangle X (interval.h): of F by
           the mean-value form F(c) + F_u(X) (u - cu) + F_v(X) (v - cv) met
           with F(X) itself, so that the box and the slab hold every point of
           the piece, however it folds between the samples; and bounds of the
           second derivatives, which the certificates of the iteration read. */
        RectBounds rb = S.bound(pc.u0, pc.u1, pc.v0, pc.v1);
        Interval du(-0.5 * (pc.u1 - pc.u0), 0.5 * (pc.u1 - pc.u0)),
                 dv(-0.5 * (pc.v1 - pc.v0), 0.5 * (pc.v1 - pc.v0));
        RectBounds2 second = S.second_bounds(pc.u0, pc.u1, pc.v0, pc.v1);
        // Across a seam where F_u or F_v jumps, Taylor's bound does not hold
        bool across_u = S.wrap_u && (pc.u0 < S.u_min || pc.u1 > S.u_max),
             across_v = S.wrap_v && (pc.v0 < S.v_min || pc.v1 > S.v_max);
        if ((across_u && !S.seam_smooth_u) || (across_v && !S.seam_smooth_v))
            for (int a = 0; a < 3; ++a) second.uu[a] = second.uv[a] = second.vv[a] = Interval::entire();
        Vec3 muu, muv, mvv;
        for (int a = 0; a < 3; ++a) {
            (&pc.uu_lo.x)[a] = round_down(second.uu[a].lo); (&pc.uu_hi.x)[a] = round_up(second.uu[a].hi);
            (&pc.uv_lo.x)[a] = round_down(second.uv[a].lo); (&pc.uv_hi.x)[a] = round_up(second.uv[a].hi);
            (&pc.vv_lo.x)[a] = round_down(second.vv[a].lo); (&pc.vv_hi.x)[a] = round_up(second.vv[a].hi);
            muu[a] = second.uu[a].mag();
            muv[a] = second.uv[a].mag();
            mvv[a] = second.vv[a].mag();
        }
        pc.twice_differentiable = std::isfinite(muu.x + muu.y + muu.z + muv.x + muv.y + muv.z + mvv.x + mvv.y + mvv.z);
        for (int a = 0; a < 3 && pc.twice_differentiable; ++a)
            for (const Vec3f *f = &pc.uu_lo; f <= &pc.vv_hi; ++f)
                pc.twice_differentiable &= std::isfinite((*f)[a]);
        pc.one_sided = false;
        if (pc.twice_differentiable) {
            Interval q[3];
            bool below, above;
            RectCertificate::curvature(Vec3(pc.n0), &pc.uu_lo, q, below, above);
            pc.one_sided = below || above;
        }
        // F(c) as evaluated carries rounding errors of its own
        const double slack = 1e-12 * m_tree.scale;
        Box fbox;
        Interval h(dot(n0, c.p));
        Interval hn_u(0.0), hn_v(0.0);
        /* ... and by Taylor's form F(c) + F_u(c) (u - cu) + F_v(c) (v - cv)
           + R, R = (F_uu du^2 + 2 F_uv du dv + F_vv dv^2) / 2 with the second
           derivatives' signed enclosures: du^2 >= 0, so where F_uu keeps a
           sign the sag lies on one side (half the symmetric bound's spread) */
        const double ru = du.hi, rv = dv.hi;  // the rectangle's half sides
        const Interval sq_u(0.0, ru * ru), sq_v(0.0, rv * rv), cr(-ru * rv, ru * rv);
        auto remainder = [&](const Interval &uu, const Interval &uv, const Interval &vv) {
            Interval r = (uu * sq_u + uv * cr * 2.0 + vv * sq_v) * 0.5;
            return Interval(r.lo - 1e-12 * std::abs(r.lo), r.hi + 1e-12 * std::abs(r.hi));
        };
        for (int a = 0; a < 3; ++a) {
            Interval mv = Interval(c.p[a]) + rb.fu[a] * du + rb.fv[a] * dv;
            Interval f = meet(mv, rb.p[a]);
            Interval rem = remainder(second.uu[a], second.uv[a], second.vv[a]);
            if (rem.finite()) {
                double lin = (std::abs(c.fu[a]) * ru + std::abs(c.fv[a]) * rv) * (1 + 1e-12);
                f = meet(f, Interval(c.p[a] - lin + rem.lo, c.p[a] + lin + rem.hi));
            }
            fbox.lo[a] = f.lo - slack;
            fbox.hi[a] = f.hi + slack;
            hn_u += rb.fu[a] * n0[a];
            hn_v += rb.fv[a] * n0[a];
        }
        Interval hp(0.0);
        for (int a = 0; a < 3; ++a) hp += rb.p[a] * n0[a];
        h = meet(h + hn_u * du + hn_v * dv, hp);
        if (pc.twice_differentiable) {
            Interval q[3];
            bool below, above;
            RectCertificate::curvature(n0, &pc.uu_lo, q, below, above);
            Interval rem = remainder(q[0], q[1], q[2]);
            double hc = dot(n0, c.p), lin = (std::abs(dot(n0, c.fu)) * ru + std::abs(dot(n0, c.fv)) * rv) * (1 + 1e-12);
            if (rem.finite())
                h = meet(h, Interval(hc - lin + rem.lo - 1e-12 * std::abs(hc), hc + lin + rem.hi + 1e-12 * std::abs(hc)));
        }
        pc.aabb = Boxf(fbox);
        pc.h0 = round_down(h.lo - slack);
        pc.h1 = round_up(h.hi + slack);
        return pc;
    }

private:
    const std::vector<Surface> &m_s;
    const SampleGrid &m_g;
    const ExtremumOctree &m_o;
    const TreeParameters &m_p;
    Tree &m_tree;
};

} // namespace vecsurf
