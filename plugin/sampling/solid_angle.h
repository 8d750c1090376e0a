/*
    solid_angle.h -- points of an area-emitting figure sampled by the solid
    angle its parts subtend from the reference point (sample_direction).

    Each surface's parameter rectangle is a quadtree of cells (a few tens of
    thousands of leaves over the figure); every node keeps a sphere bounding
    F over it and the moments of its normals over its area: A, the vector
    area M = integral of n dA and Q = integral of n n^T dA. From a reference
    point x a sample walks down from the figure's surfaces to one leaf,
    taking each child with probability in proportion to its importance

        I = (P(w) + 1e-3 A) / max(d^2, r^2),

    w the unit direction from the node's centre to x, d the distance, r the
    sphere's radius, and P(w) = integral of max(0, n . w) dA the node's area
    projected towards x, so that I is the solid angle of the node's side that
    faces x. With t = n . w distributed over the node's area with
    the mean M . w / A and the variance w^T Q w / A - mean^2 that the moments
    give, and taken as uniform on mean +- h (h = sqrt(3 variance)),

        P(w) = A mean            if mean >= h,
               A (mean + h)^2 / 4h   if |mean| < h,     0 if mean <= -h:

    exact for a flat node, for a sphere (A / 4: by Archimedes' theorem n . w is
    uniform on [-1, 1] over a sphere) and for a hemisphere from any side, and
    smooth across a node's horizon. The 1e-3 A keeps every
    node reachable, so that no estimate can bias the result. Inside the leaf
    (u, v) is uniform, so the density is exact:

        p_A = P(leaf) / (du dv |F_u x F_v|),   p_omega = p_A dist^2 / |cos|,

    and pdf_direction walks the path that the leaf's index spells out to the
    same P(leaf).
*/

#pragma once

#include "sampling/area_sampling.h"
#include "tree/parallel.h"

#include <drjit/while_loop.h>

#include <cmath>
#include <vector>

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum> class SolidAngleSampler {
public:
    MI_IMPORT_TYPES()
    using Interaction = FigureInteraction<Float, Spectrum>;
    using ParameterPoint = typename Interaction::ParameterPoint;

    /// Floats per node: centre, radius, A, M, Q (xx yy zz xy xz yz).
    static constexpr uint32_t NodeFields = 14;
    static constexpr double Floor = 1e-3;
    /// Levels 0 .. TableLevels keep P(w) itself, summed over their leaves, for
    /// the directions of a cube map of 6 x BinsPerSide^2 bins: their nodes are
    /// too wide for the moments (a quarter of a sphere seen obliquely, 15% off)
    static constexpr int TableLevels = 3, BinsPerSide = 16;
    static constexpr uint32_t Bins = 6 * BinsPerSide * BinsPerSide;
    /// Leaves over the whole figure, at most (per surface a power of two per side).
    static constexpr size_t LeafBudget = 1 << 18;

    /// For an untrimmed figure; `flip` as the shape's flip_normals.
    bool build(const std::vector<vecsurf::Surface> &surfaces, bool flip) {
        m_enabled = false;
        for (const auto &s : surfaces)
            if (s.trim) return false;  // a trimmed figure samples by area
        m_surfaces = (uint32_t) surfaces.size();
        m_levels = 2;
        while (m_levels < 8 && ((size_t) 1 << (2 * (m_levels + 1))) * m_surfaces <= LeafBudget) ++m_levels;
        const int C = m_per_side = 1 << m_levels;
        m_per_surface = (uint32_t) ((((size_t) 1 << (2 * (m_levels + 1))) - 1) / 3);
        std::vector<ScalarFloat> data((size_t) NodeFields * m_per_surface * m_surfaces, 0.f);
        std::vector<Node> level, upper;
        m_table_levels = std::min(TableLevels, m_levels - 1);
        m_table_nodes = (uint32_t) ((((size_t) 1 << (2 * (m_table_levels + 1))) - 1) / 3);
        std::vector<ScalarFloat> table((size_t) Bins * m_table_nodes * m_surfaces, 0.f);
        for (uint32_t k = 0; k < m_surfaces; ++k) {
            const vecsurf::Surface &s = surfaces[k];
            double du = (s.u_max - s.u_min) / C, dv = (s.v_max - s.v_min) / C;
            level.assign((size_t) C * C, Node());
            for (int i = 0; i < C; ++i)
                for (int j = 0; j < C; ++j)
                    level[(size_t) i * C + j] = leaf(s, s.u_min + du * i, s.v_min + dv * j, du, dv, flip);
            tabulate(table, k, level);
            for (int l = m_levels; l >= 0; --l) {
                int n = 1 << l;
                for (int i = 0; i < n; ++i)
                    for (int j = 0; j < n; ++j)
                        store(data, k, l, i, j, level[(size_t) i * n + j]);
                if (l == 0) break;
                upper.assign((size_t) (n / 2) * (n / 2), Node());
                for (int i = 0; i < n / 2; ++i)
                    for (int j = 0; j < n / 2; ++j) {
                        const Node *c[4] = { &level[(size_t) (2 * i) * n + 2 * j], &level[(size_t) (2 * i) * n + 2 * j + 1],
                                             &level[(size_t) (2 * i + 1) * n + 2 * j], &level[(size_t) (2 * i + 1) * n + 2 * j + 1] };
                        upper[(size_t) i * (n / 2) + j] = join(c);
                    }
                level.swap(upper);
            }
        }
        m_nodes = dr::load<FloatStorage>(data.data(), data.size());
        m_table = dr::load<FloatStorage>(table.data(), table.size());
        m_enabled = true;
        return true;
    }

    bool enabled() const { return m_enabled; }

    /// A cell by importance from x (detached), and (u, v) uniform in it; the
    /// path's probability P(cell).
    std::pair<ParameterPoint, Float> sample(const Interaction &I, const Point3f &x, const Point2f &sample,
                                            Mask active) const {
        Float s = dr::clip(sample.x(), 0.f, dr::OneMinusEpsilon<Float>);
        Float prob = 1.f;
        UInt32 surface = 0;
        if (m_surfaces > 1) {
            // The surfaces' roots: take the one where s falls among their importances
            std::vector<Float> w(m_surfaces);
            Float total = 0.f;
            for (uint32_t k = 0; k < m_surfaces; ++k) {
                w[k] = importance(x, UInt32(k * m_per_surface), true, active);
                total += w[k];
            }
            Float target = s * total, before = 0.f, chosen_w = 0.f;
            Mask found = false;
            for (uint32_t k = 0; k < m_surfaces; ++k) {
                Mask here = !found && (target < before + w[k] || k + 1 == m_surfaces);
                surface = dr::select(here, UInt32(k), surface);
                chosen_w = dr::select(here, w[k], chosen_w);
                Float b = before;
                s = dr::select(here, (target - b) / dr::maximum(w[k], dr::Smallest<Float>), s);
                found |= here;
                before += w[k];
            }
            prob = chosen_w / total;
            active &= total > 0.f;
        }
        /* Levels 1 .. L as symbolic loops (the tabulated levels, then those by
           moments), one child per iteration: the kernel holds one
           importance's code, not 4 L of them, as LLVM's time to compile a
           kernel grows faster than its code. A level's four importances are
           kept in w[] until its last child, then one of them is taken. */
        UInt32 i = 0, j = 0;
        auto descend = [&](int first, int last, bool tab) {
            if (first > last) return;
            UInt32 l = (uint32_t) first, c = 0, off = offset(0, first), side = 1u << first;
            Float w0 = 0.f, w1 = 0.f, w2 = 0.f, w3 = 0.f;
            std::tie(l, c, off, side, i, j, s, prob, active, w0, w1, w2, w3) = dr::while_loop(
                std::make_tuple(l, c, off, side, i, j, s, prob, active, w0, w1, w2, w3),
                [last](const UInt32 &l, const UInt32 &, const UInt32 &, const UInt32 &, const UInt32 &,
                       const UInt32 &, const Float &, const Float &, const Mask &, const Float &, const Float &,
                       const Float &, const Float &) { return l <= (uint32_t) last; },
                [&, tab](UInt32 &l, UInt32 &c, UInt32 &off, UInt32 &side, UInt32 &i, UInt32 &j, Float &s,
                         Float &prob, Mask &active, Float &w0, Float &w1, Float &w2, Float &w3) {
                    UInt32 node = surface * m_per_surface + off + (2 * i + (c >> 1)) * side + 2 * j + (c & 1u);
                    Float wc = importance(x, node, tab, active);
                    w0 = dr::select(c == 0u, wc, w0);
                    w1 = dr::select(c == 1u, wc, w1);
                    w2 = dr::select(c == 2u, wc, w2);
                    w3 = dr::select(c == 3u, wc, w3);
                    Mask end = c == 3u;
                    const Float w[4] = { w0, w1, w2, w3 };
                    Float total = 0.f;
                    for (uint32_t k = 0; k < 4; ++k) total += w[k];
                    Float target = s * total, before = 0.f, chosen_w = w[3];
                    UInt32 child = 3;
                    Mask found = false;
                    Float t = s;
                    for (uint32_t k = 0; k < 3; ++k) {
                        Mask here = !found && target < before + w[k];
                        child = dr::select(here, UInt32(k), child);
                        chosen_w = dr::select(here, w[k], chosen_w);
                        Float b = before;
                        t = dr::select(here, (target - b) / dr::maximum(w[k], dr::Smallest<Float>), t);
                        found |= here;
                        before += w[k];
                    }
                    t = dr::select(found, t, (target - before) / dr::maximum(w[3], dr::Smallest<Float>));
                    s = dr::select(end, dr::clip(t, 0.f, dr::OneMinusEpsilon<Float>), s);
                    prob = dr::select(end, prob * (chosen_w / total), prob);
                    active &= !end || total > 0.f;
                    i = dr::select(end, 2 * i + (child >> 1), i);
                    j = dr::select(end, 2 * j + (child & 1u), j);
                    next_child(end, l, c, off, side);
                },
                "vecsurf_solid_angle_sample");
        };
        descend(1, m_table_levels, true);
        descend(m_table_levels + 1, m_levels, false);
        ParameterPoint q;
        q.surface = surface;
        q.R = I.ranges_of(surface, active);
        ScalarFloat inv_c = 1.f / (ScalarFloat) m_per_side;
        q.u = dr::clip(q.R.u_min + (Float(i) + s) * inv_c * q.R.su, q.R.u_lo, q.R.u_hi);
        q.v = dr::clip(q.R.v_min + (Float(j) + sample.y()) * inv_c * q.R.sv, q.R.v_lo, q.R.v_hi);
        return { q, dr::select(active, prob, 0.f) };
    }

    /// P(cell) of q's cell from x: the walk that sample() takes to it.
    Float probability(const Point3f &x, const ParameterPoint &q, Mask active) const {
        const int C = m_per_side;
        auto index = [&](const Float &t, const Float &lo, const Float &size) {
            return UInt32(dr::clip(dr::floor2int<Int32>((t - lo) / size * (ScalarFloat) C), 0, C - 1));
        };
        UInt32 ci = index(q.u, q.R.u_min, q.R.su), cj = index(q.v, q.R.v_min, q.R.sv);
        Float prob = 1.f;
        if (m_surfaces > 1) {
            Float total = 0.f, mine = 0.f;
            for (uint32_t k = 0; k < m_surfaces; ++k) {
                Float w = importance(x, UInt32(k * m_per_surface), true, active);
                total += w;
                mine = dr::select(q.surface == k, w, mine);
            }
            prob = mine / total;
        }
        // The same loops as sample()'s, along the path that (ci, cj) spells out
        auto ascend = [&](int first, int last, bool tab) {
            if (first > last) return;
            UInt32 l = (uint32_t) first, c = 0, off = offset(0, first), side = 1u << first;
            Float total = 0.f, mine = 0.f;
            std::tie(l, c, off, side, prob, total, mine) = dr::while_loop(
                std::make_tuple(l, c, off, side, prob, total, mine),
                [last](const UInt32 &l, const UInt32 &, const UInt32 &, const UInt32 &, const Float &,
                       const Float &, const Float &) { return l <= (uint32_t) last; },
                [&, tab](UInt32 &l, UInt32 &c, UInt32 &off, UInt32 &side, Float &prob, Float &total,
                         Float &mine) {
                    UInt32 shift = (uint32_t) m_levels - l;
                    UInt32 i = ci >> shift, j = cj >> shift;
                    UInt32 ii = 2 * (i >> 1u) + (c >> 1), jj = 2 * (j >> 1u) + (c & 1u);
                    Float w = importance(x, q.surface * m_per_surface + off + ii * side + jj, tab, active);
                    total += w;
                    mine = dr::select(ii == i && jj == j, w, mine);
                    Mask end = c == 3u;
                    prob = dr::select(end, prob * (mine / total), prob);
                    total = dr::select(end, 0.f, total);
                    mine = dr::select(end, 0.f, mine);
                    next_child(end, l, c, off, side);
                },
                "vecsurf_solid_angle_probability");
        };
        ascend(1, m_table_levels, true);
        ascend(m_table_levels + 1, m_levels, false);
        return dr::select(active && prob > 0.f, prob, 0.f);
    }

    int per_side() const { return m_per_side; }
    size_t leaves() const { return (size_t) m_surfaces << (2 * m_levels); }

    /// Density by area at F(u, v) of a leaf of probability `prob`.
    Float density(const Float &prob, const ParameterPoint &q, const Vector3f &fu, const Vector3f &fv) const {
        return cell_density(prob, q, fu, fv, m_per_side);
    }

private:
    using FloatStorage = DynamicBuffer<Float>;

    struct Node {
        double lo[3] = { 1e300, 1e300, 1e300 }, hi[3] = { -1e300, -1e300, -1e300 };
        double M[3] = { 0, 0, 0 };              ///< vector area
        double Q[6] = { 0, 0, 0, 0, 0, 0 };     ///< integral of n n^T dA: xx yy zz xy xz yz
        double area = 0;
    };

    /// A leaf: A and M by 4 x 4 Gauss-Legendre (M integrates F_u x F_v
    /// itself), the box of the Gauss points and the corners grown by the
    /// largest step between them (the surface between them bulges by less).
    static Node leaf(const vecsurf::Surface &s, double u0, double v0, double du, double dv, bool flip) {
        const double *x = vecsurf::GaussLegendreX, *w = vecsurf::GaussLegendreW;
        Node n;
        vecsurf::Vec3 P[6][6];
        const double at[6] = { 0.0, 0.5 + 0.5 * x[0], 0.5 + 0.5 * x[1], 0.5 + 0.5 * x[2], 0.5 + 0.5 * x[3], 1.0 };
        for (int a = 0; a < 6; ++a)
            for (int b = 0; b < 6; ++b) {
                vecsurf::SurfacePoint sp = s.eval(u0 + du * at[a], v0 + dv * at[b]);
                P[a][b] = sp.p;
                for (int c = 0; c < 3; ++c) {
                    n.lo[c] = std::min(n.lo[c], sp.p[c]);
                    n.hi[c] = std::max(n.hi[c], sp.p[c]);
                }
                if (a == 0 || b == 0 || a == 5 || b == 5) continue;
                vecsurf::Vec3 N = vecsurf::cross(sp.fu, sp.fv);
                double g = w[a - 1] * w[b - 1] * du * dv * 0.25, len = vecsurf::norm(N);
                n.area += g * len;
                for (int c = 0; c < 3; ++c) n.M[c] += g * N[c] * (flip ? -1.0 : 1.0);
                if (len > 0) {
                    const int i0[6] = { 0, 1, 2, 0, 0, 1 }, i1[6] = { 0, 1, 2, 1, 2, 2 };
                    for (int c = 0; c < 6; ++c) n.Q[c] += g * N[i0[c]] * N[i1[c]] / len;
                }
            }
        double step = 0;
        for (int a = 0; a < 6; ++a)
            for (int b = 0; b < 6; ++b) {
                if (a + 1 < 6) step = std::max(step, vecsurf::norm(P[a][b] - P[a + 1][b]));
                if (b + 1 < 6) step = std::max(step, vecsurf::norm(P[a][b] - P[a][b + 1]));
            }
        for (int c = 0; c < 3; ++c) { n.lo[c] -= step; n.hi[c] += step; }
        if (!std::isfinite(n.area)) n = Node();
        return n;
    }

    static const Node &empty() {
        static const Node none;
        return none;
    }

    static Node join(const Node *c[4]) {
        Node n;
        for (int k = 0; k < 4; ++k) {
            n.area += c[k]->area;
            for (int a = 0; a < 3; ++a) {
                n.lo[a] = std::min(n.lo[a], c[k]->lo[a]);
                n.hi[a] = std::max(n.hi[a], c[k]->hi[a]);
                n.M[a] += c[k]->M[a];
            }
            for (int a = 0; a < 6; ++a) n.Q[a] += c[k]->Q[a];
        }
        return n;
    }

    /// The walks' step: the next child of the node, or after its fourth
    /// (`end`) the first child of the next level's (offset, nodes per side).
    static void next_child(const Mask &end, UInt32 &l, UInt32 &c, UInt32 &off, UInt32 &side) {
        off = dr::select(end, off + side * side, off);
        side = dr::select(end, side * 2u, side);
        l = dr::select(end, l + 1u, l);
        c = dr::select(end, UInt32(0u), c + 1u);
    }

    /// Surface k's node (l, i, j): level l holds 2^l x 2^l nodes.
    uint32_t offset(uint32_t k, int l) const {
        return k * m_per_surface + (uint32_t) ((((size_t) 1 << (2 * l)) - 1) / 3);
    }

    /// P(w) of a node by its moments (the model of the top), in double.
    static double projected(const Node &n, const double w[3]) {
        if (!(n.area > 0)) return 0.0;
        double mean = (n.M[0] * w[0] + n.M[1] * w[1] + n.M[2] * w[2]) / n.area;
        double wQw = n.Q[0] * w[0] * w[0] + n.Q[1] * w[1] * w[1] + n.Q[2] * w[2] * w[2] +
                     2 * (n.Q[3] * w[0] * w[1] + n.Q[4] * w[0] * w[2] + n.Q[5] * w[1] * w[2]);
        double h = std::sqrt(3 * std::max(wQw / n.area - mean * mean, 0.0));
        double t = mean >= h ? mean : mean <= -h ? 0.0 : (mean + h) * (mean + h) / (4 * std::max(h, 1e-300));
        return n.area * t;
    }

    /// The centre direction of cube-map bin b.
    static void bin_direction(uint32_t b, double w[3]) {
        uint32_t face = b / (BinsPerSide * BinsPerSide), rest = b % (BinsPerSide * BinsPerSide);
        double s = 2.0 * ((rest / BinsPerSide) + 0.5) / BinsPerSide - 1, t = 2.0 * ((rest % BinsPerSide) + 0.5) / BinsPerSide - 1;
        int axis = (int) (face / 2);
        double sign = face % 2 ? -1.0 : 1.0;
        w[axis] = sign;
        w[(axis + 1) % 3] = s;
        w[(axis + 2) % 3] = t;
        double len = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
        for (int a = 0; a < 3; ++a) w[a] /= len;
    }

    /// Tables of the top levels of surface k from its leaves (C x C): each
    /// node of the deepest tabulated level sums the models of its nodes two
    /// levels down (16 nodes, narrow enough for the moments).
    void tabulate(std::vector<ScalarFloat> &table, uint32_t k, const std::vector<Node> &leaves) const {
        const int C = m_per_side, T = m_table_levels, n = 1 << T;
        const int fine_level = std::min(T + 2, m_levels), nf = 1 << fine_level, group = C / nf;
        std::vector<Node> fine((size_t) nf * nf);
        for (int i = 0; i < C; ++i)
            for (int j = 0; j < C; ++j) {
                Node &f = fine[(size_t) (i / group) * nf + j / group];
                const Node *pair[4] = { &f, &leaves[(size_t) i * C + j], &empty(), &empty() };
                f = join(pair);
            }
        const int span = nf / n;
        std::vector<double> acc((size_t) n * n * Bins, 0.0);
        vecsurf::parallel_for((uint32_t) (n * n), 0, [&](uint32_t b0, uint32_t b1) {
            double w[3];
            for (uint32_t q = b0; q < b1; ++q) {
                int ni = (int) q / n, nj = (int) q % n;
                for (uint32_t b = 0; b < Bins; ++b) {
                    bin_direction(b, w);
                    double sum = 0;
                    for (int i = ni * span; i < (ni + 1) * span; ++i)
                        for (int j = nj * span; j < (nj + 1) * span; ++j)
                            sum += projected(fine[(size_t) i * nf + j], w);
                    acc[(size_t) q * Bins + b] = sum;
                }
            }
        });
        for (int l = T; l >= 0; --l) {
            int m = 1 << l;
            for (int i = 0; i < m; ++i)
                for (int j = 0; j < m; ++j) {
                    size_t local = (((size_t) 1 << (2 * l)) - 1) / 3 + (size_t) i * m + j;
                    for (uint32_t b = 0; b < Bins; ++b) {
                        double sum = 0;  // the level-T nodes under (l, i, j)
                        int f = 1 << (T - l);
                        for (int a = i * f; a < (i + 1) * f; ++a)
                            for (int c = j * f; c < (j + 1) * f; ++c) sum += acc[((size_t) a * n + c) * Bins + b];
                        table[((size_t) k * m_table_nodes + local) * Bins + b] = (ScalarFloat) sum;
                    }
                }
        }
    }

    /// A node's tabulated P(w), bilinear between the bin centres of w's face
    /// of the cube map (clamped at the face's edge).
    Float tabulated(const UInt32 &base, const Vector3f &w, Mask active) const {
        Vector3f a = dr::abs(w);
        Mask mx = a.x() >= a.y() && a.x() >= a.z(), my = !mx && a.y() >= a.z();
        UInt32 axis = dr::select(mx, 0u, dr::select(my, 1u, 2u));
        Float major = dr::select(mx, w.x(), dr::select(my, w.y(), w.z()));
        Float s = dr::select(mx, w.y(), dr::select(my, w.z(), w.x())),
              t = dr::select(mx, w.z(), dr::select(my, w.x(), w.y()));
        Float inv = dr::rcp(dr::maximum(dr::abs(major), dr::Smallest<Float>));
        UInt32 face = 2u * axis + dr::select(major < 0.f, 1u, 0u);
        const ScalarFloat B = (ScalarFloat) BinsPerSide;
        // position among the bin centres: centre c at (c + 0.5) / B * 2 - 1
        Float x = dr::clip((s * inv + 1.f) * (0.5f * B) - 0.5f, 0.f, B - 1.f),
              y = dr::clip((t * inv + 1.f) * (0.5f * B) - 0.5f, 0.f, B - 1.f);
        UInt32 i0 = UInt32(dr::minimum(dr::floor2int<Int32>(x), BinsPerSide - 2)),
               j0 = UInt32(dr::minimum(dr::floor2int<Int32>(y), BinsPerSide - 2));
        Float fx = x - Float(i0), fy = y - Float(j0);
        UInt32 at = base + face * (uint32_t) (BinsPerSide * BinsPerSide) + i0 * (uint32_t) BinsPerSide + j0;
        Float p00 = dr::gather<Float>(m_table, at, active), p01 = dr::gather<Float>(m_table, at + 1u, active),
              p10 = dr::gather<Float>(m_table, at + (uint32_t) BinsPerSide, active),
              p11 = dr::gather<Float>(m_table, at + (uint32_t) BinsPerSide + 1u, active);
        return dr::lerp(dr::lerp(p00, p01, fy), dr::lerp(p10, p11, fy), fx);
    }

    void store(std::vector<ScalarFloat> &data, uint32_t k, int l, int i, int j, const Node &n) const {
        ScalarFloat *f = &data[(size_t) NodeFields * (offset(k, l) + (uint32_t) (i * (1 << l) + j))];
        if (!(n.area > 0)) return;  // never taken: no area
        double r = 0;
        for (int a = 0; a < 3; ++a) {
            f[a] = (ScalarFloat) (0.5 * (n.lo[a] + n.hi[a]));
            r += 0.25 * (n.hi[a] - n.lo[a]) * (n.hi[a] - n.lo[a]);
            f[5 + a] = (ScalarFloat) n.M[a];
        }
        f[3] = (ScalarFloat) std::sqrt(r);
        f[4] = (ScalarFloat) n.area;
        for (int a = 0; a < 6; ++a) f[8 + a] = (ScalarFloat) n.Q[a];
    }

    /// The importance from x of a node (see the top); `tab`: a node of the
    /// tabulated levels.
    Float importance(const Point3f &x, const UInt32 &node, bool tab, Mask active) const {
        Float f[NodeFields];
        for (uint32_t k = 0; k < NodeFields; ++k)
            f[k] = dr::gather<Float>(m_nodes, node * NodeFields + k, active);
        Vector3f w = x - Point3f(f[0], f[1], f[2]);
        Float d2 = dr::squared_norm(w);
        w *= dr::rsqrt(dr::maximum(d2, dr::Smallest<Float>));
        // t = n . w over the node's area: its mean and variance from M and Q,
        // t taken as uniform on mean +- sqrt(3 variance)
        Float area = f[4], inv_area = dr::rcp(dr::maximum(area, dr::Smallest<Float>));
        Float mean = dr::dot(Vector3f(f[5], f[6], f[7]), w) * inv_area;
        Float wQw = f[8] * w.x() * w.x() + f[9] * w.y() * w.y() + f[10] * w.z() * w.z() +
                    2.f * (f[11] * w.x() * w.y() + f[12] * w.x() * w.z() + f[13] * w.y() * w.z());
        Float h = dr::sqrt(3.f * dr::maximum(wQw * inv_area - mean * mean, 0.f));
        Float straddle = dr::square(mean + h) / (4.f * dr::maximum(h, dr::Smallest<Float>));
        Float projected = area * dr::select(mean >= h, mean, dr::select(mean <= -h, 0.f, straddle));
        if (tab) {
            // node's place among its surface's first nodes, the tabulated ones
            UInt32 k = node / m_per_surface, local = node - k * m_per_surface;
            projected = tabulated((k * m_table_nodes + local) * Bins, w, active);
        }
        return dr::select(active, (projected + (ScalarFloat) Floor * area) / dr::maximum(d2, f[3] * f[3]), 0.f);
    }

    FloatStorage m_nodes, m_table;
    uint32_t m_surfaces = 0, m_per_surface = 0, m_table_nodes = 0;
    int m_table_levels = 0;
    int m_levels = 0, m_per_side = 0;
    bool m_enabled = false;
};

NAMESPACE_END(mitsuba)
