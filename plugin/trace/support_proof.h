/*
    support_proof.h -- a ray that leaves the figure's hull from a point of
    it misses the whole figure, with nothing traced. The projective
    integrators' silhouette rays start on a sphere's outline along its
    tangent plane (a few 1e-6 above it), and a bounce or shadow ray leaving
    a convex part outward starts just above its tangent plane too; each used
    to walk the tree past the pieces near its origin, each proving its own
    miss.

    The proof is a supporting plane. If the whole figure (every surface,
    untrimmed) lies on one side of the tangent plane at q,
        sigma (x - F(q)) . N(q) <= 0   for every point x of it,
    a ray segment that stays strictly on the other side meets nothing. It is
    proved at build time for every q in a parameter cell C (a grid per
    surface, 4 096 cells in all, plus rows that narrow towards an edge
    collapsed to a point: a cell is proved only a few of its widths from a
    pole, where the parameters' form is indefinite), in two parts:
     - near C, on the rectangle D of the cells up to K beyond it (unwrapped;
       convex): with delta = x - q,
           N(q) . (F(x) - F(q)) = int_0^1 (1 - s) N(q) . F''(q + s delta)[delta, delta] ds
       (N . F_u = N . F_v = 0 at q), so F(D) keeps to the side when the
       form sigma N(C) . F''(E) is negative semi-definite for every cell E
       of D (interval arithmetic; convex_caps.h proves the same of a cap);
     - every other cell E' of every surface, by the mean value theorem in q
       (the gradient of g(q) = (x - F(q)) . N(q) is (x - F) . N_u, N_v, as
       F_u . N = F_v . N = 0): g(q) <= g(q_C) + sum_k |(x - F(C)) . N_k(C)| h_k / 2
       for x in the bounds of F(E'), both halved until it holds (twice;
       blocks of 4 x 4 and 16 x 16 cells first, as one).
    At run time, before any walk, the point q is the hit the ray was spawned
    from when the shape knows it, else the foot of the ray's origin on a
    piece whose box holds it (two Gauss-Newton steps on the piece's Taylor
    model, then one on F per try); the ray's stretch inside the figure's
    bounds is clear when it starts above the plane by more than the rounding
    and leaves the bounds (or ends) before it falls to twice that.
*/

#pragma once

#include "trace/domain_iteration.h"
#include "tree/parallel.h"

#include <algorithm>
#include <chrono>
#include <memory>
#include <mutex>
#include <cmath>
#include <vector>

namespace vecsurf {

class SupportProof {
public:
    static constexpr int MaxCells = 4096;   ///< per figure, over its surfaces
    static constexpr int MaxSurfaces = 64;  ///< beyond: no proof (the build's pairs grow as the square)
    static constexpr int MaxK = 6;          ///< D's cells beyond C, at most, each way

    bool active() const { return m_proved > 0; }
    size_t proved_cells() const { return m_proved; }
    /// The share of the figure's area in proved cells.
    double proved_area() const { return m_area; }
    size_t cells() const { return m_sign.size(); }
    uint64_t memory_bytes() const {
        uint64_t b = m_sign.size() + m_grid.size() * sizeof(Grid);
        for (const Grid &g : m_grid)
            b += (g.ue.size() + g.ve.size()) * sizeof(double) + (g.ub.size() + g.vb.size()) * sizeof(uint16_t);
        return b;
    }
    double build_seconds() const { return m_seconds; }

    void build(const std::vector<Surface> &surfaces, double scale, int threads) {
        const auto t0 = std::chrono::steady_clock::now();
        m_sign.clear();
        m_grid.clear();
        m_proved = 0;
        m_area = 0;
        m_s = &surfaces;
        m_scale = scale;
        const size_t n = surfaces.size();
        if (n == 0 || n > (size_t) MaxSurfaces) return;
        // Cells per parameter: the figure's cells shared among its surfaces
        // (and the rows graded towards a collapsed edge)
        const int G = std::max(2, (int) std::floor(std::sqrt((double) MaxCells / (double) n)));
        size_t total = 0;
        for (const Surface &S : surfaces) {
            Grid g;
            bool uniform_u, uniform_v;
            g.ue = graded(S.u_min, S.u_max, G, S.collapsed[Surface::UMin], S.collapsed[Surface::UMax], uniform_u);
            g.ve = graded(S.v_min, S.v_max, G, S.collapsed[Surface::VMin], S.collapsed[Surface::VMax], uniform_v);
            g.gu = (int) g.ue.size() - 1;
            g.gv = (int) g.ve.size() - 1;
            g.iu = g.gu / (S.u_max - S.u_min);
            g.iv = g.gv / (S.v_max - S.v_min);
            g.ub = Grid::bins_of(g.ue, uniform_u);
            g.vb = Grid::bins_of(g.ve, uniform_v);
            g.first = (uint32_t) total;
            total += (size_t) g.gu * g.gv;
            m_grid.push_back(std::move(g));
        }
        // Every cell's parts (the cell now, its 2 x 2 and 4 x 4 parts when a test needs them)
        m_part.assign(total * Parts, Part());
        m_fine.reset(new std::once_flag[total]);
        m_second.assign(total * Parts, RectBounds2());
        std::vector<char> ok(total, 0);
        parallel_for((uint32_t) total, threads, [&](uint32_t b, uint32_t e) {
            for (uint32_t k = b; k < e; ++k) ok[k] = prepare(k, 0, 0);
        });
        // F unbounded somewhere: nothing is proved
        const bool bounded = std::all_of(ok.begin(), ok.end(), [](char x) { return x != 0; });
        if (bounded) {
            for (size_t k = 0; k < total; ++k)
                m_bounds = k == 0 ? m_part[0].box : join(m_bounds, m_part[k * Parts].box);
            make_blocks();
            m_sign.assign(total, 0);
            parallel_for((uint32_t) total, threads, [&](uint32_t b, uint32_t e) {
                for (uint32_t k = b; k < e; ++k) m_sign[k] = prove(k);
            });
        }
        // The share of the figure's area the proved cells hold (F_u x F_v at their centres)
        double area = 0.0, proved = 0.0;
        for (size_t k = 0; k < m_sign.size(); ++k) {
            const Part &P = m_part[k * Parts];
            const double a = norm(P.nc) * (P.u1 - P.u0) * (P.v1 - P.v0);
            area += a;
            proved += m_sign[k] != 0 ? a : 0.0;
        }
        m_area = area > 0.0 ? proved / area : 0.0;
        m_part = std::vector<Part>();
        m_fine.reset();
        m_second = std::vector<RectBounds2>();
        m_block = std::vector<BlockOf>();
        m_super = std::vector<BlockOf>();
        for (int8_t s : m_sign) m_proved += s != 0;
        if (m_proved == 0) {
            m_sign.clear();
            m_grid.clear();
        }
        m_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    }

    /**
     * Does the ray miss the whole figure? `origin`: the hit it was spawned
     * from when the shape knows it; `piece`: one whose box holds the ray's origin.
     * False when nothing is proved (the ray takes the walk).
     */
    bool clears(const RayD &ray, const Piece *piece, OriginPoint *origin) const {
        if (m_sign.empty() || !(origin || piece)) return false;
        double u, v;
        uint32_t s;
        SurfacePoint at;
        bool evaluated = false;
        if (origin) {
            s = origin->surface;
            u = origin->u;
            v = origin->v;
            if (origin->evaluated) {
                at = origin->at;
                evaluated = true;
            }
        } else {
            const Piece &pc = *piece;
            // The ray must start at the piece (spawned from it)
            const Box near = Box(pc.aabb).expanded(1e-4 * m_scale);
            if (!near.contains(ray.o)) return false;
            s = pc.surface;
            /* The foot of o on the piece's Taylor model (no evaluation): a
               step from the centre, then one on the model. (A third step does
               not change what is cleared: the model's own error, up to 1e-3
               of a sphere's radius on its pieces, is what the exact step
               below corrects.) */
            double du = 0.0, dv = 0.0;
            if (!foot_step(ray.o - pc.pc, pc.fu, pc.fv, du, dv)) return false;
            const SurfacePoint m = pc.taylor(du, dv);
            if (!foot_step(ray.o - m.p, m.fu, m.fv, du, dv)) return false;
            u = pc.cu() + du;
            v = pc.cv() + dv;
        }
        const Surface &S = (*m_s)[s];
        /* The ray's stretch inside the figure's bounds (the rest meets
           nothing): from a spawned ray's origin, inside them, it runs to
           where it leaves them. */
        double t0 = 0.0;
        const bool inside = m_bounds.contains(ray.o);
        if (!inside) {
            double t1 = ray.maxt;
            clip_box(ray, Vec3(1.0 / ray.d.x, 1.0 / ray.d.y, 1.0 / ray.d.z), m_bounds, t0, t1);
            if (!(t0 <= t1)) return true;
        }
        for (int step = 0; step < 3; ++step) {
            const int8_t sign = cell_sign(s, u, v);
            if (sign == 0) return false;
            if (!evaluated) {
                at = S.eval(u, v);
                if (!DomainIteration::finite(at)) return false;
                if (origin && step == 0) {  // kept: the walk's pieces read it (from_origin)
                    origin->at = at;
                    origin->evaluated = true;
                }
            }
            evaluated = false;  // (after a step)
            const Vec3 n = vecsurf::cross(at.fu, at.fv) * (double) sign;
            const double ln = norm(n);
            // Rounding of F, N at (u, v) against the diameter of the bounds
            const double margin = 1e-9 * m_scale * ln;
            const double nd = dot(n, ray.d), h0 = dot(ray.o + ray.d * t0 - at.p, n);
            if (h0 > margin && above_to_the_end(ray, t0, h0, nd, margin, inside)) return true;
            /* A ray along the plane from near it: q may be off its foot,
               the plane tilted against the ray (one Gauss-Newton step) */
            if (nd * nd > 2.5e-3 * ln * ln * dot(ray.d, ray.d) || std::abs(h0) > 1e-3 * m_scale * ln ||
                !foot_step(ray.o - at.p, at.fu, at.fv, u, v))
                return false;
        }
        return false;
    }

    /* Does the ray stay above the plane (h > margin) until it leaves the
       bounds or ends? Its height h0 + (t - t0) nd falls to 2 margin at t*;
       from inside the box, the point there outside it (or t* past maxt)
       means it left them first: one division, not a clip by 1 / d. */
    bool above_to_the_end(const RayD &ray, double t0, double h0, double nd, double margin, bool inside) const {
        if (nd >= 0.0) return true;
        if (!(h0 > 2.0 * margin)) return false;  // (t* not ahead: the test below would not hold)
        const double t = t0 + (h0 - 2.0 * margin) / -nd;
        if (!(t < ray.maxt)) return true;
        if (!inside) {  // (rare: a ray from outside the bounds) its exit by the clip
            double a = 0.0, b = ray.maxt;
            clip_box(ray, Vec3(1.0 / ray.d.x, 1.0 / ray.d.y, 1.0 / ray.d.z), m_bounds, a, b);
            return t > b;
        }
        return !m_bounds.contains(ray.o + ray.d * t);
    }

    /// (u, v) += the Gauss-Newton step to the foot of w = o - F along F_u, F_v.
    VECSURF_INLINE static bool foot_step(const Vec3 &w, const Vec3 &fu, const Vec3 &fv, double &u, double &v) {
        const double a = dot(fu, fu), b = dot(fu, fv), d = dot(fv, fv), det = a * d - b * b;
        if (!(det > 0.0)) return false;
        const double x = dot(w, fu), y = dot(w, fv), inv = 1.0 / det;
        u += (d * x - b * y) * inv;
        v += (a * y - b * x) * inv;
        return true;
    }

    /// The proved side of cell (u, v) of surface s (unwrapped): +-1, or 0.
    int8_t cell_sign(uint32_t s, double u, double v) const {
        const Surface &S = (*m_s)[s];
        const Grid &g = m_grid[s];
        u = Surface::wrap(u, S.wrap_u, S.u_min, S.u_max);
        v = Surface::wrap(v, S.wrap_v, S.v_min, S.v_max);
        if (!(u >= S.u_min && u <= S.u_max && v >= S.v_min && v <= S.v_max)) return 0;
        const int i = g.cell_u(u, S.u_min), j = g.cell_v(v, S.v_min);
        // (u, v) in the cell's closed rectangle, as the proof has it
        if (!(u >= g.ue[i] && u <= g.ue[i + 1] && v >= g.ve[j] && v <= g.ve[j + 1])) return 0;
        return m_sign[g.first + (size_t) j * g.gu + i];
    }

private:
    /// A surface's cells: the edges of its columns and rows, evenly spaced
    /// but towards a collapsed edge (graded()).
    struct Grid {
        int gu = 0, gv = 0;
        double iu = 0, iv = 0;  ///< cells per unit of u, v (the inverse mean widths)
        std::vector<double> ue, ve;
        /// Graded edges: the cell at the start of each of 4 n even bins
        std::vector<uint16_t> ub, vb;
        uint32_t first = 0;
        static int cell(double x, double lo, double inv, const std::vector<double> &e,
                        const std::vector<uint16_t> &bins, int n) {
            if (bins.empty()) return std::max(0, std::min(n - 1, (int) ((x - lo) * inv)));
            int k = bins[std::max(0, std::min((int) bins.size() - 1, (int) ((x - lo) * (4.0 * inv))))];
            while (k + 1 < n && x >= e[k + 1]) ++k;
            return k;
        }
        int cell_u(double u, double lo) const { return cell(u, lo, iu, ue, ub, gu); }
        int cell_v(double v, double lo) const { return cell(v, lo, iv, ve, vb, gv); }
        static std::vector<uint16_t> bins_of(const std::vector<double> &e, bool uniform) {
            std::vector<uint16_t> b;
            if (uniform) return b;
            const int n = (int) e.size() - 1;
            const double lo = e.front(), w = (e.back() - lo) / (4.0 * n);
            for (int k = 0, c = 0; k < 4 * n; ++k) {
                while (c + 1 < n && e[c + 1] <= lo + k * w) ++c;
                b.push_back((uint16_t) c);
            }
            return b;
        }
    };

    /* A cell is proved only a few of its widths from an edge collapsed to a
       point (a pole: there the form N . F'' in (u, v) is not definite), so
       towards such an edge the rows narrow with the distance to it: within
       the zone where even rows would be too wide, a row whose near side is x
       from the edge is Grade x wide, m + 1 rows in all (the innermost holds
       the edge). The rest are even rows of about L / n. A coarse grid (a
       patch's 11 x 11) keeps even rows: a zone of so few rows gains nothing. */
    static constexpr double Grade = 0.3;
    static std::vector<double> graded(double lo, double hi, int n, bool fine_lo, bool fine_hi, bool &uniform) {
        const double L = hi - lo, H = L / n, zone = H / Grade;
        const int m = std::min(9, n / 7);
        uniform = !(fine_lo || fine_hi) || m < 3 || (fine_lo + fine_hi) * zone >= 0.5 * L;
        std::vector<double> e;
        if (uniform) {
            for (int k = 0; k <= n; ++k) e.push_back(k == n ? hi : lo + L * k / n);
            return e;
        }
        std::vector<double> x(1, zone);  // a zone's edges from the outer one inwards
        for (int k = 0; k < m; ++k) x.push_back(x.back() / (1.0 + Grade));
        x.push_back(0.0);
        const double a = fine_lo ? lo + zone : lo, b = fine_hi ? hi - zone : hi;
        const int mid = std::max(1, (int) std::lround((b - a) / H));
        if (fine_lo)
            for (size_t k = x.size(); k-- > 1;) e.push_back(lo + x[k]);
        for (int k = 0; k < mid; ++k) e.push_back(a + (b - a) * k / mid);
        if (fine_hi)
            for (size_t k = 0; k + 1 < x.size(); ++k) e.push_back(hi - x[k]);
        e.push_back(hi);
        return e;
    }
    /// A part of a cell: its rectangle, bounds, and (as a point q's cell)
    /// F and N at its centre, N_u, N_v over it.
    struct Part {
        double u0, u1, v0, v1;
        Box box;
        Interval p[3];
        Vec3 pc, nc;
        Interval n[3];         ///< N over the part
        Interval fu[3], fv[3];  ///< F_u, F_v over it
        Interval nu[3], nv[3];
        bool second = false;  ///< N_u, N_v bounded
    };
    /// Cells of one surface taken together for the far test (their bounds
    /// as `whole.p`; nothing else of `whole` is read as an X part).
    static constexpr int Block = 4;
    struct BlockOf {
        uint32_t surface;
        int i0, i1, j0, j1;
        Part whole;
        uint32_t first, count;  ///< (a block of blocks) its blocks in m_block
    };
    static constexpr int Parts = 1 + 4 + 16;

    static void cross(const Interval a[3], const Interval b[3], Interval out[3]) {
        out[0] = a[1] * b[2] - a[2] * b[1];
        out[1] = a[2] * b[0] - a[0] * b[2];
        out[2] = a[0] * b[1] - a[1] * b[0];
    }
    static Interval idot(const Interval a[3], const Interval b[3]) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
    static Interval idot(const Interval a[3], const Vec3 &b) { return a[0] * b.x + a[1] * b.y + a[2] * b.z; }

    std::pair<uint32_t, int> locate(uint32_t k) const {
        uint32_t s = 0;
        while (s + 1 < m_grid.size() && m_grid[s + 1].first <= k) ++s;
        return { s, (int) (k - m_grid[s].first) };
    }

    /// Cell k's parts at levels [first, last] (0: the cell, 1: halves, 2:
    /// quarters), F'' over each; false if F is not bounded there.
    bool prepare(uint32_t k, int first, int last) const {
        const auto [s, c] = locate(k);
        const Surface &S = (*m_s)[s];
        const Grid &g = m_grid[s];
        const int i = c % g.gu, j = c / g.gu;
        int slot = first == 0 ? 0 : 1;
        for (int level = first, m = 1 << first; level <= last; ++level, m *= 2)
            for (int b = 0; b < m; ++b)
                for (int a = 0; a < m; ++a) {
                    Part &P = m_part[(size_t) k * Parts + slot++];
                    const double wu = g.ue[i + 1] - g.ue[i], wv = g.ve[j + 1] - g.ve[j];
                    P.u0 = a == 0 ? g.ue[i] : g.ue[i] + wu * a / m;
                    P.u1 = a + 1 == m ? g.ue[i + 1] : g.ue[i] + wu * (a + 1) / m;
                    P.v0 = b == 0 ? g.ve[j] : g.ve[j] + wv * b / m;
                    P.v1 = b + 1 == m ? g.ve[j + 1] : g.ve[j] + wv * (b + 1) / m;
                    const RectBounds r = S.bound(P.u0, P.u1, P.v0, P.v1);
                    for (int x = 0; x < 3; ++x) {
                        if (!r.p[x].finite()) return false;
                        P.p[x] = r.p[x];
                        P.box.lo[x] = r.p[x].lo;
                        P.box.hi[x] = r.p[x].hi;
                    }
                    cross(r.fu, r.fv, P.n);
                    for (int x = 0; x < 3; ++x) {
                        P.fu[x] = r.fu[x];
                        P.fv[x] = r.fv[x];
                    }
                    const SurfacePoint e = S.eval(0.5 * (P.u0 + P.u1), 0.5 * (P.v0 + P.v1));
                    P.pc = e.p;
                    P.nc = vecsurf::cross(e.fu, e.fv);
                    const RectBounds2 r2 = S.second_bounds(P.u0, P.u1, P.v0, P.v1);
                    m_second[(size_t) k * Parts + slot - 1] = r2;
                    Interval t1[3], t2[3];
                    cross(r2.uu, r.fv, t1);
                    cross(r.fu, r2.uv, t2);
                    for (int x = 0; x < 3; ++x) P.nu[x] = t1[x] + t2[x];
                    cross(r2.uv, r.fv, t1);
                    cross(r.fu, r2.vv, t2);
                    for (int x = 0; x < 3; ++x) P.nv[x] = t1[x] + t2[x];
                    P.second = DomainIteration::finite(e);
                    for (int x = 0; x < 3; ++x) P.second = P.second && P.nu[x].finite() && P.nv[x].finite();
                }
        return true;
    }

    /// Cell k's halves and quarters, made once when a test first needs them.
    void fine(uint32_t k) const {
        std::call_once(m_fine[k], [&] { prepare(k, 1, 2); });
    }

    /// The blocks of Block x Block cells of every surface (their bounds), and
    /// the blocks of Block x Block of those (their blocks in a row of m_block).
    void make_blocks() {
        m_block.clear();
        m_super.clear();
        auto bounds = [&](BlockOf &b) {
            const Grid &g = m_grid[b.surface];
            bool first = true;
            for (int j = b.j0; j < b.j1; ++j)
                for (int i = b.i0; i < b.i1; ++i) {
                    const Part &P = m_part[(size_t) (g.first + j * g.gu + i) * Parts];
                    for (int x = 0; x < 3; ++x) b.whole.p[x] = first ? P.p[x] : hull(b.whole.p[x], P.p[x]);
                    first = false;
                }
        };
        constexpr int S = Block * Block;
        for (uint32_t s = 0; s < (uint32_t) m_grid.size(); ++s) {
            const Grid &g = m_grid[s];
            for (int J0 = 0; J0 < g.gv; J0 += S)
                for (int I0 = 0; I0 < g.gu; I0 += S) {
                    BlockOf sb{ s, I0, std::min(g.gu, I0 + S), J0, std::min(g.gv, J0 + S), Part(), (uint32_t) m_block.size(), 0 };
                    bounds(sb);
                    for (int j0 = J0; j0 < sb.j1; j0 += Block)
                        for (int i0 = I0; i0 < sb.i1; i0 += Block) {
                            BlockOf b{ s, i0, std::min(g.gu, i0 + Block), j0, std::min(g.gv, j0 + Block), Part(), 0, 0 };
                            bounds(b);
                            m_block.push_back(b);
                            ++sb.count;
                        }
                    m_super.push_back(sb);
                }
        }
    }

    /// g over q in part Q, x in F(part X), is below zero on side `sign`:
    /// g(q_C, x) from X's bounds, or (X a cell's part, `whole` false) from F at
    /// its centre and the mean value of F . N(q_C) over it, the smaller; plus
    /// the mean value in q.
    bool far_part(const Part &Q, const Part &X, double sign, bool whole = false) const {
        if (!Q.second) return false;
        const double slack = 1e-9 * m_scale * norm(Q.nc);
        Interval w[3], wq[3];
        for (int a = 0; a < 3; ++a) {
            w[a] = X.p[a] - Interval(Q.pc[a]);
            wq[a] = X.p[a] - Q.p[a];
        }
        double g0 = (idot(w, Q.nc) * sign).hi;
        if (!whole)
            g0 = std::min(g0, sign * dot(X.pc - Q.pc, Q.nc) + 0.5 * (idot(X.fu, Q.nc).mag() * (X.u1 - X.u0) +
                                                                     idot(X.fv, Q.nc).mag() * (X.v1 - X.v0)));
        const double gu = idot(wq, Q.nu).mag(), gv = idot(wq, Q.nv).mag();
        return g0 + 0.5 * (gu * (Q.u1 - Q.u0) + gv * (Q.v1 - Q.v0)) < -slack;
    }

    /// The far test of cell q against cell x; a pair of parts that fails is
    /// halved, both parts, and each of its pairs of halves that fails halved
    /// again (parts 1 + a + 2 b are the halves, 5 + a + 4 b the quarters).
    bool far_cell(uint32_t q, uint32_t x, double sign) const {
        const Part *Q = &m_part[(size_t) q * Parts], *X = &m_part[(size_t) x * Parts];
        if (far_part(Q[0], X[0], sign)) return true;
        fine(q);
        fine(x);
        auto half = [](int a, int b) { return 1 + a + 2 * b; };
        auto quarter = [](int a, int b) { return 5 + a + 4 * b; };
        for (int qa = 0; qa < 4; ++qa)
            for (int xa = 0; xa < 4; ++xa) {
                const int qi = qa & 1, qj = qa >> 1, xi = xa & 1, xj = xa >> 1;
                if (far_part(Q[half(qi, qj)], X[half(xi, xj)], sign)) continue;
                for (int qb = 0; qb < 4; ++qb)
                    for (int xb = 0; xb < 4; ++xb)
                        if (!far_part(Q[quarter(2 * qi + (qb & 1), 2 * qj + (qb >> 1))],
                                      X[quarter(2 * xi + (xb & 1), 2 * xj + (xb >> 1))], sign))
                            return false;
            }
        return true;
    }

    /// sigma N(Q) . F''(E) negative semi-definite for every N in n, F'' in r2.
    static bool definite(const Interval n[3], const RectBounds2 &r2, double sign) {
        const Interval a = idot(n, r2.uu) * sign, b = idot(n, r2.uv), c = idot(n, r2.vv) * sign;
        return a.finite() && b.finite() && c.finite() && a.hi <= 0.0 && c.hi <= 0.0 && a.hi * c.hi >= b.mag() * b.mag();
    }

    /// The near test on cell E: the form definite for every finest part of
    /// cell C (16: the normal's interval is narrow), E whole or halved up to
    /// twice.
    bool near_cell(uint32_t q, uint32_t e, double sign) const {
        const RectBounds2 *E = &m_second[(size_t) e * Parts];
        if (definite(m_part[(size_t) q * Parts].n, E[0], sign)) return true;  // (C whole)
        fine(q);
        fine(e);
        const Part *Q = &m_part[(size_t) q * Parts + 5];
        for (int p = 0; p < 16; ++p) {
            const Interval *n = Q[p].n;
            if (definite(n, E[0], sign)) continue;
            bool halves = true;
            for (int a = 1; a < 5 && halves; ++a) halves = definite(n, E[a], sign);
            if (halves) continue;
            for (int a = 5; a < Parts; ++a)
                if (!definite(n, E[a], sign)) return false;
        }
        return true;
    }

    /// The side cell k is proved for (+-1), or 0.
    int8_t prove(uint32_t k) const {
        const auto [s, c] = locate(k);
        const Surface &S = (*m_s)[s];
        const Grid &g = m_grid[s];
        const int i = c % g.gu, j = c / g.gu;
        // D may cross a seam where F is C^1 (the Taylor formula holds across it)
        const bool cu = S.wrap_u && S.seam_smooth_u, cv = S.wrap_v && S.seam_smooth_v;
        auto cell = [&](int ii, int jj) {
            ii = ((ii % g.gu) + g.gu) % g.gu;
            jj = ((jj % g.gv) + g.gv) % g.gv;
            return g.first + (uint32_t) (jj * g.gu + ii);
        };
        for (double sign : { 1.0, -1.0 }) {
            /* D grown a strip of cells at a time in each of the four
               directions while the form stays definite on the strip (a pole
               stops it on its side only): in turns, or along v first (then
               v's strips pass the pole's rows before u's strips reach them) */
            if (!near_cell(k, k, sign)) continue;
            const int limit[4] = { cu ? MaxK : std::min(MaxK, i), cu ? MaxK : std::min(MaxK, g.gu - 1 - i),
                                   cv ? MaxK : std::min(MaxK, j), cv ? MaxK : std::min(MaxK, g.gv - 1 - j) };
            int tried[4] = { -1, -1, -1, -1 };
            for (int order = 0; order < 2; ++order) {
                int ext[4] = { 0, 0, 0, 0 };  // cells beyond C: u below, u above, v below, v above
                bool grows[4] = { true, true, true, true };
                for (bool any = true; any;) {
                    any = false;
                    for (int side = 0; side < 4; ++side) {
                        if (order == 1 && side < 2 && (grows[2] || grows[3])) continue;
                        if (!grows[side] || ext[side] >= limit[side] ||
                            (side < 2 ? ext[0] + ext[1] + 1 >= g.gu : ext[2] + ext[3] + 1 >= g.gv)) {
                            grows[side] = false;
                            continue;
                        }
                        const int e = ext[side] + 1;
                        bool ok = true;
                        if (side < 2) {
                            const int ii = side == 0 ? i - e : i + e;
                            for (int jj = j - ext[2]; jj <= j + ext[3] && ok; ++jj) ok = near_cell(k, cell(ii, jj), sign);
                        } else {
                            const int jj = side == 2 ? j - e : j + e;
                            for (int ii = i - ext[0]; ii <= i + ext[1] && ok; ++ii) ok = near_cell(k, cell(ii, jj), sign);
                        }
                        if (ok) {
                            ext[side] = e;
                            any = true;
                        } else
                            grows[side] = false;
                    }
                    if (order == 1 && !any && (grows[0] || grows[1])) any = true;  // then u's
                }
                if (std::equal(ext, ext + 4, tried)) continue;  // the same D as before
                if (far_from(k, s, i, j, ext, cu, cv, sign)) return (int8_t) sign;
                std::copy(ext, ext + 4, tried);
            }
        }
        return 0;
    }

    /// The far test of cell k = (i, j) of surface s against every cell of
    /// the figure outside D (ext: its cells beyond C each way).
    bool far_from(uint32_t k, uint32_t s, int i, int j, const int ext[4], bool cu, bool cv, double sign) const {
        const Grid &g = m_grid[s];
        // D covers a wrapping direction whole once its cells span the period
        const bool whole_u = ext[0] + ext[1] + 1 >= g.gu, whole_v = ext[2] + ext[3] + 1 >= g.gv;
        auto within = [&](int x, int x0, int lo, int hi, int G, bool wraps, bool whole) {
            if (whole) return true;
            int d = x - x0;
            if (wraps) {
                d = ((d % G) + G) % G;  // in [0, G): above by d, or below by G - d
                return d <= hi || G - d <= lo;
            }
            return -lo <= d && d <= hi;
        };
        auto in_d = [&](uint32_t sx, int ii, int jj) {
            return sx == s && within(ii, i, ext[0], ext[1], g.gu, cu, whole_u) &&
                   within(jj, j, ext[2], ext[3], g.gv, cv, whole_v);
        };
        // The ring just outside D first: where a failure shows soonest
        for (int jj = j - ext[2] - 1; jj <= j + ext[3] + 1; ++jj)
            for (int ii = i - ext[0] - 1; ii <= i + ext[1] + 1; ++ii) {
                if ((!cu && (ii < 0 || ii >= g.gu)) || (!cv && (jj < 0 || jj >= g.gv))) continue;
                const int wi = ((ii % g.gu) + g.gu) % g.gu, wj = ((jj % g.gv) + g.gv) % g.gv;
                if (!in_d(s, wi, wj) && !far_cell(k, g.first + (uint32_t) (wj * g.gu + wi), sign)) return false;
            }
        auto touches_d = [&](const BlockOf &b) {
            for (int jj = b.j0; jj < b.j1; ++jj)
                for (int ii = b.i0; ii < b.i1; ++ii)
                    if (in_d(b.surface, ii, jj)) return true;
            return false;
        };
        // A block (of blocks) clear of D and below the plane as a whole: its cells are
        const Part &C = m_part[(size_t) k * Parts];
        for (const BlockOf &sb : m_super) {
            if (!touches_d(sb) && far_part(C, sb.whole, sign, true)) continue;
            for (uint32_t n = sb.first; n < sb.first + sb.count; ++n) {
                const BlockOf &b = m_block[n];
                if (!touches_d(b) && far_part(C, b.whole, sign, true)) continue;
                const Grid &gb = m_grid[b.surface];
                for (int jj = b.j0; jj < b.j1; ++jj)
                    for (int ii = b.i0; ii < b.i1; ++ii)
                        if (!in_d(b.surface, ii, jj) && !far_cell(k, gb.first + (uint32_t) (jj * gb.gu + ii), sign))
                            return false;
            }
        }
        return true;
    }

    const std::vector<Surface> *m_s = nullptr;
    std::vector<Grid> m_grid;
    // At build time only: every cell's parts (the finer ones made on demand)
    mutable std::vector<Part> m_part;
    mutable std::vector<RectBounds2> m_second;
    std::unique_ptr<std::once_flag[]> m_fine;
    std::vector<BlockOf> m_block, m_super;
    std::vector<int8_t> m_sign;
    size_t m_proved = 0;
    double m_scale = 1, m_seconds = 0, m_area = 0;
    Box m_bounds;
};

} // namespace vecsurf
