/*
    extremum_octree.h -- stage 2 of the method: the octree of domains (1).
    The samples are placed with (11), and a domain is split into its 8
    children while D = p_x OR p_y OR p_z holds: p_a = 1 when the surface has
    more than one extremum of coordinate a inside it (optionally also while
    its normals spread wider than a cone).
*/

#pragma once

#include "tree/sampling_step.h"

#include <mutex>
#include <numeric>

namespace vecsurf {

class ExtremumOctree {
public:
    ExtremumOctree(const SampleGrid &grid, const TreeParameters &params, Tree &tree)
        : m_g(grid), m_p(params), m_tree(tree) { }

    // ---------------------------------------------------------------
    //  Stage 2, task 2: extrema of x, y, z on the sample grid
    // ---------------------------------------------------------------

    /* A sample is an extremum of coordinate a when it is >= (<=) its four
       grid neighbours and differs from at least one: a non-strict local
       extremum, so that a ridge of equal maxima (the top circle of a torus)
       counts, as one extremum. Extremum samples connected on the grid form
       one extremum; N_a is the number of distinct ones in a domain. */
    void count_extrema() {
        size_t n = (size_t) m_g.samples();
        m_flags.assign(n, 0);
        std::mutex lock;
        double min_cos = 1.0;
        auto all_rows = m_g.rows();
        parallel_for((uint32_t) all_rows.size(), m_p.threads, [&](uint32_t rb, uint32_t re) {
            const int dk[4] = { 1, -1, 0, 0 }, dl[4] = { 0, 0, 1, -1 };
            double local_min_cos = 1.0;
            for (uint32_t r = rb; r < re; ++r) {
                auto [g, k] = all_rows[r];
                const SampleGrid::Grid &gr = m_g.grid(g);
                for (uint32_t l = 0; l < gr.nv; ++l) {
                    size_t i = (size_t) (gr.offset + (uint64_t) k * gr.nv + l);
                    if (m_g.absent(i)) continue;
                    const float *ni = m_g.normal((uint32_t) i);
                    for (int q = 0; q < 3; q += 2) {  // (k + 1, l) and (k, l + 1)
                        uint32_t j;
                        if (!m_g.neighbour(g, k, l, dk[q], dl[q], j)) continue;
                        const float *nj = m_g.normal(j);
                        float c = ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2];
                        bool singular = (ni[0] == 0 && ni[1] == 0 && ni[2] == 0) ||
                                        (nj[0] == 0 && nj[1] == 0 && nj[2] == 0);
                        if (!singular) local_min_cos = std::min(local_min_cos, (double) c);
                    }
                    uint8_t f = 0;
                    for (int a = 0; a < 3; ++a) {
                        float x = m_g.positions()[3 * i + a];
                        bool ge = true, le = true, differs = false;
                        for (int q = 0; q < 4; ++q) {
                            uint32_t j;
                            if (!m_g.neighbour(g, k, l, dk[q], dl[q], j)) continue;
                            float y = m_g.positions()[3 * (size_t) j + a];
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
                SampleGrid::Where w = m_g.locate(list[a]);
                for (int dk = -1; dk <= 1; ++dk)
                    for (int dl = -1; dl <= 1; ++dl) {
                        uint32_t j;
                        if ((dk == 0 && dl == 0) || !m_g.neighbour(w.g, w.k, w.l, dk, dl, j))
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

    /// around their mean?
    bool normals_spread(const uint32_t *idx, size_t count) const {
        double m[3] = { 0, 0, 0 };
        size_t regular = 0;
        for (size_t s = 0; s < count; ++s) {
            const float *nn = m_g.normal(idx[s]);
            regular += !(nn[0] == 0 && nn[1] == 0 && nn[2] == 0);
            for (int a = 0; a < 3; ++a) m[a] += nn[a];
        }
        double len = std::sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
        if (regular == 0) return false;  // only singular samples: no normal to judge
        // Normals that cancel (a sheet folded onto itself, F(u, v) = F(u, pi - v)) spread most
        if (!(len > 1e-6 * (double) regular)) return true;
        double cos_max = std::cos(m_p.max_normal_angle);
        for (size_t s = 0; s < count; ++s) {
            const float *nn = m_g.normal(idx[s]);
            if (nn[0] == 0 && nn[1] == 0 && nn[2] == 0) continue;  // singular point
            double c = (nn[0] * m[0] + nn[1] * m[1] + nn[2] * m[2]) / len;
            if (c < cos_max) return true;
        }
        return false;
    }

    /// The normal criterion speeds the iteration up (a piece that turns
    /// little is one its certificates settle at once) and keeps its pieces
    /// small enough for the seeds. In a domain below this many margins (L_min gamma, the
    /// sampling's resolution) few rays arrive, and there it would multiply
    /// the tree (at the teapot's rim, handle and spout: 43 000 domains
    /// against 8 400); it always applies in the first levels, whatever the
    /// margin (a coarse gamma).
    static constexpr double NormalSplitFloor = 16;
    static constexpr int NormalSplitLevels = 4;

    /// D = p_x OR p_y OR p_z (and, with ExtremaNormals, a normal cone test on
    /// a domain of this size), for each surface of its L_surf: at most one
    /// extremum per axis for each.
    bool wants_split(const uint32_t *idx, size_t count, double size) const {
        bool seen[3] = { false, false, false };
        uint32_t first[3] = { 0, 0, 0 };
        uint64_t surface_end = 0;  // samples come sorted, so by surface
        for (size_t s = 0; s < count; ++s) {
            if (idx[s] >= surface_end) {
                surface_end = m_g.grid_end(m_g.locate(idx[s]).g);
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
        if (m_p.split == SplitCriterion::ExtremaNormals && size > m_normal_floor) {
            // The cone of each surface's normals: where two patches meet at an
            // angle (a handle on a body) the cones differ, but each piece is
            // still crossed once
            for (size_t b = 0, e; b < count; b = e) {
                uint64_t end = m_g.grid_end(m_g.locate(idx[b]).g);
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
        size_t n = (size_t) m_g.samples();
        Vec3 lo(1e300, 1e300, 1e300), hi(-1e300, -1e300, -1e300);
        for (size_t i = 0; i < n; ++i)
            for (int a = 0; a < 3 && !m_g.absent(i); ++a) {
                lo[a] = std::min(lo[a], (double) m_g.positions()[3 * i + a]);
                hi[a] = std::max(hi[a], (double) m_g.positions()[3 * i + a]);
            }
        double size = std::max({ hi.x - lo.x, hi.y - lo.y, hi.z - lo.z });
        m_normal_floor = std::min(NormalSplitFloor * m_tree.margin,
                                  std::ldexp(size, -NormalSplitLevels));
        if (!(size > 0) || !std::isfinite(size))
            throw TreeError("the bounding box of the surface is degenerate or infinite");
        // The root is the bounding box, padded by the sampling margin and a little
        // more so that flat surfaces (a plane) still get a box with volume.
        double pad = m_tree.margin + 1e-6 * size;
        Box root{ lo - Vec3(pad, pad, pad), hi + Vec3(pad, pad, pad) };
        m_tree.scale = norm(root.extent());

        // The samples placed: all but those a trim leaves out
        m_idx.clear();
        m_idx.reserve(n);
        for (size_t i = 0; i < n; ++i)
            if (!m_g.absent(i)) m_idx.push_back((uint32_t) i);
        n = m_idx.size();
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
                    task.split = count > 0 && wants_split(m_idx.data() + task.begin, count, max_extent(m_node_box[task.node]));
                    if (!task.split || depth >= m_p.max_depth) continue;
                    partition(task.begin, task.end, m_node_box[task.node].center(), task.bucket);
                }
            };
            std::vector<std::thread> pool;
            int threads = level.size() > 1 ? thread_count(m_p.threads) : 1;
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

    static double max_extent(const Box &b) {
        Vec3 e = b.extent();
        return std::max({ e.x, e.y, e.z });
    }

    /// Sort samples [begin, end) into the 8 children of a box split at c,
    /// stable in sample order; bucket[b] .. bucket[b + 1] is child b's range.
    void partition(size_t begin, size_t end, const Vec3 &c, size_t bucket[9]) {
        auto child_of = [&](uint32_t i) {
            const float *p = &m_g.positions()[3 * (size_t) i];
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

    /// How far the normal turns at most between two neighbouring samples.
    double normal_step() const { return m_normal_step; }
    /// Node boxes (relative to the grid's origin), by node.
    const std::vector<Box> &node_boxes() const { return m_node_box; }
    /// The samples of sample leaf d (in the order of Tree::domains at the
    /// end of the octree): sample_order()[begin .. end).
    const std::vector<std::pair<size_t, size_t>> &sample_ranges() const { return m_sample_begin; }
    const std::vector<uint32_t> &sample_order() const { return m_idx; }

    void release() {
        std::vector<uint8_t>().swap(m_flags);
        std::vector<uint32_t>().swap(m_idx);
        std::vector<uint32_t>().swap(m_tmp);
        std::vector<Box>().swap(m_node_box);
        for (auto &v : m_extremum_samples) std::vector<uint32_t>().swap(v);
        for (auto &v : m_extremum_label) std::vector<uint32_t>().swap(v);
    }

private:
    const SampleGrid &m_g;
    const TreeParameters &m_p;
    Tree &m_tree;
    double m_normal_step = 0;
    double m_normal_floor = 0;  ///< size below which the normal criterion is not judged
    std::vector<uint8_t> m_flags;     // extremum bits: (max x, min x, max y, ...)
    std::vector<uint32_t> m_extremum_samples[6], m_extremum_label[6];
    std::vector<uint32_t> m_idx, m_tmp;
    std::vector<Box> m_node_box;
    std::vector<std::pair<size_t, size_t>> m_sample_begin;  // per sample leaf
};

} // namespace vecsurf
