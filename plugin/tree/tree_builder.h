/*
    tree_builder.h -- builds the classification tree of a figure, running
    the method's stages in order:

    Stage 1  SampleGrid::sampling_step()                 dp from (8), safe for
                                                         either sign of (6)
    Stage 2  SampleGrid::evaluate_samples()              samples (9)-(10)
             ExtremumOctree::count_extrema(), build_octree()
                                                         placed with (11), split
                                                         while p_x OR p_y OR p_z
                                                         (optionally: normals)
    Seeds    PieceMaker::make_pieces()                   what the per-domain
                                                         iteration starts from
             ConvexCaps::find_caps()                     pieces one tangent
                                                         plane settles together
    Stage 3  NeighbourInclusion::include_face_neighbours()  the majorant approach
*/

#pragma once

#include "tree/neighbour_inclusion.h"
#include "tree/convex_caps.h"
#include "tree/pieces.h"

#include <chrono>

namespace vecsurf {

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
        SampleGrid grid(m_s, m_p, m_tree.stats);
        grid.sampling_step();       lap(0);
        m_tree.margin = grid.margin();
        grid.evaluate_samples();    lap(1);
        ExtremumOctree octree(grid, m_p, m_tree);
        octree.count_extrema();     lap(2);
        octree.build_octree();      lap(3);
        PieceMaker(m_s, grid, octree, m_p, m_tree).make_pieces();
        lap(4);
        ConvexCaps(m_s, m_tree).find_caps();
        lap(6);
        NeighbourInclusion stage3(octree.node_boxes(), m_tree);
        if (m_p.neighbors)
            stage3.include_face_neighbours();
        stage3.split_by_surface();
        grid.release();
        octree.release();
        to_world_frame(grid.origin());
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

    /// Domain boxes were built relative to the samples' origin.
    void to_world_frame(const Vec3 &origin) {
        m_tree.root.lo = m_tree.root.lo + origin;
        m_tree.root.hi = m_tree.root.hi + origin;
        for (auto &d : m_tree.domains) { d.box.lo = d.box.lo + origin; d.box.hi = d.box.hi + origin; }
    }

    const std::vector<Surface> &m_s;
    TreeParameters m_p;
    Tree m_tree;
};

} // namespace vecsurf
