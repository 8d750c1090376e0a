/*
    tree_traversal.h -- how a ray reaches the domains. The paper's octree is
    the acceleration structure: a ray descends it front to back, and each
    leaf domain it meets runs the per-domain iteration (domain_iteration.h).

    For the walk the octree is stored as wide nodes: a node's children
    (octree children, or the domains of a leaf, one per surface of its
    L_surf) sit side by side, each bounded by what it can report (the
    domains' boxes grown by the margin and met with the bounds of their
    pieces), so that one AVX instruction tests a ray against all eight.
    Octree nodes with a single occupied child are skipped, and a child node
    is opened into its parent while its children fit. The walk visits the
    children nearest first, keeps the nearest root found so far, and prunes
    every box that begins beyond it: the nearest root of the whole surface,
    with one call from Mitsuba per ray.
*/

#pragma once

#include "trace/domain_iteration.h"
#include "trace/inside_proof.h"
#include "trace/support_proof.h"

#include <drjit/packet.h>

#include <atomic>
#include <immintrin.h>

namespace vecsurf {

/// Up to eight children side by side, one AVX register per coordinate bound.
/// A child >= 0 is a node, < 0 the leaf -1 - child; an empty slot has
/// lo = +inf and hi = -inf, which no ray enters.
struct alignas(32) WideNode {
    static constexpr int Width = 8;
    float bound[6][Width];  ///< lo x, y, z, then hi x, y, z
    int32_t child[Width];
};

/// A leaf of the walk: one piece of one domain's L_surf.
struct LeafPiece {
    uint32_t domain, piece, cap;  ///< cap: the piece's convex cap, or NoCap
};

class TreeTraversal {
public:
    TreeTraversal(const Tree &tree, const DomainIteration &iteration)
        : m_tree(tree), m_iteration(iteration), m_serial(++serials()) {
        build();
        m_inside.build(iteration.surfaces(), tree.scale, 0,
                       [this](const RayD &r) { return intersect(r, false); });
        m_support.build(iteration.surfaces(), tree.scale, 0);
    }

    /// The parity proof of shadow rays that start inside a closed surface.
    const InsideProof &inside_proof() const { return m_inside; }
    /// The supporting planes of rays that leave the figure's hull.
    const SupportProof &support_proof() const { return m_support; }

    /// Unique to this walk over the process's life (OriginLanes' owner).
    uint64_t serial() const { return m_serial; }

    /// The nearest root of o + t d = F(u, v), t in [0, maxt], over all
    /// domains; with `any_hit` (shadow rays) the first one found. With
    /// `traversal_only` the walk is done and every domain reports no root.
    /// `origin`: the last hit (remember()) of the ray's caller, used when
    /// the ray starts there (a ray spawned from it). `support`: let the
    /// supporting planes answer (support_proof.h; off for the tests'
    /// reference). `root`: where Newton's point at the nearest root is kept
    /// for remember().
    Hit intersect(const RayD &ray, bool any_hit, bool traversal_only = false,
                  OriginPoint *origin = nullptr, bool support = true, RootPoint *root = nullptr) const {
        Hit best;
        if (root) root->t = std::numeric_limits<double>::infinity();
        VECSURF_COUNT(lanes);
        if (origin && !(origin->surface != OriginPoint::None && starts_at(ray, origin->p)))
            origin = nullptr;
        if (any_hit && origin && !traversal_only && !m_leaves.empty() && m_inside.blocks(ray, *origin)) {
            /* A shadow ray from inside a closed surface to outside its
               bounds: blocked, where it does not matter (inside_proof.h).
               The proof needs no walk: the figure is its one surface, so
               any domain names the hit's surface */
            VECSURF_COUNT(inside_proved);
            best.t = 0.5 * std::min(ray.maxt, m_tree.scale);
            best.u = best.u_unwrapped = origin->u;
            best.v = best.v_unwrapped = origin->v;
            best.domain = m_leaves.front().domain;
            return best;
        }
        /* A ray from the figure: its supporting plane before any walk, at
           the known origin or on a piece found by the origin's position */
        bool plane_tried = !(support && m_support.active()) || traversal_only;
        if (!plane_tried) {
            const int32_t at = origin ? -1 : leaf_at(ray.o);
            if (origin || at >= 0) {
                plane_tried = true;
                if (m_support.clears(ray, at >= 0 ? &m_tree.pieces[m_leaves[(size_t) at].piece] : nullptr, origin)) {
                    VECSURF_COUNT(support_proved);
                    return best;
                }
            }
        }
        Walk walk(*this, ray);
        int32_t leaf = walk.next_leaf();
        if (leaf < 0) return best;  // most rays that enter the bounds reach no leaf
        if (traversal_only) {
            while (walk.next_leaf() >= 0) { }
            return best;
        }
        if (!plane_tried && m_support.clears(ray, &m_tree.pieces[m_leaves[(size_t) leaf].piece], origin)) {
            // A ray above a tangent plane that the whole figure keeps below (support_proof.h)
            VECSURF_COUNT(support_proved);
            return best;
        }
        // (made here, once a leaf is reached: nothing of it is built for the rest)
        const Vec3 inv_d(1.0 / ray.d.x, 1.0 / ray.d.y, 1.0 / ray.d.z);
        DomainIteration::PreparedRay pr = m_iteration.prepare(ray, inv_d);
        pr.origin = origin;
        pr.root_point = root;
        // Pieces the ray crosses at most once where that crossing is known (a
        // piece lies in several domains): nothing nearer there
        uint32_t best_piece = (uint32_t) -1;
        Settled settled;
        /* A shadow ray asks whether any root lies on it: the pieces only a
           search would settle, and those it leaves into their concave side,
           wait until the rest of the walk found none (a ray spawned into a
           sphere meets its far side first) */
        int32_t deferred[Deferred];
        int n_deferred = 0;
        auto visit = [&](int32_t leaf, bool defer) {
            const LeafPiece &lp = m_leaves[(size_t) leaf];
            pr.ray.maxt = std::min(ray.maxt, best.t);
            Box box = m_tree.domains[lp.domain].box.expanded(m_tree.margin);
            Hit h = m_iteration.intersect_piece(pr, m_tree.pieces[lp.piece], box, any_hit, defer);
            if (h.deferred) {
                deferred[n_deferred++] = leaf;
                return false;
            }
            if (h.settled) settled.add(lp.piece);
            if (h.t < best.t) {
                best = h;
                best.domain = lp.domain;
                best_piece = lp.piece;
                if (any_hit) return true;
                walk.shorten(h.t);
            }
            return false;
        };
        for (; leaf >= 0; leaf = walk.next_leaf()) {
            const LeafPiece &lp = m_leaves[(size_t) leaf];
            if ((lp.piece == best_piece && best.single) || settled.has(lp.piece)) continue;
            if (pr.caps.has(lp.cap)) {
                VECSURF_COUNT(cap_skipped);
                continue;  // a convex cap the ray passes
            }
            if (visit(leaf, any_hit && n_deferred < Deferred)) return best;
        }
        for (int k = 0; k < n_deferred; ++k)
            if (!settled.has(m_leaves[(size_t) deferred[k]].piece) && !pr.caps.has(m_leaves[(size_t) deferred[k]].cap) &&
                visit(deferred[k], false))
                break;
        return best;
    }

    /// A leaf whose box holds p, found by descending into the first child
    /// box that does (-1: none, or that child's children miss p).
    int32_t leaf_at(const Vec3 &p) const {
        if (m_root == Empty || !m_bounds.contains(p)) return -1;
        const __m256 x = _mm256_set1_ps((float) p.x), y = _mm256_set1_ps((float) p.y), z = _mm256_set1_ps((float) p.z);
        int32_t ref = m_root;
        while (ref >= 0) {
            const WideNode &n = m_nodes[(size_t) ref];
            const __m256 in = _mm256_and_ps(
                _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(_mm256_load_ps(n.bound[0]), x, _CMP_LE_OQ),
                                            _mm256_cmp_ps(x, _mm256_load_ps(n.bound[3]), _CMP_LE_OQ)),
                              _mm256_and_ps(_mm256_cmp_ps(_mm256_load_ps(n.bound[1]), y, _CMP_LE_OQ),
                                            _mm256_cmp_ps(y, _mm256_load_ps(n.bound[4]), _CMP_LE_OQ))),
                _mm256_and_ps(_mm256_cmp_ps(_mm256_load_ps(n.bound[2]), z, _CMP_LE_OQ),
                              _mm256_cmp_ps(z, _mm256_load_ps(n.bound[5]), _CMP_LE_OQ)));
            const uint32_t hit = (uint32_t) _mm256_movemask_ps(in);
            if (!hit) return -1;
            ref = n.child[__builtin_ctz(hit)];
        }
        return -1 - ref;
    }

    /// The ray starts within 1e-3 of the scale of p (Mitsuba spawns rays 1e-6
    /// to 1e-4 off the surface).
    bool starts_at(const RayD &ray, const Vec3 &p) const {
        const Vec3 w = ray.o - p;
        return dot(w, w) <= 1e-6 * m_tree.scale * m_tree.scale;
    }

    /// Keep a hit of `ray` as the origin of the rays spawned from it, with
    /// F at Newton's last point when `root` (intersect()) holds the hit's.
    void remember(const RayD &ray, const Hit &h, OriginPoint &o, const RootPoint *root = nullptr) const {
        o.surface = m_tree.domains[h.domain].surface;
        o.p = ray.o + ray.d * h.t;
        o.evaluated = root && root->t == h.t;
        if (o.evaluated) {
            o.u = root->u;
            o.v = root->v;
            o.at = root->at;
        } else {
            o.u = h.u_unwrapped;
            o.v = h.v_unwrapped;
        }
    }

    /// Pieces a shadow ray may leave for later (more are settled at once)
    static constexpr int Deferred = 16;

    /// The last few pieces a ray crosses only outside [0, maxt].
    struct Settled {
        static constexpr int Size = 4;
        uint32_t piece[Size] = { (uint32_t) -1, (uint32_t) -1, (uint32_t) -1, (uint32_t) -1 };
        int next = 0;
        bool has(uint32_t p) const {
            return piece[0] == p || piece[1] == p || piece[2] == p || piece[3] == p;
        }
        void add(uint32_t p) {
            piece[next] = p;
            next = (next + 1) % Size;
        }
    };

    /// The bounds of everything the tree can report.
    const Box &bounds() const { return m_bounds; }
    size_t node_count() const { return m_nodes.size(); }
    /// The walk's nodes, leaves and root (INT32_MIN: no surface); tools/replay.cpp
    /// writes them out for tools/wavefront.py
    const std::vector<WideNode> &wide_nodes() const { return m_nodes; }
    const std::vector<LeafPiece> &leaves() const { return m_leaves; }
    int32_t root() const { return m_root; }
    uint64_t memory_bytes() const {
        return m_nodes.size() * sizeof(WideNode) + m_leaves.size() * sizeof(LeafPiece) + m_inside.memory_bytes() +
               m_support.memory_bytes();
    }

private:
    static std::atomic<uint64_t> &serials() {
        static std::atomic<uint64_t> n{ 0 };
        return n;
    }

    static constexpr int32_t Empty = std::numeric_limits<int32_t>::min();
    /// Depth of the octree (<= 20) plus the levels that split a leaf of many
    /// surfaces (<= 7), times the 7 siblings each level leaves on the stack.
    static constexpr int MaxDepth = 28;
    static constexpr int StackSize = 7 * MaxDepth + 1;
    /// 1 + 2 gamma_3: slab distances carry at most three roundings.
    static constexpr float RoundingSlack = 1.f + 2.f * (3.f * 5.96046448e-8f) / (1.f - 3.f * 5.96046448e-8f);

    /// One ray's descent, nearest boxes first: next_leaf() gives the leaves it
    /// enters in turn, each beginning before the nearest root so far.
    class Walk {
    public:
        Walk(const TreeTraversal &tree, const RayD &ray) : m_t(tree) {
            // The ray in single precision, for the boxes (which are rounded outwards)
            for (int a = 0; a < 3; ++a) {
                float d = (float) ray.d[a];
                // A zero component would give 0 * inf = NaN on a face
                if (d == 0.f) d = std::copysign(1e-30f, d);
                m_org[a] = _mm256_set1_ps((float) ray.o[a]);
                m_rcp[a] = _mm256_set1_ps(1.f / d);
                m_near[a] = d < 0.f ? 3 + a : a;
                m_far[a] = d < 0.f ? a : 3 + a;
            }
            m_limit = round_up(ray.maxt);
            if (tree.m_root != Empty) m_stack[m_top++] = { tree.m_root, 0.f };
        }

        /// No box beyond t needs a visit: a root at t is known.
        void shorten(double t) { m_limit = std::min(m_limit, round_up(t)); }
        void finish() { m_top = 0; }

        /// The next leaf the ray enters, or -1.
        int32_t next_leaf() {
            while (m_top > 0) {
                Item item = m_stack[--m_top];
                if (item.t > m_limit) continue;  // begins beyond the nearest root so far
                // Down the nearest child, the others onto the stack
                while (item.ref >= 0) {
                    const WideNode &n = m_t.m_nodes[(size_t) item.ref];
                    VECSURF_COUNT(nodes);
                    __m256 tnear = _mm256_setzero_ps(), tfar = _mm256_set1_ps(m_limit);
                    for (int a = 0; a < 3; ++a) {
                        __m256 t0 = _mm256_mul_ps(_mm256_sub_ps(_mm256_load_ps(n.bound[m_near[a]]), m_org[a]), m_rcp[a]),
                               t1 = _mm256_mul_ps(_mm256_sub_ps(_mm256_load_ps(n.bound[m_far[a]]), m_org[a]), m_rcp[a]);
                        tnear = _mm256_max_ps(tnear, t0);
                        tfar = _mm256_min_ps(tfar, t1);
                    }
                    // Allow for the rounding of the slab distances (Ize 2013)
                    uint32_t hit = (uint32_t) _mm256_movemask_ps(
                        _mm256_cmp_ps(tnear, _mm256_mul_ps(tfar, _mm256_set1_ps(RoundingSlack)), _CMP_LE_OQ));
                    if (!hit) break;
                    alignas(32) float tn[WideNode::Width];
                    _mm256_store_ps(tn, tnear);
                    int c = __builtin_ctz(hit);
                    hit &= hit - 1;
                    item = { n.child[c], tn[c] };
                    // More than one: keep the nearest, the rest sorted on the stack
                    int first = m_top;
                    for (; hit; hit &= hit - 1) {
                        int b = __builtin_ctz(hit);
                        Item it{ n.child[b], tn[b] };
                        if (it.t < item.t) std::swap(it, item);
                        int k = m_top++;
                        while (k > first && m_stack[k - 1].t < it.t) {
                            m_stack[k] = m_stack[k - 1];
                            --k;
                        }
                        m_stack[k] = it;
                    }
                }
                if (item.ref < 0) {
                    VECSURF_COUNT(leaves);
                    return -1 - item.ref;
                }
            }
            return -1;
        }

    private:
        struct Item { int32_t ref; float t; };
        const TreeTraversal &m_t;
        __m256 m_org[3], m_rcp[3];
        int m_near[3], m_far[3];  ///< the bound met first along each axis: lo, or hi when d < 0
        float m_limit;
        int m_top = 0;
        Item m_stack[StackSize];
    };

    /// A child while building: a leaf, or a node with its own children.
    struct Entry {
        Box box;
        int32_t leaf = -1;           ///< >= 0: a LeafPiece
        std::vector<Entry> kids;     ///< otherwise: a node's children
        double area() const {
            Vec3 e = box.extent();
            return e.x * e.y + e.y * e.z + e.z * e.x;
        }
    };

    static Box bound(const std::vector<Entry> &kids) {
        Box b{ Vec3(1e300, 1e300, 1e300), Vec3(-1e300, -1e300, -1e300) };
        for (const Entry &k : kids) b = join(b, k.box);
        return b;
    }

    /// The entries of octree node `node`: a node with two or more occupied
    /// children, or its one occupied descendant, or nothing.
    void collect(uint32_t node, std::vector<Entry> &out) {
        const Node &nd = m_tree.nodes[node];
        std::vector<Entry> kids;
        if (nd.first_child < 0) {
            for (uint32_t q = 0; nd.domain >= 0 && q < nd.domain_count; ++q) {
                uint32_t d = (uint32_t) nd.domain + q;
                const Domain &dom = m_tree.domains[d];
                Box box = dom.box.expanded(m_tree.margin);
                for (uint32_t k = 0; k < dom.piece_count; ++k) {
                    uint32_t p = m_tree.piece_index[dom.piece_begin + k];
                    Box b = Box(m_tree.pieces[p].aabb), met;
                    bool empty = false;
                    for (int a = 0; a < 3; ++a) {
                        met.lo[a] = std::max(b.lo[a], box.lo[a]);
                        met.hi[a] = std::min(b.hi[a], box.hi[a]);
                        empty |= met.lo[a] > met.hi[a];
                    }
                    if (empty) continue;  // no root of this piece is accepted here
                    Entry e;
                    e.box = met;
                    e.leaf = (int32_t) m_leaves.size();
                    m_leaves.push_back({ d, p, m_tree.pieces[p].cap });
                    kids.push_back(std::move(e));
                }
            }
        } else {
            for (int c = 0; c < 8; ++c) collect((uint32_t) nd.first_child + c, kids);
        }
        if (kids.size() == 1) {
            out.push_back(std::move(kids[0]));
        } else if (!kids.empty()) {
            Entry e;
            e.box = bound(kids);
            e.kids = std::move(kids);
            out.push_back(std::move(e));
        }
    }

    /// Give every node at most Width children: open child nodes while they fit
    /// (largest first), and group the children of a node that has too many.
    static void shape(Entry &e) {
        if (e.leaf >= 0) return;
        while (e.kids.size() > (size_t) WideNode::Width) {
            // A leaf of many surfaces: group along the longest axis
            Vec3 ext = e.box.extent();
            int axis = ext.x > ext.y ? (ext.x > ext.z ? 0 : 2) : (ext.y > ext.z ? 1 : 2);
            std::sort(e.kids.begin(), e.kids.end(), [&](const Entry &a, const Entry &b) {
                return a.box.center()[axis] < b.box.center()[axis];
            });
            size_t n = e.kids.size(), groups = std::min<size_t>(WideNode::Width, (n + 7) / 8);
            std::vector<Entry> grouped(groups);
            for (size_t k = 0; k < n; ++k) grouped[k * groups / n].kids.push_back(std::move(e.kids[k]));
            for (Entry &g : grouped) g.box = bound(g.kids);
            e.kids = std::move(grouped);
        }
        for (;;) {
            int best = -1;
            for (size_t k = 0; k < e.kids.size(); ++k) {
                const Entry &c = e.kids[k];
                if (c.leaf >= 0 || e.kids.size() - 1 + c.kids.size() > (size_t) WideNode::Width)
                    continue;
                if (best < 0 || c.area() > e.kids[(size_t) best].area()) best = (int) k;
            }
            if (best < 0) break;
            Entry opened = std::move(e.kids[(size_t) best]);
            e.kids.erase(e.kids.begin() + best);
            for (Entry &c : opened.kids) e.kids.push_back(std::move(c));
        }
        for (Entry &c : e.kids) shape(c);
    }

    /// Store node e (depth first, so that a subtree is contiguous).
    int32_t emit(const Entry &e, int depth = 1) {
        if (e.leaf >= 0) return -1 - e.leaf;
        if (depth > MaxDepth) throw TreeError("the classification tree is too deep to walk");
        int32_t index = (int32_t) m_nodes.size();
        m_nodes.emplace_back();
        WideNode n;
        for (int c = 0; c < WideNode::Width; ++c) {
            for (int a = 0; a < 3; ++a) {
                n.bound[a][c] = std::numeric_limits<float>::infinity();
                n.bound[3 + a][c] = -std::numeric_limits<float>::infinity();
            }
            n.child[c] = Empty;
        }
        for (size_t c = 0; c < e.kids.size(); ++c) {
            Boxf b(e.kids[c].box);
            for (int a = 0; a < 3; ++a) {
                n.bound[a][c] = b.lo[a];
                n.bound[3 + a][c] = b.hi[a];
            }
            n.child[c] = emit(e.kids[c], depth + 1);
        }
        m_nodes[(size_t) index] = n;
        return index;
    }

    void build() {
        std::vector<Entry> top;
        m_nodes.clear();
        m_leaves.clear();
        collect(0, top);
        if (top.empty()) {
            m_root = Empty;
            m_bounds = m_tree.root;
            return;
        }
        Entry &root = top[0];
        shape(root);
        m_bounds = root.box;
        m_root = emit(root);
    }

    const Tree &m_tree;
    const DomainIteration &m_iteration;
    const uint64_t m_serial;
    std::vector<WideNode> m_nodes;
    std::vector<LeafPiece> m_leaves;
    int32_t m_root = Empty;
    Box m_bounds;
    InsideProof m_inside;
    SupportProof m_support;
};

/**
 * The shape's last hit in each lane of a thread's ray packets. Mitsuba's
 * frame kernel traces a path's rays in turn in the same lane of the same
 * packet (the camera ray, then the shadow rays and the bounce spawned from
 * its hit), so the lane's last hit is where its next rays start, and F there
 * (evaluated once) gives their origin's tangent plane. A stale or foreign
 * entry costs nothing but the test that the ray does not start at it.
 */
class OriginLanes {
public:
    static constexpr size_t Lanes = 16;

    /// Trace lane i's ray; one that is not a shadow ray leaves its hit. (A
    /// miss leaves the entry: the ray may have been spawned from another
    /// shape that shares the tree, whose callback is still to come.)
    Hit intersect(const TreeTraversal &walk, size_t i, const RayD &ray, bool any_hit, bool traversal_only,
                  bool support = true) {
        i %= Lanes;
        OriginPoint *o = m_owner[i] == walk.serial() ? &m_at[i] : nullptr;
        Hit h = walk.intersect(ray, any_hit, traversal_only, o, support, any_hit ? nullptr : &m_root);
        if (!any_hit && h.valid()) {
            m_owner[i] = walk.serial();
            walk.remember(ray, h, m_at[i], &m_root);
        }
        return h;
    }

private:
    uint64_t m_owner[Lanes] = {};
    OriginPoint m_at[Lanes];
    RootPoint m_root;  ///< the last ray's (scratch)
};

} // namespace vecsurf
