/*
    sampling_step.h -- stage 1 of the method and the first task of stage 2:
    the sampling step dp of (8), and the samples (9)-(10) of every surface of
    a figure on a grid of that step, with their unit normals.

    Every point of a surface then lies within L_min gamma / 2 of a sample:
    that margin is what the later stages and the iteration allow for.
*/

#pragma once

#include "tree/classification_tree.h"
#include "tree/parallel.h"

#include <atomic>
#include <sstream>

namespace vecsurf {

class SampleGrid {
public:
    /// The sample grid (10) of one surface of the figure: its samples are
    /// numbered offset + k nv + l, k along u, l along v.
    struct Grid {
        uint32_t nu = 0, nv = 0;
        double du = 0, dv = 0;
        uint64_t offset = 0;
        double u_of(const Surface &s, uint32_t k) const { return s.u_min + du * k; }
        double v_of(const Surface &s, uint32_t l) const { return s.v_min + dv * l; }
    };

    /// Surface g of sample i, and its (k, l) on that surface's grid.
    struct Where {
        uint32_t g, k, l;
    };
    Where locate(uint64_t i) const {
        uint32_t g = 0;
        if (m_grid.size() > 1)
            g = (uint32_t) (std::upper_bound(m_grid_end.begin(), m_grid_end.end(), i) -
                            m_grid_end.begin());
        uint64_t local = i - m_grid[g].offset;
        return { g, (uint32_t) (local / m_grid[g].nv), (uint32_t) (local % m_grid[g].nv) };
    }

    /// `params.min_distance` may be raised to fit `default_sample_budget`.
    SampleGrid(const std::vector<Surface> &surfaces, TreeParameters &params, TreeStats &stats)
        : m_s(surfaces), m_p(params), m_stats(stats) { }

    // ---------------------------------------------------------------
    //  Stage 1: the sampling step (8)
    // ---------------------------------------------------------------
    /* dF = F_u du + F_v dv is a sum, so |dF| <= dp (|F_u| + |F_v|) whatever
       the angle between F_u and F_v: this bound is safe for either sign in
       (6)-(7). Its maximum over the parameter ranges is estimated on a dense
       grid and enlarged by 10%. Each surface of a figure gets its own step
       from its own maximum: (3) holds for each. */
    void sampling_step() {
        const int G = m_s.size() > 1 ? 65 : 257;
        std::vector<double> dmax(m_s.size(), 0.0);
        for (size_t g = 0; g < m_s.size(); ++g) {
            const Surface &s = m_s[g];
            for (int i = 0; i < G; ++i)
                for (int j = 0; j < G; ++j) {
                    double u = s.u_min + (s.u_max - s.u_min) * i / (G - 1),
                           v = s.v_min + (s.v_max - s.v_min) * j / (G - 1);
                    SurfacePoint sp = s.eval(u, v);
                    double d = norm(sp.fu) + norm(sp.fv);
                    if (!std::isfinite(d) || !std::isfinite(sp.p.x) || !std::isfinite(sp.p.y) ||
                        !std::isfinite(sp.p.z))
                        throw TreeError(not_finite_message(g, u, v));
                    dmax[g] = std::max(dmax[g], d);
                }
            if (!(dmax[g] > 0))
                throw TreeError(std::string(m_s.size() > 1 ? "a surface of the figure (" +
                                                                 std::to_string(g) + ")"
                                                           : "the surface") +
                                " does not depend on u or v (F_u = F_v = 0 everywhere): it "
                                "is a single point, check x, y and z");
            dmax[g] *= 1.1;
        }

        m_grid.assign(m_s.size(), Grid());
        double count = 0;
        auto grid = [&] {
            count = 0;
            for (size_t g = 0; g < m_s.size(); ++g) {
                const Surface &s = m_s[g];
                double dp = m_p.min_distance * m_p.gamma / dmax[g];
                double nu = std::ceil((s.u_max - s.u_min) / dp),
                       nv = std::ceil((s.v_max - s.v_min) / dp);
                if (!s.wrap_u) nu += 1;
                if (!s.wrap_v) nv += 1;
                nu = std::max(nu, 3.0);
                nv = std::max(nv, 3.0);
                count += nu * nv;
                m_grid[g].nu = nu < 4e9 ? (uint32_t) nu : 0;
                m_grid[g].nv = nv < 4e9 ? (uint32_t) nv : 0;
            }
        };
        grid();
        if (m_p.default_sample_budget > 0)
            for (int i = 0; i < 8 && count > (double) m_p.default_sample_budget; ++i) {
                m_p.min_distance *= std::sqrt(count / (double) m_p.default_sample_budget) * 1.001;
                grid();
            }
        double dp_min = m_p.min_distance * m_p.gamma / *std::max_element(dmax.begin(), dmax.end());
        if (count > (double) m_p.max_samples) {
            std::ostringstream oss;
            oss << "the sampling step dp = " << dp_min << " from (8) needs ";
            if (m_s.size() == 1)
                oss << m_grid[0].nu << " x " << m_grid[0].nv << " = ";
            oss << (uint64_t) count << " samples, more than max_samples = " << m_p.max_samples
                << ". Increase 'gamma' (now " << m_p.gamma << " rad) or 'min_distance' (now "
                << m_p.min_distance << "), or raise 'max_samples'";
            throw TreeError(oss.str());
        }
        uint64_t offset = 0;
        m_grid_end.clear();
        for (size_t g = 0; g < m_s.size(); ++g) {
            const Surface &s = m_s[g];
            Grid &gr = m_grid[g];
            gr.du = (s.u_max - s.u_min) / (s.wrap_u ? gr.nu : gr.nu - 1);
            gr.dv = (s.v_max - s.v_min) / (s.wrap_v ? gr.nv : gr.nv - 1);
            gr.offset = offset;
            offset += (uint64_t) gr.nu * gr.nv;
            m_grid_end.push_back(offset);
        }
        m_samples = offset;

        auto &st = m_stats;
        st.dp = dp_min;
        st.du = m_grid[0].du;
        st.dv = m_grid[0].dv;
        st.denominator = dmax[0];
        st.min_distance = m_p.min_distance;
        st.samples_u = m_grid[0].nu;
        st.samples_v = m_grid[0].nv;
        st.samples = m_samples;
        st.surfaces = m_s.size();
    }

    std::string not_finite_message(size_t g, double u, double v) const {
        std::ostringstream oss;
        oss << (m_s.size() > 1 ? "surface " + std::to_string(g) + " of the figure"
                               : std::string("the surface"))
            << " is not finite at u = " << u << ", v = " << v
            << ": an expression is undefined there (sqrt or log of a negative value, "
               "division by zero, ...). Restrict u_min/u_max/v_min/v_max to where x, y "
               "and z are defined";
        return oss.str();
    }

    // ---------------------------------------------------------------
    //  Stage 2, task 1: the samples (9)-(10)
    // ---------------------------------------------------------------

    std::vector<std::pair<uint32_t, uint32_t>> rows() const {
        std::vector<std::pair<uint32_t, uint32_t>> r;
        for (uint32_t g = 0; g < m_grid.size(); ++g)
            for (uint32_t k = 0; k < m_grid[g].nu; ++k) r.push_back({ g, k });
        return r;
    }

    void evaluate_samples() {
        size_t n = (size_t) m_samples;
        m_pos.resize(3 * n);
        m_nrm.resize(3 * n);
        // Positions relative to a centre, in float: keeps precision far from the origin
        const Surface &s0 = m_s[0];
        m_origin = s0.eval(0.5 * (s0.u_min + s0.u_max), 0.5 * (s0.v_min + s0.v_max)).p;
        bool trimmed = false;
        for (const Surface &s : m_s) trimmed |= (bool) s.trim;
        m_absent.assign(trimmed ? n : 0, 0);
        std::atomic<bool> bad{ false };
        std::atomic<uint64_t> bad_at{ 0 };
        auto all_rows = rows();
        parallel_for((uint32_t) all_rows.size(), m_p.threads, [&](uint32_t rb, uint32_t re) {
            std::vector<Surface::ScalarJet> regs;
            for (uint32_t r = rb; r < re; ++r) {
                auto [g, k] = all_rows[r];
                const Surface &s = m_s[g];
                const Grid &gr = m_grid[g];
                regs.resize(std::max(regs.size(), s.program.size()));
                s.begin_row(gr.u_of(s, k), regs.data());
                for (uint32_t l = 0; l < gr.nv; ++l) {
                    SurfacePoint sp = s.eval_in_row(gr.u_of(s, k), gr.v_of(s, l), regs.data());
                    size_t i = (size_t) (gr.offset + (uint64_t) k * gr.nv + l);
                    Vec3 q = sp.p - m_origin;
                    Vec3 nn = cross(sp.fu, sp.fv);
                    double len = norm(nn);
                    if ((!std::isfinite(q.x + q.y + q.z) || !std::isfinite(len)) && !absent(i)) {
                        bad = true;
                        bad_at = i;
                    }
                    // A singular sample (F_u x F_v vanishes against |F_u| |F_v|, as
                    // at a pole) keeps a zero normal: no direction to judge by
                    if (s.trim && outside_trim(s, gr, gr.u_of(s, k), gr.v_of(s, l), sp)) m_absent[i] = 1;
                    bool singular = is_singular(sp.fu, sp.fv);
                    double sc = (!singular && std::isfinite(len)) ? 1.0 / len : 0.0;
                    for (int a = 0; a < 3; ++a) {
                        m_pos[3 * i + a] = (float) q[a];
                        m_nrm[3 * i + a] = (float) (nn[a] * sc);
                    }
                }
            }
        });
        if (bad) {
            Where w = locate(bad_at);
            const Surface &s = m_s[w.g];
            throw TreeError(not_finite_message(w.g, m_grid[w.g].u_of(s, w.k),
                                               m_grid[w.g].v_of(s, w.l)));
        }
        flatten_noise();
    }

    /* A coordinate constant but for rounding (v / v, u^0) jitters by a few
       ulps: every sample would be an extremum, splitting the octree to
       max_depth. One whose samples all lie within 2^-44 of the largest
       coordinate (a few hundred ulps) and 2^-30 of the box is made constant.
       Only a whole coordinate: the noise of sin(2 pi) on a Moebius seam keeps
       its two ridges apart. */
    void flatten_noise() {
        const size_t n = (size_t) m_samples;
        double lo[3] = { 1e300, 1e300, 1e300 }, hi[3] = { -1e300, -1e300, -1e300 };
        for (size_t i = 0; i < n; ++i)
            for (int a = 0; a < 3 && !absent(i); ++a) {
                lo[a] = std::min(lo[a], (double) m_pos[3 * i + a]);
                hi[a] = std::max(hi[a], (double) m_pos[3 * i + a]);
            }
        double magnitude = 0, size = 0;
        for (int a = 0; a < 3; ++a) {
            magnitude = std::max(magnitude, std::abs(m_origin[a]) +
                                                std::max(std::abs(lo[a]), std::abs(hi[a])));
            size = std::max(size, hi[a] - lo[a]);
        }
        const double noise = std::min(std::ldexp(magnitude, -44), std::ldexp(size, -30));
        for (int a = 0; a < 3; ++a) {
            if (hi[a] - lo[a] > 0 && hi[a] - lo[a] <= noise)
                for (size_t i = 0; i < n; ++i) m_pos[3 * i + a] = 0.f;
        }
    }

    /* A sample's cell of the grid, one step each way and the tolerance's
       worth of parameters beyond (by the smaller of the derivatives' lengths
       there, halved for their change across the cell), against the face's
       trim: the points the sample stands for are wholly outside. */
    static bool outside_trim(const Surface &s, const Grid &gr, double u, double v, const SurfacePoint &sp) {
        double tol = s.trim->tolerance * s.trim_scale;
        double lu = norm(sp.fu), lv = norm(sp.fv);
        double ru = 2.0 * gr.du + (lu > 0 ? 2.0 * tol / lu : 1e300),
               rv = 2.0 * gr.dv + (lv > 0 ? 2.0 * tol / lv : 1e300);
        ru = std::min(ru, s.u_max - s.u_min);
        rv = std::min(rv, s.v_max - s.v_min);
        return s.trim_class(u - ru, u + ru, v - rv, v + rv) == Trim::Outside;
    }

    // Neighbour (k + dk, l + dl) of a sample of surface g, with wrap-around;
    // false if none (grids of different surfaces are not joined, and a sample
    // left out of a trimmed face has no neighbours).
    bool neighbour(uint32_t g, uint32_t k, uint32_t l, int dk, int dl, uint32_t &out) const {
        const Grid &gr = m_grid[g];
        int64_t kk = (int64_t) k + dk, ll = (int64_t) l + dl;
        if (kk < 0 || kk >= gr.nu) {
            if (!m_s[g].wrap_u) return false;
            kk = (kk + gr.nu) % gr.nu;
        }
        if (ll < 0 || ll >= gr.nv) {
            if (!m_s[g].wrap_v) return false;
            ll = (ll + gr.nv) % gr.nv;
        }
        out = (uint32_t) (gr.offset + (uint64_t) kk * gr.nv + (uint64_t) ll);
        return !absent(out);
    }

    /// A sample of a trimmed face that is left out: every point within a
    /// grid step of it (and the trim's tolerance beyond) lies outside the
    /// face's region, so no domain needs it.
    bool absent(size_t i) const { return !m_absent.empty() && m_absent[i]; }

    Vec3 sample_pos(uint32_t i) const {
        return { m_pos[3 * (size_t) i], m_pos[3 * (size_t) i + 1], m_pos[3 * (size_t) i + 2] };
    }
    /// The unit normal of sample i; zero at a singular sample.
    const float *normal(uint32_t i) const { return &m_nrm[3 * (size_t) i]; }
    static bool is_zero(const float *n) { return n[0] == 0 && n[1] == 0 && n[2] == 0; }

    const Grid &grid(uint32_t g) const { return m_grid[g]; }
    size_t grid_count() const { return m_grid.size(); }
    /// One past the last sample of surface g.
    uint64_t grid_end(uint32_t g) const { return m_grid_end[g]; }
    uint64_t samples() const { return m_samples; }
    /// F at the centre of the first surface: the samples are stored relative to it.
    const Vec3 &origin() const { return m_origin; }
    /// L_min gamma: the bound on the gap between neighbouring samples.
    double margin() const { return m_p.min_distance * m_p.gamma; }
    const std::vector<float> &positions() const { return m_pos; }

    void release() {
        std::vector<float>().swap(m_pos);
        std::vector<float>().swap(m_nrm);
        std::vector<uint8_t>().swap(m_absent);
    }

private:
    const std::vector<Surface> &m_s;
    TreeParameters &m_p;
    TreeStats &m_stats;
    std::vector<Grid> m_grid;           // one per surface
    std::vector<uint64_t> m_grid_end;   // offset + size of each grid, for locate()
    uint64_t m_samples = 0;
    Vec3 m_origin;
    std::vector<float> m_pos, m_nrm;  // per sample, relative to m_origin
    std::vector<uint8_t> m_absent;    // per sample of a figure with trims: left out
};

} // namespace vecsurf
