/*
    trims.h -- the trimmed region of a CAD face (docs/cad.md): loops of a
    polygon in the face's (u, v), read with the even-odd rule (the outer loop
    and its holes, whatever their orientation), and a tolerance in space.

    A point counts as inside when a ray from it along +u crosses the loops'
    edges an odd number of times, or when it lies within `tolerance` of an
    edge, measured in space through F's Jacobian at the point: adjacent faces
    of a part meet along edges whose two trims differ by the CAD edge's own
    tolerance, and both faces accept the gap, the nearer hit winning.

    A grid over the face's parameters lists, per cell, the edges that touch
    it; a cell that no edge touches is wholly inside or wholly outside,
    decided once. Rows of the grid list every edge that spans them once, for
    the parity count.
*/

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

namespace vecsurf {

class Trim {
public:
    enum Class { Outside = 0, Inside = 1, Straddles = 2 };

    double tolerance = 0;  ///< object space: points this near an edge count as inside

    /// Loops as closed polygons (u, v, u, v, ...); the last point joins the first.
    void add_loop(const std::vector<double> &uv) {
        size_t n = uv.size() / 2;
        if (n < 3) return;
        size_t first = m_uv.size() / 2;
        m_loops.push_back({ first, first + n });
        m_uv.insert(m_uv.end(), uv.begin(), uv.begin() + 2 * n);
        for (size_t i = 0; i < n; ++i) m_next.push_back((uint32_t) (i + 1 < n ? first + i + 1 : first));
    }
    size_t edge_count() const { return m_uv.size() / 2; }

    /// Build the grid over [u_min, u_max] x [v_min, v_max] (the face's range,
    /// met with the loops' box).
    void finish(double u_min, double u_max, double v_min, double v_max) {
        for (size_t i = 0; i < m_uv.size(); i += 2) {
            u_min = std::min(u_min, m_uv[i]); u_max = std::max(u_max, m_uv[i]);
            v_min = std::min(v_min, m_uv[i + 1]); v_max = std::max(v_max, m_uv[i + 1]);
        }
        m_u0 = u_min; m_v0 = v_min;
        const size_t edges = edge_count();
        m_n = (int) std::clamp(std::sqrt((double) edges) * 2.0, 4.0, 256.0);
        m_cu = std::max(u_max - u_min, 1e-300) / m_n;
        m_cv = std::max(v_max - v_min, 1e-300) / m_n;
        std::vector<std::vector<uint32_t>> cells((size_t) m_n * m_n), rows((size_t) m_n);
        for (uint32_t e = 0; e < edges; ++e) {
            double a[2], b[2];
            edge(e, a, b);
            int r0 = row_of(std::min(a[1], b[1])), r1 = row_of(std::max(a[1], b[1]));
            for (int r = r0; r <= r1; ++r) rows[r].push_back(e);
            // Cells the edge's box touches (a few more than the edge itself)
            int c0 = col_of(std::min(a[0], b[0])), c1 = col_of(std::max(a[0], b[0]));
            for (int r = r0; r <= r1; ++r)
                for (int c = c0; c <= c1; ++c)
                    if (segment_meets_box(a, b, m_u0 + c * m_cu, m_u0 + (c + 1) * m_cu,
                                          m_v0 + r * m_cv, m_v0 + (r + 1) * m_cv))
                        cells[(size_t) r * m_n + c].push_back(e);
        }
        flatten(cells, m_cell_begin, m_cell_edges);
        flatten(rows, m_row_begin, m_row_edges);
        m_state.assign((size_t) m_n * m_n, Straddles);
        for (int r = 0; r < m_n; ++r)
            for (int c = 0; c < m_n; ++c) {
                size_t k = (size_t) r * m_n + c;
                if (m_cell_begin[k] == m_cell_begin[k + 1])
                    m_state[k] = (uint8_t) (parity(m_u0 + (c + 0.5) * m_cu, m_v0 + (r + 0.5) * m_cv)
                                                ? Inside : Outside);
            }
    }

    /// The even-odd rule alone.
    bool parity(double u, double v) const {
        int r = row_of(v);
        if (v < m_v0 || v > m_v0 + m_n * m_cv) return false;
        bool in = false;
        for (uint32_t k = m_row_begin[r]; k < m_row_begin[r + 1]; ++k) {
            double a[2], b[2];
            edge(m_row_edges[k], a, b);
            if ((a[1] > v) != (b[1] > v)) {
                double x = a[0] + (v - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
                if (u < x) in = !in;
            }
        }
        return in;
    }

    /// Is (u, v) inside, or within `tol` (in space) of an edge? (a, b, cc):
    /// the metric F_u.F_u, F_u.F_v, F_v.F_v there, F's derivatives taken with
    /// respect to the face's parameters in the space `tol` is measured in.
    bool accepts(double u, double v, double a, double b, double cc, double tol) const {
        int r = row_of(v), c = col_of(u);
        bool on_grid = u >= m_u0 && v >= m_v0 && u <= m_u0 + m_n * m_cu && v <= m_v0 + m_n * m_cv;
        if (on_grid) {
            uint8_t st = m_state[(size_t) r * m_n + c];
            if (st == Inside) return true;
            if (st == Straddles && parity(u, v)) return true;
        }
        // Within tol of an edge: |J (p - q)| <= tol for a point q of the edge
        const double half = 0.5 * (a + cc), disc = std::sqrt(std::max(0.0, 0.25 * (a - cc) * (a - cc) + b * b));
        const double lmin = std::max(half - disc, 1e-30 * (a + cc) + 1e-300);
        const double radius = std::min(tol / std::sqrt(lmin), 2.0 * std::max(m_cu, m_cv) * m_n);
        int c0 = col_of(u - radius), c1 = col_of(u + radius), r0 = row_of(v - radius), r1 = row_of(v + radius);
        const double tol2 = tol * tol;
        for (int rr = r0; rr <= r1; ++rr)
            for (int cl = c0; cl <= c1; ++cl) {
                size_t k = (size_t) rr * m_n + cl;
                for (uint32_t q = m_cell_begin[k]; q < m_cell_begin[k + 1]; ++q) {
                    double A[2], B[2];
                    edge(m_cell_edges[q], A, B);
                    double eu = B[0] - A[0], ev = B[1] - A[1], pu = u - A[0], pv = v - A[1];
                    auto G = [&](double x0, double y0, double x1, double y1) {
                        return a * x0 * x1 + b * (x0 * y1 + y0 * x1) + cc * y0 * y1;
                    };
                    double ee = G(eu, ev, eu, ev);
                    double s = ee > 0 ? std::clamp(G(eu, ev, pu, pv) / ee, 0.0, 1.0) : 0.0;
                    double du = pu - s * eu, dv = pv - s * ev;
                    if (G(du, dv, du, dv) <= tol2) return true;
                }
            }
        return false;
    }

    /// The rectangle [u0, u1] x [v0, v1] against the region (no tolerance):
    /// Inside and Outside are certain, Straddles means an edge meets it.
    Class classify(double u0, double u1, double v0, double v1) const {
        int c0 = col_of(u0), c1 = col_of(u1), r0 = row_of(v0), r1 = row_of(v1);
        bool beyond = u0 < m_u0 || v0 < m_v0 || u1 > m_u0 + m_n * m_cu || v1 > m_v0 + m_n * m_cv;
        for (int r = r0; r <= r1; ++r)
            for (int c = c0; c <= c1; ++c) {
                size_t k = (size_t) r * m_n + c;
                for (uint32_t q = m_cell_begin[k]; q < m_cell_begin[k + 1]; ++q) {
                    double A[2], B[2];
                    edge(m_cell_edges[q], A, B);
                    if (segment_meets_box(A, B, u0, u1, v0, v1)) return Straddles;
                }
            }
        // No edge inside: the rectangle lies in one component of the region
        // or its complement (beyond the grid every point is outside)
        Class centre = parity(0.5 * (u0 + u1), 0.5 * (v0 + v1)) ? Inside : Outside;
        if (beyond && centre == Inside) return Straddles;  // cannot be: loops lie on the grid
        return centre;
    }

    /// The edges that meet [u0, u1] x [v0, v1] (at most `cap` of them, in
    /// `edges`; the count is exact up to cap + 1), for the area table's
    /// decomposition of a cell (area_sampling.h).
    int edges_meeting(double u0, double u1, double v0, double v1, uint32_t *edges, int cap) const {
        int c0 = col_of(u0), c1 = col_of(u1), r0 = row_of(v0), r1 = row_of(v1), count = 0;
        for (int r = r0; r <= r1; ++r)
            for (int c = c0; c <= c1; ++c) {
                size_t k = (size_t) r * m_n + c;
                for (uint32_t q = m_cell_begin[k]; q < m_cell_begin[k + 1]; ++q) {
                    uint32_t e = m_cell_edges[q];
                    bool seen = false;
                    for (int i = 0; i < std::min(count, cap); ++i) seen |= edges[i] == e;
                    if (seen) continue;
                    double A[2], B[2];
                    edge(e, A, B);
                    if (!segment_meets_box(A, B, u0, u1, v0, v1)) continue;
                    if (count < cap) edges[count] = e;
                    if (++count > cap) return count;
                }
            }
        return count;
    }
    /// Edge e's end points (from vertex e to the next of its loop).
    void edge_points(uint32_t e, double a[2], double b[2]) const { edge(e, a, b); }
    uint32_t next_edge(uint32_t e) const { return m_next[e]; }

    /// What the tree depends on, as bytes (tree_cache.h).
    void append_key(std::string &key) const {
        key.append((const char *) &tolerance, sizeof(double));
        key.append((const char *) m_uv.data(), m_uv.size() * sizeof(double));
        for (const auto &l : m_loops) key.append((const char *) &l.second, sizeof(size_t));
    }

private:
    /// Edge e: from vertex e to the next of its loop.
    void edge(uint32_t e, double a[2], double b[2]) const {
        size_t n = m_next[e];
        a[0] = m_uv[2 * e]; a[1] = m_uv[2 * e + 1];
        b[0] = m_uv[2 * n]; b[1] = m_uv[2 * n + 1];
    }
    int row_of(double v) const { return std::clamp((int) std::floor((v - m_v0) / m_cv), 0, m_n - 1); }
    int col_of(double u) const { return std::clamp((int) std::floor((u - m_u0) / m_cu), 0, m_n - 1); }

    static void flatten(const std::vector<std::vector<uint32_t>> &lists, std::vector<uint32_t> &begin,
                        std::vector<uint32_t> &items) {
        begin.assign(lists.size() + 1, 0);
        items.clear();
        for (size_t k = 0; k < lists.size(); ++k) {
            begin[k] = (uint32_t) items.size();
            items.insert(items.end(), lists[k].begin(), lists[k].end());
        }
        begin[lists.size()] = (uint32_t) items.size();
    }

    /// Does the segment [a, b] meet the closed box? (Liang-Barsky)
    static bool segment_meets_box(const double a[2], const double b[2], double x0, double x1,
                                  double y0, double y1) {
        double t0 = 0, t1 = 1;
        const double lo[2] = { x0, y0 }, hi[2] = { x1, y1 };
        for (int k = 0; k < 2; ++k) {
            double d = b[k] - a[k];
            if (d == 0) {
                if (a[k] < lo[k] || a[k] > hi[k]) return false;
                continue;
            }
            double s0 = (lo[k] - a[k]) / d, s1 = (hi[k] - a[k]) / d;
            if (s0 > s1) std::swap(s0, s1);
            t0 = std::max(t0, s0);
            t1 = std::min(t1, s1);
            if (t0 > t1) return false;
        }
        return true;
    }

    std::vector<double> m_uv;
    std::vector<std::pair<size_t, size_t>> m_loops;  ///< vertex ranges
    std::vector<uint32_t> m_next;                    ///< each vertex's successor in its loop
    double m_u0 = 0, m_v0 = 0, m_cu = 1, m_cv = 1;
    int m_n = 1;
    std::vector<uint32_t> m_cell_begin, m_cell_edges, m_row_begin, m_row_edges;
    std::vector<uint8_t> m_state;
};

} // namespace vecsurf
