/*
    replay.cpp -- the shape's callback alone, on the rays of the bench's scene.

    Traces the rays a path tracer of depth 3 casts in `python -m vecsurf
    bench`'s scene (camera at (0, -4.5, 2.2), fov 35, a point light at
    (2, -3, 4), a constant sky, a floor at z = -1.05 of half-width 5;
    cosine-weighted bounces, spawned 8.94e-5 (1 + max |p|) off the surface as
    Mitsuba spawns them) once, then replays them through the tree walk and the
    per-domain iteration, kind by kind: camera rays, bounces and shadow rays
    from the shape and from the floor, and the shadow rays Mitsuba's `path`
    also casts: to the sky, uniform over the sphere (half of them into the
    shape), and to the light from below the shape's horizon (its visibility is
    tested before the BSDF says the light is behind). No Mitsuba, no Embree:
    what the callback costs, per ray.

        cmake -S . -B build -DVECSURF_REPLAY=ON && ninja -C build vecsurf_replay
        build/vecsurf_replay torus|sphere|teapot [repeats] [teapot.bpt] [--dump FILE] [--classes]

    With --dump FILE it also writes the rays, the walk's wide nodes, the
    leaves' pieces, the callback's t per ray (inf: no hit) and the floor's
    Newton seeds to FILE, for tools/wavefront.py (the walk and Newton as one
    Dr.Jit kernel): a list of named arrays, each `name\0`, a dtype
    `f4|f8|i4|u1\0`, a uint64 count, then the values (little-endian).

    Built with -DVECSURF_COUNTERS (CMake: VECSURF_REPLAY_COUNTERS=ON) it also
    prints, per ray of each kind, what the iteration did (docs/performance.md).
    Timings on a shared machine wander; instructions do not:
        valgrind --tool=callgrind --toggle-collect='*replay_kind*' build/vecsurf_replay torus 1
    (each kind is replayed twice: once timed, once for the floor's seeds);
    VECSURF_KIND=k replays kind k alone, once (one kind's instructions).

    The counting build with --classes prints instead where the replay's time
    goes by what settled each ray (a proof before the walk, no leaf, leaves
    only, Newton, a saddle's departure, a search), kind by kind, hit or miss:
    cycles per ray (rdtsc) and each class's share of all the rays' cycles.
*/

#include "tree/tree_builder.h"
#include "trace/tree_traversal.h"
#include "surfaces/compiled_formula.h"

#include <algorithm>
#include <chrono>
#include <deque>
#include <limits>
#include <cstdio>
#include <cstring>
#include <random>
#include <string>
#include <unordered_set>
#include <tuple>
#include <x86intrin.h>

using namespace vecsurf;

namespace {

Surface expression(const char *x, const char *y, const char *z, double u1, double v1) {
    std::map<std::string, double> constants = { { "pi", M_PI }, { "e", M_E } };
    Parser p(constants, {});
    p.program().out[0] = p.parse(x);
    p.program().out[1] = p.parse(y);
    p.program().out[2] = p.parse(z);
    Surface s;
    s.program = p.program();
    Parser::pair_sincos(s.program);
    s.program.mark_dependencies();
    s.u_min = 0;
    s.u_max = u1;
    s.v_min = 0;
    s.v_max = v1;
    s.detect_edges();
    // VECSURF_INTERPRET=1: the interpreter, for comparison
    std::string why;
    if (!std::getenv("VECSURF_INTERPRET") && !compile_formula(s, &why))
        std::fprintf(stderr, "formula interpreted: %s\n", why.c_str());
    return s;
}

struct Ray {
    int kind;
    bool any_hit;
    RayD ray;
    /// The shape's hit the ray is spawned from, as the plugin remembers it
    /// per lane (none with VECSURF_NO_ORIGIN); `first`: the first ray
    /// spawned there in the replay's order, which evaluates F at it
    OriginPoint *origin = nullptr;
    bool first = false;
};

const char *kinds[] = { "camera", "bounce from shape", "bounce from floor", "shadow from shape",
                        "shadow from floor", "sky from shape", "sky from floor", "below from shape" };
constexpr int Kinds = 8;

Vec3 unit(const Vec3 &v) { return v * (1.0 / norm(v)); }

/// The bench's rays, traced once with the shape itself and the floor.
std::vector<Ray> trace_rays(const std::vector<Surface> &S, const Tree &T, const TreeTraversal &tr, int paths,
                            std::deque<OriginPoint> &origins) {
    std::vector<Ray> rays;
    const bool use_origins = !getenv("VECSURF_NO_ORIGIN");
    std::mt19937 rng(7);
    std::uniform_real_distribution<double> U(0, 1);
    std::mt19937 rng2(11);  // the sky's own stream: the other rays stay as they were
    std::uniform_real_distribution<double> U2(0, 1);
    const Vec3 cam(0, -4.5, 2.2), light(2, -3, 4);
    const Vec3 fwd = unit(Vec3(0, 0, 0) - cam), right = unit(cross(fwd, Vec3(0, 0, 1))), up = cross(right, fwd);
    const double tf = std::tan(0.5 * 35 * M_PI / 180);
    auto spawn = [](const Vec3 &p, const Vec3 &n, const Vec3 &d) {
        double off = (1 + std::max({ std::abs(p.x), std::abs(p.y), std::abs(p.z) })) * 8.94e-5;
        return p + n * (dot(n, d) > 0 ? off : -off);
    };
    for (int i = 0; i < paths; ++i) {
        Vec3 d = unit(fwd + right * ((2 * U(rng) - 1) * tf) + up * ((2 * U(rng) - 1) * tf)), o = cam;
        int from = 0;  // 0: the camera, 1: the shape, 2: the floor
        OriginPoint *origin = nullptr;
        for (int depth = 0; depth < 3; ++depth) {
            rays.push_back({ depth == 0 ? 0 : (from == 1 ? 1 : 2), false, { o, d, 1e30 }, origin });
            RootPoint root;
            Hit h = tr.intersect(rays.back().ray, false, false, nullptr, true, &root);
            const size_t spawned = rays.size();  // the rays from here on start at this hit
            double t_floor = d.z < 0 ? (-1.05 - o.z) / d.z : 1e30;
            if (t_floor < 0 || std::abs(o.x + t_floor * d.x) > 5 || std::abs(o.y + t_floor * d.y) > 5) t_floor = 1e30;
            Vec3 p, n;
            if (h.valid() && h.t < t_floor) {
                p = o + d * h.t;
                SurfacePoint e = S[T.domains[h.domain].surface].eval(h.u, h.v);
                n = cross(e.fu, e.fv);
                if (!(norm(n) > 0)) break;
                n = unit(n);
                if (dot(n, d) > 0) n = n * -1.0;
                from = 1;
                if (use_origins) {
                    origins.emplace_back();
                    origin = &origins.back();
                    tr.remember(rays.back().ray, h, *origin, &root);
                }
            } else if (t_floor < 1e30) {
                p = o + d * t_floor;
                n = Vec3(0, 0, 1);
                from = 2;
                origin = nullptr;
            } else {
                break;
            }
            Vec3 l = unit(light - p);
            if (dot(l, n) > 0) {
                Vec3 so = spawn(p, n, l);
                rays.push_back({ from == 1 ? 3 : 4, true, { so, l, norm(light - so) * (1 - 1e-4) } });
            } else if (from == 1) {
                /* Mitsuba's path tracer tests the light's visibility before
                   the BSDF says the light is below the horizon */
                Vec3 so = spawn(p, n, l);
                rays.push_back({ 7, true, { so, l, norm(light - so) * (1 - 1e-4) } });
            }
            {
                // ... and samples the constant sky uniformly over the sphere (half inward)
                double z = 2 * U2(rng2) - 1, ph = 2 * M_PI * U2(rng2), r = std::sqrt(std::max(0.0, 1 - z * z));
                Vec3 w(r * std::cos(ph), r * std::sin(ph), z);
                rays.push_back({ from == 1 ? 5 : 6, true, { spawn(p, n, w), w, 1e30 } });
            }
            for (size_t k = spawned; k < rays.size(); ++k) rays[k].origin = origin;
            Vec3 t1 = unit(std::abs(n.x) > 0.5 ? cross(n, Vec3(0, 1, 0)) : cross(n, Vec3(1, 0, 0))), t2 = cross(n, t1);
            double r1 = U(rng), r2 = U(rng), rr = std::sqrt(r1), ph = 2 * M_PI * r2;
            d = t1 * (rr * std::cos(ph)) + t2 * (rr * std::sin(ph)) + n * std::sqrt(std::max(0.0, 1 - r1));
            o = spawn(p, n, d);
        }
    }
    return rays;
}

/// One replay of the rays of one kind: how many, how many hit.
inline __attribute__((always_inline)) std::pair<size_t, size_t> replay(const TreeTraversal &tr,
                                                                      const std::vector<Ray> &rays, int kind) {
    size_t n = 0, hits = 0;
    RootPoint root;  // (as the plugin's lanes keep it: the spawned rays' origins below were kept so)
    for (const Ray &q : rays)
        if (q.kind == kind) {
            if (q.first) q.origin->evaluated = false;
            hits += tr.intersect(q.ray, q.any_hit, false, q.origin, true, q.any_hit ? nullptr : &root).valid();
            ++n;
        }
    return { n, hits };
}

/// The bench's rays of one kind. Not inlined, so that a profiler can count
/// it alone (`valgrind --tool=callgrind --toggle-collect='*replay_kind*'`).
__attribute__((noinline)) std::pair<size_t, size_t> replay_kind(const TreeTraversal &tr, const std::vector<Ray> &rays,
                                                               int kind) {
    return replay(tr, rays, kind);
}

#if defined(VECSURF_COUNTERS)
/// What settled a ray, by the counters it moved (the costliest that applies).
enum RayClass { ProvedFirst, NoLeaf, LeavesOnly, Newton, Departure, Search, Classes };
const char *class_names[] = { "proved before the walk", "no leaf", "leaves, no Newton", "Newton",
                              "saddle's departure", "search" };

/// --classes: each ray once more (after one replay to warm the caches),
/// timed alone by the time-stamp counter and put in its class.
void replay_classes(const TreeTraversal &tr, const std::vector<Ray> &rays) {
    double cycles[Kinds][2][Classes] = {}, all = 0;
    size_t count[Kinds][2][Classes] = {};
    RootPoint root;
    for (int pass = 0; pass < 2; ++pass)
        for (const Ray &q : rays) {
            if (q.first) q.origin->evaluated = false;
            const Counters c0 = counters;
            const uint64_t t0 = __rdtsc();
            const bool hit = tr.intersect(q.ray, q.any_hit, false, q.origin, true, q.any_hit ? nullptr : &root).valid();
            const uint64_t t1 = __rdtsc();
            if (pass == 0) continue;
            const Counters &c = counters;
            const int k = c.searches > c0.searches                                             ? Search
                          : c.departed > c0.departed                                           ? Departure
                          : c.newton > c0.newton                                               ? Newton
                          : c.leaves > c0.leaves                                               ? LeavesOnly
                          : c.support_proved > c0.support_proved || c.inside_proved > c0.inside_proved ? ProvedFirst
                                                                                               : NoLeaf;
            cycles[q.kind][hit][k] += double(t1 - t0);
            ++count[q.kind][hit][k];
            all += double(t1 - t0);
        }
    printf("%-18s %-4s %-22s %7s %9s %6s\n", "kind", "", "settled by", "rays", "cycles", "share");
    for (int kind = 0; kind < Kinds; ++kind)
        for (int hit = 0; hit < 2; ++hit)
            for (int k = 0; k < Classes; ++k)
                if (count[kind][hit][k])
                    printf("%-18s %-4s %-22s %7zu %9.0f %6.3f\n", kinds[kind], hit ? "hit" : "miss", class_names[k],
                           count[kind][hit][k], cycles[kind][hit][k] / count[kind][hit][k], cycles[kind][hit][k] / all);
}
#endif

/// Rays tangent to the figure at uniformly random parameter points, in a
/// random direction of the tangent plane, moved off the surface along the
/// normal by 1e-8 to 1e-3 of the tree's size (log-uniform, either side):
/// what a silhouette sample of the projective integrators casts. Each is
/// traced from 2 sizes back (nearest hit; any hit to 2 sizes beyond the
/// point) and from the point itself, as the integrators spawn them from the
/// silhouette (nearest hit; any hit to 2 sizes on).
std::vector<Ray> grazing_rays(const std::vector<Surface> &S, const Tree &T, int n) {
    std::vector<Ray> rays;
    std::mt19937 rng(13);
    std::uniform_real_distribution<double> U(0, 1);
    while ((int) rays.size() < n) {
        const Surface &s = S[std::min<size_t>(S.size() - 1, (size_t) (U(rng) * S.size()))];
        SurfacePoint e = s.eval(s.u_min + U(rng) * (s.u_max - s.u_min), s.v_min + U(rng) * (s.v_max - s.v_min));
        Vec3 nrm = cross(e.fu, e.fv);
        if (!(norm(nrm) > 0) || !(norm(e.fu) > 0) || !(norm(e.fv) > 0)) continue;
        nrm = unit(nrm);
        double ph = 2 * M_PI * U(rng);
        Vec3 d = unit(unit(e.fu) * std::cos(ph) + unit(e.fv) * std::sin(ph));
        double off = std::pow(10.0, -8 + 5 * U(rng)) * T.scale * (U(rng) < 0.5 ? -1 : 1);
        if (getenv("VECSURF_OFF")) off = atof(getenv("VECSURF_OFF")) * T.scale;
        Vec3 p = e.p + nrm * off;
        rays.push_back({ 0, false, { p - d * (2 * T.scale), d, 1e30 } });
        rays.push_back({ 1, true, { p - d * (2 * T.scale), d, 4 * T.scale } });
        rays.push_back({ 2, false, { p, d, 1e30 } });  // from the silhouette itself
        rays.push_back({ 3, true, { p, d, 2 * T.scale } });
    }
    return rays;
}

/// The grazing rays of one kind (`--toggle-collect='*replay_grazing*'`; noipa:
/// not folded into replay_kind, which has the same body).
__attribute__((noinline, noipa)) std::pair<size_t, size_t> replay_grazing(const TreeTraversal &tr,
                                                                        const std::vector<Ray> &rays, int kind) {
    return replay(tr, rays, kind);
}

/// The walk alone (traversal_only: every leaf the ray enters, no piece
/// tried): the first of the iteration's floors. It walks farther than a
/// trace, which stops at the nearest root.
__attribute__((noinline)) size_t walk_alone(const TreeTraversal &tr, const std::vector<Ray> &rays) {
    size_t hits = 0;
    volatile bool only = true;  // (a constant would let the compiler drop the walk: it returns nothing)
    for (const Ray &q : rays) hits += tr.intersect(q.ray, q.any_hit, only).valid();
    return hits;
}

/// One named array of the dump.
template <typename T> void put(FILE *f, const char *name, const char *dtype, const std::vector<T> &a) {
    fwrite(name, 1, strlen(name) + 1, f);
    fwrite(dtype, 1, strlen(dtype) + 1, f);
    uint64_t n = a.size();
    fwrite(&n, sizeof n, 1, f);
    fwrite(a.data(), sizeof(T), a.size(), f);
}

/// The rays, the walk's tree and the callback's answers (--dump; tools/wavefront.py).
void dump(const char *path, const Tree &T, const TreeTraversal &tr, const std::vector<Ray> &rays,
          const std::vector<NewtonSeed> &seeds) {
    FILE *f = fopen(path, "wb");
    if (!f) {
        perror(path);
        exit(1);
    }
    std::vector<double> o, d, maxt, t;
    std::vector<uint8_t> any;
    std::vector<int32_t> kind;
    for (const Ray &q : rays) {
        for (int a = 0; a < 3; ++a) {
            o.push_back(q.ray.o[a]);
            d.push_back(q.ray.d[a]);
        }
        maxt.push_back(q.ray.maxt);
        any.push_back(q.any_hit);
        kind.push_back(q.kind);
        t.push_back(tr.intersect(q.ray, q.any_hit).t);
    }
    put(f, "ray_o", "f8", o);
    put(f, "ray_d", "f8", d);
    put(f, "ray_maxt", "f8", maxt);
    put(f, "ray_any_hit", "u1", any);
    put(f, "ray_kind", "i4", kind);
    put(f, "callback_t", "f8", t);
    std::vector<float> bound;
    std::vector<int32_t> child;
    for (const WideNode &n : tr.wide_nodes()) {
        for (int k = 0; k < 6; ++k) bound.insert(bound.end(), n.bound[k], n.bound[k] + WideNode::Width);
        child.insert(child.end(), n.child, n.child + WideNode::Width);
    }
    put(f, "node_bound", "f4", bound);  // [node][lo x, y, z, hi x, y, z][8]
    put(f, "node_child", "i4", child);  // >= 0 a node, < 0 the leaf -1 - child, INT_MIN empty
    put(f, "root", "i4", std::vector<int32_t>{ tr.root() });
    std::vector<int32_t> leaf_piece;
    std::vector<double> leaf_box;  // the domain's box grown by the margin
    for (const LeafPiece &lp : tr.leaves()) {
        leaf_piece.push_back((int32_t) lp.piece);
        Box b = T.domains[lp.domain].box.expanded(T.margin);
        for (int a = 0; a < 3; ++a) leaf_box.push_back(b.lo[a]);
        for (int a = 0; a < 3; ++a) leaf_box.push_back(b.hi[a]);
    }
    put(f, "leaf_piece", "i4", leaf_piece);
    put(f, "leaf_box", "f8", leaf_box);
    /* A piece: its rectangle u0 u1 v0 v1, F F_u F_v at the centre, F_uu F_uv
       F_vv (the seed's model), n0 h0 h1 (its slab), its aabb lo, hi */
    std::vector<double> piece;
    for (const Piece &p : T.pieces) {
        double row[] = { p.u0, p.u1, p.v0, p.v1,
                         p.pc.x, p.pc.y, p.pc.z, p.fu.x, p.fu.y, p.fu.z, p.fv.x, p.fv.y, p.fv.z,
                         p.fuu.x, p.fuu.y, p.fuu.z, p.fuv.x, p.fuv.y, p.fuv.z, p.fvv.x, p.fvv.y, p.fvv.z,
                         p.n0.x, p.n0.y, p.n0.z, p.h0, p.h1,
                         p.aabb.lo[0], p.aabb.lo[1], p.aabb.lo[2], p.aabb.hi[0], p.aabb.hi[1], p.aabb.hi[2] };
        piece.insert(piece.end(), std::begin(row), std::end(row));
    }
    put(f, "piece", "f8", piece);  // [piece][33]
    put(f, "margin_scale", "f8", std::vector<double>{ T.margin, T.scale });
    std::vector<double> seed;  // [seed][o, d, e1, e2, maxt, u, v]: where the iteration started Newton
    for (const NewtonSeed &q : seeds) {
        double row[] = { q.o.x, q.o.y, q.o.z, q.d.x, q.d.y, q.d.z, q.e1.x, q.e1.y, q.e1.z,
                         q.e2.x, q.e2.y, q.e2.z, q.maxt, q.u, q.v };
        seed.insert(seed.end(), std::begin(row), std::end(row));
    }
    put(f, "seed", "f8", seed);
    fclose(f);
}

/// The closed forms of the torus and the sphere: F, F_u, F_v, written out.
struct ClosedForm {
    bool torus;
    VECSURF_INLINE void eval(double u, double v, Vec3 &p, Vec3 &fu, Vec3 &fv) const {
        double su = std::sin(u), cu = std::cos(u), sv = std::sin(v), cv = std::cos(v);
        if (torus) {
            double rho = 1 + 0.35 * cv;
            p = Vec3(rho * cu, rho * su, 0.35 * sv);
            fu = Vec3(-rho * su, rho * cu, 0);
            fv = Vec3(-0.35 * sv * cu, -0.35 * sv * su, 0.35 * cv);
        } else {
            p = Vec3(su * cv, su * sv, cu);
            fu = Vec3(cu * cv, cu * sv, -su);
            fv = Vec3(-su * sv, su * cv, 0);
        }
    }
};

/// The iteration's floor: from every seed the iteration started Newton from,
/// one hand-written Newton on the closed form (the same residual e1, e2 . (F -
/// o), the same quadratic exit and stall rule, no certificate, no chart, no
/// interpreter). Returns the hits in range, to keep the work.
__attribute__((noinline)) size_t newton_floor(const ClosedForm &F, const std::vector<NewtonSeed> &seeds,
                                              double scale) {
    size_t hits = 0;
    const double quadratic = 1e-5 * scale;
    for (const NewtonSeed &s : seeds) {
        double u = s.u, v = s.v, g_best = std::numeric_limits<double>::infinity();
        int worse = 0;
        bool converged = false;
        Vec3 p, fu, fv;
        for (int it = 0; it < DomainIteration::MaxNewtonSteps; ++it) {
            F.eval(u, v, p, fu, fv);
            Vec3 w = p - s.o;
            double g1 = dot(s.e1, w), g2 = dot(s.e2, w), g = std::sqrt(g1 * g1 + g2 * g2);
            if (g < 0.9 * g_best) {
                g_best = g;
                worse = 0;
            } else if (++worse >= 2)
                break;
            double j11 = dot(s.e1, fu), j12 = dot(s.e1, fv), j21 = dot(s.e2, fu), j22 = dot(s.e2, fv);
            double det = j11 * j22 - j12 * j21;
            if (!(std::abs(det) > 0.0)) break;
            double du = (j12 * g2 - j22 * g1) / det, dv = (j21 * g1 - j11 * g2) / det;
            u += du;
            v += dv;
            if (std::abs(du) * norm(fu) + std::abs(dv) * norm(fv) <= quadratic) {
                converged = true;
                break;
            }
        }
        double t = dot(p - s.o, s.d) / dot(s.d, s.d);
        hits += converged && t >= 0 && t <= s.maxt;
    }
    return hits;
}

} // namespace

int main(int argc, char **argv) {
    const char *dump_path = nullptr;  // --dump FILE, anywhere on the line
    bool classes = false;             // --classes, anywhere on the line
    for (int i = 1; i < argc; ++i)
        if (!strcmp(argv[i], "--classes")) {
            classes = true;
            for (int j = i; j + 1 <= argc; ++j) argv[j] = argv[j + 1];
            --argc;
#if !defined(VECSURF_COUNTERS)
            fprintf(stderr, "--classes needs the counting build (cmake -DVECSURF_REPLAY_COUNTERS=ON)\n");
            return 2;
#endif
            break;
        }
    for (int i = 1; i + 1 < argc; ++i)
        if (!strcmp(argv[i], "--dump")) {
            dump_path = argv[i + 1];
            for (int j = i; j + 2 <= argc; ++j) argv[j] = argv[j + 2];
            argc -= 2;
            break;
        }
    const std::string which = argc > 1 ? argv[1] : "torus";
    const int repeats = argc > 2 ? std::max(1, atoi(argv[2])) : 5;
    std::vector<Surface> S;
    if (which == "torus")
        S.push_back(expression("(1 + 0.35*cos(v))*cos(u)", "(1 + 0.35*cos(v))*sin(u)", "0.35*sin(v)", 2 * M_PI, 2 * M_PI));
    else if (which == "sphere")
        S.push_back(expression("sin(u)*cos(v)", "sin(u)*sin(v)", "cos(u)", M_PI, 2 * M_PI));
    else if (which == "teapot") {
        // as the bench places it: scaled by 0.4, lowered by 0.6
        for (auto &p : read_bpt_file(argc > 3 ? argv[3] : "python/vecsurf/data/teapot.bpt")) {
            Surface q;
            q.is_patch = true;
            q.patch = p;
            for (size_t i = 0; i < q.patch.control.size(); ++i)
                q.patch.control[i] = q.patch.control[i] * 0.4 - (i % 3 == 2 ? 0.6 : 0.0);
            q.detect_edges();
            S.push_back(q);
        }
    } else {
        fprintf(stderr, "usage: vecsurf_replay torus|sphere|teapot [repeats] [teapot.bpt] [--dump FILE] [--classes]\n");
        return 2;
    }
    Vec3 lo, hi;
    figure_bounds(S, lo, hi);
    TreeParameters P;
    P.min_distance = norm(hi - lo);
    P.default_sample_budget = 1ull << 21;
    Tree T = TreeBuilder(S, P).build();
    DomainIteration it(S, T);
    TreeTraversal tr(T, it);
    std::deque<OriginPoint> origins;
    std::vector<Ray> rays = trace_rays(S, T, tr, 60000, origins);
    {
        /* Each replay of every kind evaluates F once per origin, as a frame
           does, unless the hit kept Newton's point there (RootPoint: the
           origin is evaluated already) */
        std::unordered_set<const OriginPoint *> seen;
        for (int k = 0; k < Kinds; ++k)
            for (Ray &q : rays)
                if (q.kind == k && q.origin) q.first = seen.insert(q.origin).second && !q.origin->evaluated;
    }
    printf("%s: %zu rays, tree %lu bytes; median of %d replays, ns per ray\n", which.c_str(), rays.size(),
           (unsigned long) T.memory_bytes(), repeats);
    printf("inside proof: %zu of %d cells proved\n", tr.inside_proof().proved_cells(),
           InsideProof::Cells * InsideProof::Cells);
    printf("support proof: %zu of %zu cells proved (%.3f s)\n", tr.support_proof().proved_cells(),
           tr.support_proof().cells(), tr.support_proof().build_seconds());
    // Time `replay` (median of the repeats) and print its line, and with
    // counters what the iteration did per ray
    auto measure = [&](const char *name, auto replay) {
        std::vector<double> times;
        size_t n = 0, hits = 0;
        for (int r = 0; r < repeats; ++r) {
#if defined(VECSURF_COUNTERS)
            counters = Counters();
#endif
            auto t0 = std::chrono::steady_clock::now();
            std::tie(n, hits) = replay();
            times.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
        }
        std::sort(times.begin(), times.end());
        double med = times[times.size() / 2];
        printf("%-18s %7zu rays %7zu hits %8.1f\n", name, n, hits, med / std::max<size_t>(n, 1) * 1e9);
#if defined(VECSURF_COUNTERS)
        const Counters &c = counters;
        double N = std::max<size_t>(n, 1);
        printf("    per ray: pieces %.3f, Newton runs %.3f, evaluations %.3f (%.3f of them in %.3f searches); "
               "proved by a tangent plane %.3f (where a grazing ray passes closest %.3f), by departure %.3f; whole rectangle: no root %.3f, at most one %.3f, unknown %.3f\n",
               c.pieces / N, c.newton / N, (c.evals + c.boxes) / N, c.boxes / N, c.searches / N,
               (c.plane_settled + c.plane_nearest) / N, c.grazing / N, c.departed / N, c.excluded / N,
               (c.whole_unique + c.whole_at_most_one) / N, c.whole_unknown / N);
        printf("    grazing tries: no root %.3f, the farther root %.3f, another %.3f; evaluations finding where a ray passes closest %.3f; "
               "convex caps passed %.3f, pieces they spared %.3f; origins known %.3f; roots nearest on their cap %.3f; walk: nodes %.3f, leaves %.3f, tried %.3f; blocked from inside %.3f; cleared by a supporting plane %.3f\n",
               c.graze_miss / N, c.graze_far / N, c.graze_other / N, c.closest_evals / N, c.cap_passed / N,
               c.cap_skipped / N, c.origin_known / N, c.cap_nearest / N, c.nodes / N, c.leaves / N, c.domains / N,
               c.inside_proved / N, c.support_proved / N);
#endif
        return med;
    };
#if defined(VECSURF_COUNTERS)
    if (classes) {
        replay_classes(tr, rays);
        return 0;
    }
#endif
    double total = 0;
    const int only_kind = getenv("VECSURF_KIND") ? atoi(getenv("VECSURF_KIND")) : -1;
    for (int k = 0; k < Kinds; ++k)
        if (only_kind < 0 || only_kind == k) total += measure(kinds[k], [&] { return replay_kind(tr, rays, k); });
    printf("all rays %.1f ms\n", total * 1e3);
    std::vector<double> walk;
    for (int r = 0; r < repeats; ++r) {
        auto t0 = std::chrono::steady_clock::now();
        walk_alone(tr, rays);
        walk.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    }
    std::sort(walk.begin(), walk.end());
    printf("the walk alone (every leaf entered, no piece tried) %.1f ms\n", walk[walk.size() / 2] * 1e3);
    {
        /* Not in the bench's frame, and not in "all rays": the rays the
           projective integrators cast at silhouettes (docs/differentiable.md) */
        const std::vector<Ray> grazing = grazing_rays(S, T, 40000);
        printf("grazing rays (tangent at a random point, passing 1e-8 to 1e-3 of the size off it, either side):\n");
        const char *names[] = { "  nearest hit", "  any hit (shadow)", "  from it, nearest", "  from it, any hit" };
        for (int k = 0; k < 4; ++k) measure(names[k], [&] { return replay_grazing(tr, grazing, k); });
        if (which == "sphere") {
            /* Against the unit sphere's quadratic: hit or miss, and t. A root
               nearer than 1e-3 to a spawned ray's origin is left out (the
               origin zone decides it) */
            size_t wrong = 0, far = 0;
            double worst = 0;
            for (const Ray &q : grazing) {
                const Vec3 &o = q.ray.o, &d = q.ray.d;
                const double b = dot(o, d), c = dot(o, o) - 1, disc = b * b - c;
                const bool spawned = q.kind >= 2;
                double t = -1;
                if (disc >= 0)
                    for (double r : { -b - std::sqrt(disc), -b + std::sqrt(disc) })
                        if (r >= (spawned ? 1e-3 : 0.0) && r <= q.ray.maxt) { t = r; break; }
                if (spawned && disc >= 0 && std::abs(-b - std::sqrt(disc)) < 1e-3) continue;
                const Hit h = tr.intersect(q.ray, q.any_hit);
                if (h.valid() != (t >= 0)) { ++wrong; if (getenv("VECSURF_SHOW")) printf("    kind %d off %.3g hit %d t %.6g closed %.6g\n", q.kind, std::sqrt(std::max(0.0, c - b * b + 1)) - 1, (int) h.valid(), h.t, t); }
                else if (t >= 0 && !q.any_hit) worst = std::max(worst, std::abs(h.t - t));
                ++far;
            }
            printf("  against the closed form: %zu of %zu disagree on hit or miss, t within %.2g\n", wrong, far, worst);
        }
    }
    if ((which == "teapot" && !dump_path) || only_kind >= 0) return 0;
    // The seeds of one replay of every kind, then the closed-form Newton from them
    std::vector<NewtonSeed> seeds;
    newton_seeds = &seeds;
    for (int k = 0; k < Kinds; ++k) replay_kind(tr, rays, k);
    newton_seeds = nullptr;
    if (dump_path) dump(dump_path, T, tr, rays, seeds);
    if (which == "teapot") return 0;
    ClosedForm F{ which == "torus" };
    std::vector<double> floor;
    size_t floor_hits = 0;
    for (int r = 0; r < repeats; ++r) {
        auto t0 = std::chrono::steady_clock::now();
        floor_hits = newton_floor(F, seeds, T.scale);
        floor.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    }
    std::sort(floor.begin(), floor.end());
    double walk_ms = walk[walk.size() / 2] * 1e3, newton_ms = floor[floor.size() / 2] * 1e3;
    printf("closed-form Newton from the iteration's %zu seeds (%.3f per ray, %zu roots in range) %.1f ms\n",
           seeds.size(), double(seeds.size()) / rays.size(), floor_hits, newton_ms);
    printf("floor of the method (walk alone + closed-form Newton) %.1f ms; all rays / floor %.2f\n",
           walk_ms + newton_ms, total * 1e3 / (walk_ms + newton_ms));
}
