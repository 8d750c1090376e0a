/*
    tree_cache.h -- one classification tree for every shape of the same
    definition and settings. A shape's tree is built in world space less
    the translation of its to_world (rays are moved by the same amount
    before the walk), so shapes that differ only by where they stand share
    the tree, its memory and its build: sixteen tori on a table build once.
    The last few trees used outlive their shapes, so that a scene loaded
    again (each stage of a gradient study, each test) does not build again.
*/

#pragma once

#include "tree/tree_builder.h"
#include "trace/tree_traversal.h"

#include <deque>
#include <map>
#include <memory>
#include <mutex>

namespace vecsurf {

/// A classification tree with what walks it: immutable once built.
struct SharedTree {
    std::vector<Surface> surfaces;  ///< placed by to_world less its translation
    Tree tree;
    std::unique_ptr<DomainIteration> iteration;
    std::unique_ptr<TreeTraversal> traversal;
};

/// Everything the tree depends on, as bytes: the surfaces (programs, patches,
/// ranges, the linear part of to_world) and the tree's parameters, and F
/// itself at a few parameter points (so that whatever the program holds,
/// two surfaces share a key only if they agree there too).
inline std::string tree_key(const std::vector<Surface> &surfaces, const TreeParameters &p) {
    std::string key;
    auto put = [&](const void *data, size_t size) { key.append((const char *) data, size); };
    auto num = [&](double x) { put(&x, sizeof(x)); };
    auto integer = [&](int64_t x) { put(&x, sizeof(x)); };
    num(p.gamma); num(p.min_distance); integer(p.max_depth); integer(p.neighbors);
    integer((int) p.split); num(p.max_normal_angle); integer((int64_t) p.max_samples);
    integer((int64_t) p.default_sample_budget);
    for (const Surface &s : surfaces) {
        integer(s.is_patch);
        num(s.u_min); num(s.u_max); num(s.v_min); num(s.v_max);
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) num(s.to_world[r][c]);
        if (s.trim) {  // the region and where the surface lies in the face's parameters
            integer(s.face); num(s.face_u0); num(s.face_su); num(s.face_v0); num(s.face_sv); num(s.trim_scale);
            s.trim->append_key(key);
        }
        if (s.is_patch) {
            integer(s.patch.deg_u); integer(s.patch.deg_v); integer(s.patch.rational);
            put(s.patch.control.data(), s.patch.control.size() * sizeof(double));
        } else {
            for (const Instr &in : s.program.code) {
                integer((int) in.op); integer(in.a); integer(in.b); integer(in.k); num(in.c);
            }
            for (uint32_t o : s.program.out) integer(o);
            put(s.program.params.data(), s.program.params.size() * sizeof(double));
        }
        for (int k = 0; k < 16; ++k) {
            double a = (k * 0.618033988749895) - std::floor(k * 0.618033988749895),
                   b = (k * 0.754877666246693) - std::floor(k * 0.754877666246693);
            SurfacePoint sp = s.eval(s.u_min + a * (s.u_max - s.u_min), s.v_min + b * (s.v_max - s.v_min));
            for (int c = 0; c < 3; ++c) { num(sp.p[c]); num(sp.fu[c]); num(sp.fv[c]); }
        }
    }
    return key;
}

/// The trees last built or shared are kept this long after their last shape
/// is gone (a scene loaded again, as a script's loop or a test suite does,
/// finds them): at most KeepTrees of them, together at most KeepBytes.
constexpr size_t KeepTrees = 8;
constexpr uint64_t KeepBytes = 64ull << 20;

struct TreeCache {
    std::mutex lock;
    std::map<std::string, std::weak_ptr<const SharedTree>> trees;
    std::deque<std::pair<std::shared_ptr<const SharedTree>, uint64_t>> kept;  ///< newest last, with bytes

    static TreeCache &instance() {
        static TreeCache c;
        return c;
    }

    /// t among the kept, as the newest (the oldest go past the limits).
    void keep(const std::shared_ptr<const SharedTree> &t) {
        for (auto it = kept.begin(); it != kept.end(); ++it)
            if (it->first == t) {
                kept.erase(it);
                break;
            }
        kept.emplace_back(t, t->tree.memory_bytes() + t->traversal->memory_bytes());
        uint64_t total = 0;
        for (const auto &k : kept) total += k.second;
        while (kept.size() > KeepTrees || (kept.size() > 1 && total > KeepBytes)) {
            total -= kept.front().second;
            kept.pop_front();
        }
    }
};

/// The shared tree for these surfaces (translation removed) and parameters:
/// built here the first time, shared while any shape holds it (or it is
/// among the last few used).
inline std::shared_ptr<const SharedTree> shared_tree(std::vector<Surface> surfaces,
                                                     const TreeParameters &params,
                                                     bool *built = nullptr) {
    TreeCache &c = TreeCache::instance();
    std::string key = tree_key(surfaces, params);
    // One build at a time: a scene loading many copies in parallel builds once
    std::lock_guard<std::mutex> guard(c.lock);
    for (auto it = c.trees.begin(); it != c.trees.end();)  // forget trees nobody holds
        it = it->second.expired() ? c.trees.erase(it) : std::next(it);
    if (auto found = c.trees.find(key); found != c.trees.end())
        if (auto tree = found->second.lock()) {
            if (built) *built = false;
            c.keep(tree);
            return tree;
        }
    auto t = std::make_shared<SharedTree>();
    t->surfaces = std::move(surfaces);
    t->tree = TreeBuilder(t->surfaces, params).build();
    t->iteration = std::make_unique<DomainIteration>(t->surfaces, t->tree);
    t->traversal = std::make_unique<TreeTraversal>(t->tree, *t->iteration);
    c.trees[key] = t;
    c.keep(t);
    if (built) *built = true;
    return t;
}

/// How many shapes hold t (the cache's own hold not counted).
inline long shapes_holding(const std::shared_ptr<const SharedTree> &t) {
    TreeCache &c = TreeCache::instance();
    std::lock_guard<std::mutex> guard(c.lock);
    long n = t.use_count();
    for (const auto &k : c.kept) n -= k.first == t;
    return n;
}

} // namespace vecsurf
