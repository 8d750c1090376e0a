/*
    tree_cache.h -- one classification tree for every shape of the same
    definition and settings. A shape's tree is built in world space less
    the translation of its to_world (rays are moved by the same amount
    before the walk), so shapes that differ only by where they stand share
    the tree, its memory and its build: sixteen tori on a table build once.
*/

#pragma once

#include "tree/tree_builder.h"
#include "trace/tree_traversal.h"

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

/// The shared tree for these surfaces (translation removed) and parameters:
/// built here the first time, shared while any shape holds it.
inline std::shared_ptr<const SharedTree> shared_tree(std::vector<Surface> surfaces,
                                                     const TreeParameters &params,
                                                     bool *built = nullptr) {
    static std::mutex lock;
    static std::map<std::string, std::weak_ptr<const SharedTree>> cache;
    std::string key = tree_key(surfaces, params);
    // One build at a time: a scene loading many copies in parallel builds once
    std::lock_guard<std::mutex> guard(lock);
    for (auto it = cache.begin(); it != cache.end();)  // forget trees nobody holds
        it = it->second.expired() ? cache.erase(it) : std::next(it);
    if (auto found = cache.find(key); found != cache.end())
        if (auto tree = found->second.lock()) {
            if (built) *built = false;
            return tree;
        }
    auto t = std::make_shared<SharedTree>();
    t->surfaces = std::move(surfaces);
    t->tree = TreeBuilder(t->surfaces, params).build();
    t->iteration = std::make_unique<DomainIteration>(t->surfaces, t->tree);
    t->traversal = std::make_unique<TreeTraversal>(t->tree, *t->iteration);
    cache[key] = t;
    if (built) *built = true;
    return t;
}

} // namespace vecsurf
