/*
    classification_tree.h -- the classification description of a figure of
    one or more vector-defined surfaces (Gusyatin and Semikin, 2008): sampling
    step, octree of domains, split by extremum count, face-neighbour inclusion.
    A domain's L_surf lists the surfaces (and their parameter pieces) inside it.

    The result is kept in flat arrays (nodes, domains, pieces, piece indices)
    so that another implementation of the per-domain iteration (Dr.Jit, a
    GPU) can read it as it is.

    Stage 1  sampling_step()           dp from (8), safe for either sign of (6)
    Stage 2  build_octree()            samples (10) placed with (11), split while
                                       p_x OR p_y OR p_z (optionally: normals)
    Stage 3  include_face_neighbours() the majorant approach
    Seeds    make_pieces()             what the per-domain iteration starts from
*/

#pragma once

#include "surface.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstring>
#include <functional>
#include <mutex>
#include <numeric>
#include <sstream>
#include <thread>

namespace vecsurf {

struct Box {
    Vec3 lo, hi;
    Vec3 center() const { return (lo + hi) * 0.5; }
    Vec3 extent() const { return hi - lo; }
    Box expanded(double m) const { return { lo - Vec3(m, m, m), hi + Vec3(m, m, m) }; }
    bool contains(const Vec3 &p) const {
        return p.x >= lo.x && p.x <= hi.x && p.y >= lo.y && p.y <= hi.y &&
               p.z >= lo.z && p.z <= hi.z;
    }
    bool overlaps(const Box &b) const {
        return lo.x < b.hi.x && b.lo.x < hi.x && lo.y < b.hi.y && b.lo.y < hi.y &&
               lo.z < b.hi.z && b.lo.z < hi.z;
    }
};

inline Box join(const Box &a, const Box &b) {
    Box r;
    for (int k = 0; k < 3; ++k) {
        r.lo[k] = std::min(a.lo[k], b.lo[k]);
        r.hi[k] = std::max(a.hi[k], b.hi[k]);
    }
    return r;
}

/// A box in single precision, rounded outwards.
struct Boxf {
    float lo[3], hi[3];
    Boxf() = default;
    explicit Boxf(const Box &b) {
        for (int a = 0; a < 3; ++a) {
            lo[a] = round_down(b.lo[a]);
            hi[a] = round_up(b.hi[a]);
        }
    }
    operator Box() const { return { Vec3(lo[0], lo[1], lo[2]), Vec3(hi[0], hi[1], hi[2]) }; }
};

/// When a domain is split into its 8 children.
enum class SplitCriterion : uint8_t {
    Extrema,        ///< the paper: p_x OR p_y OR p_z
    ExtremaNormals  ///< the paper's, OR the normals spread wider than a cone
};

struct TreeParameters {
    double gamma = std::ldexp(1.0, -10);  ///< angular error of the system (rad)
    double min_distance = 0;              ///< L_min, world units (> 0)
    int max_depth = 10;
    bool neighbors = true;
    SplitCriterion split = SplitCriterion::ExtremaNormals;
    double max_normal_angle = 0.25;       ///< cone half-angle (rad) for ExtremaNormals
    uint64_t max_samples = 1ull << 24;
    /// When min_distance was not given: raise it until the samples fit this
    /// budget (0: no budget). Hits do not depend on it, only the tree's detail.
    uint64_t default_sample_budget = 0;
    int threads = 0;                      ///< 0: all hardware threads
};

/// A node of the octree: a domain D_i (1), its children L_ch by index. The
/// box is implied: the root's, halved along the path (see child_box).
struct Node {
    int32_t first_child = -1;  ///< 8 consecutive children, or -1 for a leaf
    int32_t domain = -1;       ///< first of the leaf's Tree::domains, if it holds the surface
    uint32_t domain_count = 0; ///< how many (one per surface of its L_surf)
    uint32_t depth = 0;
};

/// One connected piece of the surface inside a leaf: a parameter rectangle
/// (unwrapped, so it may cross a seam), its linearization at the centre,
/// and conservative bounds used to reject rays before iterating.
struct Piece {
    uint32_t surface;           ///< which surface of the figure
    double u0, u1, v0, v1;      ///< parameter rectangle of the piece
    double cu, cv;              ///< its centre, the first seed
    Vec3 pc, fu, fv;            ///< F, F_u, F_v at the centre
    Vec3f fuu, fuv, fvv;        ///< with these, a Taylor model of F for the seeds
    Vec3f n0;                   ///< mean unit normal (zero if undefined)
    float sin_spread;           ///< sine of the widest angle between a normal and n0
    bool singular;              ///< holds samples where F_u x F_v = 0 (a pole, an apex)
    float kappa;                ///< rough bound on its curvature: normal turn / half size
    float h0, h1;               ///< n0 . F over the piece, padded
    Boxf aabb;                  ///< bounds of the piece, padded
};

/// Child c (bit a set: upper half along axis a) of a box split through its centre.
inline Box child_box(const Box &b, int c) {
    Vec3 m = b.center();
    Box r;
    for (int a = 0; a < 3; ++a) {
        bool upper = (c >> a) & 1;
        r.lo[a] = upper ? m[a] : b.lo[a];
        r.hi[a] = upper ? b.hi[a] : m[a];
    }
    return r;
}

enum DomainFlags : uint8_t {
    HoldsSamples = 1,   ///< samples of (10) fell into it
    AddedByNeighbor = 2, ///< holds the surface through face-neighbour inclusion
    AtMaxDepth = 4       ///< wanted to split, stopped by max_depth
};

/// A leaf domain and one surface of its L_surf: one Embree primitive. A leaf
/// holding pieces of several surfaces is several consecutive Domains (one per
/// surface), so that a hit names its surface through its primitive.
struct Domain {
    Box box;
    uint32_t node;
    uint32_t surface;
    uint32_t piece_begin, piece_count;  ///< range of Tree::piece_index
    uint8_t flags;
};

struct TreeStats {
    uint64_t samples = 0, samples_u = 0, samples_v = 0;  ///< u, v: of the first surface
    uint64_t surfaces = 0;
    double dp = 0, du = 0, dv = 0, denominator = 0, min_distance = 0;  ///< dp: the smallest
    int depth = 0;
    uint64_t nodes = 0, leaves = 0, surface_leaves = 0, neighbor_leaves = 0,
             max_depth_leaves = 0, pieces = 0;
    double build_seconds = 0;
    /// step, sampling, extrema, octree, pieces, neighbours
    double stage_seconds[6] = { 0, 0, 0, 0, 0, 0 };
    uint64_t memory_bytes = 0;
};

struct Tree {
    Box root;                         ///< the root domain: the padded bounding box
    std::vector<Node> nodes;          ///< nodes[0] is the root
    std::vector<Domain> domains;      ///< surface leaves, the Embree primitives
    std::vector<Piece> pieces;
    std::vector<uint32_t> piece_index;
    double margin = 0;                ///< L_min * gamma: bound on the gap between samples
    double scale = 1;                 ///< size of the root domain
    TreeStats stats;

    /// Bounds of what domain `d` can report: its box (with the margin)
    /// intersected with the bounds of its pieces (the Embree primitive's box).
    std::vector<Boxf> bounds;

    Box primitive_bounds(size_t d) const { return Box(bounds[d]); }

    uint64_t memory_bytes() const {
        return sizeof(Tree) + nodes.size() * sizeof(Node) + domains.size() * sizeof(Domain) +
               pieces.size() * sizeof(Piece) + piece_index.size() * sizeof(uint32_t) +
               bounds.size() * sizeof(Boxf);
    }
};

struct TreeError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

// -----------------------------------------------------------------------
//  The builder
// -----------------------------------------------------------------------

class TreeBuilder {
public:
    TreeBuilder(const std::vector<Surface> &surfaces, const TreeParameters &params)
        : m_s(surfaces), m_p(params) {
        if (m_s.empty()) throw TreeError("the figure has no surface");
    }

    Tree build() {
        auto t0 = std::chrono::steady_clock::now();
        m_tree = Tree();
        auto lap = [&, t = t0](int stage) mutable {
            auto now = std::chrono::steady_clock::now();
            m_tree.stats.stage_seconds[stage] = std::chrono::duration<double>(now - t).count();
            t = now;
        };
        sampling_step();            lap(0);
        evaluate_samples();         lap(1);
        count_extrema();            lap(2);
        build_octree();             lap(3);
        make_pieces();              lap(4);
        if (m_p.neighbors)
            include_face_neighbours();
        split_by_surface();
        release_samples();
        bound_domains();            lap(5);
        auto &st = m_tree.stats;
        st.nodes = m_tree.nodes.size();
        st.pieces = m_tree.pieces.size();
        st.build_seconds =
            std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        st.memory_bytes = m_tree.memory_bytes();
        return std::move(m_tree);
    }

private:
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

        auto &st = m_tree.stats;
        st.dp = dp_min;
        st.du = m_grid[0].du;
        st.dv = m_grid[0].dv;
        st.denominator = dmax[0];
        st.min_distance = m_p.min_distance;
        st.samples_u = m_grid[0].nu;
        st.samples_v = m_grid[0].nv;
        st.samples = m_samples;
        st.surfaces = m_s.size();
        m_tree.margin = m_p.min_distance * m_p.gamma;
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

    /// Bound on how far the normal turns between two neighbouring samples
    double m_normal_step = 0;

    int thread_count() const {
        int n = m_p.threads > 0 ? m_p.threads : (int) std::thread::hardware_concurrency();
        return std::max(1, n);
    }

    /// body(begin, end) over [0, count) in chunks taken by the threads as they
    /// become free (the work per item varies: leaves differ in size).
    void parallel_for(uint32_t count, const std::function<void(uint32_t, uint32_t)> &body) const {
        int n = std::min<int>(thread_count(), (int) std::max<uint32_t>(1, count / 16));
        if (n <= 1) {
            body(0, count);
            return;
        }
        uint32_t chunk = std::max<uint32_t>(1, count / (uint32_t) (n * 32));
        std::atomic<uint32_t> next{ 0 };
        auto work = [&] {
            for (uint32_t b; (b = next.fetch_add(chunk)) < count;)
                body(b, std::min(count, b + chunk));
        };
        std::vector<std::thread> workers;
        for (int i = 1; i < n; ++i) workers.emplace_back(work);
        work();
        for (auto &w : workers) w.join();
    }

    /// All rows of all surfaces, as (surface, k) pairs for parallel_for.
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
        std::atomic<bool> bad{ false };
        std::atomic<uint64_t> bad_at{ 0 };
        auto all_rows = rows();
        parallel_for((uint32_t) all_rows.size(), [&](uint32_t rb, uint32_t re) {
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
                    if (!std::isfinite(q.x + q.y + q.z) || !std::isfinite(len)) {
                        bad = true;
                        bad_at = i;
                    }
                    // A singular sample (F_u x F_v vanishes against |F_u| |F_v|, as
                    // at a pole) keeps a zero normal: no direction to judge by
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
    }

    // Neighbour (k + dk, l + dl) of a sample of surface g, with wrap-around;
    // false if none (grids of different surfaces are not joined).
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
        return true;
    }

    // ---------------------------------------------------------------
    //  Stage 2, task 2: extrema of x, y, z on the sample grid
    // ---------------------------------------------------------------

    /* A sample is an extremum of coordinate a when it is >= (<=) its four
       grid neighbours and differs from at least one: a non-strict local
       extremum, so that a ridge of equal maxima (the top circle of a torus)
       counts, as one extremum. Extremum samples connected on the grid form
       one extremum; N_a is the number of distinct ones in a domain. */
    void count_extrema() {
        size_t n = (size_t) m_samples;
        m_flags.assign(n, 0);
        std::mutex lock;
        double min_cos = 1.0;
        auto all_rows = rows();
        parallel_for((uint32_t) all_rows.size(), [&](uint32_t rb, uint32_t re) {
            const int dk[4] = { 1, -1, 0, 0 }, dl[4] = { 0, 0, 1, -1 };
            double local_min_cos = 1.0;
            for (uint32_t r = rb; r < re; ++r) {
                auto [g, k] = all_rows[r];
                const Grid &gr = m_grid[g];
                for (uint32_t l = 0; l < gr.nv; ++l) {
                    size_t i = (size_t) (gr.offset + (uint64_t) k * gr.nv + l);
                    const float *ni = &m_nrm[3 * i];
                    for (int q = 0; q < 3; q += 2) {  // (k + 1, l) and (k, l + 1)
                        uint32_t j;
                        if (!neighbour(g, k, l, dk[q], dl[q], j)) continue;
                        const float *nj = &m_nrm[3 * (size_t) j];
                        float c = ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2];
                        bool singular = (ni[0] == 0 && ni[1] == 0 && ni[2] == 0) ||
                                        (nj[0] == 0 && nj[1] == 0 && nj[2] == 0);
                        if (!singular) local_min_cos = std::min(local_min_cos, (double) c);
                    }
                    uint8_t f = 0;
                    for (int a = 0; a < 3; ++a) {
                        float x = m_pos[3 * i + a];
                        bool ge = true, le = true, differs = false;
                        for (int q = 0; q < 4; ++q) {
                            uint32_t j;
                            if (!neighbour(g, k, l, dk[q], dl[q], j)) continue;
                            float y = m_pos[3 * (size_t) j + a];
                            ge &= x >= y;
                            le &= x <= y;
                            differs |= x != y;
                        }
                        if (differs && ge) f |= (uint8_t) (1u << (2 * a));
                        if (differs && le) f |= (uint8_t) (1u << (2 * a + 1));
                    }
                    m_flags[i] = f;
                }
            }
            std::lock_guard<std::mutex> guard(lock);
            min_cos = std::min(min_cos, local_min_cos);
        });
        m_normal_step = std::acos(std::max(-1.0, std::min(1.0, min_cos)));

        // Connected components of extremum samples, per flag bit
        for (int bit = 0; bit < 6; ++bit) {
            std::vector<uint32_t> &list = m_extremum_samples[bit];
            list.clear();
            for (size_t i = 0; i < n; ++i)
                if (m_flags[i] & (1u << bit)) list.push_back((uint32_t) i);
            std::vector<uint32_t> parent(list.size());
            std::iota(parent.begin(), parent.end(), 0u);
            auto find = [&](uint32_t x) {
                while (parent[x] != x) x = parent[x] = parent[parent[x]];
                return x;
            };
            for (uint32_t a = 0; a < list.size(); ++a) {
                Where w = locate(list[a]);
                for (int dk = -1; dk <= 1; ++dk)
                    for (int dl = -1; dl <= 1; ++dl) {
                        uint32_t j;
                        if ((dk == 0 && dl == 0) || !neighbour(w.g, w.k, w.l, dk, dl, j))
                            continue;
                        if (!(m_flags[j] & (1u << bit))) continue;
                        uint32_t b = (uint32_t) (std::lower_bound(list.begin(), list.end(), j) -
                                                 list.begin());
                        parent[find(a)] = find(b);
                    }
            }
            std::vector<uint32_t> &label = m_extremum_label[bit];
            label.resize(list.size());
            for (uint32_t a = 0; a < list.size(); ++a) label[a] = find(a);
        }
    }

    uint32_t extremum_label(int bit, uint32_t sample) const {
        const auto &list = m_extremum_samples[bit];
        size_t a = (size_t) (std::lower_bound(list.begin(), list.end(), sample) - list.begin());
        // Labels of maxima and minima of one axis must differ: tag with the bit
        return m_extremum_label[bit][a] * 2u + (uint32_t) (bit & 1);
    }

    Vec3 sample_pos(uint32_t i) const {
        return { m_pos[3 * (size_t) i], m_pos[3 * (size_t) i + 1], m_pos[3 * (size_t) i + 2] };
    }

    /// Do the normals of these samples leave the cone of half-angle max_normal_angle
    /// around their mean?
    bool normals_spread(const uint32_t *idx, size_t count) const {
        double m[3] = { 0, 0, 0 };
        for (size_t s = 0; s < count; ++s)
            for (int a = 0; a < 3; ++a) m[a] += m_nrm[3 * (size_t) idx[s] + a];
        double len = std::sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
        if (!(len > 0)) return false;  // only singular samples: no normal to judge
        double cos_max = std::cos(m_p.max_normal_angle);
        for (size_t s = 0; s < count; ++s) {
            const float *nn = &m_nrm[3 * (size_t) idx[s]];
            if (nn[0] == 0 && nn[1] == 0 && nn[2] == 0) continue;  // singular point
            double c = (nn[0] * m[0] + nn[1] * m[1] + nn[2] * m[2]) / len;
            if (c < cos_max) return true;
        }
        return false;
    }

    /// D = p_x OR p_y OR p_z (and, with ExtremaNormals, a normal cone test),
    /// for each surface of its L_surf: at most one extremum per axis for each.
    bool wants_split(const uint32_t *idx, size_t count) const {
        bool seen[3] = { false, false, false };
        uint32_t first[3] = { 0, 0, 0 };
        uint64_t surface_end = 0;  // samples come sorted, so by surface
        for (size_t s = 0; s < count; ++s) {
            if (idx[s] >= surface_end) {
                surface_end = m_grid_end[locate(idx[s]).g];
                seen[0] = seen[1] = seen[2] = false;
            }
            uint8_t flags = m_flags[idx[s]];
            if (!flags) continue;  // most samples are no extremum
            for (int bit = 0; bit < 6; ++bit) {
                if (!(flags & (1u << bit))) continue;
                int a = bit >> 1;
                uint32_t lab = extremum_label(bit, idx[s]);
                if (!seen[a]) { seen[a] = true; first[a] = lab; }
                else if (lab != first[a]) return true;  // N_a > 1, so p_a = 1
            }
        }
        if (m_p.split == SplitCriterion::ExtremaNormals) {
            // The cone of each surface's normals: where two patches meet at an
            // angle (a handle on a body) the cones differ, but each piece is
            // still crossed once
            for (size_t b = 0, e; b < count; b = e) {
                uint64_t end = m_grid_end[locate(idx[b]).g];
                for (e = b; e < count && idx[e] < end; ++e) { }
                if (normals_spread(idx + b, e - b)) return true;
            }
        }
        return false;
    }

    // ---------------------------------------------------------------
    //  Stage 2: the octree of domains (1), samples placed with (11)
    // ---------------------------------------------------------------

    void build_octree() {
        size_t n = (size_t) m_samples;
        Vec3 lo(1e300, 1e300, 1e300), hi(-1e300, -1e300, -1e300);
        for (size_t i = 0; i < n; ++i)
            for (int a = 0; a < 3; ++a) {
                lo[a] = std::min(lo[a], (double) m_pos[3 * i + a]);
                hi[a] = std::max(hi[a], (double) m_pos[3 * i + a]);
            }
        double size = std::max({ hi.x - lo.x, hi.y - lo.y, hi.z - lo.z });
        if (!(size > 0) || !std::isfinite(size))
            throw TreeError("the bounding box of the surface is degenerate or infinite");
        // The root is the bounding box, padded by the sampling margin and a little
        // more so that flat surfaces (a plane) still get a box with volume.
        double pad = m_tree.margin + 1e-6 * size;
        Box root{ lo - Vec3(pad, pad, pad), hi + Vec3(pad, pad, pad) };
        m_tree.scale = norm(root.extent());

        m_idx.resize(n);
        std::iota(m_idx.begin(), m_idx.end(), 0u);
        m_tmp.resize(n);
        m_sample_begin.clear();

        m_tree.root = root;
        m_tree.nodes.push_back(Node());
        m_node_box.assign(1, root);

        /* Level by level: the tasks of one level (criterion, partition of
           their own range of samples) are independent and run in parallel;
           the nodes and domains they make are then added in order. */
        struct Task {
            uint32_t node;
            size_t begin, end;
            bool split = false;
            size_t bucket[9] = { 0 };
        };
        std::vector<Task> level(1);
        level[0].node = 0;
        level[0].begin = 0;
        level[0].end = n;
        auto &st = m_tree.stats;
        while (!level.empty()) {
            std::atomic<size_t> next{ 0 };
            auto work = [&] {
                for (size_t k; (k = next++) < level.size();) {
                    Task &task = level[k];
                    size_t count = task.end - task.begin;
                    int depth = m_tree.nodes[task.node].depth;
                    task.split = count > 0 && wants_split(m_idx.data() + task.begin, count);
                    if (!task.split || depth >= m_p.max_depth) continue;
                    partition(task.begin, task.end, m_node_box[task.node].center(), task.bucket);
                }
            };
            std::vector<std::thread> pool;
            int threads = level.size() > 1 ? thread_count() : 1;
            for (int t = 1; t < threads; ++t) pool.emplace_back(work);
            work();
            for (auto &t : pool) t.join();

            std::vector<Task> next_level;
            for (const Task &task : level) {
                const Node node = m_tree.nodes[task.node];
                const Box node_box = m_node_box[task.node];
                st.depth = std::max(st.depth, (int) node.depth);
                if (task.end == task.begin) {
                    ++st.leaves;
                    continue;
                }
                if (!task.split || node.depth >= m_p.max_depth) {
                    ++st.leaves;
                    ++st.surface_leaves;
                    Domain d;
                    d.box = node_box;
                    d.node = task.node;
                    d.surface = 0;
                    d.piece_begin = d.piece_count = 0;
                    d.flags = HoldsSamples | (task.split ? AtMaxDepth : 0);
                    if (task.split) ++st.max_depth_leaves;
                    m_tree.nodes[task.node].domain = (int32_t) m_tree.domains.size();
                    m_tree.domains.push_back(d);
                    m_sample_begin.push_back({ task.begin, task.end });
                    continue;
                }
                int32_t first = (int32_t) m_tree.nodes.size();
                m_tree.nodes[task.node].first_child = first;
                for (int b = 0; b < 8; ++b) {
                    Node child_node;
                    child_node.depth = node.depth + 1;
                    m_tree.nodes.push_back(child_node);
                    m_node_box.push_back(child_box(node_box, b));
                    Task child;
                    child.node = (uint32_t) (first + b);
                    child.begin = task.begin + task.bucket[b];
                    child.end = task.begin + task.bucket[b + 1];
                    next_level.push_back(child);
                }
            }
            level.swap(next_level);
        }
    }

    /// Sort samples [begin, end) into the 8 children of a box split at c,
    /// stable in sample order; bucket[b] .. bucket[b + 1] is child b's range.
    void partition(size_t begin, size_t end, const Vec3 &c, size_t bucket[9]) {
        auto child_of = [&](uint32_t i) {
            const float *p = &m_pos[3 * (size_t) i];
            return (p[0] > c.x ? 1 : 0) | (p[1] > c.y ? 2 : 0) | (p[2] > c.z ? 4 : 0);
        };
        for (int b = 0; b < 9; ++b) bucket[b] = 0;
        for (size_t s = begin; s < end; ++s) ++bucket[child_of(m_idx[s]) + 1];
        for (int b = 0; b < 8; ++b) bucket[b + 1] += bucket[b];
        size_t fill[8];
        for (int b = 0; b < 8; ++b) fill[b] = begin + bucket[b];
        for (size_t s = begin; s < end; ++s) m_tmp[fill[child_of(m_idx[s])]++] = m_idx[s];
        std::copy(m_tmp.begin() + begin, m_tmp.begin() + end, m_idx.begin() + begin);
    }

    // ---------------------------------------------------------------
    //  Seeds: connected pieces of the surface in each leaf
    // ---------------------------------------------------------------

    void make_pieces() {
        auto &D = m_tree.domains;
        // For every sample: its domain and its position in that domain's list
        // (m_tmp is free after the octree: reuse it)
        std::vector<uint32_t> &local = m_tmp;
        std::vector<uint32_t> leaf_of((size_t) m_samples);
        parallel_for((uint32_t) D.size(), [&](uint32_t db, uint32_t de) {
            for (uint32_t d = db; d < de; ++d)
                for (size_t s = m_sample_begin[d].first; s < m_sample_begin[d].second; ++s) {
                    leaf_of[m_idx[s]] = d;
                    local[m_idx[s]] = (uint32_t) (s - m_sample_begin[d].first);
                }
        });
        std::vector<std::vector<Piece>> per_domain(D.size());
        parallel_for((uint32_t) D.size(), [&](uint32_t db, uint32_t de) {
            std::vector<uint32_t> parent;
            for (uint32_t d = db; d < de; ++d) {
                auto [b, e] = m_sample_begin[d];
                const uint32_t *idx = m_idx.data() + b;
                size_t n = e - b;
                parent.resize(n);
                std::iota(parent.begin(), parent.end(), 0u);
                auto find = [&](uint32_t x) {
                    while (parent[x] != x) x = parent[x] = parent[parent[x]];
                    return x;
                };
                const int dk[4] = { 1, 0, 1, 1 }, dl[4] = { 0, 1, 1, -1 };
                for (uint32_t s = 0; s < n; ++s) {
                    Where w = locate(idx[s]);
                    for (int q = 0; q < 4; ++q) {
                        uint32_t j;
                        if (!neighbour(w.g, w.k, w.l, dk[q], dl[q], j) || leaf_of[j] != d)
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
                    per_domain[d].push_back(make_piece(comp));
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
        Vec3 lo(1e300, 1e300, 1e300), hi(-1e300, -1e300, -1e300), nsum;
        const uint32_t g = locate(samples[0]).g;
        const Surface &S = m_s[g];
        const Grid &gr = m_grid[g];
        for (uint32_t i : samples) {
            ks.push_back((uint32_t) ((i - gr.offset) / gr.nv));
            ls.push_back((uint32_t) ((i - gr.offset) % gr.nv));
            Vec3 p = sample_pos(i);
            for (int a = 0; a < 3; ++a) {
                lo[a] = std::min(lo[a], p[a]);
                hi[a] = std::max(hi[a], p[a]);
                nsum[a] += m_nrm[3 * (size_t) i + a];
            }
        }
        int64_t k0, k1, l0, l1;
        ring_extent(ks, gr.nu, S.wrap_u, k0, k1);
        ring_extent(ls, gr.nv, S.wrap_v, l0, l1);

        Piece pc;
        pc.surface = g;
        // One grid step around the samples: the surface between them and the next
        pc.u0 = S.u_min + gr.du * (k0 - 1);
        pc.u1 = S.u_min + gr.du * (k1 + 1);
        pc.v0 = S.v_min + gr.dv * (l0 - 1);
        pc.v1 = S.v_min + gr.dv * (l1 + 1);
        if (!S.wrap_u) { pc.u0 = std::max(pc.u0, S.u_min); pc.u1 = std::min(pc.u1, S.u_max); }
        if (!S.wrap_v) { pc.v0 = std::max(pc.v0, S.v_min); pc.v1 = std::min(pc.v1, S.v_max); }
        pc.cu = 0.5 * (pc.u0 + pc.u1);
        pc.cv = 0.5 * (pc.v0 + pc.v1);

        SurfacePoint c = S.eval(pc.cu, pc.cv);
        pc.pc = c.p;
        pc.fu = c.fu;
        pc.fv = c.fv;
        // Second derivatives by central differences of the exact first ones
        // (a model for seeding only: the iteration itself uses the formula)
        double hu = 0.25 * (pc.u1 - pc.u0), hv = 0.25 * (pc.v1 - pc.v0);
        SurfacePoint a = S.eval(pc.cu + hu, pc.cv), b = S.eval(pc.cu - hu, pc.cv);
        SurfacePoint e = S.eval(pc.cu, pc.cv + hv), f = S.eval(pc.cu, pc.cv - hv);
        pc.fuu = Vec3f((a.fu - b.fu) * (0.5 / hu));
        pc.fvv = Vec3f((e.fv - f.fv) * (0.5 / hv));
        pc.fuv = Vec3f(((a.fv - b.fv) * (0.5 / hu) + (e.fu - f.fu) * (0.5 / hv)) * 0.5);

        double len = norm(nsum);
        pc.n0 = Vec3f(len > 0 ? nsum * (1.0 / len) : Vec3());
        Vec3 n0 = pc.n0;  // the stored (rounded) direction: the slab must hold for it
        // The cone of normals around n0; a ray steeper than it crosses the
        // piece at most once (the piece is a graph over the plane of n0)
        double cos_min = 1.0;
        pc.singular = false;
        for (uint32_t i : samples) {
            const float *nn = &m_nrm[3 * (size_t) i];
            if (nn[0] == 0 && nn[1] == 0 && nn[2] == 0) {
                pc.singular = true;
                continue;
            }
            cos_min = std::min(cos_min, nn[0] * n0.x + nn[1] * n0.y + nn[2] * n0.z);
        }

        /* Bounds of the surface over the piece's whole rectangle, which reaches
           one grid step beyond its samples: the grid samples in it (some held
           by other leaves), padded by how far a grid cell may bulge out of its
           corners' box. A cell's sides are at most the margin long (the step
           (8)) and the normal turns by at most m_normal_step across it, so the
           bulge is below margin * normal_step / 4: pad by twice that. Next to
           a singular sample, where the turn is not measured, pad by the margin. */
        Vec3 blo(1e300, 1e300, 1e300), bhi(-1e300, -1e300, -1e300);
        double h0 = 1e300, h1 = -1e300;
        bool near_singular = pc.singular;
        for (int64_t k = k0 - 1; k <= k1 + 1; ++k)
            for (int64_t l = l0 - 1; l <= l1 + 1; ++l) {
                int64_t kk = S.wrap_u ? ((k % gr.nu) + gr.nu) % gr.nu
                                      : std::min<int64_t>(std::max<int64_t>(k, 0), gr.nu - 1);
                int64_t ll = S.wrap_v ? ((l % gr.nv) + gr.nv) % gr.nv
                                      : std::min<int64_t>(std::max<int64_t>(l, 0), gr.nv - 1);
                uint32_t i = (uint32_t) (gr.offset + (uint64_t) kk * gr.nv + (uint64_t) ll);
                const float *nn = &m_nrm[3 * (size_t) i];
                near_singular |= nn[0] == 0 && nn[1] == 0 && nn[2] == 0;
                Vec3 p = sample_pos(i) + m_origin;
                for (int a = 0; a < 3; ++a) {
                    blo[a] = std::min(blo[a], p[a]);
                    bhi[a] = std::max(bhi[a], p[a]);
                }
                double h = dot(n0, p);
                h0 = std::min(h0, h);
                h1 = std::max(h1, h);
            }
        double m = m_tree.margin;
        double pad = near_singular ? m : std::min(m, m * (0.5 * m_normal_step + 1e-3)) +
                                             1e-7 * m_tree.scale;
        pc.aabb = Boxf(Box{ blo, bhi }.expanded(pad));
        pc.h0 = round_down(h0 - pad);
        pc.h1 = round_up(h1 + pad);
        // Between samples the normal turns by at most about one grid step more
        double widest = std::acos(std::max(-1.0, std::min(1.0, cos_min))) + m_normal_step;
        pc.sin_spread = len > 0 && widest < 0.5 * 3.141592653589793 ? round_up(std::sin(widest)) : 1.f;
        double half = 0.5 * norm(hi - lo);
        pc.kappa = half > 0 ? round_up((widest + m_normal_step) / half) : 0.f;
        return pc;
    }

    // ---------------------------------------------------------------
    //  Stage 3: face-neighbour inclusion (the majorant approach)
    // ---------------------------------------------------------------

    /* For every leaf in L^F, its face neighbours that do not hold F get F's
       pieces, F being each surface of the figure in turn: a leaf that holds
       samples of one patch still gets its neighbours' other patches. */
    void include_face_neighbours() {
        auto &T = m_tree;
        size_t original = T.domains.size();
        std::vector<std::vector<uint32_t>> extra(original);  // pieces offered, per domain
        std::vector<uint32_t> hits;
        double eps = 1e-9 * T.scale;
        for (size_t d = 0; d < original; ++d) {
            const Box b = T.domains[d].box;  // copy: domains grows below
            for (int axis = 0; axis < 3; ++axis)
                for (int side = 0; side < 2; ++side) {
                    // A thin slab just outside the face, shrunk so that only
                    // leaves sharing part of the face's area are found
                    Box face = b;
                    for (int a = 0; a < 3; ++a)
                        if (a != axis) { face.lo[a] += eps; face.hi[a] -= eps; }
                    if (side == 0) { face.hi[axis] = b.lo[axis]; face.lo[axis] = b.lo[axis] - eps; }
                    else { face.lo[axis] = b.hi[axis]; face.hi[axis] = b.hi[axis] + eps; }
                    hits.clear();
                    leaves_overlapping(face, 0, hits);
                    for (uint32_t node : hits) {
                        Node &nd = T.nodes[node];
                        if (nd.domain < 0) {
                            nd.domain = (int32_t) T.domains.size();
                            Domain nd_dom;
                            nd_dom.box = m_node_box[node];
                            nd_dom.node = node;
                            nd_dom.surface = 0;
                            nd_dom.piece_begin = nd_dom.piece_count = 0;
                            nd_dom.flags = AddedByNeighbor;
                            T.domains.push_back(nd_dom);
                            extra.emplace_back();
                        }
                        const Domain &src = T.domains[d];
                        auto &list = extra[nd.domain];
                        for (uint32_t q = 0; q < src.piece_count; ++q)
                            list.push_back(T.piece_index[src.piece_begin + q]);
                    }
                }
        }
        // Each domain: its own pieces, then the offered pieces of surfaces it lacks
        std::vector<uint32_t> index;
        std::vector<uint32_t> own_surfaces;
        for (size_t d = 0; d < T.domains.size(); ++d) {
            Domain &dom = T.domains[d];
            size_t begin = index.size();
            own_surfaces.clear();
            for (uint32_t q = 0; q < dom.piece_count; ++q) {
                uint32_t p = T.piece_index[dom.piece_begin + q];
                index.push_back(p);
                own_surfaces.push_back(T.pieces[p].surface);
            }
            auto &list = extra[d];
            std::sort(list.begin(), list.end());
            list.erase(std::unique(list.begin(), list.end()), list.end());
            for (uint32_t p : list)
                if (std::find(own_surfaces.begin(), own_surfaces.end(), T.pieces[p].surface) ==
                    own_surfaces.end())
                    index.push_back(p);
            dom.piece_begin = (uint32_t) begin;
            dom.piece_count = (uint32_t) (index.size() - begin);
        }
        T.piece_index.swap(index);
        T.stats.neighbor_leaves = T.domains.size() - original;
    }

    /// One primitive per (leaf, surface of its L_surf): a leaf's pieces,
    /// grouped by surface, become consecutive domains.
    void split_by_surface() {
        auto &T = m_tree;
        std::vector<Domain> out;
        std::vector<uint32_t> index;
        out.reserve(T.domains.size());
        index.reserve(T.piece_index.size());
        for (const Domain &dom : T.domains) {
            std::vector<uint32_t> list(T.piece_index.begin() + dom.piece_begin,
                                       T.piece_index.begin() + dom.piece_begin + dom.piece_count);
            std::stable_sort(list.begin(), list.end(), [&](uint32_t a, uint32_t b) {
                return T.pieces[a].surface < T.pieces[b].surface;
            });
            Node &nd = T.nodes[dom.node];
            nd.domain = (int32_t) out.size();
            nd.domain_count = 0;
            for (size_t q = 0; q < list.size();) {
                size_t e = q;
                uint32_t surface = T.pieces[list[q]].surface;
                while (e < list.size() && T.pieces[list[e]].surface == surface) ++e;
                Domain part = dom;
                part.surface = surface;
                part.piece_begin = (uint32_t) index.size();
                part.piece_count = (uint32_t) (e - q);
                index.insert(index.end(), list.begin() + q, list.begin() + e);
                out.push_back(part);
                ++nd.domain_count;
                q = e;
            }
            if (nd.domain_count == 0) {  // a leaf that got no pieces: keep it, never hit
                out.push_back(dom);
                nd.domain_count = 1;
            }
        }
        T.domains.swap(out);
        T.piece_index.swap(index);
    }

    /// Tree::bounds: each domain's box (with the margin) met with its pieces' bounds.
    void bound_domains() {
        auto &T = m_tree;
        T.bounds.clear();
        T.bounds.reserve(T.domains.size());
        for (size_t d = 0; d < T.domains.size(); ++d) {
            const Domain &dom = T.domains[d];
            Box u{ Vec3(1e300, 1e300, 1e300), Vec3(-1e300, -1e300, -1e300) };
            for (uint32_t q = 0; q < dom.piece_count; ++q)
                u = join(u, T.pieces[T.piece_index[dom.piece_begin + q]].aabb);
            Box b = dom.box.expanded(T.margin);
            for (int k = 0; k < 3; ++k) {
                b.lo[k] = std::max(b.lo[k], u.lo[k]);
                b.hi[k] = std::min(b.hi[k], u.hi[k]);
                if (b.lo[k] > b.hi[k]) b.lo[k] = b.hi[k];  // empty: a point, never hit
            }
            T.bounds.emplace_back(b);
        }
    }

    void leaves_overlapping(const Box &q, uint32_t node, std::vector<uint32_t> &out) const {
        const Node &nd = m_tree.nodes[node];
        if (!m_node_box[node].overlaps(q)) return;
        if (nd.first_child < 0) {
            out.push_back(node);
            return;
        }
        for (int c = 0; c < 8; ++c) leaves_overlapping(q, (uint32_t) nd.first_child + c, out);
    }

    void release_samples() {
        std::vector<float>().swap(m_pos);
        std::vector<float>().swap(m_nrm);
        std::vector<uint8_t>().swap(m_flags);
        std::vector<uint32_t>().swap(m_idx);
        std::vector<uint32_t>().swap(m_tmp);
        // Domain boxes and node boxes were built relative to the centre
        std::vector<Box>().swap(m_node_box);
        m_tree.root.lo = m_tree.root.lo + m_origin;
        m_tree.root.hi = m_tree.root.hi + m_origin;
        for (auto &d : m_tree.domains) { d.box.lo = d.box.lo + m_origin; d.box.hi = d.box.hi + m_origin; }
    }

    const std::vector<Surface> &m_s;
    TreeParameters m_p;
    Tree m_tree;
    std::vector<Grid> m_grid;           // one per surface
    std::vector<uint64_t> m_grid_end;   // offset + size of each grid, for locate()
    uint64_t m_samples = 0;
    Vec3 m_origin;
    std::vector<float> m_pos, m_nrm;  // per sample, relative to m_origin
    std::vector<uint8_t> m_flags;     // extremum bits: (max x, min x, max y, ...)
    std::vector<uint32_t> m_extremum_samples[6], m_extremum_label[6];
    std::vector<uint32_t> m_idx, m_tmp;
    std::vector<Box> m_node_box;      // during the build only
    std::vector<std::pair<size_t, size_t>> m_sample_begin;  // per original domain
};

} // namespace vecsurf
