/*
    neighbour_inclusion.h -- stage 3 of the method: a domain that holds no
    samples may still hold the surface between the samples of its
    neighbours, so every leaf gets the pieces of the sample leaves whose faces
    it shares (the majorant approach). Then each leaf becomes one domain per
    surface of its L_surf.
*/

#pragma once

#include "tree/classification_tree.h"

#include <algorithm>

namespace vecsurf {

class NeighbourInclusion {
public:
    /// `node_box`: the octree's node boxes, in the frame of the domains' boxes.
    NeighbourInclusion(const std::vector<Box> &node_box, Tree &tree)
        : m_node_box(node_box), m_tree(tree) { }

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


private:
    void leaves_overlapping(const Box &q, uint32_t node, std::vector<uint32_t> &out) const {
        const Node &nd = m_tree.nodes[node];
        if (!m_node_box[node].overlaps(q)) return;
        if (nd.first_child < 0) {
            out.push_back(node);
            return;
        }
        for (int c = 0; c < 8; ++c) leaves_overlapping(q, (uint32_t) nd.first_child + c, out);
    }

    const std::vector<Box> &m_node_box;
    Tree &m_tree;
};

} // namespace vecsurf
